"""A tiny stand-in for ``caps_rl.sim.scenarios.Scenario`` on a straight highway-env road (test helper).

It has the Scenario surface the evaluation uses (reset/step/status/ego/others/road/route/...), so
the closed-loop plumbing and the drivers are tested fast and without the real scenario suite.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

DT = 0.1  # [s]
LANE_WIDTH = 4.0  # [m] highway-env StraightLane.DEFAULT_WIDTH


@dataclass(frozen=True)
class FakeSpec:
    family: str = "straight"
    seed: int = 0


class StraightScenario:
    """3-lane straight road; the ego starts in lane ``ego_lane`` at x=0.

    ``objects``: list of (kind, x, lane, speed) with kind "vehicle" (constant speed) or "obstacle".
    """

    ACCEL_RANGE = (-8.0, 4.0)  # [m/s2]
    STEER_RANGE = (-math.pi / 6, math.pi / 6)  # [rad]

    def __init__(
        self,
        spec=FakeSpec(),
        objects=(),
        ego_speed=20.0,
        ego_lane=1,
        lanes=3,
        route_length_m=100.0,
        time_limit_s=8.0,
        speed_limit=25.0,
    ):
        self.spec = spec
        self._objects = list(objects)
        self._ego_speed = ego_speed
        self._ego_lane = ego_lane
        self._lanes = lanes
        self.route_length_m = route_length_m
        self.time_limit_s = time_limit_s
        self._speed_limit = speed_limit
        self.env = None
        self.reset()

    def reset(self) -> None:
        net = RoadNetwork.straight_road_network(
            lanes=self._lanes, length=1000.0, speed_limit=self._speed_limit
        )
        self.road = Road(network=net, np_random=np.random.RandomState(self.spec.seed))
        lane_y = LANE_WIDTH * self._ego_lane
        self.ego = Vehicle(self.road, [0.0, lane_y], heading=0.0, speed=self._ego_speed)
        self.ego.action = {"acceleration": 0.0, "steering": 0.0}
        self.road.vehicles.append(self.ego)
        for kind, x, lane, speed in self._objects:
            pos = [float(x), LANE_WIDTH * lane]
            if kind == "vehicle":
                v = Vehicle(self.road, pos, heading=0.0, speed=speed)
                v.action = {"acceleration": 0.0, "steering": 0.0}
                self.road.vehicles.append(v)
            else:
                self.road.objects.append(Obstacle(self.road, pos))
        self.route = [("0", "1", self._ego_lane)]
        self.route_polyline = np.array([[0.0, lane_y], [self.route_length_m, lane_y]])
        self.time_s = 0.0

    @property
    def others(self):
        return [v for v in self.road.vehicles if v is not self.ego] + list(self.road.objects)

    def speed_limit_mps(self, lane_index) -> float:
        return float(self.road.network.get_lane(lane_index).speed_limit)

    def progress_m(self) -> float:
        return float(self.ego.position[0])

    def step(self, accel: float, steer: float) -> None:
        self.ego.act({"acceleration": float(accel), "steering": float(steer)})
        self.road.step(DT)
        self.time_s = round(self.time_s + DT, 10)

    def status(self) -> dict:
        crashed = self.ego.crashed
        static = crashed and any(getattr(o, "crashed", False) for o in self.road.objects)
        vehicle = crashed and any(v.crashed for v in self.road.vehicles if v is not self.ego)
        completed = self.progress_m() >= self.route_length_m
        offroad = not self.ego.on_road
        timeout = not completed and self.time_s >= self.time_limit_s - 1e-9
        return {
            "completed": completed,
            "collided_vehicle": vehicle,
            "collided_static": static,
            "offroad": offroad,
            "timeout": timeout,
            "done": completed or crashed or timeout,
        }


def straight(**kw):
    """Scenario factory ``spec -> StraightScenario(spec, **kw)``, the shape run_episode expects."""
    return lambda spec: StraightScenario(spec, **kw)
