"""Scripted events of caps-bench: small objects a `Scenario` applies every control step.

Why scripted: highway-env's IDM/MOBIL traffic is polite by construction (MOBIL never imposes more
than 2 m/s2 of braking, IDM never brakes harder than 6 m/s2), so rare, critical situations never
happen on their own. Each event here places or drives a few road objects so that the situation
really happens, and really matters (a driver that keeps lane and speed collides or fails), while a
good privileged driver (braking up to 8 m/s2, lane changes) survives it.

Life cycle, called by the Scenario (duck-typed: it needs `.road`, `.ego`, `.time_s`, `.ego_lane`):
- `setup(scn)` once at reset, after the ego and the traffic exist: spawns what the event needs;
- `after_act(scn)` every step after every vehicle chose its action and before the dynamics are
  integrated: overrides accelerations;
- `after_step(scn)` every step after the dynamics: evaluates triggers, sets target lanes.

Every drawn parameter is a constructor argument, so a test can build an event with known values;
the family builders (`families/`) draw them from the scenario's own generator. `params()` returns
them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from caps_rl.sim.contract import DT

CAR_LENGTH = 5.0  # [m] highway-env Vehicle.LENGTH
CAR_WIDTH = 2.0  # [m] highway-env Vehicle.WIDTH
LANE_CHANGE_KP = 1.0 / 0.6  # [1/s] speed-tracking gain used while an event scripts a vehicle


class StaticObstacle(Obstacle):
    """A static road object sized like a car (highway-env's default Obstacle is 2 x 2 m).

    `to_dict` carries every key a Vehicle's does, so a Kinematics observation with any feature
    list gets numbers, not NaN rows.
    """

    def __init__(
        self,
        road: Road,
        position,
        heading: float = 0.0,
        length: float = CAR_LENGTH,
        width: float = CAR_WIDTH,
    ):
        super().__init__(road, position, heading, 0.0)
        self.LENGTH = float(length)  # instance override of the class default 2 m
        self.WIDTH = float(width)
        self.diagonal = math.hypot(self.LENGTH, self.WIDTH)

    def to_dict(self, origin_vehicle=None, observe_intentions=True) -> dict:
        d = super().to_dict(origin_vehicle, observe_intentions)
        d.update(heading=self.heading, long_off=0.0, lat_off=0.0, ang_off=0.0)
        return d


class StoppedVehicle(Vehicle):
    """A vehicle that stands still (no controller): a stalled car. It is a vehicle, not static."""

    def act(self, action=None) -> None:
        self.action = {"steering": 0.0, "acceleration": 0.0}


def lane_s(lane, position) -> float:
    """Longitudinal coordinate of a world position along a lane [m]."""
    return float(lane.local_coordinates(position)[0])


def bumper_gap(road: Road, lane_index: LaneIndex, rear: Vehicle, front: Vehicle) -> float:
    """Free distance from `rear`'s front bumper to `front`'s rear bumper along a lane [m]."""
    lane = road.network.get_lane(lane_index)
    ds = lane_s(lane, front.position) - lane_s(lane, rear.position)
    return ds - 0.5 * (rear.LENGTH + front.LENGTH)


def spawn_idm(
    road: Road,
    lane_index: LaneIndex,
    s: float,
    speed: float,
    target_speed: float | None = None,
    lane_change: bool = True,
    cls: type[IDMVehicle] = IDMVehicle,
) -> IDMVehicle:
    """Put an IDM/MOBIL vehicle on `lane_index` at longitudinal `s` and add it to the road."""
    lane = road.network.get_lane(lane_index)
    v = cls(road, lane.position(s, 0.0), lane.heading_at(s), speed)
    v.target_speed = speed if target_speed is None else target_speed
    v.enable_lane_change = lane_change
    v.randomize_behavior()
    road.vehicles.append(v)
    return v


def clear_lane(road: Road, lane_index: LaneIndex, s_from: float, s_to: float, keep=()) -> None:
    """Remove vehicles whose centre lies on `lane_index` between `s_from` and `s_to` [m].

    The range is clipped to the lane itself (lane coordinates extrapolate past its ends).
    """
    lane = road.network.get_lane(lane_index)
    s_from, s_to = max(s_from, 0.0), min(s_to, lane.length)
    kept = []
    for v in road.vehicles:
        s, lat = lane.local_coordinates(v.position)
        inside = s_from <= s <= s_to and abs(lat) < 0.5 * lane.width_at(s)
        if v in keep or not inside:
            kept.append(v)
    road.vehicles[:] = kept


class Event:
    """Base class: one scripted situation of a scenario (see the module docstring)."""

    name = "event"
    rare = True

    def __init__(self) -> None:
        self.triggered = False
        self.trigger_time_s: float | None = None
        self.actors: list = []  # road objects this event owns (never despawned)

    def setup(self, scn) -> None:
        """Spawn the event's objects (once, at reset)."""

    def after_act(self, scn) -> None:
        """Override actions chosen by the vehicles' own controllers this step."""

    def after_step(self, scn) -> None:
        """Evaluate triggers once the step's dynamics are integrated."""

    def params(self) -> dict[str, Any]:
        """The drawn parameters (for logs and tests)."""
        return {}

    def _trigger(self, scn) -> None:
        self.triggered = True
        self.trigger_time_s = float(scn.time_s)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.params()})"


