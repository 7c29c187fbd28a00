"""Scene tensors: the one place that turns highway-env objects into the scene TensorDict.

Contract: docs/design.md, "The sample contract" (shapes in caps_rl.sim.contract). One sample is
one TensorDict with empty batch dims, fixed shapes, padded elements zeroed and masked; one sample
per replan (0.2 s).

Frame convention. Every position, heading and vector is expressed in the **ego frame at the
sample's time**: ego at the origin, heading +x, and **+y to the driver's right**. This is simply
highway-env's own world convention kept as is (its world y axis points down the screen, headings
grow clockwise), so world -> ego is a pure rotation by -heading, no axis flip: a vehicle in the lane
to the ego's left has y < 0, a positive heading or yaw rate is a turn to the right.

Pieces:
- `SceneRecorder`: per-episode state, a ring buffer of the last `PAST_STEPS` frames (one per
  replan) of every road object, keyed by its persistent agent id (`scenario.agent_id`).
- Pure vectorised numpy functions (`select_agents`, `agents_tensor`, `ego_tensor`, `map_tensor`,
  `route_tensor`, `to_ego_frame`) and `build_scene` that assembles them.
- `fill_hindsight`: fills `ego_future` / `agents_future` of a whole episode afterwards.
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from highway_env.road.lane import CircularLane, LineType, SineLane, StraightLane
from highway_env.vehicle.kinematics import Vehicle
from tensordict import TensorDict

from caps_rl.sim.contract import (
    AGENT_FEATURES,
    FUTURE_STEPS,
    HINDSIGHT_KEY,
    MAP_FEATURES,
    META_SHAPES,
    N_AGENTS,
    N_POINTS,
    N_POLYLINES,
    PAD_ID,
    PAST_STEPS,
    PLAN_FEATURES,
    REPLAN_DT,
    ROUTE_POINTS,
    SCENE_SHAPES,
    UNLABELLED,
)
from caps_rl.sim.scenarios import FAMILIES, RARE_FAMILIES

# --- scene extent ----------------------------------------------------------------------------------
AGENT_RANGE_M = 100.0  # [m] agents farther than this from the ego are not selected
MAP_RANGE_M = 150.0  # [m] polylines with no point closer than this are not selected
SEGMENT_LENGTH_M = 40.0  # [m] lanes longer than this are split into segments of <= this length
ROUTE_SPACING_M = 5.0  # [m] spacing of the route-ahead points (point 0 = ego's projection)

# boundary type feature (the more restrictive of the lane's two side lines)
BOUNDARY_NONE, BOUNDARY_STRIPED, BOUNDARY_CONTINUOUS = 0, 1, 2
_LINE_TO_BOUNDARY = {
    LineType.NONE: BOUNDARY_NONE,
    LineType.STRIPED: BOUNDARY_STRIPED,
    LineType.CONTINUOUS: BOUNDARY_CONTINUOUS,
    LineType.CONTINUOUS_LINE: BOUNDARY_CONTINUOUS,
}


# recorder feature columns (world frame, physical units)
_X, _Y, _H, _V, _LEN, _WID, _STATIC = range(7)
_REC_FEATURES = 7


def empty_scene() -> TensorDict:
    """A scene with every key at its contract shape and dtype (for specs and padding).

    All zeros except the "unset" markers: agents_id = PAD_ID and cluster_id = UNLABELLED.
    """
    td = TensorDict(
        {k: torch.zeros(shape, dtype=dtype) for k, (shape, dtype) in SCENE_SHAPES.items()},
        batch_size=[],
    )
    td["agents_id"].fill_(PAD_ID)
    td["cluster_id"].fill_(UNLABELLED)
    td["meta"] = TensorDict(
        {k: torch.zeros(shape, dtype=dtype) for k, (shape, dtype) in META_SHAPES.items()},
        batch_size=[],
    )
    return td


# --- geometry ----------------------------------------------------------------------------------------


def wrap_to_pi(angle: np.ndarray) -> np.ndarray:
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def to_ego_frame(xy: np.ndarray, origin: np.ndarray, heading: float) -> np.ndarray:
    """World points [..., 2] -> ego frame (origin at `origin`, +x along `heading`, +y right)."""
    c, s = math.cos(heading), math.sin(heading)
    d = np.asarray(xy, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    out = np.empty(d.shape[:-1] + (2,))
    out[..., 0] = c * d[..., 0] + s * d[..., 1]
    out[..., 1] = -s * d[..., 0] + c * d[..., 1]
    return out


def _sq_dist(xy: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Squared distances [...] of points [..., 2] to `origin`: ``((xy - origin) ** 2).sum(-1)``
    term for term, without numpy's slow reduction over a length-2 axis."""
    dx, dy = xy[..., 0] - origin[0], xy[..., 1] - origin[1]
    return dx * dx + dy * dy


