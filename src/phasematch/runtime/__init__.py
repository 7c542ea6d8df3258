"""The torch-free runtime of an ONNX export: its folder layout here, onnxruntime sessions in
`sessions`, the loaded folder in `loaded`. The exporter writes what this package reads;
it never imports the exporter (the exporter imports it, to check what it wrote).

An export folder (`phasematch export CKPT --out DIR`, see `exporter.export`):

    DIR/export.json              what is where: inputs, outputs, opset, source SHA-256, parity
    DIR/codebook.npy             the shared codebook (K, 2L) float32, row k = entry k
    DIR/<character>/encoder.onnx raw local joint velocities (B, C, T) -> phase, frequency,
                                 amplitude, code, manifold (normalisation inside the graph)
    DIR/<character>/avgpose.onnx manifold point (B, L) -> de-normalised local joint
                                 positions (B, 3J) (pose normalisation inside the graph)

This module imports nothing (the command line's --help reads it); `sessions` and `loaded`
import numpy and onnxruntime, never torch: the server runs on them.
"""

from __future__ import annotations

EXPORT_FORMAT = "phasematch-export/1"
MANIFEST = "export.json"
CODEBOOK = "codebook.npy"
ENCODER_FILE = "encoder.onnx"
AVGPOSE_FILE = "avgpose.onnx"

ENCODER_INPUT = "velocities"
# The encoder's outputs, in order: also a bundle's per-frame embedding arrays
# (databases/<name>/embedding/<output>.npy).
ENCODER_OUTPUTS = ("phase", "frequency", "amplitude", "code", "manifold")
AVGPOSE_INPUT = "manifold"
AVGPOSE_OUTPUT = "pose"


class ExportError(RuntimeError):
    """The export (or loading an export) cannot proceed; the message says why."""


__all__ = [
    "AVGPOSE_FILE", "AVGPOSE_INPUT", "AVGPOSE_OUTPUT", "CODEBOOK", "ENCODER_FILE",
    "ENCODER_INPUT", "ENCODER_OUTPUTS", "EXPORT_FORMAT", "MANIFEST", "ExportError",
]
