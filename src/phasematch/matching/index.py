"""Indexed search: FAISS IVF over PCA lower bounds, checked against the oracle's cost.

One index per mode (frequency scaling yes/no x start pose yes/no).  The
first two cost terms are one squared L2 distance between x = [Q, sqrt(l1) J]
vectors.  The IVF stores each x as y = [z, r]: z = B^T (x - m), its
coordinates on the d leading principal axes of the database, and r, the norm
of what they miss.  Since the rest is orthogonal, |r_q - r_x| <= its true
distance, so ||y_q - y_x||^2 <= ||q - x||^2: every index distance is a lower
bound of the exact L2 part, at d + 1 floats per window (the machine's memory
bandwidth, not arithmetic, sets the cost of a scan).

Every list also has a lower bound for all its members: y is cut into blocks
(coordinates 0-2, 2-4, 4-8, ..., z's rest, r) and in each block the triangle
inequality gives (|y_q,b - c_b| - radius_b)^2, summed; plus the least
frequency term of the list's frequency range; lists outside the eligible
range are skipped.  Ids are ranks in frequency order, so the ratio <= 1.5
exclusion is one IDSelectorRange; invalid windows are not in the index.

A search probes the lists nearest the query, takes the k smallest bounds
among eligible windows there, evaluates their exact cost with
``cost_terms`` (the oracle's own function and tie-break), and stops once the
best exact cost is <= every bound left (the k-th index distance +
lambda_frequency for windows not evaluated, the least list bound for lists
not probed): then the answer is provably the oracle's.  Otherwise it probes
the lists whose bound is below the best so far and widens k, within a budget
(exact=False, the server's setting) or without one (exact=True, falling back
to the oracle after max_rounds).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import faiss
import numpy as np

from .cost import MatchConfig, MatchDatabase, Match, _match_make, _query_check, cost_terms
from .cost import oracle_search
from .windows import Query, WindowConfig, Windows

__all__ = ["ModeIndex", "MatchIndex", "build_index", "index_search", "index_save", "index_load",
           "index_verify"]

FORMAT_VERSION = 1
_MODES = {"cycle_pose": (True, True), "cycle": (True, False), "fixed_pose": (False, True),
          "fixed": (False, False)}


@dataclass
class ModeIndex:
    scaled: bool
    posed: bool
    ivf: faiss.IndexIVFFlat  # over y = [z, r] (d + 1 dims); ids are ranks in frequency order
    mean: np.ndarray  # (X,) float64
    basis: np.ndarray  # (X, d) float64, orthonormal columns, descending variance
    frame: np.ndarray  # (n,) int64, id -> database frame (valid frames only)
    frequency: np.ndarray  # (n,) float64, ascending, frequency of each id
    edges: np.ndarray  # (B + 1,) int64, block edges over y's d + 1 coordinates
    centroids: np.ndarray  # (nlist, d + 1) float64
    radius: np.ndarray  # (nlist, B) float64, max |y_b - c_b| over the list; nan when empty
    fmin: np.ndarray  # (nlist,) float64
    fmax: np.ndarray  # (nlist,) float64
    norm_max: float  # max |y| over the database, sets the rounding tolerance
    _blocks: np.ndarray = field(init=False, repr=False)  # (d + 1, B) block indicator

    def __post_init__(self) -> None:
        dim, nb = int(self.edges[-1]), self.edges.size - 1
        self._blocks = np.zeros((dim, nb))
        for b in range(nb):
            self._blocks[self.edges[b] : self.edges[b + 1], b] = 1.0


@dataclass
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


def _edges_make(dims: int) -> np.ndarray:
    heads = [e for e in (0, 2, 4, 8, 16, 32, 64) if e < dims]
    return np.array(heads + [dims, dims + 1], dtype=np.int64)


def _segments_reduce(ufunc, values: np.ndarray, starts: np.ndarray, counts: np.ndarray,
                     empty: float) -> np.ndarray:
    """ufunc over the consecutive segments of values (sorted by list); empty lists get empty."""
    shape = (counts.size,) + values.shape[1:]
    out = np.full(shape, empty, dtype=np.float64)
    full = counts > 0
    out[full] = ufunc.reduceat(values, starts[full], axis=0)
    return out


def _mode_build(database: MatchDatabase, config: MatchConfig, scaled: bool, posed: bool,
                frame: np.ndarray, freq: np.ndarray, mean: np.ndarray, cov: np.ndarray,
                dims: int, nlist: int | None, seed: int, chunk: int) -> ModeIndex:
    windows = database.windows(scaled)
    n = frame.size
    _, vecs = np.linalg.eigh(cov)
    d = min(dims, cov.shape[0])
    basis = np.ascontiguousarray(vecs[:, ::-1][:, :d])
    y = np.empty((n, d + 1), dtype=np.float32)
    for s in range(0, n, chunk):
        xc = _mode_rows(database, windows, frame[s : s + chunk], posed, config) - mean
        z = xc @ basis
        r = np.sqrt(np.maximum(0.0, np.square(xc).sum(1) - np.square(z).sum(1)))
        y[s : s + chunk, :d] = z
        y[s : s + chunk, d] = r

    if nlist is None:
        nlist = int(2 ** np.clip(np.round(np.log2(np.sqrt(n) * 2.0)), 0, 12))
    nlist = max(1, min(nlist, n // 16 or 1))
    rng = np.random.default_rng(seed)
    kmeans = faiss.Kmeans(d + 1, nlist, niter=16, seed=seed, max_points_per_centroid=64,
                          min_points_per_centroid=1, verbose=False)
    kmeans.train(y[rng.choice(n, size=min(n, 64 * nlist), replace=False)])
    _, assign = kmeans.index.search(y, 1)
    assign = np.ascontiguousarray(assign[:, 0], dtype=np.int64)
    centroids = kmeans.centroids.astype(np.float64)

    # Per-list radii (per block) and frequency range, over the lists' members.
    edges = _edges_make(d)
    perm = np.argsort(assign, kind="stable")
    counts = np.bincount(assign, minlength=nlist)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    blocks = np.empty((n, edges.size - 1))
    for s in range(0, n, chunk):
        idx = perm[s : s + chunk]
        sq = np.square(y[idx].astype(np.float64) - centroids[assign[idx]])
        blocks[s : s + chunk] = np.sqrt(np.add.reduceat(sq, edges[:-1], axis=1))
    radius = _segments_reduce(np.maximum, blocks, starts, counts, np.nan)
    fmin = _segments_reduce(np.minimum, freq[perm], starts, counts, np.inf)
    fmax = _segments_reduce(np.maximum, freq[perm], starts, counts, -np.inf)

    quantizer = faiss.IndexFlatL2(d + 1)
    quantizer.add(kmeans.centroids)
    ivf = faiss.IndexIVFFlat(quantizer, d + 1, nlist, faiss.METRIC_L2)
    ivf.is_trained = True
    ids = np.arange(n, dtype=np.int64)  # held: swig_ptr does not keep its array alive
    ivf.add_core(n, faiss.swig_ptr(y), faiss.swig_ptr(ids), faiss.swig_ptr(assign))
    norm_max = float(np.sqrt(np.square(y.astype(np.float64)).sum(1).max()))
    return ModeIndex(scaled=scaled, posed=posed, ivf=ivf, mean=mean, basis=basis, frame=frame,
                     frequency=freq, edges=edges, centroids=centroids, radius=radius, fmin=fmin,
                     fmax=fmax, norm_max=norm_max)


def build_index(
    database: MatchDatabase,
    config: MatchConfig = MatchConfig(),
    *,
    dims: int = 32,
    nlist: int | None = None,
    seed: int = 0,
    chunk: int = 16_384,
) -> MatchIndex:
    """The four mode indices (d = dims principal axes).  lambda_pose is baked into the
    pose indices; the index keeps ``config`` and searches with it."""
    modes = {}
    for scaled in (True, False):
        windows = database.windows(scaled)
        valid = np.flatnonzero(windows.valid)
        if valid.size == 0:
            raise ValueError("database has no valid window")
        freq = database.frequency[valid]
        order = np.argsort(freq, kind="stable")
        frame, freq = valid[order], freq[order]
        # One covariance of [Q, sqrt(l1) J]; the no-pose mode uses its Q block.
        total, gram = 0.0, 0.0
        for s in range(0, frame.size, chunk):
            x = _mode_rows(database, windows, frame[s : s + chunk], True, config)
            total = total + x.sum(0)
            gram = gram + x.T @ x
        mean = total / frame.size
        cov = gram / frame.size - np.outer(mean, mean)
        p = windows.vectors.shape[1]
        for posed in (True, False):
            m, c = (mean, cov) if posed else (mean[:p].copy(), cov[:p, :p].copy())
            name = ("cycle" if scaled else "fixed") + ("_pose" if posed else "")
            modes[name] = _mode_build(database, config, scaled, posed, frame, freq, m, c, dims,
                                      nlist, seed, chunk)
    return MatchIndex(database=database, config=config, modes=modes)


def _faiss_search(ivf, y32, k, lists, lo, hi, everything):
    params = faiss.SearchParametersIVF()
    params.nprobe = int(lists.size)
    sel = None
    if not everything:
        sel = faiss.IDSelectorRange(int(lo), int(hi))
        params.sel = sel
    dist = np.empty((1, k), dtype=np.float32)
    ids = np.empty((1, k), dtype=np.int64)
    assign = np.ascontiguousarray(lists[None], dtype=np.int64)
    coarse = np.zeros(assign.shape, dtype=np.float32)
    ivf.search_preassigned_c(1, faiss.swig_ptr(y32), k, faiss.swig_ptr(assign),
                             faiss.swig_ptr(coarse), faiss.swig_ptr(dist), faiss.swig_ptr(ids),
                             False, params)
    del sel
    return dist[0], ids[0]


def _list_bounds(mi: ModeIndex, y: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Per list: (lower bound of the L2 part of any member, squared distance to the centre).

    nan bounds for empty lists.
    """
    sq = np.square(mi.centroids - y) @ mi._blocks  # (nlist, B)
    lb = np.square(np.maximum(0.0, np.sqrt(sq) - mi.radius - tol)).sum(1)
    return lb, sq.sum(1)


