"""One math thread per worker process: the worker processes are the parallelism.

Otherwise torch (OpenMP) and numpy's OpenBLAS each start a thread per core in every worker, and
the workers' threads compete for the cores. Used by the collection and evaluation workers.
"""

from __future__ import annotations

import os
import sys

from threadpoolctl import threadpool_limits


def one_math_thread() -> None:
    """Limit this process's math thread pools to one thread, without importing torch."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # pools loaded later (a checkpoint's torch)
    os.environ.setdefault("MKL_NUM_THREADS", "1")
    threadpool_limits(1)  # pools loaded so far (numpy's OpenBLAS), for the life of the process
    if "torch" in sys.modules:  # torch keeps its own intra-op setting
        sys.modules["torch"].set_num_threads(1)


__all__ = ["one_math_thread"]
