"""Shared by the end-to-end tests: how a script is run, and what two runs are compared on."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from caps_rl.train.trainer import STATE_FILE

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "continual_train.py"
# a continual run of a few episodes and a handful of optimiser steps (the machine has 2 shared cores)
TINY = [
    "progress=false",
    "collect.episodes_per_round=2",
    "collect.max_episode_s=6",
    "buffer.capacity=2000",
    "sampler.num_clusters=8",
    "model.encoder.d_model=16",
    "model.encoder.n_heads=2",
    "model.encoder.n_layers=1",
    "model.encoder.subgraph_layers=1",
    "model.encoder.dim_feedforward=32",
    "model.decoder.hidden=16",
    "model.decoder.target_hidden=16",
    "model.decoder.n_top_targets=4",
    "model.vq.restart_buffer=512",
    "model.vq.n_codes=8",
    "stage1.steps=2",
    "stage1.batch_size=8",
    "stage2.steps=2",
    "stage2.batch_size=8",
    "logger.cluster_examples=1",
    "logger.table_clusters=4",
]
# wall-clock figures: the only fields two equal runs may differ in
WALL_KEYS = {
    "collect_s",
    "stage1_s",
    "sampler_log_s",
    "stage2_s",
    "eval_s",
    "checkpoint_s",
    "wall_s",
    "collect_sps",
    "wall_time_s",
}


def script_env() -> dict:
    """The environment of a script run: unbuffered, W&B quiet and offline by default."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", WANDB_SILENT="true")
    env.pop("WANDB_MODE", None)  # the default must be offline without it
    # a wandb service started by this pytest process (tests/test_logging.py) would be shared with the
    # children through WANDB_SERVICE; a SIGKILLed child then leaves its run "in use" in that service
    env.pop("WANDB_SERVICE", None)
    return env


def run_script(run_dir: Path, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """scripts/continual_train.py on the TINY budget, to its end."""
    return subprocess.run(
        [sys.executable, str(SCRIPT), f"run_dir={run_dir}", *TINY, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=script_env(),
        cwd=run_dir.parent,
    )


def _strip_wall(obj):
    if isinstance(obj, dict):
        return {k: _strip_wall(v) for k, v in obj.items() if k not in WALL_KEYS}
    if isinstance(obj, list):
        return [_strip_wall(v) for v in obj]
    return obj


def fingerprint(run_dir: Path) -> dict:
    """Everything two equal runs must share, as tensors and plain values."""
    out: dict = {}
    ckpts = sorted((run_dir / "checkpoints").glob("round_*"))
    st = torch.load(ckpts[-1] / STATE_FILE, weights_only=True)
    n = st["buffer_len"]
    buffer = TensorDict.load_memmap(run_dir / "buffer")[:n]
    for key, value in buffer.items(include_nested=True, leaves_only=True):
        out[("buffer", key)] = value.clone()
    out["cluster_ids"] = st["cluster_ids"]
    for name in ("planner", "planner_opt", "stage1", "stage1_opt", "counters", "history"):
        out[("state", name)] = _strip_wall(st[name])
    for folder in sorted((run_dir / "models").glob("round_*")):
        for f in sorted(folder.glob("*.pt")):
            out[("models", folder.name, f.name)] = torch.load(f, weights_only=True)
    for f in sorted((run_dir / "eval").glob("*.json")):
        result = _strip_wall(json.loads(f.read_text()))
        # video paths relative to the run dir (a run dir may have been moved since)
        result["videos"] = ["eval/" + v.rsplit("/eval/", 1)[-1] for v in result.get("videos", [])]
        out[("eval", f.name)] = result
    return out


def differences(a, b, where: str = "") -> list[str]:
    """Paths at which two nested structures of tensors / dicts / lists / numbers differ."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        if not (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor)):
            return [f"{where}: tensor against {type(b).__name__}"]
        if a.shape != b.shape or a.dtype != b.dtype:
            return [f"{where}: {a.dtype}{list(a.shape)} against {b.dtype}{list(b.shape)}"]
        same = torch.equal(a, b) or (
            a.is_floating_point() and bool(((a == b) | (a.isnan() & b.isnan())).all())
        )
        return [] if same else [f"{where}: {int((a != b).sum())} of {a.numel()} values differ"]
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}: key {k!r} in one only" for k in sorted(set(a) ^ set(b), key=str)]
        for k in sorted(set(a) & set(b), key=str):
            out += differences(a[k], b[k], f"{where}/{k}")
        return out
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} against {len(b)}"]
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=True))
            for d in differences(x, y, f"{where}[{i}]")
        ]
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return []
    return [] if a == b else [f"{where}: {a!r} against {b!r}"]


def start_script(args: list[str], cwd: Path, *, merge_stderr: bool = True) -> subprocess.Popen:
    """A script in a session of its own (its process group: trainer, workers), stdout as text."""
    return subprocess.Popen(
        [sys.executable, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT if merge_stderr else subprocess.PIPE,
        text=True,
        env=script_env(),
        cwd=cwd,
        start_new_session=True,
    )


def read_until(proc: subprocess.Popen, prefix: str, timeout: float = 600) -> list[str]:
    """The lines `proc` printed up to and including the first that starts with `prefix`."""
    seen: list[str] = []
    deadline = time.monotonic() + timeout
    for line in proc.stdout:
        seen.append(line)
        if line.startswith(prefix):
            return seen
        assert time.monotonic() < deadline, "".join(seen[-30:])
    raise AssertionError(f"the run ended before {prefix!r}:\n" + "".join(seen[-30:]))
