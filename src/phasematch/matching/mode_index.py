"""The index of one database: per mode an IVF over the cost's lower bounds (bounds.py).

Ids are ranks in frequency order, so the frequency-ratio exclusion is one id range, and
windows that may not start a segment (invalid, blocked) are not in the index.  A request's
tag filter is a subset of the ids (``IdSubset``, one per distinct filter, cached): faiss
scans its bitmap (and the id range), and each list's count of eligible ids is the
subset's.  Lists are ranked for a query by the distance of
their centroids and by a two-block bound over y's leading coordinates: far from the data
(a human query over the dog's windows) the bound ranks the outlying lists better.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import faiss
import numpy as np

from .controls import FrameControls, TagFilter
from .cost import MatchConfig, MatchDatabase
from .policy import DEFAULT_POLICY, SearchPolicy

__all__ = ["MODES", "IdSubset", "MatchIndex", "ModeIndex", "nearest_lists"]

# The four modes by name: (frequency scaling, start pose).
MODES = {"cycle_pose": (True, True), "cycle": (True, False), "fixed_pose": (False, True),
         "fixed": (False, False)}
# Lists are ranked (centroid_distances, bound_lists) by y's first _RANK coordinates in the
# fixed modes (all of a scaled mode's), as two blocks: the first _HEAD and the rest.  Fewer
# coordinates rank faster and worse; 32 of the fixed modes' 100 gave answers as good as all.
_HEAD, _RANK = 16, 32


class IdSubset:
    """Ids of one mode that may start a segment (every id, or a tag filter's): how many of
    them each list holds (``sizes``) and below any id (``count_below``: scaled modes, whose
    frequency range is an id range), and faiss's selector bitmap of them.  A filter's costs
    about 1.9 MB per scaled mode of the dog's 169,000 ids (its table), 0.9 MB per fixed one."""

    def __init__(self, list_of: np.ndarray, nlist: int, member: np.ndarray | None,
                 scaled: bool):
        """list_of (n,): each id's list (shared, not copied); member (n,) bool, None for
        every id."""
        self.member, self.nlist, self._list_of = member, nlist, list_of
        self.total = int(list_of.size if member is None else member.sum())
        self.sizes = np.bincount(list_of if member is None else list_of[member],
                                 minlength=nlist)
        self.bitmap = None if member is None else np.packbits(member, bitorder="little")
        self._cum = None if member is None else np.concatenate(
            [[0], np.cumsum(member, dtype=np.int32)])
        self.cell = self._prefix = None
        if scaled:
            n = max(list_of.size, 1)
            self.cell = cell = max(1, -(-n // 256))  # 256 cells: a table of 1 MB at 1024 lists
            cells = n // cell + 1
            at = np.arange(list_of.size) // cell * nlist + list_of
            if member is not None:
                at = at[member]
            per_cell = np.bincount(at, minlength=cells * nlist).reshape(cells, nlist)
            self._prefix = np.zeros((cells + 1, nlist), dtype=np.int32)
            np.cumsum(per_cell, axis=0, out=self._prefix[1:])

    def in_range(self, lo: int, hi: int) -> int:
        """How many member ids lie in [lo, hi)."""
        if self._cum is None:
            return max(0, hi - lo)
        return max(0, int(self._cum[hi]) - int(self._cum[lo]))

    def count_below(self, x: int, lists: np.ndarray) -> np.ndarray:
        """How many member ids below x each of lists holds: the table's count at x's cell,
        plus the members from the cell's start to x (fewer than cell) counted directly."""
        g = x // self.cell
        rest = self._list_of[g * self.cell : x]
        if self.member is not None:
            rest = rest[self.member[g * self.cell : x]]
        return self._prefix[g, lists] + np.bincount(rest, minlength=self.nlist)[lists]


@dataclass(eq=False)
class ModeIndex:
    scaled: bool
    posed: bool
    ivf: faiss.IndexIVF  # y (d + m + 1 dims, zero-padded to a multiple of 8) as fp16 codes;
    # ids are ranks in frequency order
    mean: np.ndarray  # (X,) float64
    basis: np.ndarray  # (X, A) float64, orthonormal principal axes, descending variance
    layout: np.ndarray  # (m + 1,) int64: d, then band edges up to A (see axis_layout)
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
    fweight: float  # scaled modes: y's last coordinate is fweight * log f (see frequency_weight)
    bias_min: float = 0.0  # b_min: every bound adds it (the least bias of the database)
    bias_axis: bool = False  # x ends with sqrt(b_k - b_min) (the query's: 0; bounds.py)
    side_axis: bool = False  # x ends with the side term's 3 coordinates (cost.side_points)
    sizes: np.ndarray = field(init=False, repr=False)  # (nlist,) members per list
    # every id (an IdSubset): sizes, count_below (scaled modes: per list the count below each
    # multiple of _cell); the list of every id; the tag filters' subsets, cached
    all_ids: IdSubset = field(init=False, repr=False)
    _cell: int = field(init=False, repr=False)
    _list_of: np.ndarray = field(init=False, repr=False)  # (n,) int64
    _subsets: dict = field(init=False, repr=False, default_factory=dict)
    # for centroid_distances and bound_lists: y's coordinates up to _rank cut into two blocks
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
    # per thread: faiss search parameters, reused (see search_params)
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
        self._list_of = np.empty(self.frame.size, dtype=np.int64)
        self._list_of[keys % n] = keys // n
        self.all_ids = IdSubset(self._list_of, nlist, None, self.scaled)
        self.sizes, self._cell = self.all_ids.sizes, self.all_ids.cell

    def count_below(self, x: int, lists: np.ndarray) -> np.ndarray:
        """How many ids below x each of lists holds (IdSubset.count_below)."""
        return self.all_ids.count_below(x, lists)

    def subset(self, tag_filter: TagFilter | None, controls: FrameControls) -> IdSubset:
        """The ids whose frames pass tag_filter (every id without one, or when all pass);
        cached per filter (a game uses few; building one costs a pass over the ids)."""
        if tag_filter is None or tag_filter.is_empty():
            return self.all_ids
        found = self._subsets.get(tag_filter)
        if found is None:
            member = tag_filter.eligible(controls)[self.frame]
            found = (self.all_ids if member.all() else
                     IdSubset(self._list_of, self.ivf.nlist, member, self.scaled))
            if len(self._subsets) >= 32:  # (a bound on the cache, not a policy)
                self._subsets.pop(next(iter(self._subsets)), None)
            self._subsets[tag_filter] = found
        return found

    def search_params(self, width: int, lo: int, hi: int,
                      ids: IdSubset | None = None) -> faiss.SearchParametersIVF:
        """Search parameters for up to width lists and ids in [lo, hi) (every id when that is
        all of them) of ``ids`` (a tag filter's subset; None: every id): objects of this
        index, one per thread, width (at least 64 lists, else a power of two) and subset,
        reused (creating one and setting its selector through faiss's wrapper cost 12 us, a
        tenth of a server query's search)."""
        ids = self.all_ids if ids is None else ids
        everything = lo == 0 and hi == self.frame.size
        width = min(max(64, 1 << max(0, int(width) - 1).bit_length()), self.ivf.nlist)
        cache = self._params.__dict__.setdefault("by_width", {})
        key = (width, everything, None if ids is self.all_ids else id(ids))
        entry = cache.get(key)
        if entry is None or entry[2] is not ids:
            params, selector, keep = faiss.SearchParametersIVF(), None, []
            params.nprobe = width
            if not everything:
                # assume_sorted: each list holds its ids ascending (added in id order), so
                # faiss bisects a list to the range instead of testing every member
                selector = faiss.IDSelectorRange(0, 1, True)
                keep.append(selector)
            if ids.bitmap is not None:  # the filter's ids (and, not bisected, the range)
                bitmap = faiss.IDSelectorBitmap(ids.bitmap)
                keep.append(bitmap)
                if selector is not None:
                    keep.append(faiss.IDSelectorAnd(selector, bitmap))
            if keep:
                params.sel = keep[-1]
            # (held: the wrappers of And's operands do not keep them alive)
            entry = cache[key] = (params, selector, ids, keep)
            if len(cache) > 256:
                cache.pop(next(iter(cache)))
        params, selector = entry[:2]
        if selector is not None:
            selector.imin, selector.imax = lo, hi
        return params

    def centroid_distances(self, y32: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """|c_H - y_H|^2 and |c_T - y_T|^2 for every list's centroid c (float32), H the first
        self._head coordinates of y, T the next up to self._rank (see _RANK): matrix-vector
        products (faiss's flat quantizer took 130 us over the 7,900 lists of a fixed mode),
        one query at a time so that a query's lists do not depend on the batch it came in."""
        h, t = y32[: self._head], y32[self._head : self._rank]
        head = self._h32 @ h
        head += self._h32_norms
        head += h @ h
        tail = self._t32 @ t
        tail += self._t32_norms
        tail += t @ t
        return head, tail

    def two_block_bound(self, head: np.ndarray, tail: np.ndarray) -> np.ndarray:
        """Per list, a lower bound of |y - m|^2 over y's first self._rank coordinates for any
        member m, from centroid_distances's head and tail: (|y_B - c_B| - radius_B)^2 summed
        over both blocks (float32; inf for an empty list).  It ranks lists (bound_lists); the
        search's own bounds are lists_bound's."""
        bound = np.empty_like(head)
        for block, radius, out in ((head, self._r_head, bound), (tail, self._r_tail, None)):
            gap = np.sqrt(np.maximum(block, 0.0))
            gap -= radius
            np.maximum(gap, 0.0, out=gap)
            if out is None:
                bound += np.square(gap, out=gap)
            else:
                np.square(gap, out=out)
        return bound

    def bound_lists(self, head: np.ndarray, tail: np.ndarray, taken: np.ndarray,
                    count: int) -> tuple[np.ndarray, np.ndarray]:
        """The count lists not in taken of the least two_block_bound, least first, and every
        list's bound (inf for those taken).  Far from the data a list's centroid distance
        misranks where the optimum is (a human query's optimum in a fixed mode lay in the
        2,093rd nearest list, whose bound ranked 93rd): the bound ranks the outlying lists
        better, the centroid distance the rest."""
        bound = self.two_block_bound(head, tail)
        bound[taken] = np.inf
        count = min(count, bound.size - taken.size)  # (empty lists among them: inf, last)
        if count <= 0:
            return np.empty(0, dtype=np.int64), bound
        lowest = np.argpartition(bound, count - 1)[:count]
        return lowest[np.argsort(bound[lowest], kind="stable")], bound


def nearest_lists(dist: np.ndarray, width: int) -> np.ndarray:
    """The width lists of the least dist (centroid_distances's), nearest first."""
    if width < dist.size:
        nearest = np.argpartition(dist, width - 1)[:width]
        return nearest[np.argsort(dist[nearest], kind="stable")]
    return np.argsort(dist, kind="stable")




@dataclass(eq=False)
class MatchIndex:
    database: MatchDatabase
    config: MatchConfig
    modes: dict[str, ModeIndex]
    policy: SearchPolicy = DEFAULT_POLICY  # calibrated at build (calibrate.py)
    calibration: dict | None = None  # what calibrate measured, as stored in matching.json

    def mode(self, scaled: bool, posed: bool) -> ModeIndex:
        return self.modes[("cycle" if scaled else "fixed") + ("_pose" if posed else "")]
