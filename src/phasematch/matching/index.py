"""Indexed search: FAISS IVF over lower bounds of the cost, checked by its exact value.

One index per mode (frequency scaling yes/no x start pose yes/no).  The first
two cost terms are one squared L2 distance between x = [Q, sqrt(l1) J]
vectors.  The IVF stores each x as y: its coordinates on the d leading
principal axes of the database (d = 32 scaled, 96 fixed), the norms of its
coordinates in bands of further axes (1.5d-2d, 2d-3d, 3d-4d) and the norm of
the rest; in the scaled modes also c log f, with c chosen so that
(c log f_i - c log f_k)^2 <= lambda2 (max(f_i/f_k, f_k/f_i) - 1) for every
eligible pair.  Per band ||a| - |b|| <= |a - b|, so an index distance plus
lambda2 (scaled modes) is a lower bound of the exact cost.  The IVF holds y as
fp16 codes, d + 5 or d + 6 halves per window padded with zeros to a multiple of 8
(faiss's 8-lane scan), so the root of an index distance, less the codes' largest
rounding error, bounds |y_q - y|.

Each list bounds all its members too: y is cut into blocks (coordinates 0-2,
2-4, 4-8, ..., each norm) and per block the triangle inequality gives
(|y_q,b - c_b| - radius_b)^2, summed, or the least frequency term of the
list's frequency range.  Ids are ranks in frequency order, so the ratio <= 1.5
exclusion is one IDSelectorRange; invalid windows are not in the index.

A search takes the k smallest bounds among eligible windows of the probed
lists, evaluates them with ``cost_rows`` (the oracle's own arithmetic and
tie-break) and stops once the best exact cost is <= every bound left (the
k-th index distance + lambda2 for windows not evaluated, the list bounds for
lists not probed).  ``index_search`` has two policies: exact=True (default,
used by verify) always answers the oracle's optimum, proving it or asking the
oracle; exact=False (the server) stops early for queries near the data, and
``index_search_many`` runs it for many queries at once (the server's rounds).
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import faiss
import numpy as np

from .cost import (
    Match,
    MatchConfig,
    MatchDatabase,
    _match_make,
    _query_check,
    cost_rows,
    oracle_search,
    widened_search,
)
from .windows import Query, WindowConfig, Windows

__all__ = [
    "MatchIndex",
    "ModeIndex",
    "build_index",
    "index_load",
    "index_save",
    "index_search",
    "index_search_many",
    "index_verify",
]

FORMAT_VERSION = 3
_MODES = {"cycle_pose": (True, True), "cycle": (True, False), "fixed_pose": (False, True),
          "fixed": (False, False)}
# The latency policy's defaults (see index_search_many) by mode (frequency scaling, start
# pose), for a search that names none: how many lists nearest the query it considers, the
# first round (that many lists' worth of eligible windows, plus by_bound lists of the
# least bound), the cap on lists probed, k, and the walk (the frames either side of the
# first round's window of least index distance, scored with it).  Measured on
# bench_build's real queries (human -> dog and dog -> dog):
# - one-cycle windows without a pose cluster tightly: 12 lists' worth (10 also matched
#   2,000 queries; 8 missed 3);
# - with a pose, list bounds are loose (one optimum's list was the next nearest but had 48
#   lower bounds): 20 nearest lists' worth and the 24 least bounds of the 96 nearest.  On
#   3,000 queries one answer cost more than the optimum, by 0.84%, as with the check round
#   this replaced (16 lists, then 24 least bounds below the best and the 4 nearest), and
#   dog -> dog took 0.38 ms instead of 0.49 (median, same machine, runs back to back);
# - fixed-length windows span several cycles, and human queries lie far from the dog's:
#   the optimum's list may rank thousands of lists down by centroid distance (with lists
#   of fixed_list_size, 99% lie among the nearest 2,000 windows' lists), but far fewer
#   down by _two_block_bound, and a window's neighbours in time often lie in other lists:
#   a first round of 80 lists' worth (64 without a pose), the least two-block bounds of
#   all lists, a walk of 8 frames.  With the first model, and 64 bounds with a pose (48
#   without), none of 4,000 answers was off the optimum; with 96 lists' worth and neither
#   bounds nor walk, 18 were, by up to 17.9% (96 and a walk of 0: 9, up to 11.6%; 80 and
#   48 bounds: 3, up to 13.9%).  A second model (trained 2026-12-16) needed more bounds:
#   with 64 and 48, 19 answers of 4,000 were off, by up to 7.4% (15 of the 1,000 human ->
#   dog queries with a pose); with 512 and 384, 1, by 0.45%, in 1.4-2.1 times the time.
#   The bound-ranked lists are what find an outlying optimum: the 512 nearest lists, or a
#   larger k, changed nothing.  max_probe (the cap on lists probed, the first round
#   included) leaves the later rounds 256 more lists.
# Lists are ranked (_centroid_dist, _bound_lists) by y's first _RANK coordinates in the
# fixed modes (all 38 of a scaled mode's), as two blocks: the first _HEAD and the rest: on
# those 4,000 queries 32 of the 100 gave answers as good as all of them (with a pose one
# mismatch fewer), in 0.9 times the time.
_HEAD, _RANK = 16, 32
POLICY = {
    (True, True): dict(near=96, nprobe=20, max_probe=64, k=32, by_bound=24, walk=0),
    (True, False): dict(near=64, nprobe=12, max_probe=48, k=32, by_bound=0, walk=0),
    (False, True): dict(near=256, nprobe=80, max_probe=768, k=16, by_bound=512, walk=8),
    (False, False): dict(near=256, nprobe=64, max_probe=640, k=16, by_bound=384, walk=8),
}


@dataclass(eq=False)
class ModeIndex:
    scaled: bool
    posed: bool
    ivf: faiss.IndexIVF  # y (d + m + 1 dims, zero-padded to a multiple of 8) as fp16 codes;
    # ids are ranks in frequency order
    mean: np.ndarray  # (X,) float64
    basis: np.ndarray  # (X, A) float64, orthonormal principal axes, descending variance
    layout: np.ndarray  # (m + 1,) int64: d, then band edges up to A (see _layout_make)
    frame: np.ndarray  # (n,) int64, id -> database frame (valid frames only)
    frequency: np.ndarray  # (n,) float64, ascending, frequency of each id
    edges: np.ndarray  # (B + 1,) int64, block edges over y's coordinates
    centroids: np.ndarray  # (nlist, d + m + 1) float64, list means in y
    keys: np.ndarray  # (n,) int64 ascending: list * n + id, to count a list's eligible ids
    radius: np.ndarray  # (nlist, B) float64, max |y_b - c_b| over the list; nan when empty
    fmin: np.ndarray  # (nlist,) float64
    fmax: np.ndarray  # (nlist,) float64
    norm_max: float  # max |y| over the database, sets the rounding tolerance
    code_error: float  # max |y - its fp16 code| over the database (index distances: codes')
    fweight: float  # scaled modes: y's last coordinate is fweight * log f (see _fweight)
    _sizes: np.ndarray = field(init=False, repr=False)  # (nlist,) members per list
    # scaled modes, to count a list's ids below any id x (see _below): the list of every id,
    # and per list the count below each multiple of _cell
    _list_of: np.ndarray = field(init=False, repr=False)  # (n,) int64
    _cell: int = field(init=False, repr=False)
    _prefix: np.ndarray = field(init=False, repr=False)  # (n // _cell + 2, nlist) int32
    # for _centroid_dist and _bound_lists: y's coordinates up to _rank cut into two blocks
    # at _head; per block -2 times the centroids as float32, their squared norms, and the
    # lists' radii (-inf for an empty list)
    _head: int = field(init=False, repr=False)
    _rank: int = field(init=False, repr=False)
    _h32: np.ndarray = field(init=False, repr=False)  # (nlist, _head) float32
    _t32: np.ndarray = field(init=False, repr=False)  # (nlist, _rank - _head) float32
    _h32_norms: np.ndarray = field(init=False, repr=False)  # (nlist,) float32
    _t32_norms: np.ndarray = field(init=False, repr=False)  # (nlist,) float32
    _r_head: np.ndarray = field(init=False, repr=False)  # (nlist,) float32
    _r_tail: np.ndarray = field(init=False, repr=False)  # (nlist,) float32
    # per thread: faiss search parameters, reused (see _Search.params)
    _params: threading.local = field(init=False, repr=False, default_factory=threading.local)

    def __post_init__(self) -> None:
        n, nlist = max(self.frame.size, 1), self.ivf.nlist
        width = self.centroids.shape[1]
        if not width <= self.ivf.d < width + 8:
            raise ValueError(f"the IVF has {self.ivf.d} dimensions, the lists' centroids {width}"
                             " (expected those padded to a multiple of 8)")
        head, rank = (int(np.searchsorted(self.edges, at, "right")) - 1  # block edges
                      for at in (min(_HEAD, int(self.layout[0])),
                                 int(self.edges[-1]) if self.scaled else _RANK))
        self._head, self._rank = h, t = int(self.edges[head]), int(self.edges[rank])
        c32 = self.centroids.astype(np.float32)
        self._h32_norms = np.square(c32[:, :h]).sum(1)
        self._t32_norms = np.square(c32[:, h:t]).sum(1)
        c32 *= -2.0
        self._h32, self._t32 = np.ascontiguousarray(c32[:, :h]), np.ascontiguousarray(c32[:, h:t])
        # a block's radius: |y_H - c_H|^2 is the sum over its blocks b <= sum of radius_b^2
        r2 = np.square(self.radius)  # (an empty list: nan, then -inf, so its bound is inf)
        self._r_head = np.nan_to_num(np.sqrt(r2[:, :head].sum(1)), nan=-np.inf).astype(np.float32)
        self._r_tail = np.nan_to_num(np.sqrt(r2[:, head:rank].sum(1)),
                                     nan=-np.inf).astype(np.float32)
        keys = np.asarray(self.keys)
        self._sizes = np.bincount(keys // n, minlength=nlist)
        if self.scaled:
            self._list_of = np.empty(n, dtype=np.int64)
            self._list_of[keys % n] = keys // n
            self._cell = cell = max(1, -(-n // 256))  # 256 cells: a table of 1 MB at 1024 lists
            cells = n // cell + 1
            per_cell = np.bincount(np.arange(n) // cell * nlist + self._list_of,
                                   minlength=cells * nlist).reshape(cells, nlist)
            self._prefix = np.zeros((cells + 1, nlist), dtype=np.int32)
            np.cumsum(per_cell, axis=0, out=self._prefix[1:])

    def _below(self, x: int, lists: np.ndarray) -> np.ndarray:
        """How many ids below x each of lists holds: the table's count at x's cell, plus
        the ids from the cell's start to x (fewer than _cell) counted directly."""
        g = x // self._cell
        rest = np.bincount(self._list_of[g * self._cell : x], minlength=self.ivf.nlist)
        return self._prefix[g, lists] + rest[lists]


