"""Stage I: fit the generative planner through the VQ bottleneck, then label every stored sample.

`Stage1Model` (encoder with hindsight futures -> VQ on the ego token -> TNT reconstructing the ego
future) trains on uniform draws from the buffer: stage I should learn the natural data distribution,
whatever sampler stage II uses (the draws bypass the buffer's sampler and use this phase's own
generator). The model and optimiser belong to the caller, so calling again warm-starts (the
continual trainer re-fits every `stage1_every` rounds). Afterwards every stored sample gets its VQ
code as `cluster_id` and the sampler is updated (`SamplingStrategy.recluster`, or the VQ labeller
directly when no strategy is given).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tqdm import tqdm

from caps_rl.clustering.caps import VQClusterer
from caps_rl.clustering.registry import label_stats
from caps_rl.data.buffer import reassign_clusters
from caps_rl.models.vq import code_usage
from caps_rl.train.common import StageRunConfig, StepStats, clip_and_step, make_optimizer, resolve
from caps_rl.train.losses import STAGE1_KEYS, finite_or_raise, model_batch

LOG_KEYS = (
    "loss",
    "planner_loss",
    "vq_loss",
    "vq_recon",
    "vq_commitment",
    "tnt_target",
    "tnt_offset",
    "tnt_traj",
    "tnt_score",
)


@dataclass
class Stage1RunConfig(StageRunConfig):
    steps: int = 200
    batch_size: int = 64
    relabel: bool = True  # label the whole buffer after training
    relabel_batch_size: int = 256  # scenes per forward pass when labelling


def run_stage1(
    model,
    buffer,
    cfg=None,
    *,
    optimizer=None,
    strategy=None,
    resume: dict | None = None,
    save_every: int = 0,
    save: Callable[[dict], None] | None = None,
) -> dict[str, float]:
    """Train `model` (a `Stage1Model`) `cfg.steps` steps on uniform buffer draws, then relabel.

    cfg: `Stage1RunConfig` or any object/dict with its field names. optimizer: kept by the caller
    for warm starts (None: a fresh AdamW with cfg.lr). strategy: the `SamplingStrategy` whose
    `recluster` writes the labels (None: VQ labels written directly). Returns scalars: mean and
    first/last losses, perplexity, live codes, restarts, samples/s, label statistics.

    A long fit can be checkpointed inside the phase (an offline cell's stage I is up to an hour):
    every ``save_every`` steps ``save`` gets the phase's state (`progress_state`: the step, model,
    optimiser, draw generator, torch's RNG, the running statistics), and ``resume`` = such a state
    continues from it; the end is the uninterrupted fit's, bit for bit on one machine (the VQ's
    restart generator is a function of its own state).
    """
    cfg = resolve(cfg, Stage1RunConfig)
    n = len(buffer)
    if n == 0:
        raise ValueError("run_stage1: the buffer is empty")
    device = torch.device(cfg.device)
    model.to(device).train()
    optimizer = optimizer or make_optimizer(model, cfg)
    gen = torch.Generator().manual_seed(cfg.seed if cfg.seed is not None else torch.seed() % 2**31)

    step_stats = StepStats(LOG_KEYS)
    start = 0
    if resume is not None:
        start = int(resume["step"])
        if not 0 < start < cfg.steps:
            raise ValueError(f"run_stage1: resume at step {start} of a {cfg.steps}-step phase")
        model.load_state_dict(resume["model"])
        optimizer.load_state_dict(resume["optimizer"])
        gen.set_state(resume["generator"])
        torch.set_rng_state(resume["torch_rng"])
        step_stats.load_state_dict(resume["stats"])
    t0 = time.perf_counter()
    bar = tqdm(
        range(start, cfg.steps),
        desc="stage I",
        unit="step",
        disable=not cfg.progress,
        dynamic_ncols=True,
        initial=start,
        total=cfg.steps,
    )
    out = {}
    for step in bar:
        idx = torch.randint(n, (cfg.batch_size,), generator=gen)
        batch = model_batch(buffer.storage.get(idx), STAGE1_KEYS, device)
        out = model(batch)
        finite_or_raise(out["loss"], step, "stage I")
        optimizer.zero_grad(set_to_none=True)
        out["loss"].backward()
        grad_norm = clip_and_step(model, optimizer, cfg.grad_clip)
        loss = step_stats.add(step, out, grad_norm)
        if step % 10 == 0:
            bar.set_postfix(
                loss=f"{loss:.3f}",
                ppl=f"{float(out['perplexity']):.1f}",
                live=int(out["live_codes"]),
            )
        done = step + 1
        if save is not None and save_every > 0 and done % save_every == 0 and done < cfg.steps:
            save(progress_state(done, model, optimizer, gen, step_stats))
    bar.close()
    train_s = time.perf_counter() - t0
    stats = step_stats.summary(cfg.steps)
    stats.update(
        perplexity=model.vq.perplexity,
        live_codes=model.vq.live_codes,
        restarts=model.vq.restarts,
        train_s=train_s,  # this process's part of the fit (all of it unless resumed)
        samples_per_s=(cfg.steps - start) * cfg.batch_size / train_s if train_s > 0 else 0.0,
    )
    if cfg.relabel:
        stats.update(
            relabel(
                model, buffer, strategy, batch_size=cfg.relabel_batch_size, progress=cfg.progress
            )
        )
    return stats


def progress_state(step: int, model, optimizer, gen: torch.Generator, stats: StepStats) -> dict:
    """A stage I fit after ``step`` steps, as `run_stage1`'s ``resume`` takes it (tensors and
    plain values only: it loads with ``weights_only=True``)."""
    return {
        "step": step,
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "generator": gen.get_state(),
        "torch_rng": torch.get_rng_state(),
        "stats": stats.state_dict(),
    }


def relabel(
    model, buffer, strategy=None, *, batch_size: int = 256, progress: bool = False
) -> dict[str, float]:
    """Cluster ids of every stored sample from `model`'s VQ codes; sampler updated. Returns stats."""
    t0 = time.perf_counter()
    if strategy is not None and strategy.labels == "vq":
        label = strategy.recluster(buffer, model, batch_size=batch_size, progress=progress)
        ids = buffer.storage._storage.get("cluster_id")[: len(buffer)]
    else:
        ids = reassign_clusters(
            buffer,
            VQClusterer(model, batch_size=batch_size),
            batch_size=batch_size,
            progress=progress,
        )
        label = label_stats(ids, model.vq.n_codes)
    perplexity, used = code_usage(torch.as_tensor(ids).long(), model.vq.n_codes)
    wall = time.perf_counter() - t0
    return {
        **label,
        "buffer_perplexity": perplexity,
        "buffer_codes_used": used,
        "relabel_s": wall,
        "relabel_samples_per_s": len(buffer) / wall if wall > 0 else 0.0,
    }
