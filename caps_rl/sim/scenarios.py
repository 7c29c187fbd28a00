"""caps-bench: short highway-env scenarios with a route, a goal and a time limit.

A scenario is `ScenarioSpec(family, seed)`; `Scenario(spec)` is one live episode. The seed fixes
everything: the highway-env RNG (`env.np_random`, also the road's vehicle RNG) and the scenario's
own `np.random.Generator` are both derived from `(family id, seed)`, so the same spec replays bit
for bit, also when families interleave in one process.

Why our own stepping: `Scenario.step` does exactly what highway-env's `_simulate` does for one
frame (ego action, `road.act()`, `road.step(dt)`) plus the events, and skips the observation,
reward and termination work of `env.step` we do not need (merge and roundabout rewards crash on
continuous actions anyway; ours are overridden to 0). The env stays a real highway-env
`AbstractEnv` (`scenario.env`) on highway-env's own maps, so rendering and the road API work.

highway-env facts handled here (DESIGN section 4):
- `IntersectionEnv` overwrites `IDMVehicle` class attributes. Intersection traffic here is
  `IntersectionIDMVehicle`, a subclass with those values, and every reset/step runs with the
  `IDMVehicle` defaults pinned and whatever was there restored afterwards (`_pinned_idm`).
- IDM can reverse when closer than its jam distance: no vehicle's braking makes its speed
  negative (the ego's included: a brake is not a reverse gear).
- No persistent agent ids: every road object gets one (`agent_id`), ego = 0.
- Obstacles are 2 x 2 m and give NaN Kinematics rows: events use `events.StaticObstacle`.
- Traffic-traffic collisions are off (`check_collisions`, as highway-fast-v0 does): highway-env's
  junction traffic crashes into itself and blocks the route. The ego collides with everything.
- Junction traffic (`PathIDMVehicle`, `RoundaboutIDMVehicle`) measures its gap along its path,
  does not deadlock with crossing cars, and gives way when entering the roundabout.
- `Vehicle.predict_trajectory_constant_speed` deep-copies the whole road; the ego class
  overrides it (the intersection's regulation calls it for every pair of vehicles).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from highway_env import utils
from highway_env.envs.exit_env import ExitEnv
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.envs.roundabout_env import RoundaboutEnv
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject

from caps_rl.sim import events as ev
from caps_rl.sim import neighbours

# ----------------------------------------------------------------------------- constants
COMMON_FAMILIES = ("cruise", "dense")
MEDIUM_FAMILIES = ("merge", "exit", "roundabout", "intersection")
RARE_FAMILIES = ("stalled_vehicle", "accident", "hard_brake", "cut_in", "aggressive_merge")
FAMILIES = COMMON_FAMILIES + MEDIUM_FAMILIES + RARE_FAMILIES  # family id = FAMILIES.index(name)
SUITES = ("bench220", "quick", "val", "train_mix")

DT = 0.1  # [s] control = simulation step (simulation_frequency = policy_frequency = 10 Hz)
ACCEL_RANGE = (-8.0, 4.0)  # [m/s2] ContinuousAction acceleration range (wider braking)
STEER_MAX = 0.6  # [rad] narrowed from pi/4; the intersection's 9 m right turn needs ~0.52 rad
STEER_RANGE = (-STEER_MAX, STEER_MAX)  # [rad]
GOAL_TOLERANCE_M = 2.0  # [m] route counts as completed within this of its end
ROUTE_SPACING_M = 1.0  # [m] spacing of route_polyline points
ON_ROUTE_LATERAL_M = 2.5  # [m] off the route's roads, progress only counts this close to it
ROUTE_DRIVABLE_M = 1.5  # [m] this close to the route centre line is never off-road
DESPAWN_BEHIND_M = 80.0  # [m] traffic this far behind the ego is removed (cost ~ O(n^2))
DESPAWN_RADIUS_M = 350.0  # [m] ... or this far away in any direction
BENCH_SEED0 = 1_000_000  # bench220 / quick seeds: >= this; train_mix seeds: below it
BENCH_SEEDS_PER_FAMILY = 20
QUICK_SEED_OFFSETS = (0, 5, 10, 15)  # quick = these 4 bench220 seeds of every family
VAL_SEED0 = 2_000_000  # val seeds: >= this, above bench220's and below nothing training draws
VAL_SEEDS_PER_FAMILY = 10
TRAIN_SEED_MAX = BENCH_SEED0
# Natural training mix (episode shares): 92 % common + medium, 8 % rare.
TRAIN_MIX_WEIGHTS = {
    "cruise": 0.25,
    "dense": 0.17,
    "merge": 0.13,
    "exit": 0.13,
    "roundabout": 0.12,
    "intersection": 0.12,
    **{name: 0.08 / len(RARE_FAMILIES) for name in RARE_FAMILIES},
}

# highway-env 1.12 IDMVehicle defaults, pinned around our reset/step (IntersectionEnv leaks).
_IDM_DEFAULTS = {
    "DISTANCE_WANTED": 5.0 + 5.0,  # [m] 5 m + ControlledVehicle.LENGTH
    "COMFORT_ACC_MAX": 3.0,  # [m/s2]
    "COMFORT_ACC_MIN": -5.0,  # [m/s2]
    "TIME_WANTED": 1.5,  # [s]
    "ACC_MAX": 6.0,  # [m/s2]
    "DELTA": 4.0,
}


@contextlib.contextmanager
def _pinned_idm() -> Iterator[None]:
    """Run with IDMVehicle's class attributes at highway-env's defaults; restore after."""
    saved = {k: IDMVehicle.__dict__[k] for k in _IDM_DEFAULTS}
    for k, val in _IDM_DEFAULTS.items():
        setattr(IDMVehicle, k, val)
    try:
        yield
    finally:
        for k, val in saved.items():
            setattr(IDMVehicle, k, val)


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


class EgoVehicle(Vehicle):
    """The controlled vehicle: highway-env's kinematic bicycle, driven through ContinuousAction.

    `target_speed` is what traffic (MOBIL, IDM) assumes the ego wants. Constant-speed prediction
    is analytic here (highway-env's deep-copies the whole road per call).
    """

    def __init__(self, road, position, heading=0.0, speed=0.0):
        super().__init__(road, position, heading, speed)
        self.target_speed = float(speed)

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        beta = math.atan(0.5 * math.tan(float(self.action.get("steering", 0.0))))
        yaw_rate = self.speed * math.sin(beta) / (self.LENGTH / 2)
        x, y, h = float(self.position[0]), float(self.position[1]), float(self.heading)
        positions, headings, t_prev = [], [], 0.0
        for t in np.asarray(times, dtype=float):
            dt = t - t_prev
            x += self.speed * math.cos(h + beta) * dt
            y += self.speed * math.sin(h + beta) * dt
            h += yaw_rate * dt
            positions.append(np.array([x, y]))
            headings.append(h)
            t_prev = t
        return positions, headings


class _ClosestLane:
    """Vectorised `RoadNetwork.get_closest_lane_index` for one network (same distance).

    highway-env loops in Python over every lane for every vehicle at every step (45 % of a
    roundabout step: 32 lanes). Same weighted distance (|lateral| + distance past the ends +
    |heading error|) and the same first-minimum rule; only straight, sine and circular lanes.
    """

    def __init__(self, network) -> None:
        items = list(network.lanes_dict().items())  # the order highway-env's loop visits
        self.indexes = [k for k, _ in items]
        lanes = [lane for _, lane in items]
        n = len(lanes)
        self.start, self.dirv, self.latv = np.zeros((n, 2)), np.zeros((n, 2)), np.zeros((n, 2))
        self.h0, self.length = np.zeros(n), np.array([float(lane.length) for lane in lanes])
        self.amp, self.puls, self.phase = np.zeros(n), np.zeros(n), np.zeros(n)
        self.center, self.radius = np.zeros((n, 2)), np.ones(n)
        self.sp, self.cdir = np.zeros(n), np.ones(n)
        self.circ = np.zeros(n, dtype=bool)
        for i, lane in enumerate(lanes):
            if isinstance(lane, CircularLane):
                self.circ[i] = True
                self.center[i], self.radius[i] = lane.center, lane.radius
                self.sp[i], self.cdir[i] = lane.start_phase, lane.direction
            else:  # StraightLane or SineLane
                self.start[i], self.dirv[i], self.latv[i] = (
                    lane.start,
                    lane.direction,
                    lane.direction_lateral,
                )
                self.h0[i] = lane.heading
                if isinstance(lane, SineLane):
                    self.amp[i], self.puls[i], self.phase[i] = (
                        lane.amplitude,
                        lane.pulsation,
                        lane.phase,
                    )

    @staticmethod
    def supports(network) -> bool:
        return all(
            type(lane) in (StraightLane, SineLane, CircularLane) for lane in network.lanes_list()
        )

    def __call__(self, position, heading: float | None = None) -> LaneIndex:
        px, py = float(position[0]), float(position[1])
        dx, dy = px - self.start[:, 0], py - self.start[:, 1]
        s = dx * self.dirv[:, 0] + dy * self.dirv[:, 1]
        r = dx * self.latv[:, 0] + dy * self.latv[:, 1]
        wave = self.puls * s + self.phase
        r = r - self.amp * np.sin(wave)
        h = self.h0 + np.arctan(self.amp * self.puls * np.cos(wave))
        if self.circ.any():
            c = self.circ
            cx, cy = px - self.center[c, 0], py - self.center[c, 1]
            sp, cd, rad = self.sp[c], self.cdir[c], self.radius[c]
            phi = sp + _wrap(np.arctan2(cy, cx) - sp)
            s[c] = cd * (phi - sp) * rad
            r[c] = cd * (rad - np.sqrt(cx * cx + cy * cy))
            h[c] = (cd * s[c] / rad + sp) + np.pi / 2 * cd
        dist = np.abs(r) + np.maximum(s - self.length, 0.0) + np.maximum(-s, 0.0)
        if heading is not None:
            dist = dist + np.abs(_wrap(heading - h))
        return self.indexes[int(np.argmin(dist))]


def _wrap(x):
    return ((x + np.pi) % (2 * np.pi)) - np.pi


def _accelerate(network) -> None:
    """Swap in the vectorised closest-lane search on this network instance (not the class)."""
    if _ClosestLane.supports(network):
        network.get_closest_lane_index = _ClosestLane(network)


# ----------------------------------------------------------------------------- specs
@dataclass(frozen=True)
class ScenarioSpec:
    """A scenario: (family, seed). The seed fixes everything."""

    family: str
    seed: int

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"unknown scenario family {self.family!r}; valid: {list(FAMILIES)}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ValueError(f"scenario seed must be an int, got {self.seed!r}")
        if self.seed < 0:
            raise ValueError(f"scenario seed must be >= 0, got {self.seed}")
        object.__setattr__(self, "seed", int(self.seed))

    @property
    def family_id(self) -> int:
        return FAMILIES.index(self.family)

    @property
    def rare(self) -> bool:
        return self.family in RARE_FAMILIES


def bench220() -> list[ScenarioSpec]:
    """11 families x 20 seeds (>= BENCH_SEED0, disjoint from training), family-major order."""
    return [
        ScenarioSpec(f, BENCH_SEED0 + i) for f in FAMILIES for i in range(BENCH_SEEDS_PER_FAMILY)
    ]


def quick() -> list[ScenarioSpec]:
    """A fixed 44-scenario subset of bench220: 4 seeds of every family."""
    return [ScenarioSpec(f, BENCH_SEED0 + i) for f in FAMILIES for i in QUICK_SEED_OFFSETS]


def val() -> list[ScenarioSpec]:
    """The validation suite: 11 families x 10 seeds (>= VAL_SEED0), disjoint from bench220, quick
    and train_mix. Every choice (hyper-parameters, budgets, learning curves) is made on it; bench220
    is for the final tables only (quick is a subset of bench220: never a basis for a decision)."""
    return [ScenarioSpec(f, VAL_SEED0 + i) for f in FAMILIES for i in range(VAL_SEEDS_PER_FAMILY)]


def train_mix(n_episodes: int, seed: int = 0) -> list[ScenarioSpec]:
    """The natural, imbalanced training distribution (TRAIN_MIX_WEIGHTS: ~8 % rare episodes).

    Family counts are the largest-remainder rounding of n_episodes x weight (so 200 episodes hold
    exactly 16 rare ones), shuffled; seeds are distinct draws below BENCH_SEED0.
    """
    if isinstance(n_episodes, bool) or not isinstance(n_episodes, int | np.integer):
        raise ValueError(f"train_mix n_episodes must be an int, got {n_episodes!r}")
    if n_episodes <= 0:
        raise ValueError(f"train_mix n_episodes must be > 0, got {n_episodes}")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"train_mix seed must be an int >= 0, got {seed!r}")
    rng = np.random.default_rng(np.random.SeedSequence([7, int(seed)]))
    w = np.array([TRAIN_MIX_WEIGHTS[f] for f in FAMILIES])
    exact = n_episodes * w / w.sum()
    counts = np.floor(exact).astype(int)
    rest = n_episodes - counts.sum()
    counts[np.argsort(-(exact - counts), kind="stable")[:rest]] += 1
    families = np.repeat(np.arange(len(FAMILIES)), counts)
    rng.shuffle(families)
    seeds = rng.choice(TRAIN_SEED_MAX, size=n_episodes, replace=False)
    return [ScenarioSpec(FAMILIES[f], int(s)) for f, s in zip(families, seeds, strict=True)]


def suite(name: str, n_episodes: int | None = None, seed: int = 0) -> list[ScenarioSpec]:
    """A named list of scenarios: "bench220", "quick", "val", or "train_mix" (needs n_episodes)."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; valid: {list(SUITES)}")
    if name == "train_mix":
        if n_episodes is None:
            raise ValueError("suite 'train_mix' needs n_episodes (an int > 0)")
        return train_mix(n_episodes, seed)
    if n_episodes is not None:
        raise ValueError(f"suite {name!r} is fixed; n_episodes only applies to 'train_mix'")
    return {"bench220": bench220, "quick": quick, "val": val}[name]()


