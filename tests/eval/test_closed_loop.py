"""Closed-loop plumbing and the drivers: on the straight stand-in scenario (eval_fakes) and real ones."""

from __future__ import annotations

import math

import numpy as np
import pytest
from eval_fakes import FakeSpec, StraightScenario, straight

from caps_rl.eval import closed_loop as cl
from caps_rl.eval import metrics as m
from caps_rl.eval import rollout as ro
from caps_rl.eval.policies import (
    ConstantVelocityDriver,
    Driver,
    IDMDriver,
    make_driver,
    register_checkpoint_loader,
)


def test_leader_ttc_geometry():
    sc = StraightScenario(
        objects=[("vehicle", 50.0, 1, 10.0), ("vehicle", 20.0, 2, 0.0), ("vehicle", -20.0, 1, 30.0)]
    )
    sc.reset()
    # lead 50 m ahead (centre to centre), both 5 m long: gap 45 m, closing 20 - 10 = 10 m/s
    assert ro.leader_ttc(sc) == pytest.approx(4.5)
    # the adjacent-lane car and the one behind do not count
    sc2 = StraightScenario(objects=[("vehicle", 20.0, 2, 0.0), ("vehicle", -20.0, 1, 30.0)])
    sc2.reset()
    assert ro.leader_ttc(sc2) == math.inf
    # a faster leader is not closing in
    sc3 = StraightScenario(objects=[("vehicle", 30.0, 1, 25.0)])
    sc3.reset()
    assert ro.leader_ttc(sc3) == math.inf
    # an obstacle (2 m long) 30 m ahead: gap 30 - 3.5 = 26.5 m at 20 m/s
    sc4 = StraightScenario(objects=[("obstacle", 30.0, 1, 0.0)])
    sc4.reset()
    assert ro.leader_ttc(sc4) == pytest.approx(26.5 / 20.0)
    # a car straddling the lane line, overlapping the ego corridor by 0.2 m, counts; 0.5 m clear does not
    sc5 = StraightScenario(objects=[("vehicle", 40.0, 1, 0.0)])
    sc5.reset()
    sc5.others[0].position[1] += 1.8
    assert ro.leader_ttc(sc5) == pytest.approx(35.0 / 20.0)
    sc5.others[0].position[1] += 0.7
    assert ro.leader_ttc(sc5) == math.inf


def test_constant_velocity_empty_road_completes():
    log = ro.run_episode(FakeSpec(), ConstantVelocityDriver(), scenario_factory=straight())
    assert isinstance(log, m.EpisodeLog)
    assert log.completed and not log.timeout
    assert log.n_vehicle_collisions == 0 and log.n_static_collisions == 0
    n = len(log.t)
    assert n == 50 + 1  # 100 m at 20 m/s: 50 steps + the initial state
    np.testing.assert_allclose(log.speed, 20.0, atol=0.05)
    np.testing.assert_allclose(log.y, 4.0, atol=0.05)
    np.testing.assert_allclose(np.diff(log.t), 0.1, atol=1e-9)
    assert np.all(np.isinf(log.ttc))
    row = m.episode_metrics(log)
    assert row["success"] and row["ds"] == 1.0 and row["comfortable"]
    assert row["completion_time_s"] == pytest.approx(5.0, abs=0.11)


def test_constant_velocity_hits_obstacle_and_is_penalised():
    factory = straight(objects=[("obstacle", 60.0, 1, 0.0)])
    log = ro.run_episode(FakeSpec(), ConstantVelocityDriver(), scenario_factory=factory)
    assert log.n_static_collisions == 1 and log.n_vehicle_collisions == 0
    assert not log.completed
    row = m.episode_metrics(log)
    assert not row["success"]
    assert row["ip"] == pytest.approx(0.65)
    assert row["min_ttc_s"] == 0.0
    assert 0.5 < row["rc"] < 0.6


def test_idm_stops_behind_stopped_car_and_restores_road():
    # single lane: IDM must brake to a stop behind a stopped car (no lane change possible)
    factory = straight(
        objects=[("vehicle", 90.0, 0, 0.0)], lanes=1, ego_lane=0, route_length_m=200.0
    )
    log = ro.run_episode(FakeSpec(), IDMDriver(), scenario_factory=factory)
    assert log.n_vehicle_collisions == 0
    assert log.timeout and not log.completed
    assert log.speed[-1] < 0.5
    assert 70.0 < log.x[-1] < 90.0 - 5.0
    assert log.accel.min() >= -8.0 - 1e-6  # clipped to the scenario's accel range


