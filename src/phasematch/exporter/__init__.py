"""ONNX export of a trained VQ-PAE (`export`, `graphs`) and its parity check (`parity`).

`phasematch export CKPT --out DIR` writes an export folder (see `export.export_checkpoint`);
its layout, file names and graph inputs and outputs are the runtime's (`phasematch.runtime`,
re-exported here), which reads it without torch.

This package's `__init__` imports nothing heavy (the command line's --help reads it);
`export` and `parity` import numpy and onnxruntime, and torch and onnx where they are used;
`graphs` needs torch.
"""

from __future__ import annotations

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

MIN_OPSET = 17

__all__ = [
    "AVGPOSE_FILE", "AVGPOSE_INPUT", "AVGPOSE_OUTPUT", "CODEBOOK", "ENCODER_FILE",
    "ENCODER_INPUT", "ENCODER_OUTPUTS", "EXPORT_FORMAT", "MANIFEST", "MIN_OPSET", "ExportError",
]
