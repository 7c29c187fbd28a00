"""The training fast paths compute what the plain modules compute: values and gradients.

`encode_ego` (packed subgraphs, explicit attention, `_PointMax`) against the encoder's full
forward through `nn.TransformerEncoder` (SDPA, every padded slot present); `_attention` against
`nn.MultiheadAttention`; `_PointMax` against `amax`; the packed target head against the dense one; the fused optimiser
against the plain one.
"""

from __future__ import annotations

import pytest
import torch

from caps_rl.models.decoder import NEG_INF, DecoderConfig, TNTDecoder, build_candidates
from caps_rl.models.encoder import (
    EncoderConfig,
    VectorNetEncoder,
    _attention,
    masked_max_nonneg,
)
from caps_rl.models.planner import Stage1Config, Stage1Model
from caps_rl.train.common import StageRunConfig, make_optimizer

TOL = 1e-5


def _grads(module: torch.nn.Module, loss: torch.Tensor, **extra) -> dict[str, torch.Tensor]:
    """Gradients of `loss` by parameter name (and by the names of `extra` input tensors)."""
    named = [(n, p) for n, p in module.named_parameters() if p.requires_grad] + list(extra.items())
    names, params = [n for n, _ in named], [p for _, p in named]
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return {n: g for n, g in zip(names, grads, strict=True) if g is not None}


@pytest.mark.parametrize("use_future", [False, True])
def test_encode_ego_matches_the_full_forward_with_gradients(make_scene, use_future):
    torch.manual_seed(0)
    cfg = EncoderConfig(d_model=32, n_heads=4, n_layers=2, subgraph_layers=3, dim_feedforward=64)
    enc = VectorNetEncoder(EncoderConfig(**{**cfg.__dict__, "use_future": use_future}))
    td = make_scene(12, seed=3)
    weights = torch.randn(12, 32, generator=torch.Generator().manual_seed(1))
    fast = enc.encode_ego(td)
    full = enc(td)[0][:, 0]
    torch.testing.assert_close(fast, full, atol=TOL, rtol=0)
    g_fast = _grads(enc, (fast * weights).sum())
    g_full = _grads(enc, (full * weights).sum())
    assert set(g_fast) == set(g_full) and len(g_fast) > 20
    for name in g_full:
        torch.testing.assert_close(g_fast[name], g_full[name], atol=TOL, rtol=1e-4, msg=name)


def test_attention_matches_multihead_attention_with_gradients():
    torch.manual_seed(0)
    mha = torch.nn.MultiheadAttention(32, 4, batch_first=True).double()
    x = torch.randn(5, 9, 32, dtype=torch.float64, requires_grad=True)
    pad = torch.rand(5, 9) < 0.4
    pad[:, 0] = False  # every query sees a valid key (the ego token)
    ref = mha(x, x, x, key_padding_mask=pad, need_weights=False)[0]
    out = _attention(mha, x, x, pad)
    torch.testing.assert_close(out, ref, atol=1e-12, rtol=0)
    g = torch.randn_like(ref)
    wrt = [x, mha.in_proj_weight, mha.in_proj_bias, mha.out_proj.weight]
    for a, b in zip(
        torch.autograd.grad(out, wrt, g), torch.autograd.grad(ref, wrt, g), strict=True
    ):
        torch.testing.assert_close(a, b, atol=1e-12, rtol=0)
    ego = _attention(mha, x[:, :1], x, pad)  # the ego-only query of the last layer
    torch.testing.assert_close(ego, ref[:, :1], atol=1e-12, rtol=0)


@pytest.mark.parametrize("points", [1, 7, 20])
def test_point_max_matches_amax_with_gradients(points):
    gen = torch.Generator().manual_seed(points)
    pre = torch.randn(6, 5, points, 16, generator=gen, dtype=torch.float64)
    mask = torch.rand(6, 5, points, generator=gen) < 0.7
    mask[0, 0] = False  # a fully padded polyline: pooled 0, no gradient
    x1, x2 = pre.clone().requires_grad_(), pre.clone().requires_grad_()
    fast = masked_max_nonneg(torch.relu(x1), mask)
    ref = (torch.relu(x2) * mask.unsqueeze(-1)).amax(dim=-2)
    torch.testing.assert_close(fast, ref, atol=0, rtol=0)
    g = torch.randn(fast.shape, generator=gen, dtype=torch.float64)
    fast.backward(g)
    ref.backward(g)
    torch.testing.assert_close(x1.grad, x2.grad, atol=0, rtol=0)
    assert x1.grad[0, 0].abs().sum() == 0


