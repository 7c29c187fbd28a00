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

The families' builders live in `caps_rl.sim.families` (`highway`, `ramps`, `junctions`: one
module per group of highway-env maps) and share `caps_rl.sim.scenario_base`; this module keeps the
suites, `ScenarioSpec`, `Scenario` and the family registry (`_FAMILY_TABLE`).

highway-env facts handled here and in the family modules (docs/design.md, "Scenarios"):
- `IntersectionEnv` overwrites `IDMVehicle` class attributes. Intersection traffic here is
  `IntersectionIDMVehicle` (`families.junctions`), a subclass with those values, and every
  reset/step runs with the `IDMVehicle` defaults pinned and whatever was there restored
  afterwards (`_pinned_idm`).
- IDM can reverse when closer than its jam distance: no vehicle's braking makes its speed
  negative (the ego's included: a brake is not a reverse gear).
- No persistent agent ids: every road object gets one (`agent_id`), ego = 0.
- Obstacles are 2 x 2 m and give NaN Kinematics rows: events use `events.StaticObstacle`.
- Traffic-traffic collisions are off (`check_collisions`, as highway-fast-v0 does): highway-env's
  junction traffic crashes into itself and blocks the route. The ego collides with everything.
- Junction traffic (`PathIDMVehicle`, `RoundaboutIDMVehicle`, in `families.junctions`) measures
  its gap along its path, does not deadlock with crossing cars, and gives way when entering the
  roundabout.
- `Vehicle.predict_trajectory_constant_speed` deep-copies the whole road; the ego class
  overrides it (the intersection's regulation calls it for every pair of vehicles).
"""

from __future__ import annotations

import contextlib
import math
import time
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
from caps_rl.sim.contract import DT
from caps_rl.sim.families import highway, junctions, ramps
from caps_rl.sim.scenario_base import Layout

# ----------------------------------------------------------------------------- constants
COMMON_FAMILIES = ("cruise", "dense")
MEDIUM_FAMILIES = ("merge", "exit", "roundabout", "intersection")
RARE_FAMILIES = ("stalled_vehicle", "accident", "hard_brake", "cut_in", "aggressive_merge")
FAMILIES = COMMON_FAMILIES + MEDIUM_FAMILIES + RARE_FAMILIES  # family id = FAMILIES.index(name)
SUITES = ("bench220", "quick", "val", "train_mix")

# DT, the control = simulation step, is defined in scenario_base (the family builders use it too)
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


# ----------------------------------------------------------------------------- family registry
@dataclass(frozen=True)
class _Family:
    env_cls: type
    time_limit_s: float
    build: Callable[[Scenario, Road, np.random.Generator], Layout]
    config: dict = field(default_factory=dict)
    despawn: bool = True
    step: Callable[[Scenario], None] | None = None  # the family's own rule at every step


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
        if self._family.step is not None:
            self._family.step(self)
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


# ----------------------------------------------------------------------------- families
_HIGHWAY_CFG = {"lanes_count": highway.HIGHWAY_LANES}
_CONNECTED = {"neighbour_vehicles_connected_lanes": True}
_FAMILY_TABLE: dict[str, _Family] = {
    "cruise": _Family(_HighwayEnv, 16.0, highway.build_cruise, _HIGHWAY_CFG),
    "dense": _Family(_HighwayEnv, 20.0, highway.build_dense, _HIGHWAY_CFG),
    "merge": _Family(_MergeEnv, 18.0, ramps.build_merge, _CONNECTED),
    "exit": _Family(
        _ExitEnv, 18.0, ramps.build_exit, {"lanes_count": ramps.EXIT_LANES, **_CONNECTED}
    ),
    "roundabout": _Family(
        _RoundaboutEnv, 20.0, junctions.build_roundabout, _CONNECTED, despawn=False
    ),
    "intersection": _Family(
        _IntersectionEnv,
        18.0,
        junctions.build_intersection,
        {
            "other_vehicles_type": "caps_rl.sim.families.junctions.IntersectionIDMVehicle",
            **_CONNECTED,
        },
        despawn=False,
        step=junctions.intersection_step,
    ),
    "stalled_vehicle": _Family(_HighwayEnv, 18.0, highway.build_stalled, _HIGHWAY_CFG),
    "accident": _Family(_HighwayEnv, 18.0, highway.build_accident, _HIGHWAY_CFG),
    "hard_brake": _Family(_HighwayEnv, 18.0, highway.build_hard_brake, _HIGHWAY_CFG),
    "cut_in": _Family(_HighwayEnv, 16.0, highway.build_cut_in, _HIGHWAY_CFG),
    "aggressive_merge": _Family(_MergeEnv, 18.0, ramps.build_aggressive_merge, _CONNECTED),
}
assert set(_FAMILY_TABLE) == set(FAMILIES)


# ----------------------------------------------------------------------------- profiling
def profile_step_ms(
    families: tuple[str, ...] = FAMILIES, seeds: int = 3, steps: int = 100
) -> dict[str, dict[str, float]]:
    """ms per `Scenario.step` per family (ego: zero accel, zero steer): wall median and mean,
    and CPU (process time) median, which a loaded machine distorts less."""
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
