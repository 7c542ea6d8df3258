"""onnxruntime sessions of an export's graphs, with numpy in and out (no torch).

    enc = OnnxEncoder("export/dog/encoder.onnx", threads=1)
    out = enc.encode(raw_velocity_windows)   # (B, C, T) float32, units/s
    out["phase"], out["frequency"], out["amplitude"], out["code"], out["manifold"]
    pose = OnnxAvgPose("export/dog/avgpose.onnx").predict(out["manifold"])  # (B, 3J)
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnxruntime as ort

from phasematch.runtime import ExportError


def session_options(threads: int = 1) -> ort.SessionOptions:
    """One session's options: `threads` intra-op threads, one inter-op, sequential, all
    graph optimisations (onnxruntime picks its blocked convolution kernels at load time)."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3  # errors only
    return opts


def open_session(path: str | os.PathLike, threads: int = 1) -> ort.InferenceSession:
    """A CPU session of one ONNX file; ExportError when it is missing or will not load."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{path}: no such ONNX file")
    try:
        return ort.InferenceSession(str(path), session_options(threads),
                                    providers=["CPUExecutionProvider"])
    except Exception as exc:  # noqa: BLE001 (onnxruntime raises its own exception types)
        raise ExportError(f"{path}: onnxruntime cannot load it ({exc})") from None


def _fixed_dims(shape: list) -> tuple[int | None, ...]:
    return tuple(d if isinstance(d, int) else None for d in shape)


class _Runner:
    def __init__(self, path: str | os.PathLike, threads: int = 1):
        self.path = Path(path)
        self.session = open_session(path, threads)
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise ExportError(f"{path}: expected one input, the graph has {len(inputs)}")
        self.input_name = inputs[0].name
        self.input_dims = _fixed_dims(inputs[0].shape)  # (None, ...) : batch first
        self.output_names = [o.name for o in self.session.get_outputs()]

    def _batch(self, x: np.ndarray, what: str) -> tuple[np.ndarray, bool]:
        x = np.asarray(x)
        single = x.ndim == len(self.input_dims) - 1
        if single:
            x = x[None]
        want = self.input_dims[1:]
        if x.ndim != len(self.input_dims) or tuple(x.shape[1:]) != want:
            shape = ", ".join(["B", *map(str, want)])
            raise ValueError(f"{self.path}: {what} must be ({shape}) or one of them, "
                             f"got {tuple(np.shape(x))}")
        return np.ascontiguousarray(x, dtype=np.float32), single

    def _run(self, x: np.ndarray) -> list[np.ndarray]:
        if x.shape[0] == 0:  # an empty batch: the shapes and dtypes of a batch of one
            one = self.session.run(None, {self.input_name: np.zeros((1, *x.shape[1:]), x.dtype)})
            return [a[:0] for a in one]
        return self.session.run(None, {self.input_name: x})


class OnnxEncoder(_Runner):
    """A character's `encoder.onnx`: raw local joint velocities -> timing, amplitude, P."""

    @property
    def n_channels(self) -> int:
        return int(self.input_dims[1])

    @property
    def n_frames(self) -> int:
        return int(self.input_dims[2])

    def encode(self, windows: np.ndarray) -> dict[str, np.ndarray]:
        """windows: (B, C, T) (or one (C, T)) raw velocities in units/s, float32.

        Returns phase (B,) cycles in [0, 1), frequency (B,) Hz, amplitude (B, L, 2),
        code (B,) int64 codebook index and manifold (B, L), the pivot frame's P; a single
        window gives arrays with a batch of 1.
        """
        x, _ = self._batch(windows, "windows")
        return dict(zip(self.output_names, self._run(x), strict=True))


class OnnxAvgPose(_Runner):
    """A character's `avgpose.onnx`: manifold point P (B, L) -> local joint positions."""

    @property
    def latent_channels(self) -> int:
        return int(self.input_dims[1])

    def predict(self, manifold: np.ndarray) -> np.ndarray:
        """P (B, L) (or one (L,)) -> (B, 3J) de-normalised local joint positions of the
        pivot frame, in the character's units, joint-major (x, y, z of joint 0 first),
        in the character frame (root on the ground, facing along the second horizontal axis)."""
        x, _ = self._batch(manifold, "manifold points")
        return self._run(x)[0]


__all__ = ["OnnxAvgPose", "OnnxEncoder", "open_session", "session_options"]
