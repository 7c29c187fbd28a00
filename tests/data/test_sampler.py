"""CAPSPrioritizedSampler against TorchRL's replay-buffer contract (buffers, storages, writes,
checkpoints, generators) and its own: priorities, weights, stats, and clear errors."""

from __future__ import annotations

import copy
import pickle
import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ListStorage,
    PrioritizedSampler,
    ReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.data.replay_buffers import Sampler

from caps_rl.data.sampler import CAPSPrioritizedSampler

K = 5  # clusters in most tests


def _data(ids, start: int = 0) -> TensorDict:
    ids = torch.as_tensor(ids, dtype=torch.int16)
    n = ids.numel()
    return TensorDict(
        {
            "obs": torch.arange(start, start + n, dtype=torch.float32)[:, None]
            .expand(n, 3)
            .clone(),
            "cluster_id": ids,
        },
        batch_size=[n],
    )


def _storage(kind: str, size: int, tmp_path, ndim: int = 1):
    if kind == "memmap":
        return LazyMemmapStorage(size, scratch_dir=tmp_path / "scratch", ndim=ndim)
    return LazyTensorStorage(size, ndim=ndim)


def _stored_ids(rb) -> torch.Tensor:
    """Cluster ids as the storage holds them, in slot order."""
    return rb.storage[: len(rb.storage)]["cluster_id"].reshape(-1).to(torch.int16)


def _group_target(sampler: CAPSPrioritizedSampler) -> np.ndarray:
    stats = sampler.stats()
    return np.array([stats["unlabelled_probability"], *stats["cluster_probability"]])


def test_public_import_and_base_class():
    from caps_rl import CAPSPrioritizedSampler as exported

    assert exported is CAPSPrioritizedSampler
    assert issubclass(CAPSPrioritizedSampler, Sampler)
    assert not issubclass(CAPSPrioritizedSampler, PrioritizedSampler)


def test_torchrl_prioritized_sampler_extension_works():
    """TorchRL's own PER (C++ segment trees) builds and samples: our baseline is usable."""
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(16),
        sampler=PrioritizedSampler(16, alpha=0.6, beta=0.4),
        batch_size=8,
    )
    rb.extend(TensorDict({"x": torch.arange(16.0), "td_error": torch.rand(16)}, [16]))
    batch = rb.sample()
    assert batch["index"].shape == (8,) and "priority_weight" in batch.keys()


@pytest.mark.parametrize("buffer_cls", [ReplayBuffer, TensorDictReplayBuffer])
@pytest.mark.parametrize("storage_kind", ["tensor", "memmap"])
@pytest.mark.parametrize("write", ["add", "extend"])
def test_buffers_storages_and_writes(buffer_cls, storage_kind, write, tmp_path):
    capacity = 30
    sampler = CAPSPrioritizedSampler(capacity, num_clusters=K, beta=0.5)
    rb = buffer_cls(storage=_storage(storage_kind, capacity, tmp_path), sampler=sampler)
    ids = torch.tensor([0] * 12 + [1] * 6 + [2] * 3 + [-1] * 2, dtype=torch.int16)
    data = _data(ids)
    if write == "add":
        for i in range(len(data)):
            rb.add(data[i])
    else:
        rb.extend(data)
    assert sampler.stats()["cluster_counts"] == [12, 6, 3, 0, 0]
    assert sampler.stats()["num_unlabelled"] == 2
    torch.testing.assert_close(sampler.cluster_ids[:23], ids)
    batch, info = rb.sample(64, return_info=True)
    index = info["index"]
    assert ((index >= 0) & (index < 23)).all()
    # what the buffer returned is what the index points at
    torch.testing.assert_close(batch["cluster_id"].to(torch.int16), ids[index])
    assert info["priority_weight"].shape == (64,)


@pytest.mark.parametrize("write", ["add", "extend"])
def test_circular_overwrite_counts_follow_the_data(write):
    capacity = 50
    sampler = CAPSPrioritizedSampler(capacity, num_clusters=K)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(capacity), sampler=sampler)
    gen = torch.Generator().manual_seed(0)
    written = 0
    for chunk in range(25):
        n = 1 + chunk % 9
        ids = torch.randint(-1, K, (n,), generator=gen, dtype=torch.int16)
        data = _data(ids, start=written)
        if write == "add":
            for i in range(n):
                rb.add(data[i])
        else:
            rb.extend(data)
        written += n
        rb.sample(8)  # samples between writes exercise the patched index
        stored = _stored_ids(rb)
        torch.testing.assert_close(sampler.cluster_ids[: len(stored)], stored)
        counts = torch.bincount(stored.long() + 1, minlength=K + 1)
        assert sampler.stats()["cluster_counts"] == counts[1:].tolist()
        assert sampler.stats()["num_unlabelled"] == counts[0].item()
    assert written > capacity


