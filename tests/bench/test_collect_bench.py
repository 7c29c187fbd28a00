"""bench_collect's baselines and report (the full benchmark is a measurement, run by hand)."""

from __future__ import annotations

import pytest
import torch

from caps_rl.bench.collect import (
    format_lines,
    paired_ratio,
    parse_args,
    raw_rate,
    setting_name,
    settings,
    timed_runs,
)
from caps_rl.sim.scenarios import ScenarioSpec


def test_raw_plus_label_labels_every_replanned_state(monkeypatch):
    """The labelled baseline asks the expert once per replanned state (its plan is computed, the
    fixed plan drives, as in raw stepping); raw stepping asks the expert nothing."""
    from caps_rl.sim.expert import Expert

    calls = []
    plan = Expert.plan

    def counted(self, sc):
        calls.append(round(float(sc.ego.position[0]), 6))
        return plan(self, sc)

    monkeypatch.setattr(Expert, "plan", counted)
    specs = [ScenarioSpec("cruise", 3), ScenarioSpec("cut_in", 4)]
    assert raw_rate(specs, [6, 4])[0] == 10 and calls == []
    assert raw_rate(specs, [6, 4], label=True)[0] == 10 and len(calls) == 10


@pytest.mark.parametrize("driver", ["expert", "learner"])
def test_same_states_baseline_labels_the_states_the_collection_labels(monkeypatch, driver):
    """With the expert or the learner driving, the baseline steps through exactly the states the
    collection labelled (bit for bit): the collection labels each episode's L + 1 states (reset
    and after each step), the baseline the first L, before each replan."""
    from caps_rl.data.collect import CollectorConfig, EpisodeCollector
    from caps_rl.data.synthetic import tiny_planner_config
    from caps_rl.models.planner import Planner
    from caps_rl.sim.expert import Expert

    states = []
    plan = Expert.plan

    def recorded(self, sc):
        ego = sc.ego
        states.append((float(ego.position[0]), float(ego.position[1]), float(ego.speed)))
        return plan(self, sc)

    monkeypatch.setattr(Expert, "plan", recorded)
    torch.manual_seed(0)
    planner = Planner(tiny_planner_config()).eval()
    specs = [ScenarioSpec("cut_in", 4), ScenarioSpec("stalled_vehicle", 2)]
    cfg = CollectorConfig(workers=0, progress=False, max_episode_s=3.0)
    with EpisodeCollector(cfg, planner_cfg=planner.cfg) as col:
        beta = 1.0 if driver == "expert" else 0.0
        results = list(col.collect(specs, episode_ids=[0, 1], beta=beta, planner=planner))
    lengths = [r.steps for r in sorted(results, key=lambda r: r.episode)]
    collected, states[:] = list(states), []
    assert raw_rate(specs, lengths, label=True, driver=driver, planner=planner)[0] == sum(lengths)
    first = collected[: lengths[0] + 1]
    second = collected[lengths[0] + 1 :]
    assert states == first[:-1] + second[:-1], driver
    assert len(set(states)) > 10  # the ego moved: a real episode, not one state repeated


def test_baseline_drivers_are_checked():
    specs = [ScenarioSpec("cruise", 3)]
    with pytest.raises(ValueError, match="driver='bus'"):
        raw_rate(specs, [1], driver="bus")
    with pytest.raises(ValueError, match="needs label=True"):
        raw_rate(specs, [1], driver="expert")
    with pytest.raises(ValueError, match="needs a planner"):
        raw_rate(specs, [1], label=True, driver="learner")


def test_units_run_interleaved_with_the_order_rotating():
    """Every unit runs once per repeat, the order shifted by one each repeat, and a unit's cases
    collect one (samples, seconds) per repeat."""
    calls = []

    def unit(name):
        def run():
            calls.append(name)
            return {f"{name}_x": (10, 1.0 + len(calls)), f"{name}_y": (5, 1.0)}

        return run

    runs = timed_runs({n: unit(n) for n in ("a", "b", "c")}, repeats=3)
    assert calls == ["a", "b", "c", "b", "c", "a", "c", "a", "b"]
    assert runs["a_x"] == [(10, 2.0), (10, 7.0), (10, 9.0)] and len(runs["c_y"]) == 3


def test_ratios_pair_cases_within_a_repeat():
    rates = {"a": [2.0, 4.0, 9.0], "b": [1.0, 4.0, 3.0]}
    assert paired_ratio(rates, "a", "b") == {"median": 2.0, "min": 1.0, "max": 3.0}


def test_settings_and_their_names():
    assert settings(1, False) == [("process", 1, 1), ("process", 2, 1)]
    got = [setting_name(*s) for s in settings(4, True)]
    assert got == ["1w", "2w", "1w_e4", "2w_e4", "1w_ray", "2w_ray"]


def test_report_marks_each_goal_met_or_missed():
    res = {
        "episodes": 2,
        "model": "run",
        "planner_params": 10,
        "repeats": 2,
        "runs": {"raw_plus_label": [[100, 1.0], [100, 2.0]], "collect_expert_1w": [[90, 1.0]]},
        "samples_per_s": {"raw_plus_label": 75.0, "collect_expert_1w": 90.0},
        "samples_per_s_repeats": {"raw_plus_label": [100.0, 50.0], "collect_expert_1w": [90.0]},
        "ratios": {"expert_1w_over_raw_label": 0.9, "learner_1w_over_raw_label": 0.5, "x": 1.0},
        "ratio_spread": {"expert_1w_over_raw_label": {"median": 0.9, "min": 0.8, "max": 1.1}},
        "goals": {"expert_1w_over_raw_label": 0.85, "learner_1w_over_raw_label": 0.75},
    }
    text = format_lines(res)
    assert "2 interleaved repeats" in text
    assert "raw_plus_label                  100 samples    75.0 samples/s  ( 100.0   50.0)" in text
    assert "expert_1w_over_raw_label           0.90 [0.80, 1.10]  (goal >= 0.85: met)" in text
    assert "(goal >= 0.75: MISSED)" in text
    assert "x                                  1.00\n" in text + "\n"


def test_arguments_are_checked():
    assert parse_args(["envs=2", "ray=false"])["ray"] is False
    assert parse_args([])["repeats"] == 3
    with pytest.raises(SystemExit, match="repeats must be >= 1"):
        parse_args(["repeats=0"])
    with pytest.raises(SystemExit, match="envs must be >= 1"):
        parse_args(["envs=0"])
    with pytest.raises(SystemExit, match="model="):
        parse_args(["model=huge"])
