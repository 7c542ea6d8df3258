"""Matching benchmark: window + index build, memory, single-query latency, oracle agreement.

    python benchmarks/bench_matching.py                       # synthetic dog-sized database
    python benchmarks/bench_matching.py --real-npz db.npz     # real per-frame arrays
    python benchmarks/bench_matching.py --filter              # a tag filter's cost

The synthetic database has the dog's size: 86,634 frames, mirrored (173,268),
L = 10, D = 63, 60 fps.  A real .npz holds phase, frequency, amplitude, code,
pose, clip_starts, clip_lengths, fps (used as is: mirror it beforehand).
Queries imitate the server's: one embedding (a random frame's quantised
amplitude, a uniform phase, that frame's frequency times 0.8..1.25) at the
query's fps, and in the pose modes a start pose J of another random frame.
Everything runs on one thread (faiss and BLAS).  Timed: search() as the
server calls it (exact=False; --exact for the proven path) and oracle_search.
"fallback" counts searches the index handed to the oracle (far queries).  The policy is
calibrated first, as build calibrates a bundle's (--calibration-queries per source, the
database's own frames and the query source's, on other queries than the timed ones;
with --filter half of them filtered); 0 keeps the default policy.

--filter tags half the frames "walk" (runs of --tag-seconds, every other run, as an
annotation marks stretches of clips) and times, per query and interleaved (alternating
which goes first), search() without a filter and with TagFilter(required={"walk"}) on the
same index, on the server's path (no oracle fallback); it prints both medians, their
ratio, each search's agreement with its oracle (unfiltered, filtered), and the first
filtered search's time (it builds the filter's id subsets).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path

import faiss
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))

from phasematch.matching import (
    FrameControls,
    QuerySource,
    TagFilter,
    WindowConfig,
    build_database,
    build_index,
    calibrate,
    manifold_point,
    oracle_search,
    sample_queries,
    search,
)
from phasematch.matching.synthetic import synthetic_database, synthetic_queries


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def arrays_load(args) -> dict:
    if args.real_npz:
        z = np.load(args.real_npz, allow_pickle=False)
        data = {key: z[key] for key in ("phase", "frequency", "amplitude", "pose", "clip_starts",
                                        "clip_lengths")}
        data["fps"] = float(z["fps"])
        data["manifold"] = manifold_point(data["phase"], data["amplitude"])
        data["source"] = f"real arrays from {args.real_npz}"
        return data
    s = synthetic_database(args.frames, seed=args.seed, pose=args.pose)
    return {"phase": s.phase, "frequency": s.frequency, "amplitude": s.amplitude,
            "pose": s.pose, "clip_starts": s.clip_starts, "clip_lengths": s.clip_lengths,
            "fps": s.fps, "manifold": s.manifold,
            "source": f"synthetic, {args.frames} frames mirrored, pose model {args.pose!r}"}


def percentiles(ms: list[float]) -> tuple[float, float]:
    a = np.asarray(ms)
    return float(np.median(a)), float(np.percentile(a, 99))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--real-npz", type=Path)
    ap.add_argument("--frames", type=int, default=86_634, help="synthetic frames before mirroring")
    ap.add_argument("--pose", default="phase", choices=["phase", "random"],
                    help="synthetic pose model (random: white-noise J, the worst case)")
    ap.add_argument("--query-npz", type=Path,
                    help="query embeddings of another character (amplitude, frequency, fps), "
                         "e.g. the human's for a dog database; default: the database's own")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--query-fps", type=float, default=30.0)
    ap.add_argument("--exact", action="store_true",
                    help="time the exact policy (verify's) instead of the server's")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--calibration-queries", type=int, default=100, metavar="N",
                    help="calibrate the policy on N queries per source first (0: the defaults)")
    ap.add_argument("--filter", action="store_true",
                    help="time a tag filter keeping half the frames against no filter")
    ap.add_argument("--tag-seconds", type=float, default=2.0,
                    help="--filter: length of the tagged and untagged runs (0: every frame "
                         "tagged at random)")
    args = ap.parse_args()
    faiss.omp_set_num_threads(1)

    data = arrays_load(args)
    frames = data["phase"].size
    print(f"database: {data['source']}: {frames} frames, {data['clip_starts'].size} clips, "
          f"L={data['manifold'].shape[1]}, D={data['pose'].shape[1]}, fps={data['fps']:g}")
    config = WindowConfig()
    controls = tag_controls(frames, data["fps"], args) if args.filter else None
    t0 = time.perf_counter()
    db = build_database(data["manifold"], data["frequency"], data["pose"], data["clip_starts"],
                        data["clip_lengths"], data["fps"], config, controls=controls)
    t1 = time.perf_counter()
    index = build_index(db)
    t2 = time.perf_counter()
    for name in ("cycle", "fixed", "pose"):
        db.norms(name)  # the oracle's cached row norms, built once, outside its timings
    print(f"windows: N={config.samples} per cycle, {config.fixed_samples} per "
          f"{config.fixed_seconds:g} s fixed window; valid {db.cycle.valid.mean():.1%} cycle, "
          f"{db.fixed.valid.mean():.1%} fixed")
    print(f"build: windows {t1 - t0:.1f} s, index {t2 - t1:.1f} s; peak RSS {peak_mib():.0f} MiB")
    for name, mi in index.modes.items():
        print(f"  {name:10s}: {mi.frame.size} windows, {mi.ivf.nlist} lists, "
              f"{mi.centroids.shape[1]} dims of {mi.mean.size}")

    source = (data["amplitude"], data["frequency"])
    query_fps = args.query_fps
    if args.query_npz:
        z = np.load(args.query_npz, allow_pickle=False)
        source, query_fps = (z["amplitude"], z["frequency"]), float(z["fps"])
        print(f"queries: embeddings of {args.query_npz} at {query_fps:g} fps")
    if args.calibration_queries > 0:
        t = time.perf_counter()
        calibrate_policy(index, data, source, query_fps, args)
        print(f"calibration: {time.perf_counter() - t:.1f} s; " + ", ".join(
            f"{m} {r['agreement']:.1%} (+{r['worst_excess']:.2%} worst, {r['steps']} steps)"
            for m, r in index.calibration["modes"].items()))
    policy = replace(index.policy, exact=args.exact)
    if args.filter:
        filtered_times(index, db, source, data["pose"], query_fps, config, policy, args)
        print(f"\npeak RSS {peak_mib():.0f} MiB")
        return
    print(f"\n{args.queries} queries per mode, one thread; times in ms "
          f"(search, exact={args.exact})")
    print(f"{'mode':12s} {'index med':>9s} {'p99':>7s} {'oracle med':>10s} {'p99':>7s} "
          f"{'ratio':>6s} {'agree':>7s} {'mismatch':>8s} {'worst excess':>12s} {'fallback':>8s}")
    for scaled in (True, False):
        queries, poses = synthetic_queries(*source, data["pose"], args.queries, fps=query_fps,
                                           config=config, scaled=scaled, seed=args.seed + 1)
        for posed in (True, False):
            starts = [p if posed else None for p in poses]
            got, t_index, fallbacks = [], [], 0
            for q, p in zip(queries, starts):
                trace: dict = {}
                t = time.perf_counter()
                got.append(search(index, [q], [p], policy, traces=[trace])[0])
                t_index.append((time.perf_counter() - t) * 1e3)
                fallbacks += trace["fallback"]
            want, t_oracle = [], []
            for q, p in zip(queries, starts):
                t = time.perf_counter()
                want.append(oracle_search(db, q, p))
                t_oracle.append((time.perf_counter() - t) * 1e3)
            same = sum(a.frame == b.frame for a, b in zip(got, want))
            excess = [(a.cost - b.cost) / b.cost for a, b in zip(got, want) if a.frame != b.frame]
            mi_med, mi_p99 = percentiles(t_index)
            mo_med, mo_p99 = percentiles(t_oracle)
            name = ("scaled" if scaled else "fixed") + ("+pose" if posed else "")
            print(f"{name:12s} {mi_med:9.3f} {mi_p99:7.3f} {mo_med:10.2f} {mo_p99:7.2f} "
                  f"{mo_med / mi_med:5.0f}x {same / len(queries):7.1%} {len(excess):8d} "
                  f"{max(excess, default=0.0):12.2%} {fallbacks:8d}")
    print(f"\npeak RSS {peak_mib():.0f} MiB")


def calibrate_policy(index, data, source, query_fps, args) -> None:
    """index.policy calibrated as build does: queries from the database's frames and the
    query source's (phase uniform, no speed term), seeded apart from the timed queries."""
    rng = np.random.default_rng(args.seed + 7)
    amplitude, frequency = source
    sources = {"database": QuerySource(data["phase"], data["frequency"], data["amplitude"],
                                       np.zeros(data["phase"].size), data["fps"]),
               "queries": QuerySource(rng.random(frequency.size), frequency, amplitude,
                                      np.zeros(frequency.size), query_fps)}
    samples = sample_queries(index, sources, args.calibration_queries, seed=args.seed + 7)
    index.policy, index.calibration = calibrate(index, samples)


