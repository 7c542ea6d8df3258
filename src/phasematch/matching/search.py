"""The indexed search: the best window of a database for many queries at once.

``search(index, queries, poses, policy)`` is the one entry point.  With the default
policy (the index's own, calibrated at build) a query near the data stops after one
round of its nearest lists, the numpy work of that round done for all queries together
(the server searches a round of requests so); a query far from it takes more rounds,
then the oracle (``oracle_fallback``) or the best found.  ``policy.exact`` proves every
answer optimal over the whole database, else asks the oracle: verify's path.  When no
window is within the frequency ratio the answer is the oracle's widened one; None only
for a mode without valid windows.

The database's controls (controls.py): blocked frames are not in the index, the biases are
a coordinate of its vectors and a term of cost_rows; per query, a tag filter restricts the
ids searched (the oracle's candidates alike; NoCandidate when none is left), and a
continuing frame gets oracle.py's ``continue_or`` on the optimum found, as the oracle does.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from .controls import TagFilter
from .cost import Match, check_continuing, check_query, cost_rows, make_match
from .mode_index import MatchIndex, nearest_lists
from .oracle import continue_or, oracle_search, widened_search
from .policy import SearchPolicy
from .probe import QuerySearch, lists_bound, query_searches, score
from .windows import Query

__all__ = ["search"]


def search(index: MatchIndex, queries: list[Query], poses: list | np.ndarray | None = None,
           policy: SearchPolicy | None = None, *, traces: list[dict] | None = None,
           filters: list[TagFilter | None] | None = None, continuing: list | None = None
           ) -> list[Match | None]:
    """The best window for each query (poses: each one's start pose J or None; policy: the
    index's own by default).  ``traces``, one dict per query, receive rounds, k, nprobe
    (lists probed), candidates, certified (proven optimal over the whole database),
    fallback (the oracle answered) and pose_bound (the pose-free search ran too).
    ``filters``: each query's TagFilter or None (only frames passing it may start the
    segment; NoCandidate when it leaves none); ``continuing``: each query's global frame
    where its playing segment continues, or None (every other answer pays the database's
    continuing bias; Match.continued).

    With a bounded pose term (MatchConfig.max_pose_cost) and a start pose: the better of
    the pose search and, where it could win, the pose-free search plus the bound, each on
    the unbounded index (what its lists and bounds are built for)."""
    policy = index.policy if policy is None else policy
    db = index.database
    poses = [None] * len(queries) if poses is None else list(poses)
    filters = [None] * len(queries) if filters is None else list(filters)
    continuing = [None] * len(queries) if continuing is None else list(continuing)
    for name, given in (("start poses", poses), ("filters", filters),
                        ("continuing frames", continuing)):
        if len(given) != len(queries):
            raise ValueError(f"{len(queries)} queries but {len(given)} {name}")
    if traces is not None and len(traces) != len(queries):
        raise ValueError(f"{len(queries)} queries but {len(traces)} traces")
    for i, (query, pose, tag_filter) in enumerate(zip(queries, poses, filters)):
        check_query(db, query, pose)
        continuing[i] = check_continuing(db, continuing[i])
        if tag_filter is not None and tag_filter.is_empty():
            filters[i] = None
        elif tag_filter is not None:
            db.starts(query.scaled, tag_filter)  # (unknown tags: ValueError; none: NoCandidate)
    found = _search_bounded(index, queries, poses, filters, policy, traces)
    if any(c is not None for c in continuing):
        for i, frame in enumerate(continuing):
            if frame is not None:
                found[i] = continue_or(db, queries[i], poses[i], index.config, found[i], frame,
                                       filters[i])
    return found


def _search_bounded(index: MatchIndex, queries: list[Query], poses: list, filters: list,
                    policy: SearchPolicy, traces: list[dict] | None) -> list[Match | None]:
    if index.config.max_pose_cost is None or all(p is None for p in poses):
        return _search(index, queries, poses, filters, policy, traces)
    inner = _unbounded(index)
    found = _search(inner, queries, poses, filters, policy, traces)
    again = [i for i, (q, p, m) in enumerate(zip(queries, poses, found))
             if p is not None and _needs_free(index, q, m)]
    if again:
        free = _search(inner, [queries[i] for i in again], [None] * len(again),
                       [filters[i] for i in again], policy, None)
        for i, m in zip(again, free):
            found[i] = _bounded(index, queries[i], poses[i], found[i], m)
            if traces is not None:
                traces[i]["pose_bound"] = True
    return found


def _search(index: MatchIndex, queries: list[Query], poses: list, filters: list,
            policy: SearchPolicy, traces: list[dict] | None) -> list[Match | None]:
    if policy.exact:
        return [_search_exact(index, q, p, f, policy, None if traces is None else traces[i])
                for i, (q, p, f) in enumerate(zip(queries, poses, filters))]
    return _search_rounds(index, queries, poses, filters, policy, traces)


def _search_rounds(index: MatchIndex, queries: list[Query], poses: list, filters: list,
                   policy: SearchPolicy, traces: list[dict] | None) -> list[Match | None]:
    """Per query: the ``near`` lists nearest it; the first round over those holding nprobe
    lists' worth of eligible windows and the ``by_bound`` lists of the least bound (in the
    scaled modes of the near lists, by lists_bound; in the fixed modes of all lists, by
    bound_lists), with the windows within ``walk`` frames of its window of least index
    distance.  When no other window of those lists can beat the best (queries near the
    data), done; otherwise more rounds: the near lists whose bound is below the best, a
    larger k, then (oracle_fallback) the oracle.  In the fixed modes every other list whose
    two-block bound is below the best joins the later rounds' candidates: far from the
    data the optimum can lie outside both the near and the by_bound lists."""
    groups: dict[tuple[bool, bool], list[int]] = {}
    for i, (query, pose) in enumerate(zip(queries, poses)):
        groups.setdefault((query.scaled, pose is not None), []).append(i)
    out: list[Match | None] = [None] * len(queries)
    for mode, members in groups.items():
        searches = query_searches(index, [queries[i] for i in members],
                                  [poses[i] for i in members], [filters[i] for i in members])
        mi = searches[0].mi
        mp = policy.mode(*mode)
        near, nprobe, max_probe, k, by_bound, walk = (mp.near, mp.nprobe, mp.max_probe, mp.k,
                                                      mp.by_bound, mp.walk)
        # near and by_bound choose lists by where they lie, whatever a tag filter keeps of
        # them (counted in its windows instead, a filter keeping half the synthetic dog read
        # 1.4-1.5 times as long, for one more optimal answer in 400); nprobe and max_probe
        # count its windows
        width = min(mi.ivf.nlist, max(near, nprobe))
        live, lists, firsts, outside = [], [], [], []
        for j, s in enumerate(searches):
            if s.count == 0:  # no eligible window: the oracle's widened answer
                out[members[j]] = widened_search(index.database, s.query, s.start_pose,
                                                 index.config, tag_filter=filters[members[j]])
                continue
            dist = mi.centroid_distances(s.y32)
            cand, count = _candidate_lists(s, nearest_lists(dist[0] + dist[1], width), near)
            if cand.size == 0:  # (none among the near lists; the caller's near was small)
                out[members[j]] = oracle_search(index.database, s.query, s.start_pose,
                                                index.config, tag_filter=filters[members[j]])
                continue
            first = _first_round(s, count, nprobe, s.lists_for(max_probe))
            bound = None
            if by_bound > 0 and not mi.scaled:
                picked, bound = mi.bound_lists(*dist, cand[:first], by_bound)
                extra = s.lists_eligible(picked)[0]
                cand, first = _probe_next(cand, first, extra, mi.ivf.nlist), first + extra.size
            outside.append(bound)
            live.append(j)
            lists.append(cand)
            firsts.append(first)
        if by_bound > 0 and mi.scaled and live:
            later = [cand[first:] for cand, first in zip(lists, firsts)]
            bounds = lists_bound([searches[j] for j in live], later)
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
        score([searches[j] for j in live], found)
        for n, j in enumerate(live):
            s, i = searches[j], members[j]
            bounded, rounds, k_used = True, 1, k
            beyond = np.empty(0, dtype=np.int64)
            if outside[n] is not None:  # lists beyond the near ones whose bound is below the
                # best (far from the data): candidates of the later rounds too
                below = outside[n] < s.best[0]
                below[lists[n]] = False
                beyond = s.lists_eligible(np.flatnonzero(below))[0]
                lists[n] = np.concatenate([lists[n], beyond])
            if s.best[0] > rests[n] or beyond.size:  # far from the data: more rounds
                bounded, rounds, k_used = s.run(lists[n], firsts[n], k, policy.k_max,
                                                s.lists_for(max_probe), policy.max_rounds,
                                                first_rest=rests[n])
            fallback = not bounded and policy.oracle_fallback
            if traces is not None:
                traces[i].update(rounds=rounds, k=k_used, nprobe=s.probed, beyond=beyond.size,
                                 candidates=s.candidates, certified=False, fallback=fallback)
            out[i] = (oracle_search(index.database, queries[i], poses[i], index.config,
                                    tag_filter=filters[i]) if fallback else s.match())
    return out


def _search_exact(index: MatchIndex, query: Query, start_pose, tag_filter: TagFilter | None,
                  policy: SearchPolicy, trace: dict | None) -> Match | None:
    """The oracle's answer: probes the lists nearest the query holding nprobe lists' worth
    of eligible windows, then, while the bounds cannot prove the best so far optimal over
    the whole database, the lists whose bound is below it and a larger k; when max_probe
    lists and k_max do not settle it, the oracle answers."""
    mp = policy.mode(query.scaled, start_pose is not None)
    found = query_searches(index, [query], [start_pose], [tag_filter])[0]
    if found.count == 0:
        return widened_search(index.database, query, start_pose, index.config,
                              tag_filter=tag_filter)
    lists, count = _candidate_lists(found, None, None)
    if lists.size == 0:
        return widened_search(index.database, query, start_pose, index.config,
                              tag_filter=tag_filter)
    max_probe = found.lists_for(mp.max_probe)
    first = _first_round(found, count, mp.nprobe, max_probe)
    bounded, rounds, k = found.run(lists, first, mp.k, policy.k_max, max_probe,
                                   policy.max_rounds)
    if trace is not None:
        trace.update(rounds=rounds, k=k, nprobe=found.probed, candidates=found.candidates,
                     certified=bounded, fallback=not bounded)
    if not bounded:
        return oracle_search(index.database, query, start_pose, index.config,
                             tag_filter=tag_filter)
    return found.match()


def _candidate_lists(search: QuerySearch, nearest: np.ndarray | None, near: int | None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The lists to search, nearest first, that hold eligible windows, and how many each:
    of ``nearest`` (nearest_lists's answer), else of all lists (the first ``near``)."""
    mi = search.mi
    lists = count = None
    if nearest is not None:
        lists, count = search.lists_eligible(nearest)
    if nearest is None or lists.size == 0:  # (or none of the nearest lists holds one)
        lists, count = search.lists_eligible(np.arange(mi.ivf.nlist))
        order = np.argsort(np.square(mi.centroids[lists] - search.y).sum(1), kind="stable")
        lists, count = lists[order][:near], count[order][:near]
    return lists, count


