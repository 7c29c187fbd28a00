"""device=cuda: stage I, stage II and relabelling run on the GPU when one is present."""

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
    reason="no CUDA GPU on this machine: the device=cuda path of stage I, II and relabel is not run",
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
