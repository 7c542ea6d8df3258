"""Long fuzz runs of the BVH reader, the binary match body and the continuation-token parser.

    python benchmarks/fuzz.py [--minutes 10] [--examples 5000]

Runs tests/test_fuzz.py's properties again and again with random (not derandomized) seeds,
`--examples` per property a round, until the time is up (the round under way finishes).
Hypothesis keeps what it finds in .hypothesis/ and prints the shortest failing input: add it
to test_fuzz.py's regression tests with its fix. In-process, loopback-free, one core.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--examples", type=int, default=5000, help="examples per property a round")
    args = p.parse_args()
    env = dict(os.environ, PHASEMATCH_FUZZ_EXAMPLES=str(args.examples), PHASEMATCH_FUZZ_RANDOM="1")
    env.setdefault("OMP_NUM_THREADS", "1")
    deadline = time.monotonic() + args.minutes * 60
    rounds = failed = 0
    while time.monotonic() < deadline:
        rounds += 1
        t0 = time.monotonic()
        run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                              str(REPO / "tests" / "test_fuzz.py"), "-k", "raises_only"],
                             cwd=REPO, env=env, capture_output=True, text=True, check=False)
        tail = run.stdout.strip().splitlines()[-1] if run.stdout.strip() else run.stderr[-200:]
        print(f"round {rounds}: {args.examples} examples per property, "
              f"{time.monotonic() - t0:.0f} s: {tail}", flush=True)
        if run.returncode != 0:
            failed += 1
            print(run.stdout[-6000:], flush=True)
    print(f"{rounds} round(s), {failed} with a failure")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
