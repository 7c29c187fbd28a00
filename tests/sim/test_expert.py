"""Behaviour tests of the privileged expert, in highway-env's style ("stops before an obstacle",
"never collides on an empty road"): the expert plans at 5 Hz, the Tracker executes the plan through
``Scenario.step`` (ContinuousAction at 10 Hz)."""

from __future__ import annotations

import numpy as np
import pytest

from caps_rl.sim.control import Tracker, plan_to_world
from caps_rl.sim.events import StaticObstacle
from caps_rl.sim.expert import PLAN_STEPS, Expert, ExpertDecision
from caps_rl.sim.scenarios import Scenario, ScenarioSpec

REPLAN_EVERY = 2  # [steps] 0.2 s


def _drive(
    sc: Scenario,
    expert: Expert | None = None,
    duration_s: float | None = None,
    keep_empty=False,
    on_plan=None,
):
    """Expert + Tracker closed loop until done (or duration_s); returns the decisions made."""
    expert = Expert() if expert is None else expert
    tr = Tracker(accel_range=sc.ACCEL_RANGE, steer_range=sc.STEER_RANGE)
    decisions: list[ExpertDecision] = []
    plan_world = None
    k = 0
    while not sc.status()["done"] and (duration_s is None or sc.time_s < duration_s - 1e-9):
        e = sc.ego
        if k % REPLAN_EVERY == 0:
            plan = expert.plan(sc)
            assert plan.shape == (PLAN_STEPS, 4) and np.all(np.isfinite(plan))
            plan_world = plan_to_world(plan, e.position[0], e.position[1], e.heading)
            decisions.append(expert.last_decision)
            if on_plan is not None:
                on_plan(sc, plan_world)
        sc.step(*tr.act(plan_world, e.position[0], e.position[1], e.heading, e.speed))
        if keep_empty:  # families that spawn traffic while running (intersection)
            sc.road.vehicles[:] = [sc.ego]
        k += 1
    return decisions


def _emptied(family: str, seed: int, keep=()) -> Scenario:
    sc = Scenario(ScenarioSpec(family, seed))
    sc.road.vehicles[:] = [sc.ego] + [v for v in sc.road.vehicles if v in keep]
    sc.road.objects[:] = [o for o in sc.road.objects if o in keep]
    return sc


def _collided(sc: Scenario) -> bool:
    st = sc.status()
    return st["collided_vehicle"] or st["collided_static"]


def _stalled_car(sc: Scenario):
    return next(a for e in sc.events for a in e.actors)


def _lane_s(sc: Scenario, obj) -> float:
    return float(sc.road.network.get_lane(sc.ego_lane).local_coordinates(obj.position)[0])


# -- the plan itself --------------------------------------------------------------------------
def test_plan_is_an_ego_frame_trajectory():
    sc = _emptied("cruise", 1000000)
    expert = Expert()
    plan = expert.plan(sc)
    v0 = sc.ego.speed
    assert plan.shape == (PLAN_STEPS, 4)
    assert np.all(np.diff(plan[:, 0]) > 0)  # moves forward (+x)
    assert np.abs(plan[:, 1]).max() < 0.5 and np.abs(plan[:, 2]).max() < 0.05  # keeps its lane
    # waypoints 0.2 s apart: spacing matches the speeds
    steps = np.hypot(*np.diff(np.vstack([[0.0, 0.0], plan[:, :2]]), axis=0).T)
    mean_v = 0.5 * (np.concatenate([[v0], plan[:-1, 3]]) + plan[:, 3])
    np.testing.assert_allclose(steps, 0.2 * mean_v, rtol=0.05)
    d = expert.last_decision
    assert (d.lane_offset, d.emergency, d.critical) == (0, False, False)
    assert d.target_speed == pytest.approx(sc.speed_limit_mps(sc.ego.lane_index))


