"""Stage II: the loss goes down, the sampler shapes the draws, weights and PER priorities apply."""

from __future__ import annotations

import pytest
import torch

from caps_rl.checkpoint import save_checkpoint
from caps_rl.clustering import make_sampler
from caps_rl.data.buffer import add_samples, make_buffer, reassign_clusters
from caps_rl.data.synthetic import synthetic_scenes, tiny_planner_config
from caps_rl.models.files import load_planner, planner_entries
from caps_rl.models.planner import Planner
from caps_rl.train.losses import PLANNER_KEYS
from caps_rl.train.stage2 import Stage2RunConfig, run_stage2


def filled(tmp_path, name: str, n: int = 200, **kw):
    strategy = make_sampler(name, 256, num_clusters=2, **kw)
    rb = make_buffer(256, sampler=strategy.sampler, scratch_dir=tmp_path / name)
    td = synthetic_scenes(n, seed=0)
    add_samples(rb, td)
    if strategy.labels is not None:  # cluster 1 = critical frames (hard braking)
        reassign_clusters(rb, lambda items: items["meta", "critical"].to(torch.int16))
    return strategy, rb, td


def test_stage2_reduces_the_imitation_loss(tmp_path):
    torch.manual_seed(0)
    strategy, rb, _ = filled(tmp_path, "uniform")
    planner = Planner(tiny_planner_config())
    probe = synthetic_scenes(64, seed=1).select(*PLANNER_KEYS)
    with torch.no_grad():
        before = float(planner(probe)["loss"])
    opt = torch.optim.AdamW(planner.parameters(), lr=3e-3)
    stats = run_stage2(
        planner,
        opt,
        rb,
        Stage2RunConfig(steps=40, batch_size=32, progress=False),
        strategy=strategy,
    )
    with torch.no_grad():
        after = float(planner(probe)["loss"])
    assert after < 0.8 * before, (before, after)
    for key in (
        "loss",
        "loss_first",
        "loss_last",
        "samples_per_s",
        "sample_s",
        "train_s",
        "draw/rare_share",
        "draw/critical_share",
        "draw/family_share/cruise",
    ):
        assert key in stats, key
    assert stats["draw/draws"] == 40 * 32


def test_caps_draws_critical_frames_more_often_than_uniform(tmp_path):
    shares = {}
    for name in ("uniform", "caps"):
        strategy, rb, td = filled(tmp_path, name)
        planner = Planner(tiny_planner_config())
        stats = run_stage2(
            planner, None, rb, dict(steps=10, batch_size=50, progress=False), strategy=strategy
        )
        shares[name] = stats["draw/critical_share"]
    base = float(td["meta", "critical"].float().mean())
    assert abs(shares["uniform"] - base) < 0.1
    assert 0.35 < shares["caps"] < 0.65  # two clusters, balanced: half the draws are critical


def test_importance_weights_are_applied_when_the_sampler_gives_them(tmp_path):
    strategy, rb, _ = filled(tmp_path, "caps", beta=1.0)
    planner = Planner(tiny_planner_config())
    weighted = run_stage2(
        planner, None, rb, dict(steps=3, batch_size=32, progress=False), strategy=strategy
    )
    assert weighted["draw/mean_weight"] < 0.99
    plain = run_stage2(
        planner,
        None,
        rb,
        dict(steps=3, batch_size=32, progress=False, use_weights=False),
        strategy=strategy,
    )
    assert plain["draw/mean_weight"] == 1.0


def test_per_priorities_are_updated_every_step(tmp_path):
    strategy, rb, _ = filled(tmp_path, "per")
    tree = rb.sampler._sum_tree
    initial = torch.tensor([tree[i] for i in range(200)])
    assert torch.allclose(initial, initial[0])
    planner = Planner(tiny_planner_config())
    run_stage2(planner, None, rb, dict(steps=2, batch_size=16, progress=False), strategy=strategy)
    now = torch.tensor([tree[i] for i in range(200)])
    assert int((now != initial).sum()) >= 16
    # without a strategy a PrioritizedSampler still gets the loss as priority
    run_stage2(planner, None, rb, dict(steps=1, batch_size=16, progress=False))


def test_planner_checkpoint_round_trip(tmp_path):
    planner = Planner(tiny_planner_config()).eval()
    path = save_checkpoint(
        tmp_path / "ckpt" / "planner.pt", {**planner_entries(planner), "extra": 1}
    )
    loaded = load_planner(path)
    td = synthetic_scenes(4).select(*PLANNER_KEYS)
    assert torch.allclose(loaded.plan(td), planner.plan(td))
    torch.save({"something": 1}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a caps-rl planner checkpoint"):
        load_planner(tmp_path / "other.pt")
    with pytest.raises(ValueError, match="no such file"):
        load_planner(tmp_path / "missing.pt")


def test_ema_warms_up_then_averages_with_its_decay():
    """make_ema: the first update copies, then w <- w + (1 - d_t)(p - w) with
    d_t = min(decay, (1 + t) / (10 + t)); decay 0 means no average at all."""
    from caps_rl.train.common import EMA_WARMUP, make_ema

    assert make_ema(torch.nn.Linear(2, 2), 0.0) is None
    model = torch.nn.Linear(3, 1)
    ema = make_ema(model, 0.99)
    expect = None
    for t in range(30):
        with torch.no_grad():
            model.weight.add_(1.0)
        ema.update_parameters(model)
        w = model.weight.detach().clone()
        if expect is None:
            expect = w
        else:
            d = min(0.99, (1 + t) / (EMA_WARMUP + t))  # t updates before this one
            expect = expect + (1 - d) * (w - expect)
        torch.testing.assert_close(ema.module.weight, expect)
    assert int(ema.n_averaged) == 30 and ema.n_averaged.device.type == "cpu"
    assert float((model.weight - ema.module.weight).detach().min()) > 1.0  # it lags a moving model
