"""One query's search through a mode's index: rounds of lists, k smallest bounds, exact costs.

A round takes the k smallest bounds among eligible windows of the probed lists (ids in the
frequency range and, with a tag filter, in its subset), evaluates them with ``cost_rows``
(the oracle's own arithmetic and tie-break) and stops once the best exact cost is <= every
bound left (the k-th index distance + lambda2 + b_min for windows not evaluated, the list
bounds for lists not probed).
"""

from __future__ import annotations

import math

import faiss
import numpy as np

from .bounds import index_vectors, padded
from .controls import TagFilter
from .cost import CostRows, Match, cost_rows, make_match, side_points
from .mode_index import MatchIndex
from .windows import Query

__all__ = ["QuerySearch", "lists_bound", "query_searches", "score"]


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


def lists_bound(searches: list[QuerySearch], lists: list[np.ndarray]) -> list[np.ndarray]:
    """Per search, a lower bound of the full cost of any eligible member of each of its
    lists, for all the searches (one mode) at once: per block of y the triangle inequality,
    (|y_b - c_b| - radius_b)^2, summed, or the least frequency term of the list's range."""
    s0 = searches[0]
    mi, cfg = s0.mi, s0.index.config
    if len(searches) == 1:
        flat, y, tol, fi = lists[0], s0.y, s0.tol, s0.query.frequency
        floor, side_floor = s0.floor, s0.side_floor
    else:
        owner = np.repeat(np.arange(len(searches)), [a.size for a in lists])
        flat = np.concatenate(lists)
        y = np.stack([s.y for s in searches])[owner]
        tol = np.array([s.tol for s in searches])[owner][:, None]
        fi = np.array([s.query.frequency for s in searches])[owner]
        floor = np.array([s.floor for s in searches])[owner]  # (the side's differs by query)
        side_floor = np.array([s.side_floor for s in searches])[owner]
    sq = np.add.reduceat(np.square(mi.centroids[flat] - y), mi.edges[:-1], axis=1)  # (n, B)
    terms = np.square(np.maximum(0.0, np.sqrt(sq) - mi.radius[flat] - tol))
    bound = terms.sum(1)
    if s0.query.scaled:
        l2 = bound - terms[:, -1] if mi.fweight > 0 else bound  # without the frequency block
        fmin, fmax = mi.fmin[flat], mi.fmax[flat]
        ratio = np.where(fi < fmin, fmin / fi, np.where(fi > fmax, fi / fmax, 1.0))
        by_range = l2 + cfg.lambda_frequency * np.minimum(ratio, cfg.max_frequency_ratio)
        by_range += mi.bias_min + side_floor
        bound = np.maximum(bound + floor, by_range)
    else:  # (b_min, the side's floor)
        bound = bound + floor
    if len(lists) == 1:
        return [bound]
    ends = np.cumsum([a.size for a in lists])
    return [bound[e - a.size : e] for a, e in zip(lists, ends)]


