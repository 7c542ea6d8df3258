"""One character's clips, read from a folder, with skeleton detection and features."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from phasematch.motion.bvh import BVHError, Motion, Skeleton, load_folder
from phasematch.motion.features import ClipFeatures, compute_features
from phasematch.motion.skeleton import SkeletonError, SkeletonInfo, detect
from phasematch.motion.transform import Mirror


def parse_labels(stem: str) -> dict[str, str]:
    """Labels from a clip's file name: `dataset-N_{content}_{style}_{id}` or the stem."""
    parts = stem.split("_")
    if len(parts) == 4 and parts[0].startswith("dataset-"):
        return {"dataset": parts[0], "content": parts[1], "style": parts[2], "take": parts[3]}
    return {"content": stem}


def guess_units(root_height: float) -> str:
    """Centimetres or metres from the typical root height above the ground."""
    return "metres" if root_height < 5.0 else "centimetres"


@dataclass
class Clip:
    motion: Motion
    positions: np.ndarray  # (F, J, 3) global
    features: ClipFeatures
    mirrored: bool = False
    labels: dict[str, str] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.motion.name


@dataclass
class CharacterData:
    name: str
    skeleton: Skeleton
    info: SkeletonInfo
    fps: float
    clips: list[Clip]
    errors: list[BVHError] = field(default_factory=list)

    @property
    def n_frames(self) -> int:
        return sum(c.features.n_frames for c in self.clips)

    @classmethod
    def from_motions(cls, name: str, motions: list[Motion], *, mirror: bool = False,
                     info: SkeletonInfo | None = None, **detect_kwargs) -> CharacterData:
        if not motions:
            raise BVHError(name, None, "no clips")
        skel = motions[0].skeleton
        fps = motions[0].fps
        for m in motions[1:]:
            if m.skeleton.names != skel.names or not np.array_equal(m.skeleton.parents, skel.parents):
                raise BVHError(m.name, None, f"skeleton differs from {motions[0].name}'s; "
                               "one folder must hold one character")
            if abs(m.fps - fps) > 1e-6:
                raise BVHError(m.name, None, f"{m.fps:g} fps differs from {motions[0].name}'s {fps:g} fps")
        positions = [m.global_positions() for m in motions]
        if info is None:
            # Detect on many clips together: a single lying or sitting clip misleads.
            pooled = np.concatenate([p[:: max(1, len(p) // 200)] for p in positions], 0)
            info = detect(motions[0], positions=pooled, **detect_kwargs)
        clips = []
        mirror_op = Mirror(skel, info) if mirror else None
        for m, pos in zip(motions, positions):
            clips.append(Clip(m, pos, compute_features(pos, info, skel.parents, fps),
                              labels=parse_labels(m.name)))
            if mirror_op is not None:
                mpos = mirror_op.positions(pos)
                clips.append(Clip(mirror_op(m), mpos, compute_features(mpos, info, skel.parents, fps),
                                  mirrored=True, labels=parse_labels(m.name)))
        return cls(name, skel, info, fps, clips)

    @classmethod
    def load(cls, name: str, folder: str | os.PathLike, *, mirror: bool = False,
             on_error: str = "raise", **detect_kwargs) -> CharacterData:
        """Read a folder of BVH clips of one character (see `load_folder` for on_error)."""
        motions = load_folder(Path(folder), on_error=on_error)
        try:
            data = cls.from_motions(name, list(motions), mirror=mirror, **detect_kwargs)
        except SkeletonError as exc:
            raise SkeletonError(f"{folder}: {exc}") from None
        data.errors = list(getattr(motions, "errors", []))
        return data

    def units(self) -> str:
        heights = np.concatenate([c.positions[:, self.info.root, self.info.up_axis] for c in self.clips])
        return guess_units(float(np.median(heights)))
