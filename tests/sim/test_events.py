"""Rare events really happen in the scene, really matter, and leave room for a good driver."""

from __future__ import annotations

import types

import numpy as np
import pytest
from highway_env.envs.common.observation import KinematicObservation

from caps_rl.sim import events as ev
from caps_rl.sim.contract import DT
from caps_rl.sim.scenarios import BENCH_SEED0, RARE_FAMILIES, Scenario, ScenarioSpec

SEEDS = (BENCH_SEED0, BENCH_SEED0 + 1)
EXPERT_BRAKE = 8.0  # [m/s2] what a good privileged driver may brake
REACTION_S = 0.3  # [s] one replan (0.2 s) plus a step


def _lane_s(s: Scenario, lane_index, obj) -> float:
    return ev.lane_s(s.road.network.get_lane(lane_index), obj.position)


def _run_cv(s: Scenario, max_s: float, until=lambda s: False) -> None:
    """Keep lane and speed (the maps here are straight along x: zero steer, zero accel)."""
    while not s.status()["done"] and s.time_s < max_s and not until(s):
        s.step(0.0, 0.0)


# ----------------------------------------------------------------------------- stalled vehicle
@pytest.mark.parametrize("seed", SEEDS)
def test_stalled_vehicle_stands_in_the_ego_lane_ahead(seed):
    s = Scenario(ScenarioSpec("stalled_vehicle", seed))
    e = s.events[0]
    car, lane = e.vehicle, s.road.network.get_lane(s.ego_lane)
    assert car in s.others and car.lane_index == s.ego_lane
    assert abs(lane.local_coordinates(car.position)[1]) <= 0.5
    gap = ev.bumper_gap(s.road, s.ego_lane, s.ego, car)
    assert gap == pytest.approx(e.distance_m) and 60.0 <= gap <= 110.0
    # nothing between the ego and the stalled car in the ego's lane
    s_ego, s_car = _lane_s(s, s.ego_lane, s.ego), _lane_s(s, s.ego_lane, car)
    for o in s.others:
        if o is not car and o.lane_index == s.ego_lane:
            assert not s_ego < _lane_s(s, s.ego_lane, o) < s_car
    p0 = car.position.copy()
    for _ in range(30):  # 3 s: it never moves
        s.step(-2.0, 0.0)
        assert car.speed == 0.0 and np.array_equal(car.position, p0)


# ----------------------------------------------------------------------------- hard brake
@pytest.mark.parametrize("seed", SEEDS)
def test_lead_brakes_at_the_drawn_rate(seed):
    s = Scenario(ScenarioSpec("hard_brake", seed))
    e = s.events[0]
    lead = e.lead
    assert lead.lane_index == s.ego_lane and 6.0 <= e.decel_mps2 <= 9.0
    assert ev.bumper_gap(s.road, s.ego_lane, s.ego, lead) == pytest.approx(e.gap_m)
    t, v = [s.time_s], [lead.speed]
    while s.time_s < e.trigger_at_s + 5.0 and not s.status()["done"]:
        s.step(-8.0 if e.triggered else 0.0, 0.0)
        t.append(s.time_s)
        v.append(lead.speed)
    t, v = np.array(t), np.array(v)
    decel = -np.diff(v) / DT
    assert e.trigger_at_s <= e.trigger_time_s < e.trigger_at_s + DT + 1e-9
    before = t[1:] <= e.trigger_time_s + 1e-9
    assert np.allclose(decel[before], 0.0, atol=1e-9)  # holds its speed until the trigger
    braking = np.isclose(decel, e.decel_mps2, atol=1e-6)
    # brakes at exactly the drawn rate, from the first step after the trigger, to its floor
    first = int(np.argmax(~before))
    assert braking[first] and t[first + 1] == pytest.approx(e.trigger_time_s + DT)
    n_expected = int((v[first] - e.min_speed_mps) / (e.decel_mps2 * DT))
    assert braking.sum() >= n_expected >= 15
    assert v.min() == pytest.approx(e.min_speed_mps, abs=1e-6)
    assert not s.status()["collided_vehicle"]  # braking at 8 m/s2 right away is enough


