"""Highway families on highway-v0's straight 4-lane road: cruise and dense traffic, and the rare
events stalled_vehicle, accident, hard_brake and cut_in.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from highway_env.road.road import LaneIndex, Road

from caps_rl.sim import events as ev
from caps_rl.sim.scenario_base import Layout, place_traffic, route_len

if TYPE_CHECKING:  # annotations only: scenarios imports this module to register its families
    from caps_rl.sim.scenarios import Scenario

HIGHWAY_LANES = 4
HIGHWAY_START_S = 120.0  # [m] ego start on the straight highway road


def _highway_ego(scn: Scenario, rng, speed_range=(20.0, 24.0), lanes=None):
    lanes = list(range(HIGHWAY_LANES)) if lanes is None else lanes
    lane_id = int(rng.choice(lanes))
    speed = float(rng.uniform(*speed_range))
    lane_index = ("0", "1", lane_id)
    scn.make_ego(lane_index, HIGHWAY_START_S, speed)
    return lane_index, speed


def _highway_lanes() -> list[LaneIndex]:
    return [("0", "1", i) for i in range(HIGHWAY_LANES)]


def build_cruise(scn: Scenario, road: Road, rng) -> Layout:
    """Free-flowing 4-lane highway; every other car at least 2 m/s faster than the ego."""
    lane_index, v0 = _highway_ego(scn, rng)
    s0 = HIGHWAY_START_S
    place_traffic(
        road,
        rng,
        _highway_lanes(),
        (s0 - 60.0, s0 + 260.0),
        16,
        (v0 + 2.0, 29.0),
        occupied=[(lane_index, s0)],
        min_gap_m=15.0,
        target_speed_fn=lambda v: min(v + float(rng.uniform(0.0, 2.0)), 30.0),
    )
    length = route_len(v0, scn.time_limit_s, 0.75)
    return Layout([lane_index], s0, s0 + length, info={"ego_speed": v0})


def build_dense(scn: Scenario, road: Road, rng) -> Layout:
    """Stop-and-go: slow, tight traffic whose lane leaders follow a speed wave."""
    lane_index, v0 = _highway_ego(scn, rng, speed_range=(6.0, 9.0))
    s0 = HIGHWAY_START_S
    cars = place_traffic(
        road,
        rng,
        _highway_lanes(),
        (s0 - 40.0, s0 + 170.0),
        24,
        (5.0, 10.0),
        occupied=[(lane_index, s0)],
        min_gap_m=4.0,
        headway_s=1.0,
        target_speed_fn=lambda v: float(rng.uniform(10.0, 13.0)),
    )
    pacers = []
    for li in _highway_lanes():
        in_lane = [c for c in cars if c.lane_index == li]
        if in_lane:
            pacers.append(max(in_lane, key=lambda c: c.position[0]))
    wave = ev.TrafficWave(
        pacers,
        mean_mps=float(rng.uniform(6.0, 8.0)),
        amp_mps=float(rng.uniform(4.0, 5.5)),
        period_s=float(rng.uniform(10.0, 14.0)),
        phases=[float(p) for p in rng.uniform(0.0, 2 * math.pi, len(pacers))],
    )
    length = route_len(6.0, scn.time_limit_s, 0.75)
    return Layout([lane_index], s0, s0 + length, events=[wave], info={"ego_speed": v0})


def _highway_rare_traffic(scn: Scenario, road: Road, rng, lane_index, n=12) -> None:
    s0 = HIGHWAY_START_S
    place_traffic(
        road,
        rng,
        _highway_lanes(),
        (s0 - 50.0, s0 + 260.0),
        n,
        (18.0, 27.0),
        occupied=[(lane_index, s0)],
        min_gap_m=20.0,
    )
    ev.clear_lane(road, lane_index, s0 - 40.0, s0 - 1.0)  # nobody tailgates the ego


def _rare_layout(scn: Scenario, lane_index, v0: float, event, route_ratio: float) -> Layout:
    """A rare family's layout: the ego's lane from the highway start, a route of ``route_ratio``
    times what its start speed covers in the time limit, and the family's event."""
    s0 = HIGHWAY_START_S
    length = route_len(v0, scn.time_limit_s, route_ratio)
    return Layout([lane_index], s0, s0 + length, events=[event], info={"ego_speed": v0})


