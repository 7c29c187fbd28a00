"""scripts/bench_train.py runs old (the base commit) against new end to end and writes its JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from caps_rl.bench.train import parse_args
from caps_rl.data.buffer import add_samples, make_buffer, save_buffer
from caps_rl.data.synthetic import synthetic_scenes

ROOT = Path(__file__).resolve().parents[2]


def test_bench_train_old_against_new(tmp_path):
    rb = make_buffer(64, scratch_dir=tmp_path / "scratch")
    add_samples(rb, synthetic_scenes(48, seed=0))  # stands in for the collected scenes
    save_buffer(rb, tmp_path / "scenes")
    out = tmp_path / "bench.json"
    args = [
        f"data={tmp_path / 'scenes'}",
        "models=run",
        "steps=2",
        "batch_size=8",
        "repeats=1",
        "eval_samples=16",
        f"output={out}",
    ]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_train.py"), *args],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out.read_text())
    for stage in ("stage2", "stage1"):
        figs = result["figures"][f"run/{stage}"]
        assert figs["same_initial_weights"]  # both trees start from the same weights
        assert figs["old"]["samples_per_s"]["process"] > 0
        assert figs["new"]["samples_per_s"]["process"] > 0
        # same draws, same start: the held-out losses agree closely after the same samples
        assert figs["new"]["eval_loss"] == pytest.approx(figs["old"]["eval_loss"], rel=1e-2)
    assert "relabel_samples_per_s" in result["figures"]["run/stage1"]["new"]
    assert "run/relabel" in result["goals"]
    assert result["machine"]["worker_torch_threads"] == [1]  # the default threads=1, per worker
    assert "| run | relabel |" in proc.stdout


def test_bad_arguments_are_refused():
    with pytest.raises(SystemExit, match="models="):
        parse_args(["models=huge"])
    with pytest.raises(SystemExit):
        parse_args(["steps=0"])
