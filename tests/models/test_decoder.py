"""TNT decoder: overfits a small batch, contingency masks drop off-road and colliding plans."""

import math

import pytest
import torch
from tensordict import TensorDict

from caps_rl.models.decoder import (
    DecoderConfig,
    TNTDecoder,
    average_displacement_error,
    build_candidates,
    collision_mask,
    constant_velocity_forecast,
    contingency_masks,
    offroad_mask,
    select_trajectory,
)

T = 15
DT = 0.2


def straight_road(batch=1, lanes=(0.0,), agents=(), route_y=None, n_polylines=8, n_points=20):
    """Straight lanes along +x at the given y (+y = right), points every 2 m from x = -20 m.

    ``agents``: (x, y, heading, speed, length, width) rows, the same in every sample.
    ``route_y``: a route at that y instead of along the first lane (to make off-road candidates).
    """
    m = torch.zeros(batch, n_polylines, n_points, 7)
    mm = torch.zeros(batch, n_polylines, n_points, dtype=torch.bool)
    x = -20.0 + 2.0 * torch.arange(n_points * 4).float()  # 4 polylines of 20 points per lane
    slot = 0
    for y in lanes:
        for c in range(4):
            if slot >= n_polylines:
                break
            xs = x[c * n_points : (c + 1) * n_points]
            m[:, slot, :, 0] = xs
            m[:, slot, :, 1] = y
            m[:, slot, :, 2] = 2.0
            m[:, slot, :, 4] = 1.0 if y == lanes[0] else 0.0
            m[:, slot, :, 5] = 30.0
            mm[:, slot] = True
            slot += 1
    n_ag = max(len(agents), 1)
    ap = torch.zeros(batch, n_ag, 11, 9)
    apm = torch.zeros(batch, n_ag, 11, dtype=torch.bool)
    am = torch.zeros(batch, n_ag, dtype=torch.bool)
    for i, (ax, ay, ah, av, al, aw) in enumerate(agents):
        t = (torch.arange(11) - 10).float() * DT
        ap[:, i, :, 0] = ax + av * math.cos(ah) * t
        ap[:, i, :, 1] = ay + av * math.sin(ah) * t
        ap[:, i, :, 2] = math.cos(ah)
        ap[:, i, :, 3] = math.sin(ah)
        ap[:, i, :, 4] = av
        ap[:, i, :, 5] = al
        ap[:, i, :, 6] = aw
        ap[:, i, :, 7] = 1.0
        apm[:, i] = True
        am[:, i] = True
    route = torch.zeros(batch, 20, 2)
    route[..., 0] = 5.0 * torch.arange(20)
    route[..., 1] = lanes[0] if route_y is None else route_y
    ego = torch.zeros(batch, 11, 7)
    ego[..., 0] = (torch.arange(11) - 10).float() * DT * 10.0
    ego[..., 2] = 1.0
    ego[..., 4] = 10.0
    return TensorDict(
        {
            "ego_past": ego,
            "agents_past": ap,
            "agents_past_mask": apm,
            "agents_mask": am,
            "map": m,
            "map_mask": mm,
            "route": route,
            "route_mask": torch.ones(batch, 20, dtype=torch.bool),
        },
        batch_size=[batch],
    )


def straight_plan(end_x, end_y=0.0, steps=T):
    """[steps, 4] constant-speed straight line from the origin to (end_x, end_y)."""
    u = torch.arange(1, steps + 1).float() / steps
    heading = math.atan2(end_y, end_x) if end_x or end_y else 0.0
    speed = math.hypot(end_x, end_y) / (steps * DT)
    return torch.stack(
        [end_x * u, end_y * u, torch.full_like(u, heading), torch.full_like(u, speed)], dim=-1
    )


