"""Stage II: imitation of the expert's plan with the chosen sampler's draws; planner checkpoints.

Each step draws a batch through the buffer's sampler (CAPS, a baseline, PER or uniform), weights the
per-sample imitation loss by the sampler's importance weights (`priority_weight`) when it attaches
them, steps the optimiser, and lets the strategy react (PER: priorities := the per-sample loss of
the drawn samples). The time spent drawing is measured apart from the time spent training, so the
cost of a sampler can be read in the same loop (`sample_s` against `train_s`).
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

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
PLANNER_FORMAT = "caps-rl-planner/1"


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
    from tqdm import tqdm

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
    from torchrl.data import PrioritizedSampler

    if isinstance(buffer.sampler, PrioritizedSampler):
        from caps_rl.clustering.per import update_loss_priority

        return lambda rb, batch, loss: update_loss_priority(rb, batch.get("index"), loss)
    return lambda rb, batch, loss: None


# --- planner checkpoints ----------------------------------------------------------------------------


def planner_config_from_dict(d: dict):
    """`PlannerConfig` back from `dataclasses.asdict` (as stored in checkpoints)."""
    from caps_rl.models.decoder import DecoderConfig
    from caps_rl.models.encoder import EncoderConfig
    from caps_rl.models.planner import PlannerConfig

    dec = dict(d["decoder"])
    dec["offroad_check_steps"] = tuple(
        dec.get("offroad_check_steps", DecoderConfig.offroad_check_steps)
    )
    return PlannerConfig(
        encoder=EncoderConfig(**d["encoder"]),
        decoder=DecoderConfig(**dec),
        target_key=d.get("target_key", "expert_plan"),
    )


def stage1_config_from_dict(d: dict):
    """`Stage1Config` back from `dataclasses.asdict` (one saved before FSQ: the VQ quantiser)."""
    from caps_rl.models.decoder import DecoderConfig
    from caps_rl.models.encoder import EncoderConfig
    from caps_rl.models.fsq import FSQConfig
    from caps_rl.models.planner import Stage1Config
    from caps_rl.models.rvq import RVQConfig
    from caps_rl.models.vq import VQConfig

    dec = dict(d["decoder"])
    dec["offroad_check_steps"] = tuple(
        dec.get("offroad_check_steps", DecoderConfig.offroad_check_steps)
    )
    return Stage1Config(
        encoder=EncoderConfig(**d["encoder"]),
        decoder=DecoderConfig(**dec),
        vq=VQConfig(**d["vq"]),
        vq_weight=d.get("vq_weight", 1.0),
        quantizer=d.get("quantizer", "vq"),
        fsq=FSQConfig(**d["fsq"]) if d.get("fsq") is not None else FSQConfig(),
        rvq=RVQConfig(**d["rvq"]) if d.get("rvq") is not None else RVQConfig(),
        future=d.get("future", "hindsight"),  # saved before the designs existed: the paper's
        conditional=d.get("conditional", False),
    )


def planner_entries(planner) -> dict[str, Any]:
    """The entries of a checkpoint dict that `load_planner` reads (merge them into any checkpoint)."""
    return {
        "format": PLANNER_FORMAT,
        "planner_cfg": asdict(planner.cfg),
        "planner": {k: v.detach().cpu() for k, v in planner.state_dict().items()},
    }


def save_checkpoint(path: str | os.PathLike, checkpoint: dict[str, Any]) -> Path:
    """`torch.save` to a temp file next to `path`, then rename: never a half-written checkpoint."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(checkpoint, tmp)
    os.replace(tmp, path)
    return path


def load_planner(path: str | os.PathLike, map_location: str | torch.device = "cpu"):
    """The `Planner` of a checkpoint written with `planner_entries` (train_offline, the trainer), in eval mode.

    Read with `caps_rl.checkpoint.load_checkpoint` (weights_only: nothing in the file runs). Every way
    the file can be wrong (missing, not a checkpoint, truncated, a stage I file, a config or weights
    that do not fit this version's scene contract) is a one-line `CheckpointError` naming the file.
    """
    from caps_rl.checkpoint import CheckpointError, load_checkpoint
    from caps_rl.models.planner import Planner

    what = "planner checkpoint"
    ckpt = load_checkpoint(path, what=what, map_location=map_location)
    if ckpt.get("format") != PLANNER_FORMAT:
        if "stage1" in ckpt and "planner" not in ckpt:
            problem = (
                "a stage I checkpoint (stage1_cfg + stage1), not a planner: give the planner.pt "
                "next to it or a train_offline checkpoint.pt"
            )
        else:
            problem = (
                f"not a caps-rl planner checkpoint: format {ckpt.get('format')!r}, "
                f"expected {PLANNER_FORMAT!r}"
            )
        raise CheckpointError(path, what, problem)
    return _checked_model(ckpt, path, what, "planner", planner_config_from_dict, Planner)


