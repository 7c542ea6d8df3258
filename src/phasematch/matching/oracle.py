"""The brute-force oracle: the exact optimum of the cost over every window, the spec that
the index is checked against (verify, calibrate) and the answer of last resort.

Its candidates are the windows that may start a segment (``MatchDatabase.starts``: valid,
not blocked, passing the request's tag filter); a tag filter that leaves none raises
NoCandidate.  A stream that continues a segment (``continuing``, its next frame) gets
``continue_or``: every answer but the continuing frame's pays the continuing bias c, so
the answer is min(best + c, the continuing frame's cost), the search's rule too.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .controls import TagFilter
from .cost import (
    Match,
    MatchConfig,
    MatchDatabase,
    check_continuing,
    check_query,
    cost_terms,
    make_match,
)
from .windows import Query

__all__ = ["continue_or", "oracle_search", "top_k", "widened_config", "widened_search"]


def oracle_search(
    database: MatchDatabase,
    query: Query,
    start_pose: np.ndarray | None = None,
    config: MatchConfig = MatchConfig(),
    *,
    screen: bool = True,
    chunk: int = 16_384,
    widen: bool = True,
    tag_filter: TagFilter | None = None,
    continuing: int | None = None,
) -> Match | None:
    """Brute force over all candidate windows, chunked.  When no window is eligible:
    widened_search's answer (widen=True), or None (widen=False; also when the mode has no
    candidate at all).  tag_filter: only frames passing it may start the segment;
    continuing: the frame where the playing segment continues (continue_or).

    screen=False evaluates ``cost_terms`` on every row.  screen=True (same
    answer, several times faster) first bounds every row's cost with float32
    dot products, |a|^2 - 2 a.b + |b|^2, whose rounding error is at most
    gamma_n |a| |b| (gamma_n = (n + 2) u, u = 2^-24, any summation order), and
    evaluates ``cost_terms`` only on rows whose lower bound is within the least
    upper bound: the exact optimum and all its ties are among them.
    """
    check_query(database, query, start_pose)
    continuing = check_continuing(database, continuing)
    allowed = database.starts(query.scaled, tag_filter)
    best = (_optimum_screened(database, query, start_pose, config, allowed, chunk) if screen
            else _optimum(database, query, start_pose, config, allowed, chunk))
    if best is None and widen:
        best = widened_search(database, query, start_pose, config, tag_filter=tag_filter)
    return continue_or(database, query, start_pose, config, best, continuing, tag_filter)


def _optimum(database: MatchDatabase, query: Query, start_pose, config: MatchConfig,
             allowed: np.ndarray, chunk: int) -> Match | None:
    """cost_terms on every row."""
    windows = database.windows(query.scaled)
    best = (np.inf, -1, 0.0, 0.0, 0.0, 0.0)
    for s in range(0, allowed.size, chunk):
        rows = slice(s, s + chunk)
        terms = cost_terms(query, start_pose, windows.vectors[rows], database.pose[rows],
                           database.frequency[rows], config, database.row_bias(rows, query.side))
        cost = terms.total()
        cost[~(terms.eligible & allowed[rows])] = np.inf
        i = int(np.argmin(cost))
        if cost[i] < best[0]:
            best = (cost[i], s + i, *(t[i] for t in terms[:4]))
    if best[1] < 0:
        return None
    return make_match(database, query, best[1], *best[2:])


def _optimum_screened(database: MatchDatabase, query: Query, start_pose, config: MatchConfig,
                      allowed: np.ndarray, chunk: int) -> Match | None:
    """Bounds of every row's cost, then cost_terms on the rows within the least upper bound."""
    windows = database.windows(query.scaled)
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
    for s in range(0, allowed.size, chunk):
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
        ok = allowed[rows].copy()
        if query.scaled:
            f = database.frequency[rows]
            ratio = np.maximum(query.frequency / f, f / query.frequency)
            lo += config.lambda_frequency * ratio
            hi += config.lambda_frequency * ratio
            ok &= ratio <= config.max_frequency_ratio
        bias = database.row_bias(rows, query.side)
        if bias is not None:  # (exact values; a margin for the sums' rounding)
            margin = 1e-12 * (np.abs(bias) + np.abs(lo))
            lo += bias - margin
            hi += bias + margin
        lower = np.where(ok, lo, np.inf)
        upper = min(upper, float(np.min(np.where(ok, hi, np.inf), initial=np.inf)))
        pick = np.flatnonzero(lower <= upper)
        keep_rows.append(s + pick)
        keep_lower.append(lower[pick])
    frames = np.concatenate(keep_rows)[np.concatenate(keep_lower) <= upper]
    if frames.size == 0:
        return None
    terms = cost_terms(query, start_pose, windows.vectors[frames], database.pose[frames],
                       database.frequency[frames], config, database.row_bias(frames, query.side))
    cost = terms.total()
    cost[~terms.eligible] = np.inf
    i = int(np.lexsort((frames, cost))[0])
    if not np.isfinite(cost[i]):
        return None
    return make_match(database, query, int(frames[i]), *(t[i] for t in terms[:4]))