class QuerySearch:
    """One query's search state: the eligible ids (a frequency range, a tag filter's subset),
    the best exact cost so far."""

    def __init__(self, index: MatchIndex, query: Query, start_pose, y: np.ndarray,
                 y32: np.ndarray, tag_filter: TagFilter | None = None):
        """y: the query's index vector, y32 the same as the IVF's vectors (see query_searches)."""
        db, cfg = index.database, index.config
        self.index, self.query, self.start_pose = index, query, start_pose
        self.mi = mi = index.mode(query.scaled, start_pose is not None)
        self.windows = db.windows(query.scaled)
        self.ids = mi.subset(tag_filter, db.controls)
        self.allowed = db.starts(query.scaled, tag_filter)  # frames (the walk's neighbours)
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
        # an index without the side's coordinates (from before them) leaves the side term to
        # the rows' cost: every window then pays at least its constant (cost.side_constant)
        self.side_floor = 0.0 if mi.side_axis else db.side_constant(query)
        self.floor += mi.bias_min + self.side_floor
        self.count = self.ids.in_range(self.lo, self.hi)  # eligible ids
        # cost, frame, phase, pose, frequency and bias terms
        self.best = (np.inf, -1, 0.0, 0.0, 0.0, 0.0)
        self.candidates = self.probed = 0

    def lists_for(self, count: int) -> int:
        """A policy's number of lists (max_probe) in lists' worth of eligible windows, as its
        nprobe: under a tag filter that keeps a share p of the ids, count / p lists (at most
        all), so that a filtered search may read as many eligible windows (without it, the
        exact policy fell back to the oracle on 1 in 12 queries keeping half the frames)."""
        ids, mi = self.ids, self.mi
        if ids is mi.all_ids or ids.total == 0:
            return count
        return min(mi.ivf.nlist, -(-count * mi.frame.size // ids.total))

    def params(self, width: int) -> faiss.SearchParametersIVF:
        return self.mi.search_params(width, self.lo, self.hi, self.ids)

    def lists_eligible(self, lists: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The lists holding eligible windows (ids in [lo, hi) of the subset), and how many
        each."""
        ids = self.ids
        if self.everything:
            count = ids.sizes[lists]
        else:  # (a binary search of the keys per list bound cost 4x as much)
            count = ids.count_below(self.hi, lists) - ids.count_below(self.lo, lists)
        keep = count > 0
        return lists[keep], count[keep]

    def lists_bound(self, lists: np.ndarray) -> np.ndarray:
        """Lower bound of the full cost of any eligible member of each list."""
        return lists_bound([self], [lists])[0]

    def retrieve(self, lists: np.ndarray, k: int) -> tuple[np.ndarray, float]:
        """Frames of the k smallest bounds among the lists' eligible windows, and the bound
        of the members left (inf when none is)."""
        mi = self.mi
        k = max(1, min(k, self.count))
        dist, ids = _faiss_search(mi.ivf, self.y32, k, lists, self.params(lists.size))
        got = ids >= 0
        frames = mi.frame[ids[got]]
        self.candidates += frames.size
        if not got.all():
            return frames, np.inf
        gap = np.sqrt(max(0.0, float(dist[-1]))) - self.tol - mi.code_error
        return frames, max(0.0, gap) ** 2 + self.floor

    def keep_best(self, frames: np.ndarray, terms: CostRows) -> None:
        """Keep the cheapest of frames (their terms from cost_rows; ties: lowest frame)."""
        if frames.size:
            cost = terms.total()
            cost[~terms.eligible] = np.inf
            i = np.lexsort((frames, cost))[0]
            if (cost[i], frames[i]) < self.best[:2]:
                self.best = (float(cost[i]), int(frames[i]), *(t[i] for t in terms[:4]))

    def evaluate(self, lists: np.ndarray, k: int) -> float:
        """Exact costs of the k smallest bounds in lists; returns the bound of the rest."""
        frames, rest = self.retrieve(lists, k)
        score([self], [frames])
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
        """The candidate windows within radius frames of frame f, but f (a window's
        neighbours in time lie near it, yet often in other lists)."""
        lo, hi = max(0, f - radius), min(self.allowed.size, f + radius + 1)
        keep = self.allowed[lo:hi].copy()
        keep[f - lo] = False
        return np.arange(lo, hi)[keep]

    def match(self) -> Match | None:
        if self.best[1] < 0:
            return None
        return make_match(self.index.database, self.query, self.best[1], *self.best[2:])


def score(searches: list[QuerySearch], found: list[np.ndarray]) -> None:
    """Exact costs of each search's frames (one mode), in one cost_rows call for all."""
    sizes = [f.size for f in found]
    if not sum(sizes):
        return
    s0 = searches[0]
    db, cfg = s0.index.database, s0.index.config
    if len(searches) == 1:
        f = found[0]
        s0.keep_best(f, cost_rows(s0.query.window, s0.query.frequency, s0.query.scaled,
                                  s0.start_pose, s0.windows.vectors[f], db.pose[f],
                                  db.frequency[f], cfg, bias=db.row_bias(f, s0.query.side)))
        return
    frames = np.concatenate(found)
    window = np.stack([s.query.window for s in searches])
    freq = np.array([s.query.frequency for s in searches])
    pose = None if s0.start_pose is None else np.stack(
        [np.asarray(s.start_pose, dtype=np.float64) for s in searches])
    terms = cost_rows(window, freq, s0.query.scaled, pose, s0.windows.vectors[frames],
                      db.pose[frames], db.frequency[frames], cfg, counts=np.array(sizes),
                      bias=db.row_bias(frames, np.repeat(
                          [np.nan if s.query.side is None else s.query.side for s in searches], sizes)))
    ends = np.cumsum(sizes)
    for s, f, lo, hi in zip(searches, found, ends - sizes, ends):
        if f.size:
            s.keep_best(f, CostRows(*(t[lo:hi] for t in terms)))


def query_searches(index: MatchIndex, queries: list[Query], poses: list,
                   filters: list | None = None) -> list[QuerySearch]:
    """The searches of queries of one mode (filters: each one's TagFilter or None), their
    index vectors y (bounds.py's y of x = [Q, sqrt(l1) J (, 0 for the bias)]) computed
    together."""
    mi = index.mode(queries[0].scaled, poses[0] is not None)
    if len(queries) == 1:
        q = queries[0].window[None].astype(np.float64)
    else:
        q = np.stack([query.window for query in queries]).astype(np.float64)
    if mi.posed:
        scale = index.database.layout(mi.scaled, index.config).index_scale()
        j = np.asarray(poses, dtype=np.float64) * scale
        q = np.concatenate([q, j], axis=1)
    if mi.bias_axis:  # (the query's bias coordinate: 0)
        q = np.concatenate([q, np.zeros((q.shape[0], 1))], axis=1)
    if mi.side_axis:
        sides = [np.nan if query.side is None else query.side for query in queries]
        q = np.concatenate([q, side_points(sides, index.database.side_weight, row=False)], axis=1)
    y = index_vectors(q - mi.mean, mi.basis, mi.layout)
    if mi.fweight > 0:
        f = np.array([query.frequency for query in queries])
        y = np.concatenate([y, mi.fweight * np.log(f)[:, None]], axis=1)
    y32 = padded(y, mi.ivf.d)  # (one array for all: the IVF's vectors, _mode_build)
    filters = [None] * len(queries) if filters is None else filters
    return [QuerySearch(index, query, pose, row, row32, tag_filter)
            for query, pose, row, row32, tag_filter in zip(queries, poses, y, y32, filters)]
