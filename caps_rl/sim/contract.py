"""The sample contract: the time base, the shape and dtype of every key of a scene TensorDict, and
the markers of an unset entry. The one owner of these facts; it imports only torch, so the models,
the sampler and the data code read them without the simulator (caps_rl.sim.scene builds scenes).

Frames: every position is in the ego frame at the sample's time (x forward, y to the driver's
right, as highway-env draws it), in metres; times in seconds.
"""

from __future__ import annotations

import torch

# --- time base ---------------------------------------------------------------------------------
DT = 0.1  # [s] control / simulation step
REPLAN_DT = 0.2  # [s] one sample per replan
CONTROL_STEPS_PER_REPLAN = 2


# --- shapes of the contract ----------------------------------------------------------------------
PAST_STEPS = 11  # 2 s of past at 0.2 s, oldest first, last = now
FUTURE_STEPS = 15  # 3 s of future / plan at 0.2 s (t = 0.2 .. 3.0 s)
N_AGENTS = 16
N_POLYLINES = 48
N_POINTS = 20
ROUTE_POINTS = 20
EGO_FEATURES = 7  # x, y, cos h, sin h, speed, accel, yaw rate
AGENT_FEATURES = 9  # x, y, cos h, sin h, speed, length, width, is_vehicle, is_static
MAP_FEATURES = 7  # x, y, dx, dy, on_route, speed_limit, boundary type
PLAN_FEATURES = 4  # x, y, heading, speed
PAD_ID = -1  # agents_id of a padded agent slot
EGO_LENGTH_M = 5.0  # [m] the ego's box (highway-env Vehicle.LENGTH)
EGO_WIDTH_M = 2.0  # [m] ... (Vehicle.WIDTH)


# sub-TensorDict a perception model adds to each scene during collection (the truth its hindsight
# futures are taken from, `caps_rl.sim.perception`); never a model input, dropped before the buffer
HINDSIGHT_KEY = "hindsight"
UNLABELLED = -1  # cluster_id of a sample not yet clustered


SCENE_SHAPES: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "ego_past": ((PAST_STEPS, EGO_FEATURES), torch.float32),
    "ego_future": ((FUTURE_STEPS, PLAN_FEATURES), torch.float32),
    "ego_future_mask": ((FUTURE_STEPS,), torch.bool),
    "expert_plan": ((FUTURE_STEPS, PLAN_FEATURES), torch.float32),
    "agents_past": ((N_AGENTS, PAST_STEPS, AGENT_FEATURES), torch.float32),
    "agents_past_mask": ((N_AGENTS, PAST_STEPS), torch.bool),
    "agents_mask": ((N_AGENTS,), torch.bool),
    "agents_id": ((N_AGENTS,), torch.int64),
    "agents_future": ((N_AGENTS, FUTURE_STEPS, AGENT_FEATURES), torch.float32),
    "agents_future_mask": ((N_AGENTS, FUTURE_STEPS), torch.bool),
    "map": ((N_POLYLINES, N_POINTS, MAP_FEATURES), torch.float32),
    "map_mask": ((N_POLYLINES, N_POINTS), torch.bool),
    "route": ((ROUTE_POINTS, 2), torch.float32),
    "route_mask": ((ROUTE_POINTS,), torch.bool),
    "cluster_id": ((), torch.int16),
}


META_SHAPES: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "family": ((), torch.int64),
    "seed": ((), torch.int64),
    "episode": ((), torch.int64),
    "step": ((), torch.int64),
    "critical": ((), torch.bool),
}


SCENE_KEYS = tuple(SCENE_SHAPES) + ("meta",)
