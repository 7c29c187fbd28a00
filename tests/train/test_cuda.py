"""device=cuda: stage I, stage II, relabelling and the collection's planner run on the GPU when one is
present."""

from __future__ import annotations

import pytest
import torch

from caps_rl.data.buffer import add_samples, make_buffer
from caps_rl.data.synthetic import synthetic_scenes, tiny_planner_config, tiny_stage1_config
from caps_rl.models.planner import Planner, Stage1Model
from caps_rl.train.stage1 import Stage1RunConfig, run_stage1
from caps_rl.train.stage2 import Stage2RunConfig, run_stage2

pytestmark = pytest.mark.skipif(
    not torch.cuda.is_available(),
    reason="no CUDA GPU on this machine: the device=cuda path of stage I, II, relabel and the "
    "collection's planner is not run",
)


def test_stage1_stage2_and_relabel_on_cuda(tmp_path):
    torch.manual_seed(0)
    rb = make_buffer(128, scratch_dir=tmp_path / "s")
    add_samples(rb, synthetic_scenes(96, seed=0))
    model = Stage1Model(tiny_stage1_config(n_codes=8))
    cfg1 = Stage1RunConfig(steps=4, batch_size=16, device="cuda", progress=False)
    stats = run_stage1(model, rb, cfg1)
    assert all(p.device.type == "cuda" for p in model.parameters())
    assert torch.isfinite(torch.tensor(stats["loss"])) and stats["relabel_samples_per_s"] > 0
    ids = rb.storage._storage.get("cluster_id")[: len(rb)]
    assert ids.min() >= 0 and ids.max() < 8  # every sample labelled with a code
    planner = Planner(tiny_planner_config())
    cfg2 = Stage2RunConfig(steps=4, batch_size=16, device="cuda", progress=False)
    stats = run_stage2(planner, None, rb, cfg2)
    assert all(p.device.type == "cuda" for p in planner.parameters())
    assert torch.isfinite(torch.tensor(stats["loss"]))


def test_collection_plans_on_cuda_and_keeps_the_frames_on_the_cpu():
    """collect.device=cuda: the learner's planner runs on the GPU in the collecting process and
    drives both episodes; the frames and samples stay on the CPU."""
    from caps_rl.data.collect import CollectorConfig, EpisodeCollector, MixedPolicy
    from caps_rl.sim.scenarios import suite

    planner = Planner(tiny_planner_config()).eval()
    specs = suite("train_mix", n_episodes=2, seed=0)
    cfg = CollectorConfig(workers=0, device="cuda", progress=False, max_episode_s=1.6)
    with EpisodeCollector(cfg, planner_cfg=planner.cfg) as col:
        results = list(col.collect(specs, episode_ids=[0, 1], beta=0.0, planner=planner))
        policies = [m for m in col._collector.policy.modules() if isinstance(m, MixedPolicy)]
        assert policies and all(p.device.type == "cuda" for p in policies[0].planner.parameters())
    for r in results:
        assert r.samples is not None, r.error
        assert r.samples["ego_past"].device.type == "cpu"
        assert not bool(r.samples["expert_driven"].any())