def trained_perception(path: str | os.PathLike) -> dict | None:
    """``{"perception": mode, "noise": {...}}`` the planner of a trainer's ``planner.pt`` was
    trained under, or None for a file that does not say (train_offline, runs before 2026-12-17)."""
    from caps_rl.checkpoint import load_checkpoint

    value = load_checkpoint(path, what="planner checkpoint").get("trained_perception")
    return dict(value) if isinstance(value, dict) else None


def _checked_model(ckpt: dict, path, what: str, key: str, config_from_dict, cls):
    """``cls`` built from ``ckpt[key + "_cfg"]`` with the weights ``ckpt[key]``, in eval mode; a
    config or weights that do not fit (this caps-rl's scene contract) are a CheckpointError."""
    from caps_rl.checkpoint import CheckpointError, reading, require_keys

    require_keys(ckpt, (f"{key}_cfg", key), path, what)
    with reading(path, f"{what}: its {key}_cfg"):
        cfg = config_from_dict(ckpt[f"{key}_cfg"])
    problem = scene_contract_mismatch(cfg)
    if problem:
        raise CheckpointError(path, what, f"does not fit this caps-rl's scene contract: {problem}")
    with reading(path, f"{what}: its {key}_cfg"):
        model = cls(cfg)
    weights = ckpt[key]
    if not isinstance(weights, dict):
        raise CheckpointError(path, what, f"its {key} weights are a {type(weights).__name__}")
    problem = _weights_mismatch(model.state_dict(), weights)
    if problem:
        raise CheckpointError(
            path, what, f"its weights do not fit its config and this caps-rl's scene: {problem}"
        )
    with reading(path, what):
        model.load_state_dict(weights)
    return model.eval()


def load_stage1(path: str | os.PathLike, map_location: str | torch.device = "cpu"):
    """The `Stage1Model` of a stage I file (the trainer's ``stage1.pt``, or a train_offline
    ``checkpoint.pt`` that holds ``stage1_cfg`` + ``stage1``), in eval mode.

    Read like `load_planner` (weights_only, nothing in the file runs); every way the file can be
    wrong is a one-line `CheckpointError` naming the file.
    """
    from caps_rl.checkpoint import CheckpointError, load_checkpoint
    from caps_rl.models.planner import Stage1Model

    what = "stage I checkpoint"
    ckpt = load_checkpoint(path, what=what, map_location=map_location)
    if ckpt.get("stage1") is None and ckpt.get("format") == PLANNER_FORMAT:
        raise CheckpointError(
            path,
            what,
            "a planner checkpoint without a stage I model (its sampler has no stage I): "
            "give the stage1.pt of a CAPS run",
        )
    return _checked_model(ckpt, path, what, "stage1", stage1_config_from_dict, Stage1Model)


def scene_contract_mismatch(cfg) -> str | None:
    """What of a `PlannerConfig` contradicts the scene contract (caps_rl.sim.scene), or None."""
    from caps_rl.sim.scene import FUTURE_STEPS

    dec = cfg.decoder
    if dec.future_steps != FUTURE_STEPS:
        return (
            f"decoder.future_steps={dec.future_steps}, the scene's plans have {FUTURE_STEPS} steps"
        )
    bad = [s for s in dec.offroad_check_steps if not 0 <= s < FUTURE_STEPS]
    if bad:
        return f"decoder.offroad_check_steps has {bad[0]}, outside the {FUTURE_STEPS} plan steps"
    return None


def _weights_mismatch(expected: dict, saved: dict) -> str | None:
    """The first entry whose presence or shape differs between a model's state_dict and a file's."""
    for key, want in expected.items():
        have = saved.get(key)
        if have is None:
            return f"no entry {key!r}"
        if not isinstance(have, torch.Tensor) or tuple(have.shape) != tuple(want.shape):
            shape = list(have.shape) if isinstance(have, torch.Tensor) else type(have).__name__
            return f"{key} is {shape} in the file, {list(want.shape)} here"
    extra = sorted(set(saved) - set(expected))
    if extra:
        return f"unexpected entry {extra[0]!r}"
    return None
