"""The index against the oracle: agreement on sampled queries, and the policy that reaches it.

A policy's numbers (policy.py) were measured on one model's databases; another model
can need other numbers.  ``calibrate`` measures, per mode, how often the server's path
(no oracle fallback: the least exact) answers the oracle's optimum on queries of the
bundle's own characters, and reads more of the index until at least ``target`` of the
answers are optimal and none costs more than ``max_excess`` above the optimum.  Where
the database has tags, half of each mode's queries carry a tag filter (one tag required
or excluded, as a game sends them): a filter narrows the eligible windows, which the
search widens its reads for, and the calibration checks that widening too.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .controls import NoCandidate, TagFilter
from .cost import MatchDatabase
from .mode_index import MODES, MatchIndex
from .oracle import oracle_search
from .policy import SearchPolicy
from .search import search
from .windows import Query, query_from_embedding

__all__ = ["QuerySource", "agreement", "calibrate", "calibration_filters", "sample_queries"]

# Each mode's queries may draw a start pose; calibrate the pose-free modes first: the
# bounded pose term runs their search inside the posed one.
_ORDER = ("cycle", "fixed", "cycle_pose", "fixed_pose")
# Filters calibrated on, at most: each one's id subsets are built and cached by the search.
MAX_FILTERS = 8


@dataclass(frozen=True)
class QuerySource:
    """A character's embedded frames, as queries come from it (its windows' embeddings)."""

    phase: np.ndarray  # (F,)
    frequency: np.ndarray  # (F,) Hz
    amplitude: np.ndarray  # (F, L, 2)
    speed: np.ndarray  # (F,) body speed (motion.features.body_speed)
    fps: float
    side: np.ndarray | None = None  # (F,) the side term's phase (NaN: none; None: no footfalls)


def calibration_filters(db: MatchDatabase, seed: int = 0) -> list[TagFilter]:
    """Tag filters to calibrate on: each of the database's tags required, and each
    excluded, where that keeps some but not all of the frames that may start a segment in
    both modes; at most MAX_FILTERS of them, drawn at random (none without tags)."""
    found = []
    for name in db.controls.tag_names:
        for tag_filter in (TagFilter(required={name}), TagFilter(excluded={name})):
            try:
                kept = [(db.starts(scaled, tag_filter).sum(), db.starts(scaled).sum())
                        for scaled in (True, False)]
            except NoCandidate:
                continue
            if all(0 < n < total for n, total in kept):
                found.append(tag_filter)
    if len(found) > MAX_FILTERS:
        rng = np.random.default_rng(seed)
        found = [found[i] for i in sorted(rng.choice(len(found), MAX_FILTERS, replace=False))]
    return found


def sample_queries(index: MatchIndex, sources: dict[str, QuerySource], per_source: int,
                   seed: int = 0) -> dict[str, tuple[list[Query], list, list]]:
    """Per mode name: per_source queries from random frames of each source (same character
    and others), each with its frame's side where the source has one, with start poses from
    random frames of the index's database in the posed modes, and every other query a random
    one of calibration_filters (else None)."""
    rng = np.random.default_rng(seed)
    db = index.database
    choices = calibration_filters(db, seed)
    out = {}
    for name, (scaled, posed) in MODES.items():
        queries, poses, filters = [], [], []
        for source in sources.values():
            frames = rng.choice(source.phase.size, min(per_source, source.phase.size),
                                replace=False)
            for f in frames:
                query = query_from_embedding(
                    float(source.phase[f]), float(source.frequency[f]), source.amplitude[f],
                    source.fps, db.window_config, scaled=scaled, speed=float(source.speed[f]))
                if source.side is not None and np.isfinite(source.side[f]):
                    query = replace(query, side=float(source.side[f]))
                queries.append(query)
                poses.append(db.pose[rng.integers(db.pose.shape[0])] if posed else None)
                filtered = choices and len(filters) % 2 == 1
                filters.append(choices[rng.integers(len(choices))] if filtered else None)
        out[name] = (queries, poses, filters)
    return out


def agreement(index: MatchIndex, queries: list[Query], poses: list | None = None,
              policy: SearchPolicy | None = None, *, optima: list | None = None,
              filters: list | None = None, continuing: list | None = None) -> dict:
    """search() against the oracle: the share of answers optimal (the oracle's frame, or a
    tie of its cost), the worst relative cost above the optimum, the share proven optimal,
    oracle fallbacks, and queries with no window within the frequency ratio (widened).
    optima: the oracle's answers when known; filters and continuing: per query, as
    search's (the oracle gets the same)."""
    poses = [None] * len(queries) if poses is None else list(poses)
    filters = [None] * len(queries) if filters is None else list(filters)
    continuing = [None] * len(queries) if continuing is None else list(continuing)
    traces: list[dict] = [{} for _ in queries]
    found = search(index, queries, poses, policy, traces=traces, filters=filters,
                   continuing=continuing)
    if optima is None:
        optima = [oracle_search(index.database, q, p, index.config, tag_filter=f, continuing=c)
                  for q, p, f, c in zip(queries, poses, filters, continuing)]
    same = widened = 0
    worst = 0.0
    for got, want in zip(found, optima):
        if want is None or got is None:
            same += want is None and got is None
            continue
        widened += want.widened
        excess = (got.cost - want.cost) / max(abs(want.cost), 1e-12)
        same += (got.frame == want.frame or excess <= 1e-9) and got.widened == want.widened
        worst = max(worst, excess)
    n = max(len(queries), 1)
    return {"queries": len(queries), "agreement": same / n, "worst_excess": worst,
            "certified": sum(bool(t.get("certified")) for t in traces) / n,
            "fallbacks": sum(bool(t.get("fallback")) for t in traces), "no_eligible": widened}


