"""Per-frame features of a clip: the character frame, local velocities and positions.

Everything here works from global joint positions, so the server can compute the
same features from a posted window of positions as the builder does from BVH.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phasematch.motion.skeleton import SkeletonInfo


@dataclass
class ClipFeatures:
    fps: float
    root_position: np.ndarray  # (F, 3) root projected on the ground
    facing: np.ndarray  # (F, 3) unit facing direction on the ground
    velocities: np.ndarray  # (F, J, 3) joint velocities in the character frame, units/s
    local_positions: np.ndarray  # (F, J, 3) joint positions in the character frame
    root_speed: np.ndarray  # (F,) ground speed of the root, units/s
    turning_rate: np.ndarray  # (F,) facing angular velocity, rad/s
    foot_heights: np.ndarray  # (F, n_feet) height above the ground plane
    foot_speeds: np.ndarray  # (F, n_feet) global foot speed, units/s

    @property
    def n_frames(self) -> int:
        return int(self.velocities.shape[0])


def horizontal_axes(up_axis: int) -> tuple[int, int]:
    return tuple(a for a in range(3) if a != up_axis)  # type: ignore[return-value]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross for (..., 3) arrays without its axis bookkeeping (hot on the server's path)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def time_derivative(x: np.ndarray, fps: float) -> np.ndarray:
    """d/dt along axis 0: central differences inside, one-sided at the ends (np.gradient)."""
    d = np.empty_like(x, dtype=np.float64)
    d[1:-1] = (x[2:] - x[:-2]) * (0.5 * fps)
    d[0] = (x[1] - x[0]) * fps
    d[-1] = (x[-1] - x[-2]) * fps
    return d


def smooth(x: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with edge padding (keeps the length); any trailing
    axes (the server smooths a batch of windows at once)."""
    if sigma_frames <= 0 or x.shape[0] < 2:
        return x
    radius = int(np.ceil(3 * sigma_frames))
    kernel = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma_frames) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate([np.repeat(x[:1], radius, 0), x, np.repeat(x[-1:], radius, 0)], 0)
    n = x.shape[0]
    flat = padded.reshape(padded.shape[0], -1)
    if flat.shape[1] <= 8:  # a clip or one window: one convolution per channel
        out = np.empty((n, flat.shape[1]))
        for c in range(flat.shape[1]):
            out[:, c] = np.convolve(flat[:, c], kernel, mode="valid")
        return out.reshape(x.shape)
    out = kernel[0] * padded[:n]  # a batch of windows: one pass per tap over all channels
    for i in range(1, kernel.size):
        out += kernel[i] * padded[i : i + n]
    return out


def _limb_roots(info: SkeletonInfo, parents: np.ndarray) -> list[tuple[int, int]]:
    """The first paired joint of each limb chain (upper legs, shoulders); every pair when
    none is."""
    paired = {j for p in info.pairs for j in p}
    return [(a, b) for a, b in info.pairs if int(parents[a]) not in paired] or info.pairs


def facing_directions(positions: np.ndarray, info: SkeletonInfo, parents: np.ndarray,
                      *, fps: float, smooth_seconds: float = 0.05) -> np.ndarray:
    """Facing on the ground from the across vector of the limb roots (hips, shoulders).

    Uses the first paired joint of each limb chain (upper legs, shoulders), so it
    works for bipeds and quadrupeds alike: forward = across x up, across = left - right.
    positions (F, ..., J, 3) -> (F, ..., 3): frames first, then any batch axes.
    """
    limb_roots = _limb_roots(info, parents)
    across = np.zeros(positions.shape[:-2] + (3,))
    for a, b in limb_roots:
        across += positions[..., a, :] - positions[..., b, :]
    across[..., info.up_axis] = 0.0
    across = smooth(across, smooth_seconds * fps)
    up = np.zeros(3)
    up[info.up_axis] = 1.0
    forward = _cross(across, up)
    norm = np.linalg.norm(forward, axis=-1, keepdims=True)
    fallback = np.zeros(3)
    fallback[horizontal_axes(info.up_axis)[1]] = 1.0
    return np.where(norm > 1e-9, forward / np.maximum(norm, 1e-12), fallback)


def to_character_frame(vectors: np.ndarray, facing: np.ndarray, up_axis: int) -> np.ndarray:
    """Express global vectors (F, ..., J, 3) in the per-frame character frame (F, ..., 3
    facing).

    Output axes keep the file's convention: the up axis stays, the facing direction
    maps onto the second horizontal axis (Z for a Y-up file) and the character's left
    onto the first (X).
    """
    up = np.zeros(3)
    up[up_axis] = 1.0
    side = _cross(up, facing)  # (F, ..., 3), the character's left for a right-handed frame
    h0, h1 = horizontal_axes(up_axis)
    out = np.empty_like(vectors)
    out[..., h0] = np.einsum("...jc,...c->...j", vectors, side)
    out[..., up_axis] = vectors[..., up_axis]
    out[..., h1] = np.einsum("...jc,...c->...j", vectors, facing)
    return out


