"""Building a database's index: per mode, principal axes, IVF lists and their bounds."""

from __future__ import annotations

import faiss
import numpy as np

from .bounds import (
    axis_layout,
    block_edges,
    frequency_weight,
    index_rows,
    index_vectors,
    list_means,
    padded,
    segments_reduce,
)
from .cost import MatchConfig, MatchDatabase
from .mode_index import MatchIndex, ModeIndex

__all__ = ["build_index"]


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
        _, counts, _, centroids = list_means(y, out, first)
        dist = np.square(y - centroids[out]).sum(1)
        far = (dist > np.quantile(dist, 1.0 - outliers)) & (counts[out] > 1)
        _, lists = np.unique(out[far], return_inverse=True)
        out[far] = first + lists
        _, out = np.unique(out, return_inverse=True)  # (a list may have lost all members)
    return out


def _mode_build(database: MatchDatabase, config: MatchConfig, scaled: bool, posed: bool,
                frame: np.ndarray, freq: np.ndarray, mean: np.ndarray, cov: np.ndarray,
                dims: int, bands: tuple[int, ...], nlist: int | None, list_size: int,
                seed: int, chunk: int) -> ModeIndex:
    windows = database.windows(scaled)
    n = frame.size
    _, vecs = np.linalg.eigh(cov)
    layout = axis_layout(dims, bands, cov.shape[0])
    basis = np.ascontiguousarray(vecs[:, ::-1][:, : int(layout[-1])])
    fweight = frequency_weight(config) if scaled else 0.0
    base = int(layout[0]) + layout.size
    width = base + (fweight > 0)
    y = np.empty((n, width), dtype=np.float32)
    for s in range(0, n, chunk):
        xc = index_rows(database, windows, frame[s : s + chunk], posed, config) - mean
        y[s : s + chunk, :base] = index_vectors(xc, basis, layout)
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
    perm, counts, starts, centroids = list_means(y, assign, nlist)
    keys = assign[perm] * n + perm

    # Per-list radii (per block) and frequency range, over the lists' members.
    edges = block_edges(layout)
    if fweight > 0:
        edges = np.append(edges, width)  # the frequency coordinate: a block of its own
    blocks = np.empty((n, edges.size - 1))
    for s in range(0, n, chunk):
        idx = perm[s : s + chunk]
        sq = np.square(y[idx].astype(np.float64) - centroids[assign[idx]])
        blocks[s : s + chunk] = np.sqrt(np.add.reduceat(sq, edges[:-1], axis=1))
    radius = segments_reduce(np.maximum, blocks, starts, counts, np.nan)
    fmin = segments_reduce(np.minimum, freq[perm], starts, counts, np.inf)
    fmax = segments_reduce(np.maximum, freq[perm], starts, counts, -np.inf)

    # The IVF's vectors are y padded with zeros to a multiple of 8 coordinates: faiss scans
    # fp16 codes 8 lanes at a time only then (else one coordinate at a time: 7x slower at
    # 38 coordinates, 9x at 100). Zeros add nothing to a distance and round exactly.
    lanes = -(-width // 8) * 8
    quantizer = faiss.IndexFlatL2(lanes)  # not used by the search (lists are preassigned)
    quantizer.add(padded(centroids, lanes))
    # fp16 codes: a scan reads half the bytes (1.5x as fast over a fixed mode's lists), and
    # the rounding, at most code_error, is taken off each index distance's bound
    ivf = faiss.IndexIVFScalarQuantizer(quantizer, lanes, nlist, faiss.ScalarQuantizer.QT_fp16,
                                        faiss.METRIC_L2, False)
    ivf.is_trained = True  # (fp16 codes need no training)
    ids = np.arange(n, dtype=np.int64)  # held: swig_ptr does not keep its array alive
    code_error = norm2_max = 0.0
    for s in range(0, n, chunk):  # in id order: each list holds its ids ascending
        part = padded(y[s : s + chunk], lanes)
        ivf.add_core(part.shape[0], faiss.swig_ptr(part), faiss.swig_ptr(ids[s : s + chunk]),
                     faiss.swig_ptr(assign[s : s + chunk]))
        decoded = ivf.sq.decode(ivf.sq.compute_codes(part)).astype(np.float64)
        if not np.isfinite(decoded).all():  # (fp16 ends at 65,504)
            raise ValueError("the index's vectors overflow fp16: a bias this large cannot be "
                             "a coordinate; block those frames instead")
        code_error = max(code_error, float(np.sqrt(np.square(decoded - part).sum(1).max())))
        norm2_max = max(norm2_max, float(np.square(part, dtype=np.float64).sum(1).max()))
    norm_max = float(np.sqrt(norm2_max))
    return ModeIndex(scaled=scaled, posed=posed, ivf=ivf, mean=mean, basis=basis,
                     layout=layout, frame=frame, frequency=freq, edges=edges,
                     centroids=centroids, keys=keys, radius=radius, fmin=fmin, fmax=fmax,
                     norm_max=norm_max, code_error=code_error, fweight=fweight,
                     bias_min=database.controls.bias_floor(),
                     bias_axis=bool(database.layout(scaled, config).term("bias").size),
                     side_axis=bool(database.layout(scaled, config).term("side").size))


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
        valid = np.flatnonzero(database.starts(scaled))  # (not blocked frames' windows)
        if valid.size == 0:
            raise ValueError("database has no valid window (that may start a segment)")
        freq = database.frequency[valid]
        order = np.argsort(freq, kind="stable")
        frame, freq = valid[order], freq[order]
        # One covariance of [Q, sqrt(l1) J (, bias) (, side)]; the no-pose mode uses all
        # but J. From a
        # random sample: any centre and any orthonormal basis keep the bounds exact (only
        # their tightness depends on them), and the full Gram matrix was a fifth of the build.
        rows = np.sort(np.random.default_rng(seed).choice(
            frame.size, size=min(frame.size, sample), replace=False))
        total, gram = 0.0, 0.0
        for s in range(0, rows.size, chunk):
            x = index_rows(database, windows, frame[rows[s : s + chunk]], True, config)
            total = total + x.sum(0)
            gram = gram + x.T @ x
        mean = total / rows.size
        cov = gram / rows.size - np.outer(mean, mean)
        p, pose = windows.vectors.shape[1], database.pose.shape[1]
        # the no-pose mode's coordinates of x: all but J's (the bias's and the side's after)
        free = np.concatenate([np.arange(p), np.arange(p + pose, mean.size)])
        for posed in (True, False):
            m, c = (mean, cov) if posed else (mean[free], cov[np.ix_(free, free)])
            name = ("cycle" if scaled else "fixed") + ("_pose" if posed else "")
            d = dims if scaled else fixed_dims
            bands = tuple(int(d * f) for f in (1.5, 2, 3, 4))
            modes[name] = _mode_build(database, config, scaled, posed, frame, freq, m, c, d,
                                      bands, nlist, 0 if scaled else fixed_list_size, seed,
                                      chunk)
    return MatchIndex(database=database, config=config, modes=modes)
