"""Ramp families: merge-v0's on-ramp (merge, aggressive_merge) and exit-v0's off-ramp (exit)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from highway_env.road.road import LaneIndex, Road

from caps_rl.sim import events as ev
from caps_rl.sim.scenario_base import Layout, place_traffic, route_len

if TYPE_CHECKING:  # annotations only: scenarios imports this module to register its families
    from caps_rl.sim.scenarios import Scenario

# merge-v0 map (MergeEnv._make_road): highway a-b (0..230), b-c (230..310, lane 2 = ramp end),
# c-d (310..460); ramp j-k (0..150) and k-b (converging sine, 150..230) at y ~ 14.5 -> 8.
MERGE_HIGHWAY_LIMIT = 30.0  # [m/s]
MERGE_RAMP_LIMIT = 25.0  # [m/s]
MERGE_CD_START_X = 310.0  # [m]
MERGE_GOAL_X_MAX = 450.0  # [m] c-d ends at 460


def _merge_speed_limits(road: Road) -> None:
    """Speed limits of the merge map (highway-env leaves its default 20 m/s), and its ramp-end
    obstacle as a StaticObstacle of the same 2 x 2 m (finite Kinematics rows)."""
    for (_from, _to, lid), lane in road.network.lanes_dict().items():
        ramp = _from in ("j", "k") or (_from, _to, lid) == ("b", "c", 2)
        lane.speed_limit = MERGE_RAMP_LIMIT if ramp else MERGE_HIGHWAY_LIMIT
    road.objects[:] = [
        ev.StaticObstacle(road, o.position, o.heading, length=o.LENGTH, width=o.WIDTH)
        for o in road.objects
    ]


def _merge_route(lane_id: int) -> list[LaneIndex]:
    return [("a", "b", lane_id), ("b", "c", lane_id), ("c", "d", lane_id)]


def _merge_goal(x0: float, v0: float, time_limit_s: float, ratio: float) -> float:
    x_goal = float(np.clip(x0 + route_len(v0, time_limit_s, ratio), 340.0, MERGE_GOAL_X_MAX))
    return x_goal - MERGE_CD_START_X


def _merge_highway_traffic(road: Road, rng, occupied, n_ab: int, n_after: int) -> None:
    hw = [("a", "b", 0), ("a", "b", 1)]
    place_traffic(
        road, rng, hw, (0.0, 225.0), n_ab, (20.0, 27.0), occupied, min_gap_m=15.0, route_to="d"
    )
    after = [("c", "d", 0), ("c", "d", 1)]
    place_traffic(
        road, rng, after, (0.0, 140.0), n_after, (22.0, 28.0), [], min_gap_m=15.0, route_to="d"
    )


def build_merge(scn: Scenario, road: Road, rng) -> Layout:
    """Highway-v0's merge: ramp cars (IDM/MOBIL) merge into the right lane ahead of the ego."""
    _merge_speed_limits(road)
    lane_id = 1 if rng.uniform() < 0.7 else 0
    x0, v0 = float(rng.uniform(20.0, 50.0)), float(rng.uniform(20.0, 24.0))
    scn.make_ego(("a", "b", lane_id), x0, v0)
    _merge_highway_traffic(road, rng, [(("a", "b", lane_id), x0)], n_ab=8, n_after=3)
    place_traffic(
        road,
        rng,
        [("j", "k", 0)],
        (x0 + 10.0, 145.0),
        3,
        (17.0, 22.0),
        [],
        min_gap_m=12.0,
        target_speed_fn=lambda v: MERGE_RAMP_LIMIT,
        route_to="d",
    )
    goal_s = _merge_goal(x0, v0, scn.time_limit_s, 0.7)
    return Layout(_merge_route(lane_id), x0, goal_s, info={"ego_speed": v0})


