"""`phasematch loadtest`: real pose windows from a BVH clip, sent concurrently to a server.

The windows are cut from the source clip (its global positions at the source character's
fps, one window plus two frames each, ending at successive frames) and sent by C workers
sharing one `AsyncClient` (keep-alive, C connections), without retries, until N requests
or S seconds. It reports throughput, latency percentiles and errors by status, and the
client's own cost per request (encoding the body and decoding an answer, timed without the
network) next to the server's latency: a load tester slower than the server measures itself.

Only loopback servers (127.0.0.0/8, ::1, localhost) unless `--allow-remote`.
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["LoadReport", "client_overhead", "is_loopback", "pick_target", "run_load", "windows_from_clip"]


def is_loopback(url: str) -> bool:
    import httpx  # lazy: see client_overhead

    try:
        host = httpx.URL(url).host
    except (httpx.InvalidURL, TypeError):
        return False
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass
class LoadReport:
    url: str
    character: str
    database: str
    payload: str
    concurrency: int
    requests: int  # sent (answered or failed)
    ok: int
    errors: dict[str, int]  # by HTTP status, or "connection" / "timeout" / "protocol"
    duration_s: float
    throughput_rps: float
    latency_ms: dict[str, float]  # of the successful requests: p50, p95, p99, max, mean
    client_overhead_ms: float  # encode + decode per request, without the network
    window_frames: int
    bytes_per_request: int
    notes: list[str] = field(default_factory=list)

    def text(self) -> str:
        lat = self.latency_ms
        errors = ", ".join(f"{k}: {v}" for k, v in sorted(self.errors.items())) or "none"
        share = (self.client_overhead_ms / lat["p50"] * 100) if lat.get("p50") else float("nan")
        lines = [
            (f"{self.url}: {self.requests} requests ({self.payload}, {self.bytes_per_request} "
             f"bytes, {self.window_frames} frames of {self.character} -> {self.database}), "
             f"concurrency {self.concurrency}, {self.duration_s:.2f} s"),
            f"throughput {self.throughput_rps:.1f} req/s, {self.ok} ok, errors: {errors}",
            "latency ms: " + "  ".join(f"{k} {v:.2f}" for k, v in lat.items()),
            (f"client overhead {self.client_overhead_ms:.3f} ms/request (encode + decode, no "
             f"network) = {share:.1f}% of the p50 latency"),
        ]
        return "\n".join(lines + self.notes)


def windows_from_clip(positions: np.ndarray, frames: int) -> list[np.ndarray]:
    """Every window of `frames` consecutive frames of the clip (the last frame = now)."""
    if len(positions) < frames:
        raise ValueError(f"the clip has {len(positions)} frames, a window needs {frames}")
    return [positions[e - frames:e] for e in range(frames, len(positions) + 1)]


def pick_target(info, joints, character: str | None, database: str | None) -> tuple[str, str]:
    character = character or info.character_for(joints)
    if character is None or character not in info.characters:
        raise ValueError(f"no character of the server has the clip's skeleton "
                         f"({', '.join(info.characters)}); pass --character")
    if database is None:
        others = [d for d in info.databases if d != character]
        database = (others or list(info.databases))[0]
    if database not in info.databases:
        raise ValueError(f"the server has no database {database!r} (it has {', '.join(info.databases)})")
    return character, database


def client_overhead(client, windows: list[np.ndarray], answer: bytes, options: dict,
                    repeat: int = 200) -> tuple[float, int]:
    """Seconds per request of the client's own work (build and encode the body, decode and
    type the answer), and the body size: the same code paths as a request, no network."""
    # lazy, as every import in this module's functions: `phasematch --help` registers this
    # command without loading httpx, the SDK or the replay
    from phasematch.clients import MatchResult
    from phasematch.clients._bodies import decode_json

    n = min(repeat, max(len(windows), 1) * 4)
    size = 0
    t0 = time.perf_counter()
    for i in range(n):
        body, _ = client.match_body(windows[i % len(windows)], **options)
        MatchResult.from_json(decode_json(answer))
        size = len(body)
    return (time.perf_counter() - t0) / n, size


async def run_load(url: str, windows: list[np.ndarray], *, character: str, database: str, fps: float,
                   concurrency: int, requests: int, duration: float, payload: str,
                   timeout: float = 30.0) -> tuple[list[float], dict[str, int], float]:
    """-> (latencies of the successful requests in seconds, errors by status, wall seconds)."""
    # lazy: see client_overhead
    from phasematch.clients import ApiError, AsyncClient, ConnectionFailed, PhasematchError, Timeout

    latencies: list[float] = []
    errors: dict[str, int] = {}
    sent = 0
    async with AsyncClient(base_url=url, timeout=timeout, retries=0, payload=payload,
                           max_connections=concurrency) as client:
        started = time.perf_counter()
        deadline = started + duration

        async def worker() -> None:
            nonlocal sent
            while sent < requests and time.perf_counter() < deadline:
                window = windows[sent % len(windows)]
                sent += 1
                t0 = time.perf_counter()
                try:
                    await client.match(window, character=character, database=database, fps=fps)
                except ApiError as exc:
                    key = str(exc.status)
                except Timeout:
                    key = "timeout"
                except ConnectionFailed:
                    key = "connection"
                except PhasematchError:
                    key = "protocol"
                else:
                    latencies.append(time.perf_counter() - t0)
                    continue
                errors[key] = errors.get(key, 0) + 1

        await asyncio.gather(*(worker() for _ in range(concurrency)))
        wall = time.perf_counter() - started
    return latencies, errors, wall


def _percentiles(latencies: list[float]) -> dict[str, float]:
    if not latencies:
        return {}
    ms = np.asarray(latencies) * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p95": float(np.percentile(ms, 95)),
            "p99": float(np.percentile(ms, 99)), "max": float(ms.max()), "mean": float(ms.mean())}


def loadtest(args: argparse.Namespace) -> int:
    # lazy: see client_overhead
    from phasematch.clients import Client, PhasematchError
    from phasematch.clients.replay import load_source
    from phasematch.motion import read_bvh

    prog = "phasematch loadtest"
    if not is_loopback(args.url) and not args.allow_remote:
        print(f"{prog}: error: {args.url} is not a loopback address (127.0.0.0/8, ::1, "
              "localhost); pass --allow-remote to load a remote server", file=sys.stderr)
        return 2
    if args.concurrency < 1 or args.requests < 1 or args.duration <= 0:
        print(f"{prog}: error: --concurrency and --requests must be at least 1, --duration "
              "positive", file=sys.stderr)
        return 2
    try:
        with Client(base_url=args.url, timeout=30.0, retries=2) as client:
            info = client.databases()
            character, database = pick_target(info, read_bvh(args.source).skeleton.names,
                                              args.character, args.database)
            ch = info.characters[character]
            positions = load_source(args.source, ch.fps).global_positions()
            windows = windows_from_clip(positions, ch.window + 2)
            options = dict(character=character, database=database, fps=ch.fps, payload=args.payload)
            # One warm-up request (not counted): checks the target and gives an answer to decode.
            answer = client.post("/v1/match", *client.match_body(windows[0], **options))
            answer = json.dumps(answer).encode()
            overhead, size = client_overhead(client, windows, answer, options)
            latencies, errors, wall = asyncio.run(run_load(
                args.url, windows, character=character, database=database, fps=ch.fps,
                concurrency=args.concurrency, requests=args.requests, duration=args.duration,
                payload=args.payload))
    except (PhasematchError, ValueError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    sent = len(latencies) + sum(errors.values())
    report = LoadReport(
        url=args.url, character=character, database=database, payload=args.payload,
        concurrency=args.concurrency, requests=sent, ok=len(latencies), errors=errors,
        duration_s=wall, throughput_rps=sent / wall if wall > 0 else 0.0,
        latency_ms=_percentiles(latencies), client_overhead_ms=overhead * 1e3,
        window_frames=ch.window + 2, bytes_per_request=size)
    lat = report.latency_ms.get("p50")
    if lat and report.client_overhead_ms > 0.5 * lat:
        report.notes.append("warning: the client's own work is over half the server's p50 "
                            "latency; the numbers measure the load tester too")
    print(report.text())
    if args.json:
        with open(args.json, "w") as f:
            json.dump(asdict(report), f, indent=1)
    return 0 if not errors else 1


def register(sub) -> None:
    p = sub.add_parser(
        "loadtest", help="load a server with real pose windows and report latency",
        description="Cuts windows (one second plus two frames) from SOURCE at the source "
        "character's fps and posts them to URL's /v1/match from C concurrent workers sharing "
        "one keep-alive client, until N requests or S seconds, whichever comes first. Prints "
        "throughput, p50/p95/p99/max latency, errors by status, and the client's own cost per "
        "request (encode + decode without the network). Exits 1 if any request failed. "
        "Refuses a non-loopback URL unless --allow-remote.")
    p.add_argument("--url", required=True, help="the server, e.g. http://127.0.0.1:8000")
    p.add_argument("--source", required=True, metavar="SOURCE.bvh",
                   help="a clip of a character the server knows (picked by joint names)")
    p.add_argument("--concurrency", type=int, default=8, metavar="C", help="workers (default 8)")
    p.add_argument("--requests", type=int, default=1000, metavar="N",
                   help="at most N requests (default 1000)")
    p.add_argument("--duration", type=float, default=60.0, metavar="S",
                   help="at most S seconds (default 60)")
    p.add_argument("--payload", choices=["json", "binary"], default="json",
                   help="request body (default json)")
    p.add_argument("--character", help="source character (default: by the clip's joint names)")
    p.add_argument("--database", help="target database (default: the first other character's)")
    p.add_argument("--json", metavar="OUT.json", help="also write the report as JSON")
    p.add_argument("--allow-remote", action="store_true",
                   help="allow a URL that is not loopback (load only servers you run)")
    p.set_defaults(func=loadtest)
