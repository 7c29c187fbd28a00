"""VectorNet encoder: padding and order never matter, ablation flags really remove the context."""

import pytest
import torch
from tensordict import TensorDict

from caps_rl.models.encoder import EncoderConfig, PolylineSubgraph, VectorNetEncoder

AGENT_KEYS = (
    "agents_past",
    "agents_past_mask",
    "agents_mask",
    "agents_id",
    "agents_future",
    "agents_future_mask",
)
MAP_KEYS = ("map", "map_mask")
MASKS = {
    "agents_past": "agents_past_mask",
    "agents_future": "agents_future_mask",
    "map": "map_mask",
    "route": "route_mask",
}
TOL = 1e-5


def small_encoder(seed=0, **kw):
    torch.manual_seed(seed)
    cfg = EncoderConfig(d_model=32, n_heads=4, n_layers=2, dim_feedforward=64, **kw)
    return VectorNetEncoder(cfg).eval()


def permute(td, keys, seed):
    """The same random permutation of dim 1 of every key, different for each sample."""
    td = td.clone()
    b, n = td[keys[0]].shape[:2]
    perm = torch.argsort(torch.rand(b, n, generator=torch.Generator().manual_seed(seed)), dim=1)
    rows = torch.arange(b)[:, None]
    for k in keys:
        td[k] = td[k][rows, perm]
    return td


def pad(x, dim, extra, value):
    shape = list(x.shape)
    shape[dim] = extra
    return torch.cat([x, torch.full(shape, value, dtype=x.dtype)], dim=dim)


def with_garbage_padding(td, seed=0):
    """Padded entries filled with large random numbers, plus extra padded agents/polylines/points."""
    g = torch.Generator().manual_seed(seed)
    td = td.clone()
    for key, mkey in MASKS.items():
        x, m = td[key], td[mkey]
        noise = 100.0 * torch.randn(x.shape, generator=g)
        td[key] = torch.where(m.unsqueeze(-1), x, noise)
    out = {}
    for k in AGENT_KEYS:  # 5 more agent slots, all padded
        out[k] = pad(
            td[k], 1, 5, False if td[k].dtype == torch.bool else (-1 if k == "agents_id" else 7.0)
        )
    out["map"] = pad(pad(td["map"], 1, 6, 9.0), 2, 3, -4.0)  # 6 more polylines, 3 more points
    out["map_mask"] = pad(pad(td["map_mask"], 1, 6, False), 2, 3, False)
    out["route"] = pad(td["route"], 1, 4, 55.0)
    out["route_mask"] = pad(td["route_mask"], 1, 4, False)
    for k in ("ego_past", "ego_future", "ego_future_mask"):
        out[k] = td[k]
    garbage_future = torch.where(
        td["ego_future_mask"].unsqueeze(-1),
        td["ego_future"],
        1e3 * torch.randn(td["ego_future"].shape, generator=g),
    )
    out["ego_future"] = garbage_future
    return TensorDict(out, batch_size=td.batch_size)


def test_shapes_and_ego_token(make_scene):
    td = make_scene(4, seed=1)
    enc = small_encoder()
    tokens, valid = enc(td)
    assert tokens.shape == (4, 1 + 16 + 48 + 1, 32)
    assert valid[:, 0].all()
    assert torch.equal(valid[:, 1:17], td["agents_mask"])
    torch.testing.assert_close(enc.encode_ego(td), tokens[:, 0], atol=TOL, rtol=0)  # cheaper path
    assert torch.isfinite(tokens).all()


@pytest.mark.parametrize("use_future", [False, True])
def test_scene_alone_encodes_as_in_a_batch(make_scene, use_future):
    """encode_ego drops what the whole batch pads: a lone scene drops more, with the same result."""
    td = make_scene(5, seed=12)
    td["agents_mask"][:, 9:] = False  # slots padded in every sample (dropped from the batch too)
    td["map_mask"][:, 40:] = False
    enc = small_encoder(use_future=use_future)
    batch = enc.encode_ego(td)
    alone = torch.cat([enc.encode_ego(td[i : i + 1]) for i in range(5)])
    torch.testing.assert_close(alone, batch, atol=TOL, rtol=0)
    torch.testing.assert_close(batch, enc(td)[0][:, 0], atol=TOL, rtol=0)


@pytest.mark.parametrize("use_future", [False, True])
def test_invariant_to_agent_and_polyline_order(make_scene, use_future):
    td = make_scene(6, seed=2)
    enc = small_encoder(use_future=use_future)
    ref = enc.encode_ego(td)
    shuffled = permute(permute(td, AGENT_KEYS, seed=3), MAP_KEYS, seed=4)
    assert not torch.equal(shuffled["map"], td["map"])
    torch.testing.assert_close(enc.encode_ego(shuffled), ref, atol=TOL, rtol=0)