class StalledVehicle(Event):
    """A car stands still in the ego's lane `distance_m` ahead (bumper to bumper) from t = 0.

    Survivable: at 25 m/s a stop at 8 m/s2 needs 39 m, and a free neighbour lane lets a driver
    pass; families draw distance_m >= 60 m. A driver that keeps lane and speed hits it.
    """

    name = "stalled_vehicle"

    def __init__(self, distance_m: float, lateral_m: float = 0.0):
        super().__init__()
        self.distance_m = float(distance_m)
        self.lateral_m = float(lateral_m)
        self.vehicle: StoppedVehicle | None = None

    def setup(self, scn) -> None:
        road, ego, lane_index = scn.road, scn.ego, scn.ego_lane
        lane = road.network.get_lane(lane_index)
        s = lane_s(lane, ego.position) + self.distance_m + 0.5 * (ego.LENGTH + CAR_LENGTH)
        clear_lane(road, lane_index, lane_s(lane, ego.position) + 1.0, s + 15.0, keep=(ego,))
        self.vehicle = StoppedVehicle(
            road, lane.position(s, self.lateral_m), lane.heading_at(s), 0.0
        )
        road.vehicles.append(self.vehicle)
        self.actors = [self.vehicle]
        self.triggered, self.trigger_time_s = True, 0.0

    def after_act(self, scn) -> None:
        if self.vehicle is not None and not self.vehicle.crashed:
            self.vehicle.speed = 0.0

    def params(self) -> dict[str, Any]:
        return {"distance_m": self.distance_m, "lateral_m": self.lateral_m}


class Accident(Event):
    """A wreck of car-sized static obstacles across two adjacent lanes, `distance_m` ahead.

    `lanes` are the two blocked lane ids of the ego's road (one of them is the ego's lane); one
    wreck sits in each, rotated, and a third lies across the boundary between them so no gap is
    wide enough for a car. The road must have a free lane beside the pair.
    """

    name = "accident"

    def __init__(
        self,
        distance_m: float,
        lanes: tuple[int, int],
        headings: tuple[float, float, float],
        offsets_m: tuple[float, float, float],
    ):
        super().__init__()
        if abs(lanes[0] - lanes[1]) != 1:
            raise ValueError(f"Accident lanes must be adjacent, got {lanes}")
        self.distance_m = float(distance_m)
        self.lanes = (int(min(lanes)), int(max(lanes)))
        self.headings = tuple(float(h) for h in headings)
        self.offsets_m = tuple(float(o) for o in offsets_m)  # longitudinal jitter per wreck
        self.obstacles: list[StaticObstacle] = []

    def setup(self, scn) -> None:
        road, ego, ego_lane = scn.road, scn.ego, scn.ego_lane
        _from, _to, _ = ego_lane
        lane_a = road.network.get_lane((_from, _to, self.lanes[0]))
        lane_b = road.network.get_lane((_from, _to, self.lanes[1]))
        s0 = lane_s(lane_a, ego.position) + self.distance_m + 0.5 * ego.LENGTH + 2.5
        width = lane_a.width_at(s0)
        # Each lane's wreck leans toward the shared boundary (keeps the free lanes clear).
        placements = [
            (lane_a, s0 + self.offsets_m[0], +0.15 * width),
            (lane_b, s0 + self.offsets_m[1], -0.15 * width),
            (lane_a, s0 + 6.0 + self.offsets_m[2], +0.5 * width),  # across the boundary
        ]
        for (lane, s, lat), dh in zip(placements, self.headings, strict=True):
            ob = StaticObstacle(road, lane.position(s, lat), lane.heading_at(s) + dh)
            road.objects.append(ob)
            self.obstacles.append(ob)
        s_ego = lane_s(lane_a, ego.position)
        for lid in self.lanes:
            clear_lane(road, (_from, _to, lid), s_ego + 1.0, s0 + 20.0, keep=(ego,))
        self.actors = list(self.obstacles)
        self.triggered, self.trigger_time_s = True, 0.0

    def params(self) -> dict[str, Any]:
        return {
            "distance_m": self.distance_m,
            "lanes": self.lanes,
            "headings": self.headings,
            "offsets_m": self.offsets_m,
        }


