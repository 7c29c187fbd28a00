"""Trajectory-only baselines of the paper: k-means on end points and on the full 3 s trajectory.

Both look at the label trajectory alone (`expert_plan`, the trajectory the planner imitates), which is
exactly what CAPS argues is not enough: two samples with the same plan but a stalled car ahead in
one of them land in the same cluster here. scikit-learn's k-means fits the centres; features are in
metres in the ego frame (no rescaling: x and y are the same unit). Only the centres are kept (a
float32 tensor [K, D]): assignment is the nearest centre, as `KMeans.predict`, and a checkpoint
holds that tensor, not a pickled scikit-learn model (loading one must not run code).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDictBase

TRAJECTORY_KEY = "expert_plan"
# Above this many samples the exact k-means (full passes over the data) costs more than it buys.
MINIBATCH_ABOVE = 20_000
MINIBATCH_SIZE = 4096
N_INIT = 3


def _plans(samples: TensorDictBase | torch.Tensor) -> torch.Tensor:
    """[B, T, >=2] plans from a scene batch (its `expert_plan`) or a plan tensor."""
    plans = (
        samples.get(TRAJECTORY_KEY)
        if isinstance(samples, TensorDictBase)
        else torch.as_tensor(samples)
    )
    if plans.ndim != 3 or plans.shape[-1] < 2:
        raise ValueError(f"plans must be [B, T, >=2], got shape {tuple(plans.shape)}")
    return plans.detach().to("cpu", torch.float32)


def endpoint_features(plans: torch.Tensor) -> np.ndarray:
    """[B, T, 4] plans -> [B, 4]: first and last waypoint (x, y) in the ego frame [m]."""
    xy = plans[..., :2]
    return torch.cat([xy[:, 0], xy[:, -1]], dim=-1).numpy().astype(np.float32)


def anchor_features(plans: torch.Tensor) -> np.ndarray:
    """[B, T, 4] plans -> [B, 2 T]: every waypoint (x, y) of the 3 s plan [m]."""
    return plans[..., :2].flatten(1).numpy().astype(np.float32)


FEATURES = {"endpoint": endpoint_features, "anchor": anchor_features}


@dataclass
class KMeansClusterer:
    """Fits k-means on one trajectory feature and assigns every sample its nearest centre."""

    kind: str = "endpoint"
    num_clusters: int = 64
    seed: int = 0
    keys: tuple = (TRAJECTORY_KEY,)
    _centroids: torch.Tensor | None = field(default=None, repr=False)  # float32 [K, D]

    def __post_init__(self) -> None:
        if self.kind not in FEATURES:
            raise ValueError(f"kmeans kind={self.kind!r} is not one of {sorted(FEATURES)}")
        if not isinstance(self.num_clusters, int) or self.num_clusters < 1:
            raise ValueError(f"num_clusters={self.num_clusters!r} must be an int >= 1")

    @property
    def name(self) -> str:
        return self.kind

    @property
    def fitted(self) -> bool:
        return self._centroids is not None

    @property
    def centroids(self) -> torch.Tensor | None:
        """float32 [K, D]: the fitted centres in feature space (None before `fit`)."""
        return self._centroids

    def fit(self, samples: TensorDictBase | torch.Tensor) -> KMeansClusterer:
        """Fit on a scene batch (its `expert_plan`) or on plans [B, T, 4]. Deterministic in seed."""
        features = FEATURES[self.kind](_plans(samples))
        if len(features) < self.num_clusters:
            raise ValueError(
                f"{self.kind} k-means needs at least num_clusters={self.num_clusters} samples, "
                f"got {len(features)}"
            )
        # scikit-learn costs 1.5 s of import in every process (trainer, collector and eval workers)
        # and only this fit needs it
        from sklearn.cluster import KMeans, MiniBatchKMeans

        if len(features) > MINIBATCH_ABOVE:
            model = MiniBatchKMeans(
                self.num_clusters, random_state=self.seed, n_init=N_INIT, batch_size=MINIBATCH_SIZE
            )
        else:
            model = KMeans(self.num_clusters, random_state=self.seed, n_init=N_INIT)
        model.fit(features)
        self._centroids = torch.as_tensor(model.cluster_centers_, dtype=torch.float32).clone()
        return self

    def assign(self, samples: TensorDictBase | torch.Tensor) -> torch.Tensor:
        """int16 [B]: index of the nearest centre (Euclidean; the first of equally near ones)."""
        if self._centroids is None:
            raise RuntimeError(f"{self.kind} clusterer: call fit() before assign()")
        x = torch.from_numpy(FEATURES[self.kind](_plans(samples))).double()
        # exact distances (no matmul shortcut): the nearest centre, not a rounding artefact
        d = torch.cdist(x, self._centroids.double(), compute_mode="donot_use_mm_for_euclid_dist")
        labels = d.argmin(dim=1)
        return labels.to(torch.int16)

    # checkpoints: the centres as a tensor (no pickled scikit-learn model: loading runs no code)
    def state_dict(self) -> dict:
        return {
            "kind": self.kind,
            "num_clusters": self.num_clusters,
            "seed": self.seed,
            "centroids": None if self._centroids is None else self._centroids.clone(),
        }

    def load_state_dict(self, state: dict) -> None:
        if state["kind"] != self.kind or state["num_clusters"] != self.num_clusters:
            raise ValueError(
                f"k-means state is {state['kind']} K={state['num_clusters']}, "
                f"this clusterer is {self.kind} K={self.num_clusters}"
            )
        if "centroids" not in state:
            raise ValueError(
                "k-means state has no 'centroids' tensor (a checkpoint of an older caps-rl that "
                "pickled the scikit-learn model, which is not loaded: it could run code)"
            )
        centroids = state["centroids"]
        if centroids is not None:
            if (
                not isinstance(centroids, torch.Tensor)
                or not centroids.is_floating_point()
                or centroids.ndim != 2
                or centroids.shape[0] != self.num_clusters
            ):
                shape = list(getattr(centroids, "shape", ()))
                raise ValueError(
                    f"k-means centroids must be a float tensor [{self.num_clusters}, D], "
                    f"got {type(centroids).__name__} {shape}"
                )
            centroids = centroids.to(torch.float32).clone()
        self.seed = state["seed"]
        self._centroids = centroids
