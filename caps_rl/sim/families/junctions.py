"""Junction families: roundabout-v0 (roundabout) and intersection-v0 (intersection), with the
junction traffic that drives them (`PathIDMVehicle` and its roundabout and intersection kinds).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from highway_env import utils
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from caps_rl.sim import events as ev
from caps_rl.sim import neighbours
from caps_rl.sim.contract import DT
from caps_rl.sim.scenario_base import Layout, place_traffic, route_len

if TYPE_CHECKING:  # annotations only: scenarios imports this module to register its families
    from caps_rl.sim.scenarios import Scenario

# roundabout-v0 map (RoundaboutEnv._make_road): circle lanes 0 (r 20) and 1 (r 24); entries
# <d>er-<d>es (straight) -> <d>es-<d>e (sine); exits <d>x-<d>xs (sine) -> <d>xs-<d>xr.
ROUNDABOUT_CIRCLE_LIMIT = 12.0  # [m/s] (highway-env: 20, its traffic drives 16)
ROUNDABOUT_RING_DENSITY = 0.45  # chance of a circulating car per ring road at the start
ROUNDABOUT_ACCESS_LIMIT = 15.0  # [m/s]
_ROUNDABOUT_CIRCLE = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")
_ROUNDABOUT_EXITS = {"right": "ex", "straight": "nx", "left": "wx"}


# intersection-v0 map (IntersectionEnv._make_road): approach o<k>-ir<k> (100 m), turns
# ir<k>-il<j> (right j = k-1, straight k+2, left k+1), exits il<j>-o<j>; 10 m/s everywhere.
_INTERSECTION_TURNS = {"right": 3, "straight": 2, "left": 1}
INTERSECTION_SPAWN_PROBABILITY = 0.6  # per second, as IntersectionEnv


# ----------------------------------------------------------------------------- junction traffic
CROSSING_ANGLE = math.radians(60.0)  # [rad] a "leader" heading this far off is crossing


BRANCH_OVERLAP_M = 10.0  # [m] lanes of two branches overlap this far past their common node


def path_gap(follower: Vehicle, front: RoadObject) -> float | None:
    """Centre-to-centre gap from `follower` to `front` along the follower's path [m].

    None when `front` is not really its leader: on a road the follower's route does not take
    next, or a crossing car (heading > CROSSING_ANGLE off) that yields to the follower.
    """
    li, lf = follower.lane_index, front.lane_index
    if li[:2] == lf[:2]:
        return follower.lane_distance_to(front)  # highway-env's own measure
    if lf[0] == li[1]:  # front is on a road that starts where the follower's ends
        route = getattr(follower, "route", None) or []
        nxt = None
        if route and route[0][:2] == li[:2]:
            nxt = route[1][:2] if len(route) > 1 else None
        elif route and route[0][0] == li[1]:
            nxt = route[0][:2]
        s_f = follower.lane.local_coordinates(follower.position)[0]
        s_l = front.lane.local_coordinates(front.position)[0]
        if nxt is not None and nxt != lf[:2] and s_l > BRANCH_OVERLAP_M:
            return None  # the car ahead has turned off where this one goes on
        # (just past a branch node the two branches still overlap: a car there is in the way)
        return (follower.lane.length - s_f) + s_l
    ahead = float(follower.front_distance_to(front))
    if abs(utils.wrap_to_pi(front.heading - follower.heading)) > CROSSING_ANGLE:
        # A crossing car on our lane's footprint: wait for it, unless it waits for us too
        # (each in the other's path: highway-env deadlocks there). Then the higher lane
        # priority, or else the lower agent id, goes first.
        if front.front_distance_to(follower) > 0.0:
            mine, theirs = follower.lane.priority, front.lane.priority
            if mine != theirs:
                return None if mine > theirs else ahead
            me, it = getattr(follower, "caps_agent_id", 0), getattr(front, "caps_agent_id", 0)
            return None if me < it else ahead
    return ahead


class PathIDMVehicle(IDMVehicle):
    """IDM whose gap to its front car is measured along its path (for junction maps).

    highway-env's IDM measures the gap on the follower's own lane (`lane_distance_to`). On the
    roundabout and intersection maps, with the connected-lane neighbour search, a leader past a
    node projects onto the follower's arc at a tiny or negative gap, and crossing cars in the
    junction box become each other's leader: cars brake to a standstill for good and block the
    ego's route (seen on roundabout and intersection seeds). `path_gap` fixes the measure.
    """

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if front_vehicle is None or not isinstance(ego_vehicle, Vehicle):
            return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)
        gap = path_gap(ego_vehicle, front_vehicle)
        if gap is None:
            return super().acceleration(ego_vehicle, None, rear_vehicle)
        target = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            target = np.clip(target, 0, ego_vehicle.lane.speed_limit)
        acc = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(target)), self.DELTA)
        )
        desired = self.desired_gap(ego_vehicle, front_vehicle)
        return acc - self.COMFORT_ACC_MAX * np.power(desired / utils.not_zero(gap), 2)


class RoundaboutIDMVehicle(PathIDMVehicle):
    """Roundabout traffic: the ring has priority; an entering car gives way.

    highway-env's roundabout has no right-of-way rule at all (entering cars drive into the ring
    blindly and crash). Within ENTRY_LOOKAHEAD_M of the ring, a car stops at the entry while any
    vehicle (the ego included) is in the ring upstream of its entry node within YIELD_TIME_S, or
    just past it.
    """

    YIELD_TIME_S = 2.0  # [s]
    ENTRY_LOOKAHEAD_M = 30.0  # [m]
    COMMIT_M = 4.0  # [m] this close to the ring and moving, an entering car goes on
    CONFLICT_PAST_M = 5.0  # [m] a ring car this far past the entry node still blocks it

    def act(self, action=None) -> None:
        super().act(action)
        if self.crashed:
            return
        d = self._distance_to_ring()
        if d is None or d > self.ENTRY_LOOKAHEAD_M:
            return
        if (d < self.COMMIT_M and self.speed > 2.0) or not self._ring_busy():
            return
        stop = _idm_stop_acceleration(self, max(d - self.LENGTH / 2, 0.1))
        self.action["acceleration"] = float(
            np.clip(min(self.action["acceleration"], stop), -self.ACC_MAX, self.ACC_MAX)
        )

    def _entry(self) -> tuple[str, float] | None:
        _from, _to, _ = self.lane_index
        net = self.road.network
        s = self.lane.local_coordinates(self.position)[0]
        if _to.endswith("es") and _to in net.graph:  # straight approach <d>er -> <d>es
            nxt = next(iter(net.graph[_to]))
            return nxt, (self.lane.length - s) + net.get_lane((_to, nxt, 0)).length
        if _from.endswith("es") and _to in _ROUNDABOUT_CIRCLE:  # entry sine <d>es -> <d>e
            return _to, self.lane.length - s
        return None

    def _distance_to_ring(self) -> float | None:
        entry = self._entry()
        return None if entry is None else entry[1]

    def _ring_busy(self) -> bool:
        node = self._entry()[0]
        k = _ROUNDABOUT_CIRCLE.index(node)
        up1 = (_ROUNDABOUT_CIRCLE[k - 1], node)
        up2 = (_ROUNDABOUT_CIRCLE[k - 2], _ROUNDABOUT_CIRCLE[k - 1])
        net = self.road.network
        for v in self.road.vehicles:
            if v is self or v.lane_index is None:
                continue
            road = v.lane_index[:2]
            s = v.lane.local_coordinates(v.position)[0]
            if road == up1:
                to_node = v.lane.length - s
            elif road == up2:
                to_node = v.lane.length - s + net.get_lane((*up1, v.lane_index[2])).length
            elif road[0] == node and road[1] in _ROUNDABOUT_CIRCLE:
                if s < self.CONFLICT_PAST_M:
                    return True
                continue
            else:
                continue
            if to_node < self.YIELD_TIME_S * max(v.speed, 3.0):
                return True
        return False


def _idm_stop_acceleration(v: IDMVehicle, gap: float) -> float:
    """IDM acceleration of `v` toward a standing obstacle `gap` m ahead (bumper to bumper)."""
    target = max(float(getattr(v, "target_speed", 0.0)), 0.1)
    free = v.COMFORT_ACC_MAX * (1 - (max(v.speed, 0.0) / target) ** v.DELTA)
    ab = -v.COMFORT_ACC_MAX * v.COMFORT_ACC_MIN
    desired = (
        v.DISTANCE_WANTED - v.LENGTH + v.speed * v.TIME_WANTED + v.speed**2 / (2 * np.sqrt(ab))
    )
    return free - v.COMFORT_ACC_MAX * (max(desired, 0.5) / max(gap, 0.1)) ** 2


class IntersectionIDMVehicle(PathIDMVehicle):
    """IDM with the values IntersectionEnv writes into IDMVehicle, without the global write."""

    DISTANCE_WANTED = 7.0  # [m] low jam distance
    COMFORT_ACC_MAX = 6.0  # [m/s2]
    COMFORT_ACC_MIN = -3.0  # [m/s2]


# ----------------------------------------------------------------------------- roundabout
def _roundabout_route(exit_node: str) -> list[LaneIndex]:
    route = [("ser", "ses", 0), ("ses", "se", 0)]
    k = 0
    while _ROUNDABOUT_CIRCLE[k] != exit_node:
        route.append((_ROUNDABOUT_CIRCLE[k], _ROUNDABOUT_CIRCLE[k + 1], 1))
        k += 1
    return route + [(exit_node, exit_node + "s", 0), (exit_node + "s", exit_node + "r", 0)]


def build_roundabout(scn: Scenario, road: Road, rng) -> Layout:
    """Enter from the south, leave at a drawn exit (right, straight or left)."""
    net = road.network
    for (_from, _to, _), lane in net.lanes_dict().items():
        circle = _from in _ROUNDABOUT_CIRCLE and _to in _ROUNDABOUT_CIRCLE
        lane.speed_limit = ROUNDABOUT_CIRCLE_LIMIT if circle else ROUNDABOUT_ACCESS_LIMIT
    turn = ["right", "straight", "left"][int(rng.integers(3))]
    exit_node = _ROUNDABOUT_EXITS[turn]
    route = _roundabout_route(exit_node)
    rest = sum(net.get_lane(li).length for li in route[1:-1]) + 15.0
    target = route_len(9.0, scn.time_limit_s, 0.8)
    entry_len = net.get_lane(route[0]).length
    s0 = float(np.clip(entry_len - (target - rest), 30.0, entry_len - 15.0))
    v0 = float(rng.uniform(9.0, 12.0))
    ego = scn.make_ego(route[0], s0, v0)
    dests = ["exr", "sxr", "nxr", "wxr"]
    # circulating traffic, then traffic entering from the other three arms
    # circulating traffic on the outer ring lane (the one the entries join), no lane changes
    for road_ in [("we", "sx"), ("ex", "ee"), ("ee", "nx"), ("nx", "ne"), ("ne", "wx")]:
        if rng.uniform() < ROUNDABOUT_RING_DENSITY:
            li = (*road_, 1)
            lane = net.get_lane(li)
            s = float(rng.uniform(0.0, lane.length))
            v = ev.spawn_idm(
                road,
                li,
                s,
                float(rng.uniform(9.0, 12.0)),
                ROUNDABOUT_CIRCLE_LIMIT,
                lane_change=False,
                cls=RoundaboutIDMVehicle,
            )
            v.plan_route_to(dests[int(rng.integers(len(dests)))])
    for li in [("eer", "ees", 0), ("ner", "nes", 0), ("wer", "wes", 0)]:  # entering traffic
        for v in place_traffic(
            road,
            rng,
            [li],
            (20.0, 110.0),
            int(rng.integers(1, 3)),
            (10.0, 13.0),
            [],
            min_gap_m=12.0,
            cls=RoundaboutIDMVehicle,
            target_speed_fn=lambda v: ROUNDABOUT_ACCESS_LIMIT,
        ):
            v.plan_route_to(dests[int(rng.integers(len(dests)))])
    _remove_near(road, ego, 15.0)
    _thin(road, 12.0)
    place_traffic(
        road,
        rng,
        [route[0]],
        (0.0, max(s0 - 30.0, 1.0)),
        1,
        (9.0, 12.0),
        [(route[0], s0)],
        min_gap_m=15.0,
        cls=RoundaboutIDMVehicle,
        route_to=dests[int(rng.integers(4))],
    )
    return Layout(route, s0, 15.0, info={"ego_speed": v0, "turn": turn})


# ----------------------------------------------------------------------------- intersection
def _remove_near(road: Road, ego: Vehicle, radius_m: float) -> None:
    road.vehicles[:] = [
        v
        for v in road.vehicles
        if v is ego or float(np.hypot(*(v.position - ego.position))) >= radius_m
    ]


def _thin(road: Road, min_dist_m: float) -> None:
    """Drop vehicles closer than `min_dist_m` to an earlier one (spawns on joined lanes)."""
    kept: list = []
    for v in road.vehicles:
        if all(float(np.hypot(*(v.position - k.position))) >= min_dist_m for k in kept):
            kept.append(v)
    road.vehicles[:] = kept


def build_intersection(scn: Scenario, road: Road, rng) -> Layout:
    """Cross the 4-way intersection from the south: turn right, go straight or turn left."""
    env = scn.env
    n = 13  # IntersectionEnv: 10
    for t in range(n - 1):
        env._spawn_vehicle(float(np.linspace(0, 80, n)[t]), spawn_probability=0.8)
    for v in road.vehicles:
        v.check_collisions = False  # traffic does not crash into traffic (see _assign_ids)
    for _ in range(20):  # 2 s warm-up, traffic only
        neighbours.act(road)
        road.step(DT)
    env._spawn_vehicle(
        60.0, spawn_probability=1.0, go_straight=True, position_deviation=0.1, speed_deviation=0.0
    )
    turn = ["right", "straight", "left"][int(rng.integers(3))]
    k = _INTERSECTION_TURNS[turn]
    route = [("o0", "ir0", 0), ("ir0", f"il{k}", 0), (f"il{k}", f"o{k}", 0)]
    s0 = float(rng.uniform(45.0, 60.0))
    v0 = float(rng.uniform(7.0, 9.0))
    ego = scn.make_ego(route[0], s0, v0)
    _remove_near(road, ego, 20.0)
    return Layout(route, s0, float(rng.uniform(25.0, 35.0)), info={"ego_speed": v0, "turn": turn})


def intersection_step(scn: Scenario) -> None:
    """Intersection traffic keeps coming (as IntersectionEnv.step does, once a second)."""
    if scn.env.steps % 10 == 0:
        scn.env._clear_vehicles()
        scn.env._spawn_vehicle(spawn_probability=INTERSECTION_SPAWN_PROBABILITY)
