"""One interface for every way stage II draws its samples: `make_sampler(name, capacity, ...)`.

| name | TorchRL sampler | cluster ids from | stage I |
| --- | --- | --- | --- |
| `caps` | CAPSPrioritizedSampler | VQ code of the stage I ego token | full context |
| `caps_no_agents` | CAPSPrioritizedSampler | VQ code, agents removed from stage I | ablation |
| `caps_no_agents_map` | CAPSPrioritizedSampler | VQ code, agents and map removed | ablation |
| `endpoint` | CAPSPrioritizedSampler | k-means on first + last plan point | no |
| `anchor` | CAPSPrioritizedSampler | k-means on the whole 3 s plan | no |
| `caps_oracle` | CAPSPrioritizedSampler | privileged (family, critical) pair | no (control) |
| `per` | PrioritizedSampler | (priority = per-sample imitation loss) | no |
| `uniform` | RandomSampler | - | no |

The cluster-based baselines share the CAPS sampler (frequency priority per cluster) and differ only
in where the ids come from, which is the paper's comparison. A `SamplingStrategy` carries the
sampler and says what to do on (re)clustering (`recluster`), how to label new samples online
(`label`), and what to do after each stage II step (`after_step`: PER priorities).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import RandomSampler
from torchrl.data.replay_buffers.samplers import Sampler

from caps_rl.clustering.caps import VQClusterer
from caps_rl.clustering.kmeans import KMeansClusterer
from caps_rl.clustering.oracle import OracleClusterer
from caps_rl.clustering.per import (
    PER_ALPHA,
    PER_BETA,
    PER_EPS,
    make_per_sampler,
    update_loss_priority,
)
from caps_rl.data.buffer import reassign_clusters, stored_column
from caps_rl.data.sampler import CAPSPrioritizedSampler
from caps_rl.sim.contract import UNLABELLED

# name -> (labels, stage I variant or k-means kind)
STRATEGIES: dict[str, tuple[str | None, str | None]] = {
    "caps": ("vq", "caps"),
    "caps_no_agents": ("vq", "no_agents"),
    "caps_no_agents_map": ("vq", "no_agents_map"),
    "caps_oracle": ("oracle", "family_critical"),
    "uniform": (None, None),
    "endpoint": ("kmeans", "endpoint"),
    "anchor": ("kmeans", "anchor"),
    "per": (None, None),
}
NAMES = tuple(STRATEGIES)  # the sampler names (sampler.name), in the order errors list them


def label_stats(ids: torch.Tensor, num_clusters: int) -> dict[str, float]:
    """Clusters used, perplexity and largest-cluster share of a labelling (unlabelled ignored)."""
    ids = torch.as_tensor(ids).long().reshape(-1)
    ids = ids[ids >= 0]
    if ids.numel() == 0:
        return {"clusters_used": 0, "label_perplexity": 0.0, "largest_cluster_share": 0.0}
    counts = torch.bincount(ids, minlength=num_clusters).double()
    p = counts / counts.sum()
    entropy = -(p[p > 0] * p[p > 0].log()).sum().item()
    return {
        "clusters_used": int((counts > 0).sum()),
        "label_perplexity": math.exp(entropy),
        "largest_cluster_share": float(p.max()),
    }


@dataclass
class SamplingStrategy:
    """A sampler plus what to do on (re)clustering, on new samples and after each stage II step."""

    name: str
    sampler: Sampler
    labels: str | None  # "vq" | "kmeans" | "oracle" | None
    variant: str | None  # stage I variant (vq) or k-means kind
    num_clusters: int = 64
    seed: int = 0
    clusterer: Any = field(default=None, repr=False)

    @property
    def needs_stage1(self) -> bool:
        """Stage I must run (and its model be passed to `recluster`) for this strategy."""
        return self.labels == "vq"

    @property
    def stage1_variant(self) -> str | None:
        """`Stage1Config.variant` name: caps | no_agents | no_agents_map (None: no stage I)."""
        return self.variant if self.labels == "vq" else None

    @property
    def per(self) -> bool:
        return self.name == "per"

    def recluster(
        self, rb, stage1_model=None, *, batch_size: int = 1024, progress: bool = False
    ) -> dict[str, float]:
        """(Re)fit the clusterer on the whole buffer, rewrite every `cluster_id`, update the sampler.

        vq: labels from `stage1_model` (required); kmeans: k-means re-fitted on the stored plans;
        otherwise nothing to do. Returns label statistics for logging.
        """
        if self.labels is None or len(rb) == 0:
            return {}
        if self.labels == "vq":
            if stage1_model is None:
                raise ValueError(
                    f"sampler={self.name!r} re-clusters with a stage I model: pass stage1_model"
                )

            self.clusterer = VQClusterer(stage1_model, batch_size=batch_size)
        elif self.labels == "oracle":
            self.clusterer = OracleClusterer(self.num_clusters)
        else:
            plans = stored_column(rb, "expert_plan")
            self.clusterer = KMeansClusterer(self.variant, self.num_clusters, self.seed).fit(plans)
        ids = reassign_clusters(rb, self.clusterer, batch_size=batch_size, progress=progress)
        return label_stats(ids, self.num_clusters)

    def label(self, samples: TensorDictBase) -> torch.Tensor:
        """int16 [B] cluster ids of new samples under the current clusterer (-1 before any fit)."""
        n = samples.batch_size[0]
        if self.clusterer is None:
            return torch.full((n,), UNLABELLED, dtype=torch.int16)
        return self.clusterer.assign(samples)

    def after_step(self, rb, batch: TensorDictBase, per_sample_loss: torch.Tensor) -> None:
        """Stage II hook: PER priorities := per-sample imitation loss of the drawn samples."""
        if self.per:
            update_loss_priority(rb, batch.get("index"), per_sample_loss)

    def state_dict(self) -> dict:
        """What to checkpoint besides the sampler itself (k-means centres; VQ lives in stage I)."""
        state = {"name": self.name, "num_clusters": self.num_clusters, "seed": self.seed}
        if isinstance(self.clusterer, KMeansClusterer):
            state["kmeans"] = self.clusterer.state_dict()
        return state

    def load_state_dict(self, state: dict, stage1_model=None) -> None:
        if state["name"] != self.name:
            raise ValueError(f"strategy state is for sampler={state['name']!r}, not {self.name!r}")
        if "kmeans" in state:
            self.clusterer = KMeansClusterer(self.variant, self.num_clusters, self.seed)
            self.clusterer.load_state_dict(state["kmeans"])
        elif self.labels == "oracle":
            self.clusterer = OracleClusterer(self.num_clusters)
        elif self.labels == "vq" and stage1_model is not None:
            self.clusterer = VQClusterer(stage1_model)


def make_sampler(
    name: str,
    capacity: int,
    *,
    num_clusters: int = 64,
    alpha: float = 1.0,
    beta: float = 0.0,
    weighting: str = "inverse",
    unlabelled_priority: float | str = "cluster",
    effective_number_beta: float = 0.999,
    nested_inner: int = 8,
    per_alpha: float = PER_ALPHA,
    per_beta: float = PER_BETA,
    per_eps: float = PER_EPS,
    seed: int = 0,
) -> SamplingStrategy:
    """The `SamplingStrategy` registered as `name` over a buffer of `capacity` slots.

    alpha, beta, weighting, unlabelled_priority, effective_number_beta (its `b`): the CAPS
    sampler's (cluster strategies);
    per_alpha, per_beta, per_eps: PrioritizedSampler's (per); seed: k-means.
    """
    if name not in STRATEGIES:
        raise ValueError(f"unknown sampler {name!r}; valid: {', '.join(NAMES)}")
    if not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity must be a positive int, got {capacity!r}")
    if not isinstance(num_clusters, int) or num_clusters < 1:
        raise ValueError(f"num_clusters must be a positive int, got {num_clusters!r}")
    labels, variant = STRATEGIES[name]
    if labels == "oracle":
        OracleClusterer(num_clusters)  # enough clusters for every (family, critical) pair
    if labels is not None:
        sampler = CAPSPrioritizedSampler(
            capacity,
            num_clusters=num_clusters,
            alpha=alpha,
            beta=beta,
            weighting=weighting,
            nested_inner=nested_inner,
            unlabelled_priority=unlabelled_priority,
            b=effective_number_beta,
        )
    elif name == "per":
        sampler = make_per_sampler(capacity, per_alpha, per_beta, per_eps)
    else:
        sampler = RandomSampler()
    return SamplingStrategy(name, sampler, labels, variant, num_clusters, seed)
