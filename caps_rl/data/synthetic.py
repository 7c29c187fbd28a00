"""Synthetic scene samples with the contract's keys (tests and throughput runs without the simulator).

Three straight lanes 4 m apart along +x (ego in the middle one), the ego at speed v with a constant
acceleration a and maybe a lane change; a few agents ahead in the lanes; expert_plan = ego_future =
that motion. Families are drawn from all eleven, critical = braking harder than 3 m/s2.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from caps_rl.models.decoder import DecoderConfig
from caps_rl.models.encoder import EncoderConfig
from caps_rl.models.fsq import FSQConfig
from caps_rl.models.planner import PlannerConfig, Stage1Config
from caps_rl.models.vq import VQConfig
from caps_rl.sim.contract import FUTURE_STEPS, N_POINTS, PAST_STEPS, REPLAN_DT
from caps_rl.sim.scenarios import FAMILIES
from caps_rl.sim.scene import empty_scene


def synthetic_scenes(n: int, seed: int = 0) -> TensorDict:
    """`n` samples [n] (see the module docstring); deterministic in `seed`."""
    g = torch.Generator().manual_seed(seed)
    td = empty_scene().expand(n).clone()
    v = 5.0 + 25.0 * torch.rand(n, generator=g)
    a = torch.where(
        torch.rand(n, generator=g) < 0.2,
        -6.0 * torch.rand(n, generator=g),
        torch.randn(n, generator=g),
    )
    lane = (
        torch.randint(-1, 2, (n,), generator=g).float() * 4.0 * (torch.rand(n, generator=g) < 0.3)
    )
    t_f = REPLAN_DT * torch.arange(1, FUTURE_STEPS + 1)
    speed = (v[:, None] + a[:, None] * t_f).clamp_min(0.0)
    x = torch.cumsum(speed * REPLAN_DT, 1)
    y = lane[:, None] * torch.clamp(t_f / 2.0, max=1.0)
    heading = torch.atan2(
        torch.diff(y, prepend=torch.zeros(n, 1)), torch.diff(x, prepend=torch.zeros(n, 1))
    )
    plan = torch.stack([x, y, heading, speed], -1)
    td["expert_plan"] = plan
    td["ego_future"] = plan
    td["ego_future_mask"] = torch.ones(n, FUTURE_STEPS, dtype=torch.bool)
    t_p = REPLAN_DT * (torch.arange(PAST_STEPS) - (PAST_STEPS - 1))
    ego_past = torch.zeros(n, PAST_STEPS, 7)
    ego_past[..., 0] = v[:, None] * t_p
    ego_past[..., 2] = 1.0
    ego_past[..., 4] = v[:, None]
    ego_past[..., 5] = a[:, None]
    td["ego_past"] = ego_past
    # lanes: 3 polylines of N_POINTS points from x = -10 m, 5 m apart
    px = -10.0 + 5.0 * torch.arange(N_POINTS).float()
    for i, ly in enumerate((-4.0, 0.0, 4.0)):
        td["map"][:, i, :, 0] = px
        td["map"][:, i, :, 1] = ly
        td["map"][:, i, :, 2] = 5.0
        td["map"][:, i, :, 4] = 1.0
        td["map"][:, i, :, 5] = 30.0
        td["map"][:, i, :, 6] = 1.0
        td["map_mask"][:, i] = True
    td["route"][..., 0] = 5.0 * torch.arange(20).float()
    td["route_mask"][:] = True
    # two agents ahead
    for j in range(2):
        ax = 15.0 + 20.0 * torch.rand(n, generator=g)
        ay = torch.randint(-1, 2, (n,), generator=g).float() * 4.0
        av = 20.0 * torch.rand(n, generator=g)
        past = torch.zeros(n, PAST_STEPS, 9)
        past[..., 0] = ax[:, None] + av[:, None] * t_p
        past[..., 1] = ay[:, None]
        past[..., 2] = 1.0
        past[..., 4] = av[:, None]
        past[..., 5] = 5.0
        past[..., 6] = 2.0
        past[..., 7] = 1.0
        td["agents_past"][:, j] = past
        td["agents_past_mask"][:, j] = True
        td["agents_mask"][:, j] = True
        td["agents_id"][:, j] = j + 1
        fut = past[:, :1].expand(n, FUTURE_STEPS, 9).clone()
        fut[..., 0] = ax[:, None] + av[:, None] * t_f
        td["agents_future"][:, j] = fut
        td["agents_future_mask"][:, j] = True
    td["meta", "family"] = torch.randint(len(FAMILIES), (n,), generator=g)
    td["meta", "seed"] = torch.arange(n)
    td["meta", "episode"] = torch.arange(n) // 20
    td["meta", "step"] = torch.arange(n) % 20
    td["meta", "critical"] = a < -3.0
    td["expert_driven"] = torch.ones(n, dtype=torch.bool)
    return td


# tiny model sizes for tests and smoke runs (seconds on a CPU core, not for results)
TINY_ENCODER = dict(d_model=32, n_heads=2, n_layers=1, subgraph_layers=2, dim_feedforward=64)
TINY_DECODER = dict(hidden=32, target_hidden=32, n_top_targets=4)


def tiny_planner_config():
    return PlannerConfig(
        encoder=EncoderConfig(**TINY_ENCODER), decoder=DecoderConfig(**TINY_DECODER)
    )


def tiny_stage1_config(variant: str = "caps", n_codes: int = 8, fsq_levels=None):
    """A tiny stage I config; ``fsq_levels`` (e.g. ``(2, 4)``) switches the quantiser to FSQ."""
    fsq = (
        {}
        if fsq_levels is None
        else {"quantizer": "fsq", "fsq": FSQConfig(tuple(fsq_levels), recon_hidden=32)}
    )
    return Stage1Config.variant(
        variant,
        encoder=EncoderConfig(use_future=True, **TINY_ENCODER),
        decoder=DecoderConfig(**TINY_DECODER),
        vq=VQConfig(n_codes=n_codes, recon_hidden=32),
        **fsq,
    )