def widened_config(database: MatchDatabase, query: Query, config: MatchConfig,
                   tag_filter: TagFilter | None = None) -> MatchConfig | None:
    """config with its frequency-ratio cap widened to admit every candidate window of the
    query's mode (None when the mode has no candidate at all, or does not filter)."""
    allowed = database.starts(query.scaled, tag_filter)
    if not query.scaled or not allowed.any():
        return None
    f = database.frequency[allowed]
    widest = float(np.max(np.maximum(query.frequency / f, f / query.frequency)))
    # (1 + 1e-9): the comparison in cost_rows is <=, in float64 on the same values
    return replace(config, max_frequency_ratio=max(widest * (1 + 1e-9),
                                                   config.max_frequency_ratio))


def widened_search(database: MatchDatabase, query: Query, start_pose: np.ndarray | None = None,
                   config: MatchConfig = MatchConfig(), *, tag_filter: TagFilter | None = None
                   ) -> Match | None:
    """The least-cost candidate window without the frequency-ratio filter, flagged widened:
    the answer when none is within the ratio (the index's too, so both stay equal).  The
    frequency term still counts, so the nearest frequencies win unless the phase or pose
    terms outweigh it.  A brute-force scan: it runs only when the filter leaves nothing."""
    wide = widened_config(database, query, config, tag_filter)
    if wide is None:
        return None
    found = oracle_search(database, query, start_pose, wide, widen=False, tag_filter=tag_filter)
    if found is not None:
        _flag_widened(database, query, found)
    return found


def _flag_widened(database: MatchDatabase, query: Query, m: Match) -> None:
    f = float(database.frequency[m.frame])
    m.widened, m.widened_ratio = True, max(query.frequency / f, f / query.frequency)


def continue_or(database: MatchDatabase, query: Query, start_pose, config: MatchConfig,
                best: Match | None, frame: int | None, tag_filter: TagFilter | None
                ) -> Match | None:
    """The answer of a stream whose playing segment continues at ``frame``: every answer but
    the continuing frame's pays c = controls.continuing_bias (in its bias_cost), so it is
    min(best + c, the continuing frame's cost), ties to the lower frame; ``continued`` says
    which.  best: the optimum over the candidates (widened or not).  The continuing frame
    may be blocked, but its window must be valid (in its clip, no excluded frame), within
    the frequency ratio (unless best is widened: then none is) and pass the tag filter."""
    if frame is None:
        return best
    if best is not None and best.frame == frame:  # (no other window can beat it by paying c)
        best.continued = True
        return best
    windows = database.windows(query.scaled)
    tagged = database.tagged(tag_filter)
    own = None
    if windows.valid[frame] and (tagged is None or tagged[frame]):
        rows = np.array([frame])
        terms = cost_terms(query, start_pose, windows.vectors[rows], database.pose[rows],
                           database.frequency[rows], config, database.row_bias(rows, query.side))
        within = bool(terms.eligible[0])
        if within or best is None or best.widened:
            own = make_match(database, query, frame, *(t[0] for t in terms[:4]))
            own.continued = True
            if not within:
                _flag_widened(database, query, own)
            elif best is not None and best.widened:  # the only window within the ratio
                return own
    c = database.controls.continuing_bias
    if best is not None and c > 0:
        best.cost, best.bias_cost = best.cost + c, best.bias_cost + c
    if own is None or (best is not None and (best.cost, best.frame) < (own.cost, own.frame)):
        return best
    return own


def top_k(database: MatchDatabase, query: Query, pose: np.ndarray | None, k: int,
          config: MatchConfig = MatchConfig(), *, tag_filter: TagFilter | None = None,
          continuing: int | None = None) -> list[Match]:
    """The k best candidate windows by the exact cost, best first (a scan of every window;
    k > 1 is for inspection).  Widened, as widened_search, when none is within the ratio.
    continuing: as oracle_search's, every answer but that frame's pays the continuing bias."""
    check_query(database, query, pose)
    continuing = check_continuing(database, continuing)
    windows = database.windows(query.scaled)
    allowed = database.starts(query.scaled, tag_filter)
    tagged = database.tagged(tag_filter)
    if continuing is not None and windows.valid[continuing] and (
            tagged is None or tagged[continuing]):
        allowed = allowed.copy()
        allowed[continuing] = True  # (it may be blocked)
    terms = cost_terms(query, pose, windows.vectors, database.pose, database.frequency, config,
                       database.row_bias(slice(None), query.side))
    eligible = terms.eligible
    widened = not (eligible & allowed).any() and widened_config(database, query, config,
                                                                tag_filter)
    if widened:  # none within the ratio: the least-cost windows of all
        eligible = np.ones_like(eligible)
    cost = terms.total()
    paid = np.zeros(cost.size, dtype=bool)
    if continuing is not None and database.controls.continuing_bias > 0:
        paid[:] = True
        paid[continuing] = False
        cost[paid] += database.controls.continuing_bias
    cost[~(eligible & allowed)] = np.inf
    order = np.argsort(cost, kind="stable")[:k]
    found = []
    for i in order:
        if not np.isfinite(cost[i]):
            continue
        m = make_match(database, query, int(i), *(t[i] for t in terms[:4]))
        m.continued = bool(i == continuing)
        if paid[i]:
            c = database.controls.continuing_bias
            m.cost, m.bias_cost = m.cost + c, m.bias_cost + c
        if widened:
            _flag_widened(database, query, m)
        found.append(m)
    return found
