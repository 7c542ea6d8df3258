"""Synthetic per-frame databases and queries for tests and benchmarks.

A database imitates what the builder produces for one character: clips of
smoothly varying frequency, a phase that integrates it, piecewise-constant
codes of one shared codebook (K ellipses in L dimensions), and a pose
descriptor J that follows the code and the phase through a low-rank map
(``pose="phase"``: 95% of its variance in about 8 principal axes, 99% in
about 16, like the real dog's normalised joint positions, which measure 7
and 16), or is white noise (``pose="random"``, the worst case for an index).  With ``mirror``
every clip gets a mirrored copy (mirrored code, phase + 1/2, signed joint
permutation), as the real databases double by left/right mirroring.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .windows import Query, WindowConfig, manifold_point, query_from_embedding

__all__ = ["SyntheticDatabase", "synthetic_database", "synthetic_queries"]


@dataclass(eq=False)
class SyntheticDatabase:
    phase: np.ndarray  # (F,) cycles
    frequency: np.ndarray  # (F,) Hz
    amplitude: np.ndarray  # (F, L, 2)
    code: np.ndarray  # (F,) int
    manifold: np.ndarray  # (F, L)
    pose: np.ndarray  # (F, D)
    clip_starts: np.ndarray  # (C,)
    clip_lengths: np.ndarray  # (C,)
    fps: float
    codebook: np.ndarray  # (K, L, 2)


def _smooth_noise(rng: np.random.Generator, n: int, fps: float, period_s: float) -> np.ndarray:
    """Sum of a few random sinusoids with periods around period_s, unit-ish scale."""
    t = np.arange(n) / fps
    out = np.zeros(n)
    for _ in range(3):
        period = period_s * rng.uniform(0.5, 2.0)
        out += np.sin(2 * np.pi * t / period + rng.uniform(0, 2 * np.pi))
    return out / np.sqrt(1.5)


def synthetic_database(
    n_frames: int = 86_634,
    *,
    fps: float = 60.0,
    latent: int = 10,
    pose_dims: int = 63,
    codes: int = 32,
    mirror: bool = True,
    pose: str = "phase",
    clip_seconds: tuple[float, float] = (8.0, 60.0),
    hz: tuple[float, float] = (0.6, 3.2),
    seed: int = 0,
) -> SyntheticDatabase:
    """n_frames before mirroring; the result has 2 * n_frames frames with ``mirror``."""
    rng = np.random.default_rng(seed)
    codebook = rng.normal(size=(codes, latent, 2)) / np.sqrt(2)  # (K, L, 2)
    mirror_code = rng.permutation(codes)
    joint_perm = rng.permutation(pose_dims)
    joint_sign = rng.choice([-1.0, 1.0], size=pose_dims)
    rank = 16
    decay = 0.8 ** np.arange(rank)  # spectrum of the pose's principal axes
    pose_axes = np.linalg.qr(rng.normal(size=(pose_dims, rank)))[0] * np.sqrt(pose_dims)
    pose_gain = rng.normal(size=(codes, rank, 5)) * decay[None, :, None] / np.sqrt(5)

    lengths = []
    total = 0
    lo, hi = (int(s * fps) for s in clip_seconds)
    while total < n_frames:
        n = min(int(rng.integers(lo, hi + 1)), n_frames - total)
        lengths.append(n)
        total += n

    phase, freq, code, clip_pose = [], [], [], []
    for n in lengths:
        log_f = rng.uniform(np.log(hz[0]), np.log(hz[1])) + 0.15 * _smooth_noise(rng, n, fps, 8.0)
        f = np.exp(log_f)
        ph = rng.uniform() + np.concatenate([[0.0], np.cumsum(f[:-1] / fps)])
        ph = ph + 0.003 * rng.normal(size=n)
        c = np.empty(n, dtype=np.int64)
        i = 0
        while i < n:
            seg = int(rng.uniform(1.5, 8.0) * fps)
            c[i : i + seg] = rng.integers(codes)
            i += seg
        phase.append(ph % 1.0)
        freq.append(f)
        code.append(c)
        clip_pose.append(rng.normal(size=rank) * decay * 0.3)

    def _clip_pose(ph: np.ndarray, c: np.ndarray, offset: np.ndarray) -> np.ndarray:
        if pose == "random":
            return rng.normal(size=(ph.size, pose_dims))
        a = 2 * np.pi * ph
        h = np.stack([np.cos(a), np.sin(a), np.cos(2 * a), np.sin(2 * a), np.ones_like(a)], 1)
        latent = np.einsum("nrh,nh->nr", pose_gain[c], h) + offset  # (n, rank)
        latent += 0.05 * decay * rng.normal(size=latent.shape)
        return latent @ pose_axes.T + 0.12 * rng.normal(size=(ph.size, pose_dims))

    poses = [_clip_pose(p, c, o) for p, c, o in zip(phase, code, clip_pose)]
    if mirror:
        phase += [(p + 0.5) % 1.0 for p in phase]
        freq += [f.copy() for f in freq]
        code += [mirror_code[c] for c in code]
        poses += [j[:, joint_perm] * joint_sign for j in poses]
        lengths = lengths + lengths

    pose_a = np.concatenate(poses)
    pose_a = (pose_a - pose_a.mean(0)) / pose_a.std(0)  # normalised per channel, like J
    phase_a = np.concatenate(phase)
    code_a = np.concatenate(code)
    amplitude = codebook[code_a]
    lengths_a = np.asarray(lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths_a)[:-1]]).astype(np.int64)
    return SyntheticDatabase(
        phase=phase_a,
        frequency=np.concatenate(freq),
        amplitude=amplitude,
        code=code_a,
        manifold=manifold_point(phase_a, amplitude),
        pose=pose_a.astype(np.float32),
        clip_starts=starts,
        clip_lengths=lengths_a,
        fps=fps,
        codebook=codebook,
    )


def synthetic_queries(
    amplitude: np.ndarray,
    frequency: np.ndarray,
    pose: np.ndarray,
    n: int,
    *,
    fps: float,
    config: WindowConfig = WindowConfig(),
    scaled: bool = True,
    seed: int = 0,
    speed: np.ndarray | None = None,
) -> tuple[list[Query], np.ndarray]:
    """Online-style queries: a random frame's amplitude (a codebook entry), a
    uniform phase, that frame's frequency times a factor in [0.8, 1.25], and as
    start pose the J of another random frame.  Works for real arrays too.
    speed (per frame; for windows with a speed coordinate): that frame's speed plus
    a uniform offset in [-0.2, 0.2]."""
    rng = np.random.default_rng(seed)
    a = rng.integers(amplitude.shape[0], size=n)
    b = rng.integers(pose.shape[0], size=n)
    factor = np.exp(rng.uniform(np.log(0.8), np.log(1.25), size=n))
    phi = rng.uniform(size=n)
    s = None if speed is None else np.maximum(0.0, speed[a] + rng.uniform(-0.2, 0.2, size=n))
    queries = [
        query_from_embedding(phi[i], frequency[a[i]] * factor[i], amplitude[a[i]], fps, config,
                             scaled=scaled, speed=None if s is None else s[i])
        for i in range(n)
    ]
    return queries, np.asarray(pose[b], dtype=np.float64)
