"""Run by tests/test_workers.py in a process of its own: starts one worker the way the run does
and prints what the worker sees, or (``sleep``) a worker that outlives nothing.

    python tests/worker_probe.py report|sleep forkserver|spawn|fork
"""

from __future__ import annotations

import json
import multiprocessing
import os
import signal
import sys
import time

from caps_rl.workers import children_ignore_sigint, use_forkserver, worker_context, worker_init


def report(queue) -> None:
    """In the worker: its start method, parent and whether SIGINT is blocked."""
    blocked = signal.pthread_sigmask(signal.SIG_BLOCK, [])
    queue.put(
        {
            "start_method": multiprocessing.get_start_method(),
            "ppid": os.getppid(),
            "sigint_blocked": signal.SIGINT in blocked,
        }
    )


def sleep() -> None:
    """In the worker: what every run's worker does first, then nothing until killed."""
    worker_init()
    time.sleep(600)


def main() -> None:
    what, method = sys.argv[1], sys.argv[2]
    if method == "forkserver":
        use_forkserver(preload=[])  # the package's modules only: fast to start
    else:
        multiprocessing.set_start_method(method, force=True)
    ctx = worker_context()
    if what == "report":
        queue = ctx.Queue()
        with children_ignore_sigint():
            proc = ctx.Process(target=report, args=(queue,))
            proc.start()
        seen = queue.get(timeout=60)
        proc.join(timeout=60)
        print(json.dumps({"context": ctx.get_start_method(), "pid": os.getpid(), **seen}))
    else:
        with children_ignore_sigint():
            proc = ctx.Process(target=sleep)
            proc.start()
        print(json.dumps({"worker": proc.pid}), flush=True)
        time.sleep(600)


if __name__ == "__main__":
    main()