def rotate_to_ego(vec: np.ndarray, heading: float) -> np.ndarray:
    """World vectors [..., 2] (displacements, no translation) -> ego frame."""
    return to_ego_frame(vec, np.zeros(2), heading)


def project_on_polyline(polyline: np.ndarray, xy: np.ndarray) -> float:
    """Arc length [m] of the orthogonal projection of `xy` on the nearest segment of `polyline`."""
    p = np.asarray(polyline, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"route_polyline must be [K>=2, 2], got shape {p.shape}")
    a, b = p[:-1], p[1:]
    ab = b - a
    seg_len2 = np.maximum((ab**2).sum(-1), 1e-12)
    t = np.clip(((np.asarray(xy) - a) * ab).sum(-1) / seg_len2, 0.0, 1.0)
    d2 = ((a + t[:, None] * ab - xy) ** 2).sum(-1)
    i = int(np.argmin(d2))
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt(seg_len2))])
    return float(cum[i] + t[i] * math.sqrt(seg_len2[i]))


# --- recorder ------------------------------------------------------------------------------------------


class SceneRecorder:
    """Ring buffer of the last PAST_STEPS frames (one per replan) of every road object.

    State per frame and object, keyed by persistent agent id: world x, y, heading, speed, length,
    width, is_static; plus the ego's accel and yaw rate by finite differences between frames.
    Call `reset()` at the start of an episode and `record(scenario)` at every replan (also the
    first, right after reset), then `build_scene`.
    """

    def __init__(self, capacity: int = 64) -> None:
        self._capacity0 = capacity
        self.reset()

    def reset(self) -> None:
        cap = self._capacity0
        self._rows: dict[int, int] = {}
        self._row_ids = np.full(cap, PAD_ID, dtype=np.int64)
        self._buf = np.zeros((cap, PAST_STEPS, _REC_FEATURES), dtype=np.float64)
        self._valid = np.zeros((cap, PAST_STEPS), dtype=bool)
        self._ego_dyn = np.zeros((PAST_STEPS, 2), dtype=np.float64)  # accel, yaw rate
        self._times = np.zeros(PAST_STEPS, dtype=np.float64)
        self._slot = -1
        self.n_frames = 0
        self.ego_id: int | None = None
        # per-episode caches (road network and route are static within an episode)
        self._lane_attrs: tuple[Any, np.ndarray, np.ndarray] | None = None
        self._route_cache: tuple[Any, np.ndarray, np.ndarray] | None = None

    # ring-buffer bookkeeping
    @property
    def order(self) -> np.ndarray:
        """Buffer slots of the PAST_STEPS frames, oldest first, last = now."""
        return (self._slot + 1 + np.arange(PAST_STEPS)) % PAST_STEPS

    @property
    def time_s(self) -> float:
        if self.n_frames == 0:
            raise ValueError("SceneRecorder has no frame: call record(scenario) first")
        return float(self._times[self._slot])

    def _row_of(self, agent_id: int) -> int:
        row = self._rows.get(agent_id)
        if row is None:
            row = len(self._rows)
            if row >= len(self._row_ids):
                self._grow()
            self._rows[agent_id] = row
            self._row_ids[row] = agent_id
        return row

    def _grow(self) -> None:
        n = len(self._row_ids)
        self._row_ids = np.concatenate([self._row_ids, np.full(n, PAD_ID, dtype=np.int64)])
        self._buf = np.concatenate([self._buf, np.zeros_like(self._buf)])
        self._valid = np.concatenate([self._valid, np.zeros_like(self._valid)])

    def record(self, scenario) -> None:
        """Append the scenario's current state as the newest frame."""
        self.append(*self.read(scenario))

    def read(self, scenario) -> tuple[np.ndarray, np.ndarray, float]:
        """The scenario's current truth: (ids [1 + K], states [1 + K, 7], time [s]); the ego first,
        then `scenario.others` in their order; world frame, the recorder's feature columns."""
        ego = scenario.ego
        objects = [ego, *scenario.others]
        ids = np.fromiter(
            (int(scenario.agent_id(o)) for o in objects), dtype=np.int64, count=len(objects)
        )
        feats = np.array(
            [
                (
                    o.position[0],
                    o.position[1],
                    o.heading,
                    o.speed,
                    o.LENGTH,
                    o.WIDTH,
                    0.0 if isinstance(o, Vehicle) else 1.0,
                )
                for o in objects
            ],
            dtype=np.float64,
        )
        bad = ~np.isfinite(feats).all(axis=1)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(
                f"road object with agent id {ids[i]} has a non-finite state "
                f"(x, y, heading, speed, length, width) = {feats[i, :6].tolist()}"
            )
        t = float(getattr(scenario, "time_s", self.n_frames * REPLAN_DT))
        return ids, feats, t

    def append(self, ids: np.ndarray, feats: np.ndarray, t: float) -> None:
        """Append one frame: `ids` [1 + K] (the ego first) and their states [1 + K, 7] at time t."""
        if self.ego_id is None:
            self.ego_id = int(ids[0])
        elif ids[0] != self.ego_id:
            raise ValueError(
                f"ego agent id changed from {self.ego_id} to {int(ids[0])} within an episode"
            )
        rows = np.fromiter((self._row_of(int(i)) for i in ids), dtype=np.int64, count=len(ids))
        prev = self._slot
        self._slot = (self._slot + 1) % PAST_STEPS
        self._valid[:, self._slot] = False
        self._buf[rows, self._slot] = feats
        self._valid[rows, self._slot] = True
        self._times[self._slot] = t
        if self.n_frames == 0:
            self._ego_dyn[self._slot] = 0.0
        else:
            dt = t - self._times[prev]
            dt = dt if dt > 1e-9 else REPLAN_DT
            e = self._rows[self.ego_id]
            cur, old = self._buf[e, self._slot], self._buf[e, prev]
            self._ego_dyn[self._slot] = (
                (cur[_V] - old[_V]) / dt,
                float(wrap_to_pi(cur[_H] - old[_H])) / dt,
            )
        self.n_frames += 1

    # views used by build_scene
    def history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ids [K], states [K, PAST_STEPS, 7] world frame oldest first, valid [K, PAST_STEPS])."""
        k = len(self._rows)
        order = self.order
        return self._row_ids[:k], self._buf[:k][:, order], self._valid[:k][:, order]

    def ego_history(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(states [PAST_STEPS, 7], dyn [PAST_STEPS, 2] accel + yaw rate, valid [PAST_STEPS])."""
        if self.ego_id is None:
            raise ValueError("SceneRecorder has no frame: call record(scenario) first")
        e = self._rows[self.ego_id]
        order = self.order
        return self._buf[e][order], self._ego_dyn[order], self._valid[e][order]


