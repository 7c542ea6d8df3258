"""The matching cost (DESIGN section 3) and its brute-force numpy oracle.

cost_k = ||P_i - Q_k||^2 + min(lambda_pose ||J_start - J_k||^2, max_pose_cost)
         + lambda_frequency * max(f_i / f_k, f_k / f_i)
over valid windows k with max(f_i / f_k, f_k / f_i) <= max_frequency_ratio.
When no valid window is within that ratio, the answer is never empty: it is the least-cost
window without the ratio filter (``widened_search``), flagged ``widened`` with the ratio it
needed (``widened_ratio``).
Without a start pose the pose term is 0; without frequency scaling the
windows are fixed-length and there is neither a frequency term nor an
exclusion.  Ties go to the lowest frame index.  Not in the paper, off by default:
+ lambda_speed (s_i - s_k)^2 on body speeds, a coordinate of the windows themselves
(WindowConfig.speed_weight), reported apart from the phase term.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .windows import Query, WindowConfig, Windows, build_windows, frequency_clamp

__all__ = [
    "Match",
    "MatchConfig",
    "MatchDatabase",
    "build_database",
    "cost_rows",
    "cost_terms",
    "match_playback",
    "oracle_search",
    "widened_search",
]


@dataclass(frozen=True)
class MatchConfig:
    lambda_pose: float = 0.5  # lambda1
    lambda_frequency: float = 1.0  # lambda2
    max_frequency_ratio: float = 1.5
    # The start-pose term's bound (None: unbounded, the paper's cost).  Unbounded, a start
    # pose far from every other clip's (a lying dog) makes every way out of its clip dearer
    # than staying, whatever the phase term says: the stream is trapped.  Bounded, a window
    # pays at most max_pose_cost for leaving the pose behind, so the phase decides once it
    # climbs by more than that.  The optimum is the better of the pose search and the
    # pose-free search plus the bound (min over k of min(a_k, b_k) = min(min a, min b)),
    # which keeps the index exact with the indices it has (index.py).
    max_pose_cost: float | None = None

    def __post_init__(self) -> None:
        for name in ("lambda_pose", "lambda_frequency"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.max_pose_cost is not None and not (np.isfinite(self.max_pose_cost)
                                                   and self.max_pose_cost >= 0):
            raise ValueError(f"max_pose_cost must be a finite number >= 0 or None, got "
                             f"{self.max_pose_cost!r}")
        # > 1: at exactly 1 only windows of the query's own frequency are eligible, and the
        # index's id range (a relative 1e-9 wide) no longer bounds the oracle's set
        if not (np.isfinite(self.max_frequency_ratio) and self.max_frequency_ratio > 1):
            raise ValueError(f"max_frequency_ratio must be a finite number above 1, got "
                             f"{self.max_frequency_ratio!r}")


@dataclass(eq=False)
class MatchDatabase:
    """One target character's windows and per-frame arrays (parallel over frames)."""

    cycle: Windows  # frequency-scaled windows
    fixed: Windows  # fixed-length windows
    frequency: np.ndarray  # (F,) float64, Hz, clamped
    pose: np.ndarray  # (F, D) float32, J
    clip_starts: np.ndarray  # (C,) int64
    clip_lengths: np.ndarray  # (C,) int64
    fps: float
    window_config: WindowConfig
    _norms: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def windows(self, scaled: bool) -> Windows:
        return self.cycle if scaled else self.fixed

    def norms(self, name: str, chunk: int = 65_536) -> np.ndarray:
        """Cached squared row norms, float64, of "cycle", "fixed" or "pose"."""
        if name not in self._norms:
            rows = self.pose if name == "pose" else self.windows(name == "cycle").vectors
            out = np.empty(rows.shape[0])
            for s in range(0, out.size, chunk):
                out[s : s + chunk] = np.square(rows[s : s + chunk].astype(np.float64)).sum(1)
            self._norms[name] = out
        return self._norms[name]


