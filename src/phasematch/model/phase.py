"""Phase maths of the VQ-PAE: plain functions of tensors, ONNX-exportable.

Window times, the phase of a signal at the pivot frame (equation 1), the manifold
curve and point; conventions in the package docstring (`phasematch.model`).
"""

from __future__ import annotations

import math

import torch

TWO_PI = 2.0 * math.pi


def atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Argument of x + iy in (-pi, pi], from torch.atan, division and torch.where only.

    ONNX has no Atan2 op; this exports as Atan/Div/Where. The ratio fed to atan is
    always in [-1, 1] (the smaller of |x|, |y| over the larger), which keeps it exact
    near the axes and keeps gradients finite. atan2(0, 0) = 0. Signed zeros are not
    distinguished: atan2(-0.0, -1) = pi (torch gives -pi).
    """
    x_big = x.abs() >= y.abs()  # |y/x| <= 1 (includes x == y == 0)
    one = torch.ones_like(x)
    # each branch divides by 1 where it is not selected (or x == y == 0): no inf, no NaN grad
    x_safe = torch.where(x_big & (x != 0), x, one)
    y_safe = torch.where(x_big, one, y)
    # |x| >= |y|: atan(y/x), moved to the left half-plane when x < 0
    a = torch.atan(y / x_safe)
    a = torch.where(x < 0, torch.where(y >= 0, a + math.pi, a - math.pi), a)
    # |y| > |x| (so y != 0): +-pi/2 - atan(x/y)
    b = torch.where(y >= 0, math.pi / 2, -math.pi / 2) - torch.atan(x / y_safe)
    return torch.where(x_big, a, b)


def window_times(n_frames: int, fps: float) -> torch.Tensor:
    """t_i = (i - T//2) / fps in seconds; the pivot frame is at t = 0."""
    return (torch.arange(n_frames, dtype=torch.float32) - n_frames // 2) / fps  # (T,)


def phase_from_signal(
    y: torch.Tensor, f: torch.Tensor, t: torch.Tensor, least_squares: bool = True
) -> torch.Tensor:
    """Phase (cycles, [0, 1)) of y at t = 0, given its frequency f (Hz); equation 1.

    y: (B, T), f: (B,), t: (T,). Returns phi with y ~ b + a cos(2 pi (phi + f t)).

    least_squares=True divides s_x and s_y by the energies of their (centred) basis
    functions, which makes phi the exact least-squares fit of b + a cos(2 pi (phi + f t))
    for a symmetric window (odd T), whatever f; the paper's literal sums
    (least_squares=False) are biased when the window does not hold whole cycles.
    """
    w = TWO_PI * f[:, None] * t[None, :]  # (B, T)
    cos, sin = torch.cos(w), torch.sin(w)  # (B, T)
    yc = y - y.mean(dim=-1, keepdim=True)  # (B, T) centred by its mean b
    s_x = (yc * cos).sum(dim=-1)  # (B,)
    s_y = (yc * sin).sum(dim=-1)  # (B,)
    if least_squares:
        cos_c = cos - cos.mean(dim=-1, keepdim=True)  # (B, T)
        s_x = s_x / ((cos_c * cos_c).sum(dim=-1) + 1e-6)  # (B,)
        s_y = s_y / ((sin * sin).sum(dim=-1) + 1e-6)  # (B,)
    phi = atan2(-s_y, s_x) / TWO_PI  # (B,) in (-0.5, 0.5]; minus sign: phase advances
    phi = torch.where(phi < 0, phi + 1.0, phi)  # (B,) in [0, 1]
    return torch.where(phi >= 1.0, phi - 1.0, phi)  # (B,) in [0, 1) (float rounding)


def manifold_curve(
    amplitude: torch.Tensor, phase: torch.Tensor, freq: torch.Tensor, t: torch.Tensor
) -> torch.Tensor:
    """z(t) = A0 cos(2 pi (phi + f t)) + A1 sin(2 pi (phi + f t)) for every t.

    amplitude: (B, L, 2), phase: (B,), freq: (B,), t: (T,). Returns (B, L, T).
    At t = 0 this is the manifold point P(phi).
    """
    angle = TWO_PI * (phase[:, None] + freq[:, None] * t[None, :])  # (B, T)
    a0, a1 = amplitude[..., 0:1], amplitude[..., 1:2]  # (B, L, 1) each
    return a0 * torch.cos(angle)[:, None, :] + a1 * torch.sin(angle)[:, None, :]  # (B, L, T)


def manifold_point(amplitude: torch.Tensor, phase: torch.Tensor) -> torch.Tensor:
    """P = A0 cos(2 pi phi) + A1 sin(2 pi phi). amplitude (B, L, 2), phase (B,) -> (B, L)."""
    angle = TWO_PI * phase[:, None]  # (B, 1)
    return amplitude[..., 0] * torch.cos(angle) + amplitude[..., 1] * torch.sin(angle)  # (B, L)
