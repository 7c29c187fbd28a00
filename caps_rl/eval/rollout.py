"""One scenario driven by one driver, step by step: the rollout every evaluation shares.

``EpisodeRun`` steps a ``Scenario`` with a driver and records the per-step log the metrics read
(``EpisodeLog``); ``run_episode`` drives one to its end, ``run_lockstep`` drives several side by side
with one batched planner call per replan. Recording (videos, the probe) and the suite runs of
``closed_loop`` build on these and not on each other.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from caps_rl.eval.metrics import EpisodeLog
from caps_rl.eval.policies import Driver, make_driver, route_from
from caps_rl.sim.contract import DT
from caps_rl.sim.scenarios import Scenario

TRAFFIC_RADIUS = 50.0  # [m] vehicles this close count as the ego's surrounding traffic (efficiency)
LATERAL_MARGIN = 0.2  # [m] extra lateral clearance for "in the ego's path" (TTC)
LANE_END_MARGIN = 5.0  # [m] an object counts on a lane piece this far past its ends
STEP_SLACK = 50  # [steps] run_episode gives up this far past the time limit if done never comes


def _next_lane(scenario, lane_index):
    """The lane after ``lane_index`` along the route (highway-env's next-lane rule), or None."""
    try:
        nxt = scenario.road.network.next_lane(
            lane_index,
            route=route_from(scenario.route, lane_index),
            position=scenario.ego.position,
            np_random=scenario.road.np_random,
        )
    except (KeyError, IndexError, ValueError):
        return None
    return None if nxt == lane_index else nxt


def leader_ttc(scenario) -> float:
    """Time-to-collision [s] to the nearest object ahead in the ego's path, ``inf`` if none closes in.

    Objects count when, on the ego's lane (or past its end, on the next lane of the route), they are
    ahead and their body (its footprint projected on the lane axes) overlaps the ego's lateral
    corridor. TTC = bumper gap / closing speed along the lane; 0 once the bodies overlap.
    """
    ego = scenario.ego
    others = [o for o in scenario.others if o is not ego]
    if not others:
        return math.inf
    network = scenario.road.network
    lane = network.get_lane(ego.lane_index)
    s_e, lat_e = lane.local_coordinates(ego.position)
    v_e = ego.speed * math.cos(ego.heading - lane.heading_at(s_e))
    lanes = [(lane, 0.0)]
    nxt = _next_lane(scenario, ego.lane_index)
    if nxt is not None:
        lanes.append((network.get_lane(nxt), lane.length))

    # lane coordinates one object at a time: highway-env lanes take single points (a CircularLane
    # would silently misread an array); N is the handful of objects around the ego
    n = len(others)
    s_o, lat_o, lane_heading = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n)
    for j, o in enumerate(others):
        for ln, offset in lanes:
            s, lat = ln.local_coordinates(o.position)
            if not -LANE_END_MARGIN <= s <= ln.length + LANE_END_MARGIN:
                continue  # not along this lane piece (a curved lane maps far points anywhere)
            s_o[j], lat_o[j], lane_heading[j] = s + offset, lat, ln.heading_at(s)
            break
    speed = np.array([getattr(o, "speed", 0.0) for o in others], dtype=np.float64)
    heading = np.array([getattr(o, "heading", 0.0) for o in others], dtype=np.float64)
    length = np.array([getattr(o, "LENGTH", 2.0) for o in others], dtype=np.float64)
    width = np.array([getattr(o, "WIDTH", 2.0) for o in others], dtype=np.float64)

    # the other body's extent along / across the lane, from its heading relative to the lane
    dh = heading - lane_heading
    lon_ext = 0.5 * (length * np.abs(np.cos(dh)) + width * np.abs(np.sin(dh)))
    lat_ext = 0.5 * (length * np.abs(np.sin(dh)) + width * np.abs(np.cos(dh)))
    with np.errstate(invalid="ignore"):
        in_path = (s_o > s_e) & (np.abs(lat_o - lat_e) < ego.WIDTH / 2 + lat_ext + LATERAL_MARGIN)
    if not np.any(in_path):
        return math.inf
    gap = s_o - s_e - ego.LENGTH / 2 - lon_ext
    closing = v_e - speed * np.cos(dh)
    ttc = np.full(n, math.inf)
    ttc[in_path & (gap <= 0)] = 0.0
    approaching = in_path & (gap > 0) & (closing > 1e-6)
    ttc[approaching] = gap[approaching] / closing[approaching]
    return float(ttc.min())


