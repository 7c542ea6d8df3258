"""Control windows: the phase manifold over the next cycle (or fixed span).

A window is P resampled at N evenly spaced times over one cycle (frequency
scaling) or over a fixed duration T0 (no frequency scaling), flattened to
N*L values.  Vectors are stored multiplied by sqrt(reference_samples / N), so
that their squared L2 distance is the paper's 60-sample sum whatever N is:
N only changes how accurately the sum over a cycle is sampled, never the
weight of the phase term against the pose and frequency terms.

Database windows and offline query windows follow Algorithm 1 (P of the
actual coming frames, linear interpolation between frames); online query
windows extrapolate one embedding, P(phi + s), assuming constant A and f.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "Query",
    "WindowConfig",
    "Windows",
    "build_windows",
    "frequency_clamp",
    "manifold_point",
    "query_from_embedding",
    "query_from_sequence",
]


@dataclass(frozen=True)
class WindowConfig:
    """How windows are sampled.

    N = 16 per cycle: against N = 60 (the paper), oracle answers on a synthetic
    database cost at most 0.7 % more at the 99th percentile with a start pose
    (N = 8: 16 %, 12: 5 %, 24: 0.2 %); without one, where the phase term is
    small, 8 % (N = 12: 300 %, 32: 7 %: code changes inside a cycle, not N,
    bound it).  A fixed 1 s window holds up to 4 cycles, so it takes 32
    (p99 excess 0.4 % with a pose, 3 % without; 16: 5 % and 46 %).
    """

    samples: int = 16  # N, points per cycle window (frequency scaling)
    fixed_samples: int = 32  # points per fixed window (T0 holds up to ~4 cycles)
    reference_samples: int = 60  # the phase term is scaled to a sum over this many samples
    min_hz: float = 0.25  # frequencies are clamped to [min_hz, max_hz] everywhere
    max_hz: float = 8.0
    cycle_ratio_cap: float = 1.5  # within a cycle from k, f is clamped to f_k / cap .. f_k * cap
    fixed_seconds: float = 1.0  # T0 of the no-frequency-scaling mode
    # lambda_speed, not in the paper (0: off, the paper's cost): every window ends with
    # sqrt(speed_weight) * s, s = log(1 + root speed in leg lengths per second) over the
    # frame's 1 s window (motion.features.body_speed), so the squared L2 between windows
    # adds speed_weight * (s_i - s_k)^2 to the cost: the played motion's speed, measured
    # in body sizes, follows the query's. It is a coordinate of the vectors, so the oracle
    # and the index take it as they are.
    speed_weight: float = 0.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.speed_weight) and self.speed_weight >= 0):
            raise ValueError(f"speed_weight must be a finite number >= 0, got {self.speed_weight!r}")

    def count(self, scaled: bool) -> int:
        return self.samples if scaled else self.fixed_samples

    def speed_coordinate(self, speed) -> np.ndarray | None:
        """sqrt(speed_weight) * speed, float32 (None without a speed term)."""
        if self.speed_weight == 0:
            return None
        if speed is None:
            raise ValueError("these windows carry a speed coordinate (speed_weight "
                             f"{self.speed_weight:g}): the query needs its speed")
        return (np.sqrt(self.speed_weight) * np.asarray(speed, dtype=np.float64)).astype(np.float32)

    def scale(self, scaled: bool) -> float:
        """Factor on P so that squared L2 over the window is a reference_samples sum."""
        return float(np.sqrt(self.reference_samples / self.count(scaled)))


@dataclass(eq=False)
class Windows:
    """Per-frame windows of one mode (parallel arrays over database frames)."""

    vectors: np.ndarray  # (F, N*L [+ 1]) float32, scaled by WindowConfig.scale(scaled); the
    # last column is the speed coordinate when WindowConfig.speed_weight > 0
    frames: np.ndarray  # (F,) float64, window length in frames (L_k, or T0 * fps)
    valid: np.ndarray  # (F,) bool, window ends inside its clip
    scaled: bool  # True: frequency-scaled cycle windows; False: fixed T0 windows


@dataclass(eq=False)
class Query:
    """The control of one query frame i."""

    window: np.ndarray  # (N*L,) float32, same scaling as Windows.vectors
    frequency: float  # f_i, Hz, clamped
    frames: float  # L_i in query frames (cycle, or T0 * fps_query)
    scaled: bool
    extrapolated: bool = False  # True: built from one embedding, not from coming frames
    side: float | None = None  # the source's counting-foot stride phase now (cost.py's side term)


def manifold_point(phase: np.ndarray, amplitude: np.ndarray) -> np.ndarray:
    """P = A0 cos(2 pi phi) + A1 sin(2 pi phi); phase (...,), amplitude (..., L, 2) -> (..., L)."""
    a = 2 * np.pi * np.asarray(phase, dtype=np.float64)[..., None]
    amp = np.asarray(amplitude, dtype=np.float64)
    return amp[..., 0] * np.cos(a) + amp[..., 1] * np.sin(a)


def frequency_clamp(frequency, config: WindowConfig = WindowConfig()):
    return np.clip(np.asarray(frequency, dtype=np.float64), config.min_hz, config.max_hz)


def _clip_last(clip_starts: np.ndarray, clip_lengths: np.ndarray, n_frames: int) -> np.ndarray:
    """(F,) index of the last frame of each frame's clip."""
    starts = np.asarray(clip_starts, dtype=np.int64)
    lengths = np.asarray(clip_lengths, dtype=np.int64)
    if starts.size == 0 or lengths.sum() != n_frames or (lengths <= 0).any():
        raise ValueError("clip table must cover all frames with positive lengths")
    if not np.array_equal(starts, np.concatenate([[0], np.cumsum(lengths)[:-1]])):
        raise ValueError("clips must be concatenated in order")
    return np.repeat(starts + lengths - 1, lengths)


