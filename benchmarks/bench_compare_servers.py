"""Two checkouts' servers on one bundle, measured interleaved: is a change as fast as before?

    python benchmarks/bench_compare_servers.py BEFORE_CHECKOUT AFTER_CHECKOUT BUNDLE \
        [--after-bundle BUNDLE] [--rounds 5] [--duration 5] [--bvh FILE --character NAME]

Starts `phasematch serve` from each checkout's src/ (one worker, one search thread) on
127.0.0.1, both up at once, then in every round measures each in turn (the order
alternating between rounds): the binary /v1/match throughput with 16 connections and the
p50 latency with one connection, through bench_server's load generator.  Prints each
round and, per measure, the median over rounds of after / before.  Both servers read the
bundle as they find it, so a bundle both versions load compares the code alone; with
--after-bundle (one checkout given twice) the after server loads another bundle: what a cost
change (a reindex with other weights) costs a request through HTTP.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server import free_port, run_httpx, run_wrk, source_windows


def start(checkout: Path, bundle: str, log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PHASEMATCH_")}
    env.update(PHASEMATCH_THREADS="1", PYTHONPATH=str(checkout / "src"))
    proc = subprocess.Popen([sys.executable, "-m", "phasematch.cli", "serve", bundle, "--port",
                             str(port), "--log-level", "warning"], env=env,
                            stdout=log.open("wb"), stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"{checkout}: server exited: {log.read_text()}")
        try:
            if httpx.get(base + "/readyz", timeout=1).status_code == 200:
                return proc, base
        except httpx.HTTPError:
            pass
        time.sleep(0.05)
    proc.kill()
    raise SystemExit(f"{checkout}: server not ready after 120 s")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("before", type=Path)
    p.add_argument("after", type=Path)
    p.add_argument("bundle")
    p.add_argument("--after-bundle", default=None, help="the after server's bundle (default: BUNDLE)")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--duration", type=float, default=5.0, help="seconds per measurement")
    p.add_argument("--bvh", default=None, help="source clip (default: a synthetic biped)")
    p.add_argument("--character", default=None, help="source character of --bvh")
    p.add_argument("--database", default=None, help="target database (default: another one)")
    p.add_argument("--window-seconds", type=float, default=1.0)
    p.add_argument("--windows", type=int, default=32)
    args = p.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from phasematch.wire import MEDIA_TYPE, encode_match

    load = run_wrk if shutil.which("wrk") else run_httpx
    tmp = Path(tempfile.mkdtemp(prefix="bench-compare-"))
    character, windows, fps = source_windows(args, tmp)
    servers = {}
    try:
        for name in ("before", "after"):
            bundle = args.after_bundle if name == "after" and args.after_bundle else args.bundle
            servers[name] = start(getattr(args, name).resolve(), bundle, tmp / f"{name}.log")
        info = httpx.get(servers["after"][1] + "/v1/databases").json()
        database = args.database or next((d for d in info["databases"] if d != character),
                                         next(iter(info["databases"])))
        header = {"character": character, "database": database, "fps": fps}
        bodies = []
        for i, window in enumerate(windows):
            bodies.append(tmp / f"match-{i}.bin")
            bodies[-1].write_bytes(encode_match(header, window.astype(np.float32)))
        firsts = []  # warm-up, and what each answers: the clip and frame of its best
        for _, base in servers.values():
            answers = [httpx.post(base + "/v1/match", content=b.read_bytes(),
                                  headers={"content-type": MEDIA_TYPE}).json() for b in bodies]
            firsts.append([(a["results"][0]["clip"], a["results"][0]["frame"]) for a in answers])
        same = sum(a == b for a, b in zip(*firsts))
        print(f"bundle {httpx.get(servers['before'][1] + '/v1/databases').json()['bundle'][:12]} -> "
              f"{info['bundle'][:12]}; {character} -> {database}; {len(bodies)} binary "
              f"windows in turn; {args.duration:g} s per measurement; load generator "
              f"{load.__name__}; the two servers answer {same}/{len(bodies)} windows alike")
        ratios: dict[str, list[float]] = {"16 connections req/s": [], "1 connection p50 ms": []}
        print(f"{'round':>5} {'server':>7} {'16-conn req/s':>14} {'1-conn p50 ms':>14}")
        for r in range(args.rounds):
            order = ("before", "after") if r % 2 == 0 else ("after", "before")
            got = {}
            for name in order:
                url = servers[name][1] + "/v1/match"
                wide = load(url, "POST", MEDIA_TYPE, bodies, 16, args.duration, tmp)
                one = load(url, "POST", MEDIA_TYPE, bodies, 1, args.duration, tmp)
                got[name] = (wide["rps"], one["p50_ms"])
                print(f"{r:>5} {name:>7} {wide['rps']:>14.0f} {one['p50_ms']:>14.3f}")
            ratios["16 connections req/s"].append(got["after"][0] / got["before"][0])
            ratios["1 connection p50 ms"].append(got["after"][1] / got["before"][1])
        for measure, values in ratios.items():
            print(f"after / before, {measure}: median {np.median(values):.3f} "
                  f"(rounds: {', '.join(f'{v:.3f}' for v in values)})")
    finally:
        for proc, _ in servers.values():
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
