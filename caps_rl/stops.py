"""Graceful stops: SIGTERM and Ctrl-C end a run at the next safe point, never inside a commit.

A stop signal raises `StopRequested` in the main thread at once, unless the run is inside a
critical section (the checkpoint write): there it is held and raised when the section ends, so the
checkpoint being written is either committed whole or not started. `StopRequested` derives from
`BaseException` (as `KeyboardInterrupt` does), so no `except Exception` on the way (collection
restarts, W&B guards) swallows it; the trainer's `finally` closes workers, Ray and the W&B run.

The workers never see SIGINT (`caps_rl.workers.children_ignore_sigint`): the trainer, not each
worker, decides how a Ctrl-C stops.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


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


__all__ = [
    "STOP_SIGNALS",
    "StopGuard",
    "StopRequested",
]
