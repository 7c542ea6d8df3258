"""`phasematch evaluate`: replay held-out query clips against every database of a bundle.

Each query clip goes through the in-process replay (offline Algorithm 1: centred
embeddings of the whole clip, `EngineMatcher`), with frequency scaling and, for
comparison, without it. Per database the report has:

- label retrieval (the source character's own database): the share of played frames
  taken from database clips with the query's content label (file names
  `dataset-N_{content}_{style}_{id}`), or, for synthetic clips with ground truth on
  both sides, with the query frame's ground-truth gait;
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
  footfall timing offset in source steps (median per clip, then over clips).

Modes: "scaled" (offline, frequency scaling), "unscaled" (offline, fixed windows) and,
with online=True, "online": the server's own path (each query the last second of source
frames, embedded at its centre and extrapolated, `EngineMatcher(online=True)`).
The paper's tables (`tables`): the average-pose network's error and the manifold overlap.
"""

from __future__ import annotations

import json
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phasematch.evaluation.cadence import cadence_track
from phasematch.evaluation.footfalls import cadence_hit, clip_footfalls, footfall_offsets
from phasematch.motion.skeleton import leg_length
from phasematch.phase import circular_difference
from phasematch.progress import progress_bar

NO_LABEL = None
MIN_UNIT_SECONDS = 0.5


# ---------------------------------------------------------------- small metrics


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


def transition_jumps(positions: np.ndarray, transitions) -> dict:
    """Sums and counts of the mean joint displacement at transition frames and elsewhere."""
    step = np.linalg.norm(np.diff(np.asarray(positions, dtype=np.float64), axis=0), axis=-1).mean(axis=1)
    at = np.zeros(len(step), dtype=bool)  # step[t - 1] is the move into frame t
    for t in transitions:
        if 1 <= t <= len(step):
            at[t - 1] = True
    return {"jump_sum": float(step[at].sum()), "jumps": int(at.sum()),
            "other_sum": float(step[~at].sum()), "others": int((~at).sum())}


def _r(x, digits: int = 4):
    return None if x is None else round(float(x), digits)


# ---------------------------------------------------------------- inputs


@dataclass
class QueryClip:
    name: str
    path: Path
    character: str
    fps: float
    positions: np.ndarray  # (F, J, 3) global, at the character's fps
    root_speed: np.ndarray  # (F,)
    cadence: list  # footfall frequency per cadence window
    labels: list  # (F,) label per frame (content label or ground-truth gait), None where unknown
    content: str | None  # the file name's content label (dataset-N_... names only)
    truth_phase: np.ndarray | None  # (F,) cycles, ground truth resampled to fps
    steps: dict | None = None  # footfalls.clip_footfalls of the clip's motion

    @property
    def n_frames(self) -> int:
        return len(self.positions)


def _truth_at(values: list, n: int, fps: float, truth_fps: float) -> list:
    idx = np.clip(np.round(np.arange(n) * truth_fps / fps).astype(int), 0, len(values) - 1)
    return [values[i] for i in idx]


def select_files(folder: Path, max_clips: int | None) -> list[Path]:
    """The folder's BVH files by name; with max_clips, that many spread evenly over the list."""
    files = sorted(folder.glob("*.bvh"))
    if max_clips is not None and 0 < max_clips < len(files):
        pick = np.unique(np.round(np.linspace(0, len(files) - 1, max_clips)).astype(int))
        files = [files[i] for i in pick]
    return files


def load_query(engine, path: Path, source: str | None) -> QueryClip:
    from phasematch.clients.replay import guess_source, load_source
    from phasematch.motion import compute_features, parse_labels, read_bvh
    from phasematch.motion.synthetic import read_truth

    raw = read_bvh(path)
    if source is None:
        source = guess_source(engine, raw)
    ch = engine.character(source)
    if raw.skeleton.names != ch.skeleton.names:
        raise ValueError(f"{path.name}: its skeleton is not {source!r}'s")
    motion = load_source(path, ch.fps)
    positions = motion.global_positions()
    if len(positions) < 2:
        raise ValueError(f"{path.name}: fewer than two frames")
    feats = compute_features(positions, ch.info, ch.skeleton.parents, ch.fps)
    cadence = cadence_track(feats.foot_heights, feats.foot_speeds, ch.fps,
                            size=leg_length(ch.skeleton, ch.info))
    parsed = parse_labels(path.stem)
    content = parsed["content"] if "dataset" in parsed else None
    n = len(positions)
    labels: list = [content] * n
    truth_phase = None
    if path.with_name(path.stem + ".truth.json").exists():
        truth = read_truth(path)
        labels = [None if g == "transition" else g for g in _truth_at(truth["gait"], n, ch.fps, truth["fps"])]
        truth_phase = np.array(_truth_at(truth["phase"], n, ch.fps, truth["fps"]), dtype=np.float64)
    return QueryClip(path.stem, path, source, ch.fps, positions, feats.root_speed, cadence, labels,
                     content, truth_phase,
                     clip_footfalls(feats, ch.info, leg_length(ch.skeleton, ch.info)))


