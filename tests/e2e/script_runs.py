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