def calibrate(index: MatchIndex, samples: dict[str, tuple[list[Query], list, list]], *,
              target: float = 0.99, max_excess: float = 0.01, max_steps: int = 6,
              start: SearchPolicy | None = None) -> tuple[SearchPolicy, dict]:
    """The policy, from ``start`` (the index's), whose every mode meets the target on its
    sample (sample_queries), measured on the server's path; per mode the report has the
    final agreement, worst excess, the steps taken and whether it met.  A mode that has
    not met after max_steps keeps its last (largest) numbers.

    With a bounded pose term a posed query's answer may be the pose-free search's (plus
    the bound), so a posed mode that misses grows its pose-free mode too; every mode's
    agreement is measured again at the end, with the policy as it ended."""
    base = start or index.policy
    policy = replace(base, exact=False, oracle_fallback=False)
    bounded = index.config.max_pose_cost is not None
    optima, steps = {}, {}
    for name in _ORDER:
        queries, poses, filters = samples.get(name, ([], [], []))
        if not queries:
            continue
        scaled, posed = MODES[name]
        optima[name] = [oracle_search(index.database, q, p, index.config, tag_filter=f)
                        for q, p, f in zip(queries, poses, filters)]
        steps[name] = 0
        while steps[name] < max_steps:
            result = agreement(index, queries, poses, policy, optima=optima[name],
                               filters=filters)
            if result["agreement"] >= target and result["worst_excess"] <= max_excess:
                break
            grown = policy
            for mode_posed in ((True, False) if posed and bounded else (posed,)):
                mode = grown.mode(scaled, mode_posed)
                nlist = index.mode(scaled, mode_posed).ivf.nlist
                grown = grown.with_mode(scaled, mode_posed, mode.grown(nlist))
            if grown == policy:  # every list read already
                break
            policy = grown
            steps[name] += 1
    report = {}
    for name, want in optima.items():
        queries, poses, filters = samples[name]
        result = agreement(index, queries, poses, policy, optima=want, filters=filters)
        report[name] = {"queries": result["queries"],
                        "filtered": sum(f is not None for f in filters),
                        "agreement": round(float(result["agreement"]), 4),
                        "worst_excess": round(float(result["worst_excess"]), 6),
                        "steps": steps[name],
                        "met": bool(result["agreement"] >= target
                                    and result["worst_excess"] <= max_excess)}
    calibrated = replace(policy, exact=base.exact, oracle_fallback=base.oracle_fallback)
    return calibrated, {"target": target, "max_excess": max_excess, "modes": report}