# ----------------------------------------------------------------------------- env glue
class _CapsEnvMixin:
    """Plugs a Scenario's builder into highway-env's reset; no reward, never terminal."""

    def __init__(self, builder: Callable[[Any], None], config: dict, render_mode=None):
        self._caps_builder = builder
        super().__init__(config=config, render_mode=render_mode)

    def _reset(self) -> None:
        self._caps_builder(self)

    def _reward(self, action) -> float:
        return 0.0

    def _rewards(self, action) -> dict[str, float]:
        return {}

    def _is_terminated(self) -> bool:
        return False

    def _is_truncated(self) -> bool:
        return False

    def _info(self, obs, action=None) -> dict:
        return {"speed": self.vehicle.speed, "crashed": self.vehicle.crashed}


class _HighwayEnv(_CapsEnvMixin, HighwayEnv):
    def _make_road(self) -> None:
        self._create_road()


class _MergeEnv(_CapsEnvMixin, MergeEnv):
    pass


class _ExitEnv(_CapsEnvMixin, ExitEnv):
    def _make_road(self) -> None:
        self._create_road()


class _RoundaboutEnv(_CapsEnvMixin, RoundaboutEnv):
    pass


class _IntersectionEnv(_CapsEnvMixin, IntersectionEnv):
    def step(self, action):  # IntersectionEnv.step spawns with its own rules; Scenario does it
        return super(IntersectionEnv, self).step(action)


