"""A resumed run equals an uninterrupted one, field by field.

Every run here is `scripts/continual_train.py` at the default run's model and the budget in SMALL
(3 rounds of 6 episodes, 2 collection workers, every phase, a 2-scenario quick eval each round, no
failure videos), with W&B disabled (the logger draws nothing the training reads) and no progress
bars. SMALL pins the budget the default run had when the test was written, so a larger default
does not make it slower.
A run is killed with SIGKILL (the whole process group: trainer, collector workers, eval workers)
at points of round 1, and the same command is run again after each kill. What must be equal to the
uninterrupted run: every stored sample in every slot (all keys, cluster ids included), every
round's planner and stage I weights, the optimiser states, the counters, the per-round history
(wall-clock fields aside) and every eval row.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runs import SCRIPT, WarmScripts, differences, fingerprint, read_until, shared_scripts

QUIET = ["progress=false", "logger.mode=disabled"]
SMALL = [
    "rounds=3",
    "collect.workers=2",
    "collect.episodes_per_round=6",
    "collect.max_episode_s=10",
    "stage1.steps=30",
    "stage1.batch_size=32",
    "stage2.steps=40",
    "stage2.batch_size=32",
    "stage2.ema_decay=0.9",  # the average is part of the state a resume must restore
    "eval.suite=quick",
    "eval.every=1",
    "eval.limit=2",  # one scenario per eval worker (lock-step batches: tests/eval/test_closed_loop.py)
    "eval.final=false",
    "eval.workers=2",
    "eval.batch=1",
    # no failure videos: a video re-drives its episode with rendering (a third of a round here),
    # and the fingerprint holds only the videos' paths; what a video holds is checked in
    # test_continual_train.py's tiny run
    "eval.videos=0",
]
KILL_TIMEOUT_S = 900  # [s] a SMALL run takes 1 to 4 min on the shared 2-core machine

pytestmark = pytest.mark.slow


def _command(run_dir: Path, *extra: str) -> list[str]:
    return [sys.executable, str(SCRIPT), f"run_dir={run_dir}", *QUIET, *SMALL, *extra]


def run_to_end(warm: WarmScripts, run_dir: Path, *extra: str) -> subprocess.CompletedProcess:
    res = warm.run(*_command(run_dir, *extra)[1:], cwd=run_dir.parent, timeout=KILL_TIMEOUT_S)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-3000:]
    return res


def run_and_kill(warm: WarmScripts, run_dir: Path, at: str) -> list[str]:
    """Start the SMALL run and SIGKILL its process group at `at` in round 1:
    "collect" (a few seconds into its collection), "stage2" (its start) or "after_checkpoint"
    (as soon as round 1's checkpoint is committed)."""
    trigger = {
        "collect": "[round 1] collect",
        "stage2": "[round 1] stage2",
        "after_checkpoint": "[round 1] checkpoint",
    }[at]
    proc = warm.start(
        *_command(run_dir)[1:],
        cwd=run_dir.parent,
        timeout=KILL_TIMEOUT_S,
    )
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


def test_a_run_killed_in_collection_in_stage2_and_after_a_checkpoint_equals_the_uninterrupted_one(
    tmp_path,
):
    """One run dir with two collection and two eval workers, killed three times (SIGKILL of the
    whole process group) and resumed by the same command each time: a few seconds into round 1's
    collection, at the start of the redone round 1's stage II, and just after round 1's checkpoint
    is committed; the last resume runs to the end. Every kill point is a resume from another state
    (round 0's checkpoint with a live buffer half filled by round 1 / with all of round 1's samples
    / round 1's checkpoint), and the end must equal, in every field, the uninterrupted run made
    with one collection worker and one eval worker. So one comparison shows both
    that a resume is exact and that what a run produces does not depend on timing or on how many
    workers it has: a failure of either shows as a difference (to tell which, run the uninterrupted
    SMALL command with two workers and compare it to both). (Chained in one run dir, and the
    worker check folded into it: separate runs would cost three more SMALL runs for the same
    evidence.)"""
    # the reference and the killed legs are forked from two warm interpreters (two string-hash
    # seeds, as two fresh interpreters would have); the second imports while the reference runs
    warm = WarmScripts()
    reference_dir = tmp_path / "reference" / "run"
    reference_dir.parent.mkdir()
    run_to_end(shared_scripts(), reference_dir, "collect.workers=1", "eval.workers=1")
    run_dir = tmp_path / "killed" / "run"
    run_dir.parent.mkdir()
    try:
        for at in ("collect", "stage2", "after_checkpoint"):
            seen = "".join(run_and_kill(warm, run_dir, at))
            if at != "collect":
                assert "resuming" in seen and "after round 0" in seen, seen[-2000:]
        res = run_to_end(warm, run_dir)
    finally:
        warm.close()
    assert "resuming" in res.stdout and "after round 1" in res.stdout
    diff = differences(fingerprint(reference_dir), fingerprint(run_dir))
    assert not diff, diff[:20]