def test_write_larger_than_capacity_keeps_the_stored_items():
    sampler = CAPSPrioritizedSampler(8, num_clusters=K)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), sampler=sampler)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rb.extend(_data(torch.arange(12) % K))
    torch.testing.assert_close(sampler.cluster_ids, _stored_ids(rb))


def test_buffers_sharing_one_storage_stay_in_sync():
    storage = LazyTensorStorage(40)
    s1 = CAPSPrioritizedSampler(40, num_clusters=K)
    s2 = CAPSPrioritizedSampler(40, num_clusters=K, alpha=0.5)
    rb1 = TensorDictReplayBuffer(storage=storage, sampler=s1, batch_size=16)
    rb2 = TensorDictReplayBuffer(storage=storage, sampler=s2, batch_size=16)
    rb1.extend(_data(torch.arange(40) % 3))
    for sampler in (s1, s2):  # every buffer on the storage hears every write
        torch.testing.assert_close(sampler.cluster_ids, _stored_ids(rb1))
    rb2.extend(_data(torch.full((15,), 4)))  # rb2's writer has its own cursor: slots 0..14
    rb1.extend(_data(torch.full((5,), 3)))  # and rb1's is back at 0: slots 0..4
    stored = _stored_ids(rb1)
    assert stored[:5].tolist() == [3] * 5 and stored[5:15].tolist() == [4] * 10
    for sampler in (s1, s2):
        torch.testing.assert_close(sampler.cluster_ids, stored)
    # a third buffer joining later indexes what the storage already holds
    s3 = CAPSPrioritizedSampler(40, num_clusters=K)
    rb3 = TensorDictReplayBuffer(storage=storage, sampler=s3, batch_size=16)
    rb3.sample()
    torch.testing.assert_close(s3.cluster_ids, stored)
    for rb in (rb1, rb2, rb3):
        batch = rb.sample()
        torch.testing.assert_close(batch["cluster_id"].to(torch.int16), stored[batch["index"]])


@pytest.mark.parametrize("storage_kind", ["tensor", "memmap"])
def test_storage_with_ndim_2(storage_kind, tmp_path):
    capacity = 48
    sampler = CAPSPrioritizedSampler(capacity, num_clusters=K, beta=0.3)
    rb = TensorDictReplayBuffer(
        storage=_storage(storage_kind, capacity, tmp_path, ndim=2), sampler=sampler, batch_size=32
    )
    gen = torch.Generator().manual_seed(1)
    for _ in range(5):  # [4 envs, 6 steps] per write; wraps around
        ids = torch.randint(-1, K, (4, 6), generator=gen, dtype=torch.int16)
        rb.extend(TensorDict({"x": torch.rand(4, 6), "cluster_id": ids}, [4, 6]))
        stored = rb.storage[: rb.storage._len_along_dim0]["cluster_id"].reshape(-1)
        torch.testing.assert_close(sampler.cluster_ids[: stored.numel()], stored.to(torch.int16))
        batch = rb.sample()
        assert batch["index"].shape == (32, 2)
        flat = batch["index"][:, 0] * rb.storage.shape[1] + batch["index"][:, 1]
        torch.testing.assert_close(batch["cluster_id"], sampler.cluster_ids[flat])
    # TorchRL's priority plumbing with coordinates
    rb.update_priority(batch["index"], torch.zeros(32, dtype=torch.int64))
    assert (sampler.cluster_ids[flat] == 0).all()


def test_list_storage_of_tensordicts():
    sampler = CAPSPrioritizedSampler(10, num_clusters=3)
    rb = ReplayBuffer(storage=ListStorage(10), sampler=sampler)
    for i in range(14):
        rb.add(TensorDict({"x": torch.tensor(float(i)), "cluster_id": torch.tensor(i % 3)}, []))
    expected = torch.tensor([(i if i >= 4 else i + 10) % 3 for i in range(10)], dtype=torch.int16)
    torch.testing.assert_close(sampler.cluster_ids, expected)


