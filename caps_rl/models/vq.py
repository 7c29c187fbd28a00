"""Vector quantiser on ``z_e^ego``: the CAPS clustering module (paper, "Clustering Module").

A VQ-VAE bottleneck whose code index is the sample's cluster id. With K = 64 codes and a skewed
driving data set, collapse onto a few codes is the failure to guard against, hence:
- k-means initialisation of the codebook from the first batch(es) (a torch k-means++ + Lloyd, so
  it stays on the model's device; the scikit-learn k-means is for the trajectory baselines);
- EMA codebook updates (decay 0.99, Laplace-smoothed counts) instead of the codebook loss;
- dead-code restart: a code unused for ``dead_after`` training steps is moved onto a random recent
  encoder output.
Losses: reconstruction (an MLP decodes the quantised code back to ``z_e^ego``), codebook
``|sg[z] - e|^2`` (a gradient only when ``use_ema`` is False) and commitment ``beta |z - sg[e]|^2``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from caps_rl.models.encoder import _check_positive

GEN_SEED_STRIDE = 1_000_003  # seed of the restart / init draws: cfg.seed * stride + steps
RESTARTS = ("recent", "worst")  # VQConfig.restart


@dataclass
class VQConfig:
    """Codebook size, EMA, anti-collapse schedule and loss weights."""

    n_codes: int = 64  # K
    decay: float = 0.99  # EMA decay of counts and sums
    beta: float = 0.25  # commitment weight
    eps: float = 1e-5  # Laplace smoothing of the EMA counts
    use_ema: bool = True
    init_batches: int = 1  # training batches gathered before the k-means init (identity before)
    kmeans_iters: int = 20
    dead_after: int = 100  # [training steps] unused this long -> restart (and no longer "live")
    restart_buffer: int = 4096  # recent encoder outputs kept for the k-means init
    restart_window: int = 256  # restarts draw from the newest outputs only: the encoder drifts
    restart_noise: float = 0.01  # noise std of a restarted code, relative to the data std
    # where a dead code restarts: "recent" (random newest encoder outputs, the default: into the
    # dense regions) or "worst" (the stored outputs farthest from every live code, greedily spread:
    # into what the codebook covers worst, where a rare situation sits)
    restart: str = "recent"
    # > 0: a code is dead after this many training *samples* without one assigned to it (instead of
    # `dead_after` steps), e.g. a round's worth, so a code holding 0.5 % of the data stays alive
    dead_after_samples: int = 0
    recon_hidden: int = 128
    recon_weight: float = 1.0
    seed: int = 0  # generator for k-means seeding and restarts

    def __post_init__(self) -> None:
        names = ("n_codes", "init_batches", "kmeans_iters", "dead_after", "restart_buffer")
        for name in names + ("restart_window",):
            _check_positive(f"VQConfig.{name}", getattr(self, name))
        _check_positive("VQConfig.recon_hidden", self.recon_hidden)
        if self.n_codes < 2:
            raise ValueError(f"VQConfig.n_codes must be >= 2, got {self.n_codes}")
        if not isinstance(self.decay, (int, float)) or not 0.0 < self.decay < 1.0:
            raise ValueError(f"VQConfig.decay must be in (0, 1), got {self.decay!r}")
        for name in ("beta", "eps", "restart_noise", "recon_weight"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise ValueError(f"VQConfig.{name} must be a number >= 0, got {value!r}")
        if not isinstance(self.use_ema, bool):
            raise ValueError(f"VQConfig.use_ema must be a bool, got {self.use_ema!r}")
        if self.restart not in RESTARTS:
            raise ValueError(
                f"VQConfig.restart must be one of {list(RESTARTS)}, got {self.restart!r}"
            )
        if (
            not isinstance(self.dead_after_samples, int)
            or isinstance(self.dead_after_samples, bool)
            or self.dead_after_samples < 0
        ):
            raise ValueError(
                f"VQConfig.dead_after_samples must be an int >= 0, got {self.dead_after_samples!r}"
            )
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"VQConfig.seed must be an int, got {self.seed!r}")


@dataclass
class VQOutput:
    z_q: Tensor  # [B, d] quantised code with the straight-through gradient to z
    codes: Tensor  # [B] int64
    loss: Tensor  # recon_weight * recon + codebook (if not EMA) + commitment
    recon: Tensor
    codebook: Tensor
    commitment: Tensor
    perplexity: Tensor  # of this batch's code usage


def code_usage(codes: Tensor, n_codes: int) -> tuple[float, int]:
    """(perplexity, number of distinct codes) of a set of code ids."""
    counts = torch.bincount(codes.flatten().long(), minlength=n_codes).float()
    p = counts / counts.sum().clamp_min(1)
    entropy = -(p * p.clamp_min(1e-12).log()).sum()
    return math.exp(entropy.item()), int((counts > 0).sum().item())


def _sq_distances(z: Tensor, codebook: Tensor) -> Tensor:
    return (z * z).sum(-1, keepdim=True) - 2.0 * z @ codebook.t() + (codebook * codebook).sum(-1)


def kmeans(x: Tensor, k: int, iters: int, generator: torch.Generator) -> tuple[Tensor, Tensor]:
    """k-means++ seeding + Lloyd iterations: centres ``[k, d]`` and cluster sizes ``[k]``.

    With fewer points than ``k`` the points are repeated with a little noise; an emptied cluster
    is re-seeded on the point farthest from its centre.
    """
    x = x.float()
    n = x.shape[0]
    if n < k:
        reps = x[torch.randint(n, (k - n,), generator=generator, device=x.device)]
        noise = torch.randn(reps.shape, generator=generator, device=x.device)
        x = torch.cat([x, reps + 1e-3 * x.std().clamp_min(1e-6) * noise])
        n = k
    first = torch.randint(n, (1,), generator=generator, device=x.device)
    centres = [x[first]]
    d2 = _sq_distances(x, centres[0]).squeeze(-1).clamp_min(0)
    for _ in range(1, k):
        probs = d2 / d2.sum() if d2.sum() > 0 else torch.full_like(d2, 1.0 / n)
        idx = torch.multinomial(probs, 1, generator=generator)
        centres.append(x[idx])
        d2 = torch.minimum(d2, _sq_distances(x, x[idx]).squeeze(-1).clamp_min(0))
    c = torch.cat(centres)
    for _ in range(iters):
        dist = _sq_distances(x, c)
        assign = dist.argmin(1)
        counts = torch.bincount(assign, minlength=k).float()
        sums = torch.zeros_like(c).index_add_(0, assign, x)
        c = torch.where(counts.unsqueeze(-1) > 0, sums / counts.clamp_min(1).unsqueeze(-1), c)
        empty = (counts == 0).nonzero().flatten()
        if len(empty):
            far = dist.gather(1, assign.unsqueeze(1)).squeeze(1).topk(len(empty)).indices
            c[empty] = x[far]
    assign = _sq_distances(x, c).argmin(1)
    return c, torch.bincount(assign, minlength=k).float()


def _farthest(x: Tensor, centres: Tensor, k: int) -> Tensor:
    """Indices of ``k`` points of ``x``, greedily the farthest from ``centres`` and from each other
    (each pick becomes a centre): where a codebook covers the data worst."""
    if centres.shape[0]:
        d2 = _sq_distances(x, centres).min(-1).values.clamp_min(0)
    else:
        d2 = torch.full((x.shape[0],), float("inf"), device=x.device)
    picks = []
    for _ in range(min(k, x.shape[0])):
        i = int(d2.argmax())
        picks.append(i)
        d2 = torch.minimum(d2, _sq_distances(x, x[i : i + 1]).squeeze(-1).clamp_min(0))
    return torch.tensor(picks, dtype=torch.long, device=x.device)


def recon_head(dim: int, hidden: int) -> nn.Sequential:
    """The MLP that decodes a quantised code back to ``z`` (the ``recon`` loss term)."""
    return nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))


class CodeUsage:
    """What every quantiser reports (mixin): ``n_codes``, ``live_codes`` (codes used by a training
    batch within the last ``live_window`` steps, from the ``unused_steps`` buffer) and the last
    training batch's ``perplexity`` (the ``last_perplexity`` buffer)."""

    cfg: Any
    unused_steps: Tensor
    last_perplexity: Tensor

    @property
    def live_window(self) -> int:
        raise NotImplementedError

    @property
    def n_codes(self) -> int:
        return self.cfg.n_codes

    @property
    def live_codes(self) -> int:
        return int((self.unused_steps < self.live_window).sum().item())

    @property
    def perplexity(self) -> float:
        """Perplexity of the last training batch's code usage."""
        return float(self.last_perplexity.item())