def local_velocities(positions: np.ndarray, info: SkeletonInfo, parents: np.ndarray,
                     fps: float) -> np.ndarray:
    """Only the network input: joint velocities (F, ..., J, 3) in the character frame,
    units/s, from positions (F, ..., J, 3) (frames first, then any batch axes)."""
    positions = np.asarray(positions, dtype=np.float64)
    facing = facing_directions(positions, info, parents, fps=fps)
    return to_character_frame(time_derivative(positions, fps), facing, info.up_axis)


class WindowVelocities:
    """``local_velocities(tail, ...)[-window:]`` of tails of ``n_frames`` frames, for a
    server that embeds one posted window at a time: the smoothing and the differences are
    linear in time, so each is one (window, n_frames) matrix, and the limb roots' across
    vector one weight per joint (a third of local_velocities' numpy calls; the same values
    up to float rounding)."""

    def __init__(self, info: SkeletonInfo, parents: np.ndarray, n_joints: int, fps: float,
                 n_frames: int, window: int, smooth_seconds: float = 0.05):
        if not 2 <= window <= n_frames:
            raise ValueError(f"window {window} must be 2 to n_frames ({n_frames}) frames")
        eye = np.eye(n_frames)
        self.n_frames, self.window, self.up_axis = n_frames, window, info.up_axis
        self.derivative = np.ascontiguousarray(time_derivative(eye, fps)[-window:])
        self.smoothing = np.ascontiguousarray(smooth(eye, smooth_seconds * fps)[-window:])
        self.across = np.zeros(n_joints)  # facing_directions' sum of left - right
        for a, b in _limb_roots(info, parents):
            self.across[a] += 1.0
            self.across[b] -= 1.0
        up = np.zeros(3)
        up[info.up_axis] = 1.0
        self.up = up
        self.forward_of = np.cross(np.eye(3), up)  # a @ forward_of == cross(a, up)
        self.side_of = np.cross(up, np.eye(3))  # f @ side_of == cross(up, f)
        self.fallback = np.zeros(3)
        self.fallback[horizontal_axes(info.up_axis)[1]] = 1.0

    def __call__(self, positions: np.ndarray) -> np.ndarray:
        """positions (n_frames, ..., J, 3) -> velocities (window, ..., J, 3) in the character
        frame, units/s."""
        return self._local(np.asarray(positions, dtype=np.float64))[0]

    def network_input(self, positions: np.ndarray, root: int) -> tuple[np.ndarray, np.ndarray]:
        """positions (n_frames, ..., J, 3) -> the encoder's input (..., 3J, window) float32,
        and the window's mean ground speed of joint ``root`` (...,): root_speed's, read off
        the same differences."""
        local, velocity = self._local(np.asarray(positions, dtype=np.float64))
        h0, h1 = horizontal_axes(self.up_axis)
        speed = np.sqrt(np.square(velocity[..., root, h0]) + np.square(velocity[..., root, h1]))
        local = local.reshape(local.shape[:-2] + (-1,))  # (window, ..., 3J)
        return np.ascontiguousarray(np.moveaxis(local, 0, -1), dtype=np.float32), speed.mean(0)

    def _local(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(velocities in the character frame, global velocities), both (window, ..., J, 3)."""
        if positions.shape[0] != self.n_frames:
            raise ValueError(f"expected {self.n_frames} frames, got {positions.shape[0]}")
        shape = (self.window,) + positions.shape[1:]
        velocity = (self.derivative @ positions.reshape(self.n_frames, -1)).reshape(shape)
        across = np.matmul(self.across, positions)  # (F, ..., 3): (J,) @ (F, ..., J, 3)
        across[..., self.up_axis] = 0.0
        across = (self.smoothing @ across.reshape(self.n_frames, -1)).reshape(shape[:-2] + (3,))
        forward = across @ self.forward_of
        norm = np.sqrt(np.square(forward).sum(-1, keepdims=True))
        facing = np.where(norm > 1e-9, forward / np.maximum(norm, 1e-12), self.fallback)
        h0, h1 = horizontal_axes(self.up_axis)
        rows = np.empty(shape[:-2] + (3, 3))  # per frame: the character frame's axes
        rows[..., h0, :] = facing @ self.side_of
        rows[..., self.up_axis, :] = self.up
        rows[..., h1, :] = facing
        return velocity @ np.swapaxes(rows, -1, -2), velocity


def compute_features(positions: np.ndarray, info: SkeletonInfo, parents: np.ndarray,
                     fps: float) -> ClipFeatures:
    """Features from global joint positions (F, J, 3) of one clip at `fps`."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.shape[0] < 2:
        raise ValueError("need at least two frames to compute velocities")
    up = info.up_axis
    root = ground_root(positions, info)
    facing = facing_directions(positions, info, parents, fps=fps)
    velocity = time_derivative(positions, fps)  # (F, J, 3)
    local_vel = to_character_frame(velocity, facing, up)
    local_pos = to_character_frame(positions - root[:, None, :], facing, up)
    root_vel = time_derivative(root, fps)
    h0, h1 = horizontal_axes(up)
    angle = np.unwrap(np.arctan2(facing[:, h0], facing[:, h1]))
    feet = np.asarray(info.feet, dtype=int)
    return ClipFeatures(
        fps=float(fps),
        root_position=root,
        facing=facing,
        velocities=local_vel.astype(np.float32),
        local_positions=local_pos.astype(np.float32),
        root_speed=np.linalg.norm(root_vel, axis=-1),
        turning_rate=time_derivative(angle, fps),
        foot_heights=positions[:, feet, up],
        foot_speeds=np.linalg.norm(velocity[:, feet], axis=-1),
    )


def ground_root(positions: np.ndarray, info: SkeletonInfo) -> np.ndarray:
    """(F, ..., 3) the root's position projected on the ground (up coordinate 0)."""
    root = np.asarray(positions, dtype=np.float64)[..., info.root, :].copy()
    root[..., info.up_axis] = 0.0
    return root


def root_speed(positions: np.ndarray, info: SkeletonInfo, fps: float) -> np.ndarray:
    """(F, ...) ground speed of the root from global positions (F, ..., J, 3), units/s: the
    ``root_speed`` of compute_features."""
    return np.linalg.norm(time_derivative(ground_root(positions, info), fps), axis=-1)


def body_speed(speed: np.ndarray, leg: float, window: int, clip_starts=None,
               clip_lengths=None) -> np.ndarray:
    """(F,) log(1 + root speed in leg lengths per second), averaged over each frame's
    centred window of ``window`` frames within its clip: a speed comparable across
    bodies (a dog's and a human's walk both near 1.5 leg lengths per second).
    speed: (F,) root speed in units/s; without a clip table, one clip."""
    per_leg = np.asarray(speed, dtype=np.float64) / leg
    if clip_starts is None:
        clip_starts, clip_lengths = [0], [per_leg.size]
    out = np.empty(per_leg.size)
    half = window // 2
    for s, n in zip(clip_starts, clip_lengths):
        c = np.concatenate([[0.0], np.cumsum(per_leg[s:s + n])])  # (n + 1,)
        i = np.arange(n)
        lo, hi = np.maximum(i - half, 0), np.minimum(i + half + 1, n)
        out[s:s + n] = (c[hi] - c[lo]) / (hi - lo)
    return np.log1p(out).astype(np.float32)


@dataclass
class Normalizer:
    """Per-channel mean and std of a dataset; std floored so static channels stay finite."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, arrays: list[np.ndarray], *, rel_floor: float = 1e-2) -> Normalizer:
        """Fit on a list of (F, ...) arrays; channels are the trailing axes, flattened."""
        flat = np.concatenate([a.reshape(a.shape[0], -1) for a in arrays], 0).astype(np.float64)
        mean = flat.mean(0)
        std = flat.std(0)
        # A channel that never moves (a static root joint) would divide by ~0.
        floor = max(rel_floor * float(np.median(std)), 1e-8)
        return cls(mean.astype(np.float32), np.maximum(std, floor).astype(np.float32))

    def apply(self, x: np.ndarray) -> np.ndarray:
        shape = x.shape
        flat = x.reshape(shape[0], -1)
        return ((flat - self.mean) / self.std).astype(np.float32).reshape(shape)

    def invert(self, x: np.ndarray) -> np.ndarray:
        shape = x.shape
        return (x.reshape(shape[0], -1) * self.std + self.mean).reshape(shape)

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> Normalizer:
        return cls(np.asarray(d["mean"], dtype=np.float32), np.asarray(d["std"], dtype=np.float32))

    def save(self, path: str | os.PathLike) -> None:
        np.savez(Path(path), mean=self.mean, std=self.std)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Normalizer:
        with np.load(Path(path), allow_pickle=False) as data:
            return cls(data["mean"], data["std"])