def test_data_without_cluster_key_is_unlabelled_until_update_clusters():
    sampler = CAPSPrioritizedSampler(10, num_clusters=3)
    rb = ReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler)
    with pytest.warns(UserWarning, match="no 'cluster_id' entry"):
        rb.extend(torch.arange(6.0))
    assert sampler.stats()["num_unlabelled"] == 6
    rb.update_priority(torch.arange(6), torch.tensor([0, 0, 0, 0, 1, 2]))  # TorchRL's entry point
    assert sampler.stats()["cluster_counts"] == [4, 1, 1]
    sampler.update_clusters([0, 1], 2)  # a scalar id is broadcast
    assert sampler.stats()["cluster_counts"] == [2, 1, 3]


def test_priority_key_plumbing_and_skip_marker():
    sampler = CAPSPrioritizedSampler(20, num_clusters=K)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(20), sampler=sampler, priority_key="cluster_id", batch_size=4
    )
    rb.extend(_data(torch.arange(10) % 2))
    assert sampler.stats()["cluster_counts"] == [5, 5, 0, 0, 0]
    sampler.update_priority(torch.tensor([-1, 3, -1]), torch.tensor([4, 4, 4]))
    assert sampler.cluster_ids[3] == 4 and sampler.stats()["cluster_counts"] == [5, 4, 0, 0, 1]


def test_mark_update_without_storage_and_standalone_use():
    sampler = CAPSPrioritizedSampler(100, num_clusters=K)
    sampler.extend(torch.arange(60))  # written slots TorchRL reports: unlabelled until clustered
    sampler.update_clusters(torch.arange(60), torch.arange(60) % K)
    sampler.mark_update(torch.tensor([0, 1]))  # new data, unknown cluster
    assert sampler.cluster_ids[:3].tolist() == [-1, -1, 2]
    fake_storage = LazyTensorStorage(100)
    fake_storage.set(torch.arange(60), TensorDict({"z": torch.zeros(60)}, [60]))
    index, info = sampler.sample(fake_storage, 10)
    assert index.shape == (10,) and info == {}


@pytest.mark.parametrize("weighting", ["inverse", "effective_number"])
@pytest.mark.parametrize("beta", [0.0, 0.4, 1.0])
def test_importance_weights(weighting, beta):
    sizes = [200, 50, 5]
    ids = torch.cat([torch.full((n,), c) for c, n in enumerate(sizes)])
    sampler = CAPSPrioritizedSampler(300, num_clusters=3, beta=beta, weighting=weighting, b=0.99)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(300), sampler=sampler, batch_size=512)
    rb.extend(_data(ids))
    batch, info = rb.sample(return_info=True)
    if beta == 0:
        assert "priority_weight" not in info and "priority_weight" not in batch.keys()
        return
    n = torch.tensor(sizes, dtype=torch.float64)
    prio = n**-1.0 if weighting == "inverse" else (1 - 0.99) / (1 - 0.99**n)
    expected = (prio[ids[info["index"]].long()] / prio.min()) ** -beta
    torch.testing.assert_close(info["priority_weight"].double(), expected, rtol=1e-6, atol=0)
    assert info["priority_weight"].max() <= 1.0
    torch.testing.assert_close(batch["priority_weight"], info["priority_weight"])


def test_stats_formulas():
    sampler = CAPSPrioritizedSampler(100, num_clusters=4)
    sampler.extend(torch.arange(100))
    sampler.update_clusters(torch.arange(100), torch.tensor([0] * 90 + [1] * 10))
    stats = sampler.stats()
    assert stats["num_items"] == 100 and stats["num_live_clusters"] == 2
    assert stats["cluster_probability"] == pytest.approx([0.5, 0.5, 0.0, 0.0])
    # P(i) = 1/180 in cluster 0, 1/20 in cluster 1: ESS = 1 / sum P(i)^2 = 36
    assert stats["effective_sample_size"] == pytest.approx(36.0)
    assert stats["ess_fraction"] == pytest.approx(0.36)
    assert stats["max_cluster_probability"] == pytest.approx(0.5)
    assert all(isinstance(v, (int, float, list)) for v in stats.values())
    uniform = CAPSPrioritizedSampler(100, num_clusters=4, alpha=0.0)
    uniform.extend(torch.arange(100))
    uniform.update_clusters(torch.arange(100), torch.tensor([0] * 90 + [1] * 10))
    assert uniform.stats()["effective_sample_size"] == pytest.approx(100.0)
    empty = CAPSPrioritizedSampler(10).stats()
    assert empty["num_items"] == 0 and empty["effective_sample_size"] == 0.0