def test_overfits_a_small_batch(make_scene):
    """Free per-sample contexts: the decoder alone must reproduce 8 plausible plans (ADE < 0.2 m)."""
    torch.manual_seed(0)
    td = make_scene(8, seed=3)
    gt = td["expert_plan"]
    dec = TNTDecoder(32, DecoderConfig(hidden=128, target_hidden=64, use_contingency=False))
    ctx = torch.nn.Parameter(torch.randn(8, 32))
    steps = 180  # seeds 0-3 x two data seeds all end below 0.035 m; the bar is 0.2 m
    opt = torch.optim.Adam([ctx, *dec.parameters()], lr=3e-3, foreach=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        loss = dec.loss(ctx, td, gt)["total"].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    out = dec.decode(ctx.detach(), td)
    ade = average_displacement_error(out.plan, gt)
    assert out.plan.shape == (8, T, 4)
    assert ade.mean() < 0.2, ade


def test_candidates_are_ahead_route_and_stop():
    td = straight_road(lanes=(0.0, 4.0))
    cfg = DecoderConfig(candidate_behind_m=2.0, candidate_max_dist_m=50.0)
    c = build_candidates(td, cfg)
    assert c.xy.shape[:2] == c.mask.shape == (1, 8 * 20 + 20 + 1)
    xy = c.xy[c.mask]
    assert (xy[:, 0] >= -2.0).all() and (xy.norm(dim=-1) <= 50.0).all()
    assert (
        c.mask[0, :160].sum() == 27 + 26
    )  # lane points at x = -2 .. 50 m (y = 0), .. 48 m (y = 4)
    assert c.mask[0, 160:180].sum() == 11  # route points at 0, 5, ..., 50 m
    assert c.mask[0, -1] and torch.equal(c.xy[0, -1], torch.zeros(2))  # stop at the ego
    no_stop = build_candidates(td, DecoderConfig(add_stop_candidate=False, map_point_stride=2))
    assert no_stop.xy.shape[1] == 8 * 10 + 20


def test_offroad_mask_marks_points_far_from_lanes():
    td = straight_road(batch=2, lanes=(0.0, 4.0))
    td["map_mask"][1] = False  # sample 1 has no map: no evidence, nothing is off-road
    td["map"][1] = 1e4  # ... and its padded values must not matter
    pts = torch.tensor(
        [[10.0, 0.3], [10.0, 2.0], [11.0, 5.9], [10.0, -3.0], [30.0, 12.0], [200.0, 0.0]]
    )
    off = offroad_mask(pts.expand(2, -1, -1), td["map"][..., :2], td["map_mask"], 2.0)
    assert off[0].tolist() == [False, False, False, True, True, True]
    assert not off[1].any()


def test_constant_velocity_forecast():
    agents = torch.tensor([[[1.0, 2.0, 0.0, 1.0, 5.0, 5.0, 2.0, 1.0, 0.0]]])  # heading +y, 5 m/s
    f = constant_velocity_forecast(agents, steps=15)
    assert f.shape == (1, 1, 15, 3)
    torch.testing.assert_close(f[0, 0, -1], torch.tensor([1.0, 2.0 + 15.0, math.pi / 2]))


def test_collision_mask_cases():
    cfg = DecoderConfig()
    keep = straight_plan(30.0)  # 10 m/s along the lane
    lane1 = straight_plan(30.0)
    lane1[:, 1] = 4.0  # already in the right-hand lane
    stop = straight_plan(0.0)
    trajs = torch.stack([keep, lane1, stop])[None]  # [1, 3, T, 4]

    def check(agent, ignore_rear=True):
        a = torch.tensor([[agent]])
        c = DecoderConfig(ignore_rear_same_lane=ignore_rear)
        return collision_mask(trajs, a, torch.ones(1, 1, dtype=torch.bool), c)[0].tolist()

    # x, y, cos, sin, speed, length, width, is_vehicle, is_static
    stalled = [20.0, 0.0, 1.0, 0.0, 0.0, 5.0, 2.0, 0.0, 1.0]
    assert check(stalled) == [True, False, False]
    alongside = [0.0, 4.0, 1.0, 0.0, 10.0, 5.0, 2.0, 1.0, 0.0]
    assert check(alongside) == [False, True, False]
    follower = [-15.0, 0.0, 1.0, 0.0, 20.0, 5.0, 2.0, 1.0, 0.0]
    assert check(follower) == [False, False, False]  # a follower must avoid us
    assert check(follower, ignore_rear=False) == [True, False, True]
    crossing = [20.0, -20.0, 0.0, 1.0, 10.0, 5.0, 2.0, 1.0, 0.0]  # (20, 0) at 2 s, (20, 4) at 2.4 s
    assert check(crossing) == [True, True, False]
    late = [20.0, -30.0, 0.0, 1.0, 10.0, 5.0, 2.0, 1.0, 0.0]  # crosses after the ego has passed
    assert check(late) == [False, False, False]
    none_valid = collision_mask(
        trajs, torch.tensor([[stalled]]), torch.zeros(1, 1, dtype=torch.bool), cfg
    )
    assert not none_valid.any()


def test_select_trajectory_prefers_allowed_and_falls_back():
    scores = torch.tensor([[5.0, 4.0, 3.0, 2.0]] * 4)
    valid = torch.tensor([[True, True, True, True]] * 3 + [[False, False, False, False]])
    off = torch.tensor(
        [
            [True, False, False, False],
            [True, True, True, True],
            [True, False, True, True],
            [False] * 4,
        ]
    )
    col = torch.tensor(
        [
            [False, True, False, False],
            [True, False, True, True],
            [False, True, True, True],
            [False] * 4,
        ]
    )
    sel = select_trajectory(scores, valid, off, col)
    # row 0: best allowed = 2; row 1: all off-road -> any valid, best = 0;
    # row 2: none both ok -> on-road only = 1; row 3: nothing valid -> best overall = 0
    assert sel.tolist() == [2, 0, 1, 0]


def test_decode_drops_offroad_and_colliding_candidates():
    """Heads patched to prefer off-road (route drawn 10 m off the lane) and colliding targets."""
    td = straight_road(lanes=(0.0,), agents=[(30.0, 0.0, 0.0, 0.0, 5.0, 2.0)], route_y=10.0)
    td["agents_past"][..., 7], td["agents_past"][..., 8] = 0.0, 1.0  # a static obstacle
    dec = TNTDecoder(8, DecoderConfig(n_top_targets=256, candidate_max_dist_m=60.0))

    def target_scores(ctx, cands):
        logits = cands.xy[..., 0].masked_fill(~cands.mask, -1e9)
        return logits, torch.zeros_like(cands.xy)

    def trajectory(ctx, target):
        u = torch.arange(1, T + 1).float() / T
        xy = target.unsqueeze(-2) * u.unsqueeze(-1)
        heading = torch.atan2(target[..., 1], target[..., 0]).unsqueeze(-1).expand(*xy.shape[:-1])
        speed = (target.norm(dim=-1) / (T * DT)).unsqueeze(-1).expand(*xy.shape[:-1])
        return torch.cat([xy, heading.unsqueeze(-1), speed.unsqueeze(-1)], dim=-1)

    def score(ctx, trajs):  # far first, the off-road route first of all
        end = trajs[..., -1, :2]
        return end[..., 0] + 1000.0 * (end[..., 1].abs() > 5.0)

    dec.target_scores, dec.trajectory, dec.score = target_scores, trajectory, score
    ctx = torch.zeros(1, 8)
    out = dec.decode(ctx, td)
    sel = out.selected[0]
    assert out.offroad[0].any() and out.collision[0].any()
    assert not out.offroad[0, sel] and not out.collision[0, sel]
    end = out.plan[0, -1, :2]
    assert abs(end[1]) < 1e-4 and 20.0 <= end[0] <= 25.0  # the farthest lane point short of the car
    # without the masks the same heads pick the off-road route point
    dec.cfg.use_contingency = False
    assert abs(dec.decode(ctx, td).plan[0, -1, 1]) > 5.0
    off, col = contingency_masks(out.trajectories, td, DecoderConfig())
    assert torch.equal(off, out.offroad) and torch.equal(col, out.collision)


def test_loss_per_sample_with_truncated_futures(make_scene):
    td = make_scene(6, seed=4, truncate_prob=0.0)
    dec = TNTDecoder(16, DecoderConfig(hidden=32, target_hidden=16))
    ctx = torch.randn(6, 16, requires_grad=True)
    mask = torch.ones(6, T, dtype=torch.bool)
    mask[1, 7:] = False  # episode ended after 1.4 s
    mask[2] = False  # no hindsight at all
    parts = dec.loss(ctx, td, td["ego_future"], mask)
    assert set(parts) == {"total", "target", "offset", "traj", "score"}
    for v in parts.values():
        assert v.shape == (6,) and torch.isfinite(v).all()
    assert parts["total"][2] == 0 and parts["target"][1] == 0 and parts["traj"][1] > 0
    parts["total"].sum().backward()
    assert torch.isfinite(ctx.grad).all() and ctx.grad[2].abs().sum() == 0
    garbage = td["ego_future"].clone()
    garbage[~mask] = 1e6  # masked steps must not count
    again = dec.loss(ctx, td, garbage, mask)
    torch.testing.assert_close(again["total"], parts["total"])


def test_plan_is_trackable(make_scene):
    td = make_scene(4, seed=5)
    dec = TNTDecoder(16, DecoderConfig(hidden=32, target_hidden=16))
    out = dec.decode(torch.randn(4, 16), td)
    assert out.plan.shape == (4, T, 4) and torch.isfinite(out.plan).all()
    assert (out.plan[..., 3] >= 0).all()


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"n_top_targets": 0}, "n_top_targets"),
        ({"score_temperature": 0.0}, "score_temperature"),
        ({"lane_half_width_m": -1.0}, "lane_half_width_m"),
        ({"offroad_check_steps": (4, 15)}, "offroad_check_steps"),
        ({"w_traj": -1.0}, "w_traj"),
        ({"use_contingency": 1}, "use_contingency"),
    ],
)
def test_config_validation(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DecoderConfig(**kwargs)


def test_bad_ground_truth_shape(make_scene):
    td = make_scene(2, seed=6)
    dec = TNTDecoder(16, DecoderConfig(hidden=32, target_hidden=16))
    with pytest.raises(ValueError, match="ground truth"):
        dec.loss(torch.randn(2, 16), td, torch.zeros(2, 10, 4))
