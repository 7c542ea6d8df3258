"""A training run under torchrun for tests/test_distributed.py: trains, then saves what this
rank holds (weights and optimizer state) to OUT/rank{RANK}.pt, which rank 0 alone would not.

    python -m torch.distributed.run --nproc-per-node 2 ... tests/ddp_worker.py OUT STEPS \
        BATCH SHARE_WEIGHT REINIT_EVERY NAME=DIR...
"""

import os
import sys
from pathlib import Path

import torch

from phasematch.database_builder.train import TrainConfig, train
from phasematch.model import VQPAEConfig


def main() -> None:
    out, steps, batch, share, reinit = sys.argv[1:6]
    characters = dict(arg.split("=", 1) for arg in sys.argv[6:])
    # share 0 turns off both terms that are statistics of each rank's own batch, not linear
    # in its windows: the usage divergence and the stride anchor (a mean over the windows
    # that step)
    model = VQPAEConfig(batch_size=int(batch), share_weight=float(share),
                        stride_weight=1.0 if float(share) else 0.0, reinit_every=int(reinit))
    payload = train(TrainConfig(characters=characters, out=str(Path(out) / "model.pt"), epochs=1,
                                steps_per_epoch=int(steps), eval_windows=32, progress=False,
                                model=model), log=print)
    rank = int(os.environ.get("RANK", "0"))
    torch.save({"model": payload["model"], "optimizer": payload["optimizer"]},
               Path(out) / f"rank{rank}.pt")


if __name__ == "__main__":
    main()