def test_unlabelled_priority_modes():
    def make(mode):
        s = CAPSPrioritizedSampler(100, num_clusters=2, unlabelled_priority=mode)
        s.extend(torch.arange(100))
        s.update_clusters(torch.arange(80), torch.tensor([0] * 60 + [1] * 20))
        return s  # 20 unlabelled

    # "cluster": one more cluster -> three equal shares at alpha=1
    assert make("cluster").stats()["unlabelled_probability"] == pytest.approx(1 / 3)
    # "max": each unlabelled item weighs like an item of the rarest cluster (1/20)
    assert make("max").stats()["unlabelled_probability"] == pytest.approx(1.0 / 3.0)
    s = make(0.01)  # absolute: 20 * 0.01 = 0.2 against 1 + 1
    assert s.stats()["unlabelled_probability"] == pytest.approx(0.2 / 2.2)
    all_unlabelled = CAPSPrioritizedSampler(10)
    all_unlabelled.extend(torch.arange(10))
    index, _ = all_unlabelled.sample(None, 0)
    assert index.shape == (0,)
    assert all_unlabelled.stats()["unlabelled_probability"] == 1.0
    zero = CAPSPrioritizedSampler(10, unlabelled_priority=0.0)
    zero.extend(torch.arange(10))
    with pytest.raises(RuntimeError, match="zero priority"):
        zero.sample(None, 4)


def test_generator_makes_runs_repeat():
    def run(seed, via):
        sampler = CAPSPrioritizedSampler(64, num_clusters=K, beta=0.4)
        kwargs = {"generator": torch.Generator().manual_seed(seed)} if via == "ctor" else {}
        rb = TensorDictReplayBuffer(
            storage=LazyTensorStorage(64), sampler=sampler, batch_size=16, **kwargs
        )
        if via == "set_rng":
            rb.set_rng(torch.Generator().manual_seed(seed))
        out = []
        for i in range(6):
            rb.extend(_data(torch.arange(20) % min(i + 1, K), start=20 * i))  # overlay, rebuilds
            out.append(rb.sample()["index"])
        return torch.stack(out)

    torch.testing.assert_close(run(3, "ctor"), run(3, "ctor"))
    torch.testing.assert_close(run(3, "ctor"), run(3, "set_rng"))
    assert not torch.equal(run(3, "ctor"), run(4, "ctor"))


def _seeded_buffer(prefetch: int, seed: int = 7, n: int = 300):
    sampler = CAPSPrioritizedSampler(n, num_clusters=K, beta=0.4, prefetch=prefetch)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(n), sampler=sampler, batch_size=16)
    rb.extend(_data(torch.arange(n) % K))
    rb.set_rng(torch.Generator().manual_seed(seed))
    return rb


def test_batches_drawn_ahead_equal_batch_by_batch_draws():
    """prefetch > 1 takes the same uniforms from the generator as one draw per call: the same
    indices and weights, across refills (50 batches of 16 over 16-batch refills)."""
    ahead, single = _seeded_buffer(16), _seeded_buffer(1)
    for _ in range(50):
        a, b = ahead.sample(), single.sample()
        assert torch.equal(a["index"], b["index"])
        assert torch.equal(a["priority_weight"], b["priority_weight"])


@pytest.mark.parametrize(
    "change",
    ["write", "recluster", "alpha", "set_rng", "reseed", "batch_size", "loads"],
)
def test_batches_drawn_ahead_are_dropped_when_anything_changes(change, tmp_path):
    """After any change the next batch is what a sampler that never draws ahead gives from the
    same state and generator state: no stale draw leaks through."""

    def apply(rb, fresh_start):
        sampler = rb.sampler
        if change == "write":
            rb.extend(_data(torch.zeros(40, dtype=torch.int16), start=1000))
        elif change == "recluster":
            sampler.update_clusters(torch.arange(300), torch.zeros(300, dtype=torch.long))
        elif change == "alpha":
            sampler.alpha = 0.0
        elif change == "set_rng":
            rb.set_rng(torch.Generator().manual_seed(99))
        elif change == "reseed":
            rb.sampler._rng.manual_seed(99)  # in place, another seed
        elif change == "loads":
            other = _seeded_buffer(1)
            other.sampler.update_clusters(torch.arange(150), torch.full((150,), 2))
            other.sampler.dumps(tmp_path / f"s{fresh_start}")
            sampler.loads(tmp_path / f"s{fresh_start}")
        return 8 if change == "batch_size" else 16

    ahead, single = _seeded_buffer(16), _seeded_buffer(1)
    for _ in range(3):  # ahead now holds 13 more batches drawn from the old state
        assert torch.equal(ahead.sample()["index"], single.sample()["index"])
    twin = torch.Generator()  # the reference continues from where ahead's generator is now
    twin.set_state(ahead.sampler._rng.get_state())
    single.set_rng(twin)
    bs_a, bs_s = apply(ahead, 0), apply(single, 1)
    for _ in range(20):
        a, b = ahead.sample(bs_a), single.sample(bs_s)
        assert torch.equal(a["index"], b["index"]), change
        assert torch.equal(a["priority_weight"], b["priority_weight"]), change


