"""The scripts run as a user runs them (subprocesses), on tiny budgets: shared by the e2e tests.

`TINY` is the continual trainer's tiny run, `OFFLINE_TINY` / `COLLECT` the offline pipeline's.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPTS = ROOT / "scripts"
CONTINUAL = SCRIPTS / "continual_train.py"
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


def script_env(**extra: str) -> dict:
    """The environment of a script run: W&B's own default mode (offline), quiet, unbuffered."""
    env = dict(os.environ, PYTHONUNBUFFERED="1", WANDB_SILENT="true", OMP_NUM_THREADS="1")
    env.pop("WANDB_MODE", None)  # the default must be offline without it
    # a wandb service started by this pytest process (tests/test_logging.py) would be shared with the
    # children through WANDB_SERVICE; a SIGKILLed child then leaves its run "in use" in that service
    env.pop("WANDB_SERVICE", None)
    env.update(extra)
    return env


def run_script(
    script: str | Path, *args: str, cwd: Path = ROOT, timeout: float = 600, **env: str
) -> subprocess.CompletedProcess:
    """``python scripts/<script> args...``, output captured; ``env`` adds environment variables."""
    return subprocess.run(
        [sys.executable, str(SCRIPTS / script), *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=script_env(**env),
        cwd=cwd,
    )


def run_continual(run_dir: Path, *args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    """The tiny continual run in ``run_dir`` (TINY plus ``args``)."""
    return run_script(
        CONTINUAL, f"run_dir={run_dir}", *TINY, *args, cwd=run_dir.parent, timeout=timeout
    )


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
            "script": str(SCRIPTS / script),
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
