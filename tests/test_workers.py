"""How worker processes start (caps_rl/workers.py): from the fork server where the program chose
it, never forked from the trainer, with SIGINT blocked, and gone when the trainer dies.

Each case runs tests/worker_probe.py in a process of its own: the start method is process-wide."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

PROBE = Path(__file__).with_name("worker_probe.py")
GONE_S = 30.0  # [s] for an orphaned worker to be killed


def _report(method: str) -> dict:
    res = subprocess.run(
        [sys.executable, str(PROBE), "report", method],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return json.loads(res.stdout.strip().splitlines()[-1])


def test_after_use_forkserver_workers_are_forked_by_the_server_with_sigint_blocked():
    seen = _report("forkserver")
    assert seen["context"] == seen["start_method"] == "forkserver"
    assert seen["ppid"] != seen["pid"]  # the server's child, not the trainer's
    assert seen["sigint_blocked"]  # the server was started inside children_ignore_sigint


@pytest.mark.parametrize("method", ["spawn", "fork"])
def test_otherwise_workers_are_spawned_never_forked_from_the_trainer(method):
    seen = _report(method)
    assert seen["context"] == "spawn"
    assert seen["ppid"] == seen["pid"]
    assert seen["sigint_blocked"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.is_file() and stat.read_text().split(") ")[-1].startswith("Z"))


def test_a_fork_server_worker_dies_with_the_trainer_killed_by_sigkill():
    proc = subprocess.Popen(
        [sys.executable, str(PROBE), "sleep", "forkserver"], stdout=subprocess.PIPE, text=True
    )
    try:
        worker = json.loads(proc.stdout.readline())["worker"]
        assert _alive(worker)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
        deadline = time.monotonic() + GONE_S
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(worker), "the worker outlived the trainer"
    finally:
        if proc.poll() is None:
            proc.kill()