@dataclass(eq=False)
class Match:
    frame: int  # k, database frame where the window starts
    cost: float
    phase_cost: float
    pose_cost: float
    frequency_cost: float
    rate: float  # L_k / L_i, database frames per output frame
    cycle_frames: float  # L_k
    query_frames: float  # L_i
    frames: np.ndarray  # (round(L_i),) fractional database frames to play, k .. < k + L_k
    speed_cost: float = 0.0  # lambda_speed (s_i - s_k)^2, not part of phase_cost
    # True: no window was within max_frequency_ratio, so this is the least-cost window of
    # all (widened_search); widened_ratio is its max(f_i / f_k, f_k / f_i), the cap it needed
    widened: bool = False
    widened_ratio: float | None = None


def build_database(
    manifold: np.ndarray,
    frequency: np.ndarray,
    pose: np.ndarray,
    clip_starts: np.ndarray,
    clip_lengths: np.ndarray,
    fps: float,
    config: WindowConfig = WindowConfig(),
    *,
    speed: np.ndarray | None = None,
) -> MatchDatabase:
    """speed (F,): body speeds, needed when config.speed_weight > 0 (see build_windows)."""
    cycle, fixed = build_windows(manifold, frequency, clip_starts, clip_lengths, fps, config,
                                 speed=speed)
    return MatchDatabase(
        cycle=cycle,
        fixed=fixed,
        frequency=frequency_clamp(frequency, config),
        pose=np.ascontiguousarray(pose, dtype=np.float32),
        clip_starts=np.asarray(clip_starts, dtype=np.int64),
        clip_lengths=np.asarray(clip_lengths, dtype=np.int64),
        fps=float(fps),
        window_config=config,
    )