def _base_config(time_limit_s: float) -> dict:
    return {
        # A small Kinematics observation: only reset computes it (Scenario.step skips it).
        "observation": {
            "type": "Kinematics",
            "vehicles_count": 5,
            "features": ["presence", "x", "y", "vx", "vy"],
            "absolute": False,
        },
        "action": {
            "type": "ContinuousAction",
            "acceleration_range": ACCEL_RANGE,
            "steering_range": STEER_RANGE,
            "clip": True,
        },
        "simulation_frequency": 10,
        "policy_frequency": 10,
        "duration": time_limit_s,
        "offroad_terminal": False,
        "vehicles_count": 0,
        "controlled_vehicles": 1,
        "show_trajectories": False,
        "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle",
    }


# ----------------------------------------------------------------------------- layout
@dataclass
class _Layout:
    """What a family builder returns: where the ego is, where it must go, and its events."""

    route: list[LaneIndex]
    start_s: float  # ego's longitudinal position on route[0] [m]
    goal_s: float  # goal's longitudinal position on route[-1] [m]
    events: list[ev.Event] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class _Family:
    env_cls: type
    time_limit_s: float
    build: Callable[[Scenario, Road, np.random.Generator], _Layout]
    config: dict = field(default_factory=dict)
    despawn: bool = True


