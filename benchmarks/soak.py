"""Soak: a long, paced binary load at a share of the measured capacity; errors, memory, p99.

    python benchmarks/soak.py BUNDLE --clips DIR --character biped --database quad \
        [--minutes 10] [--load 0.8] [--calibrate 20] [--connections 8]

Starts `phasematch serve BUNDLE` (one worker) on a free loopback port, measures its binary
capacity (closed loop, --connections clients, --calibrate seconds), then sends --load x that
rate, paced, for --minutes, with one window after another cut from the BVH clips in DIR
(the source character's). Prints every minute and at the end: requests, errors, the
server's resident memory after the first minute and at the end (growth in %), p99 latency
in the first and the last minute (ratio), and whether the issue's bounds hold (0 errors,
growth under 5%, last p99 within 1.5x of the first). Loopback only; stops by itself.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def bodies(clips: Path, character: str, database: str, url: str) -> list[bytes]:
    """Binary match bodies: every window (the character's window + 2 frames) of the clips."""
    from phasematch.motion import read_bvh
    from phasematch.wire import encode_match

    info = httpx.get(url + "/v1/databases", timeout=30).json()["characters"][character]
    frames, fps = info["window"] + 2, info["fps"]
    out = []
    for path in sorted(Path(clips).glob("*.bvh"))[:4]:
        positions = read_bvh(path).global_positions().astype(np.float32)
        for end in range(frames, len(positions), 3):
            out.append(encode_match({"character": character, "database": database, "fps": fps},
                                    positions[end - frames:end]))
    if not out:
        raise SystemExit(f"no window of {frames} frames in {clips}")
    return out


@contextmanager
def serve(bundle: str | Path, env: dict | None = None):
    """`phasematch serve BUNDLE` (one worker) on a free loopback port, ready: yields
    (process, url), and terminates it. `env`: PHASEMATCH_* settings (or PYTHONPATH) over
    the test secret and one search thread."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    full = {k: v for k, v in os.environ.items() if not k.startswith("PHASEMATCH_")}
    full.update(PHASEMATCH_SECRET="soak-secret-0123456789abcdef", PHASEMATCH_THREADS="1")
    full.update(env or {})
    fd, log_path = tempfile.mkstemp(prefix="soak-server-", suffix=".log")
    with os.fdopen(fd, "wb") as log:  # the server keeps its own copy of the descriptor
        server = subprocess.Popen([sys.executable, "-m", "phasematch", "serve", str(bundle),
                                   "--host", "127.0.0.1", "--port", str(port),
                                   "--log-level", "warning"],
                                  stdout=log, stderr=subprocess.STDOUT, env=full)
    try:
        deadline = time.monotonic() + 120
        while True:
            if server.poll() is not None:
                raise SystemExit(f"the server exited; see {log_path}")
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit("the server is not ready after 120 s")
            time.sleep(0.2)
        yield server, url
    finally:
        server.terminate()
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()


class Recorder:
    def __init__(self):
        self.lock = threading.Lock()
        self.records: list[tuple[float, float, int]] = []  # (finished at, seconds, status)

    def add(self, t: float, seconds: float, status: int) -> None:
        with self.lock:
            self.records.append((t, seconds, status))


def post(client: httpx.Client, body: bytes) -> int:
    try:
        return client.post("/v1/match", content=body,
                           headers={"content-type": "application/octet-stream"}).status_code
    except httpx.HTTPError:
        return -1


def closed_loop(url: str, load: list[bytes], connections: int, seconds: float,
                rec: Recorder | None = None, start: float | None = None) -> float:
    """Requests per second answered with `connections` clients sending back to back; with
    `rec`, each request's (finished at, seconds, status), times after `start` (default now)."""
    done = [0] * connections
    start = time.monotonic() if start is None else start
    stop = time.monotonic() + seconds

    def run(i: int) -> None:
        with httpx.Client(base_url=url, timeout=30) as c:
            n = i
            while time.monotonic() < stop:
                t0 = time.monotonic()
                status = post(c, load[n % len(load)])
                if rec is not None:
                    t1 = time.monotonic()
                    rec.add(t1 - start, t1 - t0, status)
                done[i] += status == 200
                n += connections

    threads = [threading.Thread(target=run, args=(i,)) for i in range(connections)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(done) / seconds


def paced(url: str, load: list[bytes], connections: int, rate: float, seconds: float,
          rec: Recorder) -> None:
    """`rate` requests per second spread over `connections` clients, each on its own
    schedule (a request late by its predecessor is sent at once, not skipped)."""
    start = time.monotonic()
    interval = connections / rate

    def run(i: int) -> None:
        with httpx.Client(base_url=url, timeout=30) as c:
            k = 0
            while True:
                due = start + i * interval / connections + k * interval
                if due - start >= seconds:
                    return
                wait = due - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                t0 = time.monotonic()
                status = post(c, load[(k * connections + i) % len(load)])
                t1 = time.monotonic()
                rec.add(t1 - start, t1 - t0, status)
                k += 1

    threads = [threading.Thread(target=run, args=(i,), daemon=True) for i in range(connections)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=seconds + 120)


def p99_ms(values: list[float]) -> float:
    return float(np.percentile(values, 99) * 1e3) if values else float("nan")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("bundle")
    p.add_argument("--clips", required=True, help="BVH clips of the source character")
    p.add_argument("--character", required=True)
    p.add_argument("--database", required=True)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--load", type=float, default=0.8, help="share of the measured capacity")
    p.add_argument("--calibrate", type=float, default=20.0, help="seconds of capacity measurement")
    p.add_argument("--connections", type=int, default=8)
    args = p.parse_args()
    if args.minutes < 2:
        raise SystemExit("--minutes must be at least 2 (the first and the last minute are compared)")

    with serve(args.bundle) as (server, url):
        load = bodies(Path(args.clips), args.character, args.database, url)
        capacity = closed_loop(url, load, args.connections, args.calibrate)
        rate = args.load * capacity
        print(f"capacity {capacity:.0f} req/s ({args.connections} connections, binary); "
              f"soak at {rate:.0f} req/s ({args.load:.0%}) for {args.minutes:g} min", flush=True)
        rec, rss = Recorder(), []
        seconds = args.minutes * 60
        soak = threading.Thread(target=paced, args=(url, load, args.connections, rate, seconds, rec))
        t0 = time.monotonic()
        soak.start()
        minute = 1
        while soak.is_alive():
            soak.join(timeout=5)
            now = time.monotonic() - t0
            rss.append((now, rss_mb(server.pid)))
            if now >= minute * 60:
                with rec.lock:
                    last = [s for t, s, _ in rec.records if minute * 60 - 60 <= t < minute * 60]
                    errors = sum(1 for _, _, st in rec.records if st != 200)
                print(f"minute {minute}: {len(last)} requests, p99 {p99_ms(last):.1f} ms, "
                      f"errors so far {errors}, RSS {rss[-1][1]:.1f} MB", flush=True)
                minute += 1
        records = rec.records
        errors = [st for _, _, st in records if st != 200]
        first = [s for t, s, _ in records if t < 60]
        last = [s for t, s, _ in records if t >= seconds - 60]
        rss_first = next(m for t, m in rss if t >= 60)
        rss_end = rss[-1][1]
        growth = (rss_end - rss_first) / rss_first * 100
        ratio = p99_ms(last) / p99_ms(first)
        print(f"requests {len(records)}, errors {len(errors)}"
              f"{' (statuses ' + str(sorted(set(errors))) + ')' if errors else ''}")
        print(f"RSS after the first minute {rss_first:.1f} MB, at the end {rss_end:.1f} MB: "
              f"growth {growth:+.2f}%")
        print(f"p99 first minute {p99_ms(first):.1f} ms, last minute {p99_ms(last):.1f} ms: "
              f"ratio {ratio:.2f}")
        ok = not errors and growth < 5 and ratio <= 1.5
        print("bounds (0 errors, growth < 5%, p99 ratio <= 1.5): " + ("held" if ok else "NOT held"))
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