# --- map cache ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LaneSegments:
    """Static samples of every lane of a road network, split into N_POINTS-point segments."""

    lane_index: list  # [L] highway-env LaneIndex (from, to, id)
    boundary: np.ndarray  # [L] int, BOUNDARY_*
    seg_lane: np.ndarray  # [S] int, index into lane_index
    seg_xy: np.ndarray  # [S, N_POINTS, 2] world frame
    seg_centre: np.ndarray  # [S, 2]
    seg_radius: np.ndarray  # [S] max distance of a segment point to its centre


_LANE_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _sample_lane(lane, s: np.ndarray) -> np.ndarray:
    """Centreline points [n, 2] at arc lengths `s`; vectorised for the common lane classes."""
    kind = type(lane)
    if kind is StraightLane:
        return lane.start + s[:, None] * lane.direction
    if kind is SineLane:
        lat = lane.amplitude * np.sin(lane.pulsation * s + lane.phase)
        return lane.start + s[:, None] * lane.direction + lat[:, None] * lane.direction_lateral
    if kind is CircularLane:
        phi = lane.direction * s / lane.radius + lane.start_phase
        return lane.center + lane.radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    return np.array([lane.position(float(si), 0.0) for si in s], dtype=np.float64)


def lane_segments(network) -> LaneSegments:
    """Segments of every lane of `network`, computed once per network (it is static)."""
    cached = _LANE_CACHE.get(network)
    if cached is not None:
        return cached
    lane_index, boundary, seg_lane, seg_xy = [], [], [], []
    for _from, tos in network.graph.items():
        for _to, lanes in tos.items():
            for i, lane in enumerate(lanes):
                li = len(lane_index)
                lane_index.append((_from, _to, i))
                types = lane.line_types or (LineType.STRIPED, LineType.STRIPED)
                boundary.append(max(_LINE_TO_BOUNDARY.get(t, BOUNDARY_NONE) for t in types))
                length = max(float(lane.length), 1e-3)
                n_seg = max(1, math.ceil(length / SEGMENT_LENGTH_M - 1e-9))
                s = np.linspace(0.0, length, n_seg * (N_POINTS - 1) + 1)
                pts = _sample_lane(lane, s)
                idx = np.arange(n_seg)[:, None] * (N_POINTS - 1) + np.arange(N_POINTS)
                seg_xy.append(pts[idx])
                seg_lane.append(np.full(n_seg, li, dtype=np.int64))
    if not lane_index:
        raise ValueError("road network has no lane")
    xy = np.concatenate(seg_xy).astype(np.float64)
    centre = xy.mean(axis=1)
    radius = np.sqrt(((xy - centre[:, None]) ** 2).sum(-1)).max(axis=1)
    out = LaneSegments(
        lane_index=lane_index,
        boundary=np.asarray(boundary, dtype=np.float64),
        seg_lane=np.concatenate(seg_lane),
        seg_xy=xy,
        seg_centre=centre,
        seg_radius=radius,
    )
    _LANE_CACHE[network] = out
    return out


