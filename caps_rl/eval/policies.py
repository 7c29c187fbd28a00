"""Drivers: anything that drives a ``Scenario`` closed loop, one (accel, steer) per 0.1 s step.

- ``ExpertDriver``: the privileged PDM-style expert replans every 2 control steps (5 Hz), the one
  ``Tracker`` executes the plan at every step.
- ``IDMDriver``: highway-env's own IDM (longitudinal) + MOBIL (lane changes) + lane-following
  steering, computed for the ego by a shadow ``IDMVehicle`` that mirrors the ego's state.
- ``ConstantVelocityDriver``: keeps its lane (following the route at lane ends) at the speed it
  started with, through the same ``Tracker``: the "does nothing clever" baseline.
- ``PlannerDriver`` (policy ``checkpoint``): the learned planner of a checkpoint, same Tracker.

``make_driver(name, **kw)`` is the registry; every driver is rebuilt per worker process and reset
per episode, so results do not depend on which worker ran which scenario.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
import torch
from highway_env.vehicle.behavior import IDMVehicle

from caps_rl.checkpoint import check_file
from caps_rl.models.files import load_planner
from caps_rl.models.planner import PLANNER_IN_KEYS
from caps_rl.sim.contract import DT
from caps_rl.sim.control import ACCEL_RANGE, STEER_MAX, Tracker, plan_to_world, world_to_ego
from caps_rl.sim.expert import Expert
from caps_rl.sim.perception import make_recorder, noise_params
from caps_rl.sim.scene import build_scene

if TYPE_CHECKING:  # pragma: no cover
    from caps_rl.sim.scenarios import Scenario

REPLAN_EVERY = 2  # [control steps] 0.2 s between plans (5 Hz)
PLAN_STEPS = 15  # [-] waypoints per plan
PLAN_DT = 0.2  # [s] spacing of plan waypoints


@runtime_checkable
class Driver(Protocol):
    """Anything that drives a Scenario closed loop."""

    name: str

    def reset(self, scenario: Scenario) -> None:
        """Start of an episode (the scenario is already reset)."""

    def act(self, scenario: Scenario) -> tuple[float, float]:
        """(accel [m/s2], steer [rad]) for the next 0.1 s control step."""


def _ranges(scenario: Scenario) -> tuple[tuple[float, float], tuple[float, float]]:
    """The scenario's action ranges (accel, steer), defaulting to the tracker's."""
    accel = tuple(getattr(scenario, "ACCEL_RANGE", ACCEL_RANGE))
    steer = tuple(getattr(scenario, "STEER_RANGE", (-STEER_MAX, STEER_MAX)))
    return accel, steer


def _ego_pose(scenario: Scenario) -> tuple[float, float, float, float]:
    ego = scenario.ego
    return float(ego.position[0]), float(ego.position[1]), float(ego.heading), float(ego.speed)


class PlanDriver:
    """Base of drivers that output a 3 s plan at 5 Hz and track it with the one ``Tracker``.

    Subclasses implement ``plan(scenario) -> [15, 4]`` in the ego frame (x, y, heading, speed).
    """

    name = "plan"

    def __init__(self, replan_every: int = REPLAN_EVERY) -> None:
        if replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {replan_every}")
        self.replan_every = int(replan_every)
        self.tracker: Tracker | None = None
        self.plan_world: np.ndarray | None = None
        self._step = 0

    def reset(self, scenario: Scenario) -> None:
        accel_range, steer_range = _ranges(scenario)
        self.tracker = Tracker(accel_range=accel_range, steer_range=steer_range)
        self.plan_world = None
        self._step = 0

    def plan(self, scenario: Scenario) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def act(self, scenario: Scenario) -> tuple[float, float]:
        if self.wants_plan():
            self.take_plan(scenario, self.plan(scenario))
        return self.track(scenario)

    # act() in three parts, so that a runner can plan for several scenarios in one batch
    def wants_plan(self) -> bool:
        """Whether this step replans (every ``replan_every`` steps, and before the first)."""
        if self.tracker is None:
            raise RuntimeError(f"{type(self).__name__}.act called before reset(scenario)")
        return self.plan_world is None or self._step % self.replan_every == 0

    def take_plan(self, scenario: Scenario, plan_ego) -> None:
        """Adopt a plan [15, 4] in the ego frame of the current state."""
        x, y, heading, _ = _ego_pose(scenario)
        self.plan_world = plan_to_world(np.asarray(plan_ego, dtype=np.float64), x, y, heading)

    def track(self, scenario: Scenario) -> tuple[float, float]:
        """(accel, steer) that follow the current plan from the current state."""
        x, y, heading, speed = _ego_pose(scenario)
        self._step += 1
        return self.tracker.act(self.plan_world, x, y, heading, speed)


class ExpertDriver(PlanDriver):
    """The privileged expert (``caps_rl.sim.expert.Expert``) + Tracker."""

    name = "expert"

    def __init__(self, replan_every: int = REPLAN_EVERY, **expert_kwargs: Any) -> None:
        super().__init__(replan_every)
        self.expert_kwargs = expert_kwargs
        self.expert = None

    def reset(self, scenario: Scenario) -> None:
        super().reset(scenario)
        self.expert = Expert(
            **self.expert_kwargs
        )  # fresh per episode: no state leaks across scenarios

    def plan(self, scenario: Scenario) -> np.ndarray:
        return self.expert.plan(scenario)


# ----------------------------------------------------------------------------- lane following


def route_from(route, lane_index) -> list | None:
    """The part of ``route`` from the road of ``lane_index`` on (a copy), None if it is not on it.

    highway-env's ``next_lane`` expects the route to start at the current road (it pops the head
    as roads are finished); an untrimmed route makes it warn and guess.
    """
    for i, r in enumerate(route or ()):
        if tuple(r[:2]) == tuple(lane_index[:2]):
            return list(route[i:])
    return None


def _advance_lane(scenario: Scenario, lane_index, route: list | None, position: np.ndarray):
    """Next lane after ``lane_index`` along ``route`` (highway-env's own rule; ``route`` is consumed)."""
    return scenario.road.network.next_lane(
        lane_index, route=route, position=position, np_random=scenario.road.np_random
    )


def lane_centre_plan(
    scenario: Scenario,
    lane_index,
    route: list | None,
    speed: float,
    n: int = PLAN_STEPS,
    dt: float = PLAN_DT,
) -> np.ndarray:
    """World-frame plan ``[n, 4]`` along the centre of ``lane_index`` (and the lanes after it on the
    route) from the ego's projection, at constant ``speed``."""
    network = scenario.road.network
    ego_xy = np.asarray(scenario.ego.position, dtype=np.float64)
    lane = network.get_lane(lane_index)
    s0 = float(lane.local_coordinates(ego_xy)[0])
    route = list(route) if route is not None else None
    out = np.zeros((n, 4))
    current, offset = lane_index, 0.0
    for k in range(n):
        s = s0 + max(speed, 0.0) * dt * (k + 1) - offset
        # walk into the following lanes when the point lies past the end of the current one
        for _ in range(8):
            if s <= lane.length:
                break
            nxt = _advance_lane(scenario, current, route, lane.position(lane.length, 0.0))
            if nxt == current:
                break
            offset += lane.length
            s -= lane.length
            current, lane = nxt, network.get_lane(nxt)
        pos = lane.position(s, 0.0)
        out[k] = (pos[0], pos[1], lane.heading_at(s), speed)
    return out


class ConstantVelocityDriver(PlanDriver):
    """Keeps the lane it starts in (following the route where lanes end) at its initial speed.

    No reaction to anything: the baseline that shows the suite needs more than lane keeping.
    """

    name = "constant_velocity"

    def __init__(self, replan_every: int = REPLAN_EVERY, speed: float | None = None) -> None:
        super().__init__(replan_every)
        if speed is not None and speed < 0:
            raise ValueError(f"constant_velocity speed must be >= 0, got {speed}")
        self.fixed_speed = speed
        self.speed = 0.0
        self.lane_index = None
        self.route: list = []

    def reset(self, scenario: Scenario) -> None:
        super().reset(scenario)
        self.speed = float(scenario.ego.speed if self.fixed_speed is None else self.fixed_speed)
        self.lane_index = scenario.ego.lane_index
        self.route = route_from(scenario.route, self.lane_index)

    def plan(self, scenario: Scenario) -> np.ndarray:
        lane = scenario.road.network.get_lane(self.lane_index)
        if lane.after_end(scenario.ego.position):
            self.lane_index = _advance_lane(
                scenario, self.lane_index, self.route, scenario.ego.position
            )
        plan_world = lane_centre_plan(scenario, self.lane_index, self.route, self.speed)
        x, y, heading, _ = _ego_pose(scenario)
        return world_to_ego(plan_world, x, y, heading)


def _roads_only(route: list | None) -> list | None:
    """Route as highway-env gives its IDM cars (``plan_route_to``): roads, lane ids left free.

    With a lane id on the current road MOBIL only moves towards that lane, so a pinned route would
    forbid overtaking a stalled car; free ids let MOBIL choose and ``next_lane`` take the closest
    lane of the next road.
    """
    return None if route is None else [(a, b, None) for a, b, _ in route]


class IDMDriver:
    """highway-env's IDM + MOBIL deciding for the ego.

    A shadow ``IDMVehicle`` mirrors the ego's state at every step and computes exactly what
    highway-env would command an IDM car there (``IDMVehicle.act``): MOBIL lane choice along the
    route's roads, lane-following steering, IDM acceleration against
    the leader in the current and target lane. For the computation the shadow stands in for the ego
    in ``road.vehicles``, so neighbours see it and it does not see the ego; the list is restored
    before returning. Its persistent state (target lane, MOBIL timer, remaining route) lives on
    across steps. The command is already in ``Scenario.step`` units (m/s2, front-wheel angle rad),
    clipped to the scenario's ranges.
    """

    name = "idm"

    def __init__(self, enable_lane_change: bool = True) -> None:
        self.enable_lane_change = bool(enable_lane_change)
        self.shadow = None
        self._ranges = ((-8.0, 4.0), (-STEER_MAX, STEER_MAX))

    def reset(self, scenario: Scenario) -> None:
        ego = scenario.ego
        self._ranges = _ranges(scenario)
        self.shadow = IDMVehicle(
            scenario.road,
            np.array(ego.position, dtype=np.float64),
            heading=float(ego.heading),
            speed=float(ego.speed),
            target_lane_index=ego.lane_index,
            target_speed=float(scenario.speed_limit_mps(ego.lane_index)),
            route=_roads_only(route_from(scenario.route, ego.lane_index)),
            enable_lane_change=self.enable_lane_change,
        )

    def _sync(self, scenario: Scenario) -> None:
        ego, sh = scenario.ego, self.shadow
        sh.position = np.array(ego.position, dtype=np.float64)
        sh.heading = float(ego.heading)
        sh.speed = float(ego.speed)
        sh.lane_index = ego.lane_index
        sh.lane = ego.lane
        sh.crashed = (
            False  # IDMVehicle.act returns nothing for crashed cars; we still want a command
        )
        sh.target_speed = float(scenario.speed_limit_mps(sh.target_lane_index))

    def act(self, scenario: Scenario) -> tuple[float, float]:
        if self.shadow is None:
            raise RuntimeError("IDMDriver.act called before reset(scenario)")
        self._sync(scenario)
        vehicles = scenario.road.vehicles
        i = next((k for k, v in enumerate(vehicles) if v is scenario.ego), None)
        if i is not None:
            vehicles[i] = self.shadow
        try:
            self.shadow.act()
        finally:
            if i is not None:
                vehicles[i] = scenario.ego
        self.shadow.timer += DT  # what IDMVehicle.step would add
        action = self.shadow.action
        (a_lo, a_hi), (s_lo, s_hi) = self._ranges
        accel = float(np.clip(action["acceleration"], a_lo, a_hi))
        steer = float(np.clip(action["steering"], s_lo, s_hi))
        return accel, steer


# ----------------------------------------------------------------------------- registry

DriverFactory = Callable[..., Driver]


class PlannerDriver(PlanDriver):
    """The learned planner of a checkpoint: scene (``SceneRecorder`` + ``build_scene``, one frame
    per replan as in ``DrivingEnv``) -> ``Planner.plan`` -> the one Tracker.

    The checkpoint is what ``save_checkpoint(path, planner_entries(planner))`` writes
    (caps_rl.checkpoint, caps_rl.models.files: the trainer's ``planner.pt``); it is loaded once per worker process, on the CPU unless
    ``device`` says otherwise. ``perception`` / ``noise``: what the planner sees of the other agents
    (``caps_rl.sim.perception``: the truth, or the noisy detector + tracker).
    """

    name = "checkpoint"

    def __init__(
        self,
        checkpoint: str,
        replan_every: int = REPLAN_EVERY,
        device: str = "cpu",
        perception: str = "privileged",
        noise: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(replan_every)
        self.perception = perception
        self.noise = noise_params(noise)
        self.recorder = make_recorder(perception, self.noise)  # checks the name first
        self.checkpoint = checkpoint
        self.device = device
        self.planner = load_planner(checkpoint, map_location=device)

    def reset(self, scenario: Scenario) -> None:
        super().reset(scenario)
        self.recorder.reset()

    def plan(self, scenario: Scenario) -> np.ndarray:
        return self.plan_scenes([self.scene(scenario)])[0]

    def scene(self, scenario: Scenario):
        """The planner's input at a replan (records this frame of the scene history)."""
        self.recorder.record(scenario)
        return build_scene(self.recorder, scenario).select(*PLANNER_IN_KEYS)

    def plan_scenes(self, scenes: list) -> list[np.ndarray]:
        """Plans [15, 4] (float64, ego frame) for scenes of several scenarios, in one batch."""
        batch = torch.stack(scenes).to(self.device)
        plans = self.planner.plan(batch)  # in inference mode
        return list(plans.to("cpu", torch.float64).numpy())

    def fork(self) -> PlannerDriver:
        """Another driver of the same planner (shared weights, its own tracker and scene history):
        one per scenario when several are driven side by side (``run_lockstep``)."""
        other = copy.copy(self)
        other.recorder = make_recorder(self.perception, self.noise)
        other.tracker, other.plan_world, other._step = None, None, 0
        return other


def _checkpoint_driver(checkpoint: str | None = None, **kw: Any) -> Driver:
    """The learned planner: ``checkpoint=PATH`` of a planner checkpoint (``PlannerDriver``), or
    whatever ``register_checkpoint_loader`` installed in this process."""
    if not checkpoint:
        raise ValueError("policy=checkpoint needs checkpoint=PATH (a trained planner checkpoint)")

    check_file(checkpoint, "planner checkpoint")  # missing, a directory, empty: one clear line
    loader = _CHECKPOINT_LOADER.get("loader", PlannerDriver)
    return loader(checkpoint, **kw)


# another loader fn(path, **kw) -> Driver may replace PlannerDriver here (process-local: with worker
# processes, register it at import time of a module the workers import)
_CHECKPOINT_LOADER: dict[str, Callable[..., Driver]] = {}


def register_checkpoint_loader(fn: Callable[..., Driver]) -> None:
    """Replace the checkpoint loader: ``fn(checkpoint_path, **kw) -> Driver``."""
    _CHECKPOINT_LOADER["loader"] = fn


DRIVERS: dict[str, DriverFactory] = {
    "expert": ExpertDriver,
    "idm": IDMDriver,
    "constant_velocity": ConstantVelocityDriver,
    "checkpoint": _checkpoint_driver,
}
POLICIES = tuple(DRIVERS)


def register_driver(name: str, factory: DriverFactory) -> None:
    """Add a driver factory to the registry (name must be new)."""
    if name in DRIVERS:
        raise ValueError(f"driver {name!r} is already registered")
    DRIVERS[name] = factory


def check_policy(name: str) -> str:
    """Validate a policy name; ValueError listing the valid ones."""
    if name not in DRIVERS:
        raise ValueError(f"unknown policy {name!r}; valid policies: {', '.join(DRIVERS)}")
    return name


def make_driver(name: str, **kw: Any) -> Driver:
    """Build the driver registered as ``name`` (``expert``, ``idm``, ``constant_velocity``,
    ``checkpoint``), passing ``kw`` to its factory. ``checkpoint`` is only meaningful for the
    ``checkpoint`` policy and ignored (if None) by the others."""
    check_policy(name)
    if name != "checkpoint":
        ckpt = kw.pop("checkpoint", None)
        if ckpt:
            raise ValueError(
                f"checkpoint={ckpt!r} given but policy={name!r} does not load checkpoints"
            )
    return DRIVERS[name](**kw)