# ----------------------------------------------------------------------------- scenario
class Scenario:
    """One live episode of a caps-bench scenario; all state for it.

    Attributes: `spec`, `env` (unwrapped highway-env AbstractEnv), `road`, `ego`, `route`
    (lane sequence the ego must follow), `route_polyline` [K, 2] world xy from the ego's start
    to the goal at ROUTE_SPACING_M, `route_length_m`, `goal` [2], `time_s`, `time_limit_s`,
    `events` (scripted situations, see events.py), `ego_lane` (the ego's lane at t = 0).
    """

    ACCEL_RANGE = ACCEL_RANGE
    STEER_RANGE = STEER_RANGE
    DT = DT

    def __init__(self, spec: ScenarioSpec, render_mode: str | None = None):
        if not isinstance(spec, ScenarioSpec):
            raise ValueError(f"Scenario needs a ScenarioSpec, got {spec!r}")
        self.spec = spec
        self._family = _FAMILY_TABLE[spec.family]
        self.time_limit_s = float(self._family.time_limit_s)
        config = _base_config(self.time_limit_s)
        config.update(self._family.config)
        self._armed = False  # the env's constructor-time reset builds a road and a bare ego only
        with _pinned_idm():
            self.env = self._family.env_cls(self._build, config, render_mode=render_mode)
        self._armed = True
        self.reset()

    # -- construction ---------------------------------------------------------------------
    def _seeds(self) -> tuple[int, np.random.Generator]:
        ss = np.random.SeedSequence([self.spec.family_id, self.spec.seed])
        env_ss, own_ss = ss.spawn(2)
        return int(env_ss.generate_state(1)[0]), np.random.default_rng(own_ss)

    def _build(self, env) -> None:
        env._make_road()
        road = env.road
        _accelerate(road.network)
        neighbours.install(road)
        if not self._armed:
            lane_index = next(iter(road.network.lanes_dict()))
            lane = road.network.get_lane(lane_index)
            env.vehicle = EgoVehicle(road, lane.position(1.0, 0.0), lane.heading_at(1.0), 0.0)
            road.vehicles.append(env.vehicle)
            return
        self.road, self.env = road, env
        self.layout = self._family.build(self, road, self._rng)

    def make_ego(self, lane_index: LaneIndex, s: float, speed: float) -> EgoVehicle:
        """Create the ego on a lane (family builders call this first)."""
        lane = self.road.network.get_lane(lane_index)
        ego = EgoVehicle(self.road, lane.position(s, 0.0), lane.heading_at(s), speed)
        self.road.vehicles.insert(0, ego)
        self.env.vehicle = ego
        self.ego = ego
        self.ego_lane = lane_index
        return ego

    def reset(self) -> None:
        """Build the episode from spec.seed (bit-for-bit reproducible)."""
        env_seed, self._rng = self._seeds()
        self.time_s = 0.0
        self._next_id = 0
        with _pinned_idm():
            self.env.reset(seed=env_seed)
        self.road = self.env.road
        self.ego = self.env.vehicle
        self.events: list[ev.Event] = list(self.layout.events)
        with _pinned_idm():
            for e in self.events:
                e.setup(self)
        self.route = list(self.layout.route)
        self.route_polyline = route_polyline(
            self.road, self.route, self.layout.start_s, self.layout.goal_s
        )
        seg = np.linalg.norm(np.diff(self.route_polyline, axis=0), axis=1)
        self._route_cum = np.concatenate([[0.0], np.cumsum(seg)])
        self.route_length_m = float(self._route_cum[-1])
        self.goal = self.route_polyline[-1].copy()
        self._route_roads = {li[:2] for li in self.route}
        self._keep = {id(a) for e in self.events for a in e.actors}
        self._progress = 0.0
        self._progress_idx = 0
        self._route_dist = 0.0
        self._collided_vehicle = self._collided_static = False
        self._completed = False
        self.collisions: list[tuple[float, int, str]] = []  # (time_s, agent id, "vehicle"|"static")
        self._assign_ids()
        self._update_progress()
        self._status = self._compute_status()

    # -- stepping ---------------------------------------------------------------------------
    def step(self, accel: float, steer: float) -> None:
        """Advance DT = 0.1 s with the ego's (accel [m/s2], steer [rad]); applies the events."""
        env, road, ego = self.env, self.road, self.ego
        a = float(np.clip(accel, *ACCEL_RANGE))
        d = float(np.clip(steer, *STEER_RANGE))
        if not math.isfinite(a) or not math.isfinite(d):
            raise ValueError(f"Scenario.step needs finite accel/steer, got {accel!r}, {steer!r}")
        stopping = [ego] if ego.speed + a * DT <= 0.0 else []
        if stopping:  # braking stops the car, it does not reverse it
            a = -ego.speed / DT
        action = np.array(
            [utils.lmap(a, ACCEL_RANGE, (-1.0, 1.0)), utils.lmap(d, STEER_RANGE, (-1.0, 1.0))]
        )
        with _pinned_idm():
            env.time += DT
            env.action_type.act(action)
            neighbours.act(road)
            for e in self.events:
                e.after_act(self)
            for v in road.vehicles:  # no reversing for anybody
                if v is not ego and v.speed + v.action["acceleration"] * DT <= 0.0:
                    v.action["acceleration"] = -v.speed / DT
                    stopping.append(v)
            road.step(DT)
            for v in stopping:  # exactly 0, not a rounding residue of speed - speed / DT * DT
                v.speed = 0.0
            env.steps += 1
            self.time_s = env.steps * DT
            for e in self.events:
                e.after_step(self)
            self._family_step()
        self._assign_ids()
        self._check_collisions()
        self._update_progress()
        self._status = self._compute_status()

    def _family_step(self) -> None:
        if isinstance(self.env, _IntersectionEnv):
            _intersection_step(self)
        if self._family.despawn and self.env.steps % 10 == 0:
            ego, keep = self.ego, self._keep
            fwd = ego.direction
            kept = []
            for v in self.road.vehicles:
                rel = v.position - ego.position
                far = (
                    float(rel @ fwd) < -DESPAWN_BEHIND_M or float(np.hypot(*rel)) > DESPAWN_RADIUS_M
                )
                if v is ego or id(v) in keep or not far:
                    kept.append(v)
            self.road.vehicles[:] = kept

    # -- ids, collisions, progress, status ----------------------------------------------------
    def _assign_ids(self) -> None:
        for o in self.road.vehicles:
            if getattr(o, "caps_agent_id", None) is None:
                o.caps_agent_id = self._next_id
                self._next_id += 1
                # Traffic does not crash into traffic (as highway-fast-v0): a pile-up of IDM cars
                # would block the route for any driver. The ego collides with everything, and
                # traffic with static obstacles (both sides of those checks stay on).
                o.check_collisions = o is self.ego
        for o in self.road.objects:
            if getattr(o, "caps_agent_id", None) is None:
                o.caps_agent_id = self._next_id
                self._next_id += 1

    def agent_id(self, obj: RoadObject) -> int:
        """Persistent id of a road object for this episode (ego = 0)."""
        aid = getattr(obj, "caps_agent_id", None)
        if aid is None:
            raise KeyError(f"{obj!r} is not a road object of this scenario")
        return int(aid)

    @property
    def others(self) -> list[RoadObject]:
        """Every road object but the ego: vehicles, then static objects."""
        return [v for v in self.road.vehicles if v is not self.ego] + list(self.road.objects)

    def _check_collisions(self) -> None:
        ego = self.ego
        if not ego.crashed or self._collided_vehicle or self._collided_static:
            return
        best, best_d = None, math.inf
        for o in self.others:
            if not o.crashed:
                continue
            d = float(np.hypot(*(o.position - ego.position))) - 0.5 * (o.diagonal + ego.diagonal)
            if d < best_d:
                best, best_d = o, d
        static = best is not None and not isinstance(best, Vehicle)
        if static:
            self._collided_static = True
        else:
            self._collided_vehicle = True
        aid = self.agent_id(best) if best is not None else -1
        self.collisions.append((self.time_s, aid, "static" if static else "vehicle"))

    def _update_progress(self) -> None:
        pts, cum = self.route_polyline, self._route_cum
        lo = max(self._progress_idx - 10, 0)
        hi = min(self._progress_idx + 60, len(pts) - 1)
        a, b = pts[lo:hi], pts[lo + 1 : hi + 1]
        if len(a) == 0:
            return
        ab = b - a
        p = self.ego.position
        t = np.clip(
            np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-9), 0, 1
        )
        proj = a + t[:, None] * ab
        dist = np.hypot(*(proj - p).T)
        k = int(np.argmin(dist))
        self._route_dist = float(dist[k])
        on_route_road = self.ego.lane_index[:2] in self._route_roads
        if not on_route_road and dist[k] > ON_ROUTE_LATERAL_M:
            return
        self._progress_idx = lo + k
        self._progress = float(cum[lo + k] + t[k] * (cum[lo + k + 1] - cum[lo + k]))
        if (
            self._progress >= self.route_length_m - GOAL_TOLERANCE_M
            and self.ego.lane_index[:2] == self.route[-1][:2]
        ):
            self._completed = True

    def progress_m(self) -> float:
        """Arc length of the ego's projection on route_polyline [m]."""
        return self._progress

    def _offroad(self) -> bool:
        """Off every lane, and off the route's centre line (which bridges highway-env's seams,
        e.g. between the roundabout's entry lanes and its ring)."""
        ego = self.ego
        if ego.on_road or self._route_dist <= ROUTE_DRIVABLE_M:
            return False
        return not any(lane.on_lane(ego.position) for lane in self.road.network.lanes_list())

    def _compute_status(self) -> dict[str, bool]:
        completed = self._completed
        timeout = (not completed) and self.time_s >= self.time_limit_s - 1e-9
        collided = self._collided_vehicle or self._collided_static
        return {
            "completed": completed,
            "collided_vehicle": self._collided_vehicle,
            "collided_static": self._collided_static,
            "offroad": self._offroad(),
            "timeout": timeout,
            "done": completed or collided or timeout,
        }

    def status(self) -> dict[str, bool]:
        """completed, collided_vehicle, collided_static, offroad, timeout, done (bools)."""
        return dict(self._status)

    def speed_limit_mps(self, lane_index: LaneIndex) -> float:
        lane = self.road.network.get_lane(lane_index)
        return float(lane.speed_limit if lane.speed_limit is not None else 30.0)

    def render(self) -> np.ndarray | None:
        """rgb_array frame (construct with render_mode='rgb_array')."""
        return self.env.render()

    def event_params(self) -> list[dict[str, Any]]:
        return [{"name": e.name, **e.params()} for e in self.events]

    def __repr__(self) -> str:
        return f"Scenario({self.spec.family!r}, seed={self.spec.seed}, t={self.time_s:.1f}s)"


