"""Training and embedding data of one character: normalised arrays over all its frames.

Clips are concatenated into parallel arrays (velocities, poses) with a clip table
(starts, lengths), like a motion-matching database. Windows are gathered from
them by index arithmetic, so a batch is one fancy-indexing operation.
"""

from __future__ import annotations

import itertools
import os
from dataclasses import dataclass, field

import numpy as np

from phasematch.motion import BVHError, CharacterData, Normalizer, Skeleton, SkeletonInfo
from phasematch.motion.features import body_speed
from phasematch.motion.footfalls import footfall_times, stepping_feet, strike_times
from phasematch.motion.skeleton import leg_length
from phasematch.motion.windows import (
    cut_windows,
    frame_clips,
    interior_pivots,
    start_frames,
    window_frames,
)


@dataclass
class CharacterArrays:
    name: str
    fps: float
    skeleton: Skeleton
    info: SkeletonInfo
    velocities: np.ndarray  # (N, C) normalised local joint velocities, float32
    poses: np.ndarray  # (N, D) normalised local joint positions, float32
    clip_names: list[str]
    clip_starts: np.ndarray  # (n_clips,)
    clip_lengths: np.ndarray  # (n_clips,)
    mirrored: np.ndarray  # (n_clips,) bool
    labels: list[dict[str, str]]
    velocity_norm: Normalizer
    pose_norm: Normalizer
    window: int  # T
    root_speed: np.ndarray = field(repr=False, default=None)  # (N,) units/s, for evaluation
    # (N,) Hz: the stride rate the feet show around each frame (0 where the body stands still
    # over the window, NaN where it neither steps nor stands still), the target of the
    # training's stride anchor (stride_targets)
    stride: np.ndarray = field(repr=False, default=None)

    @property
    def n_frames(self) -> int:
        return int(self.velocities.shape[0])

    @property
    def n_channels(self) -> int:
        return int(self.velocities.shape[1])

    @property
    def pose_size(self) -> int:
        return int(self.poses.shape[1])

    def frame_clip(self) -> np.ndarray:
        """(N,) the clip index of every frame."""
        return frame_clips(self.clip_starts, self.clip_lengths)

    def body_speed(self) -> np.ndarray:
        """(N,) log(1 + root speed in leg lengths per second) over each frame's window
        (``motion.features.body_speed``): the training's cross-character speed anchor and
        the matching cost's speed coordinate."""
        return body_speed(self.root_speed, leg_length(self.skeleton, self.info), self.window,
                          self.clip_starts, self.clip_lengths)

    def interior_pivots(self, clips: np.ndarray | None = None) -> np.ndarray:
        """Global indices of pivots whose whole window lies inside their clip."""
        return interior_pivots(self.clip_starts, self.clip_lengths, self.window, clips)

    def windows(self, pivots: np.ndarray, *, frame_clip: np.ndarray | None = None,
                source: np.ndarray | None = None) -> np.ndarray:
        """(B, C, T) windows centred on global frame indices; frames past a clip edge repeat it.

        source: per-frame rows to cut from instead of the normalised velocities (N, C).
        """
        rows = self.velocities if source is None else source
        return cut_windows(rows, self.clip_starts, self.clip_lengths, pivots, self.window,
                           frame_clip)


