"""The metrics of `phasematch evaluate`, per database and mode, over replayed query clips.

- label retrieval (the source character's own database): the share of played frames
  taken from database clips with the query's content label (file names
  `dataset-N_{content}_{style}_{id}`), or, for synthetic clips with ground truth on
  both sides, with the query frame's ground-truth gait; and on walk and run frames whose
  1 s root speed agrees with their label (`gait_accuracy`), by content label and by gait;
- cadence: per analysis window (4 s, hop 1 s; a shorter clip is one window) the
  ratio of the output's footfall frequency to the input's (`cadence.footfall_frequency`,
  one foot's full cycles on both sides); median and interquartile range over windows;
- speed ordering: Spearman correlation between the query's root speed and the played
  target's database root speed (medians over each query unit: a clip, or for a
  synthetic clip each of its ground-truth gaits);
- gait semantics: per label, the median played target speed and the Spearman
  correlation within that label; the share of played frames from the most used
  database clip (a clip and its mirror are one source clip);
- phase truth (synthetic): circular error in cycles between the query's and the
  played database frame's ground-truth phase, raw and after removing the constant
  offset (the circular mean of the differences) between the two characters' phase zeros;
- smoothness: mean joint-position jump (global positions of the output) at segment
  transitions with inertialization (default half-life) and without (half-life 0),
  against the mean per-frame joint motion elsewhere;
- footfalls from the motion (`footfalls`), per content label (walks and runs apart):
  the share of clips whose played target's strike rate (one hind foot, strike to strike)
  is within 10% of the source's (one foot), a target that does not step a miss; the
  footfall timing offset in source steps (median per clip, then over clips);
- start: per content label, how many source cycles (1 / its strike rate) pass from the
  source's first moving frame (1 s root speed of 0.3 leg lengths/s or more) until the
  played target moves (its frames' 1 s body speed as high) and keeps moving for 0.5 s.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from phasematch.engine.core import STILL_LEG_SPEED
from phasematch.evaluation.footfalls import cadence_hit, footfall_offsets
from phasematch.evaluation.playback import Played
from phasematch.evaluation.queries import DatabaseTruth, QueryClip
from phasematch.motion.features import body_speed
from phasematch.phase import circular_difference

NO_LABEL = None
MIN_UNIT_SECONDS = 0.5
# A played target frame stands still (idle, sitting, lying) below 0.3 leg lengths per second
# over its 1 s window (the engine's still source; `phasematch tag` reads idle the same):
# Database.body_speed is log(1 + that).
STILL_BODY_SPEED = float(np.log1p(STILL_LEG_SPEED))
# Walk and run frames count in the gait accuracy where their 1 s root speed agrees with their
# label: a walk between 0.5 and 2 leg lengths per second (0.5-2 m/s for a human, whose walk
# turns into a run near 2 m/s), a run above 2; standing starts and slowing ends are left out.
GAIT_SPEEDS = {"walk": (0.5, 2.0), "run": (2.0, np.inf)}
# Database content labels by gait: a sideways or backward walk is a walk, a dash a run.
GAIT_OF_CONTENT = {"walk": "walk", "walk-back": "walk", "walk-left": "walk", "walk-right": "walk",
                   "run": "run", "dash": "run"}


def circular_mean(x) -> float:
    x = 2 * np.pi * np.asarray(x, dtype=np.float64)
    return float(np.mod(np.arctan2(np.sin(x).mean(), np.cos(x).mean()) / (2 * np.pi), 1.0))


def spearman(x, y) -> tuple[float | None, float | None]:
    """Spearman's rho and its p-value, or (None, None) with under 3 points or a constant side."""
    from scipy.stats import spearmanr

    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None, None
    res = spearmanr(x, y)
    return float(res.statistic), float(res.pvalue)


def rounded(x, digits: int = 4):
    """x rounded to digits as a float (JSON-ready), None stays None."""
    return None if x is None else round(float(x), digits)


def _units(query: QueryClip) -> dict:
    """Label -> bool mask of the frames of each query unit (a labelled stretch of the clip)."""
    min_frames = max(3, int(MIN_UNIT_SECONDS * query.fps))
    labels = query.labels
    names = sorted({x for x in labels if x is not None})
    if not names:
        return {NO_LABEL: np.ones(query.n_frames, dtype=bool)}
    out = {}
    for name in names:
        mask = np.array([x == name for x in labels])
        if mask.sum() >= min_frames:
            out[name] = mask
    return out