def build_aggressive_merge(scn: Scenario, road: Road, rng) -> Layout:
    """A ramp car paced beside the ego merges 1 to 5 m in front of it and brakes."""
    _merge_speed_limits(road)
    x0, v0 = float(rng.uniform(20.0, 45.0)), float(rng.uniform(20.0, 24.0))
    ego_lane = ("a", "b", 1)
    scn.make_ego(ego_lane, x0, v0)
    _merge_highway_traffic(road, rng, [(ego_lane, x0)], n_ab=8, n_after=4)
    place_traffic(  # more on the left lane (the ego's lane is cleared for the event below)
        road,
        rng,
        [("a", "b", 0)],
        (0.0, 225.0),
        3,
        (20.0, 27.0),
        [],
        min_gap_m=15.0,
        route_to="d",
    )
    event = ev.AggressiveMerge(
        gap_m=float(rng.uniform(1.0, 5.0)),
        trigger_s_m=float(rng.uniform(2.0, 20.0)),
        brake_mps2=float(rng.uniform(2.0, 4.0)),
        brake_s=float(rng.uniform(1.0, 2.0)),
    )
    ev.clear_lane(road, ego_lane, x0 - 40.0, 1e3, keep=(scn.ego,))  # the merger's gap is free
    for li in _merge_route(1)[1:]:
        ev.clear_lane(road, li, 0.0, 1e3, keep=(scn.ego,))
    goal_s = _merge_goal(x0, v0, scn.time_limit_s, 0.65)
    return Layout(_merge_route(1), x0, goal_s, events=[event], info={"ego_speed": v0})


# exit-v0 map (ExitEnv._create_road with lanes_count = 4): 0-1 (0..400, 4 lanes), 1-2 (400..500,
# 5 lanes: lane 4 is the exit lane), 2-3 (500..1000), 2-exit (circular, radius 150).
EXIT_LANES = 4
EXIT_X = 400.0  # [m] where the exit lane begins
EXIT_LANE_LIMIT = 15.8  # [m/s] highway-env gives 12.4 on the exit lane; raised to lane 3's


def build_exit(scn: Scenario, road: Road, rng) -> Layout:
    """Take the exit: move to the exit lane on 1-2 and leave on the 2-exit ramp."""
    net = road.network
    net.get_lane(("1", "2", EXIT_LANES)).speed_limit = EXIT_LANE_LIMIT
    net.get_lane(("2", "exit", 0)).speed_limit = EXIT_LANE_LIMIT
    lane_id = EXIT_LANES - 1 if rng.uniform() < 0.6 else EXIT_LANES - 2
    lane_index = ("0", "1", lane_id)
    x0 = EXIT_X - float(rng.uniform(40.0, 70.0))
    v0 = net.get_lane(lane_index).speed_limit - float(rng.uniform(0.0, 1.0))
    scn.make_ego(lane_index, x0, v0)
    hw = [("0", "1", i) for i in range(EXIT_LANES)]
    limit = {li: net.get_lane(li).speed_limit for li in hw}
    cars = place_traffic(
        road,
        rng,
        hw,
        (x0 - 60.0, EXIT_X - 5.0),
        12,
        (12.0, 16.0),
        [(lane_index, x0)],
        min_gap_m=12.0,
        lane_weights=[1.0, 2.0, 3.0, 3.0],
        lane_change=False,
        route_to="3",
    )
    for c in cars:  # like ExitEnv: each car at its lane's speed
        c.target_speed = limit[c.lane_index] * float(rng.uniform(0.85, 1.0))
        c.speed = min(c.speed, c.target_speed)
    ahead = [("2", "3", i) for i in range(EXIT_LANES)]
    place_traffic(
        road,
        rng,
        ahead,
        (0.0, 150.0),
        3,
        (15.0, 20.0),
        [],
        min_gap_m=15.0,
        lane_change=False,
        route_to="3",
    )
    place_traffic(
        road, rng, [("2", "exit", 0)], (20.0, 120.0), 1, (13.0, 15.0), [], lane_change=False
    )
    route = [lane_index, ("1", "2", EXIT_LANES), ("2", "exit", 0)]
    return Layout(route, x0, float(rng.uniform(30.0, 40.0)), info={"ego_speed": v0})