class DatabaseTruth:
    """Ground-truth phase and gait of a database's synthetic clips (per clip, lazily)."""

    def __init__(self, db, folders: list[Path]):
        from phasematch.motion.synthetic import GAITS

        self.db = db
        self._gaits = GAITS
        files = {}
        for folder in folders:
            for p in Path(folder).glob("*.truth.json"):
                files[p.name.removesuffix(".truth.json")] = p
        self._cache: dict[int, tuple | None] = {}
        self.frequency: dict[int, np.ndarray] = {}  # ground-truth Hz per clip frame, once read
        self.files = {i: files.get(c.name.removesuffix("_mirror")) for i, c in enumerate(db.clips)}
        self.available = any(v is not None for v in self.files.values())

    def _clip(self, i: int):
        if i not in self._cache:
            path = self.files.get(i)
            if path is None:
                self._cache[i] = None
            else:
                t = json.loads(path.read_text())
                clip = self.db.clips[i]
                n = clip.frames
                gait = _truth_at(t["gait"], n, clip.fps, t["fps"])
                phase = np.array(_truth_at(t["phase"], n, clip.fps, t["fps"]), dtype=np.float64)
                gait = [None if g == "transition" else g for g in gait]
                self.frequency[i] = np.array(_truth_at(t["frequency"], n, clip.fps, t["fps"]), dtype=np.float64)
                if clip.mirrored:
                    # The mirror's left leg is the original's right leg (legs[1]): its phase
                    # zero is that leg's strike, phase - offsets[1] of the frame's gait.
                    table = self._gaits.get(t.get("character"), {})
                    shift = np.array([table[g].offsets[1] if g in table else np.nan for g in gait])
                    phase = np.mod(phase - shift, 1.0)
                    gait = [g if np.isfinite(s) else None for g, s in zip(gait, shift)]
                self._cache[i] = (gait, phase)
        return self._cache[i]

    def at(self, clips: np.ndarray, frames: np.ndarray) -> tuple[list, np.ndarray]:
        """Gait labels (None where unknown) and phases (NaN) at played (clip, frame) pairs."""
        gaits, phases = [], np.full(len(clips), np.nan)
        for k, (c, f) in enumerate(zip(clips, frames)):
            entry = self._clip(int(c))
            if entry is None:
                gaits.append(None)
                continue
            g, p = entry
            i = int(np.clip(round(float(f)), 0, len(g) - 1))
            gaits.append(g[i])
            phases[k] = p[i] if g[i] is not None else np.nan
        return gaits, phases


# ---------------------------------------------------------------- replay


@dataclass
class Played:
    segments: list
    clip: np.ndarray  # (F,) database clip index per output frame
    frame: np.ndarray  # (F,) fractional frame within that clip
    global_frame: np.ndarray  # (F,) int, database frame (rounded)
    positions: np.ndarray  # (F, J, 3) output global positions
    cadence: list = field(default_factory=list)
    smooth: dict | None = None
    steps: dict | None = None  # footfalls.clip_footfalls of the output motion


def _shared_matcher(engine, source: str, target: str, positions: np.ndarray, fps: float,
                    embedding: dict, scaled: bool):
    from phasematch.clients.replay import EngineMatcher

    m = EngineMatcher.__new__(EngineMatcher)  # EngineMatcher without re-embedding the clip
    m.engine, m.source, m.target = engine, source, target
    m.positions, m.fps, m.online, m.scaled = positions, fps, False, scaled
    m.db, m.start, m.embedding = engine.database(target), None, embedding
    return m


def play_segments(target_db, clip_frames: dict, segments: list, n_frames: int, fps: float,
                  halflife: float):
    """The output motion of given segments (the replay's player, another half-life)."""
    from phasematch.clients.replay import Player

    player = Player(target_db, clip_frames, halflife=halflife, output_fps=fps)
    frame = 0
    for seg in segments:
        count = min(len(seg.frames), n_frames - frame)
        player.play(seg, count)
        frame += count
    return player.motion("replay")


