"""Where stage II's samples come from: CAPS VQ labels, trajectory k-means, PER, uniform."""

from caps_rl.clustering.kmeans import KMeansClusterer
from caps_rl.clustering.registry import (
    NAMES,
    STRATEGIES,
    SamplingStrategy,
    label_stats,
    make_sampler,
)

__all__ = [
    "NAMES",
    "STRATEGIES",
    "KMeansClusterer",
    "SamplingStrategy",
    "label_stats",
    "make_sampler",
]
