"""Reading the dog clips and computing global positions and features, against upc-pymotion.

    python benchmarks/bench_motion.py [--data ../shared/data/dog]

Prints the wall time of our reader + FK + features and, when upc-pymotion is installed
(`pip install upc-pymotion`), its loader + forward kinematics on the same files, with the
ratio and the largest position difference between the two.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def ours(files: list[Path]) -> tuple[float, list[np.ndarray]]:
    from phasematch.motion import CharacterData, read_bvh

    start = time.perf_counter()
    motions = [read_bvh(f) for f in files]
    data = CharacterData.from_motions("dog", motions)  # global positions + detection + features
    elapsed = time.perf_counter() - start
    return elapsed, [c.positions for c in data.clips]


def pymotion(files: list[Path]) -> tuple[float, list[np.ndarray]]:
    from pymotion.io.bvh import BVH
    from pymotion.ops.skeleton import fk

    start = time.perf_counter()
    out = []
    for f in files:
        bvh = BVH()
        bvh.load(str(f))
        rots, pos, parents, offsets, _, _ = bvh.get_data()
        gpos, _ = fk(rots, pos[:, 0], offsets, parents)
        out.append(gpos)
    return time.perf_counter() - start, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=str(Path(__file__).resolve().parents[2] / "shared/data/dog"))
    args = parser.parse_args()
    files = sorted(Path(args.data).glob("*.bvh"))
    frames = sum(int(f.read_text().split("Frames:")[1].split()[0]) for f in files)
    t_ours, pos_ours = ours(files)
    print(f"phasematch: {len(files)} files, {frames} frames: read + FK + features {t_ours:.2f} s")
    try:
        t_lib, pos_lib = pymotion(files)
    except ImportError:
        print("upc-pymotion not installed: no comparison")
        return
    diff = max(float(np.abs(a - b).max()) for a, b in zip(pos_ours, pos_lib))
    print(f"upc-pymotion: read + FK {t_lib:.2f} s; ratio {t_lib / t_ours:.1f}x; "
          f"max position difference {diff:.2e}")


if __name__ == "__main__":
    main()