def test_a_write_between_draws_costs_no_draws_ahead():
    """Online use (a write before every draw): each refill draws one batch, so the generator has
    given exactly as many uniforms as a sampler that never draws ahead; once writes stop, refills
    grow again (the generator runs ahead of the batches handed out)."""
    ahead, single = _seeded_buffer(16), _seeded_buffer(1)
    for i in range(12):
        for rb in (ahead, single):
            rb.extend(_data(torch.full((3,), i % K, dtype=torch.int16), start=500 + 3 * i))
        assert torch.equal(ahead.sample()["index"], single.sample()["index"])
        assert torch.equal(ahead.sampler._rng.get_state(), single.sampler._rng.get_state())
    for _ in range(8):  # (a live overlay takes its rejection uniforms in another order ahead)
        ahead.sample(), single.sample()
    assert not torch.equal(ahead.sampler._rng.get_state(), single.sampler._rng.get_state())


def test_prefetch_is_checked():
    with pytest.raises(ValueError, match="prefetch"):
        CAPSPrioritizedSampler(10, prefetch=0)


def _scenario(sampler_kwargs, storage):
    """A buffer with history: a full write, a re-clustering, small overwrites (a live overlay)."""
    sampler = CAPSPrioritizedSampler(200, num_clusters=K, **sampler_kwargs)
    rb = TensorDictReplayBuffer(storage=storage, sampler=sampler, batch_size=32)
    gen = torch.Generator().manual_seed(5)
    rb.extend(_data(torch.randint(-1, K, (200,), generator=gen)))
    sampler.update_clusters(torch.arange(200), torch.randint(0, K, (200,), generator=gen))
    rb.sample()
    rb.extend(_data(torch.randint(0, K, (7,), generator=gen)))
    return rb


def _next_samples(rb, seed):
    rb.set_rng(torch.Generator().manual_seed(seed))
    out = [rb.sample()["index"] for _ in range(3)]
    rb.extend(_data(torch.arange(5) % K))
    out.append(rb.sample()["index"])
    return torch.cat(out)


def test_state_dict_round_trip_is_exact():
    rb = _scenario({"beta": 0.4}, LazyTensorStorage(200))
    sampler = rb.sampler
    assert sampler._n_pending > 0  # the overlay is part of the state
    state = sampler.state_dict()
    assert all(isinstance(v, torch.Tensor) for k, v in state.items() if k == "codes")
    clone_rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(200),
        sampler=CAPSPrioritizedSampler(200, num_clusters=K),
        batch_size=32,
    )
    clone_rb.load_state_dict(rb.state_dict())  # the whole buffer, sampler included
    assert clone_rb.sampler.beta == 0.4
    assert clone_rb.sampler.stats() == sampler.stats()
    torch.testing.assert_close(_next_samples(clone_rb, 9), _next_samples(rb, 9))
    # loading into a sampler of another shape is refused by name
    with pytest.raises(ValueError, match="num_clusters"):
        CAPSPrioritizedSampler(200, num_clusters=K + 1).load_state_dict(state)
    with pytest.raises(ValueError, match="max_capacity"):
        CAPSPrioritizedSampler(100, num_clusters=K).load_state_dict(state)


@pytest.mark.parametrize("storage_kind", ["tensor", "memmap"])
def test_dumps_loads_round_trip_inside_rb_checkpoint(storage_kind, tmp_path):
    rb = _scenario({"alpha": 0.5, "beta": 0.2}, _storage(storage_kind, 200, tmp_path))
    rb.dumps(tmp_path / "ckpt")
    assert (tmp_path / "ckpt" / "sampler" / "caps_sampler.json").exists()
    fresh = TensorDictReplayBuffer(
        storage=_storage(storage_kind, 200, tmp_path / "other"),
        sampler=CAPSPrioritizedSampler(200, num_clusters=K),
        batch_size=32,
    )
    fresh.loads(tmp_path / "ckpt")
    assert fresh.sampler.alpha == 0.5 and fresh.sampler.stats() == rb.sampler.stats()
    for name, array in rb.sampler._arrays().items():
        np.testing.assert_array_equal(fresh.sampler._arrays()[name], array, err_msg=name)
    torch.testing.assert_close(_next_samples(fresh, 2), _next_samples(rb, 2))
    with pytest.raises(FileNotFoundError, match="caps_sampler.json"):
        CAPSPrioritizedSampler(200).loads(tmp_path / "nowhere")


