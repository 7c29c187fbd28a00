"""The report's paired comparison with uniform (caps_rl.experiments.report.summarize)."""

from __future__ import annotations

import numpy as np
import pytest

from caps_rl.experiments.report import summarize


def _cell(variant: str, seed: int, successes, perception: str = "privileged") -> dict:
    rows = [
        {
            "family": "cruise" if i % 2 else "merge",
            "seed": 1000 + i,
            "status": "ok",
            "success": bool(s),
            "ds": float(s),
            "rc": 1.0,
        }
        for i, s in enumerate(successes)
    ]
    return {
        "cell": {"variant": variant, "seed": seed, "perception": perception},
        "evals": {"val": {"scenarios": rows}},
    }


def test_paired_difference_is_exact_and_tighter_than_two_intervals():
    rng = np.random.default_rng(0)
    cells = []
    for seed in range(3):
        hard = rng.random(60) < 0.5  # scenario difficulty, shared by both samplers of a seed
        base = ~hard
        better = base.copy()
        better[np.flatnonzero(hard)[:6]] = True  # 6 more successes out of 60 = +10 points
        cells += [_cell("uniform", seed, base), _cell("caps", seed, better)]
    s = summarize(cells, "val")["samplers"]
    mean, lo, hi = s["caps"]["sr_vs_uniform"]
    assert mean == pytest.approx(10.0)
    assert 0.0 < lo < mean < hi  # every seed gains: the paired interval excludes 0
    unpaired = (s["caps"]["sr"][2] - s["caps"]["sr"][1]) + (
        s["uniform"]["sr"][2] - s["uniform"]["sr"][1]
    )
    assert hi - lo < unpaired / 2
    assert "sr_vs_uniform" not in s["uniform"]


def test_paired_difference_needs_a_common_seed_and_matches_perception():
    cells = [
        _cell("uniform", 0, [1, 0, 1, 0]),
        _cell("caps", 1, [1, 1, 1, 1]),  # no seed in common with uniform
        _cell("uniform", 0, [0, 0, 0, 0], perception="noisy"),
        _cell("caps", 0, [1, 1, 0, 0], perception="noisy"),
    ]
    s = summarize(cells, "val")["samplers"]
    assert s["caps"]["sr_vs_uniform"] is None
    assert s["caps_noisy"]["sr_vs_uniform_noisy"][0] == pytest.approx(50.0)
    assert "sr_vs_uniform" not in s["caps_noisy"]
