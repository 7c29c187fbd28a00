"""Trajectory-only baselines of the paper: k-means on end points and on the full 3 s trajectory.

Both look at the label trajectory alone (`expert_plan`, the trajectory the planner imitates), which is
exactly what CAPS argues is not enough: two samples with the same plan but a stalled car ahead in
one of them land in the same cluster here. scikit-learn's k-means does the work; features are in
metres in the ego frame (no rescaling: x and y are the same unit).
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field

import numpy as np
import torch
from sklearn.cluster import KMeans, MiniBatchKMeans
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
    _model: KMeans | MiniBatchKMeans | None = field(default=None, repr=False)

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
        return self._model is not None

    def fit(self, samples: TensorDictBase | torch.Tensor) -> KMeansClusterer:
        """Fit on a scene batch (its `expert_plan`) or on plans [B, T, 4]. Deterministic in seed."""
        features = FEATURES[self.kind](_plans(samples))
        if len(features) < self.num_clusters:
            raise ValueError(
                f"{self.kind} k-means needs at least num_clusters={self.num_clusters} samples, "
                f"got {len(features)}"
            )
        if len(features) > MINIBATCH_ABOVE:
            model = MiniBatchKMeans(
                self.num_clusters, random_state=self.seed, n_init=N_INIT, batch_size=MINIBATCH_SIZE
            )
        else:
            model = KMeans(self.num_clusters, random_state=self.seed, n_init=N_INIT)
        self._model = model.fit(features)
        return self

    def assign(self, samples: TensorDictBase | torch.Tensor) -> torch.Tensor:
        """int16 [B]: index of the nearest centre."""
        if self._model is None:
            raise RuntimeError(f"{self.kind} clusterer: call fit() before assign()")
        labels = self._model.predict(FEATURES[self.kind](_plans(samples)))
        return torch.as_tensor(labels, dtype=torch.int16)

    # checkpoints: the fitted scikit-learn model as pickled bytes
    def state_dict(self) -> dict:
        return {
            "kind": self.kind,
            "num_clusters": self.num_clusters,
            "seed": self.seed,
            "model": None if self._model is None else pickle.dumps(self._model),
        }

    def load_state_dict(self, state: dict) -> None:
        if state["kind"] != self.kind or state["num_clusters"] != self.num_clusters:
            raise ValueError(
                f"k-means state is {state['kind']} K={state['num_clusters']}, "
                f"this clusterer is {self.kind} K={self.num_clusters}"
            )
        self.seed = state["seed"]
        self._model = None if state["model"] is None else pickle.loads(state["model"])
