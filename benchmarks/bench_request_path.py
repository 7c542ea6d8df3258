"""Where one /v1/match request's time goes, in-process (no HTTP), stage by stage.

    python benchmarks/bench_request_path.py BUNDLE [--bvh FILE --character NAME]
        [--database NAME] [--requests 3000]

Runs the server's own match path (server.service and the engine, one thread, as
`phasematch serve` with PHASEMATCH_THREADS=1 runs a lone request) on binary bodies of
--windows distinct windows, posted in turn, and times each stage two ways:

- in turn: every stage once per request, in the server's order; what a request pays.
- repeated: each stage run again right after itself; what the stage costs with its code
  and data in cache (what a microbenchmark of that stage alone reports).

The gap between the two is what the stages cost each other by evicting one another's
code and data from the CPU caches. Then the encoder alone, right after nothing, a 4 MB
sweep of memory or one search, shows how much of that falls on onnxruntime.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server import source_windows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("bundle")
    p.add_argument("--bvh", default=None, help="source clip (default: a synthetic biped)")
    p.add_argument("--character", default=None, help="source character of --bvh")
    p.add_argument("--database", default=None, help="target database (default: another one)")
    p.add_argument("--window-seconds", type=float, default=1.0)
    p.add_argument("--windows", type=int, default=32, help="distinct windows, posted in turn")
    p.add_argument("--requests", type=int, default=3000, help="timed requests per measurement")
    args = p.parse_args()
    if args.requests < 200:
        p.error("--requests must be at least 200")

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))
    from phasematch import wire
    from phasematch.engine import MatchAnswer
    from phasematch.server import service
    from phasematch.server.metrics import Metrics
    from phasematch.server.routes.match import decode_binary
    from phasematch.server.settings import Settings
    from phasematch.server.state import ServerState, search_threads

    with tempfile.TemporaryDirectory() as tmp:
        character, windows, fps = source_windows(args, Path(tmp))
    state = ServerState(Settings(bundle=args.bundle, threads=1, secret="bench-request-path"), Metrics())
    state.start()
    search_threads(1)
    engine = state.current.engine
    database = args.database or next((d for d in engine.databases if d != character),
                                     next(iter(engine.databases)))
    header = {"character": character, "database": database, "fps": fps}
    bodies = [wire.encode_match(header, w.astype(np.float32)) for w in windows]
    ch, db = engine.characters[character], engine.databases[database]

    # the stages of service.match_batch for one request, each taking the last one's output
    encode, encoder_ns = ch.encoder.encode, []

    def timed_encode(x):  # the encoder's share of the embedding stage
        t = time.perf_counter_ns()
        out = encode(x)
        encoder_ns.append(time.perf_counter_ns() - t)
        return out

    ch.encoder.encode = timed_encode
    steps = [
        ("decode + checks", lambda r: service.match_prepare(state, *decode_binary(r["body"])),
         "pending"),
        ("embedding", lambda r: engine.embed_tails(character, [r["pending"].request.tail])[0],
         "emb"),
        ("query", lambda r: engine.query(r["pending"].request, r["emb"]), "query"),
        ("search", lambda r: engine.match_many(db, [r["query"]], [r["pending"].request.start],
                                               [r["pending"].opts.k], fallback=False)[0],
         "found"),
        ("answer", lambda r: service.answer_body(state, r["pending"], MatchAnswer(
            r["found"], {"phase": r["emb"].phase_now, "frequency": r["query"].frequency,
                         "code": r["emb"].code, "cycle_frames": r["query"].frames},
            True, False)), "out"),
    ]
    stages = [name for name, _, _ in steps]

    def request(i: int, turn: dict, again: dict | None = None) -> int:
        """One request's stages, each timed into turn (and run again into again)."""
        r = {"body": bodies[i % len(bodies)]}
        t0 = time.perf_counter_ns()
        for name, fn, key in steps:
            t = time.perf_counter_ns()
            r[key] = fn(r)
            turn[name].append(time.perf_counter_ns() - t)
            if again is not None:  # the same stage again, its code and data now in cache
                t = time.perf_counter_ns()
                fn(r)
                again[name].append(time.perf_counter_ns() - t)
        return time.perf_counter_ns() - t0

    n = args.requests
    for i in range(200):  # warm-up
        request(i, {s: [] for s in stages})
    turn, again = {s: [] for s in stages}, {s: [] for s in stages}
    encoder_ns.clear()
    whole = [request(i, turn) for i in range(n)]
    encoder_turn = list(encoder_ns)
    encoder_ns.clear()
    for i in range(n):
        request(i, {s: [] for s in stages}, again)
    encoder_again = encoder_ns[1::2]  # each request's second embedding

    def p50(v):
        return float(np.median(v)) / 1e3

    print(f"bundle {state.current.version[:12]} ({args.bundle}); {character} -> {database}, "
          f"{len(bodies)} windows posted in turn; {n} requests per measurement; one thread")
    print(f"{'stage':<26}{'in turn us':>12}{'repeated us':>13}{'ratio':>7}")
    rows = [(s, turn[s], again[s]) for s in stages]
    rows.insert(2, ("  of which the encoder", encoder_turn, encoder_again))
    for name, a, b in rows:
        print(f"{name:<26}{p50(a):>12.0f}{p50(b):>13.0f}{p50(a) / p50(b):>7.2f}")
    print(f"{'sum of stages':<26}{sum(p50(turn[s]) for s in stages):>12.0f}"
          f"{sum(p50(again[s]) for s in stages):>13.0f}")
    print(f"whole request in turn: p50 {p50(whole):.0f} us")

    # the encoder alone after other work: nothing, a 4 MB sweep of memory, one search
    prepared = [service.match_prepare(state, *decode_binary(b)) for b in bodies]
    tails = [x.request.tail for x in prepared]
    inputs = [ch.window_velocities(len(x)).network_input(x, ch.info.root)[0][None] for x in tails]
    queries = [engine.query(x.request, engine.embed_tails(character, [x.request.tail])[0])
               for x in prepared]
    sweep = np.ones((4 << 20) // 8)
    between = {"nothing": lambda i: None, "a 4 MB memory sweep": lambda i: sweep.sum(),
               "one search": lambda i: engine.match_many(db, [queries[i]], [None], [1],
                                                         fallback=False)}
    print("the encoder alone, right after:")
    for name, fn in between.items():
        ts = []
        for i in range(n // 2):
            fn(i % len(bodies))
            t = time.perf_counter_ns()
            encode(inputs[i % len(bodies)])
            ts.append(time.perf_counter_ns() - t)
        print(f"  {name:<22} p50 {p50(ts[50:]):6.0f} us")
    state.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
