"""The product's goals (issue 24, "Done when"), checked on an `evaluate` report.

Each goal reads one number of the report for one path: the offline replay over whole
clips ("offline", the report's "scaled" mode) and the server's own path ("online"), both
with frequency scaling; the paper's two tables have no path.  Cross-character goals read
every database of the other character (a human query played as the dog), the label
accuracy the source's own database.  `shortfall` says how far a number is from its
goal, relative to the goal, so several trainings can be ranked on a development split
(benchmarks/select_training.py) by the goals they meet and then by how far they miss the
others (`rank_reports`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

PATHS = {"offline": "scaled", "online": "online"}  # goal path -> the report's mode


@dataclass(frozen=True)
class Goal:
    name: str
    target: float
    at_least: bool  # the value must be >= target (else <= target)
    relation: str  # "cross": the other character's database; "same": the source's; "tables"
    read: Callable[[dict], float | None]  # a mode's metrics (or the report's tables) -> value


def _get(d: dict | None, *keys):
    for k in keys:
        if not isinstance(d, dict) or d.get(k) is None:
            return None
        d = d[k]
    return d


GOALS = (
    Goal("walks: strike rate within 10%, share of clips", 0.8, True, "cross",
         lambda m: _get(m, "footfalls", "walk", "cadence_hit")),
    Goal("runs: strike rate within 10%, share of clips", 0.8, True, "cross",
         lambda m: _get(m, "footfalls", "run", "cadence_hit")),
    Goal("walks: footfall offset, steps", 0.10, False, "cross",
         lambda m: _get(m, "footfalls", "walk", "offset_median")),
    Goal("runs: footfall offset, steps", 0.10, False, "cross",
         lambda m: _get(m, "footfalls", "run", "offset_median")),
    Goal("speed Spearman", 0.9, True, "cross", lambda m: _get(m, "speed", "spearman")),
    Goal("speed Spearman within walks", 0.7, True, "cross", lambda m: _get(m, "gait", "walk_spearman")),
    Goal("speed Spearman within runs", 0.7, True, "cross", lambda m: _get(m, "gait", "run_spearman")),
    Goal("walks played at, cm/s", 60.0, True, "cross", lambda m: _get(m, "gait", "walk_target_speed")),
    Goal("runs played at, cm/s", 150.0, True, "cross", lambda m: _get(m, "gait", "run_target_speed")),
    Goal("top source clip share", 0.15, False, "cross", lambda m: _get(m, "gait", "top_clip_share")),
    Goal("same character: gait accuracy", 0.95, True, "same",
         lambda m: _get(m, "label_retrieval", "walk_run", "gait_accuracy")),
)

# The paper's values: Table 1 on the same dog data; Table 2 read per character.
TABLE_1 = Goal("Table 1: dog average-pose error, cm", 1.41, False, "tables",
               lambda t: _get(t, "avgpose_error", "dog", "mean_cm"))
TABLE_2 = Goal("Table 2: manifold overlap", 1.0, True, "tables", lambda overlap: _get(overlap, "overlap"))


def goal_checks(report: dict) -> list[dict]:
    """One check per goal, path and database measured: name, path, database, value (None:
    not measured), target, at_least, met."""
    checks = []

    def add(goal: Goal, path: str | None, database: str | None, value) -> None:
        value = None if value is None else float(value)
        met = value is not None and (value >= goal.target if goal.at_least else value <= goal.target)
        checks.append({"goal": goal.name, "path": path, "database": database, "value": value,
                       "target": goal.target, "at_least": goal.at_least, "met": bool(met)})

    dbs = report.get("databases", {})
    for goal in GOALS:
        for name, entry in dbs.items():
            if entry.get("relation") != goal.relation:
                continue
            for path, mode in PATHS.items():
                if mode in entry:
                    add(goal, path, name, goal.read(entry[mode]))
    tables = report.get("tables")
    if tables:
        if "dog" in tables.get("avgpose_error", {}):
            add(TABLE_1, None, None, TABLE_1.read(tables))
        for name, overlap in tables.get("manifold_overlap", {}).items():
            add(TABLE_2, None, name, TABLE_2.read(overlap))
    return checks


def shortfall(check: dict) -> float:
    """How far the value misses its target, relative to the target, at most 1 (one goal
    missed by far weighs no more than one not measured): 0 where met."""
    if check["met"]:
        return 0.0
    if check["value"] is None:
        return 1.0
    gap = check["target"] - check["value"] if check["at_least"] else check["value"] - check["target"]
    return float(min(1.0, gap / abs(check["target"])))


def _key(check: dict) -> tuple:
    return check["goal"], check["path"], check["database"]


def rank_reports(reports: dict[str, dict]) -> list[dict]:
    """Reports (of one query split, by name) -> per report: name, met, checks, shortfall
    (their sum), goals (the checks); best first: most checks met, then the least
    shortfall.  Only the checks every report has count (one evaluated with the tables,
    one without)."""
    every = {name: goal_checks(report) for name, report in reports.items()}
    common = set.intersection(*({_key(c) for c in checks} for checks in every.values())) if every else set()
    rows = []
    for name, checks in every.items():
        checks = [c for c in checks if _key(c) in common]
        rows.append({"name": name, "met": sum(c["met"] for c in checks), "checks": len(checks),
                     "shortfall": sum(shortfall(c) for c in checks), "goals": checks})
    return sorted(rows, key=lambda r: (-r["met"], r["shortfall"], r["name"]))


def goals_markdown(checks: list[dict]) -> str:
    """The checks as a table: one row per goal and database, one column per path."""
    if not checks:
        return ""
    paths = [p for p in (*PATHS, None) if any(c["path"] == p for c in checks)]
    rows: dict = {}
    for c in checks:
        rows.setdefault((c["goal"], c["database"], c["target"], c["at_least"]), {})[c["path"]] = c
    head = ["goal", "target", *("tables" if p is None else p for p in paths)]
    lines = ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for (goal, db, target, at_least), by_path in rows.items():
        cells = []
        for p in paths:
            c = by_path.get(p)
            cells.append("" if c is None else "not measured" if c["value"] is None
                         else f"{c['value']:.3g} {'met' if c['met'] else 'MISSED'}")
        name = goal if db is None else f"{goal} ({db})"
        lines.append(f"| {name} | {'>=' if at_least else '<='} {target:g} | " + " | ".join(cells) + " |")
    met = sum(c["met"] for c in checks)
    lines.append("")
    lines.append(f"{met} of {len(checks)} goal checks met")
    return "\n".join(lines)
