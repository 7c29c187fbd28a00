"""Shared by the end-to-end tests (tests/e2e, and the grid tests of tests/experiments): how a
script is run, and what two runs are compared on."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import torch

from caps_rl.checkpoint import load_tensordict
from caps_rl.run.state import STATE_FILE

ROOT = Path(__file__).resolve().parents[1]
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
    "eval.final=false",  # the default's final pass over all of val is minutes
    # a failure video re-drives the episode with rendering, a probe PNG on top: twice the cost of a
    # TINY round's evaluation; what a video holds and that it resumes are checked where it is on
    # (test_continual_train.py's tiny run, test_exact_resume.py's SMALL runs at the default)
    "eval.videos=0",
]
# the offline pipeline's tiny budget (train_offline) and collection (collect)
OFFLINE_TINY = [
    "model.encoder.d_model=32",
    "model.encoder.n_heads=2",
    "model.encoder.n_layers=1",
    "model.encoder.subgraph_layers=2",
    "model.encoder.dim_feedforward=64",
    "model.decoder.hidden=32",
    "model.decoder.target_hidden=32",
    "model.decoder.n_top_targets=4",
    "model.vq.recon_hidden=32",
    "sampler.num_clusters=4",
    "stage1.steps=3",
    "stage1.batch_size=8",
    "stage2.batch_size=8",
    "threads=1",
    "progress=false",
]
COLLECT = [
    "suite=train_mix",
    "episodes=2",
    "seed=3",
    "workers=0",
    "max_episode_s=3.0",
    "progress=false",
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
}


def script_env(**extra: str) -> dict:
    """The environment of a script run: unbuffered, W&B quiet and offline by default; ``extra`` adds
    variables."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", WANDB_SILENT="true")
    env.pop("WANDB_MODE", None)  # the default must be offline without it
    # a wandb service started by this pytest process (tests/test_logging.py) would be shared with the
    # children through WANDB_SERVICE; a SIGKILLed child then leaves its run "in use" in that service
    env.pop("WANDB_SERVICE", None)
    env.update(extra)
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


def run_tool(
    script: str, *args: str, cwd: Path = ROOT, timeout: float = 600, **env: str
) -> subprocess.CompletedProcess:
    """``python scripts/<script> args...`` to its end, output captured; ``env`` adds variables."""
    return subprocess.run(
        [sys.executable, str(ROOT / "scripts" / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=script_env(**env),
        cwd=cwd,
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
    buffer = load_tensordict(run_dir / "buffer", what="live buffer")[:n]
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
        # video and probe paths relative to the run dir (a run dir may have been moved since)
        for key in ("videos", "probes"):
            result[key] = ["eval/" + v.rsplit("/eval/", 1)[-1] for v in result.get(key, [])]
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


# --- many short script runs: forked from one warm interpreter --------------------------------------

_WARM = r"""
import atexit, json, os, runpy, signal, sys, traceback
import hydra, omegaconf, tensordict, torch, torchrl  # what every script start pays for (about 6 s)
import caps_rl.eval.report, caps_rl.sim.scenarios, caps_rl.train.offline, caps_rl.train.trainer
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    req = json.loads(line)
    pid = os.fork()
    if pid == 0:  # the child: `python SCRIPT ARGS` from here on
        signal.alarm(req["timeout"])  # a run that hangs is killed (SIGALRM)
        for fd, name in ((1, "stdout"), (2, "stderr")):
            os.dup2(os.open(req[name], os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
        os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
        os.chdir(req["cwd"])
        os.environ.clear()
        os.environ.update(req["env"])
        sys.argv = [req["script"], *req["args"]]
        sys.path[0] = os.path.dirname(req["script"])
        code = 0
        try:
            runpy.run_path(req["script"], run_name="__main__")
        except SystemExit as exc:  # as the interpreter does at exit
            if exc.code is None or isinstance(exc.code, int):
                code = exc.code or 0
            else:
                print(exc.code, file=sys.stderr)
                code = 1
        except BaseException:
            traceback.print_exc()
            code = 1
        try:
            atexit._run_exitfuncs()  # what the interpreter runs at exit (multiprocessing's cleanup)
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    print(json.dumps({"returncode": os.waitstatus_to_exitcode(status)}), flush=True)
"""


class WarmScripts:
    """Runs scripts like `run_script`, each in a process of its own forked from one interpreter that
    has already imported torch, tensordict, TorchRL, Hydra and caps_rl: the script file runs as
    ``__main__`` with its own argv, cwd, environment, stdout/stderr and exit status, without paying
    the imports again. For many short runs (the bad-file table); runs are one at a time."""

    def __init__(self) -> None:
        import json
        import threading

        self._json = json
        self._lock = threading.Lock()
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _WARM],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            env=script_env(),
            cwd=ROOT,
        )
        ready = self._proc.stdout.readline()
        if '"ready"' not in ready:
            self.close()
            raise RuntimeError(f"the warm interpreter did not start: {ready!r}")

    def run(
        self, script: str | Path, *args: str, cwd: Path, logs: Path, timeout: int = 600, **env: str
    ) -> subprocess.CompletedProcess:
        """`python scripts/<script> args` in ``cwd``; its output files go to ``logs`` (a folder)."""
        logs.mkdir(parents=True, exist_ok=True)
        req = {
            "script": str(ROOT / "scripts" / script),
            "args": list(args),
            "cwd": str(cwd),
            "env": script_env(**env),
            "stdout": str(logs / "stdout"),
            "stderr": str(logs / "stderr"),
            "timeout": int(timeout),
        }
        with self._lock:
            self._proc.stdin.write(self._json.dumps(req) + "\n")
            self._proc.stdin.flush()
            reply = self._json.loads(self._proc.stdout.readline())
        return subprocess.CompletedProcess(
            [sys.executable, req["script"], *args],
            reply["returncode"],
            (logs / "stdout").read_text(),
            (logs / "stderr").read_text(),
        )

    def close(self) -> None:
        if self._proc.poll() is None:
            self._proc.stdin.close()
            self._proc.wait(timeout=60)