# ----------------------------------------------------------------------------- route geometry
def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def route_polyline(
    road: Road,
    route: list[LaneIndex],
    start_s: float,
    goal_s: float,
    spacing: float = ROUTE_SPACING_M,
) -> np.ndarray:
    """World xy along the route centre from `start_s` on route[0] to `goal_s` on route[-1].

    Where a lane does not start where the previous one ends (a lane change inside the route,
    highway-env's loosely joined roundabout pieces) the lateral offset is blended out smoothly
    over the next lane; the result is resampled at `spacing` [m].
    """
    net = road.network
    chunks = []
    prev_end = None
    for k, li in enumerate(route):
        lane = net.get_lane(li)
        last = k == len(route) - 1
        if prev_end is None:
            s0, lat0 = float(start_s), 0.0
        else:
            s0, lat0 = (float(c) for c in lane.local_coordinates(prev_end))
            s0 = max(s0, -10.0)
        s1 = float(goal_s) if last else lane.length
        if s1 <= s0:
            prev_end = lane.position(s1, 0.0)
            continue
        n = max(int(math.ceil((s1 - s0) / 0.5)), 1)
        s = np.linspace(s0, s1, n + 1)
        blend = min(max(12.0 * abs(lat0), 20.0), 0.8 * (s1 - s0))
        lat = lat0 * (1.0 - _smoothstep((s - s0) / max(blend, 1e-6)))
        chunks.append(np.array([lane.position(si, li_) for si, li_ in zip(s, lat, strict=True)]))
        prev_end = lane.position(s1, 0.0)
    pts = np.concatenate(chunks, axis=0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-6])
    pts = pts[keep]
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    n = max(int(math.ceil(cum[-1] / spacing)), 1)
    grid = np.linspace(0.0, cum[-1], n + 1)
    return np.stack([np.interp(grid, cum, pts[:, 0]), np.interp(grid, cum, pts[:, 1])], axis=1)