def _cycle_frames(freq: np.ndarray, last: np.ndarray, starts: np.ndarray, fps: float,
                  cap: float) -> np.ndarray:
    """Fractional frames until the phase, advancing f'_{k+m} / fps per frame, reaches 1 cycle.

    freq is already clamped to [min_hz, max_hz]; f' is also held within
    [f_k / cap, f_k * cap]; past the clip's last frame its frequency is held.
    """
    fk = freq[starts]
    lo, hi = fk / cap, fk * cap
    out = np.empty(starts.size)
    acc = np.zeros(starts.size)
    todo = np.arange(starts.size)
    m = 0
    while todo.size:
        idx = np.minimum(starts[todo] + m, last[starts[todo]])
        step = np.clip(freq[idx], lo[todo], hi[todo]) / fps
        done = acc[todo] + step >= 1.0
        t = todo[done]
        out[t] = m + (1.0 - acc[t]) / step[done]
        keep = todo[~done]
        acc[keep] += step[~done]
        todo = keep
        m += 1
    return out


def _sample(manifold: np.ndarray, last: np.ndarray, starts: np.ndarray, frames: np.ndarray,
            n: int, scale: float) -> np.ndarray:
    """P at starts + frames * j / n (j < n), linear between frames -> (S, n*L) float32."""
    t = starts[:, None] + frames[:, None] * (np.arange(n) / n)[None, :]  # (S, n)
    i0 = np.floor(t).astype(np.int64)
    w = (t - i0)[..., None]
    lim = last[starts][:, None]
    i1 = np.minimum(i0 + 1, lim)
    i0 = np.minimum(i0, lim)
    p = manifold[i0] * (1.0 - w) + manifold[i1] * w  # (S, n, L)
    return (p * scale).reshape(starts.size, -1).astype(np.float32)


def build_windows(
    manifold: np.ndarray,
    frequency: np.ndarray,
    clip_starts: np.ndarray,
    clip_lengths: np.ndarray,
    fps: float,
    config: WindowConfig = WindowConfig(),
    *,
    speed: np.ndarray | None = None,
    chunk: int = 4_096,
) -> tuple[Windows, Windows]:
    """Windows of every frame for both modes: (frequency-scaled, fixed-length).

    manifold (F, L) and frequency (F,) over all clips concatenated; a window
    is valid when its span k .. k + L_k ends at or before its clip's last frame.
    speed (F,): each frame's body speed, needed when config.speed_weight > 0.
    chunk: frames sampled at once (the dog database's windows took 5.6 s in chunks of
    32,768 frames, whose float64 temporaries are 80 MB each, and 0.8 s in chunks of 4,096).
    """
    manifold = np.asarray(manifold, dtype=np.float64)
    n_frames, latent = manifold.shape
    last = _clip_last(clip_starts, clip_lengths, n_frames)
    freq = frequency_clamp(frequency, config)
    extra = config.speed_coordinate(speed)
    if extra is not None and extra.shape != (n_frames,):
        raise ValueError(f"speed has shape {extra.shape}, expected ({n_frames},)")
    out = {}
    for scaled in (True, False):
        n = config.count(scaled)
        vectors = np.empty((n_frames, n * latent + (extra is not None)), dtype=np.float32)
        frames = np.empty(n_frames)
        for s in range(0, n_frames, chunk):
            starts = np.arange(s, min(s + chunk, n_frames))
            if scaled:
                fr = _cycle_frames(freq, last, starts, fps, config.cycle_ratio_cap)
            else:
                fr = np.full(starts.size, config.fixed_seconds * fps)
            frames[starts] = fr
            vectors[starts, : n * latent] = _sample(manifold, last, starts, fr, n,
                                                    config.scale(scaled))
        if extra is not None:
            vectors[:, -1] = extra
        valid = np.arange(n_frames) + frames <= last
        out[scaled] = Windows(vectors=vectors, frames=frames, valid=valid, scaled=scaled)
    return out[True], out[False]


