"""A good reload's pause: request latency outside and during hot reloads under a binary load.

    python benchmarks/bench_reload.py BUNDLE --clips DIR --character C --database D \
        [--second BUNDLE2] [--reloads 3] [--connections 8] [--src DIR,DIR2] [--rounds 1]

Starts `phasematch serve BUNDLE` (one worker, admin token set) on a free loopback port,
warms it up, then keeps --connections clients posting binary match requests back to back
(windows of the clips in DIR, as benchmarks/soak.py cuts them) while it sends --reloads
`POST /v1/admin/reload`, --gap seconds apart: the same bundle re-read, or BUNDLE and
--second in turn. Prints the errors, p50/p99/max request latency outside the reloads and
during each reload's window (from the reload request's sending to --tail seconds after its
answer: the first requests on a new bundle belong to it), and each reload's own duration
(the admin request, as the client sees it).

--src runs the server from each of these source trees in turn (PYTHONPATH), a fresh
server each, --rounds times: before/after comparisons interleaved in one run, e.g. with
`git archive main src | tar -x -C /tmp/before` and `--src /tmp/before/src,src`.
Loopback only; every load is bounded in time.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from soak import Recorder, bodies, closed_loop, serve

ADMIN = "bench-reload-admin-0123456789abcdef"


def stats(seconds: list[float]) -> str:
    if not seconds:
        return "no requests"
    p50, p99 = np.percentile(seconds, [50, 99]) * 1e3
    return (f"{len(seconds):>5} requests, p50 {p50:6.1f} ms, p99 {p99:6.1f} ms, "
            f"max {max(seconds) * 1e3:6.1f} ms")


def reloads(url: str, targets: list[str | None], delay: float, gap: float, start: float,
            out: list) -> None:
    """One reload per target (None: the served bundle re-read), the first `delay` after
    `start`, then every `gap`: (sent, answered, status, seconds) each, times after `start`."""
    with httpx.Client(base_url=url, timeout=120,
                      headers={"Authorization": f"Bearer {ADMIN}"}) as admin:
        for i, target in enumerate(targets):
            time.sleep(max(0.0, start + delay + i * gap - time.monotonic()))
            t0 = time.monotonic()
            try:
                status = admin.post("/v1/admin/reload",
                                    json={"bundle": target} if target else None).status_code
            except httpx.HTTPError:
                status = -1
            t1 = time.monotonic()
            out.append((t0 - start, t1 - start, status, t1 - t0))


def one_run(args, src: str | None) -> dict:
    env = {"PHASEMATCH_ADMIN_TOKEN": ADMIN}
    if src:
        env["PYTHONPATH"] = str(Path(src).resolve())
    targets = [None] * args.reloads
    if args.second:  # BUNDLE2, BUNDLE, BUNDLE2...: every reload switches bundles
        targets = [str(Path(args.second if i % 2 == 0 else args.bundle).resolve())
                   for i in range(args.reloads)]
    with serve(args.bundle, env) as (_, url):
        load = bodies(Path(args.clips), args.character, args.database, url)
        closed_loop(url, load, args.connections, args.warmup)  # first calls, caches
        rec, done = Recorder(), []
        seconds = args.delay + args.reloads * args.gap
        start = time.monotonic()
        admin = threading.Thread(target=reloads,
                                 args=(url, targets, args.delay, args.gap, start, done))
        admin.start()
        closed_loop(url, load, args.connections, seconds, rec, start)
        admin.join()
    windows = [(sent, answered + args.tail) for sent, answered, _, _ in done]
    during: list[list[float]] = [[] for _ in windows]
    outside = []
    for finished, took, _ in rec.records:
        began = finished - took
        hit = [i for i, (a, b) in enumerate(windows) if began < b and finished > a]
        for i in hit:
            during[i].append(took)
        if not hit:
            outside.append(took)
    errors = [status for _, _, status in rec.records if status != 200]
    return {"records": len(rec.records), "errors": errors, "outside": outside,
            "during": during, "reloads": done}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    p.add_argument("--clips", required=True, help="BVH clips of the source character")
    p.add_argument("--character", required=True)
    p.add_argument("--database", required=True)
    p.add_argument("--second", default=None, help="a second bundle: reload to it and back")
    p.add_argument("--reloads", type=int, default=3)
    p.add_argument("--connections", type=int, default=8)
    p.add_argument("--warmup", type=float, default=3.0, help="seconds of load before measuring")
    p.add_argument("--delay", type=float, default=3.0, help="seconds of load before the first reload")
    p.add_argument("--gap", type=float, default=3.0, help="seconds from one reload to the next")
    p.add_argument("--tail", type=float, default=0.5,
                   help="seconds after a reload's answer still counted as its window")
    p.add_argument("--src", default="", help="comma-separated source trees to run the server from")
    p.add_argument("--rounds", type=int, default=1)
    args = p.parse_args()

    srcs = [s for s in args.src.split(",") if s] or [None]
    failed = 0
    print(f"{args.connections} connections, binary, {args.reloads} reloads "
          f"{'to ' + args.second + ' and back' if args.second else 'of the same bundle'}, "
          f"{args.gap:g} s apart; window = sent .. answered + {args.tail:g} s")
    for round_ in range(args.rounds):
        for src in srcs:
            r = one_run(args, src)
            failed += len(r["errors"]) + sum(status != 200 for _, _, status, _ in r["reloads"])
            errors = r["errors"]
            print(f"[round {round_ + 1}, server from {src or 'this environment'}] "
                  f"{r['records']} requests, {len(errors)} errors"
                  f"{' (statuses ' + str(sorted(set(errors))) + ')' if errors else ''}")
            print(f"  outside reloads   {stats(r['outside'])}")
            for i, ((_, _, status, took), seconds) in enumerate(zip(r["reloads"], r["during"])):
                print(f"  reload {i + 1} {took * 1e3:5.0f} ms ({status}): {stats(seconds)}")
            sys.stdout.flush()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
