"""Can the target's data play each source walk and run at the speed goal and in cadence?

    python benchmarks/gait_feasibility.py BUNDLE --queries DIR [--target dog] [--seconds 2] [--ratio R]

The goals ask two things of a played walk (run) at once: frames of the target moving at
60 (150) cm/s or more, and a strike rate within 10% of the source's.  Played at the
source's cadence, a target window's frames are time-scaled by source stride / target
stride, and the matcher allows at most max_frequency_ratio (the bundle's) either way.  So
a target window can serve a source clip only where its natural speed meets the goal and
its stride rate is within that ratio of the source's.  This counts those windows per
source clip and names the clips they come from (the top clip goal asks for at least
seven), from the motion alone: no model output is read.

Windows: frequency_stride.windows_of (2 s, 1 s hop; stride rate strike to strike of the
counting foot).  Stride length = mean root speed / stride rate.  Source clips: the query
folder's walks and runs (file name labels), stride rate of the whole clip.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from frequency_stride import BANDS, windows_of

from phasematch.engine import Engine
from phasematch.evaluation.goals import GOALS
from phasematch.evaluation.queries import load_query, select_files

SPEED_GOALS = {g.name.split()[0][:-1]: g.target for g in GOALS if g.name.endswith("played at, cm/s")}


def target_windows(engine: Engine, name: str, seconds: float) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(speeds cm/s, stride rates Hz, clip names) of the windows with a stride."""
    rows = [r for r in windows_of(engine, name, seconds) if r["stride"]]
    return (np.array([r["speed"] for r in rows]), np.array([r["stride"] for r in rows]),
            [r["clip"] for r in rows])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("bundle")
    p.add_argument("--queries", required=True, type=Path, help="a folder of source BVH clips")
    p.add_argument("--target", default="dog", help="the database to play (default dog)")
    p.add_argument("--seconds", type=float, default=2.0, help="window length (default 2)")
    p.add_argument("--ratio", type=float, default=None,
                   help="the frequency ratio cap to count with (default: the bundle's)")
    args = p.parse_args(argv)
    engine = Engine(args.bundle)
    ratio = args.ratio or float(engine.match_config.max_frequency_ratio)
    speed, stride, clips = target_windows(engine, args.target, args.seconds)
    length = speed / stride
    print(f"{args.target}: {len(speed)} windows of {args.seconds:g} s with a stride\n")
    print("| band cm/s | windows | stride rate Hz, median | stride length cm, p10 / median / p90 |")
    print("|---|---|---|---|")
    for label, lo, hi in BANDS[1:]:
        s = (speed >= lo) & (speed < hi)
        if s.any():
            p10, p50, p90 = np.percentile(length[s], [10, 50, 90])
            print(f"| {label} | {s.sum()} | {np.median(stride[s]):.2f} | {p10:.0f} / {p50:.0f} / {p90:.0f} |")
    print(f"\nfrequency ratio cap: {ratio:g}\n")
    print("| source gait | clips | source stride Hz, median | speed goal cm/s | target windows "
          "that can play it, median per clip (fewest) | from clips (mirrors apart) | "
          "speed of the windows in ratio, median cm/s |")
    print("|---|---|---|---|---|---|---|")
    for gait, goal in SPEED_GOALS.items():
        counts, rates, in_ratio_speed, usable = [], [], [], set()
        for path in select_files(args.queries, None):
            q = load_query(engine, path, None)
            if q.content != gait or not q.steps or not q.steps["rate"]:
                continue
            rate = q.steps["rate"]
            ok = (stride / rate <= ratio) & (rate / stride <= ratio)
            playable = ok & (speed >= goal)
            counts.append(int(playable.sum()))
            rates.append(rate)
            in_ratio_speed.append(float(np.median(speed[ok])) if ok.any() else 0.0)
            usable.update(c for c, y in zip(clips, playable) if y)
        if not counts:
            print(f"| {gait} | 0 | | {goal:g} | | | |")
            continue
        print(f"| {gait} | {len(counts)} | {np.median(rates):.2f} | {goal:g} | "
              f"{np.median(counts):.0f} ({min(counts)}) | {len(usable)} | {np.median(in_ratio_speed):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
