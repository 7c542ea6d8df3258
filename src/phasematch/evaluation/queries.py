"""Query clips for `phasematch evaluate`: loading held-out BVH clips, and the
ground truth of synthetic clips (query side and database side).

A query clip's labels come from its file name (`dataset-N_{content}_{style}_{id}`: the
content label) or, for a synthetic clip with a `.truth.json` beside it, from its
ground-truth gait per frame; its footfalls and cadence from its own motion.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from phasematch.clients.replay import guess_source, load_source
from phasematch.evaluation.cadence import cadence_track
from phasematch.evaluation.footfalls import clip_footfalls
from phasematch.motion import compute_features, parse_labels, read_bvh
from phasematch.motion.synthetic import GAITS, read_truth


@dataclass
class QueryClip:
    name: str
    path: Path
    character: str
    fps: float
    positions: np.ndarray  # (F, J, 3) global, at the character's fps
    root_speed: np.ndarray  # (F,)
    cadence: list  # footfall frequency per cadence window
    labels: list  # (F,) label per frame (content label or ground-truth gait), None where unknown
    content: str | None  # the file name's content label (dataset-N_... names only)
    truth_phase: np.ndarray | None  # (F,) cycles, ground truth resampled to fps
    steps: dict | None = None  # footfalls.clip_footfalls of the clip's motion
    leg: float = 1.0  # the character's leg length (its body size), units

    @property
    def n_frames(self) -> int:
        return len(self.positions)


def _truth_at(values: list, n: int, fps: float, truth_fps: float) -> list:
    idx = np.clip(np.round(np.arange(n) * truth_fps / fps).astype(int), 0, len(values) - 1)
    return [values[i] for i in idx]


def select_files(folder: Path, max_clips: int | None) -> list[Path]:
    """The folder's BVH files by name; with max_clips, that many spread evenly over the list."""
    files = sorted(folder.glob("*.bvh"))
    if max_clips is not None and 0 < max_clips < len(files):
        pick = np.unique(np.round(np.linspace(0, len(files) - 1, max_clips)).astype(int))
        files = [files[i] for i in pick]
    return files


def load_query(engine, path: Path, source: str | None) -> QueryClip:
    raw = read_bvh(path)
    if source is None:
        source = guess_source(engine, raw)
    ch = engine.character(source)
    if raw.skeleton.names != ch.skeleton.names:
        raise ValueError(f"{path.name}: its skeleton is not {source!r}'s")
    motion = load_source(path, ch.fps)
    positions = motion.global_positions()
    if len(positions) < 2:
        raise ValueError(f"{path.name}: fewer than two frames")
    feats = compute_features(positions, ch.info, ch.skeleton.parents, ch.fps)
    cadence = cadence_track(feats.foot_heights, feats.foot_speeds, ch.fps,
                            size=ch.leg)
    parsed = parse_labels(path.stem)
    content = parsed["content"] if "dataset" in parsed else None
    n = len(positions)
    labels: list = [content] * n
    truth_phase = None
    if path.with_name(path.stem + ".truth.json").exists():
        truth = read_truth(path)
        labels = [None if g == "transition" else g for g in _truth_at(truth["gait"], n, ch.fps, truth["fps"])]
        truth_phase = np.array(_truth_at(truth["phase"], n, ch.fps, truth["fps"]), dtype=np.float64)
    return QueryClip(path.stem, path, source, ch.fps, positions, feats.root_speed, cadence, labels,
                     content, truth_phase, clip_footfalls(feats, ch.info, ch.leg), ch.leg)


class DatabaseTruth:
    """Ground-truth phase and gait of a database's synthetic clips (per clip, lazily)."""

    def __init__(self, db, folders: list[Path]):
        self.db = db
        self._gaits = GAITS
        files = {}
        for folder in folders:
            for p in Path(folder).glob("*.truth.json"):
                files[p.name.removesuffix(".truth.json")] = p
        self._cache: dict[int, tuple | None] = {}
        self.frequency: dict[int, np.ndarray] = {}  # ground-truth Hz per clip frame, once read
        self.files = {i: files.get(c.name.removesuffix("_mirror")) for i, c in enumerate(db.clips)}
        self.available = any(v is not None for v in self.files.values())

    def _clip(self, i: int):
        if i not in self._cache:
            path = self.files.get(i)
            if path is None:
                self._cache[i] = None
            else:
                t = json.loads(path.read_text())
                clip = self.db.clips[i]
                n = clip.frames
                gait = _truth_at(t["gait"], n, clip.fps, t["fps"])
                phase = np.array(_truth_at(t["phase"], n, clip.fps, t["fps"]), dtype=np.float64)
                gait = [None if g == "transition" else g for g in gait]
                self.frequency[i] = np.array(_truth_at(t["frequency"], n, clip.fps, t["fps"]),
                                             dtype=np.float64)
                if clip.mirrored:
                    # The mirror's left leg is the original's right leg (legs[1]): its phase
                    # zero is that leg's strike, phase - offsets[1] of the frame's gait.
                    table = self._gaits.get(t.get("character"), {})
                    shift = np.array([table[g].offsets[1] if g in table else np.nan for g in gait])
                    phase = np.mod(phase - shift, 1.0)
                    gait = [g if np.isfinite(s) else None for g, s in zip(gait, shift)]
                self._cache[i] = (gait, phase)
        return self._cache[i]

    def at(self, clips: np.ndarray, frames: np.ndarray) -> tuple[list, np.ndarray]:
        """Gait labels (None where unknown) and phases (NaN) at played (clip, frame) pairs."""
        gaits, phases = [], np.full(len(clips), np.nan)
        for k, (c, f) in enumerate(zip(clips, frames)):
            entry = self._clip(int(c))
            if entry is None:
                gaits.append(None)
                continue
            g, p = entry
            i = int(np.clip(round(float(f)), 0, len(g) - 1))
            gaits.append(g[i])
            phases[k] = p[i] if g[i] is not None else np.nan
        return gaits, phases

