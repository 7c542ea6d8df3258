"""ONNX export of a trained VQ-PAE, and the torch-free runtime that serves it.

`phasematch export CKPT --out DIR` writes (see `export.export_checkpoint`):

    DIR/export.json              what is where: inputs, outputs, opset, source SHA-256, parity
    DIR/codebook.npy             the shared codebook (K, 2L) float32, row k = entry k
    DIR/<character>/encoder.onnx raw local joint velocities (B, C, T) -> phase, frequency,
                                 amplitude, code, manifold (normalisation inside the graph)
    DIR/<character>/avgpose.onnx manifold point (B, L) -> de-normalised local joint
                                 positions (B, 3J) (pose normalisation inside the graph)

This package's `__init__` and `runtime` import numpy (and onnxruntime, lazily) only:
the server imports `phasematch.exporter.runtime` without torch. Everything that needs
torch or onnx (`graphs`, `export`, `parity`) is imported where it is used.
"""

from __future__ import annotations

EXPORT_FORMAT = "phasematch-export/1"
MANIFEST = "export.json"
CODEBOOK = "codebook.npy"
ENCODER_FILE = "encoder.onnx"
AVGPOSE_FILE = "avgpose.onnx"

ENCODER_INPUT = "velocities"
ENCODER_OUTPUTS = ("phase", "frequency", "amplitude", "code", "manifold")
AVGPOSE_INPUT = "manifold"
AVGPOSE_OUTPUT = "pose"

MIN_OPSET = 17


class ExportError(RuntimeError):
    """The export (or loading an export) cannot proceed; the message says why."""


__all__ = [
    "AVGPOSE_FILE", "AVGPOSE_INPUT", "AVGPOSE_OUTPUT", "CODEBOOK", "ENCODER_FILE",
    "ENCODER_INPUT", "ENCODER_OUTPUTS", "EXPORT_FORMAT", "MANIFEST", "MIN_OPSET", "ExportError",
]
