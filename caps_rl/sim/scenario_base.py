"""What the scenario families' builders share with each other and with `Scenario`.

The layout a builder returns, rejection-sampled traffic placement, the route length rule, and the
simulation step (builders warm traffic up with it).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle

from caps_rl.sim import events as ev


@dataclass
class Layout:
    """What a family builder returns: where the ego is, where it must go, and its events."""

    route: list[LaneIndex]
    start_s: float  # ego's longitudinal position on route[0] [m]
    goal_s: float  # goal's longitudinal position on route[-1] [m]
    events: list[ev.Event] = field(default_factory=list)
    info: dict[str, Any] = field(default_factory=dict)


def route_len(v_ref: float, time_limit_s: float, ratio: float) -> float:
    """Route length [m]: a share of what the reference speed covers in the time limit."""
    return ratio * v_ref * time_limit_s


def place_traffic(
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