class HardBrake(Event):
    """The ego's lead brakes at `decel_mps2` (6 to 9 m/s2) at `trigger_time_s`.

    The lead is spawned `gap_m` ahead (bumper to bumper) at the ego's speed and holds that speed
    until the trigger; it then brakes at exactly the drawn rate down to `min_speed_mps`, holds
    it `hold_s`, and drives on as an IDM vehicle. No vehicle follows the ego closely (the ego's
    own braking must not be punished by a rear-end collision it cannot avoid).
    """

    name = "hard_brake"

    def __init__(
        self,
        gap_m: float,
        decel_mps2: float,
        trigger_time_s: float,
        min_speed_mps: float = 0.0,
        hold_s: float = 2.0,
    ):
        super().__init__()
        self.gap_m = float(gap_m)
        self.decel_mps2 = float(decel_mps2)
        self.trigger_at_s = float(trigger_time_s)
        self.min_speed_mps = float(min_speed_mps)
        self.hold_s = float(hold_s)
        self.lead: IDMVehicle | None = None
        self._hold_until: float | None = None
        self._done = False

    def setup(self, scn) -> None:
        road, ego, lane_index = scn.road, scn.ego, scn.ego_lane
        lane = road.network.get_lane(lane_index)
        s_ego = lane_s(lane, ego.position)
        s = s_ego + self.gap_m + 0.5 * (ego.LENGTH + CAR_LENGTH)
        clear_lane(road, lane_index, s_ego - 45.0, s + 90.0, keep=(ego,))
        self.lead = spawn_idm(road, lane_index, s, ego.speed, ego.speed, lane_change=False)
        self.actors = [self.lead]

    def after_act(self, scn) -> None:
        lead = self.lead
        if lead is None or lead.crashed or self._done:
            return
        if not self.triggered:
            lead.action["acceleration"] = 0.0  # hold the speed the ego had at t = 0
            return
        if self._hold_until is None:
            if lead.speed - self.decel_mps2 * DT > self.min_speed_mps:
                lead.action["acceleration"] = -self.decel_mps2
            else:  # land exactly on the floor speed
                lead.action["acceleration"] = (self.min_speed_mps - lead.speed) / DT
                self._hold_until = scn.time_s + DT + self.hold_s
        elif scn.time_s < self._hold_until:
            lead.action["acceleration"] = (self.min_speed_mps - lead.speed) / DT
        else:
            self._done = True  # back to its own IDM control
            lead.target_speed = max(lead.target_speed, 10.0)

    def after_step(self, scn) -> None:
        if not self.triggered and scn.time_s >= self.trigger_at_s - 1e-9:
            self._trigger(scn)

    def params(self) -> dict[str, Any]:
        return {
            "gap_m": self.gap_m,
            "decel_mps2": self.decel_mps2,
            "trigger_time_s": self.trigger_at_s,
            "min_speed_mps": self.min_speed_mps,
            "hold_s": self.hold_s,
        }