def index_search(
    index: MatchIndex,
    query: Query,
    start_pose: np.ndarray | None = None,
    *,
    exact: bool = False,
    k: int = 16,
    nprobe: int = 8,
    max_probe: int = 32,
    max_rounds: int = 8,
    trace: dict | None = None,
) -> Match | None:
    """Best window through the mode's index; None when no window is eligible.

    Probes the nprobe lists nearest the query, then, while the bound cannot
    prove the best so far optimal, the lists whose bound is below it (nearest
    first) and a larger k.  exact=True: no budget, and after max_rounds the
    oracle, so the answer is always the oracle's.  exact=False: at most
    max_probe lists; the answer is still proven exact whenever the bound holds
    (``trace["certified"]``) and otherwise agrees with the oracle in practice
    (``index_verify``, the benchmark).
    ``trace`` (a dict) receives rounds, k, nprobe, candidates, certified, fallback.
    """
    db, cfg = index.database, index.config
    _query_check(db, query, start_pose)
    mi = index.mode(query.scaled, start_pose is not None)
    windows = db.windows(query.scaled)

    q = query.window.astype(np.float64)
    if mi.posed:
        q = np.concatenate([q, np.asarray(start_pose, np.float64) * np.sqrt(cfg.lambda_pose)])
    qc = q - mi.mean
    z = qc @ mi.basis
    y = np.append(z, np.sqrt(max(0.0, float(qc @ qc - z @ z))))
    tol = 1e-5 * (np.sqrt(y @ y) + mi.norm_max) + 1e-9

    lb, near = _list_bounds(mi, y, tol)
    lo, hi, everything = 0, mi.frame.size, True
    freq_floor = 0.0
    if query.scaled:
        fi, cap = query.frequency, cfg.max_frequency_ratio
        f_lo, f_hi = fi / cap * (1 - 1e-9), fi * cap * (1 + 1e-9)
        ratio = np.where(fi < mi.fmin, mi.fmin / fi, np.where(fi > mi.fmax, fi / mi.fmax, 1.0))
        lb += cfg.lambda_frequency * np.minimum(ratio, cap)
        lb[(mi.fmax < f_lo) | (mi.fmin > f_hi)] = np.inf
        lo = int(np.searchsorted(mi.frequency, f_lo, "left"))
        hi = int(np.searchsorted(mi.frequency, f_hi, "right"))
        everything = lo == 0 and hi == mi.frame.size
        freq_floor = cfg.lambda_frequency
    lb[np.isnan(lb)] = np.inf
    live = int(np.count_nonzero(np.isfinite(lb)))
    if live == 0 or lo >= hi:
        return None
    near[~np.isfinite(lb)] = np.inf
    limit = live if exact else min(live, max_probe)
    nprobe = min(nprobe, limit)
    probe = np.argpartition(near, nprobe - 1)[:nprobe] if nprobe < near.size else np.arange(nprobe)
    left = np.ones(lb.size, dtype=bool)  # lists not probed yet
    left[probe] = False

    y32 = y.astype(np.float32)
    k = min(k, hi - lo)
    k_limit = hi - lo if exact else min(hi - lo, 64 * k)
    best = (np.inf, -1, 0.0, 0.0, 0.0)
    certified = False
    candidates = 0
    bounds: list[float] = []  # lower bound of the unretrieved members of each searched group
    todo = probe
    for rounds in range(1, max_rounds + 1):
        dist, ids = _faiss_search(mi.ivf, y32, k, todo, lo, hi, everything)
        got = ids >= 0
        frames = mi.frame[ids[got]]
        candidates += frames.size
        phase, pose, freq, eligible = cost_terms(query, start_pose, windows.vectors[frames],
                                                 db.pose[frames], db.frequency[frames], cfg)
        cost = phase + pose + freq
        cost[~eligible] = np.inf
        if frames.size:
            i = np.lexsort((frames, cost))[0]
            if (cost[i], frames[i]) < best[:2]:
                best = (float(cost[i]), int(frames[i]), phase[i], pose[i], freq[i])
        if got.all():
            bounds.append(max(0.0, np.sqrt(max(0.0, float(dist[-1]))) - tol) ** 2 + freq_floor)
        unretrieved = min(bounds, default=np.inf)
        unprobed = float(lb[left].min()) if left.any() else np.inf
        if best[0] <= min(unretrieved, unprobed):
            certified = True
            break
        if best[0] > unretrieved and k < k_limit:  # more of every probed list
            k = min(4 * k, k_limit)
            add = _lists_next(lb, near, left, best[0], limit - probe.size)
            probe = np.concatenate([probe, add])
            left[add] = False
            todo, bounds = probe, []
        elif best[0] > unprobed and probe.size < limit:  # more lists
            todo = _lists_next(lb, near, left, best[0], limit - probe.size)
            probe = np.concatenate([probe, todo])
            left[todo] = False
        else:
            break
    fallback = exact and not certified
    if trace is not None:
        trace.update(rounds=rounds, k=k, nprobe=int(probe.size), candidates=candidates,
                     certified=certified, fallback=fallback)
    if fallback:
        return oracle_search(db, query, start_pose, cfg)
    if best[1] < 0:
        return None
    return _match_make(db, query, best[1], *best[2:])