# ----------------------------------------------------------------------------- traffic helpers
def _place_traffic(
    road: Road,
    rng: np.random.Generator,
    lanes: list[LaneIndex],
    s_range: tuple[float, float],
    n: int,
    speed_range: tuple[float, float],
    occupied: list[tuple[LaneIndex, float]],
    min_gap_m: float = 12.0,
    headway_s: float = 0.8,
    lane_weights: list[float] | None = None,
    target_speed_fn: Callable[[float], float] | None = None,
    lane_change: bool = True,
    cls: type[IDMVehicle] = IDMVehicle,
    route_to: str | None = None,
) -> list[IDMVehicle]:
    """Rejection-sample `n` IDM vehicles on `lanes` in `s_range` with speed-dependent spacing.

    `occupied` lists (lane, s) already taken (the ego...); spacing is centre to centre
    >= car length + min_gap + headway x speed. Deterministic given `rng`.
    """
    placed = []
    p = None if lane_weights is None else np.asarray(lane_weights) / np.sum(lane_weights)
    taken = list(occupied)
    for _ in range(n):
        for _try in range(30):
            li = lanes[int(rng.choice(len(lanes), p=p))]
            s = float(rng.uniform(*s_range))
            speed = float(rng.uniform(*speed_range))
            need = ev.CAR_LENGTH + min_gap_m + headway_s * speed
            if all(not (lj == li and abs(sj - s) < need) for lj, sj in taken):
                break
        else:
            continue
        target = target_speed_fn(speed) if target_speed_fn else speed
        v = ev.spawn_idm(road, li, s, speed, target, lane_change=lane_change, cls=cls)
        if route_to is not None:
            v.plan_route_to(route_to)
        taken.append((li, s))
        placed.append(v)
    return placed


# ----------------------------------------------------------------------------- families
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


def _route_len(v_ref: float, time_limit_s: float, ratio: float) -> float:
    return ratio * v_ref * time_limit_s