# --- pure tensor builders ------------------------------------------------------------------------------------


def select_agents(
    xy_now: np.ndarray,
    present: np.ndarray,
    ego_xy: np.ndarray,
    n_max: int = N_AGENTS,
    max_range: float = AGENT_RANGE_M,
) -> np.ndarray:
    """Indices of the (at most n_max) nearest present agents within max_range, nearest first."""
    d = np.sqrt(_sq_dist(xy_now, ego_xy))
    d = np.where(present & (d <= max_range), d, np.inf)
    k = min(n_max, len(d))
    idx = np.argsort(d, kind="stable")[:k]
    return idx[np.isfinite(d[idx])]


def ego_tensor(states: np.ndarray, dyn: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """ego_past [PAST_STEPS, 7] in the current ego frame.

    Frames before the episode start have no record and there is no ego_past mask: they are
    extrapolated backwards at the oldest recorded pose and speed (the ego was already driving),
    with zero accel and yaw rate.
    """
    states = states.copy()
    dyn = dyn.copy()
    if not valid.all():
        first = int(np.argmax(valid))
        k = (first - np.arange(PAST_STEPS))[~valid]  # replans before the first record
        o = states[first]
        back = (k * REPLAN_DT * o[_V])[:, None] * np.array([math.cos(o[_H]), math.sin(o[_H])])
        states[~valid] = o
        states[~valid, _X : _Y + 1] -= back
        dyn[~valid] = 0.0
    now = states[-1]
    xy = to_ego_frame(states[:, _X : _Y + 1], now[_X : _Y + 1], now[_H])
    h = states[:, _H] - now[_H]
    return np.concatenate(
        [xy, np.cos(h)[:, None], np.sin(h)[:, None], states[:, _V : _V + 1], dyn], axis=-1
    )


def agents_tensor(
    states: np.ndarray, valid: np.ndarray, ego_pose: np.ndarray, n_slots: int = N_AGENTS
) -> tuple[np.ndarray, np.ndarray]:
    """(agents_past [n_slots, PAST_STEPS, 9], agents_past_mask) from selected world histories."""
    out = np.zeros((n_slots, PAST_STEPS, AGENT_FEATURES), dtype=np.float64)
    mask = np.zeros((n_slots, PAST_STEPS), dtype=bool)
    k = len(states)
    if k:
        xy = to_ego_frame(states[..., _X : _Y + 1], ego_pose[:2], ego_pose[2])
        h = states[..., _H] - ego_pose[2]
        static = states[..., _STATIC]
        feat = np.concatenate(
            [
                xy,
                np.cos(h)[..., None],
                np.sin(h)[..., None],
                states[..., _V : _WID + 1],
                (1.0 - static)[..., None],
                static[..., None],
            ],
            axis=-1,
        )
        out[:k] = np.where(valid[..., None], feat, 0.0)
        mask[:k] = valid
    return out, mask


def map_tensor(
    segs: LaneSegments,
    on_route: np.ndarray,
    speed_limit: np.ndarray,
    ego_pose: np.ndarray,
    n_max: int = N_POLYLINES,
    max_range: float = MAP_RANGE_M,
) -> tuple[np.ndarray, np.ndarray]:
    """(map [n_max, N_POINTS, 7], map_mask) of the nearest lane segments, in the ego frame.

    on_route and speed_limit are per lane [L] (aligned with segs.lane_index).
    """
    ego_xy = ego_pose[:2]
    near = np.sqrt(_sq_dist(segs.seg_centre, ego_xy)) - segs.seg_radius <= max_range
    cand = np.flatnonzero(near)
    out = np.zeros((n_max, N_POINTS, MAP_FEATURES), dtype=np.float64)
    mask = np.zeros((n_max, N_POINTS), dtype=bool)
    if len(cand) == 0:
        return out, mask
    d = np.sqrt(_sq_dist(segs.seg_xy[cand], ego_xy).min(axis=1))  # (sqrt is monotonic)
    keep = d <= max_range
    cand, d = cand[keep], d[keep]
    sel = cand[np.argsort(d, kind="stable")[:n_max]]
    k = len(sel)
    if k == 0:
        return out, mask
    xy = to_ego_frame(segs.seg_xy[sel], ego_xy, ego_pose[2])
    dxy = np.diff(xy, axis=1)
    dxy = np.concatenate([dxy, dxy[:, -1:]], axis=1)
    lane = segs.seg_lane[sel]
    ones = np.ones((k, N_POINTS, 1))
    out[:k] = np.concatenate(
        [
            xy,
            dxy,
            on_route[lane][:, None, None] * ones,
            speed_limit[lane][:, None, None] * ones,
            segs.boundary[lane][:, None, None] * ones,
        ],
        axis=-1,
    )
    mask[:k] = True
    return out, mask


def route_tensor(
    polyline: np.ndarray, cum_s: np.ndarray, s0: float, ego_pose: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(route [ROUTE_POINTS, 2], route_mask): points at s0 + k * ROUTE_SPACING_M along the route.

    Point 0 is the ego's projection on the route (its lateral offset tells how far off the route
    centre the ego is); points past the route's end are zero and masked.
    """
    s = s0 + ROUTE_SPACING_M * np.arange(ROUTE_POINTS)
    mask = s <= cum_s[-1] + 1e-6
    xy = np.empty((ROUTE_POINTS, 2))
    xy[:, 0] = np.interp(s, cum_s, polyline[:, 0])
    xy[:, 1] = np.interp(s, cum_s, polyline[:, 1])
    xy = to_ego_frame(xy, ego_pose[:2], ego_pose[2])
    return np.where(mask[:, None], xy, 0.0), mask


# --- assembly ------------------------------------------------------------------------------------------------


def _family_id(scenario) -> int:
    """FAMILIES.index(spec.family) (ScenarioSpec.family_id); -1 when the scenario has no spec."""
    spec = getattr(scenario, "spec", None)
    family_id = getattr(spec, "family_id", None)
    return -1 if family_id is None else int(family_id)


def _lane_attrs(recorder: SceneRecorder, scenario, segs: LaneSegments):
    """Per-lane on_route flag and speed limit, cached per episode (route and network are static)."""
    cached = recorder._lane_attrs
    if cached is not None and cached[0] is segs:
        return cached[1], cached[2]
    route_edges = {(li[0], li[1]) for li in (scenario.route or [])}
    on_route = np.array(
        [1.0 if (li[0], li[1]) in route_edges else 0.0 for li in segs.lane_index], dtype=np.float64
    )
    limit_fn = getattr(scenario, "speed_limit_mps", None)
    limits = np.array(
        [
            float(limit_fn(li))
            if limit_fn is not None
            else float(getattr(scenario.road.network.get_lane(li), "speed_limit", 0.0) or 0.0)
            for li in segs.lane_index
        ],
        dtype=np.float64,
    )
    recorder._lane_attrs = (segs, on_route, limits)
    return on_route, limits


def _route_arclength(recorder: SceneRecorder, scenario) -> tuple[np.ndarray, np.ndarray]:
    poly = scenario.route_polyline
    cached = recorder._route_cache
    if cached is not None and cached[0] is poly:
        return cached[1], cached[2]
    p = np.asarray(poly, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or len(p) < 2:
        raise ValueError(f"scenario.route_polyline must be [K>=2, 2], got shape {p.shape}")
    cum = np.concatenate([[0.0], np.cumsum(np.sqrt((np.diff(p, axis=0) ** 2).sum(-1)))])
    recorder._route_cache = (poly, p, cum)
    return p, cum


def agents_view(
    recorder: SceneRecorder, ego_pose: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(agents_past [N, 11, 9], agents_past_mask [N, 11], agents_id [N], agents_mask [N]) of the
    recorder's nearest present agents, in the ego frame of `ego_pose` (x, y, heading)."""
    ids, states, valid = recorder.history()
    present = valid[:, -1] & (ids != recorder.ego_id)
    sel = select_agents(states[:, -1, _X : _Y + 1], present, ego_pose[:2])
    agents_past, agents_past_mask = agents_tensor(states[sel], valid[sel], ego_pose)
    agents_id = np.full(N_AGENTS, PAD_ID, dtype=np.int64)
    agents_id[: len(sel)] = ids[sel]
    agents_mask = np.zeros(N_AGENTS, dtype=bool)
    agents_mask[: len(sel)] = True
    return agents_past, agents_past_mask, agents_id, agents_mask


def build_scene(
    recorder: SceneRecorder,
    scenario,
    expert_plan: np.ndarray | torch.Tensor | None = None,
    meta: Mapping[str, Any] | None = None,
) -> TensorDict:
    """The scene TensorDict of the scenario's current state (the recorder's newest frame).

    `meta` may give family, seed, episode, step, critical; missing ones default to the scenario
    spec's family id and seed, episode 0, step = recorder frame index, critical False. ego_future and
    agents_future stay zero and masked until `fill_hindsight`.
    """
    if recorder.n_frames == 0:
        raise ValueError("SceneRecorder has no frame: call recorder.record(scenario) first")
    t_scn = getattr(scenario, "time_s", None)
    if t_scn is not None and abs(float(t_scn) - recorder.time_s) > 1e-6:
        raise ValueError(
            f"recorder's newest frame is at t={recorder.time_s:.3f} s but scenario.time_s="
            f"{float(t_scn):.3f} s: call recorder.record(scenario) before build_scene"
        )
    ego_states, ego_dyn, ego_valid = recorder.ego_history()
    now = ego_states[-1]
    ego_pose = np.array([now[_X], now[_Y], now[_H]])
    ego_past = ego_tensor(ego_states, ego_dyn, ego_valid)

    agents_past, agents_past_mask, agents_id, agents_mask = agents_view(recorder, ego_pose)

    segs = lane_segments(scenario.road.network)
    on_route, limits = _lane_attrs(recorder, scenario, segs)
    map_feat, map_mask = map_tensor(segs, on_route, limits, ego_pose)

    poly, cum = _route_arclength(recorder, scenario)
    progress = getattr(scenario, "progress_m", None)
    s0 = float(progress()) if callable(progress) else project_on_polyline(poly, ego_pose[:2])
    route, route_mask = route_tensor(poly, cum, s0, ego_pose)

    # float32 casts (the same rounding as torch's) and zeros in numpy: cheaper than torch's
    # dispatch for arrays this small
    f32 = np.float32
    if expert_plan is None:
        plan = torch.from_numpy(np.zeros((FUTURE_STEPS, PLAN_FEATURES), f32))
    else:
        plan = torch.from_numpy(np.asarray(expert_plan).astype(f32, copy=False))
        if plan.shape != (FUTURE_STEPS, PLAN_FEATURES):
            raise ValueError(
                f"expert_plan must have shape {(FUTURE_STEPS, PLAN_FEATURES)}, got {tuple(plan.shape)}"
            )

    meta = dict(meta or {})
    unknown = set(meta) - set(META_SHAPES)
    if unknown:
        raise ValueError(f"unknown meta keys {sorted(unknown)}; valid: {list(META_SHAPES)}")
    spec = getattr(scenario, "spec", None)
    meta.setdefault("family", _family_id(scenario))
    meta.setdefault("seed", int(getattr(spec, "seed", -1)))
    meta.setdefault("episode", 0)
    meta.setdefault("step", recorder.n_frames - 1)
    meta.setdefault("critical", False)

    return TensorDict(
        {
            "ego_past": torch.from_numpy(ego_past.astype(f32)),
            "ego_future": torch.from_numpy(np.zeros((FUTURE_STEPS, PLAN_FEATURES), f32)),
            "ego_future_mask": torch.from_numpy(np.zeros(FUTURE_STEPS, bool)),
            "expert_plan": plan,
            "agents_past": torch.from_numpy(agents_past.astype(f32)),
            "agents_past_mask": torch.from_numpy(agents_past_mask),
            "agents_mask": torch.from_numpy(agents_mask),
            "agents_id": torch.from_numpy(agents_id),
            "agents_future": torch.from_numpy(
                np.zeros((N_AGENTS, FUTURE_STEPS, AGENT_FEATURES), f32)
            ),
            "agents_future_mask": torch.from_numpy(np.zeros((N_AGENTS, FUTURE_STEPS), bool)),
            "map": torch.from_numpy(map_feat.astype(f32)),
            "map_mask": torch.from_numpy(map_mask),
            "route": torch.from_numpy(route.astype(f32)),
            "route_mask": torch.from_numpy(route_mask),
            "meta": TensorDict(
                {k: torch.tensor(meta[k], dtype=META_SHAPES[k][1]) for k in META_SHAPES},
                batch_size=[],
            ),
            "cluster_id": torch.tensor(UNLABELLED, dtype=torch.int16),
        },
        batch_size=[],
    )


# --- hindsight --------------------------------------------------------------------------------------------------


def _compose(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pose b [..., 3] given in frame a [..., 3] -> the frame a is given in."""
    c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return torch.stack([x, y, a[..., 2] + b[..., 2]], -1)


def _relative(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pose b [..., 3] expressed in frame a [..., 3] (both in the same frame)."""
    c, s = torch.cos(a[..., 2]), torch.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    h = torch.remainder(b[..., 2] - a[..., 2] + math.pi, 2 * math.pi) - math.pi
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, h], -1)