def test_pickle_and_deepcopy():
    rb = _scenario({}, LazyTensorStorage(200))
    for clone in (pickle.loads(pickle.dumps(rb.sampler)), copy.deepcopy(rb.sampler)):
        assert clone.stats() == rb.sampler.stats()
        np.testing.assert_array_equal(clone._codes, rb.sampler._codes)


def test_empty_resets_the_sampler():
    rb = _scenario({}, LazyTensorStorage(200))
    rb.empty()
    assert rb.sampler.stats()["num_items"] == 0
    with pytest.raises(RuntimeError, match="empty"):
        rb.sample()
    rb.extend(_data(torch.tensor([3, 3, 1])))
    assert rb.sampler.stats()["cluster_counts"] == [0, 1, 0, 2, 0]


def test_alpha_and_beta_can_be_annealed():
    sampler = CAPSPrioritizedSampler(100, num_clusters=2, alpha=1.0)
    sampler.extend(torch.arange(100))
    sampler.update_clusters(torch.arange(100), torch.tensor([0] * 90 + [1] * 10))
    assert sampler.stats()["cluster_probability"][0] == pytest.approx(0.5)
    sampler.alpha = 0.0
    assert sampler.stats()["cluster_probability"][0] == pytest.approx(0.9)
    sampler.beta = 0.7
    _, info = sampler.sample(None, 8)
    assert "priority_weight" in info
    with pytest.raises(ValueError, match="alpha"):
        sampler.alpha = -0.1


