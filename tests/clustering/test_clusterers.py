"""Clusterers and the sampler registry on synthetic data."""

from __future__ import annotations

import pytest
import torch
from torchrl.data import PrioritizedSampler, RandomSampler

from caps_rl.clustering import NAMES, KMeansClusterer, make_sampler
from caps_rl.clustering.caps import VQClusterer
from caps_rl.data.buffer import add_samples, make_buffer, stored_column
from caps_rl.data.sampler import CAPSPrioritizedSampler
from caps_rl.data.synthetic import synthetic_scenes, tiny_stage1_config
from caps_rl.models.planner import Stage1Model


def four_kinds_of_plans(n_per: int = 50, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """Plans [4 n, 15, 4] of four motions (stop, slow, fast, lane change) with small noise."""
    g = torch.Generator().manual_seed(seed)
    t = 0.2 * torch.arange(1, 16)
    kinds = []
    for speed, lateral in ((0.5, 0.0), (8.0, 0.0), (25.0, 0.0), (15.0, 3.5)):
        x = speed * t + 0.3 * torch.randn(n_per, 15, generator=g)
        y = lateral * (t / 3.0) + 0.1 * torch.randn(n_per, 15, generator=g)
        kinds.append(torch.stack([x, y, torch.zeros_like(x), torch.full_like(x, speed)], -1))
    truth = torch.arange(4).repeat_interleave(n_per)
    return torch.cat(kinds), truth


@pytest.mark.parametrize("kind", ["endpoint", "anchor"])
def test_kmeans_recovers_separated_motions_deterministically(kind):
    plans, truth = four_kinds_of_plans()
    km = KMeansClusterer(kind, num_clusters=4, seed=3).fit(plans)
    ids = km.assign(plans)
    assert ids.dtype == torch.int16 and ids.shape == (200,)
    for k in range(4):  # every motion is one cluster, and different motions are different clusters
        assert ids[truth == k].unique().numel() == 1
    assert ids.unique().numel() == 4
    again = KMeansClusterer(kind, num_clusters=4, seed=3).fit(plans).assign(plans)
    assert torch.equal(ids, again)
    # a TensorDict works like a plan tensor, and the fitted state survives a round trip
    td = synthetic_scenes(8)
    restored = KMeansClusterer(kind, num_clusters=4)
    restored.load_state_dict(km.state_dict())
    assert torch.equal(restored.assign(td), km.assign(td["expert_plan"]))


@pytest.mark.parametrize(
    ("kind", "n", "k"), [("endpoint", 600, 16), ("anchor", 600, 16), ("endpoint", 20_500, 8)]
)
def test_kmeans_nearest_centroid_equals_sklearn_predict(tmp_path, kind, n, k):
    """The stored centres assign exactly as the fitted scikit-learn model's predict (also the
    MiniBatchKMeans of a large buffer), and survive a weights_only checkpoint round trip."""
    from sklearn.cluster import KMeans, MiniBatchKMeans

    from caps_rl.checkpoint import load_checkpoint
    from caps_rl.clustering.kmeans import FEATURES, MINIBATCH_ABOVE, MINIBATCH_SIZE, N_INIT

    g = torch.Generator().manual_seed(n + k)
    plans = torch.cumsum(3.0 * torch.randn(n, 15, 4, generator=g), dim=1)  # overlapping clouds
    km = KMeansClusterer(kind, num_clusters=k, seed=5).fit(plans)
    features = FEATURES[kind](plans)
    big = n > MINIBATCH_ABOVE
    ref = (
        MiniBatchKMeans(k, random_state=5, n_init=N_INIT, batch_size=MINIBATCH_SIZE)
        if big
        else KMeans(k, random_state=5, n_init=N_INIT)
    ).fit(features)
    held_out = torch.cumsum(3.0 * torch.randn(500, 15, 4, generator=g), dim=1)
    for batch in (plans, held_out):
        ours = km.assign(batch)
        theirs = torch.as_tensor(ref.predict(FEATURES[kind](batch)), dtype=torch.int16)
        assert torch.equal(ours, theirs)
        assert ours.unique().numel() > 1
    path = tmp_path / "kmeans.pt"
    torch.save(km.state_dict(), path)
    state = load_checkpoint(path, what="k-means state")  # weights_only: no pickled model inside
    assert set(state) == {"kind", "num_clusters", "seed", "centroids"}
    restored = KMeansClusterer(kind, num_clusters=k)
    restored.load_state_dict(state)
    assert torch.equal(restored.assign(held_out), km.assign(held_out))


def test_kmeans_state_without_centroids_is_refused():
    km = KMeansClusterer("endpoint", num_clusters=2)
    old = {"kind": "endpoint", "num_clusters": 2, "seed": 0, "model": b"pickled sklearn"}
    with pytest.raises(ValueError, match="no 'centroids' tensor"):
        km.load_state_dict(old)
    with pytest.raises(ValueError, match=r"float tensor \[2, D\]"):
        km.load_state_dict({**old, "centroids": torch.zeros(3, 4)})
    assert not km.fitted


def test_kmeans_bad_input():
    with pytest.raises(ValueError, match="kind"):
        KMeansClusterer("curvature")
    with pytest.raises(ValueError, match="at least num_clusters"):
        KMeansClusterer("endpoint", num_clusters=64).fit(torch.zeros(10, 15, 4))
    with pytest.raises(RuntimeError, match="fit"):
        KMeansClusterer("anchor").assign(torch.zeros(2, 15, 4))


def test_vq_labels_are_deterministic_and_touch_no_state():
    torch.manual_seed(0)
    model = Stage1Model(tiny_stage1_config(n_codes=8))
    model.train()
    model(synthetic_scenes(64, seed=1))  # one training forward: k-means init of the codebook
    before = {k: v.clone() for k, v in model.state_dict().items()}
    td = synthetic_scenes(40, seed=2)
    clusterer = VQClusterer(model, batch_size=7)
    a, b = clusterer.assign(td), clusterer.assign(td[torch.randperm(40)].clone())
    assert a.dtype == torch.int16 and a.shape == (40,)
    assert int(a.min()) >= 0 and int(a.max()) < 8
    assert torch.equal(clusterer.assign(td), a)
    assert sorted(b.tolist()) == sorted(a.tolist())  # per-sample: the batch order does not matter
    assert model.training  # restored
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_registry_builds_every_strategy():
    expected = {
        "caps": (CAPSPrioritizedSampler, True, "caps"),
        "caps_no_agents": (CAPSPrioritizedSampler, True, "no_agents"),
        "caps_no_agents_map": (CAPSPrioritizedSampler, True, "no_agents_map"),
        "endpoint": (CAPSPrioritizedSampler, False, None),
        "anchor": (CAPSPrioritizedSampler, False, None),
        "caps_oracle": (CAPSPrioritizedSampler, False, None),
        "per": (PrioritizedSampler, False, None),
        "uniform": (RandomSampler, False, None),
    }
    assert set(NAMES) == set(expected)
    for name, (cls, stage1, variant) in expected.items():
        s = make_sampler(name, 100, num_clusters=8 if name != "caps_oracle" else 22)
        assert isinstance(s.sampler, cls), name
        assert s.needs_stage1 is stage1 and s.stage1_variant == variant, name
    enc = tiny_stage1_config("no_agents_map").encoder
    assert not enc.use_agents and not enc.use_map and enc.use_future
    with pytest.raises(ValueError, match="unknown sampler 'vqvae'"):
        make_sampler("vqvae", 10)
    with pytest.raises(ValueError, match="capacity"):
        make_sampler("caps", 0)


def test_recluster_endpoint_rewrites_the_buffer_and_balances_draws(tmp_path):
    strategy = make_sampler("endpoint", 256, num_clusters=4, seed=0)
    rb = make_buffer(256, sampler=strategy.sampler, batch_size=400, scratch_dir=tmp_path / "s")
    plans, truth = four_kinds_of_plans(n_per=60)
    keep = torch.cat([torch.arange(0, 150), torch.arange(180, 190)])  # motion 3 is rare: 10 of 160
    td = synthetic_scenes(len(keep))
    td["expert_plan"] = plans[keep]
    add_samples(rb, td)
    assert strategy.label(td[:3]).tolist() == [-1, -1, -1]  # before any fit: unlabelled
    stats = strategy.recluster(rb)
    assert stats["clusters_used"] == 4
    ids = stored_column(rb, "cluster_id")
    rare = ids[150:]
    assert rare.unique().numel() == 1 and int(rare[0]) not in ids[:150].tolist()
    assert torch.equal(strategy.label(td), ids)
    drawn = rb.sample()["cluster_id"]
    share = float((drawn == rare[0]).float().mean())
    assert 0.15 < share < 0.35  # ~1/4 (balanced), though it is 6 % of the data
    assert make_sampler("uniform", 10).recluster(rb) == {}


def test_oracle_clusters_are_family_and_critical_and_balance_them(tmp_path):
    from caps_rl.clustering.oracle import ORACLE_CLUSTERS

    with pytest.raises(ValueError, match="sampler.num_clusters=8 is below the 22"):
        make_sampler("caps_oracle", 10, num_clusters=8)
    strategy = make_sampler("caps_oracle", 200, num_clusters=ORACLE_CLUSTERS)
    rb = make_buffer(200, sampler=strategy.sampler, batch_size=4000, scratch_dir=tmp_path / "s")
    td = synthetic_scenes(200)
    td["meta", "family"] = torch.zeros(200, dtype=torch.long)  # cruise...
    td["meta", "critical"] = torch.zeros(200, dtype=torch.bool)
    td["meta", "family"][190:] = 6  # ...and 10 samples of one rare family, 4 of them critical
    td["meta", "critical"][196:] = True
    add_samples(rb, td)
    assert strategy.label(td[:2]).tolist() == [-1, -1]  # before the first (re)clustering
    stats = strategy.recluster(rb)
    ids = stored_column(rb, "cluster_id").long()
    assert set(ids[:190].tolist()) == {0}
    assert ids[190:196].tolist() == [12] * 6 and ids[196:].tolist() == [13] * 4
    assert stats["clusters_used"] == 3
    drawn = rb.sample()["cluster_id"].long()
    assert 0.29 < float((drawn == 13).float().mean()) < 0.38  # ~1/3 at alpha 1, 2 % of the data
    lost = td[:1].clone()
    lost["meta", "family"] = torch.full((1,), -1)  # a sample of no scenario: unlabelled
    assert strategy.label(lost).tolist() == [-1]
    restored = make_sampler("caps_oracle", 200, num_clusters=ORACLE_CLUSTERS)
    restored.load_state_dict(strategy.state_dict())
    assert torch.equal(restored.label(td), strategy.label(td))


def test_per_priorities_follow_the_loss(tmp_path):
    strategy = make_sampler("per", 64)
    rb = make_buffer(64, sampler=strategy.sampler, batch_size=2000, scratch_dir=tmp_path / "s")
    add_samples(rb, synthetic_scenes(64))
    batch = rb.sample()
    assert "priority_weight" in batch.keys()
    index = torch.arange(64)
    loss = torch.full((64,), 1e-3)
    loss[7] = 100.0
    fake = type(batch)({"index": index}, batch_size=[64])  # after_step reads only "index"
    strategy.after_step(rb, fake, loss)
    drawn = rb.sample()["index"]
    assert float((drawn == 7).float().mean()) > 0.5