class CutIn(Event):
    """A car in the lane beside the ego cuts in once the gap to the ego falls to `gap_m`.

    Before the trigger the cutter drives `dv_mps` slower than the ego (tracking the ego's speed,
    so the ego always closes in at `dv_mps`); when the bumper gap (cutter's rear to the ego's
    front) is <= `gap_m` it steers into the ego's lane with no regard for the ego, and once it is
    in, brakes at `brake_mps2` for `brake_s`, then drives on as IDM, still slower than the ego
    was. A driver that keeps lane and speed runs into it; braking at 8 m/s2 leaves room.
    """

    name = "cut_in"

    def __init__(
        self,
        side: int,
        gap_m: float,
        dv_mps: float,
        lead_time_s: float,
        brake_mps2: float = 2.0,
        brake_s: float = 1.0,
    ):
        super().__init__()
        if side not in (-1, 1):
            raise ValueError(f"CutIn side must be -1 (left) or +1 (right), got {side}")
        self.side = int(side)
        self.gap_m = float(gap_m)
        self.dv_mps = float(dv_mps)
        self.lead_time_s = float(lead_time_s)
        self.brake_mps2 = float(brake_mps2)
        self.brake_s = float(brake_s)
        self.cutter: IDMVehicle | None = None
        self.target_lane: LaneIndex | None = None  # the ego's lane when it cut in
        self.entered_time_s: float | None = None
        self.gap_at_entry_m: float | None = None
        self._brake_until: float | None = None

    def setup(self, scn) -> None:
        road, ego, ego_lane = scn.road, scn.ego, scn.ego_lane
        _from, _to, lid = ego_lane
        side_lane = (_from, _to, lid + self.side)
        lane = road.network.get_lane(side_lane)
        s_ego = lane_s(lane, ego.position)
        speed = max(ego.speed - self.dv_mps, 3.0)
        # bumper gap at spawn: the trigger gap plus what the ego closes during lead_time_s
        gap0 = self.gap_m + self.dv_mps * self.lead_time_s
        s = s_ego + gap0 + 0.5 * (ego.LENGTH + CAR_LENGTH)
        clear_lane(road, side_lane, s_ego - 20.0, s + 40.0, keep=(ego,))
        clear_lane(road, ego_lane, s_ego - 45.0, s + 60.0, keep=(ego,))
        self.cutter = spawn_idm(road, side_lane, s, speed, speed, lane_change=False)
        self.actors = [self.cutter]

    def after_act(self, scn) -> None:
        c = self.cutter
        if c is None or c.crashed:
            return
        if not self.triggered:
            want = max(scn.ego.speed - self.dv_mps, 3.0)
            c.action["acceleration"] = float(np.clip(LANE_CHANGE_KP * (want - c.speed), -3, 2))
        elif self.entered_time_s is None:
            c.action["acceleration"] = 0.0  # commits: no yielding, no braking for the ego
        elif self._brake_until is not None and scn.time_s < self._brake_until:
            c.action["acceleration"] = -self.brake_mps2

    def after_step(self, scn) -> None:
        c, ego = self.cutter, scn.ego
        if c is None:
            return
        if not self.triggered:
            lane = ego.lane_index  # the ego's lane now (it may have changed lane meanwhile)
            beside = lane[:2] == c.lane_index[:2] and abs(lane[2] - c.lane_index[2]) == 1
            if beside and bumper_gap(scn.road, lane, ego, c) <= self.gap_m:
                self._trigger(scn)
                self.target_lane = lane
                c.target_lane_index = lane
                c.target_speed = max(c.speed, 3.0)
        elif self.entered_time_s is None and c.lane_index == self.target_lane:
            self.entered_time_s = float(scn.time_s)
            self.gap_at_entry_m = bumper_gap(scn.road, self.target_lane, ego, c)
            self._brake_until = scn.time_s + self.brake_s

    def params(self) -> dict[str, Any]:
        return {
            "side": self.side,
            "gap_m": self.gap_m,
            "dv_mps": self.dv_mps,
            "lead_time_s": self.lead_time_s,
            "brake_mps2": self.brake_mps2,
            "brake_s": self.brake_s,
        }


