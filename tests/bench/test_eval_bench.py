"""bench_eval: today's path against lock-step batches, its outcome check and its time split."""

from __future__ import annotations

import pytest

from caps_rl.bench import eval as bench_eval
from caps_rl.sim.neighbours import NeighbourSearch, highway_env_search
from caps_rl.sim.scenarios import Scenario, ScenarioSpec


def test_a_tiny_run_compares_today_with_batches_and_splits_the_time():
    cfg = bench_eval.parse_args(
        ["families=cruise,cut_in", "per_family=1", "batches=1,2", "repeats=1"]
    )
    res = bench_eval.run(cfg)
    assert res["scenarios"] == 2 and res["families"] == ["cruise", "cut_in"]
    assert set(res["cases"]) == {"today", "batch_1", "batch_2"}
    for name, case in res["cases"].items():
        assert case["changes"] == [], name  # lock-step and the frozen search keep every outcome
        assert case["repeats_deterministic"]
        sp = case["split_cpu_s"]
        assert sp["simulation"] > 0 and sp["planner"] > 0 and sp["scene"] > 0
        parts = sum(sp[k] for k in (*bench_eval.COMPONENTS, "rest"))
        assert parts == pytest.approx(sp["total"])
    assert res["cases"]["today"]["neighbour_search"] == "highway-env"
    assert res["speedup_over_today"]["today"]["process"] == pytest.approx(1.0)
    text = bench_eval.format_lines(res)
    assert "best speed-up over today" in text and "goal >= 3.0x" in text
    assert "outcomes equal to today's" in text


def test_today_takes_highway_envs_neighbour_search(monkeypatch):
    answered = []
    search = NeighbourSearch.__call__

    def spy(self, vehicle, lane_index=None):
        answered.append(self._objects is not None)  # frozen projections in use?
        return search(self, vehicle, lane_index)

    monkeypatch.setattr(NeighbourSearch, "__call__", spy)
    s = Scenario(ScenarioSpec("dense", 5))
    with highway_env_search():
        s.step(0.0, 0.0)
    assert answered and not any(answered)
    answered.clear()
    s.step(0.0, 0.0)
    assert answered and all(answered)


def test_outcome_changes_name_the_scenario_and_the_keys():
    base = [{"family": "cruise", "seed": 1, "success": True, "steps": 90, "ds": 1.0}]
    same = [dict(base[0], ds=1.0 + 1e-7)]
    assert bench_eval.outcome_changes(base, same) == []
    assert bench_eval.max_ds_difference(base, same) == pytest.approx(1e-7)
    other = [dict(base[0], success=False, steps=120, ds=0.4)]
    (change,) = bench_eval.outcome_changes(base, other)
    assert change["family"] == "cruise" and change["success"] == [True, False]
    assert change["steps"] == [90, 120] and change["ds"] == [1.0, 0.4]


def test_arguments_are_checked():
    with pytest.raises(SystemExit, match="batches="):
        bench_eval.parse_args(["batches=0"])
    with pytest.raises(SystemExit, match="families="):
        bench_eval.parse_args(["families=moon"])
    with pytest.raises(SystemExit, match="checkpoint="):
        bench_eval.parse_args(["checkpoint=/no/such/planner.pt"])
    with pytest.raises(SystemExit, match="per_family must be >= 1"):
        bench_eval.parse_args(["per_family=0"])
