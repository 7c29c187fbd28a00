"""VectorNet scene encoder: one polyline subgraph token per scene element, then a transformer.

Token 0 is the ego; its output ``z_e^ego`` is what the CAPS quantiser clusters (paper, section
"Context Encoder"). Padding never matters: padded points are zeroed before any layer, excluded
from the max-pools, and padded tokens are excluded from attention through key padding masks.
There is no positional encoding over tokens, so the ego token is invariant to the order of the
agents and of the map polylines (only a per-type embedding tells ego/agent/map/route apart).

The scene dims are the sample contract's (``caps_rl.sim.contract``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import Tensor, nn

from caps_rl.sim.contract import (
    AGENT_FEATURES,
    EGO_FEATURES,
    FUTURE_STEPS,
    MAP_FEATURES,
    PLAN_FEATURES,
    REPLAN_DT,
)

HORIZON_S = FUTURE_STEPS * REPLAN_DT  # [s] plan horizon, used to normalise time features
N_BOUNDARY_TYPES = 3  # map boundary type: 0 none, 1 striped, 2 continuous
PAD_BIAS = -1e9  # attention logit added for a padded key (float32 exp of it is exactly 0)

# Feature indices inside the contract's feature axes.
# ego_past: x, y, cos h, sin h, speed, accel, yaw rate
EGO_X, EGO_Y, EGO_COS, EGO_SIN, EGO_SPEED, EGO_ACCEL, EGO_YAW_RATE = range(7)
# agents_past / agents_future: x, y, cos h, sin h, speed, length, width, is_vehicle, is_static
AG_X, AG_Y, AG_COS, AG_SIN, AG_SPEED, AG_LENGTH, AG_WIDTH, AG_IS_VEHICLE, AG_IS_STATIC = range(9)
# map: x, y, dx, dy, on_route, speed_limit [m/s], boundary type
MAP_X, MAP_Y, MAP_DX, MAP_DY, MAP_ON_ROUTE, MAP_SPEED_LIMIT, MAP_BOUNDARY = range(7)
# ego_future / expert_plan / plan: x, y, heading, speed
PLAN_X, PLAN_Y, PLAN_HEADING, PLAN_SPEED = range(4)

# Token types (index of the learned type embedding).
TOKEN_EGO, TOKEN_AGENT, TOKEN_MAP, TOKEN_ROUTE = range(4)

# Per-point input widths of the subgraphs (see the _*_points builders).
EGO_POINT_DIM = EGO_FEATURES + 4  # + dx, dy to previous step, time, is_future
AGENT_POINT_DIM = AGENT_FEATURES + 4  # + dx, dy to previous step, time, is_future
MAP_POINT_DIM = (
    2 + 2 + 1 + 1 + 1 + N_BOUNDARY_TYPES + 2
)  # xy, dir, |d|, on_route, limit, type, next
ROUTE_POINT_DIM = 4  # x, y, dx, dy to the next point


def _check_positive(name: str, value, kind=int) -> None:
    if not isinstance(value, kind) or isinstance(value, bool) or value <= 0:
        raise ValueError(f"{name} must be a positive {kind.__name__}, got {value!r}")


@dataclass
class EncoderConfig:
    """VectorNet + transformer sizes and the context switches (stage I futures, ablations)."""

    d_model: int = 128
    n_heads: int = 4
    n_layers: int = 3  # transformer layers over tokens
    subgraph_layers: int = 3  # VectorNet polyline subgraph depth
    dim_feedforward: int = 256
    dropout: float = 0.0
    use_future: bool = False  # stage I: ego and agent polylines also carry the hindsight futures
    use_agents: bool = True  # False: ablation `no_agents` (agent tokens removed)
    use_map: bool = (
        True  # False: with use_agents=False, ablation `no_agents_map` (map+route removed)
    )
    pos_scale: float = 20.0  # [m] positions are divided by this
    speed_scale: float = 10.0  # [m/s] speeds are divided by this
    accel_scale: float = 3.0  # [m/s2]
    size_scale: float = 5.0  # [m] agent length / width

    def __post_init__(self) -> None:
        for name in ("d_model", "n_heads", "n_layers", "subgraph_layers", "dim_feedforward"):
            _check_positive(f"EncoderConfig.{name}", getattr(self, name))
        if self.d_model % 2:
            raise ValueError(
                f"EncoderConfig.d_model must be even (subgraph concat), got {self.d_model}"
            )
        if self.d_model % self.n_heads:
            raise ValueError(
                f"EncoderConfig.d_model={self.d_model} must be divisible by n_heads={self.n_heads}"
            )
        if not (0.0 <= self.dropout < 1.0):
            raise ValueError(f"EncoderConfig.dropout must be in [0, 1), got {self.dropout!r}")
        for name in ("pos_scale", "speed_scale", "accel_scale", "size_scale"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value <= 0:
                raise ValueError(f"EncoderConfig.{name} must be a positive number, got {value!r}")
        for name in ("use_future", "use_agents", "use_map"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(
                    f"EncoderConfig.{name} must be a bool, got {getattr(self, name)!r}"
                )


def masked_max(x: Tensor, mask: Tensor) -> Tensor:
    """Max over dim -2 of ``x [..., P, D]`` using only points where ``mask [..., P]``; 0 if none."""
    filled = x.masked_fill(~mask.unsqueeze(-1), float("-inf"))
    pooled = filled.amax(dim=-2)
    return torch.where(mask.any(dim=-1, keepdim=True), pooled, torch.zeros_like(pooled))


def _max_over_points(x: Tensor) -> Tensor:
    """``x.amax(dim=-2)`` by pairwise ``maximum`` of halves: on CPU the strided reduction over
    20 points of 16 to 64 channels costs about 4x these five elementwise passes (measured)."""
    while x.shape[-2] > 1:
        half = x.shape[-2] // 2
        top = torch.maximum(x[..., :half, :], x[..., half : 2 * half, :])
        x = torch.cat([top, x[..., 2 * half :, :]], dim=-2) if x.shape[-2] % 2 else top
    return x.squeeze(-2)


class _PointMax(torch.autograd.Function):
    """Max-pool over points (dim -2) whose backward routes the gradient to the maxima.

    ``amax``'s backward splits the gradient evenly over ties; this one gives every tied point the
    whole gradient. The two agree wherever it matters: ties below a positive maximum do not
    exist; ties at 0 (padding, or a channel that ReLU zeroed everywhere) reach no parameter,
    because the mask or ReLU's zero slope stops them. Backward: one compare and one multiply,
    against amax's compare, count, divide and multiply.
    """

    @staticmethod
    def forward(ctx, x: Tensor) -> Tensor:
        out = _max_over_points(x)
        ctx.save_for_backward(x, out)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        x, out = ctx.saved_tensors
        return (x == out.unsqueeze(-2)) * grad.unsqueeze(-2)


def masked_max_nonneg(x: Tensor, mask: Tensor) -> Tensor:
    """``masked_max`` for finite ``x >= 0`` (after a ReLU): zeroing the padding is then exact.

    Multiplying by the mask and a max-pool (``_PointMax``) is about 10x faster than
    ``masked_fill`` and ``max(...).values`` on CPU, with the same gradient (see ``_PointMax``).
    """
    x = x * mask.unsqueeze(-1)
    if torch.is_grad_enabled() and x.requires_grad:
        return _PointMax.apply(x)
    return _max_over_points(x)


def wrap_angle(a: Tensor) -> Tensor:
    """Angle wrapped to (-pi, pi]."""
    return torch.atan2(torch.sin(a), torch.cos(a))


class PolylineSubgraph(nn.Module):
    """VectorNet subgraph: ``layers`` x (shared point MLP -> masked max-pool -> concat) -> max-pool.

    VectorNet feeds ``concat(h_i, maxpool(h_i))`` to the next layer's linear map. Computed here
    as ``W_h h_i + W_p maxpool(h_i)`` (the same function) so the pooled half is projected once
    per polyline instead of being copied to every point; and the final max-pool of
    ``concat(h_L, maxpool(h_L))`` is ``maxpool(h_L)`` twice, so the output head reads it once.
    """

    def __init__(self, in_dim: int, d_model: int, layers: int = 3) -> None:
        super().__init__()
        half = d_model // 2
        self.point_proj = nn.ModuleList(
            nn.Linear(in_dim if i == 0 else half, half) for i in range(layers)
        )
        self.pool_proj = nn.ModuleList(nn.Linear(half, half, bias=False) for _ in range(layers - 1))
        self.norms = nn.ModuleList(nn.LayerNorm(half) for _ in range(layers))
        self.out = nn.Linear(half, d_model)

    def forward(self, points: Tensor, mask: Tensor) -> Tensor:
        """``points [..., P, F]``, ``mask [..., P]`` -> one feature per polyline ``[..., d_model]``."""
        h = torch.where(mask.unsqueeze(-1), points, torch.zeros_like(points))
        pooled = None
        for i, (proj, norm) in enumerate(zip(self.point_proj, self.norms, strict=True)):
            pre = proj(h)
            if pooled is not None:
                pre = pre + self.pool_proj[i - 1](pooled).unsqueeze(-2)
            h = norm(pre)
            h = torch.relu_(h) if not (torch.is_grad_enabled() and h.requires_grad) else h.relu()
            pooled = masked_max_nonneg(h, mask)
        return self.out(pooled)


def _require(td: TensorDictBase, key: str, trailing: tuple[int | None, ...]) -> Tensor:
    """Fetch ``td[key]`` and check its trailing dims (None = any size) with an error naming both."""
    if key not in td.keys():
        raise KeyError(f"scene TensorDict is missing key {key!r}")
    value = td.get(key)
    nb = td.batch_dims
    shape = tuple(value.shape[nb:])
    ok = len(shape) == len(trailing) and all(
        t is None or s == t for s, t in zip(shape, trailing, strict=True)
    )
    if not ok:
        raise ValueError(f"scene key {key!r} has per-sample shape {shape}, expected {trailing}")
    return value


def _step_deltas(xy: Tensor, mask: Tensor) -> Tensor:
    """Displacement from the previous step along dim -2 (0 where either step is invalid)."""
    prev = torch.cat([xy[..., :1, :], xy[..., :-1, :]], dim=-2)
    prev_mask = torch.cat([torch.zeros_like(mask[..., :1]), mask[..., :-1]], dim=-1)
    delta = xy - prev
    return torch.where((mask & prev_mask).unsqueeze(-1), delta, torch.zeros_like(delta))


def _next_deltas(xy: Tensor, mask: Tensor) -> Tensor:
    """Displacement to the next point along dim -2 (0 where either point is invalid)."""
    nxt = torch.cat([xy[..., 1:, :], xy[..., -1:, :]], dim=-2)
    next_mask = torch.cat([mask[..., 1:], torch.zeros_like(mask[..., :1])], dim=-1)
    delta = nxt - xy
    return torch.where((mask & next_mask).unsqueeze(-1), delta, torch.zeros_like(delta))


def _time_features(n: int, future: bool, like: Tensor) -> Tensor:
    """Time of each step relative to now, over the plan horizon, and an is_future flag: ``[n, 2]``."""
    steps = torch.arange(n, dtype=like.dtype, device=like.device)
    t = (steps + 1) * REPLAN_DT if future else (steps - (n - 1)) * REPLAN_DT
    flag = torch.full_like(t, 1.0 if future else 0.0)
    return torch.stack([t / HORIZON_S, flag], dim=-1)


class VectorNetEncoder(nn.Module):
    """Scene TensorDict ``[B]`` -> tokens ``[B, 1 + N + M + 1, d_model]`` and their validity mask."""

    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or EncoderConfig()
        d = cfg.d_model
        self.ego_subgraph = PolylineSubgraph(EGO_POINT_DIM, d, cfg.subgraph_layers)
        self.agent_subgraph = (
            PolylineSubgraph(AGENT_POINT_DIM, d, cfg.subgraph_layers) if cfg.use_agents else None
        )
        self.map_subgraph = (
            PolylineSubgraph(MAP_POINT_DIM, d, cfg.subgraph_layers) if cfg.use_map else None
        )
        self.route_subgraph = (
            PolylineSubgraph(ROUTE_POINT_DIM, d, cfg.subgraph_layers) if cfg.use_map else None
        )
        self.type_embedding = nn.Embedding(4, d)
        self.token_norm = nn.LayerNorm(d)
        layer = nn.TransformerEncoderLayer(
            d,
            cfg.n_heads,
            cfg.dim_feedforward,
            cfg.dropout,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.transformer = nn.TransformerEncoder(
            layer, cfg.n_layers, norm=nn.LayerNorm(d), enable_nested_tensor=False
        )

    @property
    def d_model(self) -> int:
        return self.cfg.d_model

    # --- 1. per-element point features -------------------------------------------------------
    def _ego_points(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        cfg = self.cfg
        past = _require(td, "ego_past", (None, EGO_FEATURES))
        n_past = past.shape[-2]
        past_mask = torch.ones(past.shape[:-1], dtype=torch.bool, device=past.device)
        xy, cos_sin = past[..., :2], past[..., EGO_COS : EGO_SIN + 1]
        speed, accel, yaw_rate = past[..., EGO_SPEED], past[..., EGO_ACCEL], past[..., EGO_YAW_RATE]
        future_flag = False
        if cfg.use_future:
            fut = _require(td, "ego_future", (None, PLAN_FEATURES))
            fut_mask = _require(td, "ego_future_mask", (fut.shape[-2],)).bool()
            fut = torch.where(fut_mask.unsqueeze(-1), fut, torch.zeros_like(fut))
            heading = fut[..., PLAN_HEADING]
            # Hindsight futures carry no accel / yaw rate: difference them at 0.2 s, starting from now.
            now_heading = torch.atan2(past[..., -1:, EGO_SIN], past[..., -1:, EGO_COS])
            prev_heading = torch.cat([now_heading, heading[..., :-1]], dim=-1)
            prev_speed = torch.cat([past[..., -1:, EGO_SPEED], fut[..., :-1, PLAN_SPEED]], dim=-1)
            fut_accel = (fut[..., PLAN_SPEED] - prev_speed) / REPLAN_DT
            fut_yaw = wrap_angle(heading - prev_heading) / REPLAN_DT
            xy = torch.cat([xy, fut[..., :2]], dim=-2)
            cos_sin = torch.cat([cos_sin, torch.stack([heading.cos(), heading.sin()], -1)], dim=-2)
            speed = torch.cat([speed, fut[..., PLAN_SPEED]], dim=-1)
            accel = torch.cat([accel, fut_accel], dim=-1)
            yaw_rate = torch.cat([yaw_rate, fut_yaw], dim=-1)
            past_mask = torch.cat([past_mask, fut_mask], dim=-1)
            future_flag = True
        mask = past_mask
        time = _time_features(n_past, False, past)
        if future_flag:
            time = torch.cat([time, _time_features(xy.shape[-2] - n_past, True, past)], dim=0)
        time = time.expand(*xy.shape[:-1], 2)
        feats = torch.cat(
            [
                xy / cfg.pos_scale,
                cos_sin,
                (speed / cfg.speed_scale).unsqueeze(-1),
                (accel / cfg.accel_scale).unsqueeze(-1),
                yaw_rate.unsqueeze(-1),
                _step_deltas(xy, mask) / cfg.pos_scale,
                time,
            ],
            dim=-1,
        )
        return feats, mask

    def _agent_points(
        self, td: TensorDictBase, pack: bool = False
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Agent point features ``[B, N, P, F]``, point mask, agent validity ``[B, N]``, index.

        pack: features only of the agents valid in their own sample, ``[n_valid, P, F]``, with
        ``index`` their flat slots in ``[B, N']`` (see ``_pack``); else index is None.
        """
        cfg = self.cfg
        past = _require(td, "agents_past", (None, None, AGENT_FEATURES))
        n_agents, n_past = past.shape[-3], past.shape[-2]
        present = _require(td, "agents_mask", (n_agents,)).bool()
        mask = _require(td, "agents_past_mask", (n_agents, n_past)).bool() & present.unsqueeze(-1)
        feats, time = past, _time_features(n_past, False, past)
        if cfg.use_future:
            fut = _require(td, "agents_future", (n_agents, None, AGENT_FEATURES))
            fut_mask = _require(td, "agents_future_mask", (n_agents, fut.shape[-2])).bool()
            feats = torch.cat([feats, fut], dim=-2)
            mask = torch.cat([mask, fut_mask & present.unsqueeze(-1)], dim=-1)
            time = torch.cat([time, _time_features(fut.shape[-2], True, past)], dim=0)
        valid = present & mask.any(dim=-1)
        index = None
        if pack:
            valid, index, (feats, mask) = _pack(valid, feats, mask)
        feats = torch.where(mask.unsqueeze(-1), feats, torch.zeros_like(feats))
        xy = feats[..., :2]
        scale = feats.new_ones(AGENT_FEATURES)
        scale[[AG_X, AG_Y]] = cfg.pos_scale
        scale[AG_SPEED] = cfg.speed_scale
        scale[[AG_LENGTH, AG_WIDTH]] = cfg.size_scale
        out = torch.cat(
            [feats / scale, _step_deltas(xy, mask) / cfg.pos_scale, time.expand(*xy.shape[:-1], 2)],
            dim=-1,
        )
        return out, mask, valid, index

    def _map_points(
        self, td: TensorDictBase, pack: bool = False
    ) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """Polyline point features, point mask, polyline validity ``[B, M]``, index (as agents)."""
        cfg = self.cfg
        m = _require(td, "map", (None, None, MAP_FEATURES))
        mask = _require(td, "map_mask", tuple(m.shape[-3:-1])).bool()
        valid, index = mask.any(dim=-1), None
        if pack:
            valid, index, (m, mask) = _pack(valid, m, mask)
        m = torch.where(mask.unsqueeze(-1), m, torch.zeros_like(m))
        xy = m[..., MAP_X : MAP_Y + 1]
        d = m[..., MAP_DX : MAP_DY + 1]
        d_norm = d.norm(dim=-1, keepdim=True)
        direction = d / d_norm.clamp_min(1e-6)  # robust to dx, dy given as unit vectors or metres
        boundary = m[..., MAP_BOUNDARY].round().long().clamp(0, N_BOUNDARY_TYPES - 1)
        feats = torch.cat(
            [
                xy / cfg.pos_scale,
                direction,
                d_norm / cfg.pos_scale,
                m[..., MAP_ON_ROUTE : MAP_ON_ROUTE + 1],
                m[..., MAP_SPEED_LIMIT : MAP_SPEED_LIMIT + 1] / cfg.speed_scale,
                nn.functional.one_hot(boundary, N_BOUNDARY_TYPES).to(m.dtype),
                _next_deltas(xy, mask) / cfg.pos_scale,
            ],
            dim=-1,
        )
        return feats, mask, valid, index

    def _route_points(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        cfg = self.cfg
        route = _require(td, "route", (None, 2))
        mask = _require(td, "route_mask", (route.shape[-2],)).bool()
        route = torch.where(mask.unsqueeze(-1), route, torch.zeros_like(route))
        # no index feature: it would depend on the padded length; xy + direction carry the order
        feats = torch.cat(
            [route / cfg.pos_scale, _next_deltas(route, mask) / cfg.pos_scale], dim=-1
        )
        return feats, mask

    # --- 2. tokens and transformer -------------------------------------------------------------
    def _tokens(self, td: TensorDictBase, drop_padding: bool) -> tuple[Tensor, Tensor]:
        """Input tokens ``[B, T, d]`` (type-embedded, normalised; padded ones zero) and ``valid``.

        drop_padding: leave out the agents and polylines padded in every sample of the batch (their
        tokens are masked keys everywhere), and run the subgraphs only on the agents and polylines
        valid in their own sample (a quarter of the map, half of the agents are padding), without
        the points padded in all of them. Valid tokens come out the same; padded ones are zero.
        """
        if td.batch_dims != 1:
            raise ValueError(
                f"encoder expects a scene TensorDict with batch dims [B], got {td.batch_size}"
            )
        ego_pts, ego_mask = self._ego_points(td)
        b, dev = td.batch_size[0], ego_pts.device
        tokens = [self.ego_subgraph(ego_pts, ego_mask).unsqueeze(1)]
        types = [torch.full((1,), TOKEN_EGO, device=dev)]
        valid = [torch.ones(b, 1, dtype=torch.bool, device=dev)]
        elements = []
        if self.agent_subgraph is not None:
            elements.append((self._agent_points, self.agent_subgraph, TOKEN_AGENT))
        if self.map_subgraph is not None:
            elements.append((self._map_points, self.map_subgraph, TOKEN_MAP))
        for points, subgraph, token_type in elements:
            pts, mask, ok, index = points(td, pack=drop_padding)
            if drop_padding:  # only the elements valid in their own sample run the subgraph
                pts, mask = _drop_padded_points(pts, mask, point_dim=1)
                feats = _unpack(subgraph(pts, mask), index, ok.shape)
            else:
                feats = subgraph(pts, mask)
            tokens.append(feats)
            types.append(torch.full((ok.shape[1],), token_type, device=dev))
            valid.append(ok)
        if self.map_subgraph is not None:
            pts, mask = self._route_points(td)
            if drop_padding:
                pts, mask = _drop_padded_points(pts, mask, point_dim=1)
            tokens.append(self.route_subgraph(pts, mask).unsqueeze(1))
            types.append(torch.full((1,), TOKEN_ROUTE, device=dev))
            valid.append(mask.any(dim=-1, keepdim=True))
        x = torch.cat(tokens, dim=1)
        valid_t = torch.cat(valid, dim=1)
        x = self.token_norm(x + self.type_embedding(torch.cat(types)))
        return torch.where(valid_t.unsqueeze(-1), x, torch.zeros_like(x)), valid_t

    def forward(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Returns ``tokens [B, T, d]`` (token 0 = ego) and ``valid [B, T]`` (padded tokens False).

        T = 1 + N + M + 1 for the contract's N agent and M polyline slots, padded ones included.
        """
        x, valid = self._tokens(td, drop_padding=False)
        return self.transformer(x, src_key_padding_mask=~valid), valid

    def encode_ego(self, td: TensorDictBase) -> Tensor:
        """``z_e^ego [B, d_model]``: the ego token after the transformer, ``forward(td)[0][:, 0]``.

        Computed more cheaply than the full forward, with the same value: padding is dropped
        (``_tokens``), and the last layer updates only the ego token, the only one read after it.
        """
        x, valid = self._tokens(td, drop_padding=True)
        pad = ~valid
        *layers, last = self.transformer.layers
        for layer in layers:
            x = _encoder_layer(layer, x, pad)
        ego = _encoder_layer(last, x, pad, ego_only=True)
        norm = self.transformer.norm
        return (ego if norm is None else norm(ego))[:, 0]


def _pack(valid: Tensor, *tensors: Tensor) -> tuple[Tensor, Tensor, list[Tensor]]:
    """The elements (dim 1) of ``valid [B, E]`` that are valid in their own sample, packed.

    Elements padded in every sample are dropped from the token axis first: returns the validity
    ``[B, E']`` over the kept elements, the flat index ``[n]`` of the valid ones in ``[B * E']``
    and each of ``tensors [B, E, ...]`` cut to ``[n, ...]``.
    """
    keep = valid.any(dim=0).nonzero().squeeze(-1)
    if keep.numel() < valid.shape[1]:
        valid = valid.index_select(1, keep)
        tensors = tuple(t.index_select(1, keep) for t in tensors)
    index = valid.flatten().nonzero().squeeze(-1)
    return valid, index, [t.flatten(0, 1).index_select(0, index) for t in tensors]


def _unpack(feats: Tensor, index: Tensor, shape: torch.Size) -> Tensor:
    """Packed ``feats [n, d]`` back into token slots ``[*shape, d]`` (``_pack``'s index); 0 elsewhere."""
    out = feats.new_zeros(shape.numel(), feats.shape[-1])
    return out.index_copy(0, index, feats).view(*shape, feats.shape[-1])


def _drop_padded_points(pts: Tensor, mask: Tensor, point_dim: int) -> tuple[Tensor, Tensor]:
    """Without the points padded in every polyline of every sample (at least one point kept, so
    that the max-pools stay defined)."""
    used = mask.flatten(0, point_dim - 1).any(dim=0)
    if bool(used.all()):
        return pts, mask
    keep = used.nonzero().squeeze(-1)
    if keep.numel() == 0:
        keep = keep.new_zeros(1)
    return pts.index_select(point_dim, keep), mask.index_select(point_dim, keep)


class _Attention(torch.autograd.Function):
    """``softmax(q k^T + bias) v`` for ``q [BH, Tq, dh]`` (pre-scaled), ``k, v [BH, Tk, dh]``.

    Every product is taken in the orientation whose output is token-wide, not head-wide: with
    heads of 8 channels, MKL's batched ``[66, 66] @ [66, 8]`` costs about 4x ``[8, 66] @ [66, 66]``
    (measured), and autograd's own backward of the plain expression has three such products.
    """

    @staticmethod
    def forward(ctx, q: Tensor, k: Tensor, v: Tensor, bias: Tensor) -> Tensor:
        attn = torch.baddbmm(bias, q, k.transpose(1, 2)).softmax(dim=-1)  # [BH, Tq, Tk]
        ctx.save_for_backward(q, k, v, attn)
        return torch.bmm(v.transpose(1, 2), attn.transpose(1, 2)).transpose(1, 2)

    @staticmethod
    def backward(ctx, grad: Tensor):
        q, k, v, attn = ctx.saved_tensors
        grad_v = torch.bmm(grad.transpose(1, 2), attn).transpose(1, 2)
        grad_attn = torch.bmm(grad, v.transpose(1, 2))
        grad_s = torch._softmax_backward_data(grad_attn, attn, -1, attn.dtype)
        grad_q = torch.bmm(k.transpose(1, 2), grad_s.transpose(1, 2)).transpose(1, 2)
        grad_k = torch.bmm(q.transpose(1, 2), grad_s).transpose(1, 2)
        return grad_q, grad_k, grad_v, None


def _attention(mha: nn.MultiheadAttention, query: Tensor, source: Tensor, pad: Tensor) -> Tensor:
    """``mha(query, source, source, key_padding_mask=pad)[0]`` in explicit products (``_Attention``).

    With 50 to 70 tokens and heads of 8 to 32 channels, CPU SDPA's flash kernel costs more than
    these (measured, forward + backward); the weights and the function are the module's. Every
    query must see at least one valid key (the ego token always is one).
    """
    d, heads = mha.embed_dim, mha.num_heads
    w, bias = mha.in_proj_weight, mha.in_proj_bias
    q = F.linear(query, w[:d], bias[:d])
    k, v = F.linear(source, w[d:], bias[d:]).chunk(2, dim=-1)
    b, tq, tk = query.shape[0], query.shape[1], source.shape[1]
    q = q.view(b, tq, heads, -1).transpose(1, 2)
    q = (q * q.shape[-1] ** -0.5).flatten(0, 1)  # [B * H, Tq, dh]
    k = k.view(b, tk, heads, -1).transpose(1, 2).flatten(0, 1)
    v = v.view(b, tk, heads, -1).transpose(1, 2).flatten(0, 1)
    # a finite bias: exp underflows to exactly 0 all the same, and CPU softmax is 1.5x slower
    # on rows holding -inf (measured)
    key_bias = torch.zeros(pad.shape, dtype=q.dtype, device=q.device).masked_fill_(pad, PAD_BIAS)
    key_bias = key_bias.repeat_interleave(heads, dim=0).unsqueeze(1)  # [B * H, 1, Tk]
    if mha.training and mha.dropout > 0:  # dropout on the weights: autograd's plain expression
        attn = torch.baddbmm(key_bias, q, k.transpose(1, 2)).softmax(dim=-1)
        out = torch.bmm(F.dropout(attn, mha.dropout), v)
    else:
        out = _Attention.apply(q, k, v, key_bias)
    return mha.out_proj(out.reshape(b, heads, tq, -1).transpose(1, 2).reshape(b, tq, d))


def _encoder_layer(
    layer: nn.TransformerEncoderLayer, x: Tensor, pad: Tensor, ego_only: bool = False
) -> Tensor:
    """A pre-norm encoder layer (``layer(x, src_key_padding_mask=pad)``) through ``_attention``.

    ego_only: the output of token 0 alone (``[B, 1, d]``): ego queries, all keys.
    """
    h = layer.norm1(x)
    query = h[:, :1] if ego_only else h
    x = (x[:, :1] if ego_only else x) + layer.dropout1(_attention(layer.self_attn, query, h, pad))
    ff = layer.linear2(layer.dropout(layer.activation(layer.linear1(layer.norm2(x)))))
    return x + layer.dropout2(ff)


__all__ = [
    "HORIZON_S",
    "EncoderConfig",
    "PolylineSubgraph",
    "VectorNetEncoder",
    "masked_max",
    "wrap_angle",
]
