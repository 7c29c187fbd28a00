"""Selective capture's pieces: the keep probability, the seeded draws, the stats and the buffer
composition it is judged by (the trainer's use of them: tests/train/test_trainer.py)."""

from __future__ import annotations

import math

import pytest
import torch

from caps_rl.data.selective import (
    CaptureStats,
    buffer_composition,
    keep_draws,
    keep_probability,
)
from caps_rl.sim.scenarios import FAMILIES, RARE_FAMILIES

K = 16


def buffer_counts(dominant: int = 800, rare: int = 10) -> torch.Tensor:
    """Cluster 0 holds `dominant` samples, clusters 1..K-1 `rare` each."""
    counts = torch.full((K,), rare)
    counts[0] = dominant
    return counts


def test_a_dominant_cluster_is_thinned_to_target_over_share():
    counts = buffer_counts()  # cluster 0: 800 / 950 of the buffer
    share = 800 / int(counts.sum())
    n, episodes = 200, 100  # 20000 offered samples of the dominant cluster
    ids = torch.zeros(n * episodes, dtype=torch.long)
    ep = torch.arange(episodes).repeat_interleave(n)
    steps = torch.arange(n).repeat(episodes)
    p = keep_probability(ids, counts, target_share=0.05, min_keep=0.0)
    assert torch.allclose(p, torch.full_like(p, 0.05 / share))
    kept = keep_draws(seed=3, episodes=ep, steps=steps) < p
    rate = float(kept.double().mean())
    sigma = math.sqrt(0.05 / share * (1 - 0.05 / share) / len(ids))
    assert abs(rate - 0.05 / share) < 4 * sigma, (rate, 0.05 / share)


def test_clusters_under_the_target_share_keep_every_sample():
    counts = buffer_counts()  # clusters 1..15: 10 / 950 ~ 1 % each, under a 5 % target
    ids = torch.arange(1, K).repeat(500)
    p = keep_probability(ids, counts, target_share=0.05, min_keep=0.0)
    assert bool((p == 1.0).all())
    u = keep_draws(0, torch.arange(len(ids)) // 50, torch.arange(len(ids)) % 50)
    assert bool((u < p).all())


def test_floor_unlabelled_absent_clusters_and_an_empty_buffer():
    counts = torch.zeros(K)
    counts[2] = 100  # the whole buffer is cluster 2
    p = keep_probability(torch.tensor([2, 2, -1, 5, 40]), counts, 0.01, 0.25)
    assert p.tolist() == [0.25, 0.25, 1.0, 1.0, 1.0]  # floor; no cluster; not in the buffer
    assert keep_probability(torch.tensor([0, 1]), torch.zeros(K), 0.01, 0.1).tolist() == [1, 1]
    counts[3] = 100  # half the buffer at a 10 % target keeps 1 in 5
    assert keep_probability(torch.tensor([3]), counts, 0.1, 0.0).tolist() == [pytest.approx(0.2)]


def test_draws_are_a_function_of_seed_episode_and_step():
    ep = torch.tensor([7, 7, 7, 9, 9, 1_000_002])
    steps = torch.tensor([0, 5, 2, 0, 1, 3])
    u = keep_draws(11, ep, steps)
    assert ((u >= 0) & (u < 1)).all() and len(set(u.tolist())) == len(u)
    assert torch.equal(u, keep_draws(11, ep, steps))  # the same run again
    perm = torch.tensor([5, 3, 0, 4, 2, 1])  # any order, any batching: the same draw per sample
    assert torch.equal(keep_draws(11, ep[perm], steps[perm]), u[perm])
    assert torch.equal(keep_draws(11, ep[3:], steps[3:]), u[3:])
    assert not torch.equal(keep_draws(12, ep, steps), u)  # another seed, other draws
    with pytest.raises(ValueError, match="steps"):
        keep_draws(0, torch.tensor([1]), torch.tensor([-1]))


def test_capture_stats_count_offered_kept_and_thinned_clusters():
    st = CaptureStats()
    st.add(torch.tensor([0, 0, 0, 1]), torch.tensor([True, False, False, True]), torch.ones(4))
    st.add(torch.tensor([2]), torch.tensor([True]), torch.tensor([0.3], dtype=torch.float64))
    d = st.as_dict()
    assert (d["offered"], d["kept"], d["dropped"]) == (5, 3, 2)
    assert d["kept_fraction"] == pytest.approx(0.6) and d["min_keep_probability"] == 0.3
    assert d["clusters_offered"] == 3 and d["clusters_thinned"] == 1
    assert st.thinned() == {"0": [3, 1]}
    assert CaptureStats().kept_fraction == 1.0


def test_buffer_composition():
    rare = FAMILIES.index(RARE_FAMILIES[0])
    ids = torch.tensor([0, 0, 1, 1, -1])
    fam = torch.tensor([0, 0, rare, 1, rare])
    c = buffer_composition(ids, fam)
    assert c["cluster_entropy"] == pytest.approx(math.log(2))
    assert c["cluster_perplexity"] == pytest.approx(2.0)
    assert c["rare_share"] == pytest.approx(0.4)
    one = buffer_composition(torch.zeros(4, dtype=torch.long))
    assert str(one["cluster_entropy"]) == "0.0" and one["cluster_perplexity"] == 1.0
    empty = buffer_composition(torch.full((3,), -1))
    assert empty == {"cluster_entropy": None, "cluster_perplexity": None, "rare_share": None}
