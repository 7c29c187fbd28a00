"""A two-level codebook on ``z_e^ego`` (``model.quantizer=rvq``): an outer VQ code of the token and
an inner VQ code of what the outer one leaves (residual VQ, Zeghidour et al. 2021's SoundStream).

Why: one flat codebook of 64 equal-mass codes spends its codes on the dense modes (speed, lane); a
coarse outer code can take the broad context and the inner codes, within each, what sets a sample
apart from its outer neighbours. The cluster id is ``outer * inner_codes + inner``; with the CAPS
sampler's ``weighting="nested"`` the priority is then on the inner code within the outer one (an
outer cluster drawn by its own rarity, an inner one by its rarity within it).

Each level is a ``VectorQuantizer`` (EMA, k-means init, dead-code restarts: the ``model.vq``
settings, its code count replaced); the decoder sees ``e_outer + e_inner`` with the
straight-through gradient to ``z``; the loss is the sum of both levels' losses.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
from torch import Tensor, nn

from caps_rl.models.encoder import _check_positive
from caps_rl.models.vq import CodeUsage, VectorQuantizer, VQConfig, VQOutput, code_usage


@dataclass
class RVQConfig:
    """Codes per level; ids = outer * inner + inner id, so ``outer * inner`` clusters."""

    outer: int = 8
    inner: int = 8

    def __post_init__(self) -> None:
        for name in ("outer", "inner"):
            _check_positive(f"RVQConfig.{name}", getattr(self, name))
            if getattr(self, name) < 2:
                raise ValueError(f"RVQConfig.{name} must be >= 2, got {getattr(self, name)}")

    @property
    def n_codes(self) -> int:
        return self.outer * self.inner


class ResidualQuantizer(CodeUsage, nn.Module):
    """``z [B, d]`` -> (outer code of z, inner code of z - e_outer); the quantiser interface of
    ``VectorQuantizer`` (assign, code_vectors, forward -> VQOutput, live codes, restarts)."""

    def __init__(self, dim: int, vq: VQConfig | None = None, cfg: RVQConfig | None = None) -> None:
        super().__init__()
        vq = vq or VQConfig()
        self.cfg = cfg = cfg or RVQConfig()
        self.vq_cfg = vq
        self.dim = dim
        self.outer = VectorQuantizer(dim, replace(vq, n_codes=cfg.outer))
        self.inner = VectorQuantizer(dim, replace(vq, n_codes=cfg.inner, seed=vq.seed + 1))
        k = cfg.n_codes
        self.register_buffer("unused_steps", torch.zeros(k, dtype=torch.long))
        self.register_buffer("last_perplexity", torch.tensor(0.0))

    @property
    def n_codes(self) -> int:
        return self.cfg.n_codes

    @property
    def live_window(self) -> int:
        return self.vq_cfg.dead_after

    @property
    def restarts(self) -> int:
        return self.outer.restarts + self.inner.restarts

    @torch.no_grad()
    def assign(self, z: Tensor) -> Tensor:
        outer = self.outer.assign(z)
        rest = (
            z.reshape(-1, self.dim).to(self.outer.codebook.dtype)
            - self.outer.codebook[outer.reshape(-1)]
        )
        inner = self.inner.assign(rest).reshape(outer.shape)
        return outer * self.cfg.inner + inner

    def code_vectors(self, codes: Tensor) -> Tensor:
        codes = codes.long()
        return (
            self.outer.codebook[codes // self.cfg.inner]
            + self.inner.codebook[codes % self.cfg.inner]
        )

    def forward(self, z: Tensor) -> VQOutput:
        first = self.outer(z)
        rest = z - first.z_q.detach()  # what the outer code leaves (its gradient goes to z)
        second = self.inner(rest)
        e = first.z_q.detach() + second.z_q.detach()
        z_q = z + (e - z).detach()  # straight-through to z
        codes = first.codes * self.cfg.inner + second.codes
        perplexity, _ = code_usage(codes, self.n_codes)
        if self.training:
            self.last_perplexity.fill_(perplexity)
            used = torch.bincount(codes, minlength=self.n_codes) > 0
            self.unused_steps.add_(1).masked_fill_(used, 0)
        return VQOutput(
            z_q,
            codes,
            first.loss + second.loss,
            first.recon + second.recon,
            first.codebook + second.codebook,
            first.commitment + second.commitment,
            z.new_tensor(perplexity),
        )


__all__ = ["RVQConfig", "ResidualQuantizer"]
