"""Confidence intervals for closed-loop scores: a two-level bootstrap over seeds, then scenarios.

A benchmark cell is one training seed evaluated on a fixed list of scenarios. Two sources of
variance matter: which seed trained the planner (the same config swings by 20 points of success
rate between seeds here) and which scenarios were drawn. The two-level (hierarchical) bootstrap
resamples both: draw as many seeds as there are, with replacement; inside each drawn seed draw as
many of its scenarios as it has, with replacement; the statistic is the mean over everything drawn.
The interval is the percentile interval of that statistic over the resamples. With one seed (the
expert, a rule-based planner) only scenarios are resampled.

Pure functions of numpy arrays; the generator is seeded, so a report regenerates byte for byte.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

N_BOOT = 4000  # resamples (the 2.5 / 97.5 percentiles move by < 0.2 points beyond this)
CI_LEVEL = 0.95
BOOT_SEED = 20261216  # fixed: the same cells give the same intervals


def hierarchical_bootstrap(
    per_seed: Sequence[np.ndarray],
    *,
    n_boot: int = N_BOOT,
    level: float = CI_LEVEL,
    seed: int = BOOT_SEED,
) -> tuple[float, float, float]:
    """(mean, lo, hi) of the mean of per-scenario values, seeds then scenarios resampled.

    per_seed: one 1-D array of per-scenario values (success 0/1, DS, ...) per training seed; NaN
    entries (a value a scenario does not have, e.g. no completion time) are left out. The point
    estimate is the mean over all finite values of all seeds.
    """
    groups = [np.asarray(v, dtype=np.float64) for v in per_seed]
    groups = [g[np.isfinite(g)] for g in groups]
    groups = [g for g in groups if g.size]
    if not groups:
        return (float("nan"), float("nan"), float("nan"))
    point = float(np.concatenate(groups).mean())
    rng = np.random.default_rng(seed)
    k = len(groups)
    sums = np.zeros(n_boot)
    counts = np.zeros(n_boot)
    picks = rng.integers(0, k, size=(n_boot, k)) if k > 1 else np.zeros((n_boot, 1), dtype=int)
    for g_idx, g in enumerate(groups):
        times = (picks == g_idx).sum(axis=1)  # how often each resample drew this seed
        for t in range(1, int(times.max(initial=0)) + 1):
            rows = np.nonzero(times >= t)[0]  # resamples that drew it at least t times
            draws = g[rng.integers(0, g.size, size=(rows.size, g.size))]
            sums[rows] += draws.sum(axis=1)
            counts[rows] += g.size
    means = sums / counts
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return (point, float(lo), float(hi))


def intervals_overlap(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether two (mean, lo, hi) intervals overlap."""
    return not (a[2] < b[1] or b[2] < a[1])


__all__ = ["BOOT_SEED", "CI_LEVEL", "N_BOOT", "hierarchical_bootstrap", "intervals_overlap"]