@pytest.mark.parametrize("use_future", [False, True])
def test_padding_changes_nothing(make_scene, use_future):
    td = make_scene(6, seed=5)
    enc = small_encoder(use_future=use_future)
    padded = with_garbage_padding(td)
    assert padded["agents_past"].shape[1] == 21 and padded["map"].shape[1:3] == (54, 23)
    torch.testing.assert_close(enc.encode_ego(padded), enc.encode_ego(td), atol=TOL, rtol=0)


def test_polyline_subgraph_is_vectornet_concat():
    """The factored layer equals VectorNet's Linear(concat(h, maxpool(h))) with the same weights."""
    torch.manual_seed(0)
    sg = PolylineSubgraph(5, 16, layers=3)
    pts = torch.randn(3, 4, 7, 5)
    mask = torch.rand(3, 4, 7) > 0.3
    mask[0, 0] = False  # an all-padded polyline
    h = torch.where(mask.unsqueeze(-1), pts, torch.zeros_like(pts))
    for i, (proj, norm) in enumerate(zip(sg.point_proj, sg.norms, strict=True)):
        if i > 0:
            weight = torch.cat([proj.weight, sg.pool_proj[i - 1].weight], dim=1)
            pre = torch.nn.functional.linear(h, weight, proj.bias)
        else:
            pre = proj(h)
        g = torch.relu(norm(pre))
        pooled = g.masked_fill(~mask.unsqueeze(-1), float("-inf")).amax(-2)
        pooled = torch.where(mask.any(-1, keepdim=True), pooled, torch.zeros_like(pooled))
        h = torch.cat([g, pooled.unsqueeze(-2).expand_as(g)], dim=-1)
    final = h.masked_fill(~mask.unsqueeze(-1), float("-inf")).amax(-2)
    final = torch.where(mask.any(-1, keepdim=True), final, torch.zeros_like(final))
    torch.testing.assert_close(sg(pts, mask), sg.out(final[..., :8]), atol=1e-6, rtol=0)
    torch.testing.assert_close(final[..., :8], final[..., 8:])


def _other_agents(td, seed):
    other = td.clone()
    src = permute(td, AGENT_KEYS, seed)  # different agents in every slot, plus new ones
    g = torch.Generator().manual_seed(seed)
    for k in ("agents_past", "agents_future"):
        other[k] = src[k] + torch.randn(src[k].shape, generator=g)
    other["agents_mask"] = torch.ones_like(td["agents_mask"])
    other["agents_past_mask"] = torch.ones_like(td["agents_past_mask"])
    other["agents_future_mask"] = torch.ones_like(td["agents_future_mask"])
    return other


def test_no_agents_ignores_agents(make_scene):
    td = make_scene(4, seed=6)
    other = _other_agents(td, seed=7)
    with_agents = small_encoder(use_future=True)
    assert not torch.allclose(with_agents.encode_ego(other), with_agents.encode_ego(td), atol=1e-3)
    no_agents = small_encoder(use_future=True, use_agents=False)
    assert torch.equal(no_agents.encode_ego(other), no_agents.encode_ego(td))
    assert no_agents(td)[0].shape[1] == 1 + 48 + 1


def test_no_agents_map_ignores_agents_map_and_route(make_scene):
    td = make_scene(4, seed=8)
    other = _other_agents(td, seed=9)
    other["map"] = td["map"] + 3.0
    other["map_mask"] = torch.ones_like(td["map_mask"])
    other["route"] = td["route"].flip(1)
    enc = small_encoder(use_future=True, use_agents=False, use_map=False)
    assert torch.equal(enc.encode_ego(other), enc.encode_ego(td))
    changed = td.clone()
    changed["ego_past"] = td["ego_past"] * 1.1
    assert not torch.allclose(enc.encode_ego(changed), enc.encode_ego(td), atol=1e-3)


@pytest.mark.parametrize("use_future", [False, True])
def test_futures_only_seen_with_use_future(make_scene, use_future):
    td = make_scene(4, seed=10, truncate_prob=0.0)
    other = td.clone()
    other["ego_future"] = td["ego_future"] * 0.5
    other["agents_future"] = td["agents_future"] + 2.0
    enc = small_encoder(use_future=use_future)
    same = torch.allclose(enc.encode_ego(other), enc.encode_ego(td), atol=1e-4)
    assert same != use_future


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"d_model": 30, "n_heads": 4}, "n_heads"),
        ({"d_model": 0}, "d_model"),
        ({"d_model": 33, "n_heads": 1}, "d_model"),
        ({"n_layers": 0}, "n_layers"),
        ({"dropout": 1.0}, "dropout"),
        ({"pos_scale": -1.0}, "pos_scale"),
        ({"use_agents": 1}, "use_agents"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        EncoderConfig(**kwargs)


def test_missing_key_and_bad_shape(make_scene):
    td = make_scene(2, seed=11)
    enc = small_encoder()
    with pytest.raises(KeyError, match="route_mask"):
        enc(td.exclude("route_mask"))
    bad = td.clone()
    bad["map"] = bad["map"][..., :5]
    with pytest.raises(ValueError, match="'map'"):
        enc(bad)
    with pytest.raises(ValueError, match="batch dims"):
        enc(td[0])