def split_clips(names: list[str], mirrored: np.ndarray, val_fraction: float,
                seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Validation split by source clip (a clip and its mirror stay on one side)."""
    sources = sorted({n.removesuffix("_mirror") for n in names})
    rng = np.random.default_rng(seed)
    n_val = round(val_fraction * len(sources))
    if len(sources) >= 2:
        n_val = min(max(n_val, 1), len(sources) - 1) if val_fraction > 0 else 0
    else:
        n_val = 0
    val_sources = set(rng.permutation(sources)[:n_val].tolist())
    is_val = np.array([n.removesuffix("_mirror") in val_sources for n in names])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def character_arrays(data: CharacterData, *, window_seconds: float = 1.0,
                     velocity_norm: Normalizer | None = None, pose_norm: Normalizer | None = None,
                     fit_clips: np.ndarray | None = None) -> CharacterArrays:
    """Concatenate a character's clips; fit normalisation on `fit_clips` unless given."""
    T = window_frames(data.fps, window_seconds)
    vel = [c.features.velocities.reshape(c.features.n_frames, -1) for c in data.clips]
    pos = [c.features.local_positions.reshape(c.features.n_frames, -1) for c in data.clips]
    fit = np.arange(len(data.clips)) if fit_clips is None else fit_clips
    velocity_norm = velocity_norm or Normalizer.fit([vel[i] for i in fit])
    pose_norm = pose_norm or Normalizer.fit([pos[i] for i in fit])
    lengths = np.array([len(v) for v in vel], dtype=np.int64)
    return CharacterArrays(
        name=data.name,
        fps=data.fps,
        skeleton=data.skeleton,
        info=data.info,
        velocities=velocity_norm.apply(np.concatenate(vel)),
        poses=pose_norm.apply(np.concatenate(pos)),
        clip_names=[c.name for c in data.clips],
        clip_starts=start_frames(lengths),
        clip_lengths=lengths,
        mirrored=np.array([c.mirrored for c in data.clips]),
        labels=[c.labels for c in data.clips],
        velocity_norm=velocity_norm,
        pose_norm=pose_norm,
        window=T,
        root_speed=np.concatenate([c.features.root_speed for c in data.clips]),
        stride=np.concatenate([stride_targets(c.features, data.info, data.skeleton, T)
                               for c in data.clips]),
    )


# A body stands still where no joint (the root included) moves faster than this, in leg
# lengths per second: the dog's frames whose root moves under 5 cm/s have a fastest joint
# at a median of 0.10 (breathing, capture noise), three in four under 0.25; a wagging tail
# or a turning head moves faster, and keeps its cycle.
STILL_SPEED = 0.25


def stride_targets(features, info, skeleton, window: int, max_seconds: float = 2.5
                   ) -> np.ndarray:
    """(F,) Hz: per frame, 1 / the interval between the counting foot's strikes around it
    (motion.footfalls: a quadruped's hind foot, a biped's foot); 0 where the body stands
    still over the whole window centred on the frame (window frames; still_frames), and NaN
    elsewhere: before the first strike, after the last and inside intervals longer than
    max_seconds (pauses, not strides)."""
    size = leg_length(skeleton, info)
    one, _ = stepping_feet(features.local_positions, info)
    times = strike_times(features.foot_heights[:, one], features.foot_speeds[:, one],
                         features.fps, size=size)
    out = np.full(features.n_frames, np.nan)
    for a, b in itertools.pairwise(times):
        if b - a <= max_seconds:
            out[int(np.ceil(a * features.fps)):int(np.floor(b * features.fps)) + 1] = 1.0 / (b - a)
    out[still_windows(still_frames(features, size), window)] = 0.0
    return out


def still_frames(features, size: float) -> np.ndarray:
    """(F,) bool: frames where neither the root nor any joint moves faster than STILL_SPEED
    leg lengths (size) per second."""
    fastest = np.maximum(features.root_speed, np.linalg.norm(features.velocities, axis=-1).max(1))
    return fastest < STILL_SPEED * size


def still_windows(still: np.ndarray, window: int) -> np.ndarray:
    """(F,) bool: frames whose window (window frames centred on it, cut at the clip's ends)
    is still throughout."""
    half = window // 2
    moving = np.concatenate([[0], np.cumsum(~still)])
    k = np.arange(still.size)
    lo, hi = np.maximum(k - half, 0), np.minimum(k + half + 1, still.size)
    return moving[hi] - moving[lo] == 0


def database_footfalls(data: CharacterData, clip_starts: np.ndarray) -> np.ndarray:
    """(S, 2) float64, by frame: the database frame (fractional, clips laid end to end at
    clip_starts) and the foot (index into info.feet) of every footfall of the pair that
    counts (motion.footfalls: a biped's two feet, a quadruped's two hind feet)."""
    size = leg_length(data.skeleton, data.info)
    rows = [np.zeros((0, 2))]
    for clip, start in zip(data.clips, clip_starts):
        for foot, times in footfall_times(clip.features, data.info, size).items():
            rows.append(np.column_stack([start + times * clip.features.fps,
                                         np.full(len(times), float(foot))]))
    out = np.concatenate(rows)
    return out[np.argsort(out[:, 0], kind="stable")]


def load_character(name: str, folder: str | os.PathLike, *, mirror: bool = True,
                   window_seconds: float = 1.0, on_error: str = "raise") -> CharacterData:
    """Read a character's folder and check that it can make training windows."""
    data = CharacterData.load(name, folder, mirror=mirror, on_error=on_error)
    T = window_frames(data.fps, window_seconds)
    long_enough = [c for c in data.clips if c.features.n_frames >= T]
    if not long_enough:
        longest = max(c.features.n_frames for c in data.clips)
        raise BVHError(folder, None, f"no clip is at least one window long ({T} frames at "
                       f"{data.fps:g} fps; the longest has {longest})")
    return data
