"""TorchRL environment over caps-bench scenarios: action = a plan, observation = the scene.

`DrivingEnv` is an `EnvBase` (batch size []) so TorchRL collectors can drive it with any
`TensorDictModule` policy that writes "action" (a plan [15, 4] in the ego frame: x, y, heading,
speed at 0.2 s steps; +y to the driver's right, see `caps_rl.sim.scene`). One env step is one
replan: the plan is executed by the `Tracker` for CONTROL_STEPS_PER_REPLAN control steps (0.2 s),
then the new state is recorded and returned as a scene TensorDict, with the privileged expert's plan
for that state in "expert_plan" (the DAgger label) and meta.critical from its decision.

Termination: collision (vehicle or static) and off-road lasting OFFROAD_GRACE_S terminate, reaching
the goal terminates with info.completed = True, the time limit truncates. Reward = route progress made in the step [m], so
it is also a plain RL env. Hindsight futures are not filled here: `scene.fill_hindsight` works on a
finished episode.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from caps_rl.sim.contract import (
    CONTROL_STEPS_PER_REPLAN,
    DT,
    FUTURE_STEPS,
    META_SHAPES,
    PLAN_FEATURES,
    REPLAN_DT,
    SCENE_SHAPES,
)
from caps_rl.sim.control import Tracker, plan_to_world
from caps_rl.sim.expert import Expert
from caps_rl.sim.perception import (
    HINDSIGHT_KEY,
    HINDSIGHT_SHAPES,
    NoiseParams,
    check_perception,
    hindsight_view,
    make_recorder,
)
from caps_rl.sim.scenarios import Scenario
from caps_rl.sim.scene import build_scene

# plan (action) bounds in the ego frame; wide: they describe, they do not clip
PLAN_X_RANGE = (-30.0, 150.0)  # [m]
PLAN_Y_RANGE = (-60.0, 60.0)  # [m]
PLAN_HEADING_RANGE = (-math.pi, math.pi)  # [rad]
PLAN_SPEED_RANGE = (0.0, 45.0)  # [m/s]

# off-road terminates once it lasts this long: a corner cut by a few cm (the expert does it in the
# roundabout) is an off-road fraction for the metrics, not the end of the episode; 0 = at once
OFFROAD_GRACE_S = 1.0  # [s]

INFO_KEYS = ("collided", "offroad", "completed", "progress")


def _spec_of(shape: tuple[int, ...], dtype: torch.dtype, device):
    if dtype is torch.bool:
        return Categorical(2, shape=shape, dtype=torch.bool, device=device)
    return Unbounded(shape=shape, dtype=dtype, device=device)


def scene_spec(device=None) -> Composite:
    """Composite spec of one scene TensorDict (the contract shapes of `caps_rl.sim.scene`)."""
    spec = Composite(
        {k: _spec_of(shape, dtype, device) for k, (shape, dtype) in SCENE_SHAPES.items()},
        shape=(),
        device=device,
    )
    spec["meta"] = Composite(
        {k: _spec_of(shape, dtype, device) for k, (shape, dtype) in META_SHAPES.items()},
        shape=(),
        device=device,
    )
    return spec


def plan_spec(device=None) -> Bounded:
    low = torch.tensor(
        [PLAN_X_RANGE[0], PLAN_Y_RANGE[0], PLAN_HEADING_RANGE[0], PLAN_SPEED_RANGE[0]]
    )
    high = torch.tensor(
        [PLAN_X_RANGE[1], PLAN_Y_RANGE[1], PLAN_HEADING_RANGE[1], PLAN_SPEED_RANGE[1]]
    )
    return Bounded(
        low=low.expand(FUTURE_STEPS, PLAN_FEATURES).clone(),
        high=high.expand(FUTURE_STEPS, PLAN_FEATURES).clone(),
        shape=(FUTURE_STEPS, PLAN_FEATURES),
        dtype=torch.float32,
        device=device,
    )


def _default_scenario_factory(spec):
    return Scenario(spec)


def _default_expert():
    return Expert()


SpecSampler = Callable[[np.random.Generator], Any]


def offroad_timer(offroad_s: float, status: Mapping, grace_s: float) -> tuple[float, bool]:
    """The ego's off-road time [s] after one control step, and whether it ends the episode (off
    the road for ``grace_s``); ``status``: ``Scenario.status()`` of that step."""
    offroad_s = offroad_s + DT if status["offroad"] else 0.0
    return offroad_s, bool(status["offroad"]) and offroad_s >= grace_s - 1e-9


class DrivingEnv(EnvBase):
    """Scenario episodes as a TorchRL env (see module docstring).

    specs: a list of ScenarioSpec, consumed in order (cycling), or a sampler
        `f(rng: np.random.Generator) -> ScenarioSpec` called at every reset with the env's rng
        (seeded by `set_seed`). Either way the episode sequence is deterministic.
    expert: object with `plan(scenario) -> [15, 4]` and `last_decision.critical`; default Expert().
    scenario_factory: `f(spec) -> Scenario` ready to step (reset); default
        `caps_rl.sim.scenarios.Scenario`, whose constructor resets it.
    offroad_grace_s: off-road terminates once it has lasted this long [s] (0: immediately).
    perception: what the observation's agents are: "privileged" (the truth) or "noisy" (the
        detector + tracker of `caps_rl.sim.perception`, with `noise`: NoiseParams or a mapping of
        its fields; None: its defaults). The expert plans on the truth either way, so expert_plan
        is privileged. A noisy observation also carries HINDSIGHT_KEY (the truth its hindsight
        futures come from; never a model input).
    episode_offset, episode_stride: meta.episode = offset + n * stride for the n-th reset, so that
        several envs (workers) write disjoint episode ids.
    """

    def __init__(
        self,
        specs: Sequence[Any] | SpecSampler,
        *,
        expert: Any = None,
        tracker: Tracker | None = None,
        scenario_factory: Callable[[Any], Any] | None = None,
        episode_offset: int = 0,
        episode_stride: int = 1,
        seed: int | None = None,
        offroad_grace_s: float = OFFROAD_GRACE_S,
        perception: str = "privileged",
        noise: NoiseParams | Mapping[str, Any] | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        if callable(specs) and not isinstance(specs, Sequence):
            self._sampler: SpecSampler | None = specs
            self._specs: list[Any] = []
        else:
            self._sampler = None
            self._specs = list(specs)
            if not self._specs:
                raise ValueError("specs: empty list of ScenarioSpec")
        if episode_stride < 1:
            raise ValueError(f"episode_stride must be >= 1, got {episode_stride}")
        self.expert = expert if expert is not None else _default_expert()
        self.tracker = tracker if tracker is not None else Tracker()
        self._factory = scenario_factory or _default_scenario_factory
        self._episode_offset = int(episode_offset)
        self._episode_stride = int(episode_stride)
        self.perception = check_perception(perception)
        self.recorder = make_recorder(perception, noise)
        self.scenario: Any = None
        self.episode = -1  # meta.episode of the current episode
        self._n_resets = 0  # episodes started (never rewound: episode ids stay unique)
        self._cursor = 0  # position in the spec list (rewound by set_seed)
        self._step_idx = 0
        self._rng = np.random.default_rng(seed)
        if offroad_grace_s < 0:
            raise ValueError(f"offroad_grace_s must be >= 0, got {offroad_grace_s}")
        self.offroad_grace_s = float(offroad_grace_s)
        self._offroad_s = 0.0

        obs = scene_spec(self.device)
        obs["info"] = Composite(
            collided=Categorical(2, shape=(), dtype=torch.bool, device=self.device),
            offroad=Categorical(2, shape=(), dtype=torch.bool, device=self.device),
            completed=Categorical(2, shape=(), dtype=torch.bool, device=self.device),
            progress=Unbounded(shape=(), dtype=torch.float32, device=self.device),
            shape=(),
            device=self.device,
        )
        if self.perception != "privileged":
            obs[HINDSIGHT_KEY] = Composite(
                {k: _spec_of(sh, dt, self.device) for k, (sh, dt) in HINDSIGHT_SHAPES.items()},
                shape=(),
                device=self.device,
            )
        self.observation_spec = obs
        self.action_spec = plan_spec(self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            truncated=Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            shape=(),
            device=self.device,
        )

    # --- episode selection -----------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        """Restart the scenario sequence: same seed (and specs) -> same scenarios.

        Episode ids (meta.episode) keep counting, so they stay unique within this env.
        """
        self._rng = np.random.default_rng(seed)
        self._cursor = 0

    def _next_spec(self):
        n = self._cursor
        self._cursor += 1
        if self._sampler is not None:
            return self._sampler(self._rng)
        return self._specs[n % len(self._specs)]

    # --- TorchRL hooks ---------------------------------------------------------------------------------
    def _observe(self, status: dict | None) -> TensorDict:
        sc = self.scenario
        self.recorder.record(sc)
        plan = self.expert.plan(sc)
        decision = getattr(self.expert, "last_decision", None)
        critical = bool(getattr(decision, "critical", False))
        td = build_scene(
            self.recorder,
            sc,
            expert_plan=plan,
            meta={"episode": self.episode, "step": self._step_idx, "critical": critical},
        )
        if self.perception != "privileged":
            td[HINDSIGHT_KEY] = hindsight_view(self.recorder, td)
        st = status or {}
        td["info"] = TensorDict(
            {
                "collided": torch.tensor(
                    bool(st.get("collided_vehicle", False) or st.get("collided_static", False))
                ),
                "offroad": torch.tensor(bool(st.get("offroad", False))),
                "completed": torch.tensor(bool(st.get("completed", False))),
                "progress": torch.tensor(float(sc.progress_m()), dtype=torch.float32),
            },
            batch_size=[],
        )
        return td

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        spec = self._next_spec()
        self.episode = self._episode_offset + self._n_resets * self._episode_stride
        self._n_resets += 1
        self.scenario = self._factory(spec)  # a Scenario is reset by its constructor
        self.tracker.reset()
        if hasattr(self.expert, "reset"):
            self.expert.reset()
        self.recorder.reset()
        self._step_idx = 0
        self._offroad_s = 0.0
        td = self._observe(None)
        false = torch.zeros(1, dtype=torch.bool, device=self.device)
        td.update({"done": false, "terminated": false.clone(), "truncated": false.clone()})
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        sc = self.scenario
        if sc is None:
            raise RuntimeError("DrivingEnv.step before reset")
        plan = tensordict.get("action").detach().to("cpu", torch.float64).numpy()
        if plan.shape != (FUTURE_STEPS, PLAN_FEATURES):
            raise ValueError(
                f"action must be a plan of shape {(FUTURE_STEPS, PLAN_FEATURES)}, got {plan.shape}"
            )
        if not np.isfinite(plan).all():
            raise ValueError(f"action (plan) has non-finite values: {plan.tolist()}")
        ego = sc.ego
        plan_world = plan_to_world(plan, ego.position[0], ego.position[1], ego.heading)
        progress_before = float(sc.progress_m())
        status = None
        offroad_out = False
        for _ in range(CONTROL_STEPS_PER_REPLAN):
            ego = sc.ego
            accel, steer = self.tracker.act(
                plan_world, ego.position[0], ego.position[1], ego.heading, ego.speed
            )
            sc.step(accel, steer)
            status = sc.status()
            self._offroad_s, offroad_out = offroad_timer(
                self._offroad_s, status, self.offroad_grace_s
            )
            if status["done"] or offroad_out:
                break
        self._step_idx += 1
        td = self._observe(status)
        collided = bool(status["collided_vehicle"] or status["collided_static"])
        terminated = collided or offroad_out or bool(status["completed"])
        truncated = bool(status["timeout"]) and not terminated
        done = terminated or truncated or bool(status["done"])
        td["reward"] = torch.tensor(
            [float(sc.progress_m()) - progress_before], dtype=torch.float32, device=self.device
        )
        td["done"] = torch.tensor([done], device=self.device)
        td["terminated"] = torch.tensor(
            [terminated or (done and not truncated)], device=self.device
        )
        td["truncated"] = torch.tensor([truncated], device=self.device)
        return td


# --- simple plan policies (TensorDictModules writing "action") -------------------------------------------


class CopyPlan(nn.Module):
    """Identity on a plan (for a policy that replays the expert's plan from the observation)."""

    def forward(self, plan: torch.Tensor) -> torch.Tensor:
        return plan.clone()


class ConstantVelocityPlan(nn.Module):
    """Plan straight ahead at the current speed (ego_past[..., -1, 4]), in the ego frame."""

    def forward(self, ego_past: torch.Tensor) -> torch.Tensor:
        v = ego_past[..., -1, 4].clamp(min=0.0)
        t = REPLAN_DT * torch.arange(
            1, FUTURE_STEPS + 1, dtype=ego_past.dtype, device=ego_past.device
        )
        x = v[..., None] * t
        zeros = torch.zeros_like(x)
        return torch.stack([x, zeros, zeros, v[..., None].expand_as(x)], -1)


def expert_policy() -> TensorDictModule:
    """Policy that executes the expert's plan of the current observation (DAgger beta = 1)."""
    return TensorDictModule(CopyPlan(), in_keys=["expert_plan"], out_keys=["action"])


def constant_velocity_policy() -> TensorDictModule:
    return TensorDictModule(ConstantVelocityPlan(), in_keys=["ego_past"], out_keys=["action"])


__all__ = [
    "DrivingEnv",
    "INFO_KEYS",
    "scene_spec",
    "plan_spec",
    "expert_policy",
    "constant_velocity_policy",
    "CopyPlan",
    "ConstantVelocityPlan",
]
