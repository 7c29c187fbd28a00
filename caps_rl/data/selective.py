"""Selective capture at collection time (``collect.selective``).

A new sample of cluster ``c`` enters the buffer with probability

    p = clamp(target_share / share(c), min_keep, 1),   share(c) = n_c / n   (the buffer as stored)

so every sample of a cluster under ``target_share`` of the buffer is kept and a cluster above it is
thinned in proportion (a cluster at 4 x the target keeps about 1 in 4), never below ``min_keep``. A
fixed-capacity buffer then fills with context diversity instead of cruising. Kept always: samples
with no cluster yet (id -1: round 0, before any stage I fit), samples of a cluster the buffer does
not hold, every sample while the buffer holds no labelled sample.

Determinism: the keep/drop draw of a sample is ``u < p`` with ``u`` a pure function of (run seed,
episode id, step): the same sample gets the same ``u`` whatever the order, batching or process it is
inserted in, so a resumed run (same buffer, same labels, same episodes) keeps exactly what the
uninterrupted run kept. Episode ids are unique over a run (they encode the round).

The shares are those of the buffer as it stands when an episode is inserted (its own samples are not
counted). When the buffer is full, TorchRL's round-robin writer overwrites the oldest slot whatever
its cluster: capture decides what enters, not what leaves (see README, "Selective capture").
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from caps_rl.sim.scene import rare_family_ids

CAPTURE_STREAM = 0x5E1EC7  # the keep/drop draws' own stream in the run's seed sequence


def keep_probability(ids: Tensor, counts: Tensor, target_share: float, min_keep: float) -> Tensor:
    """Keep probability ``[B]`` (float64) of new samples with cluster ids ``ids [B]`` given the
    buffer's per-cluster counts ``counts [K]`` (see the module docstring)."""
    ids = torch.as_tensor(ids).long().reshape(-1)
    counts = torch.as_tensor(counts, dtype=torch.float64).reshape(-1)
    p = torch.ones(ids.shape, dtype=torch.float64)
    total = float(counts.sum())
    known = (ids >= 0) & (ids < len(counts))
    if total <= 0 or not bool(known.any()):
        return p
    share = counts[ids[known]] / total
    ratio = torch.where(share > 0, target_share / share.clamp_min(1e-300), 1.0)
    p[known] = ratio.clamp(min=min_keep, max=1.0)
    return p


def keep_draws(seed: int, episodes: Tensor, steps: Tensor) -> Tensor:
    """``u [B]`` in [0, 1) (float64): one draw per sample, a function of (seed, episode, step) only."""
    episodes = torch.as_tensor(episodes).long().reshape(-1)
    steps = torch.as_tensor(steps).long().reshape(-1)
    if len(episodes) != len(steps):
        raise ValueError(f"{len(episodes)} episode ids for {len(steps)} steps")
    if len(steps) and int(steps.min()) < 0:
        raise ValueError(f"steps must be >= 0, got {int(steps.min())}")
    u = torch.empty(len(steps), dtype=torch.float64)
    for ep in torch.unique(episodes).tolist():
        where = episodes == ep
        rng = np.random.default_rng((int(seed), CAPTURE_STREAM, int(ep) % 2**63))
        table = torch.from_numpy(rng.random(int(steps[where].max()) + 1))
        u[where] = table[steps[where]]
    return u


def buffer_composition(ids: Tensor, families: Tensor | None = None) -> dict[str, float | None]:
    """Cluster entropy (nats) and perplexity of the labelled ids of a buffer, and the share of its
    samples from the rare families (``meta.family``); None where there is nothing to measure."""
    ids = torch.as_tensor(ids).long().reshape(-1)
    labelled = ids[ids >= 0]
    out: dict[str, float | None] = {
        "cluster_entropy": None,
        "cluster_perplexity": None,
        "rare_share": None,
    }
    if labelled.numel():
        p = torch.bincount(labelled).double()
        p = p[p > 0] / labelled.numel()
        entropy = max(0.0, float(-(p * p.log()).sum()))  # not -0.0 for one cluster
        out.update(cluster_entropy=entropy, cluster_perplexity=math.exp(entropy))
    if families is not None and torch.as_tensor(families).numel():
        fam = torch.as_tensor(families).long().reshape(-1)
        out["rare_share"] = float(torch.isin(fam, rare_family_ids()).double().mean())
    return out


@dataclass
class CaptureStats:
    """What selective capture did over a round: samples offered and kept, in total and per cluster."""

    offered: int = 0
    kept: int = 0
    by_cluster: dict[int, list[int]] = field(default_factory=dict)  # id -> [offered, kept]
    min_probability: float = 1.0

    def add(self, ids: Tensor, keep: Tensor, probability: Tensor) -> None:
        ids = torch.as_tensor(ids).long().reshape(-1)
        keep = torch.as_tensor(keep).bool().reshape(-1)
        self.offered += len(ids)
        self.kept += int(keep.sum())
        if len(ids):
            self.min_probability = min(self.min_probability, float(probability.min()))
        for c, k in zip(ids.tolist(), keep.tolist(), strict=True):
            row = self.by_cluster.setdefault(int(c), [0, 0])
            row[0] += 1
            row[1] += int(k)

    @property
    def kept_fraction(self) -> float:
        return self.kept / self.offered if self.offered else 1.0

    def thinned(self) -> dict[str, list[int]]:
        """[offered, kept] of each cluster that lost samples, by id (a str: JSON keys)."""
        return {str(c): list(v) for c, v in sorted(self.by_cluster.items()) if v[1] < v[0]}

    def as_dict(self) -> dict[str, float]:
        return {
            "offered": self.offered,
            "kept": self.kept,
            "dropped": self.offered - self.kept,
            "kept_fraction": self.kept_fraction,
            "clusters_offered": len(self.by_cluster),
            "clusters_thinned": len(self.thinned()),
            "min_keep_probability": self.min_probability,
        }


__all__ = [
    "CAPTURE_STREAM",
    "CaptureStats",
    "buffer_composition",
    "keep_draws",
    "keep_probability",
]