def test_plan_does_not_change_the_scenario():
    sc = Scenario(ScenarioSpec("dense", 1000001))
    before = [(v.position.copy(), v.speed) for v in sc.road.vehicles]
    Expert().plan(sc)
    after = [(v.position, v.speed) for v in sc.road.vehicles]
    assert all(
        np.array_equal(a[0], b[0]) and a[1] == b[1] for a, b in zip(before, after, strict=True)
    )


# -- behaviour ----------------------------------------------------------------------------------
def test_stops_before_an_obstacle():
    sc = _emptied("cruise", 1000002)
    lane = sc.road.network.get_lane(sc.ego.lane_index)
    s_ego = lane.local_coordinates(sc.ego.position)[0]
    ob = StaticObstacle(sc.road, lane.position(s_ego + 90.0, 0.0), lane.heading_at(s_ego + 90.0))
    sc.road.objects.append(ob)
    decisions = _drive(sc, Expert(lane_changes=False), duration_s=12.0)
    assert not _collided(sc)
    assert sc.ego.speed < 0.1
    gap = (
        lane.local_coordinates(ob.position)[0]
        - lane.local_coordinates(sc.ego.position)[0]
        - 0.5 * (ob.LENGTH + sc.ego.LENGTH)
    )
    assert 0.5 < gap < 15.0
    assert all(d.lane_offset == 0 for d in decisions)


def test_changes_lane_around_a_stalled_vehicle_when_the_next_lane_is_free():
    sc = Scenario(ScenarioSpec("stalled_vehicle", 1000003))
    car = _stalled_car(sc)
    sc.road.vehicles[:] = [sc.ego, car]
    decisions = _drive(sc)
    assert not _collided(sc)
    assert sc.status()["completed"]
    assert _lane_s(sc, sc.ego) > _lane_s(sc, car) + 10.0  # passed it
    assert any(d.lane_offset != 0 for d in decisions)
    assert any(d.critical for d in decisions)


def test_stops_behind_a_stalled_vehicle_when_the_next_lanes_are_not_free():
    sc = Scenario(ScenarioSpec("stalled_vehicle", 1000003))
    car = _stalled_car(sc)
    sc.road.vehicles[:] = [sc.ego, car]
    net = sc.road.network
    _from, _to, stalled_id = sc.ego_lane
    s_car = _lane_s(sc, car)
    for i in range(len(net.graph[_from][_to])):  # walls of wrecks in every other lane
        if i != stalled_id:
            lane = net.get_lane((_from, _to, i))
            sc.road.objects.append(
                StaticObstacle(sc.road, lane.position(s_car, 0.0), lane.heading_at(s_car))
            )
    decisions = _drive(sc, duration_s=14.0)
    assert not _collided(sc)
    assert sc.ego.speed < 0.1
    assert _lane_s(sc, sc.ego) < s_car - 0.5 * (car.LENGTH + sc.ego.LENGTH)
    assert any(d.critical for d in decisions)


@pytest.mark.parametrize(
    "family, seed",
    [
        ("cruise", 1000004),
        ("merge", 1000000),
        ("exit", 1000001),
        ("roundabout", 1000002),
        ("intersection", 1000003),
    ],
)
def test_never_collides_on_an_empty_road(family, seed):
    sc = _emptied(family, seed)
    speeds = []
    _drive(sc, Expert(), keep_empty=True, on_plan=lambda s, p: speeds.append(s.ego.speed))
    st = sc.status()
    assert st["completed"] and not _collided(sc) and not st["offroad"]
    assert max(speeds) > 0.6 * sc.speed_limit_mps(sc.route[0])  # it drives, not crawls


def _on_route_roads(sc: Scenario, xy: np.ndarray, margin: float = 1.5) -> bool:
    """On a lane of a route road (margin: highway-env joins roundabout pieces with ~5 m gaps)."""
    net = sc.road.network
    for _from, _to in {r[:2] for r in sc.route}:
        for lane in net.graph[_from][_to]:
            if lane.on_lane(xy, margin=margin):
                return True
    return False