def one_second_speed(query: QueryClip) -> np.ndarray:
    """(F,) the root's mean ground speed over the second around each frame, leg lengths/s
    (Database.body_speed's measure, of the query)."""
    return np.expm1(body_speed(query.root_speed, query.leg, round(query.fps)))


def gait_accuracy(items: list[tuple[QueryClip, object]], db_content: list) -> dict:
    """Label accuracy on the walk and run frames whose 1 s root speed agrees with their
    label (GAIT_SPEEDS): the share played from a database clip of the same content label
    (`accuracy`) and of the same gait (`gait_accuracy`, GAIT_OF_CONTENT)."""
    per: dict = {}
    excluded = 0
    for q, p in items:
        if q.content not in GAIT_SPEEDS:
            continue
        lo, hi = GAIT_SPEEDS[q.content]
        speed = one_second_speed(q)
        agrees = (speed >= lo) & (speed < hi)
        excluded += int((~agrees).sum())
        got = [db_content[c] for c in np.asarray(p.clip)[agrees]]
        e = per.setdefault(q.content, [0, 0, 0])
        e[0] += sum(g == q.content for g in got)
        e[1] += sum(GAIT_OF_CONTENT.get(g) == q.content for g in got)
        e[2] += len(got)
    frames = sum(e[2] for e in per.values())
    return {"accuracy": rounded(sum(e[0] for e in per.values()) / frames) if frames else None,
            "gait_accuracy": rounded(sum(e[1] for e in per.values()) / frames) if frames else None,
            "frames": frames, "excluded_frames": excluded,
            "speeds_leg_per_s": {k: [lo, None if hi == np.inf else hi]
                                 for k, (lo, hi) in GAIT_SPEEDS.items()},
            "per_label": {k: {"accuracy": rounded(e[0] / e[2]) if e[2] else None,
                              "gait_accuracy": rounded(e[1] / e[2]) if e[2] else None, "frames": e[2]}
                          for k, e in sorted(per.items())}}


