"""A resumed run equals an uninterrupted one, field by field (issue 11: "resume that is exact").

Every run here is the default `scripts/continual_train.py` run (3 rounds, 2 collection workers,
quick eval), with W&B disabled (the logger draws nothing the training reads) and no progress bars.
A run is killed with SIGKILL (the whole process group: trainer, collector workers, eval workers)
at a point of round 1, and the same command is run again. What must be equal to the uninterrupted
run: every stored sample in every slot (all keys, cluster ids included), every round's planner and
stage I weights, the optimiser states, the counters, the per-round history (wall-clock fields
aside) and every eval row.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runs import SCRIPT, differences, fingerprint, read_until, script_env, start_script

QUIET = ["progress=false", "logger.mode=disabled"]
KILL_TIMEOUT_S = 900  # [s] the default run takes 1.5 to 5 min on the shared 2-core machine

pytestmark = pytest.mark.slow


def _command(run_dir: Path, *extra: str) -> list[str]:
    return [sys.executable, str(SCRIPT), f"run_dir={run_dir}", *QUIET, *extra]


def run_to_end(run_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    res = subprocess.run(
        _command(run_dir, *extra),
        capture_output=True,
        text=True,
        timeout=KILL_TIMEOUT_S,
        env=script_env(),
        cwd=run_dir.parent,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    return res


def run_and_kill(run_dir: Path, at: str) -> list[str]:
    """Start the default run and SIGKILL its process group at `at` in round 1:
    "collect" (a few seconds into its collection), "stage2" (its start) or "after_checkpoint"
    (as soon as round 1's checkpoint is committed)."""
    trigger = {
        "collect": "[round 1] collect",
        "stage2": "[round 1] stage2",
        "after_checkpoint": "[round 1] checkpoint",
    }[at]
    proc = start_script(_command(run_dir)[1:], run_dir.parent)
    try:
        deadline = time.monotonic() + KILL_TIMEOUT_S
        seen = read_until(proc, trigger, KILL_TIMEOUT_S)
        if at == "collect":
            time.sleep(3.0)  # some of round 1's episodes are in the live buffer by now
        elif at == "after_checkpoint":
            marker = run_dir / "checkpoints" / "round_0001" / "COMPLETE"
            while not marker.is_file():
                assert time.monotonic() < deadline and proc.poll() is None, "".join(seen[-30:])
                time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL, "".join(seen[-30:])
    return seen


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """The uninterrupted default run."""
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    run_to_end(run_dir)
    return fingerprint(run_dir)


def test_two_uninterrupted_runs_are_identical_with_one_or_two_workers(reference, tmp_path):
    """A second default run, this time with one collection worker and one eval worker, equals the
    first (two workers each) in every field: what a run produces does not depend on timing."""
    run_dir = tmp_path / "run"
    run_to_end(run_dir, "collect.workers=1", "eval.workers=1")
    diff = differences(reference, fingerprint(run_dir))
    assert not diff, diff[:20]


@pytest.mark.parametrize("at", ["collect", "stage2", "after_checkpoint"])
def test_killed_and_resumed_run_equals_the_uninterrupted_one(reference, tmp_path, at):
    run_dir = tmp_path / "run"
    run_and_kill(run_dir, at)
    res = run_to_end(run_dir)
    assert "resuming" in res.stdout
    diff = differences(reference, fingerprint(run_dir))
    assert not diff, diff[:20]
