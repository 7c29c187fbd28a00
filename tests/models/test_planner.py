"""Stage I / stage II models, deterministic cluster ids, and the TorchRL policy wrapper."""

import copy

import pytest
import torch

from caps_rl.models import (
    DecoderConfig,
    EncoderConfig,
    Planner,
    PlannerConfig,
    PlannerPolicy,
    Stage1Config,
    Stage1Model,
    VQConfig,
    cluster_ids,
    codebook_stats,
)

SMALL_ENC = {"d_model": 32, "n_heads": 4, "n_layers": 2, "dim_feedforward": 64}
SMALL_DEC = {"hidden": 32, "target_hidden": 16, "n_top_targets": 8}


def small_stage1(variant="caps", seed=0):
    torch.manual_seed(seed)
    cfg = Stage1Config.variant(
        variant,
        encoder=EncoderConfig(use_future=True, **SMALL_ENC),
        decoder=DecoderConfig(**SMALL_DEC),
        vq=VQConfig(n_codes=16, recon_hidden=32),
    )
    return Stage1Model(cfg)


def small_planner(seed=0):
    torch.manual_seed(seed)
    return Planner(
        PlannerConfig(encoder=EncoderConfig(**SMALL_ENC), decoder=DecoderConfig(**SMALL_DEC))
    )


def fit(model, td, steps=3, lr=1e-3):
    opt = torch.optim.Adam(model.parameters(), lr=lr, foreach=True)
    model.train()
    first = None
    for _ in range(steps):
        out = model(td)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        first = out["loss"].item() if first is None else first
    return first, out


def test_stage1_forward_backward(make_scene):
    td = make_scene(8, seed=0)
    model = small_stage1()
    out = model(td)
    for key in ("loss", "planner_loss", "vq_loss", "vq_recon", "vq_commitment", "perplexity"):
        assert out[key].shape == () and torch.isfinite(out[key]), key
    assert out["codes"].shape == (8,) and out["codes"].dtype == torch.int64
    assert ((out["codes"] >= 0) & (out["codes"] < 16)).all()
    assert out["per_sample_loss"].shape == (8,)
    out["loss"].backward()
    # the planner loss reaches the encoder through the straight-through quantised token
    assert model.encoder.ego_subgraph.out.weight.grad.abs().sum() > 0
    assert model.encoder.agent_subgraph.out.weight.grad.abs().sum() > 0
    assert model.decoder.traj_head[0].weight.grad.abs().sum() > 0
    assert model.vq.decoder[0].weight.grad.abs().sum() > 0


def test_stage1_decoder_sees_only_the_quantised_token(make_scene):
    """Two samples with the same code get the same target logits: no bypass around the VQ."""
    td = make_scene(4, seed=1)
    model = small_stage1().eval()
    fit(model, td, steps=1)
    model.eval()
    z_q = model.vq.codebook[model.assign(td)]
    out = model.reconstruct(td)
    ref = model.decoder.decode(z_q, td)
    assert torch.equal(out.plan, ref.plan)


def test_cluster_ids_are_deterministic(make_scene):
    td = make_scene(10, seed=2)
    model = small_stage1()
    fit(model, td, steps=3)
    model.train()
    state = {k: v.clone() for k, v in model.state_dict().items()}
    ids = cluster_ids(model, td)
    assert ids.dtype == torch.int16 and ids.shape == (10,)
    assert torch.equal(ids, cluster_ids(model, td))
    assert torch.equal(ids, cluster_ids(model, td, batch_size=3))  # per sample, not per batch
    assert model.training  # mode restored
    for k, v in model.state_dict().items():
        assert torch.equal(v, state[k]), k  # labelling changes nothing
    clone = small_stage1(seed=123)
    clone.load_state_dict(copy.deepcopy(model.state_dict()))
    assert torch.equal(cluster_ids(clone, td), ids)  # a fixed model, not a fixed process
    stats = codebook_stats(model, ids)
    assert 1 <= stats["used_codes"] <= 10 and stats["perplexity"] >= 1.0


def test_no_agents_variant_ignores_agents(make_scene):
    td = make_scene(6, seed=3)
    model = small_stage1("no_agents")
    fit(model, td, steps=2)
    other = td.clone()
    other["agents_past"] = td["agents_past"] + 5.0
    other["agents_future"] = td["agents_future"].flip(1)
    other["agents_mask"] = ~td["agents_mask"]
    model.eval()
    assert torch.equal(model.encode(other), model.encode(td))
    assert torch.equal(cluster_ids(model, other), cluster_ids(model, td))


def test_variants_and_config_validation():
    cfg = Stage1Config.variant("no_agents_map")
    assert cfg.encoder.use_future and not cfg.encoder.use_agents and not cfg.encoder.use_map
    assert Stage1Config.variant("caps").encoder.use_agents
    with pytest.raises(ValueError, match="variant"):
        Stage1Config.variant("no_route")
    with pytest.raises(ValueError, match="use_future"):
        Stage1Config(encoder=EncoderConfig(use_future=False))
    with pytest.raises(ValueError, match="use_future"):
        PlannerConfig(encoder=EncoderConfig(use_future=True))
    with pytest.raises(ValueError, match="vq_weight"):
        Stage1Config(vq_weight=-1.0)
    with pytest.raises(ValueError, match="Stage1Config.vq"):
        Stage1Config(vq={"n_codes": 8})


def test_planner_losses_and_importance_weights(make_scene):
    td = make_scene(6, seed=4)
    model = small_planner()
    out = model(td)
    assert out["per_sample_loss"].shape == (6,) and not out["per_sample_loss"].requires_grad
    w = torch.tensor([0.0, 1.0, 2.0, 0.5, 1.0, 3.0])
    weighted = model(td, weights=w)["loss"]
    torch.testing.assert_close(weighted, (w * out["per_sample_loss"]).mean())
    with pytest.raises(ValueError, match="weights"):
        model(td, weights=torch.ones(5))