def _lists_next(lb, near, left, best, room) -> np.ndarray:
    """Unprobed lists whose bound is below best, nearest first, at most room of them."""
    cand = np.flatnonzero(left & (lb < best))
    cand = cand[np.argsort(near[cand], kind="stable")]
    return cand[: max(0, room)]


# ----------------------------------------------------------------------------- save / load

_DB_ARRAYS = ("cycle_vectors", "cycle_frames", "cycle_valid", "fixed_vectors", "fixed_frames",
              "fixed_valid", "frequency", "pose", "clip_starts", "clip_lengths")
_MODE_ARRAYS = ("mean", "basis", "frame", "frequency", "edges", "centroids", "radius", "fmin",
                "fmax")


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
        modes[name] = {"norm_max": mi.norm_max}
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
    src = Path(directory)
    meta = json.loads((src / "matching.json").read_text())
    if meta.get("format") != "phasematch.matching" or meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{src}: not a phasematch matching index of version {FORMAT_VERSION}")

    def load(name: str) -> np.ndarray:
        return np.load(src / f"{name}.npy", allow_pickle=False, mmap_mode="r" if mmap else None)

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
        ivf = faiss.read_index(str(src / f"{name}.faiss"))
        arrays = {key: np.load(src / f"{name}_{key}.npy", allow_pickle=False)
                  for key in _MODE_ARRAYS}
        modes[name] = ModeIndex(scaled=scaled, posed=posed, ivf=ivf,
                                norm_max=float(meta["modes"][name]["norm_max"]), **arrays)
    return MatchIndex(database=db, config=MatchConfig(**meta["match_config"]), modes=modes)


def index_verify(
    index: MatchIndex,
    queries: list[Query],
    start_poses: np.ndarray | list | None = None,
    **search,
) -> dict:
    """Index against oracle on the given queries: agreement (same frame),
    worst relative cost excess, fallbacks, and queries with no eligible window."""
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
        same += got.frame == want.frame
        worst = max(worst, (got.cost - want.cost) / max(abs(want.cost), 1e-12))
    n = len(queries)
    return {"queries": n, "agreement": same / max(n, 1), "worst_excess": worst,
            "certified": certified / max(n, 1), "fallbacks": fallbacks, "no_eligible": none}
