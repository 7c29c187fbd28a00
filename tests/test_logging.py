"""The W&B logger offline (no account, no network) and read back through the wandb CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from caps_rl.config import ConfigError, LoggerConfig, logger_mode
from caps_rl.logging import RunLogger
from caps_rl.sim.render import render_scene, render_scenes
from caps_rl.sim.scene import empty_scene

WANDB = str(Path(sys.executable).with_name("wandb"))


def read_run(run_dir: str) -> dict:
    """``wandb leet inspect --summary --json`` of an offline run folder (the CLI of wandb 0.31)."""
    out = subprocess.run(
        [WANDB, "leet", "inspect", "--summary", "--json", run_dir],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(out.stdout)


def scene(n_agents: int = 2):
    td = empty_scene()
    for a in range(n_agents):
        td["agents_mask"][a] = True
        td["agents_past"][a, -1] = torch.tensor(
            [10.0 + 12 * a, 3.5 * a, 1, 0, 8, 5, 2, 1, float(a == 1)]
        )
    td["map_mask"][0] = True
    td["map"][0, :, 0] = torch.linspace(-10, 80, 20)
    td["map"][0, :, 4] = 1.0
    td["expert_plan"][:, 0] = torch.arange(1, 16) * 2.0
    return td


def test_render_scene_is_an_rgb_image():
    img = render_scene(scene(), plan=torch.zeros(15, 4), title="cluster 3")
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    wide = render_scenes([scene(), scene(0), scene(3)])
    assert wide.shape[1] > 2 * img.shape[1]  # panels side by side
    assert wide.std() > 0  # something was drawn


def test_logger_mode_respects_wandb_mode(monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    assert logger_mode(LoggerConfig()) == "offline"  # the default never needs an account
    monkeypatch.setenv("WANDB_MODE", "disabled")
    assert logger_mode(LoggerConfig()) == "disabled"
    monkeypatch.setenv("WANDB_MODE", "dryrun")
    assert logger_mode(LoggerConfig()) == "offline"
    assert logger_mode(LoggerConfig(mode="online")) == "online"  # an explicit logger.mode wins
    monkeypatch.setenv("WANDB_MODE", "sometimes")
    with pytest.raises(ConfigError, match="logger.mode"):
        logger_mode(LoggerConfig())


def test_disabled_logger_writes_nothing(tmp_path):
    lg = RunLogger("disabled", str(tmp_path / "w"))
    lg.log_scalars(0, {"collect/samples": 3})
    lg.log_clusters(0, [1, 2], [0.5, 0.5])
    lg.log_eval(0, {"overall": {"ds": 1.0}, "families": {}})
    lg.finish()
    assert not (tmp_path / "w").exists()
    assert lg.run_path == "disabled"


def test_scalars_need_a_group(tmp_path):
    lg = RunLogger("disabled", str(tmp_path))
    with pytest.raises(ValueError, match="collect/"):
        lg.log_scalars(0, {"loss": 1.0})


def test_offline_run_reads_back_and_resumes(tmp_path, monkeypatch):
    monkeypatch.delenv("WANDB_MODE", raising=False)
    ckpt = tmp_path / "planner.pt"
    ckpt.write_bytes(b"weights")
    lg = RunLogger(
        "offline",
        str(tmp_path),
        project="caps-rl-test",
        config={"rounds": 2, "sampler": {"alpha": 1.0}},
    )
    run_id = lg.run_id
    for r in range(2):
        lg.log_scalars(
            r,
            {
                "collect/samples": 10 * (r + 1),
                "stage1/perplexity": torch.tensor(3.0),
                "stage2/loss": np.float32(1.5),
                "sampler/effective_sample_size": 7,
            },
        )
    lg.log_clusters(
        1, [5, 0, 3], [0.4, 0.0, 0.6], [0.5, 0.0, 1.0], {0: [scene()], 2: [scene(), scene(1)]}
    )
    lg.log_eval(
        1,
        {
            "overall": {"ds": 55.0, "sr": 50.0, "rc": 80.0, "n": 2},
            "families": {
                "cruise": {"ds": 60.0, "sr": 100.0, "rc": 90.0, "n": 1},
                "cut_in": {"ds": 50.0, "sr": 0.0, "rc": 70.0, "n": 1},
            },
        },
    )
    lg.log_checkpoint(str(ckpt), 1)
    first = lg.run_dir
    lg.finish()
    assert os.environ.get("WANDB_MODE") is None  # TorchRL's dryrun env var did not leak

    run = read_run(first)
    assert run["run_id"] == run_id and run["state"] == "finished"
    assert run["config"]["rounds"] == 2
    s = run["summary"]
    assert s["round"] == 1 and s["collect/samples"] == 20
    for key in (
        "stage1/perplexity",
        "stage2/loss",
        "sampler/effective_sample_size",
        "sampler/cluster_histogram",
        "sampler/clusters",
        "sampler/cluster_probability_table",
        "eval/ds",
        "eval/sr",
        "eval/rc",
        "eval/ds/cruise",
        "eval/sr/cut_in",
        "eval/families",
    ):
        assert key in s, key
    assert s["sampler/cluster_histogram"]["values"] == [5, 0, 3]
    assert s["sampler/clusters"]["nrows"] == 2  # clusters 0 and 2 (the empty one is left out)
    # the table's bird's-eye images are staged with the run (not in the home directory) for wandb sync
    staged = list((tmp_path / "wandb" / "data" / "artifacts" / "staging").iterdir())
    assert any(f.read_bytes()[:4] == b"\x89PNG" for f in staged)
    assert "WANDB_DATA_DIR" not in os.environ

    # resume: the same run id continues (a second offline segment of the same run)
    lg2 = RunLogger("offline", str(tmp_path), project="caps-rl-test", run_id=run_id)
    lg2.log_scalars(2, {"collect/samples": 30})
    second = lg2.run_dir
    lg2.finish()
    assert second != first
    run2 = read_run(second)
    assert run2["run_id"] == run_id and run2["summary"]["round"] == 2