def test_idm_changes_lane_around_stopped_car():
    factory = straight(
        objects=[("vehicle", 120.0, 1, 0.0)], route_length_m=250.0, time_limit_s=15.0
    )
    sc = factory(FakeSpec())
    sc.reset()
    drv = IDMDriver()
    drv.reset(sc)
    vehicles_before = list(sc.road.vehicles)
    drv.act(sc)
    assert sc.road.vehicles == vehicles_before  # the shadow swap is undone
    log = ro.run_episode(FakeSpec(), IDMDriver(), scenario_factory=factory)
    assert log.n_vehicle_collisions == 0
    assert log.completed


def test_drivers_follow_protocol():
    for name in ("expert", "idm", "constant_velocity"):
        drv = make_driver(name)
        assert isinstance(drv, Driver) and drv.name == name


def test_registry_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown policy 'nope'.*expert.*idm.*constant_velocity"):
        make_driver("nope")
    with pytest.raises(ValueError, match="policy=checkpoint needs checkpoint=PATH"):
        make_driver("checkpoint")
    with pytest.raises(ValueError, match="no such file"):
        make_driver("checkpoint", checkpoint=str(tmp_path / "missing.pt"))
    with pytest.raises(ValueError, match="does not load checkpoints"):
        make_driver("idm", checkpoint="x.pt")


def test_checkpoint_loader_extension_point(tmp_path):
    from caps_rl.eval import policies

    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"x")
    seen = {}

    def loader(path, **kw):
        seen["path"] = path
        return ConstantVelocityDriver()

    register_checkpoint_loader(loader)
    try:
        assert isinstance(make_driver("checkpoint", checkpoint=str(ckpt)), ConstantVelocityDriver)
        assert seen["path"] == str(ckpt)
    finally:
        policies._CHECKPOINT_LOADER.clear()


class _Boom:
    """Driver that fails in one scenario (seed 1)."""

    name = "boom"

    def reset(self, scenario):
        self.inner = ConstantVelocityDriver()
        self.inner.reset(scenario)
        if scenario.spec.seed == 1:
            raise RuntimeError("driver exploded")

    def act(self, scenario):
        return self.inner.act(scenario)


def test_suite_records_error_rows_and_keeps_order():
    specs = [FakeSpec("straight", 0), FakeSpec("straight", 1), FakeSpec("other", 2)]
    rows = cl.run_suite(specs, _Boom, workers=1, progress=False, scenario_factory=straight())
    assert [(r["family"], r["seed"]) for r in rows] == [
        ("straight", 0),
        ("straight", 1),
        ("other", 2),
    ]
    assert rows[0]["status"] == "ok" and rows[0]["success"]
    assert rows[1]["status"] == "error" and "driver exploded" in rows[1]["error"]
    assert rows[2]["status"] == "ok"
    agg = m.aggregate(rows)
    assert agg["overall"]["errors"] == 1 and agg["overall"]["sr"] == pytest.approx(200 / 3)


def test_episode_that_never_ends_raises():
    factory = straight(time_limit_s=1e9, route_length_m=1e9)
    with pytest.raises(RuntimeError, match="not done after 20 steps"):
        ro.run_episode(FakeSpec(), ConstantVelocityDriver(), scenario_factory=factory, max_steps=20)


# ----------------------------------------------------------------------------- real scenarios


def _first(family: str):
    from caps_rl.sim.scenarios import quick

    return next(s for s in quick() if s.family == family)


def test_real_scenario_expert_log_is_consistent_and_reproducible():
    spec = _first("stalled_vehicle")
    log = ro.run_episode(spec, make_driver("expert"))
    n = len(log.t)
    assert (
        n >= 2
        and log.family == "stalled_vehicle"
        and log.seed == spec.seed
        and log.policy == "expert"
    )
    np.testing.assert_allclose(np.diff(log.t), 0.1, atol=1e-9)
    assert log.completed or log.timeout or log.n_vehicle_collisions + log.n_static_collisions > 0
    assert np.all(np.diff(np.maximum.accumulate(log.progress_m)) >= 0)
    assert log.time_limit_s >= 15.0 and log.route_length_m > 0
    # the stalled car stands in the ego lane ahead: some finite TTC is seen
    assert np.isfinite(log.ttc).any()
    again = ro.run_episode(spec, make_driver("expert"))
    for name in ("x", "y", "speed", "heading", "ttc"):
        np.testing.assert_array_equal(getattr(log, name), getattr(again, name))