_HINDSIGHT_INPUTS = (
    "ego_past",
    "agents_past",
    "agents_past_mask",
    "agents_id",
    "agents_mask",
    ("meta", "step"),
    ("meta", "episode"),
)


def fill_hindsight(episode: TensorDict, final: TensorDict | None = None) -> TensorDict:
    """Fill ego_future / agents_future (+ masks) of every sample from the later samples, in place.

    `episode` is a [T] stack of consecutive samples (one per replan, meta.step increasing by 1) of
    one episode. The ego poses of all samples are chained into one frame from each sample's
    ego_past[-2] (the previous frame's pose in its own frame), then future step j of sample k is the
    state at sample k + j + 1 in sample k's frame. An agent's future state at sample t is taken from
    the agents_past of any sample m in [t, t + 10] in which it was selected; steps where it was never
    among the selected agents, or after the last sample, are masked.

    `final` (optional) is the scene after the last sample that is not itself a sample, e.g. the
    terminal observation `traj[-1]["next"]` of a collector trajectory: it extends the futures.
    """
    if episode.batch_dims != 1:
        raise ValueError(
            f"episode must have one batch dim [T], got batch_size {episode.batch_size}"
        )
    T = episode.batch_size[0]
    keys = _HINDSIGHT_INPUTS + ((HINDSIGHT_KEY,) if HINDSIGHT_KEY in episode.keys() else ())
    src = episode.select(*keys)
    if final is not None:
        if final.batch_dims != 0:
            raise ValueError(f"final must be one scene (batch_size []), got {final.batch_size}")
        src = torch.cat([src, final.select(*keys).unsqueeze(0)])
    ego_future, ego_mask, agents_future, agents_mask = _hindsight(src)
    episode["ego_future"] = ego_future[:T]
    episode["ego_future_mask"] = ego_mask[:T]
    episode["agents_future"] = agents_future[:T]
    episode["agents_future_mask"] = agents_mask[:T]
    return episode