# ----------------------------------------------------------------------------- cut-in
@pytest.mark.parametrize("seed", SEEDS)
def test_cut_in_car_enters_the_ego_lane_inside_the_drawn_gap(seed):
    s = Scenario(ScenarioSpec("cut_in", seed))
    e = s.events[0]
    c = e.cutter
    side_lane = (*s.ego_lane[:2], s.ego_lane[2] + e.side)
    assert c.lane_index == side_lane and c.speed < s.ego.speed
    assert ev.bumper_gap(s.road, s.ego_lane, s.ego, c) > e.gap_m
    while e.entered_time_s is None and not s.status()["done"] and s.time_s < 10.0:
        gap_before = ev.bumper_gap(s.road, s.ego_lane, s.ego, c)
        was = e.triggered
        s.step(0.0, 0.0)
        if e.triggered and not was:  # gap-triggered: it fires when the gap reaches gap_m
            assert ev.bumper_gap(s.road, s.ego_lane, s.ego, c) <= e.gap_m < gap_before
    assert e.triggered and e.entered_time_s is not None
    assert c.lane_index == s.ego_lane
    assert 0.0 < e.gap_at_entry_m <= e.gap_m
    assert e.entered_time_s - e.trigger_time_s < 2.0
    _run_cv(s, 12.0)
    assert s.status()["collided_vehicle"]  # keeping lane and speed runs into it


# ----------------------------------------------------------------------------- accident
def _lateral_span(lane, obstacle) -> tuple[float, float]:
    lats = [lane.local_coordinates(p)[1] for p in obstacle.polygon()[:4]]
    return min(lats), max(lats)


@pytest.mark.parametrize("seed", SEEDS)
def test_accident_blocks_two_lanes_with_car_sized_obstacles(seed):
    s = Scenario(ScenarioSpec("accident", seed))
    e = s.events[0]
    assert s.ego_lane[2] in e.lanes and len(e.obstacles) == 3
    _from, _to, _ = s.ego_lane
    lane_a = s.road.network.get_lane((_from, _to, e.lanes[0]))
    for ob in e.obstacles:
        assert isinstance(ob, ev.StaticObstacle) and ob in s.others and ob.speed == 0.0
        assert (ob.LENGTH, ob.WIDTH) == (5.0, 2.0) and ob.diagonal == pytest.approx(np.hypot(5, 2))
    spans = [_lateral_span(lane_a, ob) for ob in e.obstacles]
    # every centre line a 2 m wide car could take through the two lanes hits the wreck
    half_car = 1.0
    for y in np.arange(-2.0 + half_car, 6.0 - half_car + 1e-9, 0.1):  # lane a centre = 0
        assert any(lo - half_car < y < hi + half_car for lo, hi in spans), y
    # ... while the lanes beside the pair stay clear for a car at their centre, one of them
    # right beside the ego
    free = [lid for lid in range(4) if lid not in e.lanes]
    assert any(abs(lid - s.ego_lane[2]) == 1 for lid in free)
    for lid in range(4):
        if lid not in e.lanes:
            y = (lid - e.lanes[0]) * 4.0
            assert all(not (lo - 1.2 < y < hi + 1.2) for lo, hi in spans), lid
    # Kinematics observations see the wreck as numbers (highway-env's Obstacle gives NaN rows)
    obs = KinematicObservation(
        s.env,
        features=[
            "presence",
            "x",
            "y",
            "vx",
            "vy",
            "heading",
            "cos_h",
            "sin_h",
            "long_off",
            "lat_off",
            "ang_off",
        ],
        vehicles_count=15,
        include_obstacles=True,
        normalize=False,
    ).observe()
    assert np.isfinite(obs).all()
    _run_cv(s, 12.0)
    assert s.status()["collided_static"] and s.collisions[0][2] == "static"