def test_real_scenario_constant_velocity_hits_the_stalled_car():
    row = m.episode_metrics(
        ro.run_episode(_first("stalled_vehicle"), make_driver("constant_velocity"))
    )
    assert row["vehicle_collisions"] == 1 and not row["success"]
    assert row["ip"] == pytest.approx(0.60) and row["min_ttc_s"] == 0.0


def test_video_of_a_failed_scenario(tmp_path):
    from PIL import Image

    row = cl.evaluate_spec(_first("stalled_vehicle"), "constant_velocity", video_dir=str(tmp_path))
    assert row["status"] == "ok" and not row["success"]
    with Image.open(row["video"]) as gif:
        assert gif.n_frames >= 5


def test_register_driver():
    from caps_rl.eval import policies

    policies.register_driver("cv_slow", lambda: ConstantVelocityDriver(speed=5.0))
    try:
        assert make_driver("cv_slow").fixed_speed == 5.0
        with pytest.raises(ValueError, match="already registered"):
            policies.register_driver("cv_slow", ConstantVelocityDriver)
    finally:
        policies.DRIVERS.pop("cv_slow")


def test_planner_checkpoint_drives_closed_loop(tmp_path):
    """An (untrained) planner checkpoint drives a real scenario end to end through the registry."""
    from caps_rl.checkpoint import save_checkpoint
    from caps_rl.models.files import planner_entries
    from caps_rl.models.planner import Planner, PlannerConfig

    path = save_checkpoint(
        tmp_path / "planner.pt", planner_entries(Planner(PlannerConfig()).eval())
    )
    row = cl.evaluate_spec(_first("stalled_vehicle"), "checkpoint", {"checkpoint": str(path)})
    assert row["status"] == "ok", row.get("traceback")
    assert row["policy"] == "checkpoint" and row["steps"] > 0


def test_lockstep_batches_the_planner_and_keeps_every_outcome(tmp_path):
    """Several scenarios in lock-step (one batched planner call per replan) give the outcomes of
    running them one by one; only the last float bits of the continuous figures may move (the
    batched matrix products sum in another order), and a batch that runs twice repeats exactly."""
    from caps_rl.checkpoint import save_checkpoint
    from caps_rl.data.synthetic import tiny_planner_config
    from caps_rl.models.files import planner_entries
    from caps_rl.models.planner import Planner
    from caps_rl.sim.scenarios import ScenarioSpec

    planner = Planner(tiny_planner_config()).eval()
    path = save_checkpoint(tmp_path / "planner.pt", planner_entries(planner))
    specs = [ScenarioSpec(f, 1_000_000) for f in ("cruise", "stalled_vehicle", "merge")]
    kw = {"checkpoint": str(path)}
    one_by_one = cl.run_suite(specs, "checkpoint", workers=0, progress=False, driver_kwargs=kw)
    together = cl.run_suite(
        specs, "checkpoint", workers=0, progress=False, driver_kwargs=kw, batch=3
    )
    again = cl.run_suite(specs, "checkpoint", workers=0, progress=False, driver_kwargs=kw, batch=3)
    assert together == again
    for a, b in zip(one_by_one, together, strict=True):
        assert a["status"] == "ok", a.get("traceback")
        assert {k: a[k] for k in m.OUTCOME_KEYS} == {k: b[k] for k in m.OUTCOME_KEYS}
        for k in ("ds", "rc", "efficiency"):
            assert b[k] == pytest.approx(a[k], rel=1e-5, abs=1e-6), k


def test_batch_runs_rule_based_drivers_one_by_one_and_checks_its_value():
    specs = [FakeSpec(seed=s) for s in range(3)]
    kw = {"scenario_factory": StraightScenario}
    rows = cl.run_suite(specs, "constant_velocity", workers=0, progress=False, **kw)
    assert (
        cl.run_suite(specs, "constant_velocity", workers=0, progress=False, batch=2, **kw) == rows
    )
    with pytest.raises(ValueError, match="batch must be an int >= 1"):
        cl.run_suite(specs, "constant_velocity", workers=0, progress=False, batch=0, **kw)