def mode_metrics(engine, target: str, relation: str, items: list[tuple[QueryClip, Played]],
                 truth: DatabaseTruth | None, excluded: set[str]) -> dict:
    """Every metric of one database and one mode (scaled or not) over the query clips."""
    db = engine.database(target)
    out: dict = {}

    # label retrieval (same character)
    if relation == "same":
        db_content = [c.labels.get("content") if "dataset" in c.labels else None for c in db.clips]
        hits = total = 0
        per_label: dict = {}
        source = None
        used = 0
        for q, p in items:
            if q.name in excluded:
                continue
            if q.content is not None:
                want = [q.content] * q.n_frames
                got = [db_content[c] for c in p.clip]
                source = source or "file name content label"
            elif q.truth_phase is not None and truth is not None and truth.available:
                want = q.labels
                got, _ = truth.at(p.clip, p.frame)
                source = source or "ground-truth gait per frame"
            else:
                continue
            used += 1
            for w, g in zip(want, got):
                if w is None:
                    continue
                e = per_label.setdefault(w, [0, 0])
                e[1] += 1
                total += 1
                if g == w:
                    e[0] += 1
                    hits += 1
        out["label_retrieval"] = {
            "accuracy": rounded(hits / total) if total else None, "frames": total, "queries": used,
            "label_source": source,
            "per_label": {k: {"accuracy": rounded(h / n), "frames": n}
                          for k, (h, n) in sorted(per_label.items())},
            "reason": None if total else ("every query clip is in the database" if excluded and not used
                                          else "no query carries a content label or ground truth"),
            "walk_run": gait_accuracy([(q, p) for q, p in items if q.name not in excluded], db_content)}

    # cadence
    ratios, in_only, clips_used = [], 0, 0
    for q, p in items:
        got = False
        for fi, fo in zip(q.cadence, p.cadence):
            if fi is None:
                continue
            if fo is None:
                in_only += 1
                continue
            ratios.append(fo / fi)
            got = True
        clips_used += got
    if ratios:
        p25, med, p75 = np.percentile(ratios, [25, 50, 75])
        out["cadence"] = {"median_ratio": rounded(med), "p25": rounded(p25), "p75": rounded(p75),
                          "iqr": rounded(p75 - p25),
                          "error": rounded(abs(med - 1)), "windows": len(ratios), "clips": clips_used,
                          "output_not_periodic": in_only}
    else:
        out["cadence"] = {"median_ratio": None, "p25": None, "p75": None, "iqr": None, "error": None,
                          "windows": 0, "clips": 0, "output_not_periodic": in_only,
                          "reason": "no window where both input and output are periodic"}

    # speed ordering and gait semantics
    names = [c.name.removesuffix("_mirror") for c in db.clips]  # (a mirror counts as its clip)
    units, still, label_clips = [], {}, {}
    for q, p in items:
        for label, mask in _units(q).items():
            units.append((label, float(np.median(q.root_speed[mask])),
                          float(np.median(db.root_speed[p.global_frame[mask]]))))
            played = db.body_speed[p.global_frame[mask]] < STILL_BODY_SPEED
            still.setdefault(label, []).append(played)
            label_clips.setdefault(label, Counter()).update(names[c] for c in p.clip[mask])
    rho, pval = spearman([u[1] for u in units], [u[2] for u in units])
    out["speed"] = {"spearman": rounded(rho), "p_value": rounded(pval, 6), "units": len(units),
                    "unit": "labelled stretch of a clip" if any(u[0] is not None for u in units) else "clip"}
    gaits = {}
    for label in sorted({u[0] for u in units if u[0] is not None}):
        sel = [u for u in units if u[0] == label]
        r, _ = spearman([u[1] for u in sel], [u[2] for u in sel])
        top, top_n = label_clips[label].most_common(1)[0]
        gaits[label] = {"units": len(sel),
                        "median_query_speed": rounded(np.median([u[1] for u in sel]), 2),
                        "median_target_speed": rounded(np.median([u[2] for u in sel]), 2),
                        "spearman": rounded(r),
                        "still_share": rounded(np.concatenate(still[label]).mean()),
                        "top_clip": top, "top_clip_share": rounded(top_n / label_clips[label].total()),
                        "source_clips_used": len(label_clips[label])}
    counts = Counter()
    for _, p in items:
        counts.update(names[c] for c in p.clip)
    total = sum(counts.values())
    top, top_n = counts.most_common(1)[0] if counts else (None, 0)
    out["gait"] = {"per_label": gaits,
                   "walk_target_speed": gaits.get("walk", {}).get("median_target_speed"),
                   "run_target_speed": gaits.get("run", {}).get("median_target_speed"),
                   "walk_spearman": gaits.get("walk", {}).get("spearman"),
                   "run_spearman": gaits.get("run", {}).get("spearman"),
                   "walk_still_share": gaits.get("walk", {}).get("still_share"),
                   "top_clip": top, "top_clip_share": rounded(top_n / total) if total else None,
                   "source_clips_used": len(counts)}

    # phase truth
    diffs = []
    if truth is not None and truth.available:
        for q, p in items:
            if q.truth_phase is None or (relation == "same" and q.name in excluded):
                continue
            _, tphase = truth.at(p.clip, p.frame)
            ok = np.isfinite(tphase) & np.array([x is not None for x in q.labels])
            diffs.append(circular_difference(q.truth_phase[ok], tphase[ok]))
    diffs = np.concatenate(diffs) if diffs else np.zeros(0)
    if len(diffs):
        offset = circular_mean(diffs)
        out["phase"] = {"median_error": rounded(np.median(np.abs(diffs))),
                        "median_error_aligned": rounded(
                            np.median(np.abs(circular_difference(diffs, offset)))),
                        "offset": rounded(offset), "frames": len(diffs)}
    else:
        out["phase"] = {"median_error": None, "median_error_aligned": None, "offset": None, "frames": 0,
                        "reason": "no synthetic query with ground truth and database truth "
                                  "(pass --database-truth DIR)"}

    out["footfalls"] = footfall_metrics(items)
    out["start"] = start_metrics(items, db.body_speed)

    # cost terms of the matched segments
    segs = [s for _, p in items for s in p.segments]
    out["cost"] = {k: rounded(np.median([s.cost.get(k, 0.0) for s in segs])) if segs else None
                   for k in ("total", "phase", "pose", "frequency", "speed")}
    out["cost"]["segments"] = len(segs)
    # segments answered with the frequency-ratio filter widened (no window within it)
    out["cost"]["widened_segments"] = sum(bool(getattr(s, "widened", False)) for s in segs)
    rates = [s.playback_rate for s in segs]
    out["cost"]["median_playback_rate"] = rounded(np.median(rates)) if rates else None
    return out