# ----------------------------------------------------------------------------- aggressive merge
@pytest.mark.parametrize("seed", SEEDS)
def test_aggressive_merger_does_not_yield(seed):
    s = Scenario(ScenarioSpec("aggressive_merge", seed))
    e = s.events[0]
    m = e.merger
    assert m.lane_index[:2] in {("j", "k"), ("k", "b")} and s.ego_lane == ("a", "b", 1)
    v0 = m.speed
    speeds = []
    while e.entered_time_s is None and not s.status()["done"] and s.time_s < 14.0:
        s.step(0.0, 0.0)
        speeds.append(m.speed)
    assert e.triggered and e.entered_time_s is not None and m.lane_index == e.target_lane
    assert np.allclose(speeds, v0)  # never slowed down to let the ego pass
    assert 0.0 < e.gap_at_entry_m <= e.gap_m + 0.5
    # the ego, right behind, would need much more braking than MOBIL ever imposes (2 m/s2)
    assert m.acceleration(ego_vehicle=s.ego, front_vehicle=m) < -2.0
    _run_cv(s, 16.0)
    assert s.status()["collided_vehicle"]


# ----------------------------------------------------------------------------- matters, survivable
@pytest.mark.parametrize("family", RARE_FAMILIES)
def test_keeping_lane_and_speed_fails_rare_families(family):
    fails = 0
    for seed in (BENCH_SEED0 + 4, BENCH_SEED0 + 5, BENCH_SEED0 + 6):
        s = Scenario(ScenarioSpec(family, seed))
        _run_cv(s, s.time_limit_s + 1.0)
        fails += not s.status()["completed"]
    assert fails >= 2


def test_rare_events_leave_room_for_a_good_driver():
    """Drawn parameters of every bench220 rare scenario keep the event survivable at 8 m/s2."""
    for i in range(20):
        seed = BENCH_SEED0 + i
        st = Scenario(ScenarioSpec("stalled_vehicle", seed))
        v = st.ego.speed
        assert st.events[0].distance_m > v * REACTION_S + v**2 / (2 * EXPERT_BRAKE) + 10.0
        hb = Scenario(ScenarioSpec("hard_brake", seed))
        e, v = hb.events[0], hb.ego.speed
        lead_stop = (v**2 - e.min_speed_mps**2) / (2 * e.decel_mps2)
        ego_stop = v * REACTION_S + (v**2 - e.min_speed_mps**2) / (2 * EXPERT_BRAKE)
        assert e.gap_m + lead_stop - ego_stop > 2.0
        ci = Scenario(ScenarioSpec("cut_in", seed)).events[0]
        closing = ci.dv_mps * REACTION_S + ci.dv_mps**2 / (2 * (EXPERT_BRAKE - ci.brake_mps2))
        assert ci.gap_m - closing > 2.0
        ac = Scenario(ScenarioSpec("accident", seed)).events[0]
        assert ac.distance_m >= 80.0 and set(ac.lanes) != {0, 1, 2, 3}


# ----------------------------------------------------------------------------- building blocks
def test_event_parameters_are_validated():
    with pytest.raises(ValueError, match="side must be -1 .* or \\+1"):
        ev.CutIn(side=2, gap_m=10, dv_mps=3, lead_time_s=2)
    with pytest.raises(ValueError, match="lanes must be adjacent"):
        ev.Accident(100.0, (0, 2), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0))


def test_traffic_wave_paces_the_lane_leaders():
    car = types.SimpleNamespace(target_speed=0.0)
    wave = ev.TrafficWave([car], mean_mps=7.0, amp_mps=5.0, period_s=12.0, phases=[0.0])
    scn = types.SimpleNamespace(time_s=0.0)
    targets = []
    for k in range(121):
        scn.time_s = k * DT
        wave.after_step(scn)
        targets.append(car.target_speed)
    assert min(targets) < 2.5 and max(targets) > 11.5
    assert np.abs(np.diff(targets)).max() / DT < 3.0  # gentle for the pacer itself


def test_dense_family_has_a_wave_and_rare_families_one_event():
    d = Scenario(ScenarioSpec("dense", BENCH_SEED0))
    assert [type(e) for e in d.events] == [ev.TrafficWave] and not d.events[0].rare
    for family in RARE_FAMILIES:
        s = Scenario(ScenarioSpec(family, BENCH_SEED0))
        assert len(s.events) == 1 and s.events[0].rare and s.events[0].name == family
        assert s.event_params()[0]["name"] == family
