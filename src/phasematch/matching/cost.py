"""The matching cost (DESIGN section 3): its terms, computed in one place (``cost_rows``).

cost_k = ||P_i - Q_k||^2 + min(lambda_pose ||J_start - J_k||^2, max_pose_cost)
         + lambda_frequency * max(f_i / f_k, f_k / f_i)
over valid windows k with max(f_i / f_k, f_k / f_i) <= max_frequency_ratio.
When no valid window is within that ratio, the answer is never empty: it is the least-cost
window without the ratio filter (oracle.py's ``widened_search``), flagged ``widened`` with
the ratio it needed (``widened_ratio``).
Without a start pose the pose term is 0; without frequency scaling the
windows are fixed-length and there is neither a frequency term nor an
exclusion.  Ties go to the lowest frame index.  Not in the paper, off by default:
+ lambda_speed (s_i - s_k)^2 on body speeds, a coordinate of the windows themselves
(WindowConfig.speed_weight), reported apart from the phase term;
+ the side term, about lambda_side (sigma_i - sigma_k)^2 near 0 (exactly (lambda_side / pi^2)
sin^2(pi (sigma_i - sigma_k)), a squared chord, so that it is three coordinates of the index's
vectors: side_points): sigma the counting foot's stride phase (0 at its strike, 1 at the next;
motion.footfalls.stride_phase) less its character's offset from the manifold phase
(database_sides), the source's from its posted window (Query.side), the target's from its
database footfalls (MatchDatabase.side_phase); a window outside a stride pays
lambda_side / (2 pi^2) (as a quarter stride off), a query without a side nothing.  It picks,
of two windows at the same manifold phase (a clip and its mirror), the one whose counting
foot is where the source's is, so that foot strikes at the source's rate across segments;
+ b_k, the database's bias of frame k (controls.py), and, when a stream continues a
segment, the continuing bias c on every answer but the continuing frame (oracle.py's
``continue_or``).  The candidates are the windows that may start a segment
(``MatchDatabase.starts``: valid, not blocked, passing the request's tag filter).
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .controls import FrameControls, NoCandidate, TagFilter
from .layout import CostLayout
from .windows import Query, WindowConfig, Windows, build_windows, frequency_clamp

__all__ = [
    "CostRows",
    "Match",
    "MatchConfig",
    "MatchDatabase",
    "build_database",
    "check_continuing",
    "check_query",
    "cost_rows",
    "cost_terms",
    "make_match",
    "match_playback",
    "side_points",
]


def side_points(sigma, weight: float, *, row: bool) -> np.ndarray:
    """(n, 3) float64: the side term's coordinates of side phases sigma (n,), for the
    index's vectors (row) or a query's.  A phase is c (cos 2 pi sigma, sin 2 pi sigma, 0),
    c = sqrt(weight) / (2 pi); a row without one (outside a stride) c (0, 0, 1), a query
    without one 0: the squared distance is then (weight / pi^2) sin^2(pi (sigma_i -
    sigma_k)) between phases, 2 c^2 from a query's phase to a row without one, and c^2 from
    a query without one to every row (a constant)."""
    sigma = np.asarray(sigma, dtype=np.float64).reshape(-1)
    c = np.sqrt(weight) / (2 * np.pi)
    out = np.zeros((sigma.size, 3))
    known = np.isfinite(sigma)
    out[known, 0] = c * np.cos(2 * np.pi * sigma[known])
    out[known, 1] = c * np.sin(2 * np.pi * sigma[known])
    if row:
        out[~known, 2] = c
    return out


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
    lambda_side: float = 0.0  # the side term's weight (0: off, the paper's cost)

    def __post_init__(self) -> None:
        for name in ("lambda_pose", "lambda_frequency", "lambda_side"):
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
    controls: FrameControls | None = None  # None: FrameControls.none (no tags, biases, ranges)
    # (F,) the counting foot's stride phase per frame (NaN outside a stride) and the side
    # term's weight (MatchConfig.lambda_side), set together by with_sides; None: no side term
    side_phase: np.ndarray | None = None
    side_weight: float = 0.0
    side_rows: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)
    # (F, 3) the rows' side coordinates (side_points), made once by with_sides: the index's
    # vectors and every scoring read them
    _norms: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _layouts: dict = field(default_factory=dict, init=False, repr=False, compare=False)
    _starts: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        n = self.frequency.shape[0]
        if self.controls is None:
            self.controls = FrameControls.none(n)
        elif self.controls.frames != n:
            raise ValueError(f"controls cover {self.controls.frames} frames, the database {n}")

    def tagged(self, tag_filter: TagFilter | None) -> np.ndarray | None:
        """(F,) bool, the frames whose tags pass the filter (None: no filter, or an empty
        one); cached per filter (a game uses few)."""
        if tag_filter is None or tag_filter.is_empty():
            return None
        return self._cached(("tags", tag_filter), lambda: tag_filter.eligible(self.controls))

    def starts(self, scaled: bool, tag_filter: TagFilter | None = None) -> np.ndarray:
        """(F,) bool, the windows of a mode that may start a segment: valid (inside their
        clip, covering no excluded frame), not blocked and, with a tag filter, passing it
        (cached per filter).  Raises NoCandidate when the filter leaves none."""
        tagged = self.tagged(tag_filter)

        def make() -> np.ndarray:
            found = self.windows(scaled).valid
            if self.controls.blocked.any():  # (once per mode and filter: cached)
                found = found & ~self.controls.blocked
            if tagged is not None:
                found = found & tagged
                if not found.any():
                    raise NoCandidate(tag_filter, "frequency-scaled" if scaled else "fixed-length")
            return found

        return self._cached((scaled, None if tagged is None else tag_filter), make)

    def _cached(self, key, make):
        found = self._starts.get(key)
        if found is None:
            found = make()
            if len(self._starts) >= 96:  # (a bound on the cache, not a policy)
                self._starts.pop(next(iter(self._starts)), None)
            self._starts[key] = found
        return found

    def with_sides(self, phase: np.ndarray | None, weight: float) -> None:
        """Switch the side term on (phase per frame, weight > 0) or off."""
        if phase is not None and np.shape(phase) != self.frequency.shape:
            raise ValueError(f"side phases cover {np.size(phase)} frames, the database "
                             f"{self.frequency.size}")
        self.side_phase = None if phase is None or weight <= 0 else np.asarray(phase, np.float64)
        self.side_weight = float(weight) if self.side_phase is not None else 0.0
        self.side_rows = (None if self.side_phase is None
                          else side_points(self.side_phase, self.side_weight, row=True))
        self._layouts.clear()

    def side_cost(self, frames, side) -> np.ndarray | None:
        """The side term of frames for a query side phase (a float, or one per frame; None
        or NaN: no side), float64, as the index's side coordinates give it (side_points):
        (lambda_side / pi^2) sin^2(pi (sigma_i - sigma_k)), about lambda_side (sigma_i -
        sigma_k)^2 near 0; lambda_side / (2 pi^2) for a window outside a stride; for a
        query without a side the same lambda_side / (4 pi^2) on every window (a constant,
        side_constant: the answer reports it as 0).  None when the database has none."""
        if self.side_phase is None:
            return None
        rows = self.side_rows[frames]
        query = side_points(np.broadcast_to(np.nan if side is None else side,
                                            rows.shape[:1]), self.side_weight, row=False)
        return np.square(rows - query).sum(axis=1)

    def side_constant(self, query: Query) -> float:
        """What side_cost adds to every window for this query: lambda_side / (4 pi^2)
        without a side, else 0."""
        if self.side_phase is None or (query.side is not None and np.isfinite(query.side)):
            return 0.0
        return self.side_weight / (4 * np.pi ** 2)

    def row_bias(self, frames, side=None) -> np.ndarray | None:
        """The biases b_k of frames plus their side term for the query's side phase(s)
        (float64), None when both are 0."""
        bias = self.controls.bias[frames] if self.controls.biased() else None
        extra = self.side_cost(frames, side)
        if extra is None:
            return bias
        return extra if bias is None else bias + extra

    def windows(self, scaled: bool) -> Windows:
        return self.cycle if scaled else self.fixed

    def layout(self, scaled: bool, config: MatchConfig = MatchConfig()) -> CostLayout:
        """The cost's terms over this database's windows of one mode (layout.py; cached:
        every answer asks for it)."""
        found = self._layouts.get((scaled, config))
        if found is None:
            found = self._layouts[(scaled, config)] = CostLayout.of(
                self.windows(scaled).vectors.shape[1], self.pose.shape[1],
                speed_weight=self.window_config.speed_weight, lambda_pose=config.lambda_pose,
                lambda_frequency=config.lambda_frequency,
                bias_coordinate=self.controls.bias_varies(),
                biased=self.controls.biased() or self.controls.continuing_bias > 0,
                side_weight=self.side_weight)
        return found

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
    bias_cost: float = 0.0  # b_k (controls.bias), plus the continuing bias when it applied
    side_cost: float = 0.0  # the side term (side_cost, less side_constant), not in bias_cost
    continued: bool = False  # True: the window continues the segment playing (continue_or)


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
    controls: FrameControls | None = None,
) -> MatchDatabase:
    """speed (F,): body speeds, needed when config.speed_weight > 0 (see build_windows).
    controls: the database's tags, biases, blocked and excluded frames (controls.py); a
    window covering an excluded frame is not valid."""
    cycle, fixed = build_windows(manifold, frequency, clip_starts, clip_lengths, fps, config,
                                 speed=speed)
    if controls is not None:
        if controls.frames != cycle.valid.size:
            raise ValueError(f"controls cover {controls.frames} frames, the database "
                             f"{cycle.valid.size}")
        cycle, fixed = (Windows(w.vectors, w.frames, w.valid & ~controls.covers_excluded(w.frames),
                                w.scaled) for w in (cycle, fixed))
    return MatchDatabase(
        cycle=cycle,
        fixed=fixed,
        frequency=frequency_clamp(frequency, config),
        pose=np.ascontiguousarray(pose, dtype=np.float32),
        clip_starts=np.asarray(clip_starts, dtype=np.int64),
        clip_lengths=np.asarray(clip_lengths, dtype=np.int64),
        fps=float(fps),
        window_config=config,
        controls=controls,
    )


class CostRows(NamedTuple):
    """The cost's terms for rows of windows, (n,) each, and which rows are within the
    frequency ratio.  total() is the cost: every path sums the terms by it."""

    phase: np.ndarray  # the phase and speed terms (make_match reports the speed apart)
    pose: np.ndarray
    frequency: np.ndarray
    bias: np.ndarray  # b_k
    eligible: np.ndarray  # bool: max(f_i / f_k, f_k / f_i) <= max_frequency_ratio

    def total(self) -> np.ndarray:
        return self.phase + self.pose + self.frequency + self.bias


def cost_terms(
    query: Query,
    start_pose: np.ndarray | None,
    vectors: np.ndarray,
    poses: np.ndarray,
    frequency: np.ndarray,
    config: MatchConfig,
    bias: np.ndarray | None = None,
) -> CostRows:
    """(phase, pose, frequency, bias, eligible) for rows of windows; (n,) each.

    The single definition of the cost: the oracle and the index both call it (or
    `cost_rows`, its form for several queries at once), so one frame gets bit-identical
    costs from either.  bias: the rows' b_k (MatchDatabase.row_bias; None: 0).
    """
    return cost_rows(query.window, query.frequency, query.scaled, start_pose, vectors, poses,
                     frequency, config, bias=bias)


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
    bias: np.ndarray | None = None,
) -> CostRows:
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
    bias = np.zeros_like(phase) if bias is None else np.asarray(bias, dtype=np.float64)
    return CostRows(phase, pose, freq, bias, eligible)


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


def make_match(database: MatchDatabase, query: Query, frame: int, phase: float, pose: float,
               freq: float, bias: float = 0.0) -> Match:
    """The Match of a window from its cost terms (cost_rows'), with its playback."""
    windows = database.windows(query.scaled)
    cycle_frames = float(windows.frames[frame])
    rate, frames = match_playback(frame, cycle_frames, query.frames)
    part = database.layout(query.scaled).window_part("speed")
    speed = float(np.square(windows.vectors[frame, part].astype(np.float64)
                            - query.window[part].astype(np.float64)).sum())
    side = database.side_cost(np.array([frame]), query.side)  # (with side_constant: in bias)
    side = 0.0 if side is None else float(side[0])
    constant = database.side_constant(query)
    return Match(frame=int(frame), cost=phase + pose + freq + bias - constant,
                 phase_cost=phase - speed, pose_cost=pose, frequency_cost=freq, rate=rate,
                 cycle_frames=cycle_frames, query_frames=query.frames, frames=frames,
                 speed_cost=speed, bias_cost=float(bias) - side,
                 side_cost=0.0 if constant else side)  # (a constant's rounding: 0)


def check_query(database: MatchDatabase, query: Query, start_pose) -> None:
    """Raises ValueError when the query's window or start pose does not fit the database."""
    dim = database.windows(query.scaled).vectors.shape[1]
    if query.window.shape != (dim,):
        raise ValueError(f"query window has shape {query.window.shape}, database {dim}")
    if start_pose is not None and np.shape(start_pose) != database.pose.shape[1:]:
        raise ValueError(f"start pose has shape {np.shape(start_pose)}, database "
                         f"{database.pose.shape[1:]}")


def check_continuing(database: MatchDatabase, frame) -> int | None:
    """The continuing frame as an int (None: none); ValueError when it is not a frame of the
    database (an integer in 0 .. F - 1)."""
    if frame is None:
        return None
    try:
        k = operator.index(frame)
    except TypeError:
        raise ValueError(f"a continuing frame must be an integer frame, got {frame!r}") from None
    if not 0 <= k < database.frequency.size:
        raise ValueError(f"continuing frame {k} is not a frame of the database (0 .. "
                         f"{database.frequency.size - 1})")
    return k
