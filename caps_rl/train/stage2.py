"""Stage II: imitation of the expert's plan with the chosen sampler's draws.

Each step draws a batch through the buffer's sampler (CAPS, a baseline, PER or uniform), weights the
per-sample imitation loss by the sampler's importance weights (`priority_weight`) when it attaches
them, steps the optimiser, and lets the strategy react (PER: priorities := the per-sample loss of
the drawn samples). The time spent drawing is measured apart from the time spent training, so the
cost of a sampler can be read in the same loop (`sample_s` against `train_s`).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import torch
from torchrl.data import PrioritizedSampler
from tqdm import tqdm

from caps_rl.clustering.per import update_loss_priority
from caps_rl.train.common import (
    StageRunConfig,
    StepStats,
    clip_and_step,
    make_optimizer,
    resolve,
    seed_buffer,
)
from caps_rl.train.losses import (
    PLANNER_KEYS,
    DrawStats,
    finite_or_raise,
    importance_weights,
    model_batch,
)

LOG_KEYS = ("loss", "tnt_target", "tnt_offset", "tnt_traj", "tnt_score")


@dataclass
class Stage2RunConfig(StageRunConfig):
    steps: int = 200
    batch_size: int = 64
    use_weights: bool = True  # apply the sampler's importance weights when present


def run_stage2(
    planner, optimizer, buffer, cfg=None, *, strategy=None, ema=None, on_step=None
) -> dict[str, float]:
    """Train `planner` (a `Planner`) `cfg.steps` steps on the buffer sampler's draws.

    optimizer: the caller's (None: a fresh AdamW with cfg.lr). strategy: the `SamplingStrategy`
    (its `after_step` updates PER priorities); without one, a `PrioritizedSampler` still gets its
    priorities from the loss. ema: an ``AveragedModel`` of the planner (`common.make_ema`), updated
    after every optimiser step. on_step: called with the number of steps done after each one (the
    offline cell's learning-curve snapshots); it does not touch the draws. Returns scalars: mean / first / last loss, samples/s, sampling and
    training time, and what was drawn (rare-family share, critical share, family shares ...).
    """
    cfg = resolve(cfg, Stage2RunConfig)
    if len(buffer) == 0:
        raise ValueError("run_stage2: the buffer is empty")
    device = torch.device(cfg.device)
    planner.to(device).train()
    optimizer = optimizer or make_optimizer(planner, cfg)
    seed_buffer(buffer, cfg.seed)
    after_step = strategy.after_step if strategy is not None else _default_after_step(buffer)

    draws = DrawStats()
    step_stats = StepStats(LOG_KEYS)
    sample_s = train_s = 0.0
    bar = tqdm(
        range(cfg.steps), desc="stage II", unit="step", disable=not cfg.progress, dynamic_ncols=True
    )
    for step in bar:
        t0 = time.perf_counter()
        batch = _draw(buffer, cfg.batch_size)
        t1 = time.perf_counter()
        weights = importance_weights(batch, cfg.use_weights)
        out = planner(
            model_batch(batch, PLANNER_KEYS, device),
            weights=None if weights is None else weights.to(device),
        )
        finite_or_raise(out["loss"], step, "stage II")
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        grad_norm = clip_and_step(planner, optimizer, cfg.grad_clip)
        if ema is not None:
            ema.update_parameters(planner)
        after_step(buffer, batch, out["per_sample_loss"])
        t2 = time.perf_counter()
        sample_s += t1 - t0
        train_s += t2 - t1
        draws.add(batch, weights)
        loss = step_stats.add(step, out, grad_norm)
        if on_step is not None:
            on_step(step + 1)
        if step % 10 == 0:
            bar.set_postfix(loss=f"{loss:.3f}")
    bar.close()
    wall = sample_s + train_s
    stats = step_stats.summary(cfg.steps)
    stats.update(
        sample_s=sample_s,
        train_s=train_s,
        sample_time_share=sample_s / wall if wall > 0 else 0.0,
        samples_per_s=cfg.steps * cfg.batch_size / wall if wall > 0 else 0.0,
    )
    stats.update({f"draw/{k}": v for k, v in draws.as_dict().items()})
    return stats


def _draw(buffer, batch_size: int):
    """A batch of `batch_size` through the buffer's sampler (whatever batch size the buffer has)."""
    if getattr(buffer, "_batch_size", None) == batch_size:
        return buffer.sample()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Got conflicting batch_sizes")
        return buffer.sample(batch_size)


def _default_after_step(buffer):
    if isinstance(buffer.sampler, PrioritizedSampler):
        return lambda rb, batch, loss: update_loss_priority(rb, batch.get("index"), loss)
    return lambda rb, batch, loss: None


# --- planner checkpoints ----------------------------------------------------------------------------
