"""Finite scalar quantiser on ``z_e^ego``: the FSQ alternative to the VQ (``model.quantizer=fsq``).

Mentzer et al. 2023, "Finite Scalar Quantization: VQ-VAE Made Simple": ``z [B, d]`` is projected
down to ``len(levels)`` scalars, each bounded to its level count ``L_i`` and rounded to an integer
with the straight-through estimator, then projected back up to ``d``. The implied codebook is the
grid of all rounded vectors: ``prod(levels)`` codes, the code id of a vector is its mixed-radix index
(digit i in base ``L_i``, the first level the least significant digit). Nothing to learn in the
codebook, hence no codebook or commitment loss, no k-means init and no dead-code restart; what
stays from the VQ is the optional reconstruction head (an MLP decoding ``z_q`` back to ``z``, the
``recon`` loss term) so stage I's loss keys are the same with either quantiser.

Bounding (the paper's ``bound``): ``h -> tanh(h + shift) * half_l - offset`` with
``half_l = (L - 1) (1 - eps) / 2``; an odd ``L`` gives the integers ``-(L-1)/2 .. (L-1)/2``, an even
``L`` is shifted by half a step (``offset = 0.5``, ``shift = tan(offset / half_l)`` as in the paper's
reference code, so ``h = 0`` maps to about 0; it stays finite for ``L = 2``, where ``atanh`` would
not) and gives ``-L/2 .. L/2 - 1``. The rounded integers are divided by ``L // 2``
(values in [-1, 1]) before the up-projection.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caps_rl.models.encoder import _check_positive
from caps_rl.models.vq import CodeUsage, VQOutput, code_usage, recon_head

MAX_CODES = 2**15 - 1  # cluster ids are stored as int16


@dataclass
class FSQConfig:
    """Levels per projected dimension (codes = their product) and the reconstruction head."""

    levels: tuple[int, ...] = (4, 4, 4)  # L_i; prod = number of codes (4 x 4 x 4 = 64)
    live_window: int = 100  # [training steps] a code used within this many steps is "live"
    eps: float = 1e-3  # bounding margin: tanh's range stays strictly inside the outer cells
    recon_hidden: int = 128
    recon_weight: float = 1.0

    def __post_init__(self) -> None:
        levels = self.levels
        if isinstance(levels, (str, bytes)) or not hasattr(levels, "__iter__"):
            raise ValueError(f"FSQConfig.levels must be a list of ints >= 2, got {levels!r}")
        levels = tuple(levels)
        if not levels or any(
            isinstance(v, bool) or not isinstance(v, int) or v < 2 for v in levels
        ):
            raise ValueError(f"FSQConfig.levels must be a list of ints >= 2, got {list(levels)}")
        if math.prod(levels) > MAX_CODES:
            raise ValueError(
                f"FSQConfig.levels {list(levels)} give {math.prod(levels)} codes; at most "
                f"{MAX_CODES} (cluster ids are int16)"
            )
        self.levels = levels
        _check_positive("FSQConfig.live_window", self.live_window)
        _check_positive("FSQConfig.recon_hidden", self.recon_hidden)
        if isinstance(self.eps, bool) or not isinstance(self.eps, (int, float)):
            raise ValueError(f"FSQConfig.eps must be a number in [0, 1), got {self.eps!r}")
        if not 0.0 <= self.eps < 1.0:
            raise ValueError(f"FSQConfig.eps must be a number in [0, 1), got {self.eps!r}")
        w = self.recon_weight
        if isinstance(w, bool) or not isinstance(w, (int, float)) or w < 0:
            raise ValueError(f"FSQConfig.recon_weight must be a number >= 0, got {w!r}")

    @property
    def n_codes(self) -> int:
        return math.prod(self.levels)


class FiniteScalarQuantizer(CodeUsage, nn.Module):
    """``z [B, d]`` -> the nearest point of a fixed ``prod(levels)`` grid in a learned projection.

    The interface of ``VectorQuantizer``: ``assign``, ``forward`` -> ``VQOutput``, ``codebook``
    (here the up-projected grid, a function of the weights), ``code_vectors``, ``live_codes``,
    ``perplexity``, ``restarts`` (always 0) and ``n_codes``.
    """

    def __init__(self, dim: int, cfg: FSQConfig | None = None) -> None:
        super().__init__()
        _check_positive("FiniteScalarQuantizer.dim", dim)
        self.cfg = cfg = cfg or FSQConfig()
        self.dim = dim
        levels = torch.tensor(cfg.levels, dtype=torch.long)
        basis = torch.cumprod(torch.cat([torch.ones(1, dtype=torch.long), levels[:-1]]), 0)
        # derived from the config: not part of the state dict
        self.register_buffer("levels", levels, persistent=False)
        self.register_buffer("basis", basis, persistent=False)
        self.register_buffer("half_width", (levels // 2).float(), persistent=False)
        self.project_in = nn.Linear(dim, len(cfg.levels))
        self.project_out = nn.Linear(len(cfg.levels), dim)
        k = cfg.n_codes
        # training steps since each code was last used (starts "never": no code is live untrained)
        self.register_buffer("unused_steps", torch.full((k,), cfg.live_window, dtype=torch.long))
        self.register_buffer("steps", torch.tensor(0))
        self.register_buffer("last_perplexity", torch.tensor(0.0))
        self.decoder = recon_head(dim, cfg.recon_hidden)

    # stats ------------------------------------------------------------------------------------
    @property
    def live_window(self) -> int:
        return self.cfg.live_window

    @property
    def restarts(self) -> int:
        """FSQ has no dead codes to restart."""
        return 0

    # the grid ---------------------------------------------------------------------------------
    def bound(self, h: Tensor) -> Tensor:
        """``h [..., n]`` into each level's open interval (see the module docstring)."""
        lv = self.levels.to(h.dtype)
        half_l = (lv - 1) * (1 - self.cfg.eps) / 2
        offset = torch.where(self.levels % 2 == 1, 0.0, 0.5).to(h.dtype)
        shift = torch.tan(offset / half_l)
        return torch.tanh(h + shift) * half_l - offset

    def _round(self, z: Tensor) -> Tensor:
        """Integer grid coordinates ``[..., n]`` (float, straight-through gradient) of ``z [..., d]``."""
        b = self.bound(self.project_in(z))
        return b + (torch.round(b) - b).detach()

    def _index(self, q: Tensor) -> Tensor:
        """Mixed-radix code ids ``[...]`` of integer grid coordinates ``q [..., n]``."""
        digits = torch.round(q.detach()).long() + (self.levels // 2)
        digits = torch.minimum(digits.clamp_min(0), self.levels - 1)
        return (digits * self.basis).sum(-1)

    def grid(self, codes: Tensor) -> Tensor:
        """Normalised grid points ``[..., n]`` (values in [-1, 1]) of code ids ``[...]``."""
        codes = codes.long().unsqueeze(-1)
        digits = (codes // self.basis) % self.levels
        return (digits - self.levels // 2).to(self.half_width.dtype) / self.half_width

    def code_vectors(self, codes: Tensor) -> Tensor:
        """The quantised vectors ``[..., d]`` of code ids ``[...]`` (what the decoder sees)."""
        return self.project_out(self.grid(codes).to(self.project_out.weight.dtype))

    @property
    def codebook(self) -> Tensor:
        """The implied codebook ``[n_codes, d]``: every grid point, up-projected."""
        return self.code_vectors(torch.arange(self.n_codes, device=self.levels.device))

    # core -------------------------------------------------------------------------------------
    @torch.no_grad()
    def assign(self, z: Tensor) -> Tensor:
        """Deterministic code ids ``[...]`` of ``z [..., d]``; no state changes."""
        flat = z.reshape(-1, self.dim).to(self.project_in.weight.dtype)
        return self._index(self._round(flat)).reshape(z.shape[:-1])

    def forward(self, z: Tensor) -> VQOutput:
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(
                f"FiniteScalarQuantizer expects z of shape [B, {self.dim}], got {tuple(z.shape)}"
            )
        q = self._round(z)
        codes = self._index(q)
        z_q = self.project_out(q / self.half_width.to(q.dtype))
        if self.training:
            self._update(codes)
        recon = F.mse_loss(self.decoder(z_q), z.detach())
        zero = z.new_zeros(())
        perplexity, _ = code_usage(codes, self.n_codes)
        if self.training:
            self.last_perplexity.fill_(perplexity)
        loss = self.cfg.recon_weight * recon
        return VQOutput(z_q, codes, loss, recon, zero, zero, z.new_tensor(perplexity))

    @torch.no_grad()
    def _update(self, codes: Tensor) -> None:
        self.steps += 1
        used = torch.bincount(codes.reshape(-1), minlength=self.n_codes) > 0
        self.unused_steps.add_(1).masked_fill_(used, 0)
        self.unused_steps.clamp_(max=self.cfg.live_window)


__all__ = ["MAX_CODES", "FSQConfig", "FiniteScalarQuantizer"]
