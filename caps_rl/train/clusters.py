"""The run's sampling strategy and the cluster views of its buffer that the logger and the gallery
draw: counts and draw probabilities per cluster, example scenes per cluster, the planner's plans."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from caps_rl.clustering import make_sampler
from caps_rl.clustering.diagnostics import cluster_diagnostics, headline
from caps_rl.config import (
    TrainConfig,
)
from caps_rl.data.buffer import stored_column
from caps_rl.data.selective import buffer_composition
from caps_rl.models.planner import PLANNER_IN_KEYS


def pick_examples(
    ids: torch.Tensor, clusters: list[int], per_cluster: int
) -> dict[int, torch.Tensor]:
    """Up to ``per_cluster`` slots of each cluster in ``ids`` (evenly spaced over the buffer)."""
    out: dict[int, torch.Tensor] = {}
    if per_cluster <= 0:
        return out
    for c in clusters:
        where = torch.nonzero(ids == c).reshape(-1)
        if len(where) == 0:
            continue
        out[c] = where[
            torch.linspace(0, len(where) - 1, min(per_cluster, len(where))).round().long()
        ]
    return out


@torch.no_grad()
def plans_of(planner, examples: Mapping[int, list], device: Any = "cpu") -> dict[int, list]:
    """The planner's plan for each example scene (drawn beside the expert's)."""
    was_training = planner.training
    planner.eval()
    try:
        out = {}
        for c, scenes in examples.items():
            batch = torch.stack([s.select(*PLANNER_IN_KEYS) for s in scenes]).to(device)
            out[c] = list(planner.plan(batch).cpu())
        return out
    finally:
        planner.train(was_training)


def cluster_stats(ids: torch.Tensor, num_clusters: int, sampler: Any = None) -> dict:
    """Counts per cluster of stored cluster ids, per-cluster draw probability (the sampler's
    ``stats()`` where it has one, else the count share) and per-item weight (max 1)."""
    k = num_clusters
    ids = ids.long()
    labelled = ids[ids >= 0]
    if labelled.numel() and int(labelled.max()) >= k:  # a labeller with more codes than clusters
        raise ValueError(
            f"cluster id {int(labelled.max())} is outside sampler.num_clusters={k} (ids 0..{k - 1})"
        )
    counts = torch.bincount(labelled, minlength=k).numpy()
    stats = sampler.stats() if hasattr(sampler, "stats") else None
    if stats is not None:
        probs = np.asarray(stats["cluster_probability"], dtype=np.float64)
    else:
        probs = counts / max(counts.sum(), 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_item = np.where(counts > 0, probs / np.maximum(counts, 1), 0.0)
    weights = per_item / per_item.max() if per_item.max() > 0 else per_item
    return {"counts": counts, "probs": probs, "weights": weights, "stats": stats}


def make_strategy(cfg: TrainConfig):
    """The run's SamplingStrategy (its TorchRL sampler) of a config."""
    s = cfg.sampler
    return make_sampler(
        s.name,
        cfg.buffer.capacity,
        num_clusters=s.num_clusters,
        alpha=s.alpha,
        beta=s.beta,
        weighting=s.weighting,
        nested_inner=s.nested_inner,
        unlabelled_priority=s.unlabelled_priority,
        per_alpha=s.per_alpha,
        per_beta=s.per_beta,
        per_eps=s.per_eps,
        seed=cfg.seed,
    )


def buffer_cluster_stats(rb, s) -> dict:
    """What the logger shows of a buffer's clusters (``s``: the run's ``sampler`` config): counts
    per cluster, per-cluster draw probability and per-item weight, the composition scalars and the
    whole-buffer cluster diagnostics."""
    k = s.num_clusters
    ids = stored_column(rb, "cluster_id").long() if len(rb) else torch.zeros(0, dtype=torch.long)
    cs = cluster_stats(ids, k, rb.sampler)
    counts, stats = cs["counts"], cs["stats"]
    scalars = {
        "sampler/buffer_size": float(len(rb)),
        "sampler/unlabelled": float((ids < 0).sum()),
        "sampler/live_clusters": float((counts > 0).sum()),
    }
    if stats is not None:
        scalars["sampler/effective_sample_size"] = float(stats["effective_sample_size"])
        scalars["sampler/ess_fraction"] = float(stats["ess_fraction"])
        scalars["sampler/max_cluster_probability"] = float(stats["max_cluster_probability"])

    families = stored_column(rb, ("meta", "family")) if len(rb) else None
    composition = buffer_composition(ids, families)
    for name, value in composition.items():  # what selective capture is meant to raise
        if value is not None:
            scalars[f"sampler/{name}"] = float(value)
    diagnostics = None
    if bool((ids >= 0).any()):  # does the clustering give CAPS leverage (whole buffer)?
        critical = stored_column(rb, ("meta", "critical"))
        nested = s.nested_inner if s.weighting == "nested" else None
        diagnostics = headline(cluster_diagnostics(ids, families, critical, k, nested_inner=nested))
        scalars.update({f"clusters/{name}": v for name, v in diagnostics.items()})
    return {
        "scalars": scalars,
        "composition": composition,
        "diagnostics": diagnostics,
        "counts": counts,
        "probs": cs["probs"],
        "weights": cs["weights"],
        "ids": ids,
    }