def replay(engine, query: QueryClip, target: str, embedding: dict, *, scaled: bool,
           halflife: float, smoothness: bool, online: bool = False) -> Played:
    """online: the server's path (the last second of source frames per query) instead of
    the offline Algorithm 1 over the clip's centred embeddings."""
    from phasematch.clients.replay import EngineMatcher, run_replay, target_from_engine
    from phasematch.motion import compute_features

    db = engine.database(target)
    tdb, clip_frames = target_from_engine(engine, target)
    if online:
        matcher = EngineMatcher(engine, query.character, target, query.positions, query.fps,
                                online=True, frequency_scaling=scaled)
    else:
        matcher = _shared_matcher(engine, query.character, target, query.positions, query.fps,
                                  embedding, scaled)
    motion, segments = run_replay(matcher, tdb, clip_frames, query.n_frames, query.fps, halflife=halflife)
    clips, frames = [], []
    for seg in segments:
        count = min(len(seg.frames), query.n_frames - len(frames))
        clips += [seg.clip_index] * count
        frames += seg.frames[:count]
    clips_a, frames_a = np.array(clips, dtype=int), np.array(frames, dtype=np.float64)
    lengths = np.array([c.frames for c in db.clips])
    local = np.clip(np.round(frames_a).astype(int), 0, lengths[clips_a] - 1)
    played = Played(segments, clips_a, frames_a, db.clip_starts[clips_a] + local, motion.global_positions())
    ch = engine.character(target)
    feats = compute_features(played.positions, ch.info, ch.skeleton.parents, query.fps)
    played.cadence = cadence_track(feats.foot_heights, feats.foot_speeds, query.fps,
                                   size=leg_length(ch.skeleton, ch.info))
    played.steps = clip_footfalls(feats, ch.info, leg_length(ch.skeleton, ch.info))
    if smoothness:
        transitions = [s.source_frame for s in segments[1:]]
        hard = play_segments(tdb, clip_frames, segments, query.n_frames, query.fps, 0.0)
        played.smooth = {"inertialized": transition_jumps(played.positions, transitions),
                         "hard": transition_jumps(hard.global_positions(), transitions)}
    return played


# ---------------------------------------------------------------- metrics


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
            "accuracy": _r(hits / total) if total else None, "frames": total, "queries": used,
            "label_source": source,
            "per_label": {k: {"accuracy": _r(h / n), "frames": n} for k, (h, n) in sorted(per_label.items())},
            "reason": None if total else ("every query clip is in the database" if excluded and not used
                                          else "no query carries a content label or ground truth")}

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
        out["cadence"] = {"median_ratio": _r(med), "p25": _r(p25), "p75": _r(p75), "iqr": _r(p75 - p25),
                          "error": _r(abs(med - 1)), "windows": len(ratios), "clips": clips_used,
                          "output_not_periodic": in_only}
    else:
        out["cadence"] = {"median_ratio": None, "p25": None, "p75": None, "iqr": None, "error": None,
                          "windows": 0, "clips": 0, "output_not_periodic": in_only,
                          "reason": "no window where both input and output are periodic"}

    # speed ordering and gait semantics
    units = []
    for q, p in items:
        for label, mask in _units(q).items():
            units.append((label, float(np.median(q.root_speed[mask])),
                          float(np.median(db.root_speed[p.global_frame[mask]]))))
    rho, pval = spearman([u[1] for u in units], [u[2] for u in units])
    out["speed"] = {"spearman": _r(rho), "p_value": _r(pval, 6), "units": len(units),
                    "unit": "labelled stretch of a clip" if any(u[0] is not None for u in units) else "clip"}
    gaits = {}
    for label in sorted({u[0] for u in units if u[0] is not None}):
        sel = [u for u in units if u[0] == label]
        r, _ = spearman([u[1] for u in sel], [u[2] for u in sel])
        gaits[label] = {"units": len(sel), "median_query_speed": _r(np.median([u[1] for u in sel]), 2),
                        "median_target_speed": _r(np.median([u[2] for u in sel]), 2), "spearman": _r(r)}
    counts = Counter()
    names = [c.name.removesuffix("_mirror") for c in db.clips]
    for _, p in items:
        counts.update(names[c] for c in p.clip)
    total = sum(counts.values())
    top, top_n = counts.most_common(1)[0] if counts else (None, 0)
    out["gait"] = {"per_label": gaits,
                   "walk_target_speed": gaits.get("walk", {}).get("median_target_speed"),
                   "run_target_speed": gaits.get("run", {}).get("median_target_speed"),
                   "walk_spearman": gaits.get("walk", {}).get("spearman"),
                   "run_spearman": gaits.get("run", {}).get("spearman"),
                   "top_clip": top, "top_clip_share": _r(top_n / total) if total else None,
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
        out["phase"] = {"median_error": _r(np.median(np.abs(diffs))),
                        "median_error_aligned": _r(np.median(np.abs(circular_difference(diffs, offset)))),
                        "offset": _r(offset), "frames": len(diffs)}
    else:
        out["phase"] = {"median_error": None, "median_error_aligned": None, "offset": None, "frames": 0,
                        "reason": "no synthetic query with ground truth and database truth "
                                  "(pass --database-truth DIR)"}

    out["footfalls"] = footfall_metrics(items)

    # cost terms of the matched segments
    segs = [s for _, p in items for s in p.segments]
    out["cost"] = {k: _r(np.median([s.cost.get(k, 0.0) for s in segs])) if segs else None
                   for k in ("total", "phase", "pose", "frequency", "speed")}
    out["cost"]["segments"] = len(segs)
    # segments answered with the frequency-ratio filter widened (no window within it)
    out["cost"]["widened_segments"] = sum(bool(getattr(s, "widened", False)) for s in segs)
    rates = [s.playback_rate for s in segs]
    out["cost"]["median_playback_rate"] = _r(np.median(rates)) if rates else None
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
            "cadence_hit": _r(np.mean(g["hits"])) if g["hits"] else None,
            "clips": len(g["hits"]), "target_not_stepping": g["not_stepping"],
            "median_rate_ratio": _r(np.median(g["ratios"])) if g["ratios"] else None,
            "offset_median": _r(np.median(g["medians"])) if g["medians"] else None,
            "offset_pooled_median": _r(np.median(pooled)) if len(pooled) else None,
            "offset_clips": len(g["medians"]), "footfalls": len(pooled)}
    return out