def traffic_speed(scenario, radius: float = TRAFFIC_RADIUS) -> float:
    """Mean speed [m/s] of the vehicles (not static objects) within ``radius`` of the ego; nan if none."""
    ego = scenario.ego
    vehicles = [o for o in scenario.others if isinstance(o, Vehicle) and o is not ego]
    if not vehicles:
        return math.nan
    pos = np.array([v.position for v in vehicles], dtype=np.float64)
    near = np.hypot(*(pos - np.asarray(ego.position)).T) < radius
    if not np.any(near):
        return math.nan
    return float(np.mean(np.array([v.speed for v in vehicles])[near]))


def make_scenario(spec):
    return Scenario(spec)


class EpisodeRun:
    """One scenario being driven, step by step, with its log recorded as it goes.

    ``run_episode`` drives one with one driver; ``run_lockstep`` drives several side by side so
    that a learned planner plans for all of them in one batch. Both record the same log.
    """

    FIELDS = ("t", "x", "y", "heading", "speed", "progress_m", "offroad", "ttc", "traffic_speed")

    def __init__(
        self,
        spec,
        scenario_factory: Callable[[Any], Any] = make_scenario,
        max_steps: int | None = None,
        on_step: Callable[[Any], None] | None = None,
    ) -> None:
        self.spec = spec
        self.scenario = scenario_factory(spec)  # a Scenario is reset by its constructor
        self.limit = (
            max_steps
            if max_steps is not None
            else int(math.ceil(self.scenario.time_limit_s / DT)) + STEP_SLACK
        )
        self.on_step = on_step
        self.rec: dict[str, list] = {k: [] for k in self.FIELDS}
        self.n_vehicle = self.n_static = 0
        self._prev = {"collided_vehicle": False, "collided_static": False}
        self.steps = 0
        self.status = self._record()

    @property
    def done(self) -> bool:
        return bool(self.status["done"])

    def _record(self) -> dict:
        scenario, rec = self.scenario, self.rec
        ego = scenario.ego
        st = scenario.status()
        rec["t"].append(float(scenario.time_s))
        rec["x"].append(float(ego.position[0]))
        rec["y"].append(float(ego.position[1]))
        rec["heading"].append(float(ego.heading))
        rec["speed"].append(float(ego.speed))
        rec["progress_m"].append(float(scenario.progress_m()))
        rec["offroad"].append(bool(st["offroad"]))
        rec["ttc"].append(leader_ttc(scenario))
        rec["traffic_speed"].append(traffic_speed(scenario))
        # count collision events (rising edges), whether the flags latch or not
        prev = self._prev
        self.n_vehicle += int(bool(st["collided_vehicle"]) and not prev["collided_vehicle"])
        self.n_static += int(bool(st["collided_static"]) and not prev["collided_static"])
        prev["collided_vehicle"] = bool(st["collided_vehicle"])
        prev["collided_static"] = bool(st["collided_static"])
        if self.on_step is not None:
            self.on_step(scenario)
        return st

    def step(self, accel: float, steer: float, driver_name: str = "driver") -> None:
        if self.steps >= self.limit:
            raise RuntimeError(
                f"scenario {self.spec} not done after {self.steps} steps "
                f"(time limit {self.scenario.time_limit_s} s)"
            )
        if not (math.isfinite(accel) and math.isfinite(steer)):
            raise ValueError(
                f"driver {driver_name!r} returned a non-finite action ({accel}, {steer})"
            )
        self.scenario.step(float(accel), float(steer))
        self.steps += 1
        self.status = self._record()

    def log(self, policy: str) -> EpisodeLog:
        arr = {k: np.asarray(v) for k, v in self.rec.items()}
        heading = arr["heading"]
        # realised accel / yaw rate: backward differences, the first state repeats the first step's
        accel = np.diff(arr["speed"], prepend=arr["speed"][:1]) / DT
        yaw_rate = np.diff(np.unwrap(heading), prepend=heading[:1]) / DT
        if len(accel) > 1:
            accel[0], yaw_rate[0] = accel[1], yaw_rate[1]
        return EpisodeLog(
            t=arr["t"],
            x=arr["x"],
            y=arr["y"],
            heading=heading,
            speed=arr["speed"],
            accel=accel,
            yaw_rate=yaw_rate,
            progress_m=arr["progress_m"],
            offroad=arr["offroad"],
            ttc=arr["ttc"],
            traffic_speed=arr["traffic_speed"],
            n_vehicle_collisions=self.n_vehicle,
            n_static_collisions=self.n_static,
            route_length_m=float(self.scenario.route_length_m),
            time_limit_s=float(self.scenario.time_limit_s),
            completed=bool(self.status["completed"]),
            timeout=bool(self.status["timeout"]),
            family=self.spec.family,
            seed=int(self.spec.seed),
            policy=policy,
        )