def _probe_next(cand: np.ndarray, first: int, extra: np.ndarray, nlist: int) -> np.ndarray:
    """cand with the lists extra right after its first ``first`` (moved there if later)."""
    chosen = np.zeros(nlist, dtype=bool)
    chosen[extra] = True
    later = cand[first:]
    return np.concatenate([cand[:first], extra, later[~chosen[later]]])


def _first_round(search: QuerySearch, count: np.ndarray, nprobe: int, max_probe: int) -> int:
    """The nearest lists holding nprobe lists' worth of eligible windows (the lists nearest
    a start pose may hold few windows of an eligible frequency)."""
    mi = search.mi
    first = int(count.cumsum().searchsorted(nprobe * mi.frame.size / mi.ivf.nlist)) + 1
    return min(first, count.size, max(max_probe, nprobe))


def _unbounded(index: MatchIndex) -> MatchIndex:
    """The index with the paper's unbounded pose term: what its lists and bounds are built
    for (the same arrays; cached on the index)."""
    inner = index.__dict__.get("_unbounded")
    if inner is None:
        inner = replace(index, config=replace(index.config, max_pose_cost=None))
        index.__dict__["_unbounded"] = inner
    return inner


def _needs_free(index: MatchIndex, query: Query, posed: Match | None) -> bool:
    """Whether the pose-free optimum plus the bound could beat posed (the unbounded pose
    optimum): not when posed costs at most the bound over the least possible rest (the
    frequency term is at least lambda2, the phase and speed terms at least 0)."""
    if posed is None:
        return False
    floor = index.config.lambda_frequency if query.scaled else 0.0
    floor += index.database.controls.bias_floor()  # (the least bias: b_min, maybe < 0)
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
    terms = cost_rows(query.window, query.frequency, query.scaled, start_pose,
                      windows.vectors[frames], db.pose[frames], db.frequency[frames],
                      index.config, bias=db.row_bias(frames, query.side))
    i = int(np.lexsort((frames, terms.total()))[0])
    found = make_match(db, query, int(frames[i]), *(t[i] for t in terms[:4]))
    found.widened, found.widened_ratio = posed.widened, posed.widened_ratio
    if found.widened:
        f = float(db.frequency[found.frame])
        found.widened_ratio = max(query.frequency / f, f / query.frequency)
    return found