def _build_cruise(scn: Scenario, road: Road, rng) -> _Layout:
    """Free-flowing 4-lane highway; every other car at least 2 m/s faster than the ego."""
    lane_index, v0 = _highway_ego(scn, rng)
    s0 = HIGHWAY_START_S
    _place_traffic(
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
    length = _route_len(v0, scn.time_limit_s, 0.75)
    return _Layout([lane_index], s0, s0 + length, info={"ego_speed": v0})


def _build_dense(scn: Scenario, road: Road, rng) -> _Layout:
    """Stop-and-go: slow, tight traffic whose lane leaders follow a speed wave."""
    lane_index, v0 = _highway_ego(scn, rng, speed_range=(6.0, 9.0))
    s0 = HIGHWAY_START_S
    cars = _place_traffic(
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
    length = _route_len(6.0, scn.time_limit_s, 0.75)
    return _Layout([lane_index], s0, s0 + length, events=[wave], info={"ego_speed": v0})


def _highway_rare_traffic(scn: Scenario, road: Road, rng, lane_index, n=12) -> None:
    s0 = HIGHWAY_START_S
    _place_traffic(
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


def _build_stalled(scn: Scenario, road: Road, rng) -> _Layout:
    """A stopped car 60 to 110 m ahead in the ego's lane; moderate traffic beside."""
    lane_index, v0 = _highway_ego(scn, rng, speed_range=(20.0, 25.0))
    _highway_rare_traffic(scn, road, rng, lane_index)
    event = ev.StalledVehicle(
        distance_m=float(rng.uniform(60.0, 110.0)), lateral_m=float(rng.uniform(-0.4, 0.4))
    )
    s0 = HIGHWAY_START_S
    length = _route_len(v0, scn.time_limit_s, 0.65)
    return _Layout([lane_index], s0, s0 + length, events=[event], info={"ego_speed": v0})


def _build_accident(scn: Scenario, road: Road, rng) -> _Layout:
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
    s0 = HIGHWAY_START_S
    length = _route_len(v0, scn.time_limit_s, 0.6)
    return _Layout([lane_index], s0, s0 + length, events=[event], info={"ego_speed": v0})


def _build_hard_brake(scn: Scenario, road: Road, rng) -> _Layout:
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
    s0 = HIGHWAY_START_S
    length = _route_len(v0, scn.time_limit_s, 0.5)
    return _Layout([lane_index], s0, s0 + length, events=[event], info={"ego_speed": v0})


def _build_cut_in(scn: Scenario, road: Road, rng) -> _Layout:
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
    s0 = HIGHWAY_START_S
    length = _route_len(v0, scn.time_limit_s, 0.6)
    return _Layout([lane_index], s0, s0 + length, events=[event], info={"ego_speed": v0})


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
    x_goal = float(np.clip(x0 + _route_len(v0, time_limit_s, ratio), 340.0, MERGE_GOAL_X_MAX))
    return x_goal - MERGE_CD_START_X


def _merge_highway_traffic(road: Road, rng, occupied, n_ab: int, n_after: int) -> None:
    hw = [("a", "b", 0), ("a", "b", 1)]
    _place_traffic(
        road, rng, hw, (0.0, 225.0), n_ab, (20.0, 27.0), occupied, min_gap_m=15.0, route_to="d"
    )
    after = [("c", "d", 0), ("c", "d", 1)]
    _place_traffic(
        road, rng, after, (0.0, 140.0), n_after, (22.0, 28.0), [], min_gap_m=15.0, route_to="d"
    )


def _build_merge(scn: Scenario, road: Road, rng) -> _Layout:
    """Highway-v0's merge: ramp cars (IDM/MOBIL) merge into the right lane ahead of the ego."""
    _merge_speed_limits(road)
    lane_id = 1 if rng.uniform() < 0.7 else 0
    x0, v0 = float(rng.uniform(20.0, 50.0)), float(rng.uniform(20.0, 24.0))
    scn.make_ego(("a", "b", lane_id), x0, v0)
    _merge_highway_traffic(road, rng, [(("a", "b", lane_id), x0)], n_ab=8, n_after=3)
    _place_traffic(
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
    return _Layout(_merge_route(lane_id), x0, goal_s, info={"ego_speed": v0})


def _build_aggressive_merge(scn: Scenario, road: Road, rng) -> _Layout:
    """A ramp car paced beside the ego merges 1 to 5 m in front of it and brakes."""
    _merge_speed_limits(road)
    x0, v0 = float(rng.uniform(20.0, 45.0)), float(rng.uniform(20.0, 24.0))
    ego_lane = ("a", "b", 1)
    scn.make_ego(ego_lane, x0, v0)
    _merge_highway_traffic(road, rng, [(ego_lane, x0)], n_ab=8, n_after=4)
    _place_traffic(  # more on the left lane (the ego's lane is cleared for the event below)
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
    return _Layout(_merge_route(1), x0, goal_s, events=[event], info={"ego_speed": v0})


# exit-v0 map (ExitEnv._create_road with lanes_count = 4): 0-1 (0..400, 4 lanes), 1-2 (400..500,
# 5 lanes: lane 4 is the exit lane), 2-3 (500..1000), 2-exit (circular, radius 150).
EXIT_LANES = 4
EXIT_X = 400.0  # [m] where the exit lane begins
EXIT_LANE_LIMIT = 15.8  # [m/s] highway-env gives 12.4 on the exit lane; raised to lane 3's


def _build_exit(scn: Scenario, road: Road, rng) -> _Layout:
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
    cars = _place_traffic(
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
    _place_traffic(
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
    _place_traffic(
        road, rng, [("2", "exit", 0)], (20.0, 120.0), 1, (13.0, 15.0), [], lane_change=False
    )
    route = [lane_index, ("1", "2", EXIT_LANES), ("2", "exit", 0)]
    return _Layout(route, x0, float(rng.uniform(30.0, 40.0)), info={"ego_speed": v0})


# roundabout-v0 map (RoundaboutEnv._make_road): circle lanes 0 (r 20) and 1 (r 24); entries
# <d>er-<d>es (straight) -> <d>es-<d>e (sine); exits <d>x-<d>xs (sine) -> <d>xs-<d>xr.
ROUNDABOUT_CIRCLE_LIMIT = 12.0  # [m/s] (highway-env: 20, its traffic drives 16)
ROUNDABOUT_RING_DENSITY = 0.45  # chance of a circulating car per ring road at the start
ROUNDABOUT_ACCESS_LIMIT = 15.0  # [m/s]
_ROUNDABOUT_CIRCLE = ("se", "ex", "ee", "nx", "ne", "wx", "we", "sx")
_ROUNDABOUT_EXITS = {"right": "ex", "straight": "nx", "left": "wx"}


def _roundabout_route(exit_node: str) -> list[LaneIndex]:
    route = [("ser", "ses", 0), ("ses", "se", 0)]
    k = 0
    while _ROUNDABOUT_CIRCLE[k] != exit_node:
        route.append((_ROUNDABOUT_CIRCLE[k], _ROUNDABOUT_CIRCLE[k + 1], 1))
        k += 1
    return route + [(exit_node, exit_node + "s", 0), (exit_node + "s", exit_node + "r", 0)]


def _build_roundabout(scn: Scenario, road: Road, rng) -> _Layout:
    """Enter from the south, leave at a drawn exit (right, straight or left)."""
    net = road.network
    for (_from, _to, _), lane in net.lanes_dict().items():
        circle = _from in _ROUNDABOUT_CIRCLE and _to in _ROUNDABOUT_CIRCLE
        lane.speed_limit = ROUNDABOUT_CIRCLE_LIMIT if circle else ROUNDABOUT_ACCESS_LIMIT
    turn = ["right", "straight", "left"][int(rng.integers(3))]
    exit_node = _ROUNDABOUT_EXITS[turn]
    route = _roundabout_route(exit_node)
    rest = sum(net.get_lane(li).length for li in route[1:-1]) + 15.0
    target = _route_len(9.0, scn.time_limit_s, 0.8)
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
        for v in _place_traffic(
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
    _place_traffic(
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
    return _Layout(route, s0, 15.0, info={"ego_speed": v0, "turn": turn})


# intersection-v0 map (IntersectionEnv._make_road): approach o<k>-ir<k> (100 m), turns
# ir<k>-il<j> (right j = k-1, straight k+2, left k+1), exits il<j>-o<j>; 10 m/s everywhere.
_INTERSECTION_TURNS = {"right": 3, "straight": 2, "left": 1}
INTERSECTION_SPAWN_PROBABILITY = 0.6  # per second, as IntersectionEnv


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


def _build_intersection(scn: Scenario, road: Road, rng) -> _Layout:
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
    return _Layout(route, s0, float(rng.uniform(25.0, 35.0)), info={"ego_speed": v0, "turn": turn})


def _intersection_step(scn: Scenario) -> None:
    """Intersection traffic keeps coming (as IntersectionEnv.step does, once a second)."""
    if scn.env.steps % 10 == 0:
        scn.env._clear_vehicles()
        scn.env._spawn_vehicle(spawn_probability=INTERSECTION_SPAWN_PROBABILITY)


_HIGHWAY_CFG = {"lanes_count": HIGHWAY_LANES}
_CONNECTED = {"neighbour_vehicles_connected_lanes": True}
_FAMILY_TABLE: dict[str, _Family] = {
    "cruise": _Family(_HighwayEnv, 16.0, _build_cruise, _HIGHWAY_CFG),
    "dense": _Family(_HighwayEnv, 20.0, _build_dense, _HIGHWAY_CFG),
    "merge": _Family(_MergeEnv, 18.0, _build_merge, _CONNECTED),
    "exit": _Family(_ExitEnv, 18.0, _build_exit, {"lanes_count": EXIT_LANES, **_CONNECTED}),
    "roundabout": _Family(_RoundaboutEnv, 20.0, _build_roundabout, _CONNECTED, despawn=False),
    "intersection": _Family(
        _IntersectionEnv,
        18.0,
        _build_intersection,
        {"other_vehicles_type": "caps_rl.sim.scenarios.IntersectionIDMVehicle", **_CONNECTED},
        despawn=False,
    ),
    "stalled_vehicle": _Family(_HighwayEnv, 18.0, _build_stalled, _HIGHWAY_CFG),
    "accident": _Family(_HighwayEnv, 18.0, _build_accident, _HIGHWAY_CFG),
    "hard_brake": _Family(_HighwayEnv, 18.0, _build_hard_brake, _HIGHWAY_CFG),
    "cut_in": _Family(_HighwayEnv, 16.0, _build_cut_in, _HIGHWAY_CFG),
    "aggressive_merge": _Family(_MergeEnv, 18.0, _build_aggressive_merge, _CONNECTED),
}
assert set(_FAMILY_TABLE) == set(FAMILIES)


# ----------------------------------------------------------------------------- profiling
def profile_step_ms(
    families: tuple[str, ...] = FAMILIES, seeds: int = 3, steps: int = 100
) -> dict[str, dict[str, float]]:
    """ms per `Scenario.step` per family (ego: zero accel, zero steer): wall median and mean,
    and CPU (process time) median, which a loaded machine distorts less."""
    import time

    out = {}
    for family in families:
        wall, cpu, n_vehicles = [], [], []
        for i in range(seeds):
            s = Scenario(ScenarioSpec(family, BENCH_SEED0 + i))
            for _ in range(steps):
                t0, c0 = time.perf_counter(), time.process_time()
                s.step(0.0, 0.0)
                wall.append(time.perf_counter() - t0)
                cpu.append(time.process_time() - c0)
                n_vehicles.append(len(s.road.vehicles))
        ms = 1e3 * np.asarray(wall)
        out[family] = {
            "median_ms": float(np.median(ms)),
            "mean_ms": float(ms.mean()),
            "cpu_median_ms": float(1e3 * np.median(cpu)),
            "vehicles": float(np.mean(n_vehicles)),
        }
    return out


if __name__ == "__main__":  # python -m caps_rl.sim.scenarios  -> ms per Scenario.step
    import os

    print(f"load average: {os.getloadavg()}")
    for fam, row in profile_step_ms().items():
        print(
            f"{fam:18s} wall median {row['median_ms']:6.2f} ms  mean {row['mean_ms']:6.2f} ms  "
            f"cpu median {row['cpu_median_ms']:6.2f} ms  vehicles {row['vehicles']:5.1f}"
        )