def run_episode(
    spec,
    driver: Driver,
    scenario_factory: Callable[[Any], Any] = make_scenario,
    max_steps: int | None = None,
    on_step: Callable[[Any], None] | None = None,
) -> EpisodeLog:
    """Drive ``spec`` with ``driver`` until the scenario says done; record the episode log.

    ``max_steps`` (default: the time limit plus STEP_SLACK steps) guards against a scenario that
    never ends: exceeding it raises RuntimeError. ``on_step(scenario)`` is called after reset and
    after every step (e.g. to render frames).
    """
    run = EpisodeRun(spec, scenario_factory, max_steps, on_step)
    driver.reset(run.scenario)
    name = getattr(driver, "name", type(driver).__name__)
    while not run.done:
        accel, steer = driver.act(run.scenario)
        run.step(accel, steer, name)
    return run.log(name)


def run_lockstep(
    specs: Sequence,
    driver,
    scenario_factory: Callable[[Any], Any] = make_scenario,
) -> list[EpisodeLog | BaseException]:
    """Drive every spec side by side with copies of a batch-planning driver (``PlannerDriver``):
    at each step, the episodes due a replan get their plans from one batched planner call.

    Returns one log per spec, or the exception that ended that spec's episode (the others go on).
    """
    runs: list[EpisodeRun | None] = []
    slots = []
    out: list[EpisodeLog | BaseException | None] = [None] * len(specs)
    for i, spec in enumerate(specs):
        try:
            run = EpisodeRun(spec, scenario_factory)
            slot = driver.fork()
            slot.reset(run.scenario)
        except Exception as exc:  # noqa: BLE001 - this spec's row carries it
            out[i], run, slot = exc, None, None
        runs.append(run)
        slots.append(slot)
    active = [i for i, r in enumerate(runs) if r is not None and not r.done]
    while active:
        due = [i for i in active if slots[i].wants_plan()]
        if due:
            scenes = {}
            for i in due:
                try:
                    scenes[i] = slots[i].scene(runs[i].scenario)
                except Exception as exc:  # noqa: BLE001
                    out[i] = exc
            plans = driver.plan_scenes(list(scenes.values())) if scenes else []
            for i, plan in zip(scenes, plans, strict=True):
                slots[i].take_plan(runs[i].scenario, plan)
        for i in active:
            if out[i] is not None:
                continue
            try:
                accel, steer = slots[i].track(runs[i].scenario)
                runs[i].step(accel, steer, driver.name)
            except Exception as exc:  # noqa: BLE001
                out[i] = exc
        active = [i for i in active if out[i] is None and not runs[i].done]
    for i, run in enumerate(runs):
        if out[i] is None:
            out[i] = run.log(driver.name)
    return out


def _build_driver(policy: str | Callable[[], Driver], driver_kwargs: dict | None) -> Driver:
    if isinstance(policy, str):
        return make_driver(policy, **(driver_kwargs or {}))
    return policy(**(driver_kwargs or {}))


def _policy_name(policy) -> str:
    return (
        policy
        if isinstance(policy, str)
        else getattr(policy, "name", getattr(policy, "__name__", "driver"))
    )
