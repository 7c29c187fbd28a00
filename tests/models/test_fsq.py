"""Finite scalar quantiser: the grid and its mixed-radix ids, the straight-through gradient, the
quantiser's interface inside a stage I model, its config and its checkpoints."""

from __future__ import annotations

import copy
import math
from dataclasses import asdict

import pytest
import torch

from caps_rl.clustering.caps import VQClusterer
from caps_rl.data.buffer import add_samples, make_buffer, stored_column
from caps_rl.data.synthetic import synthetic_scenes, tiny_stage1_config
from caps_rl.models import FiniteScalarQuantizer, FSQConfig, Stage1Config, Stage1Model, VQConfig
from caps_rl.models.planner import cluster_ids, codebook_stats
from caps_rl.models.vq import VectorQuantizer
from caps_rl.train.losses import STAGE1_KEYS
from caps_rl.train.stage1 import run_stage1

DIM = 16


def quantizer(levels, seed=0, **kw) -> FiniteScalarQuantizer:
    torch.manual_seed(seed)
    return FiniteScalarQuantizer(DIM, FSQConfig(levels=tuple(levels), **kw))


@pytest.mark.parametrize("levels", [(4, 4, 4), (5, 3), (2, 2, 2), (8, 5, 5, 5), (7,)])
def test_ids_lie_in_the_grid_and_index_it_one_to_one(levels):
    q = quantizer(levels)
    k = math.prod(levels)
    assert q.n_codes == k and q.codebook.shape == (k, DIM)
    codes = q.assign(10.0 * torch.randn(4096, DIM))
    assert codes.dtype == torch.int64 and int(codes.min()) >= 0 and int(codes.max()) < k
    # every grid point has one id, and the id gives the point back (the mixed-radix bijection)
    ids = torch.arange(k)
    points = q.grid(ids)  # normalised, [k, n]
    assert points.shape == (k, len(levels)) and points.abs().max() <= 1.0
    assert len(torch.unique(points, dim=0)) == k
    integers = torch.round(points * q.half_width)
    assert torch.equal(q._index(integers), ids)
    for i, level in enumerate(levels):  # each coordinate takes exactly its level count of values
        assert len(torch.unique(integers[:, i])) == level
    # and every bounded input lands on one of these points
    b = torch.round(q.bound(20.0 * torch.randn(4096, len(levels))))
    assert set(map(tuple, b.tolist())) <= set(map(tuple, integers.tolist()))


def test_even_levels_are_offset_by_half_a_step():
    q = quantizer((4, 2))
    values = torch.round(q.bound(torch.linspace(-30, 30, 2001)[:, None].expand(-1, 2)))
    assert sorted(torch.unique(values[:, 0]).tolist()) == [-2.0, -1.0, 0.0, 1.0]
    assert sorted(torch.unique(values[:, 1]).tolist()) == [-1.0, 0.0]
    odd = quantizer((5,))
    five = torch.round(odd.bound(torch.linspace(-30, 30, 2001)[:, None]))
    assert sorted(torch.unique(five).tolist()) == [-2.0, -1.0, 0.0, 1.0, 2.0]
    assert (
        abs(float(odd.bound(torch.zeros(1)))) < 1e-6
        and abs(float(q.bound(torch.zeros(2))[0])) < 1e-2
    )
    # all 4 x 2 codes are reached from random inputs
    assert len(torch.unique(q.assign(5.0 * torch.randn(4096, DIM)))) == 8


def test_gradients_flow_through_the_straight_through_estimator():
    q = quantizer((4, 4, 4)).train()
    z = torch.randn(64, DIM, requires_grad=True)
    out = q(z)
    target = torch.randn_like(out.z_q)
    ((out.z_q - target) ** 2).mean().backward()
    assert z.grad is not None and z.grad.abs().sum() > 0
    assert q.project_in.weight.grad.abs().sum() > 0  # rounding did not cut the path
    assert q.project_out.weight.grad.abs().sum() > 0
    # z_q is exactly the up-projection of the grid point of its code
    torch.testing.assert_close(out.z_q.detach(), q.code_vectors(out.codes).detach())
    torch.testing.assert_close(q.codebook[out.codes].detach(), out.z_q.detach())


def test_losses_and_stats_of_the_vq_interface():
    q = quantizer((4, 4, 4), live_window=3).train()
    assert q.live_codes == 0 and q.restarts == 0 and q.perplexity == 0.0
    out = q(torch.randn(256, DIM))
    for name in ("loss", "recon", "codebook", "commitment", "perplexity"):
        assert getattr(out, name).shape == () and torch.isfinite(getattr(out, name)), name
    assert float(out.codebook) == 0.0 and float(out.commitment) == 0.0  # nothing to learn there
    torch.testing.assert_close(out.loss, q.cfg.recon_weight * out.recon)
    used = len(torch.unique(out.codes))
    assert q.live_codes == used and q.perplexity == pytest.approx(float(out.perplexity))
    assert 1.0 <= q.perplexity <= used
    with torch.no_grad():  # codes no batch uses for live_window steps are no longer live
        q.project_in.bias.fill_(50.0)
    for _ in range(3):
        q(torch.zeros(8, DIM))
    assert q.live_codes == 1 and q.restarts == 0
    with pytest.raises(ValueError, match="shape"):
        q(torch.randn(4, DIM + 1))


