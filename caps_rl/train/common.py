"""Run settings shared by stage I and stage II and how they are read from any config object."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, TypeVar

import torch
from torch.optim.swa_utils import AveragedModel

from caps_rl.run import seeding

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


def phase_settings(run_cfg: Any, params: Any, r: int, salt: int) -> dict[str, Any]:
    """What one phase of round ``r`` runs with: its group of the run's config (``params``, e.g.
    ``stage2``), the run's device and progress, and the phase's seed (``seeding.stage_seed``). The
    trainer's rounds and an offline cell (which is round 0) both build their phases here."""
    return {
        **asdict(params),
        "device": run_cfg.device,
        "progress": run_cfg.progress,
        "seed": seeding.stage_seed(run_cfg.seed, r, salt),
    }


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


FUSED_DEVICES = ("cpu", "cuda")  # where torch has a fused (one kernel per step) AdamW


def make_optimizer(model: torch.nn.Module, cfg: StageRunConfig) -> torch.optim.Optimizer:
    """AdamW, fused where the parameters' device has the kernel.

    Fused: one kernel for all parameters instead of about ten ops per tensor; for the default
    run's planner (97 tensors, 36k parameters) a step costs 0.6 ms on CPU against 3.7 ms.
    """
    params = list(model.parameters())
    fused = bool(params) and all(p.device.type in FUSED_DEVICES for p in params)
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, fused=fused or None)


EMA_WARMUP = 10.0  # [steps] decay_t = min(decay, (1 + t) / (EMA_WARMUP + t)): no pull to the init


def make_ema(model: torch.nn.Module, decay: float) -> AveragedModel | None:
    """An exponential moving average of ``model``'s weights (torch's ``AveragedModel``), or None
    for ``decay == 0``.

    The decay is warmed up, ``min(decay, (1 + t) / (EMA_WARMUP + t))`` at the t-th update, so the
    first steps are not tied to the random initial weights (0.995 ** 400 = 13 % of them would remain
    after a 400-step round). Buffers are averaged too; ``update_parameters(model)`` after each step.
    """
    if decay == 0:
        return None
    if not 0.0 < decay < 1.0:
        raise ValueError(f"ema decay must be in [0, 1), got {decay!r}")

    def ema_step(averaged: list, current: list, _num_averaged: torch.Tensor) -> None:
        t = float(ema.n_averaged)  # kept on the CPU: reading it waits for no device
        weight = 1.0 - min(decay, (1.0 + t) / (EMA_WARMUP + t))
        torch._foreach_lerp_(averaged, current, weight)  # what torch's own EMA avg fn runs

    ema = AveragedModel(model, multi_avg_fn=ema_step, use_buffers=True)
    ema.n_averaged = ema.n_averaged.cpu()
    return ema


def clip_and_step(
    model: torch.nn.Module, optimizer: torch.optim.Optimizer, grad_clip: float
) -> torch.Tensor:
    """Clip the gradient norm (if grad_clip > 0), step; returns the pre-clip norm (a 0-d tensor
    on the parameters' device: reading it is the caller's sync, `StepStats` reads it once)."""
    params = [p for p in model.parameters() if p.grad is not None]
    norm = torch.nn.utils.clip_grad_norm_(params, grad_clip if grad_clip > 0 else float("inf"))
    optimizer.step()
    return norm.detach()


class StepStats:
    """Per-step scalars of a stage run: their means, the first and the last loss.

    The per-key scalars are summed as tensors on their device and read once, in `summary`: a
    `float(tensor)` per key and step would wait for the device each time (one sync per step, for
    the loss, is what `add` returns).
    """

    def __init__(self, keys: tuple[str, ...]):
        self.keys = keys
        self.sums: dict[str, torch.Tensor | float] = {}
        self.first = self.last = float("nan")

    def add(self, step: int, out: dict[str, torch.Tensor], grad_norm: torch.Tensor) -> float:
        """Records one step's outputs; returns its loss."""
        loss = float(out["loss"].detach())
        self.first = loss if step == 0 else self.first
        self.last = loss
        for k in self.keys:
            if k in out:
                value = out[k].detach()
                self.sums[k] = value.clone() if k not in self.sums else self.sums[k] + value
        self.sums["grad_norm"] = self.sums.get("grad_norm", 0.0) + torch.as_tensor(grad_norm)
        return loss

    def state_dict(self) -> dict:
        """What a resumed phase needs to end with the same summary (a mid-phase checkpoint)."""
        return {"sums": dict(self.sums), "first": self.first, "last": self.last}

    def load_state_dict(self, state: dict) -> None:
        self.sums = dict(state["sums"])
        self.first, self.last = state["first"], state["last"]

    def summary(self, steps: int) -> dict[str, float]:
        means = {k: float(v) / max(steps, 1) for k, v in self.sums.items()}
        return {**means, "steps": steps, "loss_first": self.first, "loss_last": self.last}


def seed_buffer(rb, seed: int | None) -> torch.Generator | None:
    """A generator for this phase's draws, also set on the buffer (its sampler draws from it)."""
    if seed is None:
        return None
    gen = torch.Generator().manual_seed(int(seed))
    rb.set_rng(gen)
    return gen
