"""Property tests: for random cluster sizes the draws follow the CAPS target distribution.

Deterministic: hypothesis runs derandomized with a bounded number of examples, and every draw
comes from a seeded torch.Generator, so a failure is reproducible and the file runs in seconds.
Chi-square bounds use p = 1e-6 (Wilson-Hilferty quantile), so the fixed seeds are far from the edge.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from caps_rl.data.sampler import CAPSPrioritizedSampler

Z_1E6 = 4.753  # standard normal quantile of 1 - 1e-6
DRAWS = 20_000
B = 0.99  # effective-number base in these tests
SETTINGS = settings(
    max_examples=25,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def chi2_bound(df: int) -> float:
    """Upper 1e-6 quantile of a chi-square with df degrees of freedom (Wilson-Hilferty)."""
    h = 2.0 / (9.0 * df)
    return df * (1.0 - h + Z_1E6 * math.sqrt(h)) ** 3


def chi2_ok(observed: np.ndarray, expected: np.ndarray) -> bool:
    """Draws never land on zero-probability cells and pass the chi-square bound over the rest."""
    keep = expected > 0
    assert observed[~keep].sum() == 0, "draws landed where the target probability is 0"
    if keep.sum() < 2:
        return True
    stat = float(((observed[keep] - expected[keep]) ** 2 / expected[keep]).sum())
    return stat < chi2_bound(int(keep.sum()) - 1)


def item_priority(ids: np.ndarray, alpha: float, weighting: str) -> np.ndarray:
    """The formula of the issue, written independently of the sampler: per-item priority."""
    groups = ids + 1  # 0 = unlabelled (pooled as one more cluster: the default)
    n = np.bincount(groups).astype(np.float64)
    n_i = n[groups]
    if weighting == "inverse":
        return n_i**-alpha
    return ((1 - B) / (1 - B**n_i)) ** alpha


def build(ids: np.ndarray, num_clusters: int, alpha: float, weighting: str, beta: float = 0.0):
    """A full TensorDictReplayBuffer holding `ids`, seeded; the sampler reads ids from the data."""
    n = ids.size
    sampler = CAPSPrioritizedSampler(
        n, num_clusters=num_clusters, alpha=alpha, beta=beta, weighting=weighting, b=B
    )
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(n), sampler=sampler, generator=torch.Generator().manual_seed(1234)
    )
    data = TensorDict({"cluster_id": torch.from_numpy(ids.astype(np.int16))}, [n])
    rb.extend(data)
    return rb


def shuffled_ids(sizes: list[int], unlabelled: int, seed: int) -> np.ndarray:
    ids = np.concatenate([np.full(n, c) for c, n in enumerate(sizes)] + [np.full(unlabelled, -1)])
    return np.random.default_rng(seed).permutation(ids).astype(np.int64)


cluster_sizes = st.lists(st.integers(0, 300), min_size=1, max_size=6).filter(lambda s: sum(s) > 0)


@SETTINGS
@given(
    sizes=cluster_sizes,
    unlabelled=st.integers(0, 40),
    alpha=st.sampled_from([0.0, 0.5, 1.0]),
    weighting=st.sampled_from(["inverse", "effective_number"]),
    overwrite=st.sampled_from([0, 3, 25]),
    seed=st.integers(0, 3),
)
def test_cluster_shares_match_the_target(sizes, unlabelled, alpha, weighting, overwrite, seed):
    ids = shuffled_ids(sizes, unlabelled, seed)
    rb = build(ids, len(sizes), alpha, weighting)
    if overwrite:  # small re-labelling: draws go through the pending overlay of the index
        rng = np.random.default_rng(seed + 100)
        slots = rng.choice(ids.size, size=min(overwrite, ids.size), replace=False)
        new = rng.integers(-1, len(sizes), size=slots.size)
        rb.sampler.update_clusters(torch.from_numpy(slots), torch.from_numpy(new))
        ids[slots] = new
    index = rb.sample(DRAWS)["index"].numpy()
    groups = ids + 1
    prio = item_priority(ids, alpha, weighting)
    target = np.bincount(groups, weights=prio, minlength=len(sizes) + 1)
    target /= target.sum()
    observed = np.bincount(groups[index], minlength=len(sizes) + 1).astype(np.float64)
    assert chi2_ok(observed, target * DRAWS)
    # the sampler's own account of the target agrees with the formula
    stats = rb.sampler.stats()
    np.testing.assert_allclose(
        [stats["unlabelled_probability"], *stats["cluster_probability"]], target, atol=1e-12
    )


@SETTINGS
@given(sizes=cluster_sizes, alpha=st.sampled_from([0.0, 0.5, 1.0]), seed=st.integers(0, 3))
def test_items_are_uniform_inside_their_cluster(sizes, alpha, seed):
    """Item-level chi-square: P(i) = p_c(i) / sum_j p_j for every stored item."""
    ids = shuffled_ids(sizes, 0, seed)
    rb = build(ids, len(sizes), alpha, "inverse")
    index = rb.sample(DRAWS)["index"].numpy()
    prio = item_priority(ids, alpha, "inverse")
    expected = prio / prio.sum() * DRAWS
    observed = np.bincount(index, minlength=ids.size).astype(np.float64)
    assert chi2_ok(observed, expected)


@SETTINGS
@given(sizes=cluster_sizes, unlabelled=st.integers(0, 40), seed=st.integers(0, 3))
def test_alpha_zero_is_uniform_sampling(sizes, unlabelled, seed):
    ids = shuffled_ids(sizes, unlabelled, seed)
    rb = build(ids, len(sizes), 0.0, "inverse")
    stats = rb.sampler.stats()
    counts = np.bincount(ids + 1, minlength=len(sizes) + 1)
    np.testing.assert_allclose(stats["cluster_probability"], counts[1:] / ids.size, atol=1e-12)
    assert math.isclose(stats["effective_sample_size"], ids.size)
    index = rb.sample(DRAWS)["index"].numpy()
    observed = np.bincount(index, minlength=ids.size).astype(np.float64)
    assert chi2_ok(observed, np.full(ids.size, DRAWS / ids.size))


@SETTINGS
@given(
    sizes=cluster_sizes,
    alpha=st.sampled_from([0.0, 0.5, 1.0]),
    beta=st.sampled_from([0.2, 0.4, 1.0]),
    weighting=st.sampled_from(["inverse", "effective_number"]),
    seed=st.integers(0, 3),
)
def test_importance_weights_match_the_formula(sizes, alpha, beta, weighting, seed):
    """w_i = (P(i) / min_j P(j)) ** -beta, i.e. (N P(i)) ** -beta normalised by its maximum."""
    ids = shuffled_ids(sizes, 0, seed)
    rb = build(ids, len(sizes), alpha, weighting, beta=beta)
    batch = rb.sample(512)
    prio = item_priority(ids, alpha, weighting)
    prob = prio / prio.sum()
    raw = (ids.size * prob) ** -beta
    expected = raw[batch["index"].numpy()] / raw.max()
    np.testing.assert_allclose(batch["priority_weight"].numpy(), expected, rtol=1e-5)


@settings(max_examples=30, derandomize=True, deadline=None, database=None)
@given(
    ops=st.lists(
        st.tuples(
            st.sampled_from(["extend", "add", "recluster", "update", "sample"]),
            st.integers(1, 40),
            st.integers(0, 10**6),
        ),
        min_size=1,
        max_size=25,
    )
)
def test_random_operation_sequences_keep_the_sampler_consistent(ops):
    """Writes, re-clusterings, small updates and draws in any order: the sampler's ids and counts
    follow what was written or set last, and every draw lands on a stored item."""
    capacity, k = 64, 4
    sampler = CAPSPrioritizedSampler(capacity, num_clusters=k)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(capacity),
        sampler=sampler,
        generator=torch.Generator().manual_seed(0),
    )
    expected = np.full(capacity, -2, dtype=np.int64)  # -2: slot never written
    for op, n, seed in ops:
        gen = torch.Generator().manual_seed(seed)
        size = len(rb.storage)
        if op in ("extend", "add") or size == 0:
            ids = torch.randint(-1, k, (n,), generator=gen, dtype=torch.int16)
            data = TensorDict({"cluster_id": ids}, [n])
            if op == "add":
                for i in range(n):
                    expected[int(rb.add(data[i]))] = int(ids[i])
            else:
                expected[rb.extend(data).numpy()] = ids.numpy()
        elif op in ("recluster", "update"):
            slots = (
                torch.arange(size)
                if op == "recluster"
                else torch.randint(0, size, (n,), generator=gen)
            )
            new = torch.randint(-1, k, (slots.numel(),), generator=gen)
            sampler.update_clusters(slots, new)
            expected[slots.numpy()] = new.numpy()  # a repeated slot: the last id wins
        else:
            index = rb.sample(n)["index"].numpy()
            assert (expected[index] >= -1).all()
        np.testing.assert_array_equal(sampler.cluster_ids.numpy(), expected)
        counts = np.bincount(expected + 2, minlength=k + 2)
        stats = sampler.stats()
        assert stats["cluster_counts"] == counts[2:].tolist()
        assert stats["num_unlabelled"] == counts[1] and stats["num_items"] == len(rb.storage)
