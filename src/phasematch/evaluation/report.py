"""The report of `phasematch evaluate`: threshold checks (the command's gates) and the
markdown table it prints."""

from __future__ import annotations


def _main(entry: dict) -> dict:
    """The mode thresholds apply to: offline with frequency scaling, else the online path."""
    return entry["scaled"] if "scaled" in entry else entry["online"]


def check_thresholds(report: dict, *, min_label_accuracy: float | None = None,
                     min_speed_spearman: float | None = None, max_cadence_error: float | None = None,
                     max_clip_share: float | None = None) -> list[dict]:
    """One entry per (threshold, database) checked; `ok` False where it fails or cannot be measured."""
    checks = []
    dbs = report["databases"]

    def add(flag, db, value, limit, ok_fn, what):
        ok = value is not None and ok_fn(value, limit)
        checks.append({"flag": flag, "database": db, "value": value, "limit": limit, "ok": bool(ok),
                       "message": (f"{flag} {limit:g}: {what} on {db} is "
                                   f"{'not measured' if value is None else f'{value:g}'}")})

    same = [n for n, e in dbs.items() if e["relation"] == "same"]
    cross = [n for n, e in dbs.items() if e["relation"] == "cross"]
    specs = [
        ("--min-label-accuracy", min_label_accuracy, same,
         lambda e: _main(e)["label_retrieval"]["accuracy"], lambda v, t: v >= t, "label accuracy"),
        ("--min-speed-spearman", min_speed_spearman, cross,
         lambda e: _main(e)["speed"]["spearman"], lambda v, t: v >= t, "speed Spearman"),
        ("--max-cadence-error", max_cadence_error, cross,
         lambda e: _main(e)["cadence"]["error"], lambda v, t: v <= t, "|median cadence ratio - 1|"),
        ("--max-clip-share", max_clip_share, cross,
         lambda e: _main(e)["gait"]["top_clip_share"], lambda v, t: v <= t, "top clip share"),
    ]
    for flag, limit, names, get, ok_fn, what in specs:
        if limit is None:
            continue
        if not names:
            relation = "same" if names is same else "cross"
            checks.append({"flag": flag, "database": None, "value": None, "limit": limit, "ok": False,
                           "message": f"{flag} {limit:g}: no {relation}-character "
                                      "database to measure it on"})
        for n in names:
            add(flag, n, get(dbs[n]), limit, ok_fn, what)
    return checks


def _f(x, fmt="{:.3f}") -> str:
    return "-" if x is None else fmt.format(x)


