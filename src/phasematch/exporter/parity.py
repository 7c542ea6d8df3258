"""Exported graphs (onnxruntime) against the checkpoint's model (torch) on the same windows."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from phasematch.exporter.source import build_model, load_export_checkpoint
from phasematch.phase import circular_difference
from phasematch.runtime import ExportError
from phasematch.runtime.loaded import avgpose_path, encoder_path
from phasematch.runtime.sessions import OnnxAvgPose, OnnxEncoder

# the acceptance bounds
TOLERANCES = {
    "frequency_rel": 1e-4,  # max |f_onnx / f_torch - 1|
    "phase_cycles": 1e-4,  # max circular |phi_onnx - phi_torch|, cycles
    "code_agreement": 0.999,  # min fraction of windows with the same codebook index
    "manifold_abs": 1e-4,  # max |P_onnx - P_torch| over windows with the same code
    "pose_rel": 1e-4,  # max |pose_onnx - pose_torch| / pose std, same P given to both
}


def _torch_reference(model, name: str, raw: np.ndarray, mean: np.ndarray, std: np.ndarray,
                     pose_mean: np.ndarray, pose_std: np.ndarray, batch: int,
                     dtype=None) -> dict[str, np.ndarray]:
    import torch  # lazy: the exporter's modules import without torch (see export.max_opset)

    dtype = dtype or torch.float32
    out: dict[str, list[np.ndarray]] = {}
    m = torch.from_numpy(mean.astype(np.float32))[:, None].to(dtype)
    s = torch.from_numpy(std.astype(np.float32))[:, None].to(dtype)
    pm = torch.from_numpy(pose_mean.astype(np.float32)).to(dtype)
    ps = torch.from_numpy(pose_std.astype(np.float32)).to(dtype)
    with torch.no_grad():
        for i in range(0, len(raw), batch):
            x = (torch.from_numpy(raw[i:i + batch]).to(dtype) - m) / s
            enc = model.encode(x, name)
            parts = enc._asdict()
            parts["pose"] = model.avg_pose[name](enc.manifold) * ps + pm
            for k, v in parts.items():
                out.setdefault(k, []).append(v.numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def _onnx_outputs(export_dir: Path, name: str, raw: np.ndarray, torch_manifold: np.ndarray,
                  threads: int, batch: int) -> dict[str, np.ndarray]:
    enc = OnnxEncoder(encoder_path(export_dir, name), threads=threads)
    pose = OnnxAvgPose(avgpose_path(export_dir, name), threads=threads)
    out: dict[str, list[np.ndarray]] = {}
    for i in range(0, len(raw), batch):
        for k, v in enc.encode(raw[i:i + batch]).items():
            out.setdefault(k, []).append(v)
        # the same P for both sides: the pose check is of the avgpose graph alone
        out.setdefault("pose", []).append(pose.predict(torch_manifold[i:i + batch]))
    return {k: np.concatenate(v) for k, v in out.items()}


def _per_window(diff: np.ndarray) -> np.ndarray:
    """(B, ...) absolute differences -> (B,) the largest of each window."""
    return diff.reshape(len(diff), -1).max(axis=1) if diff.size else np.zeros(len(diff))


def compare(torch_out: dict[str, np.ndarray], onnx_out: dict[str, np.ndarray],
            pose_std: np.ndarray, tolerances: dict[str, float] | None = None,
            torch64_out: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """The parity numbers of one character, from both sides' outputs.

    With torch64_out (the same model in float64), a window's phase, frequency and P
    error is its distance to the NEARER of torch float32 and torch float64: where the
    phase is ill-conditioned (a nearly still window, whose timing signal barely
    oscillates) torch's own float32 result is itself ~1e-4 cycles off the float64 one,
    and onnxruntime may round the other way. The *_vs_float32 numbers are the plain
    differences to torch float32.
    """
    tol = {**TOLERANCES, **(tolerances or {})}
    n = len(torch_out["phase"])
    refs = [torch_out] + ([torch64_out] if torch64_out is not None else [])
    same = onnx_out["code"] == torch_out["code"]

    def errors(key: str, fn) -> tuple[np.ndarray, np.ndarray]:
        each = [_per_window(fn(onnx_out[key].astype(np.float64), r[key].astype(np.float64)))
                for r in refs]
        return np.minimum.reduce(each), each[0]

    f_err, f32 = errors("frequency", lambda o, t: np.abs(o / t - 1.0))
    p_err, p32 = errors("phase", lambda o, t: np.abs(circular_difference(o, t)))
    m_err, m32 = errors("manifold", lambda o, t: np.abs(o - t))
    a_err, _ = errors("amplitude", lambda o, t: np.abs(o - t))
    dpose = _per_window(np.abs(onnx_out["pose"].astype(np.float64) - torch_out["pose"])
                        / pose_std.astype(np.float64))

    def mx(a: np.ndarray) -> float:
        return float(a.max()) if a.size else 0.0

    r = {
        "windows": n,
        "frequency_rel_max": mx(f_err),
        "phase_max_cycles": mx(p_err),
        "code_agreement": float(same.mean()) if n else 1.0,
        "code_mismatches": int((~same).sum()),
        "manifold_max_abs": mx(m_err[same]),
        "amplitude_max_abs": mx(a_err[same]),
        "pose_max_rel": mx(dpose),
        "frequency_rel_max_vs_float32": mx(f32),
        "phase_max_cycles_vs_float32": mx(p32),
        "manifold_max_abs_vs_float32": mx(m32[same]),
        "reference": "torch float32 or float64, the nearer" if len(refs) > 1 else "torch float32",
        "finite": bool(all(np.isfinite(onnx_out[k]).all()
                           for k in ("phase", "frequency", "manifold", "pose"))),
    }
    failures = []
    if n == 0:
        failures.append("no windows")
    if not r["finite"]:
        failures.append("non-finite outputs")
    if not r["frequency_rel_max"] <= tol["frequency_rel"]:
        failures.append(f"frequency rel {r['frequency_rel_max']:.2e} > {tol['frequency_rel']:g}")
    if not r["phase_max_cycles"] <= tol["phase_cycles"]:
        failures.append(f"phase {r['phase_max_cycles']:.2e} > {tol['phase_cycles']:g} cycles")
    if not r["code_agreement"] >= tol["code_agreement"]:
        failures.append(f"code agreement {r['code_agreement']:.4f} < {tol['code_agreement']:g}")
    if not r["manifold_max_abs"] <= tol["manifold_abs"]:
        failures.append(f"P {r['manifold_max_abs']:.2e} > {tol['manifold_abs']:g}")
    if not r["pose_max_rel"] <= tol["pose_rel"]:
        failures.append(f"pose {r['pose_max_rel']:.2e} > {tol['pose_rel']:g}")
    r["failures"] = failures
    r["passed"] = not failures
    return r


def parity_report(ckpt: dict | str | os.PathLike, export_dir: str | os.PathLike,
                  windows_by_character: dict[str, np.ndarray], *, threads: int = 1,
                  batch: int = 256, tolerances: dict[str, float] | None = None,
                  float64_reference: bool = True) -> dict[str, Any]:
    """onnxruntime on the exported files against torch on the checkpoint, per character.

    windows_by_character: RAW (un-normalised) velocity windows (B, C, T), float32; torch
    sees them normalised with the checkpoint's statistics, onnxruntime raw. Returns
    {"passed", "tolerances", "characters": {name: numbers, "passed", "failures"}}:
    frequency relative difference, circular phase difference (cycles), codebook-index
    agreement, P (over windows with the same code) and the average pose (relative to
    the pose std, torch's P fed to both). See `compare` for float64_reference.
    """
    import torch  # lazy: see _torch_reference
    if not isinstance(ckpt, dict):
        ckpt = load_export_checkpoint(ckpt)
    model = build_model(ckpt)
    model64 = build_model(ckpt).double() if float64_reference else None
    export_dir = Path(export_dir)
    tol = {**TOLERANCES, **(tolerances or {})}
    characters = {}
    for name, raw in windows_by_character.items():
        if name not in model.characters:
            raise ExportError(f"parity: the checkpoint has no character {name!r}")
        data = ckpt["character_data"][name]
        raw = np.ascontiguousarray(raw, dtype=np.float32)
        vm, vs = (np.asarray(data["velocity_norm"][k], np.float32) for k in ("mean", "std"))
        pm, ps = (np.asarray(data["pose_norm"][k], np.float32) for k in ("mean", "std"))
        want = _torch_reference(model, name, raw, vm, vs, pm, ps, batch)
        want64 = (_torch_reference(model64, name, raw, vm, vs, pm, ps, batch, torch.float64)
                  if model64 is not None else None)
        got = _onnx_outputs(export_dir, name, raw, want["manifold"], threads, batch)
        characters[name] = compare(want, got, ps, tol, want64)
    return {"passed": all(r["passed"] for r in characters.values()), "tolerances": tol,
            "characters": characters}


def format_line(name: str, r: dict[str, Any]) -> str:
    """One line per character: the numbers and ok / FAIL (with why)."""
    src = f" ({r['source']})" if r.get("source") else ""
    verdict = "ok" if r["passed"] else "FAIL: " + "; ".join(r["failures"])
    vs32 = (f" (vs float32 {r['phase_max_cycles_vs_float32']:.1e})"
            if "phase_max_cycles_vs_float32" in r else "")
    return (f"parity {name}: {r['windows']} windows{src}, frequency rel {r['frequency_rel_max']:.1e}, "
            f"phase {r['phase_max_cycles']:.1e} cycles{vs32}, same code "
            f"{100 * r['code_agreement']:.2f}%, P {r['manifold_max_abs']:.1e}, "
            f"pose {r['pose_max_rel']:.1e} -> {verdict}")