def _with_speed(window: np.ndarray, speed, config: WindowConfig) -> np.ndarray:
    extra = config.speed_coordinate(speed)
    return window if extra is None else np.append(window, extra.reshape(1))


def query_from_embedding(
    phase: float,
    frequency: float,
    amplitude: np.ndarray,
    fps: float,
    config: WindowConfig = WindowConfig(),
    *,
    scaled: bool = True,
    speed: float | None = None,
) -> Query:
    """Online control from one embedding (phase now, f, A (L, 2)) at the query's fps.

    Scaled: P(phi + s), s = j / N over one cycle, L_i = fps / f.
    Fixed: P(phi + f T0 s), L_i = T0 * fps.
    speed: the query's body speed (see WindowConfig.speed_weight), when the windows
    carry one.
    """
    f = min(max(float(frequency), config.min_hz), config.max_hz)  # frequency_clamp, on a float
    n = config.count(scaled)
    span = 1.0 if scaled else f * config.fixed_seconds
    a = _sample_steps(n) * span  # (the server builds a query per request: few numpy calls)
    a += phase
    a *= 2 * np.pi
    amp = np.asarray(amplitude, dtype=np.float64)
    # manifold_point of every sample, (N, L), without broadcasting A to (N, L, 2)
    p = np.multiply.outer(np.cos(a), amp[:, 0])
    p += np.multiply.outer(np.sin(a), amp[:, 1])
    p *= config.scale(scaled)
    frames = fps / f if scaled else config.fixed_seconds * fps
    extra = config.speed_coordinate(speed)
    window = np.empty(p.size + (extra is not None), dtype=np.float32)
    window[: p.size] = p.reshape(-1)
    if extra is not None:
        window[-1] = extra
    return Query(window=window, frequency=f, frames=float(frames), scaled=scaled, extrapolated=True)


_STEPS: dict[int, np.ndarray] = {}


def _sample_steps(n: int) -> np.ndarray:
    """j / n for j < n (read-only; one array per n)."""
    steps = _STEPS.get(n)
    if steps is None:
        steps = _STEPS[n] = np.arange(n) / n
        steps.flags.writeable = False
    return steps


def query_from_sequence(
    phase: np.ndarray,
    frequency: np.ndarray,
    amplitude: np.ndarray,
    fps: float,
    frame: int,
    config: WindowConfig = WindowConfig(),
    *,
    scaled: bool = True,
    speed: float | None = None,
) -> Query:
    """Offline control at ``frame`` of a query clip embedded with centred windows.

    Exactly a database window of that clip (Algorithm 1); where the span runs
    past the clip's end, the control falls back to extrapolating that frame's
    embedding (``extrapolated=True``).  speed: the body speed at ``frame``, when the
    windows carry one.
    """
    phase = np.asarray(phase, dtype=np.float64)
    n_frames = phase.size
    manifold = manifold_point(phase, amplitude)
    last = np.full(n_frames, n_frames - 1)
    freq = frequency_clamp(frequency, config)
    starts = np.array([frame], dtype=np.int64)
    if scaled:
        fr = _cycle_frames(freq, last, starts, fps, config.cycle_ratio_cap)
    else:
        fr = np.array([config.fixed_seconds * fps])
    if frame + fr[0] > n_frames - 1:
        return query_from_embedding(phase[frame], freq[frame], np.asarray(amplitude)[frame], fps,
                                    config, scaled=scaled, speed=speed)
    n = config.count(scaled)
    window = _with_speed(_sample(manifold, last, starts, fr, n, config.scale(scaled))[0], speed,
                         config)
    return Query(window=window, frequency=float(freq[frame]), frames=float(fr[0]), scaled=scaled)
