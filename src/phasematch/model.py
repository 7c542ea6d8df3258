"""VQ-PAE of WalkTheDog: a periodic autoencoder with a vector-quantised amplitude.

One encoder/decoder (and one average-pose network) per character, one codebook
shared by all characters. Read leaf to root: phase maths, small modules, the
shared quantiser, config, then the model.

Shapes: B batch, C input channels (3 per joint, local joint velocities),
T window frames, L latent channels, K codebook entries, F spectrum bins.

Conventions (see DESIGN.md section 2 and the supplement, equation 1):
- Window time t_i = (i - T//2) / fps, so the pivot frame sits at t = 0 and the
  window spans -0.5 s..+0.5 s for a 1 s window.
- Phase phi is in cycles, in [0, 1), and ADVANCES with time:
  y(t) ~ b + a cos(2 pi (phi + f t)). The supplement's literal
  atan2(s_y, s_x) runs backwards in time with this convention, so we use
  phi = atan2(-s_y, s_x) / (2 pi); the decoder re-synthesises with the same sign.
- Frequency f is in Hz, f = min_frequency + softplus(mlp(...)): strictly above
  the floor, with a gradient everywhere (no ReLU dead zone), so it cannot
  collapse to 0 Hz (the reference predicts ~0 Hz on most dog frames).
- Power spectrum: a fixed real DFT as a matrix product (ONNX: plain MatMul),
  DC bin dropped (y is not centred before the DFT, so the DC bin is its offset,
  not timing), normalised to sum 1 so the frequency depends on the spectrum's
  shape, not on the scale of y.

Where this departs from the paper, and why (numbers in the session notes of issue 3):
- The frequency starts from the spectral centroid of y's squared power weighted by
  1/bin^centroid_low_bias: the stride's fundamental outweighs its second harmonic, so
  training begins on the stride, not the step (synthetic trot and gallop: 2x before).
- The decoder re-synthesises the motion AROUND the window's mean: its periodic part is
  centred over time and the input's per-channel mean added back. Without the mean the
  only way to reconstruct a mean velocity is f -> 0 (the reference's collapse).
- share_weight: the Jensen-Shannon divergence between the characters' code-usage
  distributions is added to the loss; without it the dog and the human used disjoint
  entries (0 shared of 32) and a human window had no dog curve to land on.
- speed_weight: a linear map shared by all characters predicts log(1 + root speed in leg
  lengths per second) from |A|, so the amplitude space is ordered by speed alike for
  every body (human walks played as idle dogs before).
- advance_weight (off by default, see the field): training also encodes the window
  advance_seconds later and penalises the circular error between its phase and phi + f dt
  (database_builder.train). The reconstruction alone fixes f only loosely inside a 1 s
  window: synthetic quadruped gaits drift to 2x their stride, biped walks settle 16% low.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

TWO_PI = 2.0 * math.pi


# -----------------------------------------------------------------------------
# phase maths (plain functions, ONNX-exportable)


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


# -----------------------------------------------------------------------------
# small modules


def mlp(n_in: int, n_hidden: int, n_out: int, n_layers: int, slope: float) -> nn.Sequential:
    """n_layers Linear layers, LeakyReLU(slope) between them, none after the last."""
    sizes = [n_in] + [n_hidden] * (n_layers - 1) + [n_out]
    layers: list[nn.Module] = []
    for i in range(n_layers):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < n_layers - 1:
            layers.append(nn.LeakyReLU(slope))
    return nn.Sequential(*layers)


def centre_time(x: torch.Tensor) -> torch.Tensor:
    """Subtract the per-channel mean over time (a layer norm without scaling). (B, C, T)."""
    return x - x.mean(dim=-1, keepdim=True)


class PowerSpectrum(nn.Module):
    """Normalised power spectrum of a real signal by a fixed DFT matrix (no torch.fft).

    Bins k = 1..T//2 (DC dropped), bin k is k * fps / T Hz. Output sums to 1 per row.
    """

    def __init__(self, n_frames: int):
        super().__init__()
        n = torch.arange(n_frames, dtype=torch.float64)[:, None]  # (T, 1)
        k = torch.arange(1, n_frames // 2 + 1, dtype=torch.float64)[None, :]  # (1, F)
        angle = TWO_PI * n * k / n_frames  # (T, F)
        self.register_buffer("dft_cos", torch.cos(angle).float(), persistent=False)  # (T, F)
        self.register_buffer("dft_sin", torch.sin(angle).float(), persistent=False)  # (T, F)
        self.n_bins = n_frames // 2
        # bin k holds k / T cycles per frame; times fps gives Hz
        self.register_buffer("bin_cycles", (k[0] / n_frames).float(), persistent=False)  # (F,)

    def power(self, y: torch.Tensor) -> torch.Tensor:
        """Unnormalised power over the last axis: (..., T) -> (..., F)."""
        re = y @ self.dft_cos  # (..., F)
        im = y @ self.dft_sin  # (..., F)
        return re * re + im * im  # (..., F)

    def forward(self, y: torch.Tensor) -> torch.Tensor:
        power = self.power(y)  # (B, F)
        return power / (power.sum(dim=-1, keepdim=True) + 1e-8)  # (B, F)


class Encoder(nn.Module):
    """Per-character encoder: latent, timing (phase, frequency) and raw amplitude."""

    def __init__(self, config: VQPAEConfig, spec: CharacterSpec):
        super().__init__()
        c, l, k = spec.n_channels, config.latent_channels, config.kernel_size
        n_frames = spec.window_frames(config.window_seconds)
        self.least_squares = config.phase_least_squares
        self.conv1 = nn.Conv1d(c, c // 3, k, padding=k // 2)
        self.conv2 = nn.Conv1d(c // 3, l, k, padding=k // 2)
        # timing branch
        self.phase_conv = nn.Conv1d(l, 1, k, padding=k // 2)
        self.spectrum = PowerSpectrum(n_frames)
        nb = self.spectrum.n_bins
        self.freq_mlp = mlp(nb, nb, 1, config.freq_mlp_layers, config.leaky_slope)
        self.min_frequency = config.min_frequency
        self.frequency_source = config.frequency_source
        self.frequency_range = config.frequency_range
        bins = torch.arange(1, nb + 1, dtype=torch.float32)  # (F,)
        self.register_buffer("bin_weight", bins ** config.centroid_low_bias, persistent=False)
        with torch.no_grad():  # start as the plain spectral centroid (a residual of 0)
            last = self.freq_mlp[-1]
            last.weight.mul_(0.1)
            last.bias.zero_()
        self.fps = spec.fps
        # amplitude branch
        self.amp_mlp = mlp(l, 2 * l, 2 * l, config.amp_mlp_layers, config.leaky_slope)
        self.register_buffer("t", window_times(n_frames, spec.fps), persistent=False)  # (T,)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        h = F.elu(centre_time(self.conv1(x)))  # (B, C/3, T)
        # ELU after the second centring too (as the reference does): the time average
        # of a centred latent would be identically 0 and the amplitude MLP blind.
        latent = F.elu(centre_time(self.conv2(h)))  # (B, L, T)
        y = self.phase_conv(latent)[:, 0, :]  # (B, T)
        power = self.spectrum(y)  # (B, F), sums to 1
        # The MLP corrects the spectrum's centroid rather than inventing a frequency from
        # nothing: training starts from a sensible estimate and f cannot collapse to 0.
        # squared: the centroid follows the peak, not the tail; divided by bin^p: a stride's
        # fundamental outweighs its second harmonic (left/right steps), so training starts
        # on the stride frequency rather than the step frequency
        if self.frequency_source == "hidden":
            # the first layer's channels, summed: many joints, so the stride's fundamental
            # stays visible where the single learned y keeps only the step (human walks)
            source = self.spectrum.power(h).sum(dim=1)  # (B, F)
            source = source / (source.sum(dim=-1, keepdim=True) + 1e-8)  # (B, F)
        else:
            source = power
        peaked = source * source / self.bin_weight  # (B, F)
        peaked = peaked / (peaked.sum(dim=-1, keepdim=True) + 1e-12)  # (B, F)
        centroid = (peaked * self.spectrum.bin_cycles).sum(dim=-1) * self.fps  # (B,) Hz
        raw_f = self.freq_mlp(power)[:, 0]  # (B,)
        if self.frequency_range > 1.0:
            # a bounded correction (x/÷ frequency_range < 2): it cannot jump an octave
            ratio = torch.exp(math.log(self.frequency_range) * torch.tanh(raw_f))  # (B,)
            freq = self.min_frequency + F.softplus(centroid * ratio - self.min_frequency, beta=4.0)
        else:
            excess = centroid - self.min_frequency + raw_f  # (B,)
            freq = self.min_frequency + F.softplus(excess, beta=4.0)  # (B,) Hz, > min_frequency
        phase = phase_from_signal(y, freq, self.t, self.least_squares)  # (B,) cycles
        offset = latent.mean(dim=-1)  # (B, L)
        raw_amplitude = self.amp_mlp(offset)  # (B, 2L)
        return {
            "latent": latent,
            "signal": y,
            "frequency": freq,
            "phase": phase,
            "raw_amplitude": raw_amplitude,
        }


class Decoder(nn.Module):
    """Per-character decoder: re-synthesised latent (constant A, f) -> two convolutions."""

    def __init__(self, config: VQPAEConfig, spec: CharacterSpec):
        super().__init__()
        c, l, k = spec.n_channels, config.latent_channels, config.kernel_size
        self.conv1 = nn.Conv1d(l, c // 3, k, padding=k // 2)
        self.conv2 = nn.Conv1d(c // 3, c, k, padding=k // 2)
        n_frames = spec.window_frames(config.window_seconds)
        self.register_buffer("t", window_times(n_frames, spec.fps), persistent=False)  # (T,)

    def forward(
        self, amplitude: torch.Tensor, phase: torch.Tensor, freq: torch.Tensor,
        mean: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """mean: (B, C) the input window's per-channel mean over time, added back.

        The periodic path is centred over time and the window's mean added: the manifold
        explains the motion around the window's mean. Without the mean the only way to
        reconstruct a mean velocity is f -> 0 (the reference's collapse); fed into the
        convolutions instead (DeepPhase's offset B) it carried the shape of the stride, and
        f settled on the step frequency (2x the stride on every synthetic gait).
        """
        z = manifold_curve(amplitude, phase, freq, self.t)  # (B, L, T)
        recon = centre_time(self.conv2(F.elu(self.conv1(z))))  # (B, C, T)
        if mean is not None:
            recon = recon + mean[:, :, None]  # (B, C, T)
        return recon


# -----------------------------------------------------------------------------
# the shared codebook


class VectorQuantizer(nn.Module):
    """Nearest-entry quantiser with straight-through gradients and dead-entry re-init.

    Training-only bookkeeping (not in the checkpoint): per-entry usage counts since
    the last `reinit_unused()`, and a ring buffer of recent raw encoder outputs from
    every character (the forward of whichever character fills it).
    """

    def __init__(self, n_codes: int, dim: int, commitment: float, buffer_size: int):
        super().__init__()
        self.commitment = commitment
        self.codebook = nn.Parameter(torch.empty(n_codes, dim).uniform_(-1 / n_codes, 1 / n_codes))
        self.register_buffer("usage", torch.zeros(n_codes, dtype=torch.long), persistent=False)
        self.register_buffer("recent", torch.zeros(buffer_size, dim), persistent=False)
        self._recent_pos = 0  # next row of `recent` to write
        self._recent_count = 0  # rows of `recent` holding data

    def distances(self, z: torch.Tensor) -> torch.Tensor:
        """Squared distances of z (B, D) to every entry: (B, K)."""
        e = self.codebook  # (K, D)
        return (z * z).sum(-1, keepdim=True) - 2 * z @ e.t() + (e * e).sum(-1)[None, :]

    def quantize(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest codebook entry. z: (B, D) -> entries (B, D), indices (B,). No gradient."""
        code = self.distances(z).argmin(dim=-1)  # (B,)
        return self.codebook[code], code

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z: (B, D) -> straight-through quantised (B, D), code (B,), vq loss ()."""
        e, code = self.quantize(z)  # (B, D), (B,)
        # ||sg(z) - e||^2 moves the codebook, commitment * ||z - sg(e)||^2 the encoder.
        # Squared norms (sum over the 2L dims, mean over the batch), not an element mean:
        # the stronger commitment keeps z near e, so re-initialised entries (copies of
        # recent z) do not jolt the decoder (element mean: recon spikes up to 15x).
        codebook_loss = ((e - z.detach()) ** 2).sum(-1).mean()
        commit_loss = ((z - e.detach()) ** 2).sum(-1).mean()
        loss = codebook_loss + self.commitment * commit_loss
        if self.training:
            self._record(z.detach(), code)
        z_q = z + (e - z).detach()  # (B, D) value of e, gradient of z
        return z_q, code, loss

    def soft_usage(self, z: torch.Tensor, sharpness: float) -> torch.Tensor:
        """Differentiable share of z (B, D) assigned to each entry: a (K,) distribution.

        Soft nearest-entry assignment, softmax(-sharpness * d / mean d): the distance scale
        is the batch's own (detached), so the sharpness does not depend on the latent scale.
        """
        d = self.distances(z)  # (B, K)
        logits = -sharpness * d / (d.detach().mean() + 1e-8)  # (B, K)
        return torch.softmax(logits, dim=-1).mean(dim=0)  # (K,)

    @torch.no_grad()
    def _record(self, z: torch.Tensor, code: torch.Tensor) -> None:
        self.usage.index_add_(0, code, torch.ones_like(code))
        n = self.recent.shape[0]
        z = z[-n:]
        rows = (self._recent_pos + torch.arange(z.shape[0], device=z.device)) % n
        self.recent.index_copy_(0, rows, z.to(self.recent.dtype))
        self._recent_pos = (self._recent_pos + z.shape[0]) % n
        self._recent_count = min(n, self._recent_count + z.shape[0])

    @torch.no_grad()
    def reinit_unused(self, generator: torch.Generator | None = None) -> int:
        """Reset entries unused since the last call to random recent raw encoder outputs.

        Returns how many entries were reset; clears the usage counts. Does nothing (0)
        before any training forward has been recorded. Adam's moments for reset rows
        are left as they are.
        """
        if self._recent_count == 0 or int(self.usage.sum()) == 0:
            return 0
        dead = (self.usage == 0).nonzero()[:, 0]  # (n_dead,)
        if dead.numel() > 0:
            pick = torch.randint(self._recent_count, (dead.numel(),), generator=generator)
            self.codebook[dead] = self.recent[pick.to(self.recent.device)]
        self.usage.zero_()
        return int(dead.numel())


def usage_divergence(usages: list[torch.Tensor]) -> torch.Tensor:
    """Jensen-Shannon divergence of the characters' code-usage distributions (K,) each.

    0 when every character spreads over the same entries in the same proportions. As a
    loss it pulls the characters onto common entries: the shared curves that let a
    human window match a dog segment (without it, training here shared 0 of 32 entries).
    """
    eps = 1e-8
    mix = torch.stack(usages).mean(dim=0)  # (K,)
    kl = [(u * ((u + eps).log() - (mix + eps).log())).sum() for u in usages]
    return torch.stack(kl).mean()


# -----------------------------------------------------------------------------
# config


@dataclass
class CharacterSpec:
    """One character's data sizes. n_channels = 3 * joints (local joint velocities)."""

    name: str
    n_channels: int
    fps: float
    pose_size: int  # 3 * joints (local joint positions of the pivot frame)

    def __post_init__(self):
        if not self.name or "." in self.name:
            raise ValueError(f"character name must be non-empty without '.': {self.name!r}")
        if self.n_channels % 3 != 0 or self.n_channels < 3:
            raise ValueError(f"n_channels must be a positive multiple of 3, got {self.n_channels}")

    def window_frames(self, window_seconds: float = 1.0) -> int:
        """T = round(fps * window_seconds) + 1 (61 at 60 fps, 31 at 30 fps)."""
        return round(self.fps * window_seconds) + 1

    def asdict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CharacterSpec:
        return cls(**_known_fields(cls, d))


@dataclass
class VQPAEConfig:
    """Every size and weight of the VQ-PAE and its training, paper defaults."""

    latent_channels: int = 10  # L
    codebook_size: int = 32  # K, shared by all characters
    kernel_size: int = 23  # all convolutions, odd ('same' padding)
    window_seconds: float = 1.0  # T = round(fps * window_seconds) + 1
    freq_mlp_layers: int = 5  # hidden width = number of spectrum bins
    amp_mlp_layers: int = 5  # hidden width = 2L
    pose_mlp_layers: int = 8  # hidden width = pose_size
    leaky_slope: float = 0.2  # LeakyReLU negative slope in every MLP
    min_frequency: float = 0.5  # Hz, floor of f = min_frequency + softplus(.)
    centroid_low_bias: float = 4.0  # p in the spectral centroid's 1/bin^p weighting (0: none)
    # centroid of: "signal" (y, the paper's) or "hidden" (the first layer's summed spectrum).
    # "hidden" keeps the synthetic quadruped on its stride (3-min run: 100% of steady frames
    # within 10%, "signal": 0%, all at ~2x), but on the real data human walks flip octave
    # (cadence IQR 0.50-1.01, label accuracy 0.80 against 0.85): the default stays "signal".
    frequency_source: str = "signal"
    frequency_range: float = 0.0  # > 1: f = centroid x/÷ at most this (the MLP bounded)
    phase_least_squares: bool = True  # normalised equation 1 (see phase_from_signal)
    commitment: float = 0.25  # VQ commitment weight
    pose_weight: float = 1.0  # weight of the average-pose loss in the total
    # Not in the paper: weight of usage_divergence (code sharing between characters)
    # in the training loss, and the sharpness of the soft assignment it is measured on.
    share_weight: float = 0.1
    share_sharpness: float = 10.0
    # Not in the paper: weight of the speed anchor, a linear map shared by all characters
    # from the per-channel amplitude |A| to log(1 + root speed in leg lengths per second).
    # It orders the amplitude space by speed alike for every body, so a human walk lands
    # near a dog walk rather than near whatever dog motion is most common. 0: off.
    speed_weight: float = 0.1
    # Not in the paper: weight of the phase-advance consistency loss, the circular error
    # between the phase of the window advance_seconds later and phi + f dt (0: off). The
    # reconstruction alone lets f drift: synthetic quadruped gaits to 2x, biped walks 16%
    # low; at 30, 100% and 98% of steady frames within 10%. Off by default: on the real
    # data at 30 the human's f moves to its step rate (median 1.9 Hz) and human -> dog
    # cadence spreads (median 1.25, IQR 0.99-1.98; off: 0.99, 0.97-1.01).
    advance_weight: float = 0.0
    # Not in the paper, off (0): weight of the stride anchor, the squared log ratio of f to
    # the stride rate the feet show around the window's pivot (one hind foot of a
    # quadruped, one foot of a biped; windows whose feet do not step are left out). The
    # reconstruction alone lets f settle on the step rate, twice the stride, where most of
    # the body moves at that rate (human runs); this names the stride as the cycle.
    stride_weight: float = 0.0
    advance_seconds: float = 0.1  # dt; f dt must stay under half a cycle (f < 5 Hz)
    reinit_every: int = 200  # steps between model.reinit_unused_codes() calls
    reinit_buffer: int = 1024  # recent raw amplitudes kept for re-initialisation
    batch_size: int = 32  # per character
    learning_rate: float = 1e-4  # Adam

    def __post_init__(self):
        if self.kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd, got {self.kernel_size}")
        if not self.min_frequency > 0:
            raise ValueError("min_frequency must be positive")
        if self.frequency_source not in ("signal", "hidden"):
            raise ValueError(f"frequency_source must be 'signal' or 'hidden', got {self.frequency_source!r}")

    def asdict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VQPAEConfig:
        return cls(**_known_fields(cls, d))

    def with_overrides(self, items: list[str]) -> VQPAEConfig:
        """FIELD=VALUE strings (the command lines' --set) -> a new config; ValueError names
        the bad item."""
        values = self.asdict()
        for item in items:
            key, sep, text = item.partition("=")
            if not sep or key not in values:
                known = ", ".join(values)
                raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {known}")
            kind = type(values[key])
            try:
                if kind is bool:
                    if text.lower() not in ("true", "false", "1", "0"):
                        raise ValueError(text)
                    values[key] = text.lower() in ("true", "1")
                else:
                    values[key] = kind(text)
            except ValueError:
                raise ValueError(f"--set {item!r}: {key} takes a {kind.__name__}") from None
        return VQPAEConfig(**values)


def _known_fields(cls: type, d: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - names
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields: {sorted(unknown)}")
    return dict(d)


# -----------------------------------------------------------------------------
# the model


class Encoding(NamedTuple):
    """What `VQPAE.encode` returns (and the ONNX encoder exports, in this order)."""

    phase: torch.Tensor  # (B,) cycles in [0, 1)
    frequency: torch.Tensor  # (B,) Hz
    amplitude: torch.Tensor  # (B, L, 2) quantised (A0, A1)
    code: torch.Tensor  # (B,) int64 codebook index
    manifold: torch.Tensor  # (B, L) P of the pivot frame


@dataclass
class VQPAEOutput:
    """What `VQPAE.forward` returns: outputs and losses together."""

    recon: torch.Tensor  # (B, C, T)
    latent: torch.Tensor  # (B, L, T) encoder latent
    signal: torch.Tensor  # (B, T) timing signal y
    phase: torch.Tensor  # (B,)
    frequency: torch.Tensor  # (B,)
    amplitude: torch.Tensor  # (B, L, 2) quantised, straight-through
    raw_amplitude: torch.Tensor  # (B, 2L) before quantisation
    code: torch.Tensor  # (B,)
    manifold: torch.Tensor  # (B, L) P
    avg_pose: torch.Tensor  # (B, pose_size) average-pose prediction from P
    recon_loss: torch.Tensor  # ()
    vq_loss: torch.Tensor  # ()
    pose_loss: torch.Tensor | None  # () when pose is given
    speed_loss: torch.Tensor | None  # () when speed is given (and the anchor is on)
    loss: torch.Tensor  # () recon + vq (+ pose_weight * pose)


class VQPAE(nn.Module):
    """Per-character encoders, decoders and average-pose MLPs around one shared codebook."""

    def __init__(self, config: VQPAEConfig, characters: list[CharacterSpec]):
        super().__init__()
        names = [c.name for c in characters]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"need at least one character, names unique: {names}")
        self.config = config
        self.characters = {c.name: c for c in characters}
        L = config.latent_channels
        self.encoders = nn.ModuleDict({c.name: Encoder(config, c) for c in characters})
        self.decoders = nn.ModuleDict({c.name: Decoder(config, c) for c in characters})
        self.avg_pose = nn.ModuleDict(
            {
                c.name: mlp(L, c.pose_size, c.pose_size, config.pose_mlp_layers, config.leaky_slope)
                for c in characters
            }
        )
        self.quantizer = VectorQuantizer(
            config.codebook_size, 2 * L, config.commitment, config.reinit_buffer
        )
        self.speed_head = nn.Linear(L, 1) if config.speed_weight > 0 else None  # shared

    @property
    def codebook(self) -> torch.Tensor:
        return self.quantizer.codebook  # (K, 2L)

    def window_frames(self, character: str) -> int:
        return self.characters[character].window_frames(self.config.window_seconds)

    def _check_input(self, x: torch.Tensor, character: str) -> None:
        if torch.onnx.is_in_onnx_export() or torch.jit.is_tracing():
            return
        spec = self.characters[character]
        want = (spec.n_channels, self.window_frames(character))
        if x.dim() != 3 or tuple(x.shape[1:]) != want:
            raise ValueError(
                f"{character}: expected (B, {want[0]}, {want[1]}), got {tuple(x.shape)}"
            )

    def encode(self, x: torch.Tensor, character: str) -> Encoding:
        """x: (B, C, T) normalised local joint velocities -> phase, f, A, code, P."""
        self._check_input(x, character)
        enc = self.encoders[character](x)
        B, L = x.shape[0], self.config.latent_channels
        e, code = self.quantizer.quantize(enc["raw_amplitude"])  # (B, 2L), (B,)
        amplitude = e.view(B, L, 2)  # (B, L, 2)
        P = manifold_point(amplitude, enc["phase"])  # (B, L)
        return Encoding(enc["phase"], enc["frequency"], amplitude, code, P)

    def forward(
        self, x: torch.Tensor, character: str, pose: torch.Tensor | None = None,
        speed: torch.Tensor | None = None,
    ) -> VQPAEOutput:
        """x: (B, C, T); pose: (B, pose_size) normalised pivot-frame joint positions;
        speed: (B,) log(1 + root speed in leg lengths per second) (the speed anchor)."""
        self._check_input(x, character)
        enc = self.encoders[character](x)
        B, L = x.shape[0], self.config.latent_channels
        z_q, code, vq_loss = self.quantizer(enc["raw_amplitude"])  # (B, 2L), (B,), ()
        amplitude = z_q.view(B, L, 2)  # (B, L, 2)
        P = manifold_point(amplitude, enc["phase"])  # (B, L)
        recon = self.decoders[character](amplitude, enc["phase"], enc["frequency"],
                                         x.mean(dim=-1))  # (B, C, T)
        # P.detach(): the average-pose network reads the manifold, it does not shape it
        avg_pose = self.avg_pose[character](P.detach())  # (B, pose_size)
        recon_loss = F.mse_loss(recon, x)
        loss = recon_loss + vq_loss
        pose_loss = None
        if pose is not None:
            pose_loss = F.mse_loss(avg_pose, pose)
            loss = loss + self.config.pose_weight * pose_loss
        speed_loss = None
        if speed is not None and self.speed_head is not None:
            # |A| per latent channel: unchanged by a shift of phase (A rotates, |A| stays)
            predicted = self.speed_head(amplitude.norm(dim=-1))[:, 0]  # (B,)
            speed_loss = F.mse_loss(predicted, speed)
            loss = loss + self.config.speed_weight * speed_loss
        return VQPAEOutput(
            recon=recon,
            latent=enc["latent"],
            signal=enc["signal"],
            phase=enc["phase"],
            frequency=enc["frequency"],
            amplitude=amplitude,
            raw_amplitude=enc["raw_amplitude"],
            code=code,
            manifold=P,
            avg_pose=avg_pose,
            recon_loss=recon_loss,
            vq_loss=vq_loss,
            pose_loss=pose_loss,
            speed_loss=speed_loss,
            loss=loss,
        )

    def reinit_unused_codes(self, generator: torch.Generator | None = None) -> int:
        """Call every `config.reinit_every` steps; returns how many entries were reset."""
        return self.quantizer.reinit_unused(generator)

    def encoder_for(self, character: str) -> nn.Module:
        """A module whose forward(x) returns the `Encoding` tuple: what the exporter exports."""
        return _EncodeOne(self, character)

    # checkpoints are plain dicts (nanoGPT style); a training loop adds optimizer, step, ...
    def checkpoint_dict(self) -> dict[str, Any]:
        return {
            "model_config": self.config.asdict(),
            "characters": [c.asdict() for c in self.characters.values()],
            "model": self.state_dict(),
        }

    @classmethod
    def from_checkpoint_dict(cls, checkpoint: dict[str, Any]) -> VQPAE:
        # checkpoints from before a field existed ran without it (the anchor off)
        config = VQPAEConfig.from_dict({"speed_weight": 0.0, **checkpoint["model_config"]})
        characters = [CharacterSpec.from_dict(c) for c in checkpoint["characters"]]
        model = cls(config, characters)
        model.load_state_dict(checkpoint["model"])
        return model


class _EncodeOne(nn.Module):
    def __init__(self, model: VQPAE, character: str):
        super().__init__()
        self.model = model
        self.character = character

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model.encode(x, self.character))
