"""The brute-force oracle: the exact optimum of the cost over every window, the spec that
the index is checked against (verify, calibrate) and the answer of last resort."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .cost import Match, MatchConfig, MatchDatabase, check_query, cost_terms, make_match
from .windows import Query

__all__ = ["oracle_search", "top_k", "widened_config", "widened_search"]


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
    check_query(database, query, start_pose)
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
        return make_match(database, query, best[1], *best[2:])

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
    return make_match(database, query, int(frames[i]), phase[i], pose[i], freq[i])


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


def top_k(database: MatchDatabase, query: Query, pose: np.ndarray | None, k: int,
          config: MatchConfig = MatchConfig()) -> list[Match]:
    """The k best windows by the exact cost, best first (a scan of every window; k > 1 is
    for inspection).  Widened, as widened_search, when none is within the ratio."""
    check_query(database, query, pose)
    windows = database.windows(query.scaled)
    phase, pose_c, freq, eligible = cost_terms(query, pose, windows.vectors, database.pose,
                                               database.frequency, config)
    widened = not (eligible & windows.valid).any() and widened_config(database, query, config)
    if widened:  # none within the ratio: the least-cost windows of all
        eligible = np.ones_like(eligible)
    cost = phase + pose_c + freq
    cost[~(eligible & windows.valid)] = np.inf
    order = np.argsort(cost, kind="stable")[:k]
    found = [make_match(database, query, int(i), phase[i], pose_c[i], freq[i])
             for i in order if np.isfinite(cost[i])]
    for m in found if widened else ():
        f = float(database.frequency[m.frame])
        m.widened, m.widened_ratio = True, max(query.frequency / f, f / query.frequency)
    return found
