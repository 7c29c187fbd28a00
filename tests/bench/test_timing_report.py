"""caps_rl.bench.timing and caps_rl.bench.report: what every benchmark times and writes with."""

from __future__ import annotations

import json
import time

import pytest

from caps_rl.bench.report import markdown_table, write_json
from caps_rl.bench.timing import Stopwatch, interleaved, ratio, summary


def test_interleaved_rotates_the_order_and_times_every_repeat():
    calls = []
    cases = {name: (lambda name=name: calls.append(name)) for name in "abc"}
    times = interleaved(cases, repeats=3, inner=2, warmup=1)
    assert calls[:3] == ["a", "b", "c"]  # warm-up, once each
    timed = calls[3:]
    firsts = [timed[i * 6] for i in range(3)]  # each repeat: 3 cases x 2 inner calls
    assert firsts == ["a", "b", "c"]  # the leading case rotates
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3, "c": 3}
    assert all(w >= 0 and c >= 0 for v in times.values() for w, c in v)


def test_stopwatch_cpu_clock_ignores_sleep():
    with Stopwatch() as sw:
        time.sleep(0.05)
    assert sw.wall >= 0.05
    assert sw.cpu < sw.wall


def test_summary_scales_and_picks_the_clock():
    times = [(1.0, 0.5), (3.0, 1.5), (2.0, 1.0)]  # (wall, cpu) seconds
    s = summary(times, "ms", "process")
    assert s["median"] == pytest.approx(1000.0) and s["median_wall"] == pytest.approx(2000.0)
    assert summary(times, "s", "wall")["median"] == pytest.approx(2.0)
    assert ratio(2.0, 4.0) == 0.5 and ratio(1.0, 0.0) is None and ratio(None, 1.0) is None


def test_markdown_table_and_json(tmp_path):
    table = markdown_table(["name", "x"], [["a", 1.5]])
    assert table.splitlines() == ["| name | x |", "| --- | ---: |", "| a | 1.5 |"]
    path = write_json(tmp_path / "sub" / "r.json", {"a": [1, 2]})
    assert json.loads(path.read_text()) == {"a": [1, 2]}
    assert not list(tmp_path.glob("sub/*.tmp"))
