"""Run settings shared by stage I and stage II and how they are read from any config object."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any, TypeVar

import torch

T = TypeVar("T")


@dataclass
class StageRunConfig:
    """One training phase: how many steps of which batch size, the optimiser, where."""

    steps: int = 100
    batch_size: int = 64
    lr: float = 1e-3  # for an optimiser built here (when none is passed)
    weight_decay: float = 0.0
    grad_clip: float = 1.0  # max gradient norm (0: no clipping)
    device: str = "cpu"
    progress: bool = True
    seed: int | None = 0  # draws of this phase (None: leave the buffer's generator alone)

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size"):
            value = getattr(self, name)
            if (
                not isinstance(value, int)
                or isinstance(value, bool)
                or value < (0 if name == "steps" else 1)
            ):
                raise ValueError(
                    f"{name} must be an int >= {0 if name == 'steps' else 1}, got {value!r}"
                )
        for name in ("lr", "weight_decay", "grad_clip"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")


def resolve(cfg: Any, cls: type[T], **overrides: Any) -> T:
    """`cls` built from the same-named attributes/keys of `cfg` (a dataclass, dict, DictConfig, None).

    Keys of `cfg` that `cls` does not have are ignored (a trainer's config may carry more, e.g. `every`).
    """
    if isinstance(cfg, cls) and not overrides:
        return cfg
    values = {}
    for f in fields(cls):
        if cfg is None:
            break
        if hasattr(cfg, "keys"):  # dict, DictConfig
            if f.name in cfg:
                values[f.name] = cfg[f.name]
        elif hasattr(cfg, f.name):
            values[f.name] = getattr(cfg, f.name)
    values.update(overrides)
    return cls(**values)


def make_optimizer(model: torch.nn.Module, cfg: StageRunConfig) -> torch.optim.Optimizer:
    return torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)


def clip_and_step(
    model: torch.nn.Module, optimizer: torch.optim.Optimizer, grad_clip: float
) -> float:
    """Clip the gradient norm (if grad_clip > 0), step; returns the pre-clip norm."""
    params = [p for p in model.parameters() if p.grad is not None]
    norm = torch.nn.utils.clip_grad_norm_(params, grad_clip if grad_clip > 0 else float("inf"))
    optimizer.step()
    return float(norm)


class StepStats:
    """Per-step scalars of a stage run: their means, the first and the last loss."""

    def __init__(self, keys: tuple[str, ...]):
        self.keys = keys
        self.sums: dict[str, float] = {}
        self.first = self.last = float("nan")

    def add(self, step: int, out: dict[str, torch.Tensor], grad_norm: float) -> float:
        """Records one step's outputs; returns its loss."""
        loss = float(out["loss"].detach())
        self.first = loss if step == 0 else self.first
        self.last = loss
        for k in self.keys:
            if k in out:
                self.sums[k] = self.sums.get(k, 0.0) + float(out[k].detach())
        self.sums["grad_norm"] = self.sums.get("grad_norm", 0.0) + grad_norm
        return loss

    def summary(self, steps: int) -> dict[str, float]:
        means = {k: v / max(steps, 1) for k, v in self.sums.items()}
        return {**means, "steps": steps, "loss_first": self.first, "loss_last": self.last}


def seed_buffer(rb, seed: int | None) -> torch.Generator | None:
    """A generator for this phase's draws, also set on the buffer (its sampler draws from it)."""
    if seed is None:
        return None
    gen = torch.Generator().manual_seed(int(seed))
    rb.set_rng(gen)
    return gen
