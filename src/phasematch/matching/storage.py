"""A database's index on disk: .npy arrays, .faiss indices and matching.json (no pickle).

A database with controls (controls.py) adds controls_{tags,bias,blocked,excluded}.npy and
matching.json's "controls" (tag names, continuing bias); an index without them loads with
none (FrameControls.none), as every bundle from before them.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import faiss
import numpy as np

from .controls import FrameControls
from .cost import MatchConfig, MatchDatabase
from .mode_index import MODES, MatchIndex, ModeIndex
from .policy import DEFAULT_POLICY, SearchPolicy
from .windows import WindowConfig, Windows

__all__ = ["FORMAT_VERSION", "index_load", "index_save"]

# matching.json's "policy" and "calibration" are optional within version 3: older bundles
# load with DEFAULT_POLICY; so are "controls" and a mode's "bias_min", "bias_axis" and
# "side_axis" (none: an index from before the side term entered its vectors searches with it
# as a term of the rows' bias only, exact but slower where it decides).
FORMAT_VERSION = 3

_DB_ARRAYS = ("cycle_vectors", "cycle_frames", "cycle_valid", "fixed_vectors", "fixed_frames",
              "fixed_valid", "frequency", "pose", "clip_starts", "clip_lengths")
_CONTROL_ARRAYS = ("tags", "bias", "blocked", "excluded")
_MODE_ARRAYS = ("mean", "basis", "layout", "frame", "frequency", "edges", "centroids", "keys",
                "radius", "fmin", "fmax")


def index_save(index: MatchIndex, directory: str | Path) -> list[str]:
    """Write the index into directory (no pickle): .npy arrays, .faiss indices,
    matching.json.  Returns the file names written."""
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    db = index.database
    arrays = {
        "cycle_vectors": db.cycle.vectors, "cycle_frames": db.cycle.frames,
        "cycle_valid": db.cycle.valid, "fixed_vectors": db.fixed.vectors,
        "fixed_frames": db.fixed.frames, "fixed_valid": db.fixed.valid,
        "frequency": db.frequency, "pose": db.pose, "clip_starts": db.clip_starts,
        "clip_lengths": db.clip_lengths,
    }
    controls = None
    if not db.controls.is_none():
        arrays.update({f"controls_{key}": getattr(db.controls, key) for key in _CONTROL_ARRAYS})
        controls = {"tag_names": list(db.controls.tag_names),
                    "continuing_bias": db.controls.continuing_bias}
    if any(mi.side_axis for mi in index.modes.values()):  # (the coordinates' phases)
        arrays["side_phase"] = db.side_phase
    files = []
    for name, arr in arrays.items():
        np.save(out / f"{name}.npy", np.ascontiguousarray(arr), allow_pickle=False)
        files.append(f"{name}.npy")
    modes = {}
    for name, mi in index.modes.items():
        faiss.write_index(mi.ivf, str(out / f"{name}.faiss"))
        files.append(f"{name}.faiss")
        for key in _MODE_ARRAYS:
            np.save(out / f"{name}_{key}.npy", getattr(mi, key), allow_pickle=False)
            files.append(f"{name}_{key}.npy")
        modes[name] = {"norm_max": mi.norm_max, "code_error": mi.code_error,
                       "fweight": mi.fweight}
        if mi.bias_axis or mi.bias_min:
            modes[name].update(bias_min=mi.bias_min, bias_axis=mi.bias_axis)
        if mi.side_axis:
            modes[name].update(side_axis=True)
    meta = {
        "format": "phasematch.matching",
        "format_version": FORMAT_VERSION,
        "fps": db.fps,
        "window_config": asdict(db.window_config),
        "match_config": asdict(index.config),
        "modes": modes,
        "policy": index.policy.to_dict(),
        "calibration": index.calibration,
        "files": files,
    }
    if controls is not None:
        meta["controls"] = controls
    (out / "matching.json").write_text(json.dumps(meta, indent=2))
    return files + ["matching.json"]


def index_load(directory: str | Path, *, mmap: bool = False) -> MatchIndex:
    """mmap: map the arrays and the inverted lists instead of reading them (read-only; only
    the pages a search touches become resident: the server's memory and start time)."""
    src = Path(directory)
    meta = json.loads((src / "matching.json").read_text())
    if meta.get("format") != "phasematch.matching":
        raise ValueError(f"{src}: not a phasematch matching index")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{src}: matching index format {meta.get('format_version')}, this "
                         f"phasematch reads {FORMAT_VERSION}: rebuild the bundle's indices "
                         f"with `phasematch reindex` (same model, no training)")

    def load(name: str) -> np.ndarray:
        a = np.load(src / f"{name}.npy", allow_pickle=False, mmap_mode="r" if mmap else None)
        # a plain ndarray view of the map: np.memmap's Python __getitem__ cost about 60 us
        # per server request (the searches index these arrays a few times each)
        return a.view(np.ndarray) if mmap else a

    a = {name: load(name) for name in _DB_ARRAYS}
    controls = None
    if meta.get("controls") is not None:
        c = meta["controls"]
        try:
            controls = FrameControls(tuple(c["tag_names"]),
                                     *(load(f"controls_{key}") for key in _CONTROL_ARRAYS),
                                     continuing_bias=float(c["continuing_bias"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{src / 'matching.json'}: unusable controls ({exc})") from None
    db = MatchDatabase(
        cycle=Windows(a["cycle_vectors"], a["cycle_frames"], a["cycle_valid"], scaled=True),
        fixed=Windows(a["fixed_vectors"], a["fixed_frames"], a["fixed_valid"], scaled=False),
        frequency=a["frequency"], pose=a["pose"], clip_starts=a["clip_starts"],
        clip_lengths=a["clip_lengths"], fps=float(meta["fps"]),
        window_config=WindowConfig(**meta["window_config"]), controls=controls,
    )
    modes = {}
    for name, (scaled, posed) in MODES.items():
        ivf = faiss.read_index(str(src / f"{name}.faiss"), faiss.IO_FLAG_MMAP if mmap else 0)
        arrays = {key: np.load(src / f"{name}_{key}.npy", allow_pickle=False)
                  for key in _MODE_ARRAYS}
        info = meta["modes"][name]
        modes[name] = ModeIndex(scaled=scaled, posed=posed, ivf=ivf,
                                norm_max=float(info["norm_max"]),
                                code_error=float(info["code_error"]),
                                fweight=float(info["fweight"]),
                                bias_min=float(info.get("bias_min", 0.0)),
                                bias_axis=bool(info.get("bias_axis", False)),
                                side_axis=bool(info.get("side_axis", False)),
                                **arrays)
    # a bundle from before calibration: the policy it was built with, today's defaults
    policy = DEFAULT_POLICY
    if meta.get("policy") is not None:
        try:
            policy = SearchPolicy.from_dict(meta["policy"])
        except ValueError as exc:
            raise ValueError(f"{src / 'matching.json'}: {exc}") from None
    config = MatchConfig(**meta["match_config"])
    if any(mi.side_axis for mi in modes.values()):
        side = load("side_phase")
        if side.shape != db.frequency.shape or config.lambda_side <= 0:
            raise ValueError(f"{src}: the index's side coordinates need side_phase.npy of "
                             f"{db.frequency.size} frames and a lambda_side > 0")
        db.with_sides(side, config.lambda_side)
    return MatchIndex(database=db, config=config, modes=modes, policy=policy,
                      calibration=meta.get("calibration"))
