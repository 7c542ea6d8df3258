"""Data-parallel training throughput: windows per second for 1 and 2 (or more) ranks.

    python benchmarks/bench_ddp.py [--ranks 1 2] [--steps 200] [--device cpu|cuda] [DATA]

Runs `torchrun --nproc-per-node N -m phasematch train` on `phasematch synth` data (or the
NAME=DIR folders given) for --steps steps of batch_size windows per character per rank, and
prints windows/s = steps x batch x characters x ranks / training time (the time of the
steps, from the checkpoint's log: no start-up, data loading or evaluation). Loopback only.
On the CPU each rank gets one thread; ranks beyond the free cores are no speed-up.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run(ranks: int, steps: int, batch: int, device: str, characters: dict[str, str],
        out: Path) -> float:
    ckpt = out / f"ranks{ranks}.pt"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(ranks),
           "--master-addr", "127.0.0.1", "--master-port", str(free_port()),
           "-m", "phasematch", "train", "--out", str(ckpt), "--epochs", "1",
           "--steps-per-epoch", str(steps), "--quiet", "--device", device, "--threads", "1",
           "--set", f"batch_size={batch}"]
    for name, folder in characters.items():
        cmd += ["--character", f"{name}={folder}"]
    env = dict(os.environ, OMP_NUM_THREADS="1", GLOO_SOCKET_IFNAME="lo")
    subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=3600)
    elapsed = json.loads(ckpt.with_suffix(".log.json").read_text())[-1]["elapsed_s"]
    return steps * batch * len(characters) * ranks / elapsed


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", nargs="*", metavar="NAME=DIR", help="default: synthetic biped + quadruped")
    p.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--batch", type=int, default=32, help="windows per character per rank")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        if args.data:
            characters = dict(d.split("=", 1) for d in args.data)
        else:
            from phasematch.motion.synthetic import write_dataset

            characters = {}
            for name, kind in (("biped", "biped"), ("quad", "quadruped")):
                write_dataset(out / name, kind, clips=6, seed=7)
                characters[name] = str(out / name)
        print(f"{args.device}, {os.cpu_count()} cores, {args.steps} steps, batch {args.batch} "
              f"per character per rank, characters {', '.join(characters)}")
        for n in args.ranks:
            rate = run(n, args.steps, args.batch, args.device, characters, out)
            print(f"{n} rank(s): {rate:,.0f} windows/s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