@dataclass(eq=False)
class MatchIndex:
    database: MatchDatabase
    config: MatchConfig
    modes: dict[str, ModeIndex]

    def mode(self, scaled: bool, posed: bool) -> ModeIndex:
        return self.modes[("cycle" if scaled else "fixed") + ("_pose" if posed else "")]


def _mode_rows(database: MatchDatabase, windows: Windows, frames: np.ndarray, posed: bool,
               config: MatchConfig) -> np.ndarray:
    """x rows (n, X) float64: [Q, sqrt(lambda_pose) J]."""
    x = windows.vectors[frames].astype(np.float64)
    if posed:
        j = database.pose[frames].astype(np.float64) * np.sqrt(config.lambda_pose)
        x = np.concatenate([x, j], axis=1)
    return x


def _layout_make(dims: int, bands: tuple[int, ...], width: int) -> np.ndarray:
    """Principal-axis edges of y: dims explicit coordinates, then one norm per band
    [e_i, e_i+1) and one for the rest.  Returns (dims, e_1, ..., e_m) clipped to width."""
    edges = [min(dims, width)] + [e for e in bands if dims < e < width]
    return np.array(edges, dtype=np.int64)


def _y_make(xc: np.ndarray, basis: np.ndarray, layout: np.ndarray) -> np.ndarray:
    """y rows (n, d + m + 1) float64 from centred x rows (n, X)."""
    z = xc @ basis  # (n, A)
    d = int(layout[0])
    z2 = np.square(z)
    y = np.empty((z.shape[0], d + layout.size))
    y[:, :d] = z[:, :d]
    if layout.size > 1:
        y[:, d:-1] = np.sqrt(np.add.reduceat(z2, layout[:-1], axis=1))
    y[:, -1] = np.sqrt(np.maximum(0.0, np.square(xc).sum(1) - z2.sum(1)))
    return y


def _edges_make(layout: np.ndarray) -> np.ndarray:
    """Blocks of y for the list bounds: 0-2, 2-4, 4-8, ... of the explicit coordinates,
    then each norm coordinate alone."""
    d = int(layout[0])
    heads = [e for e in (0, 2, 4, 8, 16, 32, 64) if e < d]
    return np.array(heads + list(range(d, d + layout.size + 1)), dtype=np.int64)


def _segments_reduce(ufunc, values: np.ndarray, starts: np.ndarray, counts: np.ndarray,
                     empty: float) -> np.ndarray:
    """ufunc over the consecutive segments of values (sorted by list), in float64 (cast
    element by element: no float64 copy of values); empty lists get empty."""
    shape = (counts.size,) + values.shape[1:]
    out = np.full(shape, empty, dtype=np.float64)
    full = counts > 0
    out[full] = ufunc.reduceat(values, starts[full], axis=0, dtype=np.float64)
    return out


