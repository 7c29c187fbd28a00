"""TNT planner decoder with contingency masks.

TNT (Zhao et al., 2020) in four steps, conditioned on the ego token only (so that in stage I the
whole plan has to pass through the quantised code; the other tokens have seen the ego future):
1. target candidates: lane points ahead of the ego, the route points and a stop point at the ego;
2. target classification logits + offset regression per candidate;
3. target-conditioned trajectory regression ``[15, 4]`` (x, y, heading, speed) for the top-M targets;
4. a scoring head ranks the M trajectories (by default jointly with the target log-probability).
Before selection, contingency masks (Arasteh et al., 2024) drop candidates whose trajectory leaves
the road (waypoint farther than a lane half-width from every lane segment) or hits an agent under
a constant-velocity forecast. Losses are TNT's: target CE on the candidate closest to the ground
truth endpoint, offset smooth-L1, teacher-forced trajectory smooth-L1, score CE to a soft target
``softmax(-D / T)`` with ``D = max_t |traj_t - gt_t|^2``.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import Tensor, nn

from caps_rl.models.encoder import (
    AG_COS,
    AG_LENGTH,
    AG_SIN,
    AG_SPEED,
    AG_WIDTH,
    AG_X,
    AG_Y,
    MAP_DX,
    MAP_DY,
    MAP_ON_ROUTE,
    MAP_SPEED_LIMIT,
    MAP_X,
    MAP_Y,
    PLAN_HEADING,
    PLAN_SPEED,
    _check_positive,
    wrap_angle,
)
from caps_rl.sim.contract import (
    EGO_LENGTH_M,
    EGO_WIDTH_M,
    FUTURE_STEPS,
    PLAN_FEATURES,
    REPLAN_DT,
)

LANE_HALF_WIDTH_M = 2.0  # [m] highway-env StraightLane.DEFAULT_WIDTH / 2
CANDIDATE_FEATURES = 8  # x, y, dir x, dir y, on_route, speed limit, is_route, is_stop
NEG_INF = -1e9  # logit of a masked candidate (finite: no NaN when a whole row is masked)
SELECTIONS = ("score", "joint")


@dataclass
class DecoderConfig:
    """TNT head sizes, candidate selection, contingency masks and loss weights."""

    hidden: int = 128  # trajectory and score heads
    target_hidden: int = 64  # target head, which runs on every candidate
    n_top_targets: int = 16  # M: targets kept after classification (trajectories, scores)
    future_steps: int = FUTURE_STEPS
    candidate_behind_m: float = 2.0  # [m] lane points this far behind the ego still count as ahead
    candidate_max_dist_m: float = 120.0  # [m] reach of a 3 s plan (30 m/s) plus margin
    map_point_stride: int = 1  # take every k-th lane point as a candidate
    add_stop_candidate: bool = True  # the ego's own position: a standstill target always exists
    score_temperature: float = 2.0  # [m2] T of the soft score target
    # "score": rank by the scoring head (TNT); "joint": score + log P(target) from the classifier,
    # which breaks the scorer's near-ties between similar plans (measured: fewer wrong picks)
    selection: str = "joint"
    use_contingency: bool = True
    lane_half_width_m: float = LANE_HALF_WIDTH_M
    offroad_check_steps: tuple[int, ...] = (4, 9, 14)  # waypoints (1 s, 2 s, 3 s) checked on-road
    ego_length_m: float = EGO_LENGTH_M
    ego_width_m: float = EGO_WIDTH_M
    collision_margin_m: float = 0.0  # [m] added to both half extents in the collision check
    ignore_rear_same_lane: bool = True  # a follower in our lane must avoid us, not the reverse
    pos_scale: float = 20.0  # [m] network-space position unit
    speed_scale: float = 10.0  # [m/s] network-space speed unit
    heading_loss_unit: float = 0.1  # [rad] heading error that costs as much as 1 m of position
    speed_loss_unit: float = 1.0  # [m/s]
    w_target: float = 1.0
    w_offset: float = 1.0
    w_traj: float = 1.0
    w_score: float = 1.0

    def __post_init__(self) -> None:
        for name in (
            "hidden",
            "target_hidden",
            "n_top_targets",
            "future_steps",
            "map_point_stride",
        ):
            _check_positive(f"DecoderConfig.{name}", getattr(self, name))
        positive = (
            "candidate_max_dist_m",
            "score_temperature",
            "lane_half_width_m",
            "ego_length_m",
            "ego_width_m",
            "pos_scale",
            "speed_scale",
            "heading_loss_unit",
            "speed_loss_unit",
        )
        non_negative = ("candidate_behind_m", "collision_margin_m", "w_target", "w_offset")
        non_negative += ("w_traj", "w_score")
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in positive + non_negative:
                if not isinstance(value, (int, float)) or isinstance(value, bool):
                    raise ValueError(f"DecoderConfig.{f.name} must be a number, got {value!r}")
                if f.name in positive and value <= 0:
                    raise ValueError(f"DecoderConfig.{f.name} must be > 0, got {value!r}")
                if f.name in non_negative and value < 0:
                    raise ValueError(f"DecoderConfig.{f.name} must be >= 0, got {value!r}")
        if self.selection not in SELECTIONS:
            raise ValueError(
                f"DecoderConfig.selection must be one of {SELECTIONS}, got {self.selection!r}"
            )
        for name in ("add_stop_candidate", "use_contingency", "ignore_rear_same_lane"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"DecoderConfig.{name} must be a bool, got {getattr(self, name)!r}"
                )
        steps = tuple(self.offroad_check_steps)
        if any(not isinstance(s, int) or not 0 <= s < self.future_steps for s in steps):
            raise ValueError(
                f"DecoderConfig.offroad_check_steps must be waypoint indices in [0, {self.future_steps}),"
                f" got {self.offroad_check_steps!r}"
            )
        self.offroad_check_steps = steps


# --- 1. candidates -------------------------------------------------------------------------------
@dataclass
class Candidates:
    xy: Tensor  # [B, C, 2] ego frame [m]
    feats: Tensor  # [B, C, CANDIDATE_FEATURES] network units
    mask: Tensor  # [B, C] bool


def build_candidates(td: TensorDictBase, cfg: DecoderConfig) -> Candidates:
    """Target candidates: valid lane points ahead of the ego (within reach), route points, stop."""
    m = td.get("map")[:, :, :: cfg.map_point_stride]
    m_mask = td.get("map_mask")[:, :, :: cfg.map_point_stride].bool()
    b = m.shape[0]
    m = m.reshape(b, -1, m.shape[-1])
    m_mask = m_mask.reshape(b, -1)
    m = torch.where(m_mask.unsqueeze(-1), m, torch.zeros_like(m))
    d = m[..., MAP_DX : MAP_DY + 1]
    zeros = torch.zeros_like(m[..., :1])
    map_feats = torch.cat(
        [
            m[..., MAP_X : MAP_Y + 1] / cfg.pos_scale,
            d / d.norm(dim=-1, keepdim=True).clamp_min(1e-6),
            m[..., MAP_ON_ROUTE : MAP_ON_ROUTE + 1],
            m[..., MAP_SPEED_LIMIT : MAP_SPEED_LIMIT + 1] / cfg.speed_scale,
            zeros,
            zeros,
        ],
        dim=-1,
    )
    xy, feats, mask = [m[..., MAP_X : MAP_Y + 1]], [map_feats], [m_mask]
    if "route" in td.keys():
        r = td.get("route")
        r_mask = td.get("route_mask").bool()
        r = torch.where(r_mask.unsqueeze(-1), r, torch.zeros_like(r))
        nxt = torch.cat([r[:, 1:], r[:, -1:]], dim=1)
        prv = torch.cat([r[:, :1], r[:, :-1]], dim=1)
        direction = nxt - prv
        direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        ones = torch.ones_like(r[..., :1])
        z = torch.zeros_like(r[..., :1])
        xy.append(r)
        feats.append(torch.cat([r / cfg.pos_scale, direction, ones, z, ones, z], dim=-1))
        mask.append(r_mask)
    if cfg.add_stop_candidate:
        stop = m.new_zeros(b, 1, CANDIDATE_FEATURES)
        stop[..., 2] = 1.0  # facing +x
        stop[..., 7] = 1.0
        xy.append(m.new_zeros(b, 1, 2))
        feats.append(stop)
        mask.append(torch.ones(b, 1, dtype=torch.bool, device=m.device))
    xy_t = torch.cat(xy, dim=1)
    in_reach = (xy_t[..., 0] >= -cfg.candidate_behind_m) & (
        xy_t.norm(dim=-1) <= cfg.candidate_max_dist_m
    )
    return Candidates(xy_t, torch.cat(feats, dim=1), torch.cat(mask, dim=1) & in_reach)


# --- 2. contingency masks ------------------------------------------------------------------------
def distance_to_lanes(points: Tensor, map_xy: Tensor, map_mask: Tensor) -> Tensor:
    """Distance ``[B, Q]`` from ``points [B, Q, 2]`` to the nearest lane segment (inf if no lane).

    Segments join consecutive valid points of each polyline; a point whose successor is padded is
    a zero-length segment, so single-point polylines still count.
    """
    b = map_xy.shape[0]
    mask = map_mask.bool()
    nxt = torch.cat([map_xy[:, :, 1:], map_xy[:, :, -1:]], dim=2)
    nxt_ok = torch.cat([mask[:, :, 1:], torch.zeros_like(mask[:, :, :1])], dim=2) & mask
    a = map_xy.reshape(b, -1, 2)
    seg = torch.where(nxt_ok.unsqueeze(-1), nxt - map_xy, torch.zeros_like(map_xy)).reshape(
        b, -1, 2
    )
    valid = mask.reshape(b, -1)
    # segments padded in every sample are never the nearest: drop them (a third of a scene's)
    keep = valid.any(dim=0).nonzero().squeeze(-1)
    if keep.numel() == 0:
        return points.new_full(points.shape[:2], float("inf"))
    if keep.numel() < valid.shape[1]:
        a, seg, valid = a.index_select(1, keep), seg.index_select(1, keep), valid[:, keep]
    # per coordinate on [B, Q, S] (not [B, Q, S, 2] with reductions over the last dim): 3x faster
    sx, sy = seg[..., 0].unsqueeze(1), seg[..., 1].unsqueeze(1)  # [B, 1, S]
    dx = points[..., :1] - a[..., 0].unsqueeze(1)  # [B, Q, S]
    dy = points[..., 1:] - a[..., 1].unsqueeze(1)
    t = ((dx * sx + dy * sy) / (sx * sx + sy * sy).clamp_min(1e-9)).clamp(0.0, 1.0)
    ex, ey = dx - t * sx, dy - t * sy
    d2 = (ex * ex + ey * ey).masked_fill(~valid.unsqueeze(1), float("inf"))
    return d2.amin(dim=-1).sqrt()


def offroad_mask(points: Tensor, map_xy: Tensor, map_mask: Tensor, half_width: float) -> Tensor:
    """True where a point ``[B, Q, 2]`` is farther than ``half_width`` from every lane segment.

    A sample without any lane point gives no evidence, so nothing in it is called off-road.
    """
    dist = distance_to_lanes(points, map_xy, map_mask)
    has_map = map_mask.reshape(map_mask.shape[0], -1).any(-1, keepdim=True)
    return (dist > half_width) & has_map


def constant_velocity_forecast(agents_now: Tensor, steps: int, dt: float = REPLAN_DT) -> Tensor:
    """``agents_now [B, N, F_a]`` (current states) -> poses ``[B, N, steps, 3]`` (x, y, heading)."""
    t = torch.arange(1, steps + 1, dtype=agents_now.dtype, device=agents_now.device) * dt
    cos, sin = agents_now[..., AG_COS], agents_now[..., AG_SIN]
    v = agents_now[..., AG_SPEED]
    x = agents_now[..., AG_X, None] + (v * cos)[..., None] * t
    y = agents_now[..., AG_Y, None] + (v * sin)[..., None] * t
    heading = torch.atan2(sin, cos)[..., None].expand_as(x)
    return torch.stack([x, y, heading], dim=-1)


def current_agents(td: TensorDictBase) -> tuple[Tensor, Tensor]:
    """States at the sample time ``[B, N, F_a]`` and which agents exist now ``[B, N]``."""
    now = td.get("agents_past")[:, :, -1]
    valid = td.get("agents_mask").bool() & td.get("agents_past_mask")[:, :, -1].bool()
    return now, valid


def collision_mask(
    trajectories: Tensor,
    agents_now: Tensor,
    agents_valid: Tensor,
    cfg: DecoderConfig,
) -> Tensor:
    """True where a plan ``[B, M, T, 4]`` overlaps a constant-velocity agent forecast ``[B, M]``.

    The ego box is replaced by its axis-aligned bounding box in each agent's frame (exact when
    the headings agree, conservative otherwise), so the test is two interval overlaps per step.
    """
    steps = trajectories.shape[-2]
    forecast = constant_velocity_forecast(agents_now, steps)  # [B, N, T, 3]
    valid = agents_valid.bool()
    if cfg.ignore_rear_same_lane:
        behind = agents_now[..., AG_X] + 0.5 * agents_now[..., AG_LENGTH] < -0.5 * cfg.ego_length_m
        same_lane = agents_now[..., AG_Y].abs() < cfg.lane_half_width_m
        valid = valid & ~(behind & same_lane)
    ex = trajectories[..., 0].unsqueeze(-1)  # [B, M, T, 1]
    ey = trajectories[..., 1].unsqueeze(-1)
    eh = trajectories[..., PLAN_HEADING].unsqueeze(-1)
    ax, ay, ah = (forecast[..., i].transpose(1, 2).unsqueeze(1) for i in range(3))  # [B, 1, T, N]
    cos_a, sin_a = ah.cos(), ah.sin()
    dx, dy = ex - ax, ey - ay
    lon = dx * cos_a + dy * sin_a
    lat = -dx * sin_a + dy * cos_a
    dh = eh - ah
    c, s = dh.cos().abs(), dh.sin().abs()
    half_l, half_w = 0.5 * cfg.ego_length_m, 0.5 * cfg.ego_width_m
    ext_lon = c * half_l + s * half_w + 0.5 * agents_now[..., AG_LENGTH][:, None, None, :]
    ext_lat = s * half_l + c * half_w + 0.5 * agents_now[..., AG_WIDTH][:, None, None, :]
    margin = cfg.collision_margin_m
    hit = (lon.abs() < ext_lon + margin) & (lat.abs() < ext_lat + margin)
    hit = hit & valid[:, None, None, :]
    return hit.any(dim=-1).any(dim=-1)


def contingency_masks(trajectories: Tensor, td: TensorDictBase, cfg: DecoderConfig):
    """(offroad, collision) ``[B, M]`` of candidate plans ``[B, M, T, 4]`` in a scene batch."""
    b, m = trajectories.shape[:2]
    pts = trajectories[:, :, list(cfg.offroad_check_steps), :2].reshape(b, -1, 2)
    map_xy = td.get("map")[..., MAP_X : MAP_Y + 1]
    offroad = offroad_mask(pts, map_xy, td.get("map_mask"), cfg.lane_half_width_m)
    offroad = offroad.reshape(b, m, -1).any(-1)
    if "agents_past" in td.keys():
        agents_now, agents_valid = current_agents(td)
        collision = collision_mask(trajectories, agents_now, agents_valid, cfg)
    else:
        collision = torch.zeros_like(offroad)
    return offroad, collision


def select_trajectory(scores: Tensor, valid: Tensor, offroad: Tensor, collision: Tensor) -> Tensor:
    """Index ``[B]`` of the best-scoring candidate that passes the masks.

    Falls back level by level so that a plan always exists: on-road and collision-free, then
    on-road only, then any valid candidate, then any candidate.
    """
    levels = [valid & ~offroad & ~collision, valid & ~offroad, valid]
    allowed = torch.ones_like(valid)
    for level in reversed(levels):
        allowed = torch.where(level.any(1, keepdim=True), level, allowed)
    return scores.masked_fill(~allowed, float("-inf")).argmax(dim=1)


# --- 3. heads ------------------------------------------------------------------------------------
def _mlp(i: int, h: int, o: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(i, h), nn.ReLU(), nn.Linear(h, h), nn.ReLU(), nn.Linear(h, o))


@dataclass
class TNTOutput:
    """Everything a decode produces; ``plan`` is what the tracker executes."""

    plan: Tensor  # [B, T, 4]
    trajectories: Tensor  # [B, M, T, 4] for the top-M targets
    scores: Tensor  # [B, M] score logits
    ranking: Tensor  # [B, M] what selection maximises (scores, or scores + log P(target))
    top_index: Tensor  # [B, M] candidate index of each trajectory
    top_valid: Tensor  # [B, M]
    offroad: Tensor  # [B, M]
    collision: Tensor  # [B, M]
    selected: Tensor  # [B] index into M
    target_logits: Tensor  # [B, C]
    target_offsets: Tensor  # [B, C, 2] [m]
    candidates: Candidates


class TNTDecoder(nn.Module):
    """Ego context ``[B, d]`` + scene -> plan ``[B, 15, 4]``; ``loss`` gives TNT's per-sample losses."""

    def __init__(self, context_dim: int, cfg: DecoderConfig | None = None) -> None:
        super().__init__()
        _check_positive("TNTDecoder.context_dim", context_dim)
        self.cfg = cfg = cfg or DecoderConfig()
        th, h, t = cfg.target_hidden, cfg.hidden, cfg.future_steps
        # target head: the context projection is computed once per sample, not per candidate
        self.cand_embed = nn.Sequential(
            nn.Linear(CANDIDATE_FEATURES, th), nn.ReLU(), nn.Linear(th, th)
        )
        self.ctx_to_target = nn.Linear(context_dim, th)
        self.target_out = nn.Sequential(nn.ReLU(), nn.Linear(th, th), nn.ReLU(), nn.Linear(th, 3))
        self.target_embed = nn.Sequential(nn.Linear(2, h), nn.ReLU())
        self.traj_head = _mlp(context_dim + h, h, t * PLAN_FEATURES)
        self.score_head = _mlp(context_dim + t * 5, h, 1)
        steps = torch.arange(1, t + 1, dtype=torch.float32) / t
        self.register_buffer("_lerp", steps, persistent=False)

    # heads ----------------------------------------------------------------------------------
    def target_scores(self, ctx: Tensor, cands: Candidates) -> tuple[Tensor, Tensor]:
        """Masked logits ``[B, C]`` and offsets ``[B, C, 2]`` in metres.

        The head runs on the valid candidates only (about half of them: padded lane points, points
        behind or out of reach); a masked candidate gets logit ``NEG_INF`` and offset 0. Nothing
        reads a masked candidate's offset: its target loss terms are zeroed, and selection always
        has a valid candidate in the top M (the stop point, or all valid ones when fewer than M).
        """
        b, c = cands.mask.shape
        index = cands.mask.flatten().nonzero().squeeze(-1)  # valid candidates of [B * C]
        feats = cands.feats.flatten(0, 1).index_select(0, index)
        ctx_rows = self.ctx_to_target(ctx).index_select(
            0, torch.div(index, c, rounding_mode="floor")
        )
        valid_out = self.target_out(self.cand_embed(feats) + ctx_rows)  # [n, 3]
        out = valid_out.new_zeros(b * c, 3).index_copy(0, index, valid_out).view(b, c, 3)
        logits = out[..., 0].masked_fill(~cands.mask, NEG_INF)
        return logits, out[..., 1:] * self.cfg.pos_scale

    def trajectory(self, ctx: Tensor, target: Tensor) -> Tensor:
        """Target-conditioned plan: ``ctx [B, d]``, ``target [B, ..., 2]`` [m] -> ``[B, ..., T, 4]``."""
        cfg = self.cfg
        lead = target.shape[1:-1]
        ctx_b = ctx.reshape(ctx.shape[0], *([1] * len(lead)), ctx.shape[-1]).expand(
            *target.shape[:-1], -1
        )
        raw = self.traj_head(torch.cat([ctx_b, self.target_embed(target / cfg.pos_scale)], dim=-1))
        raw = raw.reshape(*target.shape[:-1], cfg.future_steps, PLAN_FEATURES)
        # straight-line interpolation to the target + learned residual: exact for constant speed
        xy = target.unsqueeze(-2) * self._lerp.unsqueeze(-1) + raw[..., :2] * cfg.pos_scale
        return torch.cat([xy, raw[..., 2:3], raw[..., 3:4] * cfg.speed_scale], dim=-1)

    def score(self, ctx: Tensor, trajectories: Tensor) -> Tensor:
        """Score logits ``[B, M]`` of ``trajectories [B, M, T, 4]``."""
        cfg = self.cfg
        h = trajectories[..., PLAN_HEADING]
        feats = torch.cat(
            [
                trajectories[..., :2] / cfg.pos_scale,
                h.cos().unsqueeze(-1),
                h.sin().unsqueeze(-1),
                trajectories[..., PLAN_SPEED : PLAN_SPEED + 1] / cfg.speed_scale,
            ],
            dim=-1,
        ).flatten(-2)
        ctx_b = ctx.unsqueeze(1).expand(-1, trajectories.shape[1], -1)
        return self.score_head(torch.cat([ctx_b, feats], dim=-1)).squeeze(-1)

    def _top_targets(self, logits: Tensor, offsets: Tensor, cands: Candidates):
        m = min(self.cfg.n_top_targets, logits.shape[1])
        top = logits.detach().topk(m, dim=1).indices  # [B, M]
        valid = cands.mask.gather(1, top)
        xy = cands.xy.gather(1, top.unsqueeze(-1).expand(-1, -1, 2))
        off = offsets.detach().gather(1, top.unsqueeze(-1).expand(-1, -1, 2))
        return top, valid, xy + off

    # inference ------------------------------------------------------------------------------
    @torch.inference_mode()
    def decode(self, ctx: Tensor, td: TensorDictBase) -> TNTOutput:
        """Steps 1-4 plus contingency masks; returns the selected plan and the diagnostics."""
        cfg = self.cfg
        cands = build_candidates(td, cfg)
        logits, offsets = self.target_scores(ctx, cands)
        top, top_valid, targets = self._top_targets(logits, offsets, cands)
        trajs = self.trajectory(ctx, targets)
        trajs = torch.cat([trajs[..., :3], trajs[..., 3:].clamp_min(0.0)], dim=-1)  # speed >= 0
        scores = self.score(ctx, trajs)
        b = top.shape[0]
        if cfg.use_contingency:
            offroad, collision = contingency_masks(trajs, td, cfg)
        else:
            offroad = collision = torch.zeros_like(top_valid)
        ranking = scores
        if cfg.selection == "joint":
            ranking = scores + logits.log_softmax(dim=1).gather(1, top)
        selected = select_trajectory(ranking, top_valid, offroad, collision)
        plan = trajs[torch.arange(b, device=trajs.device), selected]
        return TNTOutput(
            plan,
            trajs,
            scores,
            ranking,
            top,
            top_valid,
            offroad,
            collision,
            selected,
            logits,
            offsets,
            cands,
        )

    # training -------------------------------------------------------------------------------
    def loss(self, ctx: Tensor, td: TensorDictBase, gt: Tensor, gt_mask: Tensor | None = None):
        """TNT losses against ``gt [B, T, 4]`` (valid steps ``gt_mask [B, T]``).

        Returns a dict of per-sample tensors ``[B]``: ``target``, ``offset``, ``traj``, ``score``
        and their weighted sum ``total``; samples without a valid endpoint skip the endpoint terms.
        """
        cfg = self.cfg
        if gt.shape[1:] != (cfg.future_steps, PLAN_FEATURES):
            raise ValueError(
                f"ground truth has shape {tuple(gt.shape)}, expected [B, {cfg.future_steps}, 4]"
            )
        if gt_mask is None:
            gt_mask = torch.ones(gt.shape[:2], dtype=torch.bool, device=gt.device)
        gt_mask = gt_mask.bool()
        gt = torch.where(gt_mask.unsqueeze(-1), gt, torch.zeros_like(gt))
        b = gt.shape[0]
        rows = torch.arange(b, device=gt.device)
        end_ok = gt_mask[:, -1]
        gt_end = gt[:, -1, :2]

        # 1-2. target classification on the candidate closest to the true endpoint + its offset
        cands = build_candidates(td, cfg)
        logits, offsets = self.target_scores(ctx, cands)
        dist = (cands.xy - gt_end.unsqueeze(1)).norm(dim=-1).masked_fill(~cands.mask, float("inf"))
        label = dist.argmin(dim=1)
        has_cand = cands.mask.any(dim=1) & end_ok
        ce = F.cross_entropy(logits, label, reduction="none")
        off_pred = offsets[rows, label]
        off_true = gt_end - cands.xy[rows, label]
        off_loss = F.smooth_l1_loss(off_pred, off_true, reduction="none").sum(-1)
        zero = torch.zeros_like(ce)
        ce, off_loss = torch.where(has_cand, ce, zero), torch.where(has_cand, off_loss, zero)

        # 3. teacher-forced trajectory on the true endpoint (the last valid waypoint if truncated)
        last = gt_mask.float().cumsum(1).argmax(1)  # index of the last valid step
        tf_target = gt[rows, last, :2]
        traj = self.trajectory(ctx, tf_target)
        traj_loss = self._traj_error(traj, gt, gt_mask)

        # 4. scores of the top-M generated trajectories against a distance-based soft target
        top, top_valid, targets = self._top_targets(logits, offsets, cands)
        with torch.no_grad():
            trajs = self.trajectory(ctx, targets)
            d2 = ((trajs[..., :2] - gt[:, None, :, :2]) ** 2).sum(-1)
            d2 = d2.masked_fill(~gt_mask[:, None, :], 0.0).amax(-1)  # [B, M]
            soft = (-d2 / cfg.score_temperature).masked_fill(~top_valid, float("-inf")).softmax(1)
            soft = torch.nan_to_num(soft, nan=0.0)
        scores = self.score(ctx, trajs).masked_fill(~top_valid, NEG_INF)
        score_loss = -(soft * scores.log_softmax(dim=1)).sum(1)
        any_step = gt_mask.any(1)
        score_loss = torch.where(any_step & top_valid.any(1), score_loss, zero)

        total = cfg.w_target * ce + cfg.w_offset * off_loss + cfg.w_traj * traj_loss
        total = total + cfg.w_score * score_loss
        return {
            "total": total,
            "target": ce,
            "offset": off_loss,
            "traj": traj_loss,
            "score": score_loss,
        }

    def _traj_error(self, traj: Tensor, gt: Tensor, gt_mask: Tensor) -> Tensor:
        """Per-sample smooth-L1 over valid steps, in units of 1 m / heading_loss_unit / speed_loss_unit."""
        cfg = self.cfg
        err = torch.stack(
            [
                traj[..., 0] - gt[..., 0],
                traj[..., 1] - gt[..., 1],
                wrap_angle(traj[..., PLAN_HEADING] - gt[..., PLAN_HEADING]) / cfg.heading_loss_unit,
                (traj[..., PLAN_SPEED] - gt[..., PLAN_SPEED]) / cfg.speed_loss_unit,
            ],
            dim=-1,
        )
        per_step = F.smooth_l1_loss(err, torch.zeros_like(err), reduction="none").sum(-1)
        per_step = per_step.masked_fill(~gt_mask, 0.0)
        return per_step.sum(1) / gt_mask.sum(1).clamp_min(1)


def average_displacement_error(plan: Tensor, gt: Tensor, gt_mask: Tensor | None = None) -> Tensor:
    """ADE ``[B]`` in metres over the valid steps."""
    err = (plan[..., :2] - gt[..., :2]).norm(dim=-1)
    if gt_mask is None:
        return err.mean(-1)
    gt_mask = gt_mask.bool()
    return err.masked_fill(~gt_mask, 0.0).sum(-1) / gt_mask.sum(-1).clamp_min(1)


__all__ = [
    "Candidates",
    "DecoderConfig",
    "TNTDecoder",
    "TNTOutput",
    "average_displacement_error",
    "build_candidates",
    "collision_mask",
    "constant_velocity_forecast",
    "contingency_masks",
    "current_agents",
    "distance_to_lanes",
    "offroad_mask",
    "select_trajectory",
]