def build_stalled(scn: Scenario, road: Road, rng) -> Layout:
    """A stopped car 60 to 110 m ahead in the ego's lane; moderate traffic beside."""
    lane_index, v0 = _highway_ego(scn, rng, speed_range=(20.0, 25.0))
    _highway_rare_traffic(scn, road, rng, lane_index)
    event = ev.StalledVehicle(
        distance_m=float(rng.uniform(60.0, 110.0)), lateral_m=float(rng.uniform(-0.4, 0.4))
    )
    return _rare_layout(scn, lane_index, v0, event, route_ratio=0.65)


def build_accident(scn: Scenario, road: Road, rng) -> Layout:
    """A three-car wreck across the ego's lane and one neighbour, 80 to 130 m ahead.

    The ego starts on an inner lane, so a free lane always lies right beside the wreck.
    """
    lane_index, v0 = _highway_ego(scn, rng, speed_range=(20.0, 25.0), lanes=[1, 2])
    _highway_rare_traffic(scn, road, rng, lane_index)
    lid = lane_index[2]
    pairs = [p for p in ((lid - 1, lid), (lid, lid + 1)) if 0 <= p[0] and p[1] < HIGHWAY_LANES]
    pair = pairs[int(rng.integers(len(pairs)))]
    sign = rng.choice([-1.0, 1.0], size=3)
    event = ev.Accident(
        distance_m=float(rng.uniform(80.0, 130.0)),
        lanes=pair,
        headings=(
            float(sign[0] * rng.uniform(0.2, 0.5)),
            float(sign[1] * rng.uniform(0.2, 0.5)),
            float(sign[2] * rng.uniform(0.9, 1.4)),
        ),
        offsets_m=tuple(float(o) for o in rng.uniform(-2.0, 2.0, 3)),
    )
    return _rare_layout(scn, lane_index, v0, event, route_ratio=0.6)


def build_hard_brake(scn: Scenario, road: Road, rng) -> Layout:
    """The ego's lead, 20 to 35 m ahead, brakes at 6 to 9 m/s2 at 2.5 to 5 s."""
    lane_index, v0 = _highway_ego(scn, rng, speed_range=(20.0, 25.0))
    _highway_rare_traffic(scn, road, rng, lane_index)
    event = ev.HardBrake(
        gap_m=float(rng.uniform(20.0, 35.0)),
        decel_mps2=float(rng.uniform(6.0, 9.0)),
        trigger_time_s=float(rng.uniform(2.5, 5.0)),
        min_speed_mps=float(rng.uniform(0.0, 4.0)),
        hold_s=float(rng.uniform(1.0, 2.5)),
    )
    return _rare_layout(scn, lane_index, v0, event, route_ratio=0.5)


def build_cut_in(scn: Scenario, road: Road, rng) -> Layout:
    """A slower car beside the ego cuts in when the gap falls to 10 to 18 m."""
    lane_index, v0 = _highway_ego(scn, rng, speed_range=(20.0, 25.0))
    _highway_rare_traffic(scn, road, rng, lane_index)
    lid = lane_index[2]
    sides = [sd for sd in (-1, 1) if 0 <= lid + sd < HIGHWAY_LANES]
    event = ev.CutIn(
        side=int(sides[int(rng.integers(len(sides)))]),
        gap_m=float(rng.uniform(10.0, 18.0)),
        dv_mps=float(rng.uniform(3.0, 6.0)),
        lead_time_s=float(rng.uniform(1.5, 3.0)),
        brake_mps2=float(rng.uniform(1.0, 3.0)),
        brake_s=1.0,
    )
    return _rare_layout(scn, lane_index, v0, event, route_ratio=0.6)
