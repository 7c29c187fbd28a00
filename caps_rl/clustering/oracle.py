"""Privileged cluster ids: (scenario family, expert-critical frame), a control for CAPS's clusters.

CAPS can only help if its clusters separate the rare situations. `caps_oracle` hands the CAPS
sampler the clusters a perfect stage I would find at best: one per (family, critical) pair, from
what the simulator and the expert know (``meta.family``, ``meta.critical``). No learned model can
see these at test time, and none needs to: the ids are used only to weight training draws. If
re-weighting even these clusters does not raise SR, the bottleneck is the re-weighting, not stage I.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from caps_rl.sim.scenarios import FAMILIES

ORACLE_CLUSTERS = 2 * len(FAMILIES)  # id = 2 * family index + critical


@dataclass
class OracleClusterer:
    """Cluster id ``2 * family + critical`` of each sample; nothing to fit."""

    num_clusters: int = 64

    def __post_init__(self) -> None:
        if not isinstance(self.num_clusters, int) or self.num_clusters < ORACLE_CLUSTERS:
            raise ValueError(
                f"sampler.num_clusters={self.num_clusters!r} is below the {ORACLE_CLUSTERS} "
                f"(family, critical) clusters of the oracle labeller"
            )

    @property
    def name(self) -> str:
        return "oracle"

    def assign(self, samples: TensorDictBase) -> torch.Tensor:
        """int16 [B]; -1 (unlabelled) for a sample without a family."""
        family = samples.get(("meta", "family")).long().reshape(-1)
        critical = samples.get(("meta", "critical")).long().reshape(-1)
        ids = 2 * family + critical
        return torch.where(family >= 0, ids, torch.full_like(ids, -1)).to(torch.int16)


__all__ = ["ORACLE_CLUSTERS", "OracleClusterer"]