def _list_means(y: np.ndarray, assign: np.ndarray, nlist: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ids by list, members per list, each list's first position in that order, list
    means in float64; 0 for an empty list)."""
    counts = np.bincount(assign, minlength=nlist)
    order = np.argsort(assign, kind="stable")  # ids by list, ascending within a list
    starts = np.cumsum(counts) - counts
    means = _segments_reduce(np.add, y[order], starts, counts, 0.0)
    means /= np.maximum(counts, 1)[:, None]
    return order, counts, starts, means


def _fweight(config: MatchConfig) -> float:
    """c such that (c log f_i - c log f_k)^2 <= lambda2 (max(f_i/f_k, f_k/f_i) - 1) for
    every eligible pair: exp(x) - 1 >= a x^2 on 0 <= x <= log cap, a = (cap - 1) / log(cap)^2
    ((exp(x) - 1) / x^2 decreases there), c = sqrt(a lambda2).  With it the index distance
    bounds the frequency term too, less lambda2, which it always adds."""
    cap = config.max_frequency_ratio
    if cap <= 1.0 or config.lambda_frequency <= 0.0:
        return 0.0
    return float(np.sqrt(config.lambda_frequency * (cap - 1.0) / np.log(cap) ** 2) * 0.999)


def _lists_split(y: np.ndarray, assign: np.ndarray, nlist: int, size: int, seed: int,
                 outliers: float = 0.01) -> np.ndarray:
    """Each list cut by a small k-means of its own members into lists of about size
    members, then the ``outliers`` fraction of all windows farthest from their list's
    centroid moved to one more list per list (a far query's optimum is often such a
    window, and its centroid ranked it thousands of lists down); returns the new
    assignment, lists numbered 0.. without gaps."""
    order = np.argsort(assign, kind="stable")
    sizes = np.bincount(assign, minlength=nlist)
    ends = np.cumsum(sizes)
    out = np.empty_like(assign)
    first = 0
    threads = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)  # k-means of ~200 points: one thread (0.64 times the time)
    try:
        for start, stop in zip(ends - sizes, ends):
            members = order[start:stop]
            parts = min(members.size, round(members.size / size))
            if parts <= 1:
                out[members], first = first, first + (members.size > 0)
                continue
            kmeans = faiss.Kmeans(y.shape[1], parts, niter=10, seed=seed, verbose=False,
                                  min_points_per_centroid=1)
            kmeans.train(y[members])
            part = kmeans.index.search(y[members], 1)[1][:, 0]
            used, part = np.unique(part, return_inverse=True)  # (a part may end up empty)
            out[members] = first + part
            first += used.size
    finally:
        faiss.omp_set_num_threads(threads)
    if outliers > 0:
        _, counts, _, centroids = _list_means(y, out, first)
        dist = np.square(y - centroids[out]).sum(1)
        far = (dist > np.quantile(dist, 1.0 - outliers)) & (counts[out] > 1)
        _, lists = np.unique(out[far], return_inverse=True)
        out[far] = first + lists
        _, out = np.unique(out, return_inverse=True)  # (a list may have lost all members)
    return out


def _padded(rows: np.ndarray, width: int) -> np.ndarray:
    """rows (n, w <= width) as float32 (n, width), zeros after the first w columns."""
    out = np.zeros((rows.shape[0], width), dtype=np.float32)
    out[:, : rows.shape[1]] = rows
    return out


def _mode_build(database: MatchDatabase, config: MatchConfig, scaled: bool, posed: bool,
                frame: np.ndarray, freq: np.ndarray, mean: np.ndarray, cov: np.ndarray,
                dims: int, bands: tuple[int, ...], nlist: int | None, list_size: int,
                seed: int, chunk: int) -> ModeIndex:
    windows = database.windows(scaled)
    n = frame.size
    _, vecs = np.linalg.eigh(cov)
    layout = _layout_make(dims, bands, cov.shape[0])
    basis = np.ascontiguousarray(vecs[:, ::-1][:, : int(layout[-1])])
    fweight = _fweight(config) if scaled else 0.0
    base = int(layout[0]) + layout.size
    width = base + (fweight > 0)
    y = np.empty((n, width), dtype=np.float32)
    for s in range(0, n, chunk):
        xc = _mode_rows(database, windows, frame[s : s + chunk], posed, config) - mean
        y[s : s + chunk, :base] = _y_make(xc, basis, layout)
    if fweight > 0:
        y[:, base] = fweight * np.log(freq)

    if nlist is None:
        nlist = int(2 ** np.clip(np.round(np.log2(np.sqrt(n) * 2.0)), 0, 12))
    nlist = max(1, min(nlist, n // 16 or 1))
    rng = np.random.default_rng(seed)
    kmeans = faiss.Kmeans(width, nlist, niter=16, seed=seed, max_points_per_centroid=64,
                          min_points_per_centroid=1, verbose=False)
    kmeans.train(y[rng.choice(n, size=min(n, 64 * nlist), replace=False)])
    _, assign = kmeans.index.search(y, 1)
    assign = np.ascontiguousarray(assign[:, 0], dtype=np.int64)
    if list_size:
        assign = _lists_split(y, assign, nlist, list_size, seed)
        nlist = int(assign.max()) + 1
    perm, counts, starts, centroids = _list_means(y, assign, nlist)
    keys = assign[perm] * n + perm

    # Per-list radii (per block) and frequency range, over the lists' members.
    edges = _edges_make(layout)
    if fweight > 0:
        edges = np.append(edges, width)  # the frequency coordinate: a block of its own
    blocks = np.empty((n, edges.size - 1))
    for s in range(0, n, chunk):
        idx = perm[s : s + chunk]
        sq = np.square(y[idx].astype(np.float64) - centroids[assign[idx]])
        blocks[s : s + chunk] = np.sqrt(np.add.reduceat(sq, edges[:-1], axis=1))
    radius = _segments_reduce(np.maximum, blocks, starts, counts, np.nan)
    fmin = _segments_reduce(np.minimum, freq[perm], starts, counts, np.inf)
    fmax = _segments_reduce(np.maximum, freq[perm], starts, counts, -np.inf)

    # The IVF's vectors are y padded with zeros to a multiple of 8 coordinates: faiss scans
    # fp16 codes 8 lanes at a time only then (else one coordinate at a time: 7x slower at
    # 38 coordinates, 9x at 100). Zeros add nothing to a distance and round exactly.
    padded = -(-width // 8) * 8
    quantizer = faiss.IndexFlatL2(padded)  # not used by the search (lists are preassigned)
    quantizer.add(_padded(centroids, padded))
    # fp16 codes: a scan reads half the bytes (1.5x as fast over a fixed mode's lists), and
    # the rounding, at most code_error, is taken off each index distance's bound
    ivf = faiss.IndexIVFScalarQuantizer(quantizer, padded, nlist, faiss.ScalarQuantizer.QT_fp16,
                                        faiss.METRIC_L2, False)
    ivf.is_trained = True  # (fp16 codes need no training)
    ids = np.arange(n, dtype=np.int64)  # held: swig_ptr does not keep its array alive
    code_error = norm2_max = 0.0
    for s in range(0, n, chunk):  # in id order: each list holds its ids ascending
        part = _padded(y[s : s + chunk], padded)
        ivf.add_core(part.shape[0], faiss.swig_ptr(part), faiss.swig_ptr(ids[s : s + chunk]),
                     faiss.swig_ptr(assign[s : s + chunk]))
        decoded = ivf.sq.decode(ivf.sq.compute_codes(part)).astype(np.float64)
        code_error = max(code_error, float(np.sqrt(np.square(decoded - part).sum(1).max())))
        norm2_max = max(norm2_max, float(np.square(part, dtype=np.float64).sum(1).max()))
    norm_max = float(np.sqrt(norm2_max))
    return ModeIndex(scaled=scaled, posed=posed, ivf=ivf, mean=mean, basis=basis,
                     layout=layout, frame=frame, frequency=freq, edges=edges,
                     centroids=centroids, keys=keys, radius=radius, fmin=fmin, fmax=fmax,
                     norm_max=norm_max, code_error=code_error, fweight=fweight)


def build_index(
    database: MatchDatabase,
    config: MatchConfig = MatchConfig(),
    *,
    dims: int = 32,
    fixed_dims: int = 96,
    nlist: int | None = None,
    fixed_list_size: int = 22,
    seed: int = 0,
    chunk: int = 4_096,
    sample: int = 32_768,
) -> MatchIndex:
    """The four mode indices: d = dims explicit principal axes for the frequency-scaled
    modes, fixed_dims for the fixed-length ones (their windows span several cycles,
    so they need more), then band norms at 1.5, 2, 3, 4 d and the rest; the axes come
    from the covariance of ``sample`` random windows.  Fixed-length modes cut each
    k-means list into lists of about ``fixed_list_size`` windows (0: not cut): human
    queries lie far from the dog's windows, where large lists' centroids misrank where
    the optimum is (rank p99 365 of 1,024 lists; with lists of 22, 99% of optima lie in
    the nearest 2,000 windows' lists), and 1% outlying windows get lists of their own.
    lambda_pose is baked into the pose indices; the index keeps ``config``.  Rows go
    through in chunks of ``chunk``: a chunk's float64 temporaries of 16,384 rows were
    50 MB each, mapped afresh every time (the index took 1.15-1.2 times as long)."""
    modes = {}
    for scaled in (True, False):
        windows = database.windows(scaled)
        valid = np.flatnonzero(windows.valid)
        if valid.size == 0:
            raise ValueError("database has no valid window")
        freq = database.frequency[valid]
        order = np.argsort(freq, kind="stable")
        frame, freq = valid[order], freq[order]
        # One covariance of [Q, sqrt(l1) J]; the no-pose mode uses its Q block. From a
        # random sample: any centre and any orthonormal basis keep the bounds exact (only
        # their tightness depends on them), and the full Gram matrix was a fifth of the build.
        rows = np.sort(np.random.default_rng(seed).choice(
            frame.size, size=min(frame.size, sample), replace=False))
        total, gram = 0.0, 0.0
        for s in range(0, rows.size, chunk):
            x = _mode_rows(database, windows, frame[rows[s : s + chunk]], True, config)
            total = total + x.sum(0)
            gram = gram + x.T @ x
        mean = total / rows.size
        cov = gram / rows.size - np.outer(mean, mean)
        p = windows.vectors.shape[1]
        for posed in (True, False):
            m, c = (mean, cov) if posed else (mean[:p].copy(), cov[:p, :p].copy())
            name = ("cycle" if scaled else "fixed") + ("_pose" if posed else "")
            d = dims if scaled else fixed_dims
            bands = tuple(int(d * f) for f in (1.5, 2, 3, 4))
            modes[name] = _mode_build(database, config, scaled, posed, frame, freq, m, c, d,
                                      bands, nlist, 0 if scaled else fixed_list_size, seed,
                                      chunk)
    return MatchIndex(database=database, config=config, modes=modes)


def _faiss_search(ivf, y32, k, lists, params):
    """The k nearest of the given lists' members; params: the query's SearchParametersIVF.
    The lists are padded with -1 (skipped by faiss) to params.nprobe columns."""
    assign = np.full((1, params.nprobe), -1, dtype=np.int64)
    assign[0, : lists.size] = lists
    coarse = np.zeros(assign.shape, dtype=np.float32)
    dist = np.empty((1, k), dtype=np.float32)
    ids = np.empty((1, k), dtype=np.int64)
    ivf.search_preassigned_c(1, faiss.swig_ptr(y32), k, faiss.swig_ptr(assign),
                             faiss.swig_ptr(coarse), faiss.swig_ptr(dist), faiss.swig_ptr(ids),
                             False, params)
    return dist[0], ids[0]


def _lists_bound(searches: list[_Search], lists: list[np.ndarray]) -> list[np.ndarray]:
    """Per search, a lower bound of the full cost of any eligible member of each of its
    lists, for all the searches (one mode) at once: per block of y the triangle inequality,
    (|y_b - c_b| - radius_b)^2, summed, or the least frequency term of the list's range."""
    s0 = searches[0]
    mi, cfg = s0.mi, s0.index.config
    if len(searches) == 1:
        flat, y, tol, fi = lists[0], s0.y, s0.tol, s0.query.frequency
    else:
        owner = np.repeat(np.arange(len(searches)), [a.size for a in lists])
        flat = np.concatenate(lists)
        y = np.stack([s.y for s in searches])[owner]
        tol = np.array([s.tol for s in searches])[owner][:, None]
        fi = np.array([s.query.frequency for s in searches])[owner]
    sq = np.add.reduceat(np.square(mi.centroids[flat] - y), mi.edges[:-1], axis=1)  # (n, B)
    terms = np.square(np.maximum(0.0, np.sqrt(sq) - mi.radius[flat] - tol))
    bound = terms.sum(1)
    if s0.query.scaled:
        l2 = bound - terms[:, -1] if mi.fweight > 0 else bound  # without the frequency block
        fmin, fmax = mi.fmin[flat], mi.fmax[flat]
        ratio = np.where(fi < fmin, fmin / fi, np.where(fi > fmax, fi / fmax, 1.0))
        by_range = l2 + cfg.lambda_frequency * np.minimum(ratio, cfg.max_frequency_ratio)
        bound = np.maximum(bound + s0.floor, by_range)
    if len(lists) == 1:
        return [bound]
    ends = np.cumsum([a.size for a in lists])
    return [bound[e - a.size : e] for a, e in zip(lists, ends)]


class _Search:
    """One query's search state: the eligible id range, the best exact cost so far."""

    def __init__(self, index: MatchIndex, query: Query, start_pose, y: np.ndarray,
                 y32: np.ndarray):
        """y: the query's index vector, y32 the same as the IVF's vectors (see _searches)."""
        db, cfg = index.database, index.config
        self.index, self.query, self.start_pose = index, query, start_pose
        self.mi = mi = index.mode(query.scaled, start_pose is not None)
        self.windows = db.windows(query.scaled)
        self.y = y
        self.y32 = y32
        self.tol = 1e-5 * (math.sqrt(y @ y) + mi.norm_max) + 1e-9
        self.lo, self.hi, self.everything, self.floor = 0, mi.frame.size, True, 0.0
        self.f_lo, self.f_hi = -np.inf, np.inf
        if query.scaled:
            fi, cap = query.frequency, cfg.max_frequency_ratio
            self.f_lo, self.f_hi = fi / cap * (1 - 1e-9), fi * cap * (1 + 1e-9)
            self.lo = int(mi.frequency.searchsorted(self.f_lo, "left"))
            self.hi = int(mi.frequency.searchsorted(self.f_hi, "right"))
            self.everything = self.lo == 0 and self.hi == mi.frame.size
            self.floor = cfg.lambda_frequency
        self.best = (np.inf, -1, 0.0, 0.0, 0.0)  # cost, frame, phase, pose, frequency terms
        self.candidates = self.probed = 0

    def params(self, width: int) -> faiss.SearchParametersIVF:
        """Search parameters for up to width lists, with this search's id range set: objects
        of the mode index's, one per thread and width (at least 64 lists, else a power of
        two), reused (creating one and setting its selector through faiss's wrapper cost
        12 us, a tenth of a server query's search)."""
        mi = self.mi
        width = min(max(64, 1 << max(0, int(width) - 1).bit_length()), mi.ivf.nlist)
        cache = mi._params.__dict__.setdefault("by_width", {})
        entry = cache.get((width, self.everything))
        if entry is None:
            params, selector = faiss.SearchParametersIVF(), None
            params.nprobe = width
            if not self.everything:
                # assume_sorted: each list holds its ids ascending (added in id order), so
                # faiss bisects a list to the range instead of testing every member
                selector = faiss.IDSelectorRange(0, 1, True)
                params.sel = selector  # the wrapper keeps the selector alive
            entry = cache[(width, self.everything)] = (params, selector)
        params, selector = entry
        if selector is not None:
            selector.imin, selector.imax = self.lo, self.hi
        return params

    def lists_eligible(self, lists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The lists holding eligible windows (ids in [lo, hi)), and how many each."""
        mi = self.mi
        if self.everything:
            count = mi._sizes[lists]
        else:  # (a binary search of the keys per list bound cost 4x as much)
            count = mi._below(self.hi, lists) - mi._below(self.lo, lists)
        keep = count > 0
        return lists[keep], count[keep]

    def lists_bound(self, lists: np.ndarray) -> np.ndarray:
        """Lower bound of the full cost of any eligible member of each list."""
        return _lists_bound([self], [lists])[0]

    def retrieve(self, lists: np.ndarray, k: int) -> tuple[np.ndarray, float]:
        """Frames of the k smallest bounds among the lists' eligible windows, and the bound
        of the members left (inf when none is)."""
        mi = self.mi
        k = max(1, min(k, self.hi - self.lo))
        dist, ids = _faiss_search(mi.ivf, self.y32, k, lists, self.params(lists.size))
        got = ids >= 0
        frames = mi.frame[ids[got]]
        self.candidates += frames.size
        if not got.all():
            return frames, np.inf
        gap = np.sqrt(max(0.0, float(dist[-1]))) - self.tol - mi.code_error
        return frames, max(0.0, gap) ** 2 + self.floor

    def keep_best(self, frames: np.ndarray, phase, pose, freq, eligible) -> None:
        """Keep the cheapest of frames (cost terms from cost_rows; ties: lowest frame)."""
        if frames.size:
            cost = phase + pose + freq
            cost[~eligible] = np.inf
            i = np.lexsort((frames, cost))[0]
            if (cost[i], frames[i]) < self.best[:2]:
                self.best = (float(cost[i]), int(frames[i]), phase[i], pose[i], freq[i])

    def evaluate(self, lists: np.ndarray, k: int) -> float:
        """Exact costs of the k smallest bounds in lists; returns the bound of the rest."""
        frames, rest = self.retrieve(lists, k)
        _score([self], [frames])
        return rest

    def run(self, lists: np.ndarray, nprobe: int, k: int, k_max: int, max_probe: int,
            max_rounds: int, first_rest: float | None = None) -> tuple[bool, int, int]:
        """Probe lists (nearest first) and widen until the best is bounded.

        Probes the first nprobe, then those whose bound is below the best so far
        (in bound order, at most max_probe in all), and quadruples k (up to
        k_max) while windows not retrieved from probed lists could be better.
        first_rest: the first nprobe are evaluated already, with this bound of the rest.
        Returns (bounded, rounds, k): bounded, no window of ``lists`` can beat the best.
        """
        lb = None  # the lists' bounds, computed when first needed
        left = np.ones(lists.size, dtype=bool)  # not probed yet
        left[:nprobe] = False
        todo = lists[:nprobe]
        probed = nprobe
        bounds: list[float] = []  # bound of the unevaluated members of each searched group
        rounds = 0
        for rounds in range(1, max_rounds + 1):
            if rounds == 1 and first_rest is not None:
                bounds.append(first_rest)
            else:
                bounds.append(self.evaluate(todo, k))
            best = self.best[0]
            unretrieved = min(bounds)
            if lb is None:
                lb = self.lists_bound(lists)
            unprobed = float(lb[left].min()) if left.any() else np.inf
            if best <= min(unretrieved, unprobed):
                self.probed = probed
                return True, rounds, k
            add = (left & (lb < best)).nonzero()[0]
            add = add[lb[add].argsort(kind="stable")][: max(0, max_probe - probed)]
            left[add] = False
            probed += add.size
            if best > unretrieved and k < k_max:  # more of every probed list
                k = min(4 * k, k_max)
                todo, bounds = lists[~left], []
            elif add.size:  # more lists
                todo = lists[add]
            else:
                break
        self.probed = probed
        return False, rounds, k

    def neighbours(self, f: int, radius: int) -> np.ndarray:
        """The valid windows within radius frames of frame f, but f (a window's neighbours
        in time lie near it, yet often in other lists)."""
        lo, hi = max(0, f - radius), min(self.windows.valid.size, f + radius + 1)
        keep = self.windows.valid[lo:hi].copy()
        keep[f - lo] = False
        return np.arange(lo, hi)[keep]

    def match(self) -> Match | None:
        if self.best[1] < 0:
            return None
        return _match_make(self.index.database, self.query, self.best[1], *self.best[2:])


def _score(searches: list[_Search], found: list[np.ndarray]) -> None:
    """Exact costs of each search's frames (one mode), in one cost_rows call for all."""
    sizes = [f.size for f in found]
    if not sum(sizes):
        return
    s0 = searches[0]
    db, cfg = s0.index.database, s0.index.config
    if len(searches) == 1:
        f = found[0]
        s0.keep_best(f, *cost_rows(s0.query.window, s0.query.frequency, s0.query.scaled,
                                   s0.start_pose, s0.windows.vectors[f], db.pose[f],
                                   db.frequency[f], cfg))
        return
    frames = np.concatenate(found)
    window = np.stack([s.query.window for s in searches])
    freq = np.array([s.query.frequency for s in searches])
    pose = None if s0.start_pose is None else np.stack(
        [np.asarray(s.start_pose, dtype=np.float64) for s in searches])
    terms = cost_rows(window, freq, s0.query.scaled, pose, s0.windows.vectors[frames],
                      db.pose[frames], db.frequency[frames], cfg, counts=np.array(sizes))
    ends = np.cumsum(sizes)
    for s, f, lo, hi in zip(searches, found, ends - sizes, ends):
        if f.size:
            s.keep_best(f, *(t[lo:hi] for t in terms))


_POLICY_NAMES = ("near", "nprobe", "max_probe", "k", "by_bound", "walk")


def _policy(mode: tuple[bool, bool], given: dict) -> tuple[int, ...]:
    """(near, nprobe, max_probe, k, by_bound, walk): the values given, else the mode's
    POLICY."""
    return tuple(POLICY[mode][name] if given.get(name) is None else given[name]
                 for name in _POLICY_NAMES)


def _candidate_lists(search: _Search, nearest: np.ndarray | None, near: int | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The lists to search, nearest first, that hold eligible windows, and how many each:
    of ``nearest`` (_nearest_lists's answer), else of all lists (the first ``near``)."""
    mi = search.mi
    lists = count = None
    if nearest is not None:
        lists, count = search.lists_eligible(nearest)
    if nearest is None or lists.size == 0:  # (or none of the nearest lists holds one)
        lists, count = search.lists_eligible(np.arange(mi.ivf.nlist))
        order = np.argsort(np.square(mi.centroids[lists] - search.y).sum(1), kind="stable")
        lists, count = lists[order][:near], count[order][:near]
    return lists, count


def _centroid_dist(mi: ModeIndex, y32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|c_H - y_H|^2 and |c_T - y_T|^2 for every list's centroid c (float32), H the first
    mi._head coordinates of y, T the next up to mi._rank (see _RANK): matrix-vector
    products (faiss's flat quantizer took 130 us over the 7,900 lists of a fixed mode),
    one query at a time so that a query's lists do not depend on the batch it came in."""
    h, t = y32[: mi._head], y32[mi._head : mi._rank]
    head = mi._h32 @ h
    head += mi._h32_norms
    head += h @ h
    tail = mi._t32 @ t
    tail += mi._t32_norms
    tail += t @ t
    return head, tail


def _nearest_lists(dist: np.ndarray, width: int) -> np.ndarray:
    """The width lists of the least dist (_centroid_dist's), nearest first."""
    if width < dist.size:
        nearest = np.argpartition(dist, width - 1)[:width]
        return nearest[np.argsort(dist[nearest], kind="stable")]
    return np.argsort(dist, kind="stable")


def _two_block_bound(mi: ModeIndex, head: np.ndarray, tail: np.ndarray) -> np.ndarray:
    """Per list, a lower bound of |y - m|^2 over y's first mi._rank coordinates for any
    member m, from _centroid_dist's head and tail: (|y_B - c_B| - radius_B)^2 summed over
    both blocks (float32; inf for an empty list).  It ranks lists (_bound_lists); the
    search's own bounds are _lists_bound's."""
    bound = np.empty_like(head)
    for block, radius, out in ((head, mi._r_head, bound), (tail, mi._r_tail, None)):
        gap = np.sqrt(np.maximum(block, 0.0))
        gap -= radius
        np.maximum(gap, 0.0, out=gap)
        if out is None:
            bound += np.square(gap, out=gap)
        else:
            np.square(gap, out=out)
    return bound


def _bound_lists(mi: ModeIndex, head: np.ndarray, tail: np.ndarray, taken: np.ndarray,
                 count: int) -> np.ndarray:
    """The count lists not in taken of the least _two_block_bound, least first.  Far from
    the data a list's centroid distance misranks where the optimum is (a human query's
    optimum in a fixed mode lay in the 2,093rd nearest list, whose bound ranked 93rd):
    the bound ranks the outlying lists better, the centroid distance the rest."""
    bound = _two_block_bound(mi, head, tail)
    bound[taken] = np.inf
    count = min(count, bound.size - taken.size)  # (empty lists among them: inf, last)
    if count <= 0:
        return np.empty(0, dtype=np.int64)
    lowest = np.argpartition(bound, count - 1)[:count]
    return lowest[np.argsort(bound[lowest], kind="stable")]


def _probe_next(cand: np.ndarray, first: int, extra: np.ndarray, nlist: int) -> np.ndarray:
    """cand with the lists extra right after its first ``first`` (moved there if later)."""
    chosen = np.zeros(nlist, dtype=bool)
    chosen[extra] = True
    later = cand[first:]
    return np.concatenate([cand[:first], extra, later[~chosen[later]]])


def _first_round(search: _Search, count: np.ndarray, nprobe: int, max_probe: int) -> int:
    """The nearest lists holding nprobe lists' worth of eligible windows (the lists nearest
    a start pose may hold few windows of an eligible frequency)."""
    mi = search.mi
    first = int(count.cumsum().searchsorted(nprobe * mi.frame.size / mi.ivf.nlist)) + 1
    return min(first, count.size, max(max_probe, nprobe))


def _searches(index: MatchIndex, queries: list[Query], poses: list) -> list[_Search]:
    """The searches of queries of one mode, their index vectors y (the module docstring's y
    of [Q, sqrt(l1) J]) computed together."""
    mi = index.mode(queries[0].scaled, poses[0] is not None)
    if len(queries) == 1:
        q = queries[0].window[None].astype(np.float64)
    else:
        q = np.stack([query.window for query in queries]).astype(np.float64)
    if mi.posed:
        j = np.asarray(poses, dtype=np.float64) * np.sqrt(index.config.lambda_pose)
        q = np.concatenate([q, j], axis=1)
    y = _y_make(q - mi.mean, mi.basis, mi.layout)
    if mi.fweight > 0:
        f = np.array([query.frequency for query in queries])
        y = np.concatenate([y, mi.fweight * np.log(f)[:, None]], axis=1)
    y32 = _padded(y, mi.ivf.d)  # (one array for all: the IVF's vectors, _mode_build)
    return [_Search(index, query, pose, row, row32)
            for query, pose, row, row32 in zip(queries, poses, y, y32)]


def _search_many(
    index: MatchIndex,
    queries: list[Query],
    start_poses: list | np.ndarray | None = None,
    *,
    k: int | None = None,
    nprobe: int | None = None,
    near: int | None = None,
    max_probe: int | None = None,
    k_max: int = 1024,
    max_rounds: int = 8,
    by_bound: int | None = None,
    walk: int | None = None,
    oracle_fallback: bool = True,
    traces: list[dict] | None = None,
) -> list[Match | None]:
    """index_search(query, pose, exact=False, ...) of every query, the numpy work of the
    first round done for all of them at once (the server searches a round of requests so).

    Per query: the ``near`` lists nearest it; the first round over those holding nprobe
    lists' worth of eligible windows and the ``by_bound`` lists of the least bound (in
    the scaled modes of the near lists, by _lists_bound; in the fixed modes of all
    lists, by _bound_lists), with the windows within ``walk`` frames of its window of
    least index distance.  When no other window of those lists can beat the best
    (queries near the data), done; otherwise index_search's rounds: the near lists whose
    bound is below the best, a larger k, then (oracle_fallback) the oracle.  ``traces``:
    one dict per query, as index_search's trace.  k, nprobe, near, max_probe, by_bound
    and walk default to the mode's POLICY.
    """
    given = dict(near=near, nprobe=nprobe, max_probe=max_probe, k=k, by_bound=by_bound,
                 walk=walk)
    poses = [None] * len(queries) if start_poses is None else list(start_poses)
    if len(poses) != len(queries):
        raise ValueError(f"{len(queries)} queries but {len(poses)} start poses")
    groups: dict[tuple[bool, bool], list[int]] = {}
    for i, (query, pose) in enumerate(zip(queries, poses)):
        _query_check(index.database, query, pose)
        groups.setdefault((query.scaled, pose is not None), []).append(i)
    out: list[Match | None] = [None] * len(queries)
    for mode, members in groups.items():
        searches = _searches(index, [queries[i] for i in members], [poses[i] for i in members])
        mi = searches[0].mi
        near, nprobe, max_probe, k, by_bound, walk = _policy(mode, given)
        width = min(mi.ivf.nlist, max(near, nprobe))
        live, lists, firsts = [], [], []
        for j, s in enumerate(searches):
            if s.lo >= s.hi:  # no eligible window: the oracle's widened answer
                out[members[j]] = widened_search(index.database, s.query, s.start_pose,
                                                 index.config)
                continue
            dist = _centroid_dist(mi, s.y32)
            cand, count = _candidate_lists(s, _nearest_lists(dist[0] + dist[1], width), near)
            if cand.size == 0:  # (none among the near lists; the caller's near was small)
                out[members[j]] = oracle_search(index.database, s.query, s.start_pose,
                                                index.config)
                continue
            first = _first_round(s, count, nprobe, max_probe)
            if by_bound > 0 and not mi.scaled:
                extra = s.lists_eligible(_bound_lists(mi, *dist, cand[:first], by_bound))[0]
                cand, first = _probe_next(cand, first, extra, mi.ivf.nlist), first + extra.size
            live.append(j)
            lists.append(cand)
            firsts.append(first)
        if by_bound > 0 and mi.scaled and live:
            later = [cand[first:] for cand, first in zip(lists, firsts)]
            bounds = _lists_bound([searches[j] for j in live], later)
            for n, (rest, lb) in enumerate(zip(later, bounds)):
                extra = rest[np.sort(lb.argsort(kind="stable")[:by_bound])]  # nearest first
                lists[n] = _probe_next(lists[n], firsts[n], extra, mi.ivf.nlist)
                firsts[n] += extra.size
        found, rests = [], []
        for j, cand, first in zip(live, lists, firsts):
            frames, rest = searches[j].retrieve(cand[:first], k)
            searches[j].probed = first
            if walk > 0 and frames.size:  # (faiss answers the least index distance first)
                frames = np.concatenate([frames, searches[j].neighbours(frames[0], walk)])
            found.append(frames)
            rests.append(rest)
        _score([searches[j] for j in live], found)
        for n, j in enumerate(live):
            s, i = searches[j], members[j]
            bounded, rounds, k_used = True, 1, k
            if s.best[0] > rests[n]:  # far from the data: index_search's rounds, from here
                bounded, rounds, k_used = s.run(lists[n], firsts[n], k, k_max, max_probe,
                                                max_rounds, first_rest=rests[n])
            fallback = not bounded and oracle_fallback
            if traces is not None:
                traces[i].update(rounds=rounds, k=k_used, nprobe=s.probed,
                                 candidates=s.candidates, certified=False, fallback=fallback)
            out[i] = (oracle_search(index.database, queries[i], poses[i], index.config)
                      if fallback else s.match())
    return out


def _search_one(
    index: MatchIndex,
    query: Query,
    start_pose: np.ndarray | None = None,
    *,
    exact: bool = True,
    k: int | None = None,
    nprobe: int | None = None,
    near: int | None = None,
    max_probe: int | None = None,
    k_max: int = 1024,
    max_rounds: int = 8,
    by_bound: int | None = None,
    walk: int | None = None,
    oracle_fallback: bool = True,
    trace: dict | None = None,
) -> Match | None:
    """Best window through the mode's index.  When no window is within the frequency
    ratio, the oracle's widened answer (cost.widened_search); None only for a mode
    without valid windows.

    exact=True (the default; verify): the answer is the oracle's.  Probes the
    lists nearest the query holding nprobe lists' worth of eligible windows,
    then, while the bounds cannot prove the best so far optimal over the whole
    database, the lists whose bound is below it and a larger k; when max_probe
    lists and k_max do not settle it, the oracle answers.
    exact=False (the server's latency path): index_search_many of this one query:
    the same among the ``near`` nearest lists only, done early for queries near the data.
    oracle_fallback=False (with exact=False: the server's latency bound) answers
    the best window found instead of asking the oracle (a brute-force scan, tens
    of ms on a large database).  Measured agreement with the oracle: benchmarks/bench_build.py.
    ``trace`` (a dict) receives rounds, k, nprobe (lists probed), candidates,
    certified (proven optimal over the whole database), fallback (oracle).
    """
    if not exact:
        return _search_many(index, [query], None if start_pose is None else [start_pose],
                                 k=k, nprobe=nprobe, near=near, max_probe=max_probe,
                                 k_max=k_max, max_rounds=max_rounds,
                                 by_bound=by_bound, walk=walk,
                                 oracle_fallback=oracle_fallback,
                                 traces=None if trace is None else [trace])[0]
    _query_check(index.database, query, start_pose)
    _, nprobe, max_probe, k, _, _ = _policy((query.scaled, start_pose is not None),
                                            dict(nprobe=nprobe, max_probe=max_probe, k=k))
    search = _searches(index, [query], [start_pose])[0]
    if search.lo >= search.hi:
        return widened_search(index.database, query, start_pose, index.config)
    lists, count = _candidate_lists(search, None, None)
    if lists.size == 0:
        return widened_search(index.database, query, start_pose, index.config)
    first = _first_round(search, count, nprobe, max_probe)
    bounded, rounds, k = search.run(lists, first, k, k_max, max_probe, max_rounds)
    if trace is not None:
        trace.update(rounds=rounds, k=k, nprobe=search.probed, candidates=search.candidates,
                     certified=bounded, fallback=not bounded)
    if not bounded:
        return oracle_search(index.database, query, start_pose, index.config)
    return search.match()


def _unbounded(index: MatchIndex) -> MatchIndex:
    """The index with the paper's unbounded pose term: what its lists and bounds are built
    for (the same arrays; cached on the index)."""
    inner = index.__dict__.get("_unbounded")
    if inner is None:
        inner = MatchIndex(index.database, replace(index.config, max_pose_cost=None), index.modes)
        index.__dict__["_unbounded"] = inner
    return inner


def _needs_free(index: MatchIndex, query: Query, posed: Match | None) -> bool:
    """Whether the pose-free optimum plus the bound could beat posed (the unbounded pose
    optimum): not when posed costs at most the bound over the least possible rest (the
    frequency term is at least lambda2, the phase and speed terms at least 0)."""
    if posed is None:
        return False
    floor = index.config.lambda_frequency if query.scaled else 0.0
    return posed.cost > floor + index.config.max_pose_cost


def _bounded(index: MatchIndex, query: Query, start_pose, posed: Match, free: Match | None
             ) -> Match:
    """The optimum of the bounded cost: the better of the unbounded pose optimum and the
    pose-free optimum (min over k of min(a_k, b_k) = min(min a, min b)), both costed again
    with the bounded term by cost_rows (the oracle's arithmetic and tie-break)."""
    if free is None or free.frame == posed.frame:
        frames = np.array([posed.frame])
    else:
        frames = np.array([posed.frame, free.frame])
    db = index.database
    windows = db.windows(query.scaled)
    phase, pose, freq, _ = cost_rows(query.window, query.frequency, query.scaled, start_pose,
                                     windows.vectors[frames], db.pose[frames],
                                     db.frequency[frames], index.config)
    i = int(np.lexsort((frames, phase + pose + freq))[0])
    found = _match_make(db, query, int(frames[i]), phase[i], pose[i], freq[i])
    found.widened, found.widened_ratio = posed.widened, posed.widened_ratio
    if found.widened:
        f = float(db.frequency[found.frame])
        found.widened_ratio = max(query.frequency / f, f / query.frequency)
    return found


def index_search(index: MatchIndex, query: Query, start_pose: np.ndarray | None = None,
                 **search) -> Match | None:
    """Best window through the mode's index (_search_one: exact=True by default, the proven
    path; exact=False the server's latency path).  With a bounded pose term
    (MatchConfig.max_pose_cost) and a start pose: the better of the pose search and, where
    it could win, the pose-free search plus the bound, each on the unbounded index."""
    if start_pose is None or index.config.max_pose_cost is None:
        return _search_one(index, query, start_pose, **search)
    inner = _unbounded(index)
    trace = search.pop("trace", None)
    posed = _search_one(inner, query, start_pose, trace=trace, **search)
    if not _needs_free(index, query, posed):
        return posed
    free = _search_one(inner, query, None, **search)
    if trace is not None:
        trace["pose_bound"] = True
    return _bounded(index, query, start_pose, posed, free)


def index_search_many(index: MatchIndex, queries: list[Query],
                      start_poses: list | np.ndarray | None = None, **search
                      ) -> list[Match | None]:
    """_search_many (index_search(exact=False) of every query, the first round's numpy work
    done for all at once: the server's rounds), with the bounded pose term as index_search."""
    if start_poses is None or index.config.max_pose_cost is None:
        return _search_many(index, queries, start_poses, **search)
    inner = _unbounded(index)
    poses = list(start_poses)
    found = _search_many(inner, queries, poses, **search)
    again = [i for i, (q, p, m) in enumerate(zip(queries, poses, found))
             if p is not None and _needs_free(index, q, m)]
    if again:
        kw = {k: v for k, v in search.items() if k != "traces"}
        free = _search_many(inner, [queries[i] for i in again], None, **kw)
        for i, m in zip(again, free):
            found[i] = _bounded(index, queries[i], poses[i], found[i], m)
    return found


# ----------------------------------------------------------------------------- save / load

_DB_ARRAYS = ("cycle_vectors", "cycle_frames", "cycle_valid", "fixed_vectors", "fixed_frames",
              "fixed_valid", "frequency", "pose", "clip_starts", "clip_lengths")
_MODE_ARRAYS = ("mean", "basis", "layout", "frame", "frequency", "edges", "centroids", "keys",
                "radius", "fmin", "fmax")


def index_save(index: MatchIndex, directory: str | Path) -> list[str]:
    """Write the index into directory (no pickle): .npy arrays, .faiss indices,
    matching.json.  Returns the file names written."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    db = index.database
    arrays = {
        "cycle_vectors": db.cycle.vectors, "cycle_frames": db.cycle.frames,
        "cycle_valid": db.cycle.valid, "fixed_vectors": db.fixed.vectors,
        "fixed_frames": db.fixed.frames, "fixed_valid": db.fixed.valid,
        "frequency": db.frequency, "pose": db.pose, "clip_starts": db.clip_starts,
        "clip_lengths": db.clip_lengths,
    }
    files = []
    for name, arr in arrays.items():
        np.save(out / f"{name}.npy", np.ascontiguousarray(arr), allow_pickle=False)
        files.append(f"{name}.npy")
    modes = {}
    for name, mi in index.modes.items():
        faiss.write_index(mi.ivf, str(out / f"{name}.faiss"))
        files.append(f"{name}.faiss")
        for key in _MODE_ARRAYS:
            np.save(out / f"{name}_{key}.npy", getattr(mi, key), allow_pickle=False)
            files.append(f"{name}_{key}.npy")
        modes[name] = {"norm_max": mi.norm_max, "code_error": mi.code_error,
                       "fweight": mi.fweight}
    meta = {
        "format": "phasematch.matching",
        "format_version": FORMAT_VERSION,
        "fps": db.fps,
        "window_config": asdict(db.window_config),
        "match_config": asdict(index.config),
        "modes": modes,
        "files": files,
    }
    (out / "matching.json").write_text(json.dumps(meta, indent=2))
    return files + ["matching.json"]


def index_load(directory: str | Path, *, mmap: bool = False) -> MatchIndex:
    """mmap: map the arrays and the inverted lists instead of reading them (read-only; only
    the pages a search touches become resident: the server's memory and start time)."""
    src = Path(directory)
    meta = json.loads((src / "matching.json").read_text())
    if meta.get("format") != "phasematch.matching":
        raise ValueError(f"{src}: not a phasematch matching index")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{src}: matching index format {meta.get('format_version')}, this "
                         f"phasematch reads {FORMAT_VERSION}: rebuild the bundle's indices "
                         f"with `phasematch reindex` (same model, no training)")

    def load(name: str) -> np.ndarray:
        a = np.load(src / f"{name}.npy", allow_pickle=False, mmap_mode="r" if mmap else None)
        # a plain ndarray view of the map: np.memmap's Python __getitem__ cost about 60 us
        # per server request (the searches index these arrays a few times each)
        return a.view(np.ndarray) if mmap else a

    a = {name: load(name) for name in _DB_ARRAYS}
    db = MatchDatabase(
        cycle=Windows(a["cycle_vectors"], a["cycle_frames"], a["cycle_valid"], scaled=True),
        fixed=Windows(a["fixed_vectors"], a["fixed_frames"], a["fixed_valid"], scaled=False),
        frequency=a["frequency"], pose=a["pose"], clip_starts=a["clip_starts"],
        clip_lengths=a["clip_lengths"], fps=float(meta["fps"]),
        window_config=WindowConfig(**meta["window_config"]),
    )
    modes = {}
    for name, (scaled, posed) in _MODES.items():
        ivf = faiss.read_index(str(src / f"{name}.faiss"), faiss.IO_FLAG_MMAP if mmap else 0)
        arrays = {key: np.load(src / f"{name}_{key}.npy", allow_pickle=False)
                  for key in _MODE_ARRAYS}
        info = meta["modes"][name]
        modes[name] = ModeIndex(scaled=scaled, posed=posed, ivf=ivf,
                                norm_max=float(info["norm_max"]),
                                code_error=float(info["code_error"]),
                                fweight=float(info["fweight"]),
                                **arrays)
    return MatchIndex(database=db, config=MatchConfig(**meta["match_config"]), modes=modes)


def index_verify(
    index: MatchIndex,
    queries: list[Query],
    start_poses: np.ndarray | list | None = None,
    **search,
) -> dict:
    """Index against oracle on the given queries: agreement (same frame),
    worst relative cost excess, fallbacks, and queries with no eligible window (answered
    widened, both sides)."""
    same = none = fallbacks = certified = 0
    worst = 0.0
    for i, query in enumerate(queries):
        pose = None if start_poses is None else start_poses[i]
        trace: dict = {}
        got = index_search(index, query, pose, trace=trace, **search)
        want = oracle_search(index.database, query, pose, index.config)
        fallbacks += bool(trace.get("fallback"))
        certified += bool(trace.get("certified"))
        if want is None or got is None:
            same += want is None and got is None
            none += want is None
            continue
        same += got.frame == want.frame and got.widened == want.widened
        none += want.widened
        worst = max(worst, (got.cost - want.cost) / max(abs(want.cost), 1e-12))
    n = len(queries)
    return {"queries": n, "agreement": same / max(n, 1), "worst_excess": worst,
            "certified": certified / max(n, 1), "fallbacks": fallbacks, "no_eligible": none}