def _find_seed(family: str, last_node: str) -> int:
    for seed in range(200):
        if Scenario(ScenarioSpec(family, seed)).route[-1][1] == last_node:
            return seed
    raise AssertionError(f"no {family} seed ending at {last_node}")


@pytest.mark.parametrize(
    "family, last_node",
    [
        ("exit", None),
        ("roundabout", "exr"),
        ("roundabout", "nxr"),
        ("roundabout", "wxr"),
        ("intersection", "o1"),
        ("intersection", "o2"),
        ("intersection", "o3"),
    ],
)
def test_plans_are_on_the_route(family, last_node):
    """Takes the exit, leaves the roundabout at the route's exit, turns where the route turns."""
    seed = 1000005 if last_node is None else _find_seed(family, last_node)
    sc = _emptied(family, seed)
    off = []

    def check(s, plan_world):
        off.extend(p[:2] for p in plan_world if not _on_route_roads(s, p[:2]))

    _drive(sc, Expert(), keep_empty=True, on_plan=check)
    assert sc.status()["completed"] and not _collided(sc)
    assert sc.ego.lane_index[:2] == tuple(sc.route[-1][:2])
    assert not off, f"plan points off the route's roads: {np.round(off[:5], 1).tolist()}"


def test_brakes_hard_and_flags_a_hard_braking_lead():
    sc = Scenario(ScenarioSpec("hard_brake", 1000000))
    decisions = _drive(sc)
    assert not _collided(sc)
    assert any(d.critical for d in decisions)


def test_follows_traffic_without_critical_frames_in_cruise():
    sc = Scenario(ScenarioSpec("cruise", 1000000))
    decisions = _drive(sc)
    assert sc.status()["completed"] and not _collided(sc)
    assert np.mean([d.critical for d in decisions]) < 0.05


# -- pieces -------------------------------------------------------------------------------------
def test_oriented_box_overlap():
    from caps_rl.sim.expert import _boxes_overlap

    car = (2.5, 1.0)  # half length, half width
    assert _boxes_overlap(4.9, 0.0, 0.0, 0.0, *car, *car)  # bumpers touch at 5 m
    assert not _boxes_overlap(5.1, 0.0, 0.0, 0.0, *car, *car)
    assert not _boxes_overlap(0.0, 2.1, 0.0, 0.0, *car, *car)  # side by side
    assert _boxes_overlap(3.4, 0.0, 0.0, np.pi / 2, *car, *car)  # T-bone
    assert not _boxes_overlap(3.6, 0.0, 0.0, np.pi / 2, *car, *car)
    assert not _boxes_overlap(3.2, 3.2, 0.0, -np.pi / 4, *car, *car)  # diagonal, clear
    assert _boxes_overlap(3.2, 3.2, 0.0, np.pi / 4, *car, *car)  # diagonal, pointing at it


def test_route_lane_costs_follow_lane_connectivity():
    from caps_rl.sim.lane_geometry import cache_for

    sc = Scenario(ScenarioSpec("exit", 1000000))
    roads = tuple(tuple(r[:2]) for r in sc.route)
    assert roads == (("0", "1"), ("1", "2"), ("2", "exit"))
    costs = cache_for(sc.road.network).route_costs(roads)
    exit_lane = sc.route[1][2]  # the extra lane of ("1","2") that leads into the exit
    assert costs[1][exit_lane] == 0 and costs[2][0] == 0
    np.testing.assert_array_equal(costs[1], np.abs(np.arange(len(costs[1])) - exit_lane))
    # ("0","1") lane i continues as ("1","2") lane i
    np.testing.assert_array_equal(costs[0], np.abs(np.arange(len(costs[0])) - exit_lane))


