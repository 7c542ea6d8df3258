"""The index's geometry: the vectors it stores, and the bounds they give of the exact cost.

The first two cost terms are one squared L2 distance between x = [Q, sqrt(l1) J]
vectors (``index_rows``).  When the database's biases b_k differ, x ends with
sqrt(b_k - b_min) and a query's with 0: the squared distance then carries b_k - b_min
exactly, and every bound below adds the constant b_min (``ModeIndex.bias_min``) as it adds
lambda2; nothing else about the bounds changes (x is just one coordinate longer).  With the
side term x ends with its three coordinates (cost.side_points; ``ModeIndex.side_axis``) and
a query's with its own: the squared distance carries the side term exactly.

The IVF stores each x as y (``index_vectors``): its coordinates on the d leading principal
axes of the database (d = 32 scaled, 96 fixed), the norms of its coordinates in bands of
further axes (1.5d-2d, 2d-3d, 3d-4d) and the norm of the rest; in the scaled modes also
c log f, with c (``frequency_weight``) chosen so that
(c log f_i - c log f_k)^2 <= lambda2 (max(f_i/f_k, f_k/f_i) - 1) for every eligible pair.
Per band ||a| - |b|| <= |a - b|, so an index distance plus lambda2 (scaled modes) is a lower
bound of the exact cost.  The IVF holds y as fp16 codes, padded with zeros to a
multiple of 8 (faiss's 8-lane scan), so the root of an index distance, less the codes'
largest rounding error, bounds |y_q - y|.

Each list bounds all its members too: y is cut into blocks (``block_edges``: coordinates
0-2, 2-4, 4-8, ..., each norm) and per block the triangle inequality gives
(|y_q,b - c_b| - radius_b)^2, summed, or the least frequency term of the list's range.
"""

from __future__ import annotations

import numpy as np

from .cost import MatchConfig, MatchDatabase
from .windows import Windows

__all__ = ["axis_layout", "bias_column", "block_edges", "frequency_weight", "index_rows",
           "index_vectors",
           "list_means", "padded", "segments_reduce"]


def index_rows(database: MatchDatabase, windows: Windows, frames: np.ndarray, posed: bool,
               config: MatchConfig) -> np.ndarray:
    """x rows (n, X) float64: [Q, sqrt(lambda_pose) J], and sqrt(b_k - b_min) when the
    database's biases differ (``bias_column``), and the side term's coordinates when it is
    on (cost.side_points)."""
    x = windows.vectors[frames].astype(np.float64)
    layout = database.layout(windows.scaled, config)
    parts = [x]
    if posed:
        parts.append(database.pose[frames].astype(np.float64) * layout.index_scale())
    if layout.term("bias").size:
        parts.append(bias_column(database, frames))
    if layout.term("side").size:
        parts.append(database.side_rows[frames])
    return np.concatenate(parts, axis=1) if len(parts) > 1 else x


def bias_column(database: MatchDatabase, frames: np.ndarray) -> np.ndarray:
    """(n, 1) float64: sqrt(b_k - b_min), the bias's coordinate of x (b_min over all frames)."""
    bias = database.controls.bias[frames]
    return np.sqrt(np.maximum(0.0, bias - database.controls.bias_floor()))[:, None]


def axis_layout(dims: int, bands: tuple[int, ...], width: int) -> np.ndarray:
    """Principal-axis edges of y: dims explicit coordinates, then one norm per band
    [e_i, e_i+1) and one for the rest.  Returns (dims, e_1, ..., e_m) clipped to width."""
    edges = [min(dims, width)] + [e for e in bands if dims < e < width]
    return np.array(edges, dtype=np.int64)


def index_vectors(xc: np.ndarray, basis: np.ndarray, layout: np.ndarray) -> np.ndarray:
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


def block_edges(layout: np.ndarray) -> np.ndarray:
    """Blocks of y for the list bounds: 0-2, 2-4, 4-8, ... of the explicit coordinates,
    then each norm coordinate alone."""
    d = int(layout[0])
    heads = [e for e in (0, 2, 4, 8, 16, 32, 64) if e < d]
    return np.array(heads + list(range(d, d + layout.size + 1)), dtype=np.int64)


def segments_reduce(ufunc, values: np.ndarray, starts: np.ndarray, counts: np.ndarray,
                     empty: float) -> np.ndarray:
    """ufunc over the consecutive segments of values (sorted by list), in float64 (cast
    element by element: no float64 copy of values); empty lists get empty."""
    shape = (counts.size,) + values.shape[1:]
    out = np.full(shape, empty, dtype=np.float64)
    full = counts > 0
    out[full] = ufunc.reduceat(values, starts[full], axis=0, dtype=np.float64)
    return out


def list_means(y: np.ndarray, assign: np.ndarray, nlist: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(ids by list, members per list, each list's first position in that order, list
    means in float64; 0 for an empty list)."""
    counts = np.bincount(assign, minlength=nlist)
    order = np.argsort(assign, kind="stable")  # ids by list, ascending within a list
    starts = np.cumsum(counts) - counts
    means = segments_reduce(np.add, y[order], starts, counts, 0.0)
    means /= np.maximum(counts, 1)[:, None]
    return order, counts, starts, means


def frequency_weight(config: MatchConfig) -> float:
    """c such that (c log f_i - c log f_k)^2 <= lambda2 (max(f_i/f_k, f_k/f_i) - 1) for
    every eligible pair: exp(x) - 1 >= a x^2 on 0 <= x <= log cap, a = (cap - 1) / log(cap)^2
    ((exp(x) - 1) / x^2 decreases there), c = sqrt(a lambda2).  With it the index distance
    bounds the frequency term too, less lambda2, which it always adds."""
    cap = config.max_frequency_ratio
    if cap <= 1.0 or config.lambda_frequency <= 0.0:
        return 0.0
    return float(np.sqrt(config.lambda_frequency * (cap - 1.0) / np.log(cap) ** 2) * 0.999)


def padded(rows: np.ndarray, width: int) -> np.ndarray:
    """rows (n, w <= width) as float32 (n, width), zeros after the first w columns."""
    out = np.zeros((rows.shape[0], width), dtype=np.float32)
    out[:, : rows.shape[1]] = rows
    return out