def smoothness_metrics(items: list[tuple[QueryClip, Played]], halflife: float) -> dict:
    items = [(q, p) for q, p in items if p.smooth is not None]
    agg = {}
    for key in ("inertialized", "hard"):
        s = {k: sum(p.smooth[key][k] for _, p in items) for k in ("jump_sum", "jumps", "other_sum", "others")}
        agg[key] = s
    other = agg["inertialized"]["other_sum"] / max(agg["inertialized"]["others"], 1)
    jump = agg["inertialized"]["jump_sum"] / agg["inertialized"]["jumps"] if agg["inertialized"]["jumps"] else None
    hard = agg["hard"]["jump_sum"] / agg["hard"]["jumps"] if agg["hard"]["jumps"] else None
    return {"halflife": halflife, "transitions": agg["inertialized"]["jumps"],
            "jump": _r(jump), "jump_no_inertialization": _r(hard), "motion_elsewhere": _r(other),
            "ratio": _r(jump / other) if jump is not None and other > 0 else None,
            "ratio_no_inertialization": _r(hard / other) if hard is not None and other > 0 else None}


# ---------------------------------------------------------------- driver


def evaluate(bundle: str | Path, queries: str | Path, *, source_character: str | None = None,
             max_clips: int | None = None, database_truth: list | None = None,
             halflife: float = 0.1, compare_unscaled: bool = True, online: bool = False,
             offline: bool = True, tables: bool = True, progress: bool = False,
             log=lambda m: print(m, file=sys.stderr)) -> dict:
    """online: also the server's path ("online" mode); offline=False leaves out the offline
    modes (then online is implied); tables: the paper's Table 1 and Table 2."""
    from phasematch.engine import Engine
    from phasematch.motion import BVHError, SkeletonError

    started = time.perf_counter()
    engine = Engine(bundle)
    folder = Path(queries)
    if not folder.is_dir():
        raise FileNotFoundError(f"{folder}: no such folder of query clips")
    files = select_files(folder, max_clips)
    if not files:
        raise FileNotFoundError(f"{folder}: no .bvh files")
    if source_character is not None:
        engine.character(source_character)
    truth_dirs = [Path(d) for d in (database_truth or [])]
    warnings: list[str] = []
    clips: list[QueryClip] = []
    for path in files:
        try:
            clips.append(load_query(engine, path, source_character))
        except (BVHError, SkeletonError, ValueError, OSError) as exc:  # one odd file of hundreds
            warnings.append(f"skipped {path.name}: {exc}")
    if not clips:
        raise ValueError(f"{folder}: no usable query clip ({'; '.join(warnings)})")
    sources = sorted({q.character for q in clips})
    # mode name -> (frequency scaling, online)
    modes = {"scaled": (True, False), "unscaled": (False, False), "online": (True, True)}
    if not offline:
        online, compare_unscaled = True, False
        del modes["scaled"]
    if not compare_unscaled:
        del modes["unscaled"]
    if not online:
        del modes["online"]

    overlap: dict[str, list[str]] = {}
    truths: dict[str, DatabaseTruth | None] = {}
    for name, db in engine.databases.items():
        truths[name] = DatabaseTruth(db, truth_dirs) if truth_dirs else None
        if name in sources:
            in_db = {c.name.removesuffix("_mirror") for c in db.clips}
            overlap[name] = sorted(q.name for q in clips if q.character == name and q.name in in_db)
            if overlap[name]:
                warnings.append(f"{len(overlap[name])} of {len(clips)} query clip(s) are in database "
                                f"{name!r} (split by clip!): left out of its label retrieval and "
                                f"phase metrics: {', '.join(overlap[name][:5])}"
                                f"{' ...' if len(overlap[name]) > 5 else ''}")
    for w in warnings:
        log(f"warning: {w}")

    results: dict = {(name, s): [] for name in engine.databases for s in modes}
    steps = clips
    if progress:
        steps = progress_bar(clips, desc="evaluate", unit="clip")
    for q in steps:
        emb = engine.embed_clip_frames(q.character, q.positions) if offline else None
        for name in engine.databases:
            for mode, (scaled, on) in modes.items():
                played = replay(engine, q, name, emb, scaled=scaled, halflife=halflife,
                                smoothness=mode == "scaled", online=on)
                results[(name, mode)].append((q, played))

    report: dict = {
        "bundle": str(bundle), "bundle_hash": engine.version, "queries": str(folder),
        "source_characters": sources, "clips": len(clips), "files": len(files),
        "clips_with_truth": sum(q.truth_phase is not None for q in clips),
        "query_seconds": _r(sum(q.n_frames / q.fps for q in clips), 1),
        "halflife": halflife, "database_truth": [str(d) for d in truth_dirs],
        "overlap": overlap, "warnings": warnings, "databases": {}}
    for name in engine.databases:
        relation = "same" if name in sources else "cross"
        entry = {"relation": relation, "fps": engine.database(name).fps,
                 "replayed": {m: len(results[(name, m)]) for m in modes},
                 "clips": len(engine.database(name).clips),
                 "database_truth": bool(truths[name] and truths[name].available)}
        for mode in modes:
            entry[mode] = mode_metrics(engine, name, relation, results[(name, mode)], truths[name],
                                       set(overlap.get(name, [])))
        if "scaled" in modes:
            entry["smoothness"] = smoothness_metrics(results[(name, "scaled")], halflife)
        report["databases"][name] = entry
    if tables:
        from phasematch.evaluation.tables import avgpose_error, manifold_overlap

        report["tables"] = {"avgpose_error": {n: avgpose_error(engine, n) for n in engine.databases},
                            "manifold_overlap": manifold_overlap(engine)}
    report["seconds"] = _r(time.perf_counter() - started, 1)
    return report