def test_multi_block_index_is_exact():
    """Capacity above 2**16 slots: the index stores low 16 bits plus runs per block."""
    capacity = 150_000
    gen = torch.Generator().manual_seed(2)
    ids = torch.randint(0, 3, (capacity,), generator=gen)
    ids[ids == 2] = torch.where(torch.rand((ids == 2).sum(), generator=gen) < 0.01, 2, 1)
    sampler = CAPSPrioritizedSampler(capacity, num_clusters=3)
    sampler.extend(torch.arange(capacity))
    sampler.update_clusters(torch.arange(capacity), ids)
    draws = 60_000
    index, _ = sampler.sample(None, draws)
    share = torch.bincount(ids[index], minlength=3) / draws
    torch.testing.assert_close(share, torch.full((3,), 1 / 3, dtype=share.dtype), atol=0.01, rtol=0)
    # uniform inside a cluster across blocks: the slot halves get their share of cluster 0
    zero = index[ids[index] == 0]
    upper = (ids[capacity // 2 :] == 0).sum() / (ids == 0).sum()
    assert abs((zero >= capacity // 2).double().mean() - upper) < 0.02
    # small overwrites (overlay) keep every draw on a slot of the drawn cluster
    for step in range(5):
        slots = torch.randint(0, capacity, (1000,), generator=gen)
        sampler.update_clusters(slots, torch.full((1000,), step % 3))
        ids[slots] = step % 3
        index, _ = sampler.sample(None, 4000)
        share = torch.bincount(ids[index], minlength=3) / 4000
        assert (share - 1 / 3).abs().max() < 0.05
    torch.testing.assert_close(sampler.cluster_ids, ids.to(torch.int16))


def test_many_clusters_use_int16_codes():
    sampler = CAPSPrioritizedSampler(1000, num_clusters=600)
    assert sampler._codes.dtype == np.int16
    sampler.extend(torch.arange(1000))
    sampler.update_clusters(torch.arange(1000), torch.arange(1000) % 600)
    index, _ = sampler.sample(None, 100)
    assert sampler.stats()["num_live_clusters"] == 600 and index.max() < 1000


# ---------------------------------------------------------------------- bad input
def test_sampling_an_empty_buffer_raises():
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(10), sampler=CAPSPrioritizedSampler(10), batch_size=2
    )
    with pytest.raises(RuntimeError, match="empty"):
        rb.sample()
    with pytest.raises(RuntimeError, match="empty"):
        CAPSPrioritizedSampler(10).sample(None, 2)


@pytest.mark.parametrize("bad", [5, -2, 100])
def test_cluster_id_out_of_range(bad):
    sampler = CAPSPrioritizedSampler(10, num_clusters=5)
    sampler.extend(torch.arange(4))
    with pytest.raises(ValueError, match=rf"contains {bad}, outside \[-1, num_clusters=5\)"):
        sampler.update_clusters(torch.arange(4), torch.tensor([0, 1, bad, 2]))
    assert sampler.cluster_ids[:4].tolist() == [-1] * 4  # nothing half-applied


def test_stored_cluster_id_out_of_range_names_the_entry():
    sampler = CAPSPrioritizedSampler(10, num_clusters=3)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), sampler=sampler)
    rb.extend(_data([0, 1]))
    with pytest.raises(ValueError, match="stored entry 'cluster_id' contains 7"):
        rb.extend(_data([2, 7]))
    assert sampler.cluster_ids[:4].tolist() == [0, 1, -1, -1]  # written, so kept as unlabelled


@pytest.mark.parametrize("ids", [torch.tensor([0.0, 1.0]), torch.tensor([True, False]), [0.5, 1]])
def test_non_integer_ids(ids):
    sampler = CAPSPrioritizedSampler(10, num_clusters=3)
    sampler.extend(torch.arange(2))
    with pytest.raises(ValueError, match="must be integers"):
        sampler.update_clusters(torch.arange(2), ids)
    with pytest.raises(TypeError):
        sampler.update_clusters(torch.arange(2), ids)


def test_non_integer_index():
    sampler = CAPSPrioritizedSampler(10, num_clusters=3)
    sampler.extend(torch.arange(2))
    with pytest.raises(ValueError, match="index must be integers"):
        sampler.update_clusters(torch.tensor([0.0, 1.0]), torch.tensor([0, 1]))


def test_mismatched_index_and_ids():
    sampler = CAPSPrioritizedSampler(10, num_clusters=3)
    sampler.extend(torch.arange(5))
    with pytest.raises(ValueError, match="got 3 indices but 2 cluster ids"):
        sampler.update_clusters(torch.arange(3), torch.tensor([0, 1]))
    with pytest.raises(ValueError, match="got 3 indices but 2 cluster ids"):
        sampler.update_priority(torch.tensor([0, -1, 2]), torch.tensor([0, 1]))


def test_index_out_of_range_and_empty_slots():
    sampler = CAPSPrioritizedSampler(10, num_clusters=3)
    sampler.extend(torch.arange(5))
    with pytest.raises(ValueError, match=r"index 10 is outside \[0, max_capacity=10\)"):
        sampler.update_clusters(torch.tensor([1, 10]), 0)
    with pytest.raises(ValueError, match="index -1 is outside"):
        sampler.update_clusters(torch.tensor([-1]), 0)
    with pytest.raises(ValueError, match="slot 7 holds no data"):
        sampler.update_clusters(torch.tensor([1, 7]), 0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"alpha": -1.0}, "alpha must be in"),
        ({"beta": -0.5}, "beta must be in"),
        ({"alpha": float("nan")}, "alpha must be in"),
        ({"alpha": "1"}, "alpha must be a real number"),
        ({"weighting": "sqrt"}, "weighting must be one of"),
        ({"b": 1.0}, "open interval"),
        ({"b": 0.0}, "open interval"),
        ({"num_clusters": 0}, "num_clusters must be in"),
        ({"num_clusters": 40_000}, "num_clusters must be in"),
        ({"num_clusters": 2.5}, "num_clusters must be an int"),
        ({"unlabelled_priority": "min"}, "unlabelled_priority must be one of"),
        ({"unlabelled_priority": -1.0}, "unlabelled_priority must be in"),
        ({"cluster_key": ""}, "cluster_key must be"),
    ],
)
def test_bad_constructor_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CAPSPrioritizedSampler(10, **kwargs)


def test_bad_capacity():
    with pytest.raises(ValueError, match="max_capacity must be in"):
        CAPSPrioritizedSampler(0)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20), sampler=CAPSPrioritizedSampler(10))
    with pytest.raises(ValueError, match="smaller than the storage's max_size=20"):
        rb.extend(_data([0, 1]))


def test_bad_ndim_index():
    sampler = CAPSPrioritizedSampler(48, num_clusters=K)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(48, ndim=2), sampler=sampler)
    rb.extend(TensorDict({"cluster_id": torch.zeros(4, 6, dtype=torch.int16)}, [4, 6]))
    with pytest.raises(ValueError, match=r"coordinates of shape \[n, 2\]"):
        sampler.update_clusters(torch.tensor([1, 2, 3]), 0)
    with pytest.raises(ValueError, match="outside the storage shape"):
        sampler.update_clusters(torch.tensor([[0, 9]]), 0)