def footfall_metrics(items: list[tuple[QueryClip, Played]]) -> dict:
    """Per content label (and "all"): strike-rate agreement and footfall timing offset
    (module footfalls), over the clips whose source steps."""
    groups: dict = {}
    for q, p in items:
        if q.steps is None or p.steps is None:
            continue
        hit = cadence_hit(q.steps["rate"], p.steps["rate"])
        offsets = footfall_offsets(q.steps["footfalls"], p.steps["footfalls"])
        for label in {"all", q.content or "all"}:
            g = groups.setdefault(label, {"hits": [], "ratios": [], "medians": [], "offsets": [],
                                          "not_stepping": 0})
            if hit is not None:
                g["hits"].append(hit)
                if p.steps["rate"] is None:
                    g["not_stepping"] += 1
                else:
                    g["ratios"].append(p.steps["rate"] / q.steps["rate"])
            if len(offsets):
                g["medians"].append(float(np.median(offsets)))
                g["offsets"].append(offsets)
    out = {}
    for label, g in sorted(groups.items()):
        pooled = np.concatenate(g["offsets"]) if g["offsets"] else np.zeros(0)
        out[label] = {
            "cadence_hit": rounded(np.mean(g["hits"])) if g["hits"] else None,
            "clips": len(g["hits"]), "target_not_stepping": g["not_stepping"],
            "median_rate_ratio": rounded(np.median(g["ratios"])) if g["ratios"] else None,
            "offset_median": rounded(np.median(g["medians"])) if g["medians"] else None,
            "offset_pooled_median": rounded(np.median(pooled)) if len(pooled) else None,
            "offset_clips": len(g["medians"]), "footfalls": len(pooled)}
    return out


def start_cycles(query: QueryClip, played_speed: np.ndarray, hold_seconds: float = 0.5
                 ) -> float | None:
    """Source cycles from the source's first moving frame until the played target moves
    (played_speed: its frames' Database.body_speed) for hold_seconds on end; inf where it
    never does, None where the source never moves or does not step."""
    rate = None if query.steps is None else query.steps["rate"]
    moving = np.flatnonzero(one_second_speed(query) >= STILL_LEG_SPEED)
    if rate is None or not len(moving):
        return None
    hold = max(1, round(hold_seconds * query.fps))
    target = np.asarray(played_speed) >= STILL_BODY_SPEED
    runs = np.convolve(target[moving[0]:].astype(int), np.ones(hold, int), "valid")
    first = np.flatnonzero(runs == hold)
    return float(first[0] * rate / query.fps) if len(first) else float("inf")


def start_metrics(items: list[tuple[QueryClip, Played]], body_speed: np.ndarray) -> dict:
    """Per content label (and "all"): start_cycles' median over the clips whose target
    moves, the share of all within one source cycle, and how many never move."""
    groups: dict = {}
    for q, p in items:
        cycles = start_cycles(q, body_speed[p.global_frame])
        if cycles is None:
            continue
        for label in {"all", q.content or "all"}:
            groups.setdefault(label, []).append(cycles)
    return {label: {"clips": len(v),
                    "median_cycles": rounded(np.median([x for x in v if np.isfinite(x)]))
                    if any(np.isfinite(v)) else None,
                    "within_one_cycle": rounded(np.mean(np.asarray(v) <= 1)),
                    "never": int(np.isinf(v).sum())}
            for label, v in sorted(groups.items())}


def smoothness_metrics(items: list[tuple[QueryClip, Played]], halflife: float) -> dict:
    items = [(q, p) for q, p in items if p.smooth is not None]
    agg = {}
    for key in ("inertialized", "hard"):
        s = {k: sum(p.smooth[key][k] for _, p in items)
             for k in ("jump_sum", "jumps", "other_sum", "others")}
        agg[key] = s
    inertialized = agg["inertialized"]
    other = inertialized["other_sum"] / max(inertialized["others"], 1)
    jump = inertialized["jump_sum"] / inertialized["jumps"] if inertialized["jumps"] else None
    hard = agg["hard"]["jump_sum"] / agg["hard"]["jumps"] if agg["hard"]["jumps"] else None
    return {"halflife": halflife, "transitions": inertialized["jumps"],
            "jump": rounded(jump), "jump_no_inertialization": rounded(hard),
            "motion_elsewhere": rounded(other),
            "ratio": rounded(jump / other) if jump is not None and other > 0 else None,
            "ratio_no_inertialization": rounded(hard / other) if hard is not None and other > 0 else None}
