"""The VQ-PAE: per-character encoders, decoders and average-pose networks around one
shared codebook; encode, forward (outputs and losses together), checkpoint dicts."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from phasematch.model.config import CharacterSpec, VQPAEConfig
from phasematch.model.layers import Decoder, Encoder, mlp
from phasematch.model.phase import manifold_point
from phasematch.model.quantizer import VectorQuantizer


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
        # Which codebook entries each character may quantise to (row: character, in order):
        # all by default (restrict_codes).
        self._order = {name: i for i, name in enumerate(names)}
        self.register_buffer("code_mask", torch.ones(len(names), config.codebook_size,
                                                     dtype=torch.bool))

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
        e, code = self.quantizer.quantize(enc["raw_amplitude"], self._penalty(character))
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
        z_q, code, vq_loss = self.quantizer(enc["raw_amplitude"], self._penalty(character))
        amplitude = z_q.view(B, L, 2)  # (B, L, 2)
        P = manifold_point(amplitude, enc["phase"])  # (B, L)
        recon = self.decoders[character](amplitude, enc["phase"], enc["frequency"],
                                         x.mean(dim=-1))  # (B, C, T)
        avg_pose = self.avg_pose[character](self._pose_input(P, amplitude, enc["phase"]))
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

    def _pose_input(self, P: torch.Tensor, amplitude: torch.Tensor,
                    phase: torch.Tensor) -> torch.Tensor:
        """P as the average-pose network reads it: detached where its loss must not shape
        the manifold (config.pose_gradient)."""
        if self.config.pose_gradient == "all":
            return P
        if self.config.pose_gradient == "phase":
            return manifold_point(amplitude.detach(), phase)
        return P.detach()

    def _penalty(self, character: str) -> torch.Tensor | None:
        """(K,) added to the quantiser's distances: 0 where the character may use an
        entry, a distance no latent reaches where it may not; None when all are allowed."""
        mask = self.code_mask[self._order[character]]
        if bool(mask.all()):  # a buffer: a constant of an exported graph, not of its input
            return None
        return (~mask).to(self.codebook.dtype) * 1e12

    def restrict_codes(self, allowed, characters) -> None:
        """Let each of `characters` quantise only to those of the entries `allowed` (indices)
        it may use already; the others keep theirs."""
        keep = torch.zeros(self.config.codebook_size, dtype=torch.bool,
                           device=self.code_mask.device)
        keep[torch.as_tensor(allowed, dtype=torch.long, device=keep.device)] = True
        for name in characters:
            row = self.code_mask[self._order[name]] & keep
            if not row.any():
                raise ValueError(f"{name}: no codebook entry left to quantise to")
            self.code_mask[self._order[name]] = row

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
        model.load_weights(checkpoint["model"])
        return model

    def load_weights(self, state: dict[str, Any]) -> None:
        """load_state_dict, for checkpoints from before code masks too (every entry allowed)."""
        state = dict(state)
        state.setdefault("code_mask", self.code_mask)
        self.load_state_dict(state)


class _EncodeOne(nn.Module):
    def __init__(self, model: VQPAE, character: str):
        super().__init__()
        self.model = model
        self.character = character

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(self.model.encode(x, self.character))
