"""Stops and crashes lose nothing: Ctrl-C, SIGTERM in every phase, SIGKILL inside the checkpoint
write, a full disk. Each stopped run is then resumed by the same command and must end equal, field
by field, to the uninterrupted run (a TINY two-round run with two collection and two eval workers).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from runs import (
    SCRIPT,
    TINY,
    WarmScripts,
    differences,
    fingerprint,
    read_until,
    run_script,
    script_env,
)

from caps_rl.run.state import STATE_FILE, is_leftover

DRIVER = Path(__file__).with_name("stop_driver.py")
RUN = ["rounds=2", "collect.workers=2", "eval.limit=2", "eval.workers=2", "logger.mode=disabled"]
GROUP_EXIT_S = 30.0  # [s] for every process of the run (workers, managers) to be gone

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    run_dir = tmp_path_factory.mktemp("reference") / "run"
    res = run_script(run_dir, *RUN)
    assert res.returncode == 0, res.stderr[-3000:]
    return fingerprint(run_dir)


def _group_gone(pgid: int) -> bool:
    deadline = time.monotonic() + GROUP_EXIT_S
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.2)
    return False


def _leftovers(run_dir: Path) -> list[str]:
    """Temp names of interrupted writes anywhere in the run dir (W&B's folder aside)."""
    return [
        str(p)
        for p in run_dir.rglob("*")
        if is_leftover(p.name) and "wandb" not in p.relative_to(run_dir).parts
    ]


def _complete(run_dir: Path, r: int) -> bool:
    folder = run_dir / "checkpoints" / f"round_{r:04d}"
    if not (folder / "COMPLETE").is_file():
        return False
    torch.load(folder / STATE_FILE, weights_only=True)  # and it loads
    return True


def _stopped_run(
    warm: WarmScripts, argv: list[str], run_dir: Path, what: str, stop=None
) -> subprocess.CompletedProcess:
    """Start the script in a process group of its own, let ``stop(proc)`` stop it (or the driver
    stop itself) and return its (out, err); then no process of the group may be left."""
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    proc = warm.start(argv[0], *argv[1:], cwd=run_dir.parent, merge_stderr=False)
    try:
        out, err = proc.communicate(timeout=600) if stop is None else stop(proc)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert _group_gone(proc.pid), f"processes of {what} are still running"
    # (after a SIGKILL of the trainer too: its workers and manager die with their parent)
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


def _drive(warm: WarmScripts, run_dir: Path, phase: str, sig: str) -> subprocess.CompletedProcess:
    argv = [str(DRIVER), phase, sig, f"run_dir={run_dir}", *TINY, *RUN]
    return _stopped_run(warm, argv, run_dir, f"the run stopped in {phase}")


def _ctrl_c(warm: WarmScripts, run_dir: Path) -> subprocess.CompletedProcess:
    """Ctrl-C as a terminal sends it: SIGINT to the whole foreground group, the collection workers
    mid-episode."""

    def stop(proc) -> tuple[str, str]:
        seen = read_until(proc, "[round 1] collect")
        time.sleep(2.0)  # the workers are mid-episode
        os.killpg(proc.pid, signal.SIGINT)
        out = "".join(seen) + proc.stdout.read()
        err = proc.stderr.read()
        proc.wait(timeout=120)
        return out, err

    argv = [str(SCRIPT), f"run_dir={run_dir}", *TINY, *RUN]
    return _stopped_run(warm, argv, run_dir, "the Ctrl-C'd run", stop)


# The stops of one run dir, in this order, each leg the same command as the last: Ctrl-C in round
# 1's collection (a fresh run), then SIGTERM in each phase of round 1, then SIGKILL inside round 1's
# checkpoint write, then SIGTERM at the start of that write (which finishes first). Every leg after
# the first is the rerun of the stop before it: it resumes from round 0's checkpoint (the last leg
# from the one the killed write left half done) and is stopped again further on; one more rerun
# ends the run. A stop that lost or corrupted anything carries to that end, which must equal the
# uninterrupted run (one chained run dir costs about a third of a fresh run per stop). The legs are
# forked from one warm interpreter (`runs.WarmScripts`), the reference is a fresh one.
LEGS = (
    ("ctrl_c", "INT"),
    ("collect", "TERM"),
    ("stage1", "TERM"),
    ("stage2", "TERM"),
    ("eval", "TERM"),
    ("checkpoint_write", "KILL"),
    ("checkpoint", "TERM"),
)
TERM_PHASES = [phase for phase, sig in LEGS if sig == "TERM"]


@pytest.fixture(scope="module")
def stopped(tmp_path_factory) -> dict:
    """Every leg's exit, output and what it left on disk, plus the end of the final rerun."""
    run_dir = tmp_path_factory.mktemp("stopped") / "run"
    legs: dict = {}
    warm = WarmScripts()
    try:
        for phase, sig in LEGS:
            res = _ctrl_c(warm, run_dir) if phase == "ctrl_c" else _drive(warm, run_dir, phase, sig)
            legs[phase] = {
                "res": res,
                "complete": (_complete(run_dir, 0), _complete(run_dir, 1)),
                "leftovers": _leftovers(run_dir),
            }
        end = warm.run(
            SCRIPT,
            f"run_dir={run_dir}",
            *TINY,
            *RUN,
            cwd=run_dir.parent,
            logs=run_dir.parent / "end",
        )
    finally:
        warm.close()
    legs["end"] = {"res": end, "fingerprint": fingerprint(run_dir)}
    return legs


def _why(res: subprocess.CompletedProcess) -> str:
    return res.stdout[-2000:] + res.stderr[-3000:]


def test_ctrl_c_to_the_process_group_stops_cleanly(stopped):
    """Ctrl-C in a terminal reaches every process of the foreground group: the workers ignore it,
    the trainer stops (exit 130) and closes them, round 0's checkpoint is kept."""
    leg = stopped["ctrl_c"]
    res = leg["res"]
    assert res.returncode == 128 + signal.SIGINT, _why(res)
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    assert "stopped by SIGINT in round 1" in res.stdout, _why(res)
    assert leg["complete"] == (True, False)


@pytest.mark.parametrize("phase", TERM_PHASES)
def test_sigterm_stops_at_a_safe_point(stopped, phase):
    """SIGTERM in each phase of round 1: exit 143 after closing every worker, one line saying where
    the run stands, no traceback; round 0's checkpoint kept (round 1's too when the signal came
    inside its write: the write finishes first); no temp files. The leg was itself the rerun of
    the stop before it, so it resumed after round 0."""
    leg = stopped[phase]
    res = leg["res"]
    assert f"stop_driver: SIGTERM in {phase}" in res.stdout, _why(res)
    assert res.returncode == 128 + signal.SIGTERM, _why(res)
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    assert "resuming" in res.stdout and "after round 0" in res.stdout, _why(res)
    assert "stopped by SIGTERM in round 1" in res.stdout, _why(res)
    assert "rerun the same command to resume" in res.stdout
    assert leg["complete"] == (True, phase == "checkpoint")
    assert not leg["leftovers"], leg["leftovers"]


def test_sigkill_inside_the_checkpoint_write_resumes_from_the_previous_one(stopped):
    """kill -9 while round 1's checkpoint is half written (its data log and TorchRL dumps on disk,
    state.pt half written in the temp folder): round 0's checkpoint stays the latest; the rerun
    (the next leg) resumes from it and removes the leftovers."""
    leg = stopped["checkpoint_write"]
    assert leg["res"].returncode == -signal.SIGKILL, _why(leg["res"])
    assert leg["complete"] == (True, False)
    assert leg["leftovers"], "the kill should have left a half-written checkpoint"
    rerun = stopped["checkpoint"]
    assert "resuming" in rerun["res"].stdout and "after round 0" in rerun["res"].stdout
    assert not rerun["leftovers"], rerun["leftovers"]


def test_the_run_stopped_in_every_phase_ends_equal_to_the_uninterrupted_one(stopped, reference):
    """After all the stops, the same command once more: it resumes after round 1 and ends equal,
    field by field, to the uninterrupted run."""
    end = stopped["end"]
    assert end["res"].returncode == 0, _why(end["res"])
    assert "resuming" in end["res"].stdout and "after round 1" in end["res"].stdout
    diff = differences(reference, end["fingerprint"])
    assert not diff, diff[:20]


FULL_DISK = """
set -e
mount -t tmpfs -o size=512m tmpfs "$RUN_PARENT"
python "$SCRIPT" run_dir="$RUN_PARENT/run" $ARGS rounds=1 > "$OUT/round0.log" 2>&1
used_kib=$(du -sk "$RUN_PARENT" | cut -f1)
# room for round 0's files and the 8 MiB margin, not for round 1's samples as well
mount -o remount,size=$((used_kib + 8 * 1024 + 64))k "$RUN_PARENT"
set +e
python "$SCRIPT" run_dir="$RUN_PARENT/run" $ARGS rounds=2 > "$OUT/full.log" 2> "$OUT/full.err"
echo $? > "$OUT/full.rc"
set -e
ls -a "$RUN_PARENT/run/checkpoints" > "$OUT/after_full.txt"
ls -a "$RUN_PARENT/run/data" > "$OUT/after_full_data.txt"
mount -o remount,size=512m "$RUN_PARENT"
python "$SCRIPT" run_dir="$RUN_PARENT/run" $ARGS rounds=2 > "$OUT/resumed.log" 2>&1
cp -a "$RUN_PARENT/run" "$OUT/run"
"""


def test_a_full_disk_gives_one_line_keeps_the_checkpoint_and_resumes(reference, tmp_path):
    """The run dir on a real tmpfs (a private mount namespace: `unshare -rm`) sized so that round 1
    does not fit: exit 1 with one line naming the folder and the free space, round 0's checkpoint
    intact, no temp folders; once there is space again the same command resumes and ends equal to
    the uninterrupted run."""
    assert shutil.which("unshare"), "util-linux's unshare is needed for the tmpfs"
    out = tmp_path / "out"
    out.mkdir()
    parent = tmp_path / "mnt"
    parent.mkdir()
    env = dict(
        script_env(),
        RUN_PARENT=str(parent),
        SCRIPT=str(SCRIPT),
        OUT=str(out),
        # collection in the trainer's process: a full disk is the trainer's write, and closing the
        # workers on a failure is the stop legs' check (the reference's two workers give the same run)
        ARGS=" ".join([*TINY, *RUN, "collect.workers=0"]),
        PATH=f"{Path(sys.executable).parent}:{os.environ['PATH']}",
    )
    res = subprocess.run(
        ["unshare", "-rm", "sh", "-c", textwrap.dedent(FULL_DISK)],
        capture_output=True,
        text=True,
        env=env,
        timeout=900,
    )
    logs = {f.name: f.read_text() for f in out.glob("*.*") if f.is_file()}
    assert res.returncode == 0, res.stderr[-2000:] + json.dumps(logs)[-4000:]
    assert (out / "full.rc").read_text().strip() == "1", logs
    err = (out / "full.err").read_text().strip().splitlines()
    assert "Traceback" not in "\n".join(err), err[-30:]
    assert err[-1].startswith("continual_train.py: error: round 1 could not be written"), err[-5:]
    assert "No space left on device" in err[-1] and "round_0000 is intact" in err[-1], err[-1]
    listing = (out / "after_full.txt").read_text()
    assert "round_0000" in listing and "round_0001" not in listing and ".tmp" not in listing
    assert ".tmp" not in (out / "after_full_data.txt").read_text()
    assert "resuming" in (out / "resumed.log").read_text()
    diff = differences(reference, fingerprint(out / "run"))
    assert not diff, diff[:20]
