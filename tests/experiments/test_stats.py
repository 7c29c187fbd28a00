"""The two-level bootstrap: what its intervals must do."""

from __future__ import annotations

import numpy as np

from caps_rl.experiments.stats import hierarchical_bootstrap, intervals_overlap


def test_interval_brackets_the_mean_and_is_deterministic():
    rng = np.random.default_rng(0)
    seeds = [rng.random(220) < p for p in (0.5, 0.6, 0.7)]
    m, lo, hi = hierarchical_bootstrap(seeds)
    assert lo < m < hi
    assert m == np.concatenate(seeds).mean()
    assert hierarchical_bootstrap(seeds) == (m, lo, hi)


def test_seed_to_seed_spread_widens_the_interval():
    """Same pooled scenarios, but split into seeds that disagree: the seed level must show."""
    agree = [np.r_[np.ones(60), np.zeros(40)] for _ in range(3)]  # 60 % in every seed
    disagree = [np.r_[np.ones(p), np.zeros(100 - p)] for p in (30, 60, 90)]  # 60 % on average
    _, lo_a, hi_a = hierarchical_bootstrap(agree)
    _, lo_d, hi_d = hierarchical_bootstrap(disagree)
    assert hi_d - lo_d > 2 * (hi_a - lo_a)


def test_more_scenarios_narrow_the_interval_and_nan_is_left_out():
    small = [np.r_[np.ones(10), np.zeros(10)]]
    large = [np.r_[np.ones(500), np.zeros(500)]]
    w_small = np.subtract(*hierarchical_bootstrap(small)[2:0:-1])
    w_large = np.subtract(*hierarchical_bootstrap(large)[2:0:-1])
    assert w_large < w_small / 3
    with_nan = [np.r_[np.ones(10), np.zeros(10), np.full(5, np.nan)]]
    assert hierarchical_bootstrap(with_nan) == hierarchical_bootstrap(small)


def test_a_single_value_and_overlap():
    assert hierarchical_bootstrap([np.array([1.0, 1.0, 1.0])]) == (1.0, 1.0, 1.0)
    assert all(np.isnan(hierarchical_bootstrap([np.array([np.nan])])))
    assert intervals_overlap((5, 4, 6), (6.5, 5.5, 7))
    assert not intervals_overlap((5, 4, 6), (8, 7, 9))
