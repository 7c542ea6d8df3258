"""Data-parallel training under torchrun: the process group, agreed decisions, the codebook.

`torchrun --nproc-per-node N -m phasematch train ...` starts N processes with RANK,
WORLD_SIZE, LOCAL_RANK and MASTER_ADDR/PORT set; `Ranks.from_env` joins them into one
process group (gloo on the CPU, NCCL on GPUs). Without those variables (a plain
`phasematch train`) everything here is a no-op on a world of one.

What the ranks must share, besides the gradients DistributedDataParallel averages:
- the windows: every rank draws the same global batch of B x N pivots from one seeded
  generator and keeps its own slice (different windows per rank; the generator's state,
  saved in the checkpoint, stays the same on every rank);
- the codebook re-initialisation: usage counts summed, the new entries chosen on rank 0
  from its recent encoder outputs, the codebook broadcast;
- every decision to stop (time budget, Ctrl-C, a non-finite loss), or the other ranks would
  wait forever in the next collective.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Ranks:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        """Rank 0: the one that logs, evaluates and writes checkpoints."""
        return self.rank == 0

    @classmethod
    def from_env(cls, device: str) -> Ranks:
        """Join torchrun's process group when WORLD_SIZE > 1; a world of one otherwise."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        ranks = cls(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
        if not dist.is_initialized():
            backend = "nccl" if device == "cuda" else "gloo"
            if device == "cuda":
                torch.cuda.set_device(ranks.local_rank)
            dist.init_process_group(backend, rank=ranks.rank, world_size=world)
        return ranks

    def device(self, device: str) -> torch.device:
        """cuda:LOCAL_RANK for a GPU rank (one GPU each), else the device asked for."""
        if device == "cuda" and self.enabled:
            return torch.device("cuda", self.local_rank)
        return torch.device(device)

    def my_slice(self, batch: int) -> slice:
        """This rank's rows of a global batch of batch x world."""
        return slice(self.rank * batch, (self.rank + 1) * batch)

    def any(self, flags: list[bool], device: torch.device) -> list[bool]:
        """Each flag set on any rank (one all-reduce); the flags as given in a world of one."""
        if not self.enabled:
            return flags
        t = torch.tensor([float(f) for f in flags], device=device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return [bool(v) for v in t.tolist()]

    def reinit_codes(self, model) -> int:
        """model.reinit_unused_codes() decided once for all ranks: the usage counts summed
        (an entry is dead only if no rank used it), rank 0 picks the replacements from its
        recent encoder outputs, and the codebook is broadcast from rank 0."""
        if not self.enabled:
            return model.reinit_unused_codes()
        q = model.quantizer
        dist.all_reduce(q.usage, op=dist.ReduceOp.SUM)
        reset = model.reinit_unused_codes() if self.main else 0
        q.usage.zero_()
        dist.broadcast(q.codebook.data, src=0)
        n = torch.tensor([reset], device=q.codebook.device)
        dist.broadcast(n, src=0)
        return int(n.item())

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()
