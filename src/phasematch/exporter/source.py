"""The checkpoint an export is made from: read, checked for what the export needs, its
characters picked and its model rebuilt (for the export and for the parity check)."""

from __future__ import annotations

import os

from phasematch.checkpoint import CheckpointError, load_checkpoint
from phasematch.runtime import ExportError


def load_export_checkpoint(path: str | os.PathLike) -> dict:
    """Read a training checkpoint, checking its format and what the export needs."""
    try:
        ckpt = load_checkpoint(path)
    except (FileNotFoundError, CheckpointError) as exc:
        raise ExportError(str(exc)) from None
    check_checkpoint(ckpt, str(path))
    return ckpt


def check_checkpoint(ckpt: dict, where: str = "checkpoint") -> None:
    missing = [k for k in ("model_config", "characters", "model", "character_data") if k not in ckpt]
    if missing:
        raise ExportError(f"{where}: not a training checkpoint (no {', '.join(missing)})")
    for spec in ckpt["characters"]:
        name = spec.get("name")
        data = ckpt["character_data"].get(name)
        need = ("fps", "window", "velocity_norm", "pose_norm")
        if data is None or any(k not in data for k in need):
            raise ExportError(f"{where}: character {name!r} lacks its data ({', '.join(need)})")


def checkpoint_characters(ckpt: dict) -> list[str]:
    return [c["name"] for c in ckpt["characters"]]


def build_model(ckpt: dict, where: str = "checkpoint"):
    from phasematch.model import VQPAE  # lazy: torch, which importing the exporter needs not

    try:
        return VQPAE.from_checkpoint_dict(ckpt).eval()
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ExportError(f"{where}: cannot rebuild the model ({exc})") from None


def select_characters(ckpt: dict, wanted: list[str] | None, where: str = "checkpoint") -> list[str]:
    have = checkpoint_characters(ckpt)
    if not wanted:
        return have
    unknown = [n for n in wanted if n not in have]
    if unknown:
        raise ExportError(f"{where}: no character {', '.join(map(repr, unknown))}; "
                          f"the checkpoint has {', '.join(have)}")
    return list(dict.fromkeys(wanted))


__all__ = ["build_model", "check_checkpoint", "checkpoint_characters", "load_export_checkpoint",
           "select_characters"]
