"""The VQ-PAE's configuration: one character's data sizes and every model and training
size and weight (one dataclass passed to every module, nanoGPT style)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any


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
    # What the average-pose loss's gradient reaches beyond its own network: "none" (it
    # reads P detached), "phase" (the phase, the amplitude detached: where in its cycle
    # each posture lies, so the phase follows the legs) or "all" (phase and amplitude, as
    # the paper's reference implementation trains it).
    pose_gradient: str = "none"
    # Not in the paper: weight of usage_divergence (code sharing between characters)
    # in the training loss, and the sharpness of the soft assignment it is measured on.
    share_weight: float = 0.1
    share_sharpness: float = 10.0
    # Not in the paper: weight of the speed anchor, a linear map shared by all characters
    # from the per-channel amplitude |A| to log(1 + root speed in leg lengths per second).
    # It orders the amplitude space by speed alike for every body, so a human walk lands
    # near a dog walk rather than near whatever dog motion is most common. 0: off.
    speed_weight: float = 0.3
    # Not in the paper: weight of the phase-advance consistency loss, the circular error
    # between the phase of the window advance_seconds later and phi + f dt (0: off). The
    # reconstruction alone lets f drift: synthetic quadruped gaits to 2x, biped walks 16%
    # low; at 30, 100% and 98% of steady frames within 10%. Off by default: on the real
    # data at 30 the human's f moves to its step rate (median 1.9 Hz) and human -> dog
    # cadence spreads (median 1.25, IQR 0.99-1.98; off: 0.99, 0.97-1.01).
    advance_weight: float = 0.0
    # Not in the paper (0 is the paper's loss): weight of the stride anchor, the squared log
    # ratio of f to the stride rate the feet show around the window's pivot (one hind foot
    # of a quadruped, one foot of a biped; windows whose feet do not step are left out).
    # The reconstruction alone lets f settle on the step rate, twice the stride, where most
    # of the body moves at that rate (human runs); this names the stride as the cycle, and
    # the footfalls then follow (docs/benchmarks.md, 2026-12-22).
    stride_weight: float = 1.0
    # Not in the paper: within the stride anchor, the weight of its stillness half, the mean
    # squared amplitude of windows where the whole body stands still (0: off). The
    # reconstruction alone leaves a standing dog 0.42 of a moving one's amplitude (f at its
    # floor), so standing dogs lie where walks do; at 1 it is near zero (0.07-0.09). Alone
    # it also shrinks the human's walks towards the origin, where standing dogs now are;
    # with the speed anchor at 0.3 it does not (docs/benchmarks.md, 2026-12-23).
    still_weight: float = 1.0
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
        if self.pose_gradient not in ("none", "phase", "all"):
            raise ValueError(f"pose_gradient must be 'none', 'phase' or 'all', got {self.pose_gradient!r}")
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
