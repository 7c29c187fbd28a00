"""How the run's worker processes start and die: collection workers, their queue manager, the
evaluation pool.

A worker must not inherit the trainer's simulator or thread state, so none is forked from the
trainer. TorchRL's default start method is 'spawn': every worker is a fresh interpreter that
imports torch, TorchRL and caps_rl again (about 6 s of one core each, every evaluation round's pool
included). The scripts call `use_forkserver()` first: the workers are then forked from a server
process that has imported those modules once and has done nothing else, so they start in a blink
and inherit nothing of the trainer (measured: a two-round run with two collection and two eval
workers used 2.8x less CPU, and its checkpoints, buffer and eval rows were equal to the spawn run's).
A program that does not call it keeps its own start method; the workers are the same either way.

Worker processes started inside `children_ignore_sigint()` never see SIGINT: Ctrl-C in a terminal
reaches the whole process group, and the trainer, not each worker, decides how to stop.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import multiprocessing.forkserver
import os
import select
import signal
import sys
import threading
from collections.abc import Iterator, Sequence

from caps_rl.threads import one_math_thread

PR_SET_PDEATHSIG = 1  # linux/prctl.h
# what the fork server imports once for all workers: the script (as the 'spawn' start method
# would in each worker) and what the collection and evaluation workers run
PRELOAD = (
    "__main__",
    "torch",
    "tensordict",
    "torchrl",
    "caps_rl.data.collect",
    "caps_rl.eval.closed_loop",
)


def use_forkserver(preload: Sequence[str] = PRELOAD) -> None:
    """Start this program's worker processes from a fork server that has imported ``preload``
    (nothing starts until the first worker does). Sets the process-wide start method, which
    TorchRL's collectors read too; a no-op where the platform has no fork server (Windows)."""
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return
    multiprocessing.set_start_method("forkserver", force=True)  # torchrl's import set 'spawn'
    multiprocessing.set_forkserver_preload(list(preload))


def worker_context() -> multiprocessing.context.BaseContext:
    """The start method of the workers this package starts itself (the queue manager, the
    evaluation pool): the fork server where the program chose it, 'spawn' otherwise (never
    'fork', which would copy the trainer's simulator and thread state)."""
    method = multiprocessing.get_start_method(allow_none=True)
    return multiprocessing.get_context("forkserver" if method == "forkserver" else "spawn")


@contextlib.contextmanager
def children_ignore_sigint() -> Iterator[None]:
    """Processes started inside this block never see SIGINT: it is blocked in this thread's signal
    mask while they start, and a child inherits the mask (fork and exec alike). A fork server's
    children inherit the server's mask, not this one, so the server is started here too (once).
    The parent still gets a Ctrl-C that arrives meanwhile: another thread takes it, or it is
    delivered on unblock."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        if multiprocessing.get_start_method(allow_none=True) == "forkserver":
            multiprocessing.forkserver.ensure_running()
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def die_with_parent() -> None:
    """In a worker process: be killed when the process that started it dies, so a trainer killed
    with SIGKILL leaves no orphaned workers or managers. Linux's PR_SET_PDEATHSIG covers a worker
    whose parent is the trainer; a fork server's worker (whose parent is the server, which lives as
    long as any of its children do) also watches the trainer itself, through a pidfd.
    Elsewhere a no-op: the workers then notice the broken pipe to their parent instead."""
    starter = multiprocessing.parent_process()
    if not sys.platform.startswith("linux") or starter is None:
        return  # not a worker this process started (the trainer itself, with workers=0; Ray's)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != starter.pid:
        _die_with(starter.pid)


def _die_with(pid: int) -> None:
    """SIGKILL this process as soon as process ``pid`` has exited (a daemon thread waits on it)."""
    try:
        fd = os.pidfd_open(pid)
    except ProcessLookupError:  # it died before we looked
        os.kill(os.getpid(), signal.SIGKILL)
    except (OSError, AttributeError):  # no pidfds (Linux < 5.3): the pipes tell instead
        return

    def wait() -> None:
        select.select([fd], [], [])  # readable once the process has exited
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=wait, name="die-with-starter", daemon=True).start()


def worker_init() -> None:
    """What every worker process of a run does first: one math thread, die with the parent."""
    die_with_parent()
    one_math_thread()


__all__ = [
    "PRELOAD",
    "children_ignore_sigint",
    "die_with_parent",
    "use_forkserver",
    "worker_context",
    "worker_init",
]
