"""Search time of the bounded start-pose term (issue 24): human-like posed queries against
the dog database through the server's policy, on bundles of one model without and with
--max-pose-cost (the bound adds the pose-free search wherever it could win).

    python benchmarks/bench_pose_bound.py [BUNDLE ...]   # default runs/q/s90-pnone runs/q/s90-p2
"""

from __future__ import annotations

import sys
import time
from dataclasses import replace

from phasematch.engine import Engine
from phasematch.matching import search
from phasematch.matching.synthetic import synthetic_queries


def main() -> None:
    for bundle in sys.argv[1:] or ("runs/q/s90-pnone", "runs/q/s90-p2"):
        db = Engine(bundle).databases["dog"]
        data = db.index.database
        # queries: a database frame's amplitude and frequency (x 0.8-1.25), a random phase,
        # the start pose of another random frame (synthetic_queries)
        queries, poses = synthetic_queries(db.embedding["amplitude"], db.embedding["frequency"],
                                           data.pose, 400, fps=30.0, seed=1,
                                           speed=db.body_speed, config=data.window_config)
        best = float("inf")
        for _ in range(2):
            start = time.perf_counter()
            for q, pose in zip(queries, poses):
                search(db.index, [q], [pose], replace(db.index.policy, oracle_fallback=False))
            best = min(best, (time.perf_counter() - start) / len(queries) * 1e3)
        print(f"{bundle} (max_pose_cost {db.index.config.max_pose_cost}): {best:.3f} ms per "
              "posed query, best of 2 passes")


if __name__ == "__main__":
    main()
