"""Timing on two clocks: process CPU time (robust on a shared machine) and wall time.

Every benchmark that compares cases times them here: interleaved, rotating the order each repeat,
so that a neighbour's load or a clock-frequency change hits all cases alike; figures are medians.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

US_PER_S = 1e6
MS_PER_S = 1e3
SCALE = {"s": 1.0, "ms": MS_PER_S, "us": US_PER_S}  # unit -> factor from seconds
CLOCKS = ("process", "wall")  # process: CPU time of this process (robust on a shared machine)


class Stopwatch:
    """Wall and CPU seconds of a span: ``with Stopwatch() as sw: ...; sw.wall, sw.cpu``.

    cpu_clock: ``time.process_time`` (this process, all its threads) or ``time.thread_time``
    (this thread only: what a per-call figure of a single-threaded step wants).
    """

    def __init__(self, cpu_clock: Callable[[], float] = time.process_time) -> None:
        self._cpu_clock = cpu_clock
        self.wall = self.cpu = 0.0

    def __enter__(self) -> Stopwatch:
        self._w0, self._c0 = time.perf_counter(), self._cpu_clock()
        return self

    def __exit__(self, *exc: object) -> None:
        self.wall = time.perf_counter() - self._w0
        self.cpu = self._cpu_clock() - self._c0


def time_block(fn: Callable[[], Any], inner: int) -> tuple[float, float]:
    """(wall, process CPU) seconds per call of fn, over one block of `inner` calls."""
    with Stopwatch() as sw:
        for _ in range(inner):
            fn()
    return sw.wall / inner, sw.cpu / inner


def rotation(names: list, rep: int) -> list:
    """The order of repeat ``rep``: ``names`` shifted by ``rep`` places."""
    shift = rep % len(names)
    return names[shift:] + names[:shift]


def interleaved(
    cases: dict[str, Callable[[], Any]], repeats: int, inner: int = 1, warmup: int = 1
) -> dict[str, list[tuple[float, float]]]:
    """Times each case `repeats` times, interleaved, rotating the order each repeat.

    Returns per case the (wall, CPU) seconds per call of every repeat. `warmup` untimed calls of
    every case come first (first-call costs: allocations, caches, lazy imports).
    """
    names = list(cases)
    for name in names:
        for _ in range(warmup):
            cases[name]()
    out: dict[str, list[tuple[float, float]]] = {name: [] for name in names}
    for rep in range(repeats):
        for name in rotation(names, rep):
            out[name].append(time_block(cases[name], inner))
    return out


def summary(times: list[tuple[float, float]], unit: str, clock: str) -> dict[str, Any]:
    """Median/mean/min/max on the configured clock; every repeat on both clocks, in `unit`."""
    scale = SCALE[unit]
    wall = [t[0] * scale for t in times]
    cpu = [t[1] * scale for t in times]
    values = cpu if clock == "process" else wall
    return {
        "median": float(np.median(values)),
        "mean": float(np.mean(values)),
        "min": float(np.min(values)),
        "max": float(np.max(values)),
        "median_wall": float(np.median(wall)),
        "median_process": float(np.median(cpu)),
        "repeats_wall": wall,
        "repeats_process": cpu,
        "unit": unit,
        "clock": clock,
    }


def ratio(a: float | None, b: float | None) -> float | None:
    """a / b, or None when either is missing or b is not positive."""
    return None if a is None or b is None or b <= 0 else a / b
