"""Training-step helpers shared by the two stages: batches, importance weights, draw statistics.

The losses themselves live with the models (TNT's target / offset / trajectory / score terms and
the VQ terms, per sample); here is what a training step adds around them: moving only the keys a
model reads to its device, the importance weights a sampler attached (`priority_weight`, the key
TorchRL's own losses read), and the statistics of what the sampler drew (rare families, critical
frames), which is the quantity CAPS is meant to change.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import torch
from tensordict import TensorDictBase

from caps_rl.models.planner import PLANNER_IN_KEYS, STAGE1_EXTRA_KEYS
from caps_rl.sim.scenarios import FAMILIES
from caps_rl.sim.scene import rare_family_ids

WEIGHT_KEY = "priority_weight"
PLANNER_KEYS = (*PLANNER_IN_KEYS, "expert_plan")
STAGE1_KEYS = (*PLANNER_IN_KEYS, *STAGE1_EXTRA_KEYS)


def model_batch(
    batch: TensorDictBase, keys: Iterable, device: torch.device | str
) -> TensorDictBase:
    """The entries a model reads, on its device (the rest of a drawn batch stays where it is)."""
    return batch.select(*keys).to(device)


def importance_weights(batch: TensorDictBase, use: bool = True) -> torch.Tensor | None:
    """The sampler's importance weights [B] (`priority_weight`) if present and wanted, else None."""
    if not use or WEIGHT_KEY not in batch.keys():
        return None
    w = batch.get(WEIGHT_KEY).reshape(-1).float()
    return w if w.numel() == batch.batch_size[0] else None


class DrawStats:
    """Running counts of what stage II drew: rare families, critical frames, clusters, families."""

    def __init__(self, num_families: int | None = None) -> None:
        self.families = FAMILIES
        self.rare = rare_family_ids()
        self.n = 0
        self.rare_n = 0
        self.critical_n = 0
        self.expert_n = 0
        self.family_counts = torch.zeros(num_families or len(FAMILIES), dtype=torch.long)
        self.clusters: set[int] = set()
        self.weight_sum = 0.0

    def add(self, batch: TensorDictBase, weights: torch.Tensor | None = None) -> None:
        fam = batch.get(("meta", "family")).reshape(-1).long()
        self.n += fam.numel()
        self.rare_n += int(torch.isin(fam, self.rare).sum())
        self.critical_n += int(batch.get(("meta", "critical")).reshape(-1).sum())
        if "expert_driven" in batch.keys():
            self.expert_n += int(batch.get("expert_driven").reshape(-1).sum())
        ok = (fam >= 0) & (fam < len(self.family_counts))
        self.family_counts += torch.bincount(fam[ok], minlength=len(self.family_counts))
        if "cluster_id" in batch.keys():
            self.clusters.update(batch.get("cluster_id").reshape(-1).tolist())
        self.weight_sum += float(weights.sum()) if weights is not None else float(fam.numel())

    def as_dict(self) -> dict[str, float]:
        n = max(self.n, 1)
        out = {
            "draws": self.n,
            "rare_share": self.rare_n / n,
            "critical_share": self.critical_n / n,
            "expert_share": self.expert_n / n,
            "clusters_drawn": len(self.clusters - {-1}),
            "mean_weight": self.weight_sum / n,
        }
        for i, name in enumerate(self.families):
            out[f"family_share/{name}"] = int(self.family_counts[i]) / n
        return out


def finite_or_raise(loss: torch.Tensor, step: int, stage: str) -> None:
    """A non-finite loss stops training with a message (it would poison the weights)."""
    value = float(loss.detach())
    if not math.isfinite(value):
        raise FloatingPointError(f"{stage}: non-finite loss {value} at step {step}")
