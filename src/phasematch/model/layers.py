"""The per-character layers of the VQ-PAE: the encoder (latent, timing, raw amplitude)
and the decoder (re-synthesised latent -> motion), and their small parts."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from phasematch.model.config import CharacterSpec, VQPAEConfig
from phasematch.model.phase import TWO_PI, manifold_curve, phase_from_signal, window_times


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