def tag_controls(frames: int, fps: float, args) -> FrameControls:
    """Half the frames tagged "walk": every other run of --tag-seconds (0: at random)."""
    if args.tag_seconds > 0:
        run = max(1, round(args.tag_seconds * fps))
        walk = (np.arange(frames) // run) % 2 == 0
    else:
        walk = np.random.default_rng(args.seed).random(frames) < 0.5
    return FrameControls(("walk",), walk.astype(np.uint64), np.zeros(frames),
                         np.zeros(frames, bool), np.zeros(frames, bool))


def filtered_times(index, db, source, pose, query_fps, config, policy, args) -> None:
    walk = TagFilter(required={"walk"})
    policy = replace(policy, oracle_fallback=False)  # the server's path
    print(f"\n{args.queries} queries per mode, one thread; times in ms (search, exact="
          f"{args.exact}); half the frames tagged walk "
          f"({f'runs of {args.tag_seconds:g} s' if args.tag_seconds > 0 else 'at random'})")
    print(f"{'mode':12s} {'plain med':>9s} {'p99':>7s} {'walk med':>9s} {'p99':>7s} "
          f"{'ratio':>6s} {'agree':>7s} {'worst':>7s} {'walk agree':>10s} {'worst':>7s} "
          f"{'first walk':>10s}")
    for scaled in (True, False):
        queries, poses = synthetic_queries(*source, pose, args.queries, fps=query_fps,
                                           config=config, scaled=scaled, seed=args.seed + 1)
        for posed in (True, False):
            starts = [p if posed else None for p in poses]
            t = time.perf_counter()
            search(index, queries[:1], starts[:1], policy, filters=[walk])  # builds the subset
            first = (time.perf_counter() - t) * 1e3
            plain, walked, got, got_plain = [], [], [], []
            for n, (q, p) in enumerate(zip(queries, starts)):
                for use in ((None, walk) if n % 2 else (walk, None)):
                    t = time.perf_counter()
                    m = search(index, [q], [p], policy, filters=[use])[0]
                    (walked if use else plain).append((time.perf_counter() - t) * 1e3)
                    (got if use else got_plain).append(m)
            agree = [_agreement(found, [oracle_search(db, q, p, index.config, tag_filter=f)
                                        for q, p in zip(queries, starts)])
                     for found, f in ((got_plain, None), (got, walk))]
            assert all(db.controls.tags[m.frame] & 1 for m in got)
            p_med, p_p99 = percentiles(plain)
            w_med, w_p99 = percentiles(walked)
            name = ("scaled" if scaled else "fixed") + ("+pose" if posed else "")
            print(f"{name:12s} {p_med:9.3f} {p_p99:7.3f} {w_med:9.3f} {w_p99:7.3f} "
                  f"{w_med / p_med:5.2f}x {agree[0][0]:7.1%} {agree[0][1]:7.2%} "
                  f"{agree[1][0]:10.1%} {agree[1][1]:7.2%} {first:10.2f}")


def _agreement(found, optima) -> tuple[float, float]:
    """The share of answers at the optimum's cost (its frame or a tie) and the worst
    relative excess."""
    excess = [(a.cost - b.cost) / b.cost for a, b in zip(found, optima)]
    return float(np.mean([e <= 1e-9 for e in excess])), max(max(excess), 0.0)


if __name__ == "__main__":
    main()