class VectorQuantizer(CodeUsage, nn.Module):
    """``z [B, d]`` -> nearest of K codes, with EMA updates, k-means init and dead-code restart."""

    def __init__(self, dim: int, cfg: VQConfig | None = None) -> None:
        super().__init__()
        _check_positive("VectorQuantizer.dim", dim)
        self.cfg = cfg = cfg or VQConfig()
        self.dim = dim
        k = cfg.n_codes
        init = torch.randn(k, dim, generator=torch.Generator().manual_seed(cfg.seed))
        if cfg.use_ema:
            self.register_buffer("codebook", init)
        else:
            self.codebook = nn.Parameter(init)
        self.register_buffer("ema_count", torch.ones(k))
        self.register_buffer("ema_sum", init.clone())
        self.register_buffer("initialized", torch.tensor(False))
        self.register_buffer("init_seen", torch.tensor(0))
        self.register_buffer("idle_steps", torch.zeros(k, dtype=torch.long))  # restart timer
        self.register_buffer(
            "unused_steps", torch.zeros(k, dtype=torch.long)
        )  # since last real use
        self.register_buffer("n_restarts", torch.tensor(0))
        self.register_buffer("steps", torch.tensor(0))
        self.register_buffer("last_perplexity", torch.tensor(0.0))
        self.register_buffer("recent", torch.zeros(cfg.restart_buffer, dim))
        self.register_buffer("recent_count", torch.tensor(0))
        self.decoder = recon_head(dim, cfg.recon_hidden)

    # stats ------------------------------------------------------------------------------------
    @property
    def live_window(self) -> int:
        """A code unused this long is dead (restarted) and no longer live: ``dead_after``."""
        return self.cfg.dead_after

    @property
    def restarts(self) -> int:
        return int(self.n_restarts.item())

    # core -------------------------------------------------------------------------------------
    @torch.no_grad()
    def assign(self, z: Tensor) -> Tensor:
        """Deterministic code ids ``[...]`` of ``z [..., d]``: no state changes, ties to the lower id."""
        flat = z.reshape(-1, self.dim).to(self.codebook.dtype)
        return _sq_distances(flat, self.codebook).argmin(-1).reshape(z.shape[:-1])

    def code_vectors(self, codes: Tensor) -> Tensor:
        """The code vectors ``[..., d]`` of code ids ``[...]`` (what the decoder sees)."""
        return self.codebook[codes.long()]

    def forward(self, z: Tensor) -> VQOutput:
        if z.ndim != 2 or z.shape[1] != self.dim:
            raise ValueError(
                f"VectorQuantizer expects z of shape [B, {self.dim}], got {tuple(z.shape)}"
            )
        cfg = self.cfg
        if self.training:
            self._remember(z.detach())
            if not bool(self.initialized):
                self.init_seen += 1
                if int(self.init_seen) < cfg.init_batches:  # still gathering: identity bottleneck
                    zero = z.new_zeros(())
                    codes = self.assign(z)
                    return VQOutput(z, codes, zero, zero, zero, zero, zero)
                self._kmeans_init()
        codes = self.assign(z)
        e = self.codebook[codes]
        if self.training:
            self._update(z.detach(), codes)
        commitment = cfg.beta * F.mse_loss(z, e.detach())
        codebook_loss = F.mse_loss(z.detach(), e)
        z_q = z + (e - z).detach()  # straight-through estimator
        recon = F.mse_loss(self.decoder(z_q), z.detach())
        loss = cfg.recon_weight * recon + commitment
        if not cfg.use_ema:
            loss = loss + codebook_loss
        perplexity, _ = code_usage(codes, cfg.n_codes)
        perplexity_t = z.new_tensor(perplexity)
        if self.training:
            self.last_perplexity.fill_(perplexity)
        return VQOutput(z_q, codes, loss, recon, codebook_loss.detach(), commitment, perplexity_t)

    # state updates ----------------------------------------------------------------------------
    def _gen(self) -> torch.Generator:
        """A generator seeded from (config seed, step counter): a function of the module's state, so
        a VQ loaded from a checkpoint draws exactly what the uninterrupted one would have drawn (a
        generator kept across steps would restart its stream on load)."""
        gen = torch.Generator(device=self.codebook.device)
        gen.manual_seed(self.cfg.seed * GEN_SEED_STRIDE + int(self.steps))
        return gen

    def _remember(self, z: Tensor) -> None:
        """Ring buffer of recent encoder outputs (k-means init and restarts)."""
        size = self.recent.shape[0]
        z = z[-size:]
        start = int(self.recent_count) % size
        idx = (torch.arange(z.shape[0], device=z.device) + start) % size
        self.recent[idx] = z.to(self.recent.dtype)
        self.recent_count += z.shape[0]

    def _recent(self, newest: int | None = None) -> Tensor:
        """The stored outputs, or only the ``newest`` ones."""
        size = self.recent.shape[0]
        count = min(int(self.recent_count), size)
        if newest is None or newest >= count:
            return self.recent[:count]
        end = int(self.recent_count) % size
        idx = (torch.arange(end - newest, end, device=self.recent.device)) % size
        return self.recent[idx]

    @torch.no_grad()
    def _kmeans_init(self) -> None:
        cfg = self.cfg
        data = self._recent()
        centres, counts = kmeans(data, cfg.n_codes, cfg.kmeans_iters, self._gen())
        per_batch = counts / max(int(self.init_seen), 1)
        self.codebook.data.copy_(centres)
        self.ema_count.copy_(per_batch)
        self.ema_sum.copy_(centres * per_batch.unsqueeze(-1))
        self.idle_steps.zero_()
        self.unused_steps.zero_()
        self.initialized.fill_(True)

    @torch.no_grad()
    def _update(self, z: Tensor, codes: Tensor) -> None:
        cfg = self.cfg
        k = cfg.n_codes
        self.steps += 1
        counts = torch.bincount(codes, minlength=k).to(z.dtype)
        if cfg.use_ema:
            sums = torch.zeros_like(self.ema_sum).index_add_(0, codes, z.to(self.ema_sum.dtype))
            self.ema_count.mul_(cfg.decay).add_(counts, alpha=1 - cfg.decay)
            self.ema_sum.mul_(cfg.decay).add_(sums, alpha=1 - cfg.decay)
            n = self.ema_count.sum()
            smoothed = (self.ema_count + cfg.eps) / (n + k * cfg.eps) * n
            self.codebook.data.copy_(self.ema_sum / smoothed.unsqueeze(-1))
        used = counts > 0
        # the restart timer counts steps, or samples with dead_after_samples
        self.idle_steps.add_(z.shape[0] if cfg.dead_after_samples else 1).masked_fill_(used, 0)
        self.unused_steps.add_(1).masked_fill_(used, 0)
        dead = self.idle_steps >= (cfg.dead_after_samples or cfg.dead_after)
        if bool(dead.any()):
            self._restart(dead)

    @torch.no_grad()
    def _restart(self, dead: Tensor) -> None:
        """Move dead codes onto distinct encoder outputs (plus a little noise): random newest ones,
        or (restart="worst") the stored ones worst covered by the live codes."""
        n_dead = int(dead.sum())
        gen = self._gen()
        if self.cfg.restart == "worst":
            data = self._recent()
            pick = _farthest(data, self.codebook[~dead], n_dead)
            n = data.shape[0]
        else:
            data = self._recent(self.cfg.restart_window)
            n = data.shape[0]
            pick = torch.randperm(n, generator=gen, device=data.device)[:n_dead]
        if n_dead > n:  # more dead codes than fresh points: repeat some (the noise separates them)
            extra = torch.randint(n, (n_dead - n,), generator=gen, device=data.device)
            pick = torch.cat([pick, extra])
        noise = torch.randn(n_dead, self.dim, generator=gen, device=data.device)
        new = data[pick] + self.cfg.restart_noise * data.std(0).clamp_min(1e-6) * noise
        self.codebook.data[dead] = new.to(self.codebook.dtype)
        self.ema_count[dead] = 1.0
        self.ema_sum[dead] = new.to(self.ema_sum.dtype)
        self.idle_steps[dead] = 0
        self.n_restarts += n_dead


__all__ = [
    "CodeUsage",
    "VQConfig",
    "VQOutput",
    "VectorQuantizer",
    "code_usage",
    "kmeans",
    "recon_head",
]
