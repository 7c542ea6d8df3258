"""Footfall frequency of a clip: foot contacts from height and speed, then the period.

One cycle = one full stride of one foot (strike to strike of the same foot), for a
biped and a quadruped alike, so human and dog cadences compare like with like.
"""

from __future__ import annotations

import numpy as np

MIN_HZ = 0.4
MAX_HZ = 6.0


def foot_contacts(heights: np.ndarray, speeds: np.ndarray, *, height_fraction: float = 0.35,
                  speed_fraction: float = 0.35) -> np.ndarray:
    """(F, n_feet) heights and speeds -> (F, n_feet) bool contacts.

    Thresholds are relative to each foot within the signal: a foot is on the ground
    when it is in the lowest `height_fraction` of its height range (5th to 95th
    percentile) and slower than `speed_fraction` of its 95th-percentile speed.
    """
    h = np.asarray(heights, dtype=np.float64)
    s = np.asarray(speeds, dtype=np.float64)
    lo, hi = np.percentile(h, 5, axis=0), np.percentile(h, 95, axis=0)
    s_hi = np.percentile(s, 95, axis=0)
    return (h <= lo + height_fraction * np.maximum(hi - lo, 1e-9)) & (s <= speed_fraction * s_hi)


def _autocorrelation(x: np.ndarray) -> np.ndarray:
    """Unbiased, normalised autocorrelation of each column (lags 0..F-1), via FFT."""
    x = x - x.mean(axis=0, keepdims=True)
    n = len(x)
    size = 1 << int(np.ceil(np.log2(2 * n)))
    spec = np.fft.rfft(x, size, axis=0)
    ac = np.fft.irfft(spec * np.conj(spec), size, axis=0)[:n]
    ac /= (n - np.arange(n))[:, None]
    return ac / np.maximum(ac[:1], 1e-12)


def footfall_frequency(heights: np.ndarray, speeds: np.ndarray, fps: float, *,
                       size: float | None = None, min_hz: float = MIN_HZ, max_hz: float = MAX_HZ,
                       min_strength: float = 0.3, min_speed: float = 0.75) -> float | None:
    """Cycles per second of a stretch of motion from its feet, or None where it is not periodic.

    heights, speeds: (F, n_feet) foot heights above the ground and global foot speeds
    (`compute_features`). The contacts of every foot are detected (`foot_contacts`),
    their mean-free signals autocorrelated and the autocorrelations averaged over the
    feet; the period is the first lag in 1/max_hz .. min(1/min_hz, 0.6 F / fps)
    whose autocorrelation is a local maximum within 85 % of the best such peak,
    refined by a parabola through its neighbours. All feet share one cycle, so the
    average reinforces it. None where the best peak is under `min_strength`, the
    feet hardly move (95th-percentile foot speed of the fastest foot under
    `min_speed` body sizes per second, `size` being the leg length, `leg_length`;
    skipped when size is None), or no foot ever lifts.
    """
    h = np.asarray(heights, dtype=np.float64)
    s = np.asarray(speeds, dtype=np.float64)
    if h.ndim == 1:
        h, s = h[:, None], s[:, None]
    n = len(h)
    lag_min = max(2, int(np.floor(fps / max_hz)))
    lag_max = min(int(np.ceil(fps / min_hz)), int(0.6 * n))
    if lag_max <= lag_min + 1:
        return None
    if size is not None and np.percentile(s, 95, axis=0).max() < min_speed * size:
        return None
    contact = foot_contacts(h, s).astype(np.float64)
    moving = contact.std(axis=0) > 1e-6  # a foot always down (or always up) says nothing
    if not moving.any():
        return None
    ac = _autocorrelation(contact[:, moving]).mean(axis=1)
    lags = np.arange(lag_min, lag_max + 1)
    seg = ac[lag_min - 1:lag_max + 2]
    peaks = lags[(seg[1:-1] >= seg[:-2]) & (seg[1:-1] > seg[2:])]
    if len(peaks) == 0:
        return None
    best = ac[peaks].max()
    if best < min_strength:
        return None
    lag = int(peaks[np.argmax(ac[peaks] >= 0.85 * best)])
    a, b, c = ac[lag - 1], ac[lag], ac[lag + 1]
    denom = a - 2 * b + c
    shift = 0.5 * (a - c) / denom if abs(denom) > 1e-12 else 0.0
    return float(fps / (lag + np.clip(shift, -0.5, 0.5)))


def cadence_windows(n_frames: int, fps: float, *, window_seconds: float = 4.0,
                    hop_seconds: float = 1.0, min_seconds: float = 1.5) -> list[tuple[int, int]]:
    """(start, stop) frame ranges for windowed cadence: the whole clip where it is short."""
    win = round(window_seconds * fps)
    if n_frames < min_seconds * fps:
        return []
    if n_frames <= win:
        return [(0, n_frames)]
    hop = max(1, round(hop_seconds * fps))
    starts = list(range(0, n_frames - win + 1, hop))
    if starts[-1] + win < n_frames:
        starts.append(n_frames - win)
    return [(a, a + win) for a in starts]


def cadence_track(heights: np.ndarray, speeds: np.ndarray, fps: float, *, size: float | None = None,
                  windows: list[tuple[int, int]] | None = None, **kwargs) -> list[float | None]:
    """footfall_frequency over each window (default `cadence_windows`)."""
    windows = cadence_windows(len(heights), fps) if windows is None else windows
    return [footfall_frequency(heights[a:b], speeds[a:b], fps, size=size, **kwargs) for a, b in windows]


