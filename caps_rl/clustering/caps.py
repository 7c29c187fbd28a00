"""CAPS labels: the code id (VQ or FSQ) of each sample's ego token under a trained stage I model.

The code of `z_e^ego` (the encoder saw past and hindsight future of ego, agents and map) is the
sample's cluster. Labels are computed in eval mode, chunk by chunk, and depend only on the model's
weights: the same model labels the same sample the same way (`Stage1Model.assign` touches no state).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from caps_rl.models.planner import PLANNER_IN_KEYS, STAGE1_EXTRA_KEYS, Stage1Model, cluster_ids

VQ_KEYS = PLANNER_IN_KEYS + STAGE1_EXTRA_KEYS  # what the stage I encoder reads


@dataclass
class VQClusterer:
    """Cluster ids = VQ code ids of a (trained) `Stage1Model`; `fit` is a no-op (stage I fits)."""

    model: Stage1Model
    batch_size: int = 1024
    name: str = "caps"
    keys: tuple = VQ_KEYS

    @property
    def num_clusters(self) -> int:
        return self.model.vq.n_codes

    def fit(self, samples: TensorDictBase | None = None) -> VQClusterer:
        return self

    def assign(self, samples: TensorDictBase) -> torch.Tensor:
        """int16 [B] code ids; deterministic for fixed weights."""
        return cluster_ids(self.model, samples, batch_size=self.batch_size)
