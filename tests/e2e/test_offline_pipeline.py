"""The offline pipeline end to end, through the scripts: collect -> train_offline -> evaluate.

A tiny budget (2 episodes cut to 3 s, a 32-wide model, a few steps): it checks the plumbing, not
the learning. Also: a re-run of collect resumes, a non-empty foreign output is refused.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess

import pytest
from runs import COLLECT, OFFLINE_TINY, run_tool

from caps_rl.checkpoint import load_checkpoint
from caps_rl.train.offline import CollectRunConfig, collect_dataset

pytestmark = pytest.mark.slow


def run(script: str, *args: str, ok: bool = True) -> subprocess.CompletedProcess:
    proc = run_tool(script, *args, WANDB_MODE="disabled", OMP_NUM_THREADS="1")
    if ok and proc.returncode != 0:
        raise AssertionError(
            f"{script} failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
        )
    return proc


def summary(proc: subprocess.CompletedProcess) -> dict:
    out = proc.stdout
    return json.loads(out[out.index("{") :])


def test_collect_train_offline_evaluate(tmp_path):
    data, run_dir, results = tmp_path / "data", tmp_path / "run", tmp_path / "results.json"
    first = summary(run("collect.py", *COLLECT, f"output={data}"))
    assert first["episodes_done"] == 2 and first["samples"] > 0 and not first["resumed"]
    # the same command again: nothing left to do (resumed); another config: refused (the script exits 2)
    same = CollectRunConfig(
        output=str(data),
        suite="train_mix",
        episodes=2,
        seed=3,
        workers=0,
        max_episode_s=3.0,
        progress=False,
    )
    again = collect_dataset(same)
    assert (
        again["resumed"]
        and again["samples"] == first["samples"]
        and again["this_run"]["episodes"] == 0
    )
    with pytest.raises(ValueError, match="overwrite=true"):
        collect_dataset(dataclasses.replace(same, episodes=3))
    with pytest.raises(ValueError, match="overwrite=true"):  # other perception: another dataset
        collect_dataset(dataclasses.replace(same, perception="noisy"))

    trained = summary(
        run(
            "train_offline.py",
            f"data={data}",
            "sampler=caps",
            "steps=3",
            f"output={run_dir}",
            *OFFLINE_TINY,
        )
    )
    assert trained["stage1"]["steps"] == 3 and trained["stage2"]["steps"] == 3
    ckpt = load_checkpoint(run_dir / "checkpoint.pt", what="train_offline checkpoint")
    for key in (
        "planner",
        "planner_cfg",
        "optimizer",
        "stage1",
        "config",
        "counters",
        "sampler",
        "cluster_ids",
    ):
        assert key in ckpt, key
    assert ckpt["counters"]["samples"] == first["samples"]
    assert int(ckpt["cluster_ids"].min()) >= 0  # every sample labelled by stage I
    assert (run_dir / "stats.json").is_file() and (run_dir / "config.yaml").is_file()

    run(
        "evaluate.py",
        "policy=checkpoint",
        f"checkpoint={run_dir / 'checkpoint.pt'}",
        "suite=quick",
        "limit=1",
        "workers=0",
        "progress=false",
        f"output={results}",
    )
    rows = json.loads(results.read_text())
    assert rows["overall"]["n"] == 1 and len(rows["scenarios"]) == 1


@pytest.mark.parametrize(
    "override, match",
    [
        ({"suite": "bench999"}, "suite: unknown suite 'bench999'"),
        ({"episodes": 0}, "episodes: must be >= 1"),
        ({"families": ["cruise", "flying"]}, "families: unknown family 'flying'"),
        ({"backend": "dask"}, "backend: unknown backend 'dask'"),
        ({"output": ""}, "output: must be a directory path"),
        ({"perception": "lidar"}, "perception: unknown perception 'lidar'"),
        ({"noise": {"latency_frames": -1}}, "noise.latency_frames: .* got -1"),
    ],
)
def test_collect_refuses_bad_values_before_writing(tmp_path, override, match):
    cfg = CollectRunConfig(**{"output": str(tmp_path / "data"), **override})
    with pytest.raises(ValueError, match=match):
        collect_dataset(cfg)
    assert not (tmp_path / "data").exists()


def test_bad_paths_are_clear_errors(tmp_path):
    from caps_rl.train.offline import TrainOfflineConfig, train_offline

    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(ValueError, match="output: .* exists and is not a directory"):
        collect_dataset(CollectRunConfig(output=str(a_file)))
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.md").write_text("mine")
    with pytest.raises(ValueError, match=r"not a collection\); pass overwrite=true"):
        collect_dataset(CollectRunConfig(output=str(foreign), episodes=1, workers=0))
    assert (foreign / "notes.md").read_text() == "mine"
    with pytest.raises(ValueError, match="data: .* is not a dataset directory"):
        train_offline(TrainOfflineConfig(data=str(tmp_path / "none"), output=str(tmp_path / "run")))