class AggressiveMerge(Event):
    """On the merge map, a ramp car that will not yield merges just in front of the ego.

    The merger is placed on the ramp so that, at constant speeds, it reaches the merge section
    `gap_m` ahead of the ego (bumper to bumper) at the ego's speed. It holds that speed (it does
    not slow down to merge behind), steers into the ego's lane as soon as it is `trigger_s_m`
    into the merge section, whatever the gap, then brakes at `brake_mps2` for `brake_s`.
    """

    name = "aggressive_merge"

    def __init__(
        self,
        gap_m: float,
        trigger_s_m: float,
        brake_mps2: float = 3.0,
        brake_s: float = 1.5,
        ramp_lane: LaneIndex = ("j", "k", 0),
        merge_lane: LaneIndex = ("b", "c", 2),
        target_lane: LaneIndex = ("b", "c", 1),
    ):
        super().__init__()
        self.gap_m = float(gap_m)
        self.trigger_s_m = float(trigger_s_m)
        self.brake_mps2 = float(brake_mps2)
        self.brake_s = float(brake_s)
        self.ramp_lane = ramp_lane
        self.merge_lane = merge_lane
        self.target_lane = target_lane
        self.merger: IDMVehicle | None = None
        self.entered_time_s: float | None = None
        self.gap_at_entry_m: float | None = None
        self._brake_until: float | None = None

    def setup(self, scn) -> None:
        road, ego = scn.road, scn.ego
        ramp = road.network.get_lane(self.ramp_lane)
        # Equal speeds keep the offset: start gap_m (bumper to bumper) ahead of the ego, in x.
        ahead = self.gap_m + 0.5 * (ego.LENGTH + CAR_LENGTH)
        s = lane_s(ramp, np.array([ego.position[0] + ahead, ramp.position(0.0, 0.0)[1]]))
        self.merger = spawn_idm(road, self.ramp_lane, s, ego.speed, ego.speed, lane_change=False)
        self.merger.plan_route_to(self.merge_lane[1])
        self.actors = [self.merger]

    def after_act(self, scn) -> None:
        m = self.merger
        if m is None or m.crashed:
            return
        if self.entered_time_s is None:
            m.action["acceleration"] = 0.0  # does not slow down to let the ego pass
        elif self._brake_until is not None and scn.time_s < self._brake_until:
            m.action["acceleration"] = -self.brake_mps2

    def after_step(self, scn) -> None:
        m = self.merger
        if m is None:
            return
        net = scn.road.network
        if not self.triggered:
            if m.lane_index == self.merge_lane:
                s = lane_s(net.get_lane(self.merge_lane), m.position)
                if s >= self.trigger_s_m:
                    self._trigger(scn)
                    m.target_lane_index = self.target_lane
        elif self.entered_time_s is None and m.lane_index == self.target_lane:
            self.entered_time_s = float(scn.time_s)
            self.gap_at_entry_m = bumper_gap(scn.road, self.target_lane, scn.ego, m)
            self._brake_until = scn.time_s + self.brake_s

    def params(self) -> dict[str, Any]:
        return {
            "gap_m": self.gap_m,
            "trigger_s_m": self.trigger_s_m,
            "brake_mps2": self.brake_mps2,
            "brake_s": self.brake_s,
        }


class TrafficWave(Event):
    """Stop-and-go: the front vehicle of each lane follows a sinusoidal target speed.

    Not rare (the `dense` family uses it). The target changes at most amp * 2 pi / period m/s2,
    so the pacers themselves brake gently; IDM followers amplify it into stop-and-go waves.
    """

    name = "traffic_wave"
    rare = False

    def __init__(
        self,
        pacers: list[IDMVehicle],
        mean_mps: float,
        amp_mps: float,
        period_s: float,
        phases: list[float],
    ):
        super().__init__()
        self.pacers = list(pacers)
        self.mean_mps = float(mean_mps)
        self.amp_mps = float(amp_mps)
        self.period_s = float(period_s)
        self.phases = [float(p) for p in phases]
        self.actors = list(pacers)

    def setup(self, scn) -> None:
        self.triggered, self.trigger_time_s = True, 0.0
        self.after_step(scn)

    def after_step(self, scn) -> None:
        w = 2.0 * math.pi / self.period_s
        for v, ph in zip(self.pacers, self.phases, strict=True):
            v.target_speed = max(self.mean_mps + self.amp_mps * math.sin(w * scn.time_s + ph), 0.5)

    def params(self) -> dict[str, Any]:
        return {"mean_mps": self.mean_mps, "amp_mps": self.amp_mps, "period_s": self.period_s}