def test_assign_is_deterministic_and_matches_forward_in_eval_mode():
    q = quantizer((5, 4, 3))
    z = torch.randn(300, DIM)
    q.train()
    q(z)
    state = copy.deepcopy(q.state_dict())
    q.eval()
    codes = q(z).codes
    assert torch.equal(q.assign(z), codes)
    assert torch.equal(q.assign(z), q.assign(z))
    assert torch.equal(q.assign(z.reshape(3, 100, DIM)), codes.reshape(3, 100))
    for k, v in q.state_dict().items():  # eval forward and assign touch no state
        assert torch.equal(v, state[k]), k
    clone = quantizer((5, 4, 3), seed=7)
    clone.load_state_dict(state)
    assert torch.equal(clone.assign(z), codes)


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"levels": ()}, "levels"),
        ({"levels": (4, 1)}, "levels"),
        ({"levels": (4, 2.5)}, "levels"),
        ({"levels": (64, 64, 64)}, "int16"),
        ({"live_window": 0}, "live_window"),
        ({"eps": 1.0}, "eps"),
        ({"recon_weight": -1.0}, "recon_weight"),
    ],
)
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=f"FSQConfig.*{match}|{match}"):
        FSQConfig(**kw)


def test_stage1_model_with_fsq_trains_and_clusters(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_stage1_config(fsq_levels=(2, 4))
    model = Stage1Model(cfg)
    assert isinstance(model.vq, FiniteScalarQuantizer) and cfg.n_codes == 8
    rb = make_buffer(128, scratch_dir=tmp_path / "s")
    add_samples(rb, synthetic_scenes(96, seed=0))
    stats = run_stage1(model, rb, dict(steps=6, batch_size=16, progress=False, seed=0))
    for key in ("loss", "vq_loss", "vq_recon", "vq_commitment", "perplexity", "live_codes"):
        assert key in stats and math.isfinite(stats[key]), key
    assert stats["restarts"] == 0 and 1 <= stats["live_codes"] <= 8
    ids = stored_column(rb, "cluster_id")
    assert ids.dtype == torch.int16 and int(ids.min()) >= 0 and int(ids.max()) < 8
    scenes = synthetic_scenes(20, seed=3)
    again = cluster_ids(model, scenes)
    assert torch.equal(again, cluster_ids(model, scenes, batch_size=3))
    assert torch.equal(again, VQClusterer(model).assign(scenes))
    assert VQClusterer(model).num_clusters == 8
    st = codebook_stats(model, again)
    assert st["restarts"] == 0 and 1 <= st["used_codes"] <= 8
    # the encoder learns through the quantised token
    model.train()
    model.zero_grad()
    model(scenes.select(*STAGE1_KEYS))["loss"].backward()
    assert model.encoder.ego_subgraph.out.weight.grad.abs().sum() > 0
    # reconstruct decodes the code's grid vector
    model.eval()
    ref = model.decoder.decode(model.vq.code_vectors(model.assign(scenes)), scenes)
    assert torch.equal(model.reconstruct(scenes).plan, ref.plan)


def test_stage1_config_round_trip_and_old_configs_load_as_vq(tmp_path):
    from caps_rl.checkpoint import save_checkpoint
    from caps_rl.models.files import load_stage1, stage1_config_from_dict

    cfg = tiny_stage1_config(fsq_levels=(4, 2))
    assert Stage1Config.from_dict(cfg.to_dict()) == cfg
    assert stage1_config_from_dict(asdict(cfg)) == cfg
    old = asdict(tiny_stage1_config())
    del old["quantizer"], old["fsq"]  # a config written before FSQ existed
    assert Stage1Config.from_dict(copy.deepcopy(old)).quantizer == "vq"
    assert stage1_config_from_dict(old) == tiny_stage1_config()
    with pytest.raises(ValueError, match="quantizer"):
        Stage1Config(quantizer="pq")
    # a stage I file (the trainer's stage1.pt) loads with its quantiser and the same ids
    model = Stage1Model(cfg)
    scenes = synthetic_scenes(12, seed=5)
    model.train()
    model(scenes.select(*STAGE1_KEYS))
    path = save_checkpoint(
        tmp_path / "stage1.pt", {"stage1_cfg": asdict(cfg), "stage1": model.state_dict()}
    )
    loaded = load_stage1(path)
    assert isinstance(loaded.vq, FiniteScalarQuantizer) and loaded.cfg == cfg
    assert torch.equal(cluster_ids(loaded, scenes), cluster_ids(model, scenes))
    assert loaded.vq.live_codes == model.vq.live_codes
    vq_model = Stage1Model(tiny_stage1_config())
    path = save_checkpoint(
        tmp_path / "old.pt", {"stage1_cfg": old, "stage1": vq_model.state_dict()}
    )
    assert isinstance(load_stage1(path).vq, VectorQuantizer)


def test_vq_has_the_same_code_vector_interface():
    vq = VectorQuantizer(DIM, VQConfig(n_codes=8))
    codes = torch.tensor([0, 3, 7])
    assert vq.n_codes == 8 and torch.equal(vq.code_vectors(codes), vq.codebook[codes])


def test_the_keyframe_probe_embeds_with_fsq():
    from caps_rl.eval.probe import embed_scenes

    model = Stage1Model(tiny_stage1_config(fsq_levels=(2, 4)))
    scenes = synthetic_scenes(9, seed=4)
    z_e, codes, z_q = embed_scenes(model, scenes, batch_size=4)
    assert z_e.shape == z_q.shape == (9, model.cfg.encoder.d_model) and codes.shape == (9,)
    assert codes.tolist() == cluster_ids(model, scenes).tolist()
    ref = model.vq.code_vectors(torch.as_tensor(codes)).detach().numpy()
    assert abs(z_q - ref).max() < 1e-6  # the probe's quantised signal is the grid vector