def _hindsight(episode: TensorDict):
    T = episode.batch_size[0]
    steps = episode["meta", "step"]
    if T > 1 and not bool((steps[1:] - steps[:-1] == 1).all()):
        raise ValueError(f"meta.step must increase by 1 along the episode, got {steps.tolist()}")
    ep = episode["meta", "episode"]
    if T > 1 and not bool((ep == ep[0]).all()):
        raise ValueError(
            f"samples of several episodes in one call: meta.episode={ep.unique().tolist()}"
        )
    f64 = torch.float64
    ego_past = episode["ego_past"].to(f64)
    dev = ego_past.device

    # ego pose of every sample in the frame of sample 0
    prev = ego_past[1:, -2]  # pose of sample m-1 in frame m
    rel_prev = torch.stack([prev[:, 0], prev[:, 1], torch.atan2(prev[:, 3], prev[:, 2])], -1)
    zero = torch.zeros(1, 3, dtype=f64, device=dev)
    step_pose = _relative(rel_prev, torch.zeros_like(rel_prev))  # pose of m in frame m-1
    theta = torch.cat([zero[:, 2], torch.cumsum(step_pose[:, 2], 0)])
    c, s = torch.cos(theta[:-1]), torch.sin(theta[:-1])
    dxy = torch.stack(
        [c * step_pose[:, 0] - s * step_pose[:, 1], s * step_pose[:, 0] + c * step_pose[:, 1]], -1
    )
    xy = torch.cat([zero[:, :2], torch.cumsum(dxy, 0)])
    pose = torch.cat([xy, theta[:, None]], -1)  # [T, 3]

    j = torch.arange(1, FUTURE_STEPS + 1, device=dev)
    t_idx = torch.arange(T, device=dev)[:, None] + j  # [T, F] sample index of each future step
    fut_ok = t_idx < T
    t_c = t_idx.clamp(max=T - 1)

    rel = _relative(pose[:, None], pose[t_c])  # [T, F, 3]
    speed = ego_past[t_c, -1, 4]
    ego_future = torch.cat([rel, speed[..., None]], -1) * fut_ok[..., None]
    ego_future = ego_future.to(torch.float32)

    # agents: table of every observed (time, id) state in frame 0; from the samples' own agents,
    # or, under a perception model, from the truth the samples carry (HINDSIGHT_KEY)
    table_src = episode[HINDSIGHT_KEY] if HINDSIGHT_KEY in episode.keys() else episode
    ap = table_src["agents_past"].to(f64)  # [T, N, P, 9]
    apm = table_src["agents_past_mask"]
    ids = table_src["agents_id"]  # [T, N]
    m = torch.arange(T, device=dev)[:, None, None]
    tau = m - (PAST_STEPS - 1) + torch.arange(PAST_STEPS, device=dev)  # [T, 1, P]
    obs_ok = apm & (tau >= 0) & (ids[..., None] != PAD_ID)
    uniq, inv = torch.unique(ids, return_inverse=True)  # inv [T, N]
    U = len(uniq)
    obs_pose = torch.stack([ap[..., 0], ap[..., 1], torch.atan2(ap[..., 3], ap[..., 2])], -1)
    obs_pose_0 = _compose(pose[:, None, None].expand_as(obs_pose), obs_pose)  # [T, N, P, 3]
    tau_b, inv_b = torch.broadcast_tensors(tau, inv[..., None])
    table = torch.zeros(T, U, 3 + AGENT_FEATURES - 4, dtype=f64, device=dev)
    table_ok = torch.zeros(T, U, dtype=torch.bool, device=dev)
    vals = torch.cat([obs_pose_0, ap[..., 4:]], -1)
    table[tau_b[obs_ok], inv_b[obs_ok]] = vals[obs_ok]
    table_ok[tau_b[obs_ok], inv_b[obs_ok]] = True

    # the slots whose futures are filled: the samples' agents, by id (under a perception model by
    # the true id of the object each track is at the sample's time; PAD_ID for a false positive)
    if table_src is episode:
        slot_ids, slot_inv = ids, inv
    else:
        slot_ids = episode[HINDSIGHT_KEY, "agents_true_id"]
        slot_inv = torch.searchsorted(uniq, slot_ids).clamp(max=U - 1)  # U >= 1: N ids a sample
        found = uniq[slot_inv] == slot_ids
        slot_ids = torch.where(found, slot_ids, torch.full_like(slot_ids, PAD_ID))
    N = slot_ids.shape[1]
    t_b = t_c[:, None, :].expand(T, N, FUTURE_STEPS)
    u_b = slot_inv[:, :, None].expand(T, N, FUTURE_STEPS)
    fut = table[t_b, u_b]  # [T, N, F, 8]
    ok = table_ok[t_b, u_b] & fut_ok[:, None, :] & episode["agents_mask"][:, :, None]
    ok = ok & (slot_ids[:, :, None] != PAD_ID)
    rel_a = _relative(pose[:, None, None].expand(T, N, FUTURE_STEPS, 3), fut[..., :3])
    feat = torch.cat(
        [rel_a[..., :2], torch.cos(rel_a[..., 2:3]), torch.sin(rel_a[..., 2:3]), fut[..., 3:]], -1
    )
    return ego_future, fut_ok, (feat * ok[..., None]).to(torch.float32), ok


def rare_family_ids() -> torch.Tensor:
    """Family ids (FAMILIES.index) of the rare families."""
    return torch.tensor([FAMILIES.index(f) for f in RARE_FAMILIES])