def test_plan_is_deterministic():
    sc = Scenario(ScenarioSpec("merge", 1000002))
    a, b = Expert().plan(sc), Expert().plan(sc)
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("family", ["roundabout", "merge", "exit", "intersection"])
def test_cached_lane_paths_match_the_rebuilt_lane_sequences(family):
    """An agent's path slices its lane sequence's cached polyline (NetworkCache.lane_path): bit for
    bit what rebuilding the sequence from the agent's station gives, on every lane of the network."""
    from caps_rl.sim.expert_forecast import agent_next_road
    from caps_rl.sim.lane_geometry import (
        agent_path,
        along,
        arc_length,
        cache_for,
        lane_s_samples,
        sequence_points,
    )

    net = Scenario(ScenarioSpec(family, 1000000)).road.network
    cache = cache_for(net)
    s_t = np.linspace(0.0, 60.0, 41)
    compared = 0
    for index in [
        (f, t, i)
        for f, tos in net.graph.items()
        for t, lanes in tos.items()
        for i in range(len(lanes))
    ]:
        lanes, cur = [index], index
        while len(lanes) < 4:  # the lanes an agent without a route follows (the straightest road)
            nxt = agent_next_road(cache, cur, [])
            succ = cache.lane_successors(cur, nxt, strict=False) if nxt is not None else []
            if not succ:
                break
            cur = (*nxt, succ[0])
            lanes.append(cur)
        lane = net.get_lane(index)
        stations = lane_s_samples(lane, len(cache.lane_points(index)))
        # before the lane, on it, exactly on and just before samples (a dropped first point), past it
        for s0 in (
            -3.0,
            0.0,
            *stations[:3],
            stations[1] - 1e-7,
            lane.length / 3,
            stations[-1],
            lane.length + 2.0,
        ):
            got = agent_path(cache, tuple(lanes), float(s0), s_t)
            pts = sequence_points(cache, lanes, float(s0))
            if len(pts) < 2:
                assert got is None
                continue
            xy, heading = along(pts, arc_length(pts), s_t)
            np.testing.assert_array_equal(got[0], xy)
            np.testing.assert_array_equal(got[1], heading)
            compared += 1
    assert compared > 50


def test_array_helpers_match_the_numpy_functions_they_replace_bit_for_bit():
    from caps_rl.sim.expert import _circular_mean3, _gradient, _unwrap
    from caps_rl.sim.lane_geometry import segment_value

    rng = np.random.default_rng(0)
    f = np.cumsum(rng.normal(size=(3, 201, 2)), axis=1)
    np.testing.assert_array_equal(_gradient(f), np.gradient(f, axis=1))
    np.testing.assert_array_equal(_gradient(f[..., 0], 0.5), np.gradient(f[..., 0], 0.5, axis=1))
    smooth = np.cumsum(rng.normal(scale=0.05, size=(3, 201)), axis=1)  # no wrap: the short cut
    smooth[1, 5] = -0.0
    wrapped = np.arctan2(f[..., 1], f[..., 0])  # steps across +-pi: numpy's unwrap
    for h in (smooth, wrapped, (smooth + np.pi) % (2 * np.pi) - np.pi):
        np.testing.assert_array_equal(_unwrap(h), np.unwrap(h, axis=1))
        assert np.array_equal(np.signbit(_unwrap(h)), np.signbit(np.unwrap(h, axis=1)))
    x = rng.normal(size=(3, 201))
    np.testing.assert_array_equal(
        _circular_mean3(x), (x + np.roll(x, 1, axis=1) + np.roll(x, -1, axis=1)) / 3.0
    )
    arc = np.concatenate([[0.0], np.cumsum(rng.uniform(0.5, 2.0, size=30))])
    s = np.concatenate(
        [[-1.0, 0.0, arc[-1], arc[-1] + 3.0], arc[1:-1], rng.uniform(0.0, arc[-1], size=50)]
    )
    values = rng.normal(size=len(arc) - 1)
    want = values[np.clip(np.searchsorted(arc, s, side="right") - 1, 0, len(values) - 1)]
    np.testing.assert_array_equal(segment_value(values, arc, s), want)