def markdown(report: dict) -> str:
    cols = []
    for name, e in report["databases"].items():
        for mode in ("scaled", "unscaled", "online"):
            if mode in e:
                cols.append((name, e["relation"], mode, e[mode], e.get("smoothness")))
    names = {"scaled": "scaled", "unscaled": "no scaling", "online": "online, scaled"}
    head = "| metric | " + " | ".join(f"{n} ({rel}, {names[m]})"
                                      for n, rel, m, _, _ in cols) + " |"
    rows = [head, "|---|" + "---|" * len(cols)]

    def row(title, fn):
        rows.append(f"| {title} | " + " | ".join(fn(m, s, mode) for _, _, mode, m, s in cols) + " |")

    row("label accuracy", lambda m, s, mode: _f(m.get("label_retrieval", {}).get("accuracy")))

    def walk_run(m, s, mode):
        g = m.get("label_retrieval", {}).get("walk_run")
        return "-" if not g or not g["frames"] else (
            f"{_f(g['accuracy'])} / {_f(g['gait_accuracy'])} "
            f"({g['frames']} frames, {g['excluded_frames']} left out)")
    row("walk/run label accuracy where the speed agrees (content / gait)", walk_run)
    row("cadence ratio, median [IQR]", lambda m, s, mode: "-" if m["cadence"]["median_ratio"] is None else
        f"{m['cadence']['median_ratio']:.3f} [{m['cadence']['p25']:.2f}, {m['cadence']['p75']:.2f}] "
        f"n={m['cadence']['windows']}")
    row("speed Spearman", lambda m, s, mode: f"{_f(m['speed']['spearman'])} (n={m['speed']['units']})")
    row("walk: target speed / Spearman", lambda m, s, mode:
        f"{_f(m['gait']['walk_target_speed'], '{:.1f}')} / {_f(m['gait']['walk_spearman'])}")
    row("walk: played as a still target (idle, sit, lie)", lambda m, s, mode:
        _f(m["gait"].get("walk_still_share"), "{:.1%}"))
    row("run: target speed / Spearman", lambda m, s, mode:
        f"{_f(m['gait']['run_target_speed'], '{:.1f}')} / {_f(m['gait']['run_spearman'])}")
    def top_clip(m, s, mode):
        per = [f"{k} {_f(g['top_clip_share'])}" for k, g in m["gait"]["per_label"].items()]
        return _f(m["gait"]["top_clip_share"]) + (f" ({', '.join(per)})" if per else "")
    row("top source clip share (by label)", top_clip)
    labels = sorted({k for _, _, _, m, _ in cols for k in m.get("footfalls", {})} - {"all"})
    for label in [*labels, "all"]:
        def steps(m, s, mode, label=label):
            g = m.get("footfalls", {}).get(label)
            return "-" if g is None else (
                f"{_f(g['cadence_hit'], '{:.0%}')} of {g['clips']} "
                f"(x{_f(g['median_rate_ratio'], '{:.2f}')}, {g['target_not_stepping']} still) / "
                f"{_f(g['offset_median'], '{:.2f}')}")
        row(f"{label}: strike rate within 10% (median ratio) / footfall offset, steps", steps)
    for label in [*labels, "all"]:
        def start(m, s, mode, label=label):
            g = m.get("start", {}).get(label)
            return "-" if g is None else (
                f"{_f(g['median_cycles'], '{:.2f}')} ({_f(g['within_one_cycle'], '{:.0%}')} "
                f"within one, {g['never']} never of {g['clips']})")
        row(f"{label}: source cycles until the target moves", start)
    row("phase error, cycles (raw / aligned)", lambda m, s, mode:
        f"{_f(m['phase']['median_error'])} / {_f(m['phase']['median_error_aligned'])}")
    row("median cost (phase / pose / freq / speed)", lambda m, s, mode:
        f"{_f(m['cost']['phase'])} / {_f(m['cost']['pose'])} / {_f(m['cost']['frequency'])} / "
        f"{_f(m['cost']['speed'])}")
    row("widened segments", lambda m, s, mode: str(m["cost"].get("widened_segments", 0)))
    row("transition jump / elsewhere (inertialized)", lambda m, s, mode: "" if mode != "scaled" else
        f"{_f(s['jump'], '{:.2f}')} / {_f(s['motion_elsewhere'], '{:.2f}')} (x{_f(s['ratio'], '{:.2f}')})")
    row("transition jump, no inertialization", lambda m, s, mode: "" if mode != "scaled" else
        f"{_f(s['jump_no_inertialization'], '{:.2f}')} (x{_f(s['ratio_no_inertialization'], '{:.2f}')})")
    title = (f"{report['clips']} query clip(s) ({report['query_seconds']} s) of "
             f"{', '.join(report['source_characters'])} from {report['queries']}, "
             f"bundle {report['bundle_hash'][:12]}, {report['seconds']} s")
    lines = [title, "", *rows]
    tables = report.get("tables")
    if tables:
        lines += ["", "| paper's tables | " + " | ".join(tables["avgpose_error"]) + " |",
                  "|---|" + "---|" * len(tables["avgpose_error"]),
                  "| Table 1: average-pose error, mean (median) cm per frame [the mean pose's] | "
                  + " | ".join(
                      f"{v['mean_cm']:.2f} ({v['median_cm']:.2f}) [{v.get('mean_pose_cm', 0):.2f}]"
                      for v in tables["avgpose_error"].values()) + " |",
                  "| Table 2: manifold overlap (codes shared of used) | " + " | ".join(
                      f"{tables['manifold_overlap'][n]['overlap']:.1%} "
                      f"({tables['manifold_overlap'][n]['codes_shared']} of "
                      f"{tables['manifold_overlap'][n]['codes_used']})"
                      for n in tables["avgpose_error"]) + " |"]
    for name, e in report["databases"].items():
        per = e[cols[0][2]]["gait"]["per_label"] if cols else {}
        if per:
            lines.append("")
            lines.append(f"{name}, per label (scaled): " + "; ".join(
                f"{k}: n={v['units']} query {v['median_query_speed']} -> target {v['median_target_speed']}"
                f" (rho {_f(v['spearman'], '{:.2f}')})" for k, v in per.items()))
    return "\n".join(lines)
