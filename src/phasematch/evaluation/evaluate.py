"""`phasematch evaluate`: replay held-out query clips against every database of a bundle.

Each query clip (`queries`) goes through the in-process replay (`playback`: offline
Algorithm 1, centred embeddings of the whole clip, `clients.replay.EngineMatcher`), with
frequency scaling and, for comparison, without it; per database and mode the report has
the metrics of `metrics` (label retrieval, cadence, speed ordering, gait semantics, phase
truth, smoothness, footfalls); `report` checks its thresholds and prints it as a table.

Modes: "scaled" (offline, frequency scaling), "unscaled" (offline, fixed windows) and,
with online=True, "online": the server's own path (each query the last second of source
frames, embedded at its centre and extrapolated, `EngineMatcher(online=True)`).
The paper's tables (`tables`): the average-pose network's error and the manifold overlap.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from phasematch.engine import Engine
from phasematch.evaluation.metrics import mode_metrics, rounded, smoothness_metrics
from phasematch.evaluation.playback import replay
from phasematch.evaluation.queries import DatabaseTruth, QueryClip, load_query, select_files
from phasematch.evaluation.tables import avgpose_error, manifold_overlap
from phasematch.motion import BVHError, SkeletonError
from phasematch.progress import progress_bar


def evaluate(bundle: str | Path, queries: str | Path, *, source_character: str | None = None,
             max_clips: int | None = None, database_truth: list | None = None,
             halflife: float = 0.1, compare_unscaled: bool = True, online: bool = False,
             offline: bool = True, tables: bool = True, progress: bool = False,
             footfall_sync: bool = True, log=lambda m: print(m, file=sys.stderr)) -> dict:
    """online: also the server's path ("online" mode); offline=False leaves out the offline
    modes (then online is implied); tables: the paper's Table 1 and Table 2; footfall_sync:
    the segments warped into step (engine.footfall_sync), as the server plays them."""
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
                                smoothness=mode == "scaled", online=on,
                                footfall_sync=footfall_sync)
                results[(name, mode)].append((q, played))

    report: dict = {
        "bundle": str(bundle), "bundle_hash": engine.version, "queries": str(folder),
        "source_characters": sources, "clips": len(clips), "files": len(files),
        "clips_with_truth": sum(q.truth_phase is not None for q in clips),
        "query_seconds": rounded(sum(q.n_frames / q.fps for q in clips), 1),
        "halflife": halflife, "footfall_sync": footfall_sync, "database_truth": [str(d) for d in truth_dirs],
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
        report["tables"] = {"avgpose_error": {n: avgpose_error(engine, n) for n in engine.databases},
                            "manifold_overlap": manifold_overlap(engine)}
    report["seconds"] = rounded(time.perf_counter() - started, 1)
    return report
