"""Engine.match latency of two bundles on the same posted windows, interleaved.

    python benchmarks/bench_match_compare.py BASELINE CANDIDATE --queries DIR
        [--source human] [--target dog] [--windows 300]

What a cost change (a reindex with other weights) costs a request: posted 1 s windows of
the source character's clips in DIR (every 15th frame), each matched by both bundles in
turn, the order alternating, after a warm-up of 20.  Prints the median and 95th
percentile per bundle and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from phasematch.engine import Engine
from phasematch.evaluation.queries import load_query, select_files


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("baseline")
    p.add_argument("candidate")
    p.add_argument("--queries", required=True, help="a folder of the source character's BVH clips")
    p.add_argument("--source", default="human")
    p.add_argument("--target", default="dog")
    p.add_argument("--windows", type=int, default=300)
    args = p.parse_args()
    engines = [Engine(args.baseline), Engine(args.candidate)]
    window = engines[0].character(args.source).window
    posted = []
    for f in select_files(Path(args.queries), 10_000)[::4]:
        q = load_query(engines[0], f, None)
        posted += [(q.positions[end - window:end + 1], q.fps)
                   for end in range(window + 8, q.n_frames, 15)]
    posted = posted[:args.windows]
    for w, fps in posted[:20]:
        for e in engines:
            e.match(args.source, args.target, w, fps)
    times: list[list[float]] = [[], []]
    for i, (w, fps) in enumerate(posted):
        for j in ((0, 1) if i % 2 else (1, 0)):
            t = time.perf_counter()
            engines[j].match(args.source, args.target, w, fps)
            times[j].append(time.perf_counter() - t)
    for name, t in zip((args.baseline, args.candidate), times):
        ms = np.array(t) * 1e3
        print(f"{name}: {len(ms)} windows, median {np.median(ms):.2f} ms, p95 "
              f"{np.percentile(ms, 95):.2f} ms")
    print(f"candidate / baseline, medians: {np.median(times[1]) / np.median(times[0]):.3f}")


if __name__ == "__main__":
    main()
