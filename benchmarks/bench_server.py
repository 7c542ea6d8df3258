"""Throughput and latency of `phasematch serve` on 127.0.0.1.

    python benchmarks/bench_server.py BUNDLE [--duration 5] [--connections 16,64]

Starts the server (one worker) as a subprocess, then a load generator in another process
(wrk where installed, else a small asyncio + httpx loop), bounded by time: /v1/match with
a JSON and a binary body beside /healthz at each connection count, latency with one
connection, errors, server RSS and start-to-ready time. Source windows come from a
synthetic biped clip (or --bvh FILE --character NAME): --windows distinct windows along the
clip (default 32), posted in turn, so that a round of concurrent requests holds different
queries as in a game (--windows 1 posts one window again and again: warmer caches).
Goals: binary match >= 35% of /healthz, JSON >= 10%, binary p50 <= 1 ms and p99 <= 3 ms,
RSS <= 500 MB, ready <= 3 s.
The numbers are indicative where other processes share the cores.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

LOADGEN = r'''
import asyncio, json, sys, time
import httpx
url, method, ctype, body_paths, conns, duration = sys.argv[1:7]
bodies = [open(p, "rb").read() for p in body_paths.split(",")] if body_paths != "-" else [None]
conns, duration = int(conns), float(duration)
lat, errors, sent = [], 0, 0
async def worker(client, stop):
    global errors, sent
    while time.perf_counter() < stop:
        t = time.perf_counter()
        body = bodies[sent % len(bodies)]
        sent += 1
        try:
            r = await client.request(method, url, content=body, headers={"content-type": ctype})
            if r.status_code != 200:
                errors += 1
        except httpx.HTTPError:
            errors += 1
        lat.append(time.perf_counter() - t)
async def main():
    limits = httpx.Limits(max_connections=conns, max_keepalive_connections=conns)
    async with httpx.AsyncClient(limits=limits, timeout=30) as client:
        t0 = time.perf_counter(); stop = t0 + duration
        await asyncio.gather(*(worker(client, stop) for _ in range(conns)))
        wall = time.perf_counter() - t0
    lat.sort()
    q = lambda p: lat[min(len(lat) - 1, int(p * len(lat)))] * 1e3 if lat else float("nan")
    print(json.dumps({"rps": len(lat) / wall, "requests": len(lat), "errors": errors,
                      "p50_ms": q(0.5), "p99_ms": q(0.99)}))
asyncio.run(main())
'''

WRK_LUA = """
wrk.method = "{method}"
wrk.headers["Content-Type"] = "{ctype}"
{body}
"""

WRK_BODIES = """
local bodies, n = {{}}, 0
for i, path in ipairs({{{paths}}}) do
  local f = io.open(path, "rb")
  bodies[i] = f:read("*all")
  f:close()
end
request = function()
  n = n % #bodies + 1
  return wrk.format(nil, nil, nil, bodies[n])
