"""The torch modules that are traced into ONNX: one encoder graph, one average-pose graph.

The encoder graph runs the trained model's own `VQPAE.encode` (so the maths is the
model's, whatever it becomes) on a shallow copy of the model that holds only this
character's encoder and the shared quantiser: no decoder, no average-pose network.
The character's velocity normalisation is inside the graph, so it takes RAW velocities.

Three optional rewrites (all on by default; see benchmarks/bench_exporter.py for what
each buys) swap a module of the encoder copy for an equivalent one. Each is exact in
real arithmetic (tests check them in float64); the float32 rounding differs a little,
and `parity.parity_report` bounds that difference:
- fold_normalisation: conv1((x - m) / s) == conv(x, W / s) + b(t), where the per-frame
  bias b(t) = b - (sum over the taps that fall inside the window of W m / s). It differs
  from b near the window edges because 'same' padding pads the NORMALISED input with 0.
  Saves the Sub and Div over the whole (B, C, T) input.
- dense_phase_conv: the phase convolution (one output channel) as a product with its
  banded (L*T, T) matrix; onnxruntime's Conv is slow for one output channel.
- conv_phases=(P1, P2): conv1 and conv2 in polyphase form: output frame P*u + r is
  channel (o, r) at step u of a stride-P convolution (C_in -> P*C_out, kernel k + P - 1,
  T/P steps). Nearly the same products, but P times more output channels, which suits
  onnxruntime's blocked (NCHWc) convolution kernels; it uses those for 2-D Conv only
  (so the conv is a 2-D Conv of height 1) and with input channels a multiple of 4
  (so they are zero-padded). P = 1 keeps the plain Conv.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from phasematch.model import VQPAE


def _same_conv(conv: nn.Conv1d) -> bool:
    k = conv.kernel_size[0]
    return (conv.stride == (1,) and conv.dilation == (1,) and conv.groups == 1
            and conv.padding == (k // 2,) and conv.padding_mode == "zeros" and k % 2 == 1)


def _shallow_copy(module: nn.Module) -> nn.Module:
    """A copy sharing parameters and buffers, with its own table of sub-modules."""
    clone = copy.copy(module)
    object.__setattr__(clone, "_modules", dict(module._modules))
    return clone


class FoldedConv1d(nn.Module):
    """conv((x - mean) / std) computed as conv(x, W / std) + per-frame bias (C_out, T)."""

    def __init__(self, conv: nn.Conv1d, mean: torch.Tensor, std: torch.Tensor, n_frames: int):
        super().__init__()
        w, b = _folded(conv, mean, std, n_frames)
        dtype = conv.weight.dtype
        self.register_buffer("weight", w.to(dtype))
        self.register_buffer("bias", b.to(dtype))  # (C_out, T)
        self.padding = conv.padding

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv1d(x, self.weight, None, padding=self.padding) + self.bias


class PolyphaseConv1d(nn.Module):
    """A 'same'-padded conv1d over T frames as a strided 2-D conv with P output phases.

    Output frame P*u + r is output channel (o, r) at step u of a conv with stride P
    whose kernel for phase r is the original one shifted by r (length k + P - 1).
    weight (C_out, C_in, k) and bias (C_out,) or per-frame (C_out, T), float64; the
    buffers are stored in `dtype`.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor, n_frames: int, phases: int,
                 channel_multiple: int = 4, dtype: torch.dtype = torch.float32):
        super().__init__()
        c_out, c_in, k = weight.shape
        P, T, p = phases, n_frames, k // 2
        c_in_pad = -(-c_in // channel_multiple) * channel_multiple
        U = -(-T // P)  # output steps: P*U >= T frames
        K = k + P - 1
        w = torch.zeros(c_out, P, c_in_pad, K, dtype=torch.float64)
        for r in range(P):  # output frame P*u + r reads padded input frames P*u + r + kk
            w[:, r, :c_in, r:r + k] = weight
        self.register_buffer("weight", w.reshape(c_out * P, c_in_pad, 1, K).to(dtype))
        bias = bias.reshape(c_out, -1)  # (C_out, 1) or (C_out, T)
        self.per_frame_bias = bias.shape[1] > 1
        if self.per_frame_bias:  # added after the conv
            self.register_buffer("bias", bias.to(dtype))
        else:  # inside the conv: one bias per output channel (o, r)
            self.register_buffer("bias", bias[:, 0].repeat_interleave(P).to(dtype))
        right = P * (U - 1) + K - p - T  # so that the last step's window fits
        self.pads = (p, right, 0, c_in_pad - c_in)  # F.pad: last dim first
        self.stride = P
        self.c_out, self.P, self.U, self.T = c_out, P, U, T

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(x, self.pads).unsqueeze(2)  # (B, C_in', 1, T + k - 1 + ...)
        channel_bias = None if self.per_frame_bias else self.bias
        y = F.conv2d(x, self.weight, channel_bias, stride=(1, self.stride))  # (B, C_out*P, 1, U)
        y = y.reshape(-1, self.c_out, self.P, self.U).transpose(2, 3)  # (B, C_out, U, P)
        y = y.reshape(-1, self.c_out, self.U * self.P)[:, :, :self.T]
        return y + self.bias if self.per_frame_bias else y


def _folded(conv: nn.Conv1d, mean: torch.Tensor, std: torch.Tensor,
            n_frames: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Weight (C_out, C_in, k) and per-frame bias (C_out, T), float64, of conv((x - m) / s)."""
    w = conv.weight.detach().double()
    s, m = std.double(), mean.double()
    ms = (m / s)[None, :, None].expand(1, -1, n_frames)  # (1, C_in, T)
    edge = F.conv1d(ms, w, None, padding=conv.padding)[0]  # (C_out, T)
    bias = conv.bias.detach().double()[:, None] if conv.bias is not None else 0.0
    return w / s[None, :, None], bias - edge


def _weights(conv: nn.Conv1d) -> tuple[torch.Tensor, torch.Tensor]:
    bias = conv.bias if conv.bias is not None else torch.zeros(conv.out_channels)
    return conv.weight.detach().double(), bias.detach().double()


class DenseConv1d(nn.Module):
    """A 'same'-padded conv1d over a fixed number of frames as one matrix product."""

    def __init__(self, conv: nn.Conv1d, n_frames: int):
        super().__init__()
        if not _same_conv(conv):
            raise ValueError("can only densify a 'same'-padded conv1d")
        c_out, c_in, _ = conv.weight.shape
        eye = torch.eye(c_in * n_frames, dtype=torch.float64).reshape(-1, c_in, n_frames)
        cols = F.conv1d(eye, conv.weight.detach().double(), None, padding=conv.padding)
        dtype = conv.weight.dtype
        self.register_buffer("matrix", cols.reshape(c_in * n_frames, c_out * n_frames).to(dtype))
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(c_out)
        self.register_buffer("bias", bias.to(dtype).repeat_interleave(n_frames))  # (C_out*T,)
        self.c_in, self.c_out, self.n_frames = c_in, c_out, n_frames

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x.reshape(-1, self.c_in * self.n_frames) @ self.matrix + self.bias
        return y.reshape(-1, self.c_out, self.n_frames)


class EncoderGraph(nn.Module):
    """forward(raw velocities (B, C, T)) -> (phase, frequency, amplitude, code, manifold).

    Equal to `model.encode((x - mean) / std, character)`; see `phasematch.model.Encoding`.
    """

    def __init__(self, model: VQPAE, character: str, velocity_mean: np.ndarray,
                 velocity_std: np.ndarray, *, fold_normalisation: bool = True,
                 dense_phase_conv: bool = True, conv_phases: tuple[int, int] = (3, 4)):
        super().__init__()
        spec = model.characters[character]
        T = model.window_frames(character)
        mean = torch.as_tensor(np.asarray(velocity_mean, dtype=np.float32)).reshape(-1)
        std = torch.as_tensor(np.asarray(velocity_std, dtype=np.float32)).reshape(-1)
        if mean.numel() != spec.n_channels or std.numel() != spec.n_channels:
            raise ValueError(f"{character}: velocity normalisation has {mean.numel()} channels, "
                             f"the model {spec.n_channels}")
        if not (std > 0).all():
            raise ValueError(f"{character}: velocity normalisation has a std <= 0")
        enc = _shallow_copy(model.encoders[character])
        p1, p2 = conv_phases
        convs_ok = _same_conv(enc.conv1) and _same_conv(enc.conv2)
        self.fold_normalisation = fold_normalisation and convs_ok
        self.conv_phases = (p1, p2) if convs_ok else (1, 1)
        if self.fold_normalisation:
            w1, b1 = _folded(enc.conv1, mean, std, T)
        else:
            self.register_buffer("mean", mean[:, None])  # (C, 1)
            self.register_buffer("std", std[:, None])  # (C, 1)
            w1, b1 = _weights(enc.conv1)
        dtype = enc.conv1.weight.dtype
        if self.conv_phases[0] > 1:
            enc.conv1 = PolyphaseConv1d(w1, b1, T, self.conv_phases[0], dtype=dtype)
        elif self.fold_normalisation:
            enc.conv1 = FoldedConv1d(enc.conv1, mean, std, T)
        if self.conv_phases[1] > 1:
            enc.conv2 = PolyphaseConv1d(*_weights(enc.conv2), T, self.conv_phases[1], dtype=dtype)
        self.dense_phase_conv = dense_phase_conv and _same_conv(enc.phase_conv)
        if self.dense_phase_conv:
            enc.phase_conv = DenseConv1d(enc.phase_conv, T)
        shell = _shallow_copy(model)
        shell.encoders = nn.ModuleDict({character: enc})
        shell.decoders = nn.ModuleDict()
        shell.avg_pose = nn.ModuleDict()
        self.model = shell
        self.character = character

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        if not self.fold_normalisation:
            x = (x - self.mean) / self.std
        return tuple(self.model.encode(x, self.character))


class AvgPoseGraph(nn.Module):
    """forward(P (B, L)) -> de-normalised local joint positions of the pivot frame (B, 3J)."""

    def __init__(self, model: VQPAE, character: str, pose_mean: np.ndarray, pose_std: np.ndarray):
        super().__init__()
        self.mlp = model.avg_pose[character]
        size = model.characters[character].pose_size
        mean = torch.as_tensor(np.asarray(pose_mean, dtype=np.float32)).reshape(-1)
        std = torch.as_tensor(np.asarray(pose_std, dtype=np.float32)).reshape(-1)
        if mean.numel() != size or std.numel() != size:
            raise ValueError(f"{character}: pose normalisation has {mean.numel()} values, "
                             f"the model {size}")
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)

    def forward(self, manifold: torch.Tensor) -> torch.Tensor:
        return self.mlp(manifold) * self.std + self.mean