def test_fused_optimiser_trains_like_the_plain_one(make_scene):
    torch.manual_seed(0)
    cfg = Stage1Config(
        encoder=EncoderConfig(d_model=16, n_heads=2, n_layers=1, subgraph_layers=2, use_future=True)
    )
    a, b = Stage1Model(cfg), Stage1Model(cfg)
    b.load_state_dict(a.state_dict())
    run = StageRunConfig(lr=1e-2, weight_decay=0.01)
    fused = make_optimizer(a, run)
    plain = torch.optim.AdamW(b.parameters(), lr=1e-2, weight_decay=0.01)
    assert fused.param_groups[0]["fused"]
    td = make_scene(8, seed=5)
    with torch.no_grad():
        first = a(td)["loss"]
    for model, opt in ((a, fused), (b, plain)):
        for _ in range(3):
            opt.zero_grad()
            model(td)["loss"].backward()
            opt.step()
    # parameters are not compared one by one: some have a zero true gradient (the key bias, the
    # logit bias: softmax ignores a constant), which Adam turns from rounding noise into +-lr
    # steps in either optimiser; the function the model computes is what must agree
    with torch.no_grad():
        loss_a, loss_b = a(td)["loss"], b(td)["loss"]
    torch.testing.assert_close(loss_a, loss_b, atol=0, rtol=1e-3)  # float noise through Adam
    assert loss_a < first  # and it trained


def _dense_target_scores(dec):
    """The target head on every candidate (the code before packing), as the reference."""

    def target_scores(ctx, cands):
        hidden = dec.cand_embed(cands.feats) + dec.ctx_to_target(ctx).unsqueeze(1)
        out = dec.target_out(hidden)
        logits = out[..., 0].masked_fill(~cands.mask, NEG_INF)
        return logits, out[..., 1:] * dec.cfg.pos_scale

    return target_scores


def test_packed_target_head_matches_the_dense_one(make_scene):
    torch.manual_seed(0)
    dec = TNTDecoder(32, DecoderConfig(hidden=32, target_hidden=32, n_top_targets=6))
    td = make_scene(10, seed=4)
    ctx = torch.randn(10, 32, requires_grad=True)
    gt, gt_mask = td.get("ego_future"), td.get("ego_future_mask")
    cands = build_candidates(td, dec.cfg)
    assert 0 < int(cands.mask.sum()) < cands.mask.numel()  # some candidates are masked
    logits, offsets = dec.target_scores(ctx, cands)
    ref_logits, ref_offsets = _dense_target_scores(dec)(ctx, cands)
    torch.testing.assert_close(logits, ref_logits, atol=TOL, rtol=0)
    valid = cands.mask.unsqueeze(-1).expand_as(offsets)
    torch.testing.assert_close(offsets[valid], ref_offsets[valid], atol=TOL, rtol=0)
    fast = dec.loss(ctx, td, gt, gt_mask)
    g_fast = _grads(dec, fast["total"].sum(), ctx=ctx)
    plan_fast = dec.decode(ctx, td).plan
    dec.target_scores = _dense_target_scores(dec)  # the reference head on this instance
    ref = dec.loss(ctx, td, gt, gt_mask)
    g_ref = _grads(dec, ref["total"].sum(), ctx=ctx)
    for key in ref:
        torch.testing.assert_close(fast[key], ref[key], atol=TOL, rtol=0, msg=key)
    for name in g_ref:
        torch.testing.assert_close(g_fast[name], g_ref[name], atol=TOL, rtol=1e-4, msg=name)
    torch.testing.assert_close(plan_fast, dec.decode(ctx, td).plan, atol=TOL, rtol=0)
