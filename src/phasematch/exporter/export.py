"""Checkpoint -> ONNX export folder (needs torch and onnx; the runtime does not).

    manifest = export_checkpoint("runs/model.pt", "export", parity_windows=windows)

writes into a temporary folder beside `out` and renames it into place at the end, so a
failed export (an error, or a parity check that fails) leaves nothing behind; a
previous export at `out` is replaced only by a complete new one.

torch and onnx are imported where a graph is exported: the builder imports this module
for a reindex too, which exports nothing and runs without them.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime

from phasematch import __version__
from phasematch.bundle import publish, sha256_file, temporary_dir
from phasematch.exporter import MIN_OPSET
from phasematch.exporter.parity import parity_report
from phasematch.exporter.source import build_model, load_export_checkpoint, select_characters
from phasematch.motion import BVHError, CharacterData, SkeletonError, SkeletonInfo, read_bvh
from phasematch.motion.windows import cut_windows, interior_pivots, start_frames, window_frames
from phasematch.runtime import (
    AVGPOSE_FILE,
    AVGPOSE_INPUT,
    AVGPOSE_OUTPUT,
    CODEBOOK,
    ENCODER_FILE,
    ENCODER_INPUT,
    ENCODER_OUTPUTS,
    EXPORT_FORMAT,
    MANIFEST,
    ExportError,
)
from phasematch.runtime.sessions import open_session

# ops that must not appear: ONNX has no Atan2, and DFT / control flow would mean that
# the model's fixed DFT matrix or its branch-free atan2 were not what got exported
FORBIDDEN_OPS = frozenset({"Atan2", "DFT", "STFT", "Loop", "If", "Scan"})

ENCODER_DESCRIPTIONS = {
    ENCODER_INPUT: "raw local joint velocities in units/s (character frame), channel 3*joint+axis,"
                   " frame i at time (i - T//2)/fps: the pivot frame is the middle one; NOT"
                   " normalised (the character's normalisation is inside the graph)",
    "phase": "phase of the pivot frame in cycles, [0, 1)",
    "frequency": "frequency in Hz",
    "amplitude": "quantised amplitude (A0, A1) per latent channel: codebook[code].reshape(L, 2)",
    "code": "index of the nearest entry of the shared codebook",
    "manifold": "manifold point P = A0 cos(2 pi phase) + A1 sin(2 pi phase) of the pivot frame",
}
AVGPOSE_DESCRIPTIONS = {
    AVGPOSE_INPUT: "manifold point P (the encoder's `manifold` output)",
    AVGPOSE_OUTPUT: "average local joint positions of the pivot frame, DE-normalised (the pose"
                    " normalisation is inside the graph): character units, character frame,"
                    " 3*joint+axis",
}

DEFAULT_GRAPH_OPTIONS = {"fold_normalisation": True, "dense_phase_conv": True,
                         "conv_phases": (3, 4)}


class ParityError(ExportError):
    """The exported graphs do not match torch; `report` holds the numbers."""

    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report


# -----------------------------------------------------------------------------
# opset


def max_opset() -> int:
    try:  # lazy, as every torch and onnx import here: reindex imports this module without them
        from torch.onnx._constants import ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET
        return int(ONNX_TORCHSCRIPT_EXPORTER_MAX_OPSET)
    except ImportError:  # a torch without the constant: what 2.x supports
        return 20


def check_opset(opset: int) -> int:
    top = max_opset()
    if not MIN_OPSET <= opset <= top:
        raise ExportError(f"opset {opset} is not supported: need {MIN_OPSET}..{top}")
    return opset


# -----------------------------------------------------------------------------
# one graph


def _export_module(module, example, path: Path, input_name: str, output_names: list[str],
                   opset: int, metadata: dict[str, str], doc: str) -> None:
    import onnx  # lazy: torch and onnx (see max_opset)
    import torch

    dynamic = {input_name: {0: "batch"}, **{n: {0: "batch"} for n in output_names}}
    with warnings.catch_warnings():
        # the TorchScript exporter (dynamo=False) is deprecated; tracing warns about
        # Python-side checks that are skipped under export
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", FutureWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        warnings.filterwarnings("ignore", module=r"torch\.onnx")
        with torch.no_grad():
            torch.onnx.export(module, (example,), str(path), dynamo=False, opset_version=opset,
                              input_names=[input_name], output_names=output_names,
                              dynamic_axes=dynamic, do_constant_folding=True)
    model = onnx.load(str(path))
    model.doc_string = doc
    for key, value in metadata.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(model, str(path))
    check_onnx_file(path, opset)


def check_onnx_file(path: str | os.PathLike, min_opset: int = MIN_OPSET) -> set[str]:
    """onnx.checker (full), the default-domain opset, and no forbidden op. Returns the ops."""
    import onnx  # lazy: onnx (see max_opset)

    model = onnx.load(str(path))
    try:
        onnx.checker.check_model(model, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ExportError(f"{path}: onnx.checker rejects the graph ({exc})") from None
    opset = max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)
    if opset < min_opset:
        raise ExportError(f"{path}: opset {opset} < {min_opset}")
    ops = {n.op_type for n in model.graph.node}
    bad = ops & FORBIDDEN_OPS
    if bad:
        raise ExportError(f"{path}: the graph holds forbidden ops {sorted(bad)}")
    return ops


def _io_spec(path: Path, example_batches: list[np.ndarray],
             descriptions: dict[str, str]) -> dict[str, Any]:
    """Names, shapes ('batch' for the dynamic dim) and dtypes, from running the file."""
    sess = open_session(path, threads=1)
    runs = [sess.run(None, {sess.get_inputs()[0].name: x}) for x in example_batches]

    def shape(arrays: list[np.ndarray]) -> list:
        got = [a.shape for a in arrays]
        if [g[0] for g in got] != [len(x) for x in example_batches] or len({g[1:] for g in got}) > 1:
            raise ExportError(f"{path}: the batch dimension is not dynamic ({got})")
        return ["batch", *map(int, got[0][1:])]

    inp = sess.get_inputs()[0]
    return {
        "inputs": [{"name": inp.name, "shape": shape(example_batches),
                    "dtype": str(example_batches[0].dtype),
                    "description": descriptions.get(inp.name, "")}],
        "outputs": [{"name": o.name, "shape": shape([r[i] for r in runs]),
                     "dtype": str(runs[0][i].dtype), "description": descriptions.get(o.name, "")}
                    for i, o in enumerate(sess.get_outputs())],
    }


def export_encoder(model, character: str, velocity_mean, velocity_std, path: str | os.PathLike,
                   *, opset: int = 17, metadata: dict[str, str] | None = None,
                   **graph_options) -> tuple[Any, list[np.ndarray]]:
    """Write one character's encoder graph (raw velocities in) to `path` and check it.

    graph_options: see `graphs.EncoderGraph`. Returns the traced module and two example
    input batches (raw-scale Gaussian windows of 2 and 3).
    """
    import torch  # lazy: torch, and graphs needs it (see max_opset)

    from phasematch.exporter.graphs import EncoderGraph

    spec = model.characters[character]
    T = model.window_frames(character)
    enc = EncoderGraph(model, character, np.asarray(velocity_mean), np.asarray(velocity_std),
                       **graph_options).eval()
    rng = np.random.default_rng(0)
    mean = np.asarray(velocity_mean, np.float32)[:, None]
    std = np.asarray(velocity_std, np.float32)[:, None]
    ex = [(rng.normal(size=(b, spec.n_channels, T)) * std + mean).astype(np.float32) for b in (2, 3)]
    meta = {"phasematch.format": EXPORT_FORMAT, "phasematch.character": character,
            **(metadata or {})}
    _export_module(enc, torch.from_numpy(ex[0]), Path(path), ENCODER_INPUT, list(ENCODER_OUTPUTS),
                   opset, meta, f"phasematch VQ-PAE encoder of {character}: input "
                   f"{ENCODER_DESCRIPTIONS[ENCODER_INPUT]}")
    return enc, ex


# -----------------------------------------------------------------------------
# the export


def _prepare_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ExportError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MANIFEST).is_file():
        raise ExportError(f"{out}: a non-empty folder that is not an export; "
                          "refusing to replace it")


def export_checkpoint(
    checkpoint: str | os.PathLike,
    out_dir: str | os.PathLike,
    *,
    characters: list[str] | None = None,
    opset: int = 17,
    parity_windows: dict[str, np.ndarray] | None = None,
    parity_sources: dict[str, str] | None = None,
    graph_options: dict[str, Any] | None = None,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Export a training checkpoint to `out_dir`; returns the manifest (export.json).

    parity_windows: raw (B, C, T) windows per character; when given, `parity_report`
    runs on the finished files before they are published, and a failure raises
    ParityError (nothing is written). parity_sources names where they came from.
    graph_options: see `graphs.EncoderGraph` (fold_normalisation, dense_phase_conv,
    conv_phases).
    """
    import onnx  # lazy: torch and onnx, and graphs needs torch (see max_opset)
    import torch

    from phasematch.exporter.graphs import AvgPoseGraph

    log = log or (lambda msg: None)
    checkpoint, out = Path(checkpoint), Path(out_dir)
    check_opset(opset)
    ckpt = load_export_checkpoint(checkpoint)
    names = select_characters(ckpt, characters, str(checkpoint))
    model = build_model(ckpt, str(checkpoint))
    options = {**DEFAULT_GRAPH_OPTIONS, **(graph_options or {})}
    sha = sha256_file(checkpoint)
    _prepare_out(out)
    tmp = temporary_dir(out)
    try:
        codebook = model.codebook.detach().cpu().numpy().astype(np.float32)  # (K, 2L)
        np.save(tmp / CODEBOOK, codebook, allow_pickle=False)
        L = model.config.latent_channels
        entries: dict[str, Any] = {}
        for name in names:
            spec, data = model.characters[name], ckpt["character_data"][name]
            T = model.window_frames(name)
            if int(data["window"]) != T:
                raise ExportError(f"{checkpoint}: {name} window {data['window']} frames in its "
                                  f"data, {T} in the model")
            vnorm, pnorm = data["velocity_norm"], data["pose_norm"]
            (tmp / name).mkdir()
            meta = {"phasematch.format": EXPORT_FORMAT, "phasematch.character": name,
                    "phasematch.checkpoint_sha256": sha}
            enc_path = tmp / name / ENCODER_FILE
            enc, ex = export_encoder(model, name, vnorm["mean"], vnorm["std"], enc_path,
                                     opset=opset, metadata=meta, **options)
            pose = AvgPoseGraph(model, name, np.asarray(pnorm["mean"]), np.asarray(pnorm["std"])).eval()
            pose_path = tmp / name / AVGPOSE_FILE
            px = [np.random.default_rng(0).normal(size=(b, L)).astype(np.float32) for b in (2, 3)]
            _export_module(pose, torch.from_numpy(px[0]), pose_path, AVGPOSE_INPUT,
                           [AVGPOSE_OUTPUT], opset, meta,
                           f"phasematch average pose of {name}: output "
                           f"{AVGPOSE_DESCRIPTIONS[AVGPOSE_OUTPUT]}")
            entries[name] = {
                "fps": float(spec.fps),
                "window": T,
                "channels": spec.n_channels,
                "joints": spec.n_channels // 3,
                "pose_size": spec.pose_size,
                "encoder": {"file": f"{name}/{ENCODER_FILE}", "sha256": sha256_file(enc_path),
                            **_io_spec(enc_path, ex, ENCODER_DESCRIPTIONS),
                            "graph": {"fold_normalisation": enc.fold_normalisation,
                                      "dense_phase_conv": enc.dense_phase_conv,
                                      "conv_phases": list(enc.conv_phases)}},
                "avgpose": {"file": f"{name}/{AVGPOSE_FILE}", "sha256": sha256_file(pose_path),
                            **_io_spec(pose_path, px, AVGPOSE_DESCRIPTIONS)},
                "skeleton": data.get("skeleton"),
                "skeleton_info": data.get("skeleton_info"),
            }
            log(f"{name}: wrote {name}/{ENCODER_FILE} and {name}/{AVGPOSE_FILE}")
        manifest = {
            "format": EXPORT_FORMAT,
            "created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
            "software": {"phasematch": __version__, "torch": torch.__version__,
                         "onnx": onnx.__version__, "onnxruntime": onnxruntime.__version__},
            "source_checkpoint": {"file": checkpoint.name, "sha256": sha,
                                  "format": ckpt.get("format"), "step": ckpt.get("step"),
                                  "epoch": ckpt.get("epoch")},
            "opset": opset,
            "latent_channels": L,
            "codebook": {"file": CODEBOOK, "shape": list(codebook.shape), "dtype": "float32",
                         "description": "shared by all characters; row k reshaped (L, 2) is "
                                        "the amplitude (A0, A1) of code k"},
            "model_config": model.config.asdict(),
            "characters": entries,
            "parity": None,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
        if parity_windows is not None:
            report = parity_report(ckpt, tmp, {n: parity_windows[n] for n in names
                                               if n in parity_windows})
            for n, src in (parity_sources or {}).items():
                if n in report["characters"]:
                    report["characters"][n]["source"] = src
            manifest["parity"] = report
            (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2))
            if not report["passed"]:
                bad = [n for n, r in report["characters"].items() if not r["passed"]]
                raise ParityError(f"parity with torch fails for {', '.join(bad)}; "
                                  f"nothing written to {out}", report)
        publish(tmp, out)
        manifest = json.loads((out / MANIFEST).read_text())  # exactly what was written
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return manifest