@pytest.mark.parametrize("rounds", [0, 1, 8])
def test_overlay_draws_are_exact(monkeypatch, rounds):
    """Draws while small writes sit in the pending overlay: rejection rounds and the exact slow
    path (rounds=0 sends every indexed-member draw there) give the same item distribution."""
    import caps_rl.data.sampler as module

    monkeypatch.setattr(module, "_REJECTION_ROUNDS", rounds)
    capacity, k = 1200, 4
    gen = torch.Generator().manual_seed(rounds)
    ids = torch.randint(0, k, (capacity,), generator=gen)
    sampler = CAPSPrioritizedSampler(capacity, num_clusters=k, alpha=0.5)
    sampler._rng = torch.Generator().manual_seed(11)
    sampler.extend(torch.arange(capacity))
    sampler.update_clusters(torch.arange(capacity), ids)
    sampler.sample(None, 1)  # build the index
    slots = torch.randperm(capacity, generator=gen)[:140]  # below the overlay cap (capacity / 8)
    new = torch.randint(-1, k, (140,), generator=gen)
    sampler.update_clusters(slots, new)
    ids[slots] = new
    assert 100 < sampler._n_pending <= 140  # slots whose id really changed
    draws = 60_000
    index, _ = sampler.sample(None, draws)
    groups = ids.numpy() + 1
    n = np.bincount(groups, minlength=k + 1).astype(np.float64)
    prob = n[groups] ** -0.5
    expected = prob / prob.sum() * draws
    observed = np.bincount(index.numpy(), minlength=capacity)
    stat = ((observed - expected) ** 2 / expected).sum()
    df = capacity - 1  # Wilson-Hilferty 1e-6 quantile
    assert stat < df * (1 - 2 / (9 * df) + 4.753 * (2 / (9 * df)) ** 0.5) ** 3


def test_rebuild_paths_agree(monkeypatch):
    """Runs laid out slice by slice (few runs) or by one gather (many runs) are the same."""
    import caps_rl.data.sampler as module

    capacity = 70_000  # two blocks of 2**16 slots
    ids = torch.randint(-1, 300, (capacity,), generator=torch.Generator().manual_seed(3))
    runs = []
    for slice_runs in (10_000, 0):
        monkeypatch.setattr(module, "_SLICE_RUNS", slice_runs)
        sampler = CAPSPrioritizedSampler(capacity, num_clusters=300)
        sampler.extend(torch.arange(capacity))
        sampler.update_clusters(torch.arange(capacity), ids)
        sampler.sample(None, 1)  # builds the index
        # decoding every index position gives all slots, sorted by (cluster, slot)
        decoded = sampler._slots_at(np.arange(capacity))
        np.testing.assert_array_equal(np.sort(decoded), np.arange(capacity))
        np.testing.assert_array_equal(decoded, np.lexsort((np.arange(capacity), ids.numpy())))
        runs.append((sampler._seg_end.copy(), sampler._perm.copy()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_nested_weighting_draws_outer_then_inner_by_rarity():
    """weighting=nested, ids o * 2 + i over 2 x 2 clusters of 600 / 200 / 150 / 50 items: at
    alpha 1 every outer and every inner within it is drawn equally often (1/4 each); at alpha 0.5
    P(o) ~ n_o ** 0.5 and P(i | o) ~ n_oi ** 0.5."""
    import numpy as np
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from caps_rl.data.sampler import CAPSPrioritizedSampler

    ids = torch.tensor([0] * 600 + [1] * 200 + [2] * 150 + [3] * 50, dtype=torch.int16)
    s = CAPSPrioritizedSampler(1000, num_clusters=4, alpha=1.0, weighting="nested", nested_inner=2)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=s, batch_size=4000)
    rb.extend(TensorDict({"cluster_id": ids}, [1000]))
    rb.set_rng(torch.Generator().manual_seed(0))

    def shares():
        got = torch.cat([rb.sample()["cluster_id"].long() for _ in range(25)])
        return (torch.bincount(got, minlength=4).double() / got.numel()).numpy()

    np.testing.assert_allclose(shares(), [0.25] * 4, atol=0.01)
    s.alpha = 0.5
    po = np.sqrt([800, 200]) / np.sqrt([800, 200]).sum()
    in0, in1 = np.sqrt([600, 200]), np.sqrt([150, 50])
    want = np.concatenate([po[0] * in0 / in0.sum(), po[1] * in1 / in1.sum()])
    np.testing.assert_allclose(shares(), want, atol=0.01)
    assert s.state_dict()["nested_inner"] == 2
    with pytest.raises(ValueError, match="nested_inner=3 must divide"):
        CAPSPrioritizedSampler(10, num_clusters=4, weighting="nested", nested_inner=3)
