"""The codebook shared by every character: the nearest-entry quantiser and the
code-sharing loss between the characters' usage distributions."""

from __future__ import annotations

import torch
from torch import nn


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

    def quantize(self, z: torch.Tensor, penalty: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nearest codebook entry. z: (B, D) -> entries (B, D), indices (B,). No gradient.
        penalty (K,): added to the distances (a large value keeps an entry from being picked)."""
        d = self.distances(z)
        if penalty is not None:
            d = d + penalty
        code = d.argmin(dim=-1)  # (B,)
        return self.codebook[code], code

    def forward(self, z: torch.Tensor, penalty: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z: (B, D) -> straight-through quantised (B, D), code (B,), vq loss ()."""
        e, code = self.quantize(z, penalty)  # (B, D), (B,)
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