def test_planner_trains(make_scene):
    td = make_scene(8, seed=5)
    model = small_planner()
    first, out = fit(model, td, steps=30, lr=3e-3)
    assert out["loss"].item() < 0.6 * first


def test_planner_never_reads_hindsight(make_scene):
    td = make_scene(4, seed=6)
    model = small_planner().eval()
    plan = model.plan(td)
    assert plan.shape == (4, 15, 4)
    bare = td.exclude(
        "ego_future", "ego_future_mask", "agents_future", "agents_future_mask", "expert_plan"
    )
    assert torch.equal(model.plan(bare), plan)


def test_policy_wrapper_any_batch_shape(make_scene):
    td = make_scene(3, seed=7)
    planner = small_planner().eval()
    policy = PlannerPolicy(planner)
    assert policy.out_keys == ["action"] and "map" in policy.in_keys
    expected = planner.plan(td)
    batched = policy(td.clone())
    assert batched["action"].shape == (3, 15, 4)
    torch.testing.assert_close(batched["action"], expected)
    single = policy(td[1].clone())  # a single env: batch dims []
    assert single["action"].shape == (15, 4)
    torch.testing.assert_close(single["action"], expected[1], atol=1e-5, rtol=0)
    nested = td.empty()
    nested["observation"] = td.select(*[k for k in policy.in_keys])
    nested_policy = PlannerPolicy(planner, scene_key="observation")
    assert nested_policy.in_keys[0] == ("observation", "ego_past")
    torch.testing.assert_close(nested_policy(nested)["action"], expected)
    with pytest.raises(ValueError, match="Planner"):
        PlannerPolicy(small_stage1())


def test_configs_round_trip_through_dicts():
    s1 = Stage1Config.variant("no_agents", vq=VQConfig(n_codes=32))
    again = Stage1Config.from_dict(s1.to_dict())
    assert again == s1 and isinstance(again.vq, VQConfig) and again.vq.n_codes == 32
    p = PlannerConfig(decoder=DecoderConfig(offroad_check_steps=(14,)))
    assert PlannerConfig.from_dict(p.to_dict()) == p
    with pytest.raises(ValueError, match="bogus"):
        Stage1Config.from_dict({"bogus": 1})
    with pytest.raises(ValueError, match="PlannerConfig.encoder.*d_modle"):
        PlannerConfig.from_dict({"encoder": {"d_modle": 64}})


def designed_stage1(seed=0, **kwargs):
    torch.manual_seed(seed)
    cfg = Stage1Config(
        encoder=EncoderConfig(use_future=True, **SMALL_ENC),
        decoder=DecoderConfig(**SMALL_DEC),
        vq=VQConfig(n_codes=16, recon_hidden=32),
        **kwargs,
    )
    return Stage1Model(cfg)


def test_expert_future_encodes_and_rebuilds_the_expert_plan(make_scene):
    td = make_scene(6, seed=4)
    other = td.clone()
    other["ego_future"] = td["ego_future"] + 3.0  # the executed future differs
    hindsight, expert = designed_stage1(), designed_stage1(future="expert")
    for m in (hindsight, expert):
        fit(m, td, steps=2)
        m.eval()
    assert not torch.equal(hindsight.encode(other), hindsight.encode(td))
    assert torch.equal(expert.encode(other), expert.encode(td))  # reads expert_plan only
    moved = td.clone()
    moved["expert_plan"] = td["expert_plan"] + 3.0
    assert not torch.equal(expert.encode(moved), expert.encode(td))
    # the target is the expert plan: the loss does not move with the executed future
    torch.testing.assert_close(expert(other)["planner_loss"], expert(td)["planner_loss"])
    with pytest.raises(ValueError, match="future"):
        Stage1Config(future="learner")


def test_conditional_vq_gets_a_stop_gradient_past_token(make_scene):
    td = make_scene(8, seed=5)
    model = designed_stage1(conditional=True)
    out = model(td)
    assert torch.isfinite(out["context_loss"]) and out["codes"].shape == (8,)
    # the conditional decoder's loss reaches the future-aware encoder through the code, and not
    # the past-only encoder (stop-gradient): that one learns from its own prediction only
    model.zero_grad()
    td_ = model._with_future(td)
    ctx, past = model._context(model.vq(model.encoder.encode_ego(td_)).z_q, td_)
    model.decoder.loss(ctx, td_, td["ego_future"], td["ego_future_mask"])["total"].mean().backward()
    assert model.encoder.ego_subgraph.out.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in model.context_encoder.parameters())
    model.zero_grad()
    out = model(td)
    out["loss"].backward()
    assert model.context_encoder.ego_subgraph.out.weight.grad.abs().sum() > 0
    assert model.context_decoder.traj_head[0].weight.grad.abs().sum() > 0
    # the past-only encoder never reads a future: cluster ids come from the future-aware token
    model.eval()
    other = td.clone()
    other["ego_future"] = td["ego_future"].flip(1)
    assert torch.equal(
        model.context_encoder.encode_ego(other), model.context_encoder.encode_ego(td)
    )
    assert torch.equal(model.assign(td), model.vq.assign(model.encoder.encode_ego(td)))
    # the saved model round-trips
    clone = designed_stage1(seed=7, conditional=True)
    clone.load_state_dict(model.state_dict())
    clone.eval()
    assert torch.equal(clone.reconstruct(td).plan, model.reconstruct(td).plan)
