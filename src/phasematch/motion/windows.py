"""Windows of frames centred on pivots, cut from a character's clips laid end to end.

A character's clips are concatenated into per-frame rows (N, C) with a clip table (starts,
lengths), like a motion-matching database; a window of T frames (T odd) centred on global
frame p holds rows p - T//2 .. p + T//2, frames past its clip's edge repeating the edge
frame, transposed to the encoder's layout (B, C, T). One fancy-indexing operation a batch.
"""

from __future__ import annotations

import numpy as np


def window_frames(fps: float, window_seconds: float = 1.0) -> int:
    """T = round(fps * seconds) + 1: 61 frames at 60 fps, 31 at 30 fps (centred on a pivot)."""
    return round(fps * window_seconds) + 1


def start_frames(lengths: np.ndarray) -> np.ndarray:
    """(n_clips,) the first global frame of each clip, clips laid end to end."""
    return np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)


def frame_clips(starts: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(N,) the clip index of every frame."""
    return np.repeat(np.arange(len(starts)), lengths)


def interior_pivots(starts: np.ndarray, lengths: np.ndarray, window: int,
                    clips: np.ndarray | None = None) -> np.ndarray:
    """Global indices of pivots whose whole window lies inside their clip (of `clips`, or
    of every clip)."""
    half = window // 2
    clips = np.arange(len(starts)) if clips is None else clips
    parts = [np.arange(starts[c] + half, starts[c] + lengths[c] - half) for c in clips]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def cut_windows(rows: np.ndarray, starts: np.ndarray, lengths: np.ndarray, pivots: np.ndarray,
                window: int, frame_clip: np.ndarray | None = None) -> np.ndarray:
    """(B, C, T) windows of rows (N, C) centred on global frame indices; frames past a clip
    edge repeat it. frame_clip: `frame_clips(starts, lengths)`, when the caller keeps one."""
    half = window // 2
    frame_clip = frame_clips(starts, lengths) if frame_clip is None else frame_clip
    c = frame_clip[pivots]
    start, length = starts[c], lengths[c]
    local = pivots - start
    offsets = np.arange(-half, half + 1)
    idx = start[:, None] + np.clip(local[:, None] + offsets[None, :], 0, length[:, None] - 1)
    return np.ascontiguousarray(rows[idx].transpose(0, 2, 1))  # (B, C, T)


__all__ = ["cut_windows", "frame_clips", "interior_pivots", "start_frames", "window_frames"]