# ---------------------------------------------------------------- thresholds and table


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
            checks.append({"flag": flag, "database": None, "value": None, "limit": limit, "ok": False,
                           "message": f"{flag} {limit:g}: no {'same' if names is same else 'cross'}-character "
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
    row("cadence ratio, median [IQR]", lambda m, s, mode: "-" if m["cadence"]["median_ratio"] is None else
        f"{m['cadence']['median_ratio']:.3f} [{m['cadence']['p25']:.2f}, {m['cadence']['p75']:.2f}] "
        f"n={m['cadence']['windows']}")
    row("speed Spearman", lambda m, s, mode: f"{_f(m['speed']['spearman'])} (n={m['speed']['units']})")
    row("walk: target speed / Spearman", lambda m, s, mode:
        f"{_f(m['gait']['walk_target_speed'], '{:.1f}')} / {_f(m['gait']['walk_spearman'])}")
    row("run: target speed / Spearman", lambda m, s, mode:
        f"{_f(m['gait']['run_target_speed'], '{:.1f}')} / {_f(m['gait']['run_spearman'])}")
    row("top source clip share", lambda m, s, mode: _f(m["gait"]["top_clip_share"]))
    labels = sorted({k for _, _, _, m, _ in cols for k in m.get("footfalls", {})} - {"all"})
    for label in [*labels, "all"]:
        def steps(m, s, mode, label=label):
            g = m.get("footfalls", {}).get(label)
            return "-" if g is None else (
                f"{_f(g['cadence_hit'], '{:.0%}')} of {g['clips']} "
                f"(x{_f(g['median_rate_ratio'], '{:.2f}')}, {g['target_not_stepping']} still) / "
                f"{_f(g['offset_median'], '{:.2f}')}")
        row(f"{label}: strike rate within 10% (median ratio) / footfall offset, steps", steps)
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
