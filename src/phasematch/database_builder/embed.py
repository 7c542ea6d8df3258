"""Embed every frame of a character with centred windows (clip edges repeat the edge frame)."""

from __future__ import annotations

import numpy as np
import torch

from phasematch.database_builder.data import CharacterArrays
from phasematch.model import VQPAE
from phasematch.progress import progress_bar
from phasematch.runtime import ENCODER_OUTPUTS


@torch.no_grad()
def embed_frames(model: VQPAE, arr: CharacterArrays, *, batch: int = 2048,
                 frames: np.ndarray | None = None, progress: bool = False) -> dict[str, np.ndarray]:
    """Phase, frequency, amplitude, code and manifold point of every (or the given) frame."""
    model.eval()
    frames = np.arange(arr.n_frames) if frames is None else np.asarray(frames)
    frame_clip = arr.frame_clip()
    device = next(model.parameters()).device
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ENCODER_OUTPUTS}
    steps = range(0, len(frames), batch)
    if progress:
        steps = progress_bar(steps, desc=f"embed {arr.name}", unit="batch", leave=False)
    for i in steps:
        x = torch.from_numpy(arr.windows(frames[i:i + batch], frame_clip=frame_clip)).to(device)
        enc = model.encode(x, arr.name)
        for key, value in enc._asdict().items():
            parts[key].append(value.cpu().numpy())
    return {k: np.concatenate(v) for k, v in parts.items()}