def cost_terms(
    query: Query,
    start_pose: np.ndarray | None,
    vectors: np.ndarray,
    poses: np.ndarray,
    frequency: np.ndarray,
    config: MatchConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(phase, pose, frequency, eligible) for rows of windows; (n,) each.

    The single definition of the cost: the oracle and the index both call it (or
    `cost_rows`, its form for several queries at once), so one frame gets bit-identical
    costs from either.
    """
    return cost_rows(query.window, query.frequency, query.scaled, start_pose, vectors, poses,
                     frequency, config)


def cost_rows(
    window: np.ndarray,
    query_frequency,
    scaled: bool,
    start_pose: np.ndarray | None,
    vectors: np.ndarray,
    poses: np.ndarray,
    frequency: np.ndarray,
    config: MatchConfig,
    counts: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """cost_terms with the query's window (D,), or several queries' windows (G, D) with
    counts (G,): the first counts[0] rows against query 0, the next counts[1] against
    query 1, ...; query_frequency () or (G,) and start_pose (J,), (G, J) or None alike.
    The same arithmetic row by row whatever the grouping."""
    phase = _square_distances(vectors, window, counts)
    if start_pose is None:
        pose = np.zeros_like(phase)
    else:
        pose = config.lambda_pose * _square_distances(poses, start_pose, counts)
        if config.max_pose_cost is not None:
            np.minimum(pose, config.max_pose_cost, out=pose)
    if scaled:
        fq = np.asarray(query_frequency, dtype=np.float64)
        if counts is not None:
            fq = np.repeat(fq, counts)
        ratio = np.maximum(fq / frequency, frequency / fq)
        freq = config.lambda_frequency * ratio
        eligible = ratio <= config.max_frequency_ratio
    else:
        freq = np.zeros_like(phase)
        eligible = np.ones(phase.shape, dtype=bool)
    return phase, pose, freq, eligible


def _square_distances(rows: np.ndarray, q, counts: np.ndarray | None) -> np.ndarray:
    """sum((rows - q)^2, axis=1) in float64; q (D,), or (G, D) against groups of counts
    rows. In place on one float64 copy of rows (the server scores a thousand rows a round:
    per-row copies of the queries and temporaries cost more than the arithmetic)."""
    d = rows.astype(np.float64)  # always a copy
    q = np.asarray(q, dtype=np.float64)
    if counts is None:
        d -= q
    elif counts.size and counts[0] > 0 and (counts == counts[0]).all():
        groups = d.reshape(counts.size, int(counts[0]), d.shape[1])  # a view of d
        groups -= q[:, None, :]
    else:
        for g, (start, stop) in enumerate(zip(np.cumsum(counts) - counts, np.cumsum(counts))):
            d[start:stop] -= q[g]
    np.square(d, out=d)
    return d.sum(axis=1)


def match_playback(frame: int, cycle_frames: float, query_frames: float) -> tuple[float, np.ndarray]:
    """Time warp: round(L_i) output frames covering k .. k + L_k at rate L_k / L_i."""
    rate = cycle_frames / query_frames
    count = max(1, round(query_frames))
    return rate, frame + np.arange(count) * rate


def _match_make(database: MatchDatabase, query: Query, frame: int, phase: float, pose: float,
                freq: float) -> Match:
    windows = database.windows(query.scaled)
    cycle_frames = float(windows.frames[frame])
    rate, frames = match_playback(frame, cycle_frames, query.frames)
    speed = 0.0
    if database.window_config.speed_weight > 0:  # the windows' last coordinate
        speed = (float(windows.vectors[frame, -1]) - float(query.window[-1])) ** 2
    return Match(frame=int(frame), cost=phase + pose + freq, phase_cost=phase - speed,
                 pose_cost=pose, frequency_cost=freq, rate=rate, cycle_frames=cycle_frames,
                 query_frames=query.frames, frames=frames, speed_cost=speed)


def _query_check(database: MatchDatabase, query: Query, start_pose) -> None:
    dim = database.windows(query.scaled).vectors.shape[1]
    if query.window.shape != (dim,):
        raise ValueError(f"query window has shape {query.window.shape}, database {dim}")
    if start_pose is not None and np.shape(start_pose) != database.pose.shape[1:]:
        raise ValueError(f"start pose has shape {np.shape(start_pose)}, database "
                         f"{database.pose.shape[1:]}")


def oracle_search(
    database: MatchDatabase,
    query: Query,
    start_pose: np.ndarray | None = None,
    config: MatchConfig = MatchConfig(),
    *,
    screen: bool = True,
    chunk: int = 16_384,
    widen: bool = True,
) -> Match | None:
    """Brute force over all valid windows, chunked.  When no window is eligible:
    widened_search's answer (widen=True), or None (widen=False; also when the mode has no
    valid window at all).

    screen=False evaluates ``cost_terms`` on every row.  screen=True (same
    answer, several times faster) first bounds every row's cost with float32
    dot products, |a|^2 - 2 a.b + |b|^2, whose rounding error is at most
    gamma_n |a| |b| (gamma_n = (n + 2) u, u = 2^-24, any summation order), and
    evaluates ``cost_terms`` only on rows whose lower bound is within the least
    upper bound: the exact optimum and all its ties are among them.
    """
    _query_check(database, query, start_pose)
    windows = database.windows(query.scaled)
    if not screen:
        best = (np.inf, -1, 0.0, 0.0, 0.0)
        for s in range(0, windows.valid.size, chunk):
            rows = slice(s, s + chunk)
            phase, pose, freq, eligible = cost_terms(query, start_pose, windows.vectors[rows],
                                                     database.pose[rows],
                                                     database.frequency[rows], config)
            cost = phase + pose + freq
            cost[~(eligible & windows.valid[rows])] = np.inf
            i = int(np.argmin(cost))
            if cost[i] < best[0]:
                best = (cost[i], s + i, phase[i], pose[i], freq[i])
        if best[1] < 0:
            return widened_search(database, query, start_pose, config) if widen else None
        return _match_make(database, query, best[1], *best[2:])

    u = 2.0**-24
    q32 = query.window
    q64 = q32.astype(np.float64)
    qq = float(q64 @ q64)
    gam_q = (q32.size + 2) * u * 1.01
    v_norms = database.norms("cycle" if query.scaled else "fixed")
    if start_pose is not None:
        j64 = np.asarray(start_pose, dtype=np.float64)
        j32 = j64.astype(np.float32)
        jj = float(j64 @ j64)
        gam_j = (j32.size + 2) * u * 1.01
        p_norms = database.norms("pose")
    upper = np.inf
    keep_rows, keep_lower = [], []
    for s in range(0, windows.valid.size, chunk):
        rows = slice(s, s + chunk)
        vn = v_norms[rows]
        approx = vn - 2.0 * (windows.vectors[rows] @ q32).astype(np.float64) + qq
        err = 2.0 * gam_q * np.sqrt(vn * qq) + 1e-12 * (vn + qq)
        lo, hi = approx - err, approx + err
        if start_pose is not None:
            pn = p_norms[rows]
            pose = pn - 2.0 * (database.pose[rows] @ j32).astype(np.float64) + jj
            pose *= config.lambda_pose
            perr = config.lambda_pose * (2.0 * gam_j * np.sqrt(pn * jj) + 1e-12 * (pn + jj))
            cap = np.inf if config.max_pose_cost is None else config.max_pose_cost
            lo += np.minimum(pose - perr, cap)  # the bound is monotone: bounds stay bounds
            hi += np.minimum(pose + perr, cap)
        ok = windows.valid[rows].copy()
        if query.scaled:
            f = database.frequency[rows]
            ratio = np.maximum(query.frequency / f, f / query.frequency)
            lo += config.lambda_frequency * ratio
            hi += config.lambda_frequency * ratio
            ok &= ratio <= config.max_frequency_ratio
        lower = np.where(ok, lo, np.inf)
        upper = min(upper, float(np.min(np.where(ok, hi, np.inf), initial=np.inf)))
        pick = np.flatnonzero(lower <= upper)
        keep_rows.append(s + pick)
        keep_lower.append(lower[pick])
    frames = np.concatenate(keep_rows)[np.concatenate(keep_lower) <= upper]
    if frames.size == 0:
        return widened_search(database, query, start_pose, config) if widen else None
    phase, pose, freq, eligible = cost_terms(query, start_pose, windows.vectors[frames],
                                             database.pose[frames], database.frequency[frames],
                                             config)
    cost = phase + pose + freq
    cost[~eligible] = np.inf
    i = int(np.lexsort((frames, cost))[0])
    if not np.isfinite(cost[i]):
        return widened_search(database, query, start_pose, config) if widen else None
    return _match_make(database, query, int(frames[i]), phase[i], pose[i], freq[i])


def widened_config(database: MatchDatabase, query: Query, config: MatchConfig
                   ) -> MatchConfig | None:
    """config with its frequency-ratio cap widened to admit every valid window of the
    query's mode (None when the mode has no valid window at all, or does not filter)."""
    windows = database.windows(query.scaled)
    if not query.scaled or not windows.valid.any():
        return None
    f = database.frequency[windows.valid]
    widest = float(np.max(np.maximum(query.frequency / f, f / query.frequency)))
    # (1 + 1e-9): the comparison in cost_rows is <=, in float64 on the same values
    return replace(config, max_frequency_ratio=max(widest * (1 + 1e-9),
                                                   config.max_frequency_ratio))


def widened_search(database: MatchDatabase, query: Query, start_pose: np.ndarray | None = None,
                   config: MatchConfig = MatchConfig()) -> Match | None:
    """The least-cost valid window without the frequency-ratio filter, flagged widened: the
    answer when none is within the ratio (the index's too, so both stay equal).  The
    frequency term still counts, so the nearest frequencies win unless the phase or pose
    terms outweigh it.  A brute-force scan: it runs only when the filter leaves nothing."""
    wide = widened_config(database, query, config)
    if wide is None:
        return None
    found = oracle_search(database, query, start_pose, wide, widen=False)
    if found is not None:
        f = float(database.frequency[found.frame])
        found.widened = True
        found.widened_ratio = max(query.frequency / f, f / query.frequency)
    return found
