"""Graceful stops: SIGTERM and Ctrl-C end a run at the next safe point, never inside a commit.

A stop signal raises `StopRequested` in the main thread at once, unless the run is inside a
critical section (the checkpoint write): there it is held and raised when the section ends, so the
checkpoint being written is either committed whole or not started. `StopRequested` derives from
`BaseException` (as `KeyboardInterrupt` does), so no `except Exception` on the way (collection
restarts, W&B guards) swallows it; the trainer's `finally` closes workers, Ray and the W&B run.

Worker processes started inside `children_ignore_sigint()` never see SIGINT: Ctrl-C in a terminal
reaches the whole process group, and the trainer, not each worker, decides how to stop.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing
import signal
import sys
import threading
from collections.abc import Iterator

from caps_rl.threads import one_math_thread

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
PR_SET_PDEATHSIG = 1  # linux/prctl.h


class StopRequested(BaseException):
    """A stop signal arrived; ``exit_code`` is the shell's convention, 128 + signal number."""

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(f"stopped by {signal.Signals(self.signum).name}")

    @property
    def exit_code(self) -> int:
        return 128 + self.signum


class StopGuard:
    """Installs the stop handlers for the duration of a ``with`` block (main thread only).

    ``critical()`` marks a section a stop must not interrupt; ``requested`` is the held signal.
    Outside the main thread (a trainer driven from a worker thread) it does nothing.
    """

    def __init__(self) -> None:
        self.requested: int | None = None
        self._depth = 0
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopGuard:
        if threading.current_thread() is threading.main_thread():
            for sig in STOP_SIGNALS:
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, _frame) -> None:
        if self.requested is None:
            self.requested = signum
        if self._depth == 0:
            raise StopRequested(self.requested)

    def hold(self) -> None:
        """From now on only record stop signals (the run is already stopping)."""
        self._depth += 1

    @contextlib.contextmanager
    def critical(self) -> Iterator[None]:
        """A section that a stop signal waits for (raised as soon as it ends)."""
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
        if self._depth == 0 and self.requested is not None:
            raise StopRequested(self.requested)


@contextlib.contextmanager
def children_ignore_sigint() -> Iterator[None]:
    """Processes started inside this block never see SIGINT: it is blocked in this thread's signal
    mask while they start, and a child inherits the mask (fork and exec alike). The parent still
    gets a Ctrl-C that arrives meanwhile: another thread takes it, or it is delivered on unblock."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def die_with_parent() -> None:
    """In a worker process: be killed when the process that started it dies (Linux's
    PR_SET_PDEATHSIG), so a trainer killed with SIGKILL leaves no orphaned workers or managers.
    Elsewhere a no-op: the workers then notice the broken pipe to their parent instead."""
    if not sys.platform.startswith("linux") or multiprocessing.parent_process() is None:
        return  # not a worker this process started (the trainer itself, with workers=0; Ray's)
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return


def worker_init() -> None:
    """What every worker process of a run does first: one math thread, die with the parent."""
    die_with_parent()
    one_math_thread()


__all__ = [
    "STOP_SIGNALS",
    "StopGuard",
    "StopRequested",
    "children_ignore_sigint",
    "die_with_parent",
    "worker_init",
]
