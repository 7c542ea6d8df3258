"""Database build and search on real data: build time and memory, index vs oracle.

    python benchmarks/bench_build.py --model runs/real.pt --out runs/real-bundle \
        [--queries 1000] [--held-out 40]

1. Builds a bundle from the checkpoint (dog + human from ../shared/data; the human database
   holds dataset-1 clips only, so dataset-2 clips are held apart as queries) and prints each
   database's embed + windows + index time and the process's peak memory; then the dog
   database alone in a fresh process (a dog-only reindex with the bundle's model: BVH
   reading, embedding, windows, index, verify; no torch) with that process's peak memory.
2. On random query frames of held-apart human clips (against the dog database) and of
   held-apart dog clips (against the dog database reindexed without them), compares the
   indexed search with the brute-force oracle in the four modes (start pose yes/no x
   frequency scaling yes/no): agreement, worst cost excess, and single-query time (one
   thread) with the ratio to the oracle. Timing runs in --rounds rounds (each: the oracle
   over every query, then each policy); each side shows its best round's median (and that
   round's p99): the machine is shared, and a burst of other work in one pass moved a median
   by 15-25%.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"


def human_split(folder: Path, tmp: Path) -> tuple[Path, list[Path]]:
    """dataset-1 clips as the database (symlinks), dataset-2 clips as held-apart queries."""
    db = tmp / "human-db"
    db.mkdir()
    for f in sorted(folder.glob("dataset-1_*.bvh")):
        (db / f.name).symlink_to(f)
    return db, sorted(folder.glob("dataset-2_*.bvh"))


def dog_alone(bundle: str, out: Path) -> None:
    """The dog database built by itself in a child process: its wall time and peak RSS.

    The peak is the child's VmHWM, read by the child itself: its ru_maxrss (wait4) starts
    from the RSS of the process it was forked from (Linux keeps the old address space's
    high-water mark at exec), here this one's after the torch export."""
    t0 = time.perf_counter()
    code = ("import sys; from phasematch.database_builder.build import assemble_bundle; "
            "assemble_bundle(sys.argv[1], {'dog': sys.argv[2]}, source_bundle=sys.argv[3], "
            "log=lambda m: None); "
            "print(next(l for l in open('/proc/self/status') if l.startswith('VmHWM:')))")
    out_text = subprocess.run([sys.executable, "-c", code, str(out), str(SHARED / "dog"), bundle],
                              check=True, capture_output=True, text=True).stdout
    wall = time.perf_counter() - t0
    seconds = json.loads((out / "manifest.json").read_text())["databases"]["dog"]["build_seconds"]
    peak = int(out_text.split("VmHWM:")[1].split()[0]) / 1024  # kB
    print(f"  dog database alone (fresh process, dog-only reindex): embed + windows + index "
          f"{seconds:.1f} s, whole command {wall:.1f} s, peak memory (VmHWM) {peak:.0f} MB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument("--held-out", type=int, default=40, help="held-apart human clips to embed")
    parser.add_argument("--dog-held-out", type=int, default=4,
                        help="dog clips left out of a reindexed dog database for dog -> dog queries")
    parser.add_argument("--skip-build", action="store_true", help="reuse --out")
    parser.add_argument("--calibration-queries", type=int, default=100,
                        help="build's: per mode and character (0: the default policy, as "
                        "before calibration)")
    parser.add_argument("--answers", metavar="JSON",
                        help="write every answer (frame, cost) per mode and policy, to compare "
                        "two versions of the search on the same queries")
    parser.add_argument("--rounds", type=int, default=3,
                        help="timing rounds per row, oracle and index interleaved; each side's "
                        "time is its best round's median (another process only ever slows one)")
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error("--rounds must be at least 1")

    import faiss

    from phasematch.database_builder.build import assemble_bundle
    from phasematch.engine import Engine
    from phasematch.matching import oracle_search, query_from_sequence, search
    from phasematch.motion import read_bvh

    tmp_dir = tempfile.TemporaryDirectory()  # symlinked clip folders, removed at exit
    tmp = tmp_dir.name
    human_db, human_queries = human_split(SHARED / "human", Path(tmp))
    if not args.skip_build:
        start = time.perf_counter()
        manifest = assemble_bundle(args.out, {"dog": str(SHARED / "dog"), "human": str(human_db)},
                                   checkpoint=args.model, log=print,
                                   calibration_queries=args.calibration_queries)
        print(f"\nbuild total {time.perf_counter() - start:.1f} s (export, both databases, verify)")
        for name, d in manifest["databases"].items():
            print(f"  {name}: {d['frames']} frames, embed + windows + index {d['build_seconds']:.1f} s")
        print(f"  peak memory (max RSS) of this process, torch export included: "
              f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")

        dog_alone(args.out, Path(tmp) / "dog-alone")

    faiss.omp_set_num_threads(1)
    dog_clips = sorted((SHARED / "dog").glob("*.bvh"))
    held_dog = dog_clips[:: max(1, len(dog_clips) // args.dog_held_out)][: args.dog_held_out]
    engine = Engine(args.out)
    apart_bundle = Path(args.out).with_name(Path(args.out).name + "-dog-apart")
    if held_dog:
        # dog -> dog queries need dog clips the database does not hold: the same model,
        # the dog database rebuilt without them (reindex, no training)
        keep = Path(tmp) / "dog-apart"
        keep.mkdir()
        for f in dog_clips:
            if f not in held_dog:
                (keep / f.name).symlink_to(f)
        t0 = time.perf_counter()
        assemble_bundle(apart_bundle, {"dog": str(keep), "human": str(human_db)},
                        source_bundle=args.out, log=lambda m: None,
                        calibration_queries=args.calibration_queries)
        print(f"\ndog database without {len(held_dog)} held-apart clips (for dog -> dog): "
              f"reindexed in {time.perf_counter() - t0:.1f} s")
    rng = np.random.default_rng(0)
    sources = [("human->dog", engine, "human", [read_bvh(f) for f in human_queries[: args.held_out]])]
    if held_dog:
        sources.append(("dog->dog", Engine(apart_bundle), "dog", [read_bvh(f) for f in held_dog]))
    policies = {"exact": dict(exact=True), "server": dict(oracle_fallback=False)}
    print(f"\ndog database: {len(engine.database('dog').index.database.frequency)} frames; "
          f"{engine.database('dog').index.database.cycle.vectors.shape[1]} floats per window; "
          f"{args.queries} queries per row, one thread")
    print("policies: the database's own (calibrated at build), as exact = proof, else the "
          "oracle (verify); server = no oracle fallback (what /v1/match runs)\n")
    print("| queries | mode | policy | agreement | mismatches | worst excess | index median ms "
          "| p99 ms | oracle median ms | ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    answers: dict = {}  # (mode, policy) -> every answer's [frame, cost], for --answers
    for label, eng, character, motions in sources:
        dog = eng.database("dog")
        fps = eng.character(character).fps
        wc = dog.index.database.window_config
        embeddings = [eng.embed_clip_frames(character, m.global_positions()) for m in motions]
        picks = [(c, int(rng.integers(len(embeddings[c]["phase"]))))
                 for c in rng.integers(len(motions), size=args.queries)]
        poses = dog.index.database.pose[rng.integers(len(dog.index.database.pose), size=args.queries)]
        for scaled in (True, False):
            queries = [query_from_sequence(embeddings[c]["phase"], embeddings[c]["frequency"],
                                           embeddings[c]["amplitude"], fps, f, wc, scaled=scaled)
                       for c, f in picks]
            for posed in (True, False):
                mode = f"{'scaled' if scaled else 'fixed'}, {'pose' if posed else 'no pose'}"
                want, t_oracle = [], []  # the oracle's answers; its median time per round
                got = {policy: [] for policy in policies}  # each policy's answers
                t_index = {policy: [] for policy in policies}  # (median, p99) per round
                for r in range(args.rounds):  # (the answers do not change between rounds)
                    times = []
                    for i, q in enumerate(queries):
                        pose = poses[i] if posed else None
                        t0 = time.perf_counter()
                        found = oracle_search(dog.index.database, q, pose, dog.index.config)
                        times.append(time.perf_counter() - t0)
                        if r == 0:
                            want.append(found)
                    t_oracle.append(np.median(times))
                    for policy, kw in policies.items():
                        times = []
                        for i, q in enumerate(queries):
                            pose = poses[i] if posed else None
                            t0 = time.perf_counter()
                            found = search(dog.index, [q], [pose],
                                           replace(dog.index.policy, **kw))[0]
                            times.append(time.perf_counter() - t0)
                            if r == 0:
                                got[policy].append(found)
                        t_index[policy].append((np.median(times), np.percentile(times, 99)))
                mo = min(t_oracle) * 1e3
                answers[f"{label} {mode}"] = {p: [None if m is None else [m.frame, m.cost]
                                                  for m in got[p]] for p in policies}
                for policy in policies:
                    same, worst = 0, 0.0
                    for g, w in zip(got[policy], want):
                        if g is None or w is None:
                            same += g is None and w is None
                            continue
                        same += g.frame == w.frame
                        worst = max(worst, (g.cost - w.cost) / max(abs(w.cost), 1e-12))
                    mi, p99 = (t * 1e3 for t in min(t_index[policy]))
                    print(f"| {label} | {mode} | {policy} | {same / len(queries):.1%} | "
                          f"{len(queries) - same} | {worst:.2%} | {mi:.3f} | {p99:.2f} | {mo:.1f} | "
                          f"{mo / mi:.0f}x |")


    if args.answers:
        Path(args.answers).write_text(json.dumps(answers))
        print(f"\nanswers written to {args.answers}")


if __name__ == "__main__":
    main()