end
"""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> tuple[float, float]:
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        k, _, v = line.partition(":")
        fields[k] = v
    return (int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024)


def _ms(text: str) -> float:
    m = re.match(r"([\d.]+)(us|ms|s)", text)
    value, unit = float(m.group(1)), m.group(2)
    return value * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]


def run_wrk(url: str, method: str, ctype: str, bodies: list[Path], conns: int, duration: float,
            tmp: Path) -> dict:
    script = tmp / f"wrk-{method}-{conns}-{ctype.replace('/', '_')}.lua"
    body_lua = (WRK_BODIES.format(paths=", ".join(f'"{b}"' for b in bodies)) if bodies else "")
    script.write_text(WRK_LUA.format(method=method, ctype=ctype, body=body_lua))
    out = subprocess.run(["wrk", "-t1", f"-c{conns}", f"-d{duration:g}s", "--latency",
                          "-s", str(script), url], capture_output=True, check=True, text=True,
                         timeout=duration + 60).stdout
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    requests = int(re.search(r"(\d+) requests in", out).group(1))
    non2xx = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    sock = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    errors = (int(non2xx.group(1)) if non2xx else 0) + (sum(map(int, sock.groups())) if sock else 0)
    lat = dict(re.findall(r"^\s+(50|99)%\s+(\S+)", out, re.MULTILINE))
    return {"rps": rps, "requests": requests, "errors": errors,
            "p50_ms": _ms(lat["50"]) if "50" in lat else float("nan"),
            "p99_ms": _ms(lat["99"]) if "99" in lat else float("nan")}


def run_httpx(url: str, method: str, ctype: str, bodies: list[Path], conns: int, duration: float,
              tmp: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", LOADGEN, url, method, ctype,
                          ",".join(map(str, bodies)) or "-", str(conns), str(duration)],
                         capture_output=True, check=False, text=True, timeout=duration + 60)
    if out.returncode:
        raise RuntimeError(out.stderr)
    return json.loads(out.stdout.strip().splitlines()[-1])


def source_windows(args, tmp: Path) -> tuple[str, list[np.ndarray], float]:
    from phasematch.motion import read_bvh

    if args.bvh:
        motion = read_bvh(args.bvh)
        character = args.character
    else:
        from phasematch.motion.synthetic import write_dataset

        write_dataset(tmp / "biped", "biped", clips=1, seed=7)
        motion = read_bvh(min((tmp / "biped").glob("*.bvh")))
        character = args.character or "biped"
    fps = float(motion.fps)
    positions = motion.global_positions()
    n = round(fps * args.window_seconds) + 1
    if len(positions) < n:
        raise SystemExit(f"the source clip has {len(positions)} frames, a window needs {n}")
    ends = np.unique(np.linspace(n, len(positions), max(1, args.windows)).round().astype(int))
    return character, [positions[e - n:e] for e in ends], fps


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle")
    p.add_argument("--duration", type=float, default=5.0, help="seconds per measurement")
    p.add_argument("--connections", default="16,64")
    p.add_argument("--bvh", default=None, help="source clip (default: a synthetic biped)")
    p.add_argument("--character", default=None, help="source character of --bvh")
    p.add_argument("--database", default=None, help="target database (default: another one)")
    p.add_argument("--window-seconds", type=float, default=1.0)
    p.add_argument("--windows", type=int, default=32,
                   help="distinct windows along the clip, posted in turn (1: the same one)")
    p.add_argument("--loadgen", choices=["auto", "wrk", "httpx"], default="auto")
    args = p.parse_args()

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from phasematch.wire import MEDIA_TYPE, encode_match

    use_wrk = args.loadgen == "wrk" or (args.loadgen == "auto" and shutil.which("wrk"))
    load = run_wrk if use_wrk else run_httpx
    tmp = Path(tempfile.mkdtemp(prefix="bench-server-"))
    character, windows, fps = source_windows(args, tmp)

    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PHASEMATCH_")}
    env["PHASEMATCH_THREADS"] = "1"
    t0 = time.perf_counter()
    # a file, never an unread pipe that fills and blocks (the server keeps its own handle)
    with open(tmp / "server.log", "wb") as log:
        server = subprocess.Popen([sys.executable, "-m", "phasematch.cli", "serve", args.bundle,
                                   "--port", str(port), "--log-level", "warning"], env=env,
                                  stdout=log, stderr=subprocess.STDOUT)
    try:
        while True:
            if server.poll() is not None:
                raise SystemExit(f"server exited: {(tmp / 'server.log').read_text()}")
            try:
                if httpx.get(base + "/readyz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.perf_counter() - t0 > 120:
                raise SystemExit("server not ready after 120 s")
            time.sleep(0.01)
        ready_s = time.perf_counter() - t0
        info = httpx.get(base + "/v1/databases").json()
        database = args.database or next((d for d in info["databases"] if d != character),
                                         next(iter(info["databases"])))
        header = {"character": character, "database": database, "fps": fps}
        json_bodies, bin_bodies = [], []
        for i, window in enumerate(windows):
            json_bodies.append(tmp / f"match-{i}.json")
            json_bodies[-1].write_text(json.dumps({**header, "positions": window.tolist()}))
            bin_bodies.append(tmp / f"match-{i}.bin")
            bin_bodies[-1].write_bytes(encode_match(header, window.astype(np.float32)))
        for path, ctype in [(b, "application/json") for b in json_bodies] + \
                           [(b, MEDIA_TYPE) for b in bin_bodies]:
            r = httpx.post(base + "/v1/match", content=path.read_bytes(),
                           headers={"content-type": ctype})
            if r.status_code != 200:
                raise SystemExit(f"warm-up request failed: {r.status_code} {r.text}")
        window = windows[0]
        print(f"bundle {info['bundle'][:12]} ({args.bundle}); source {character} -> {database}, "
              f"{len(windows)} windows of {len(window)} frames x {window.shape[1]} joints, posted "
              f"in turn; JSON body {json_bodies[0].stat().st_size} B, binary "
              f"{bin_bodies[0].stat().st_size} B; load generator "
              f"{'wrk' if use_wrk else 'asyncio+httpx'}, {args.duration:g} s per run; "
              f"{os.cpu_count()} cores")
        print(f"start-to-ready: {ready_s:.2f} s (goal <= 3 s)")
        cases = [("healthz", "GET", "application/json", [], base + "/healthz"),
                 ("match json", "POST", "application/json", json_bodies, base + "/v1/match"),
                 ("match binary", "POST", MEDIA_TYPE, bin_bodies, base + "/v1/match")]
        errors = 0
        print(f"{'':<14}{'conns':>6}{'req/s':>10}{'% healthz':>11}{'p50 ms':>9}{'p99 ms':>9}{'errors':>8}")
        for conns in [int(c) for c in args.connections.split(",")]:
            ref = None
            for name, method, ctype, body, url in cases:
                r = load(url, method, ctype, body, conns, args.duration, tmp)
                ref = ref or r["rps"]
                errors += r["errors"]
                print(f"{name:<14}{conns:>6}{r['rps']:>10.0f}{100 * r['rps'] / ref:>10.0f}%"
                      f"{r['p50_ms']:>9.2f}{r['p99_ms']:>9.2f}{r['errors']:>8}")
        for name, method, ctype, body, url in cases:
            r = load(url, method, ctype, body, 1, args.duration, tmp)
            errors += r["errors"]
            print(f"{name:<14}{1:>6}{r['rps']:>10.0f}{'':>11}{r['p50_ms']:>9.2f}{r['p99_ms']:>9.2f}"
                  f"{r['errors']:>8}   (one connection: latency)")
        rss, peak = rss_mb(server.pid)
        print(f"server RSS {rss:.0f} MB (peak {peak:.0f} MB; goal <= 500 MB); errors {errors}")
    finally:
        server.terminate()
        try:
            server.wait(timeout=15)
        except subprocess.TimeoutExpired:
            server.kill()
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
