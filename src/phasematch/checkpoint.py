"""The training checkpoint on disk: one plain dict saved with torch.save (the model's
config and weights, the optimiser, every character's data and normalisation, step, epoch,
metrics). The trainer writes it; the exporter and the builder read it.

torch is imported where a checkpoint is read or written: the builder and the exporter
import this module for a reindex too, which runs without torch.
"""

from __future__ import annotations

import os
from pathlib import Path

CHECKPOINT_FORMAT = "phasematch-checkpoint/1"


class CheckpointError(RuntimeError):
    """A file that is not a readable training checkpoint; the message names it and why."""


def save_checkpoint(path: Path, payload: dict) -> None:
    """Atomic: a kill mid-write leaves the previous checkpoint."""
    import torch  # lazy: see the module's docstring

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> dict:
    import torch  # lazy: see the module's docstring

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 (torch raises several types for a damaged file)
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise CheckpointError(f"{path}: not a readable checkpoint ({reason})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{path}: checkpoint format {found!r}, "
                              f"expected {CHECKPOINT_FORMAT!r}")
    return ckpt


__all__ = ["CHECKPOINT_FORMAT", "CheckpointError", "load_checkpoint", "save_checkpoint"]
