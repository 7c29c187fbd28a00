"""Stage I: a few steps reduce the loss, then every stored sample gets its (deterministic) VQ code."""

from __future__ import annotations

import pytest
import torch

from caps_rl.clustering import make_sampler
from caps_rl.clustering.caps import VQClusterer
from caps_rl.data.buffer import add_samples, make_buffer, stored, stored_column
from caps_rl.data.synthetic import synthetic_scenes, tiny_stage1_config
from caps_rl.models.planner import Stage1Model
from caps_rl.train.losses import STAGE1_KEYS
from caps_rl.train.stage1 import Stage1RunConfig, run_stage1


@torch.no_grad()
def eval_loss(model, td) -> float:
    model.eval()
    try:
        return float(model(td.select(*STAGE1_KEYS))["planner_loss"])
    finally:
        model.train()


def test_stage1_trains_then_labels_the_whole_buffer(tmp_path):
    torch.manual_seed(0)
    strategy = make_sampler("caps", 256, num_clusters=8)
    rb = make_buffer(256, sampler=strategy.sampler, scratch_dir=tmp_path / "s")
    add_samples(rb, synthetic_scenes(160, seed=0))
    model = Stage1Model(tiny_stage1_config(n_codes=8))
    probe = synthetic_scenes(64, seed=1)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    cfg = Stage1RunConfig(steps=40, batch_size=32, progress=False, seed=0)
    model(probe.select(*STAGE1_KEYS))  # initialise the codebook before measuring
    before = eval_loss(model, probe)
    stats = run_stage1(model, rb, cfg, optimizer=optimizer, strategy=strategy)
    after = eval_loss(model, probe)
    assert after < 0.8 * before, (before, after)
    for key in (
        "loss",
        "vq_loss",
        "perplexity",
        "live_codes",
        "restarts",
        "samples_per_s",
        "clusters_used",
        "buffer_perplexity",
        "loss_first",
        "loss_last",
    ):
        assert key in stats and isinstance(stats[key], (int, float)), key
    assert 1 <= stats["live_codes"] <= 8 and stats["samples_per_s"] > 0
    ids = stored_column(rb, "cluster_id")
    assert int(ids.min()) >= 0 and int(ids.max()) < 8
    assert torch.equal(ids, VQClusterer(model).assign(stored(rb)))  # labels = the model's codes
    assert strategy.sampler.stats()["num_unlabelled"] == 0
    assert sum(strategy.sampler.stats()["cluster_counts"]) == 160
    # warm start: same model and optimiser go on (the quantiser's step counter keeps counting)
    steps_before = int(model.vq.steps)
    run_stage1(
        model,
        rb,
        dict(steps=3, batch_size=16, progress=False),
        optimizer=optimizer,
        strategy=strategy,
    )
    assert int(model.vq.steps) == steps_before + 3


def test_stage1_without_strategy_and_bad_input(tmp_path):
    rb = make_buffer(64, scratch_dir=tmp_path / "s")
    model = Stage1Model(tiny_stage1_config(n_codes=4))
    with pytest.raises(ValueError, match="empty"):
        run_stage1(model, rb, dict(steps=1, progress=False))
    add_samples(rb, synthetic_scenes(20))
    stats = run_stage1(model, rb, dict(steps=2, batch_size=8, progress=False, relabel_batch_size=7))
    assert stats["steps"] == 2 and int(stored_column(rb, "cluster_id").min()) >= 0
    with pytest.raises(ValueError, match="batch_size"):
        Stage1RunConfig(batch_size=0)


def _fit(tmp_path, name: str, **kwargs):
    """A 12-step fit with dropout and dead-code restarts (every draw, restart and dropout mask
    depends on a generator a resume must restore), on its own copy of one buffer."""
    from dataclasses import replace

    strategy = make_sampler("caps", 256, num_clusters=8)
    rb = make_buffer(256, sampler=strategy.sampler, scratch_dir=tmp_path / name)
    add_samples(rb, synthetic_scenes(96, seed=0))
    cfg = tiny_stage1_config(n_codes=8)
    cfg = replace(
        cfg,
        encoder=replace(cfg.encoder, dropout=0.1),
        vq=replace(cfg.vq, dead_after=3),
    )
    torch.manual_seed(0)
    model = Stage1Model(cfg)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    run = Stage1RunConfig(steps=12, batch_size=16, progress=False, seed=5)
    try:
        stats = run_stage1(model, rb, run, optimizer=optimizer, strategy=strategy, **kwargs)
    except _Crash:
        return None
    return model, stats, stored_column(rb, "cluster_id")


class _Crash(Exception):
    pass


def test_a_fit_resumed_from_its_progress_checkpoint_ends_as_the_uninterrupted_one(tmp_path):
    whole_model, whole_stats, whole_ids = _fit(tmp_path, "whole")
    assert whole_model.vq.restarts > 0  # the restart generator is exercised
    saved: list[dict] = []

    def save_then_crash(state: dict) -> None:
        path = tmp_path / f"progress_{state['step']}.pt"
        torch.save(state, path)  # a round trip through the file, as the offline cell keeps it
        saved.append(torch.load(path, weights_only=True))
        if state["step"] == 8:
            raise _Crash

    assert _fit(tmp_path, "crashed", save_every=4, save=save_then_crash) is None
    assert [s["step"] for s in saved] == [4, 8]
    torch.manual_seed(123)  # another global RNG state than the fit had: the resume restores it
    model, stats, ids = _fit(tmp_path, "resumed", resume=saved[-1])
    for key, value in whole_model.state_dict().items():
        assert torch.equal(value, model.state_dict()[key]), key
    assert torch.equal(ids, whole_ids)
    timings = {"train_s", "samples_per_s", "relabel_s", "relabel_samples_per_s"}
    assert {k: v for k, v in stats.items() if k not in timings} == {
        k: v for k, v in whole_stats.items() if k not in timings
    }
    with pytest.raises(ValueError, match="resume at step 12 of a 12-step phase"):
        _fit(tmp_path, "late", resume={**saved[-1], "step": 12})