# -----------------------------------------------------------------------------
# windows for the parity check


def raw_windows(data: CharacterData, n: int, *, window_seconds: float = 1.0,
                seed: int = 0) -> np.ndarray:
    """Up to n raw (un-normalised) velocity windows (n, C, T) float32 of a CharacterData,
    at random interior pivots (the whole window inside its clip)."""
    rows = np.concatenate([c.features.velocities.reshape(c.features.n_frames, -1)
                           for c in data.clips]).astype(np.float32)  # (N, C) units/s
    lengths = np.array([c.features.n_frames for c in data.clips], dtype=np.int64)
    starts, T = start_frames(lengths), window_frames(data.fps, window_seconds)
    pivots = interior_pivots(starts, lengths, T)
    rng = np.random.default_rng(seed)
    pick = rng.choice(pivots, size=min(n, len(pivots)), replace=False)
    return cut_windows(rows, starts, lengths, np.sort(pick), T)


def windows_from_folder(ckpt: dict, character: str, folder: str | os.PathLike, n: int = 1000,
                        *, seed: int = 0, max_clips: int = 32) -> np.ndarray:
    """Raw windows of a character from (a spread of) its BVH folder, read with the
    checkpoint's skeleton detection; ExportError when the folder does not fit."""
    folder = Path(folder)
    files = sorted(folder.glob("*.bvh"))
    if not files:
        raise ExportError(f"{folder}: no .bvh files")
    data_ck = ckpt["character_data"][character]
    window_seconds = float(ckpt["model_config"].get("window_seconds", 1.0))
    T = int(data_ck["window"])
    order = np.random.default_rng(seed).permutation(len(files))[:max_clips]
    info = SkeletonInfo.from_dict(data_ck["skeleton_info"]) if data_ck.get("skeleton_info") else None
    names = (data_ck.get("skeleton") or {}).get("names")
    motions, frames = [], 0
    for i in order:
        try:
            m = read_bvh(files[i])
        except BVHError:
            continue
        if names is not None and list(m.skeleton.names) != list(names):
            raise ExportError(f"{files[i]}: skeleton differs from the checkpoint's {character}")
        if abs(m.fps - float(data_ck["fps"])) > 1e-6:
            raise ExportError(f"{files[i]}: {m.fps:g} fps, the checkpoint's {character} has "
                              f"{float(data_ck['fps']):g}")
        if m.n_frames < T:
            continue
        motions.append(m)
        frames += m.n_frames - (T - 1)
        if frames >= 2 * n:
            break
    if not motions:
        raise ExportError(f"{folder}: no readable clip of at least {T} frames")
    try:
        data = CharacterData.from_motions(character, motions, info=info)
    except (BVHError, SkeletonError) as exc:
        raise ExportError(f"{folder}: {exc}") from None
    return raw_windows(data, n, window_seconds=window_seconds, seed=seed)


def synthetic_windows(ckpt: dict, character: str, n: int = 1000, *, seed: int = 0) -> np.ndarray:
    """Gaussian raw windows with the character's velocity mean and std (no data needed)."""
    data = ckpt["character_data"][character]
    mean = np.asarray(data["velocity_norm"]["mean"], np.float32)[:, None]
    std = np.asarray(data["velocity_norm"]["std"], np.float32)[:, None]
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, mean.shape[0], int(data["window"]))).astype(np.float32)
    return (x * std + mean).astype(np.float32)
