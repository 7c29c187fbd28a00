"""Synthetic scene batches with the contract's keys, shapes and masks (no simulator needed).

Road: 2-4 parallel lanes (4 m apart) along an arc of constant curvature (straight to R = 65 m),
sampled every 2 m and cut into polylines of ``n_points`` points, as scene.py does. The ego drives
its lane at 0-30 m/s with a constant acceleration, sometimes changing lane over the 3 s future;
so plans are plausible straight / curved 15-step paths at 0.2 s whose endpoints lie near lane
points. Agents drive the lanes at constant speed (some static); some appeared late (partial past
masks), some futures end early. Padded slots are zeroed and masked, placed after the valid ones.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

DT = 0.2  # [s]
LANE_WIDTH = 4.0  # [m]
POINT_SPACING = 2.0  # [m]


def _arc(s: torch.Tensor, k: torch.Tensor, d: torch.Tensor):
    """Point, heading at arc length ``s`` on the lane offset ``d`` (to the right) of an arc of curvature ``k``."""
    u = k * s
    x0 = s * torch.sinc(u / math.pi)
    y0 = 0.5 * k * s * s * torch.sinc(u / (2 * math.pi)) ** 2
    x = x0 - d * torch.sin(u)
    y = y0 + d * torch.cos(u)
    return x, y, u


def make_scene_batch(
    batch: int = 8,
    seed: int = 0,
    n_agents: int = 16,
    n_polylines: int = 48,
    n_points: int = 20,
    route_points: int = 20,
    past: int = 11,
    future: int = 15,
    lane_change_prob: float = 0.3,
    truncate_prob: float = 0.2,
) -> TensorDict:
    """A random but plausible ``[batch]`` scene TensorDict (see the module docstring)."""
    g = torch.Generator().manual_seed(seed)

    def rand(*shape):
        return torch.rand(*shape, generator=g)

    def randint(lo, hi):
        return int(torch.randint(lo, hi, (1,), generator=g))

    keys = {
        "ego_past": torch.zeros(batch, past, 7),
        "ego_future": torch.zeros(batch, future, 4),
        "ego_future_mask": torch.zeros(batch, future, dtype=torch.bool),
        "expert_plan": torch.zeros(batch, future, 4),
        "agents_past": torch.zeros(batch, n_agents, past, 9),
        "agents_past_mask": torch.zeros(batch, n_agents, past, dtype=torch.bool),
        "agents_mask": torch.zeros(batch, n_agents, dtype=torch.bool),
        "agents_id": torch.full((batch, n_agents), -1, dtype=torch.int64),
        "agents_future": torch.zeros(batch, n_agents, future, 9),
        "agents_future_mask": torch.zeros(batch, n_agents, future, dtype=torch.bool),
        "map": torch.zeros(batch, n_polylines, n_points, 7),
        "map_mask": torch.zeros(batch, n_polylines, n_points, dtype=torch.bool),
        "route": torch.zeros(batch, route_points, 2),
        "route_mask": torch.zeros(batch, route_points, dtype=torch.bool),
        "cluster_id": torch.full((batch,), -1, dtype=torch.int16),
    }
    t_past = (torch.arange(past) - (past - 1)) * DT
    t_fut = (torch.arange(future) + 1) * DT
    for b in range(batch):
        k = torch.tensor(0.0 if rand(1) < 0.35 else float(rand(1) * 0.03 - 0.015))
        n_lanes = randint(2, 5)
        ego_lane = randint(0, n_lanes)
        offsets = (torch.arange(n_lanes) - ego_lane).float() * LANE_WIDTH
        speed_limit = 30.0 if rand(1) < 0.7 else 20.0

        # map: lanes from s = -20 m, cut into polylines of n_points points every 2 m
        chunk = (n_points - 1) * POINT_SPACING
        starts = torch.arange(-20.0, 125.0, chunk)
        slot = 0
        target_lane = ego_lane
        if rand(1) < lane_change_prob:
            target_lane = min(max(ego_lane + (1 if rand(1) < 0.5 else -1), 0), n_lanes - 1)
        for j in range(n_lanes):
            boundary = float(randint(0, 3))
            for s0 in starts:
                if slot >= n_polylines:
                    break
                s = s0 + POINT_SPACING * torch.arange(n_points)
                x, y, _ = _arc(s, k, offsets[j].expand_as(s))
                dx = torch.cat([x[1:] - x[:-1], x[-1:] - x[-2:-1]])
                dy = torch.cat([y[1:] - y[:-1], y[-1:] - y[-2:-1]])
                on_route = 1.0 if j in (ego_lane, target_lane) else 0.0
                n_valid = n_points if rand(1) < 0.8 else randint(1, n_points + 1)
                feats = torch.stack(
                    [
                        x,
                        y,
                        dx,
                        dy,
                        torch.full_like(x, on_route),
                        torch.full_like(x, speed_limit),
                        torch.full_like(x, boundary),
                    ],
                    dim=-1,
                )
                keys["map"][b, slot, :n_valid] = feats[:n_valid]
                keys["map_mask"][b, slot, :n_valid] = True
                slot += 1

        # ego: constant acceleration along its lane (speed clamped to 0..30 m/s), optional lane change
        v0 = float(rand(1) * 30.0)
        a = float(rand(1) * 5.0 - 3.0)
        if v0 < 3.0:
            a = abs(a)

        def speed(t, v0=v0, a=a):
            return (v0 + a * t).clamp(0.0, 30.0)

        fine = torch.linspace(-2.0, 3.0, 501)
        v_fine = speed(fine)
        s_fine = torch.cumulative_trapezoid(v_fine, fine, dim=0)
        s_fine = torch.cat([torch.zeros(1), s_fine])
        s_fine = s_fine - s_fine[200]  # s = 0 at t = 0

        def arc_s(t, s_fine=s_fine):
            idx = ((t + 2.0) / 0.01).round().long()
            return s_fine[idx]

        shift = offsets[target_lane] - offsets[ego_lane]
        u = (t_fut / (future * DT)).clamp(0, 1)
        lat = shift * (3 * u**2 - 2 * u**3)
        dlat = shift * (6 * u - 6 * u**2) / (future * DT)
        s_f = arc_s(t_fut)
        v_f = speed(t_fut)
        x, y, h = _arc(s_f, k, lat)
        h = h + torch.atan2(dlat, v_f.clamp_min(0.5))
        plan = torch.stack([x, y, h, v_f], dim=-1)
        keys["expert_plan"][b] = plan
        keys["ego_future"][b] = plan
        n_fut = future if rand(1) > truncate_prob else randint(5, future)
        keys["ego_future"][b, n_fut:] = 0.0
        keys["ego_future_mask"][b, :n_fut] = True
        s_p = arc_s(t_past)
        v_p = speed(t_past)
        x, y, h = _arc(s_p, k, torch.zeros_like(s_p))
        acc = torch.where((v_p > 0) & (v_p < 30), torch.full_like(v_p, a), torch.zeros_like(v_p))
        keys["ego_past"][b] = torch.stack([x, y, h.cos(), h.sin(), v_p, acc, k * v_p], dim=-1)

        # agents on the lanes at constant speed
        n_ag = randint(0, n_agents + 1)
        for i in range(n_ag):
            lane = randint(0, n_lanes)
            s_a = float(rand(1) * 130.0 - 30.0)
            if lane == ego_lane and abs(s_a) < 8.0:
                s_a += 15.0
            static = bool(rand(1) < 0.1)
            v_a = 0.0 if static else float(rand(1) * 30.0)
            length = 5.0 if not static else 2.0
            for t, key, mkey in (
                (t_past, "agents_past", "agents_past_mask"),
                (t_fut, "agents_future", "agents_future_mask"),
            ):
                s = s_a + v_a * t
                x, y, h = _arc(s, k, offsets[lane].expand_as(s))
                one = torch.ones_like(s)
                keys[key][b, i] = torch.stack(
                    [
                        x,
                        y,
                        h.cos(),
                        h.sin(),
                        v_a * one,
                        length * one,
                        2.0 * one,
                        (0.0 if static else 1.0) * one,
                        (1.0 if static else 0.0) * one,
                    ],
                    dim=-1,
                )
                keys[mkey][b, i] = True
            first = 0 if rand(1) < 0.7 else randint(1, past)
            keys["agents_past"][b, i, :first] = 0.0
            keys["agents_past_mask"][b, i, :first] = False
            last = future if rand(1) < 0.8 else randint(0, future)
            keys["agents_future"][b, i, last:] = 0.0
            keys["agents_future_mask"][b, i, last:] = False
            keys["agents_mask"][b, i] = True
            keys["agents_id"][b, i] = i + 1

        # route: along the target lane from the ego, every 5 m
        s_r = 5.0 * torch.arange(route_points)
        x, y, _ = _arc(s_r, k, offsets[target_lane].expand_as(s_r))
        n_r = route_points if rand(1) < 0.8 else randint(2, route_points + 1)
        keys["route"][b, :n_r] = torch.stack([x, y], dim=-1)[:n_r]
        keys["route_mask"][b, :n_r] = True

    td = TensorDict(keys, batch_size=[batch])
    td["meta"] = TensorDict(
        {
            "family": torch.zeros(batch, dtype=torch.int64),
            "seed": torch.full((batch,), seed, dtype=torch.int64),
            "episode": torch.zeros(batch, dtype=torch.int64),
            "step": torch.arange(batch, dtype=torch.int64),
            "critical": torch.zeros(batch, dtype=torch.bool),
        },
        batch_size=[batch],
    )
    return td


@pytest.fixture
def make_scene():
    """The ``make_scene_batch`` factory (fixtures keep tests free of conftest imports)."""
    return make_scene_batch
