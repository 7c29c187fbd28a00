"""Traffic forecasts for the expert (step 2 of ``Expert.plan``).

Every other road object moves along its own lane (its target lane while it changes lanes, then its
route); constant speed, except that a braking leader keeps braking, another braking agent stops at
its lane end at the latest (giving way), an agent merging from a side road into the ego's path
stops at its lane end, and an accelerating agent keeps accelerating for a while; static objects
stay. ``frenet`` projects the forecasts into each target centreline's Frenet frame (station,
lateral offset, relative heading).
"""

from __future__ import annotations

import numpy as np

from caps_rl.sim.control import wrap_angle
from caps_rl.sim.expert_rollout import N_SIM
from caps_rl.sim.lane_geometry import BRANCH_DS, agent_path

# -- forecasts --------------------------------------------------------------------------------
FORECAST_RADIUS = 160.0  # [m] agents farther from the ego are not forecast
LANE_TAU = 0.8  # [s] time constant of a forecast agent's return to its lane centre
AGENT_BRAKE_MIN = 0.5  # [m/s2] leaders braking harder than this are forecast to keep braking
AGENT_ACCEL_MIN = 0.5  # [m/s2] agents accelerating harder than this keep accelerating ...
AGENT_ACCEL_S = 2.0  # [s] ... for at most this long (and up to their target speed)
GIVE_WAY_FACTOR = (
    1.5  # [-] a braking agent that can stop at its lane end braking < this x its decel does
)
GIVE_WAY_MIN_ROOM = 5.0  # [m] ... unless it is already this close to its lane end (it goes on)
SIDE_MERGE_DH = (
    0.2  # [rad] a lane joining the ego's path this much more sharply than the ego's is a side road
)
GIVE_WAY_TIME_S = (
    2.0  # [s] side-road traffic gives way to an ego this close (in time) to the merge node
)

# -- projection on the centrelines (Frenet) ---------------------------------------------------
PROJ_EVERY = (
    4  # forecasts are projected on the centrelines every 4 steps (0.4 s), then interpolated
)
_PROJ_T = np.arange(0, N_SIM + 1, PROJ_EVERY)  # the projected steps
_PROJ_LO = np.minimum(
    np.arange(N_SIM + 1) // PROJ_EVERY, len(_PROJ_T) - 1
)  # every step: the one before
_PROJ_HI = np.minimum(_PROJ_LO + 1, len(_PROJ_T) - 1)  # ... and after, with weights
_PROJ_W_HI = (np.arange(N_SIM + 1) % PROJ_EVERY) / PROJ_EVERY
_PROJ_W_LO = 1 - _PROJ_W_HI
PROJ_STRIDE = 4  # project on every 4th centreline sample (4 m), then refine on its tangent


def through_nodes(cache, seq, a0, v0) -> dict:
    """Nodes the ego reaches within GIVE_WAY_TIME_S -> (lane in, lane out, ego heading change)."""
    net = cache.network
    lanes = seq["lane_list"]
    out = {}
    for a, b, end in zip(lanes[:-1], lanes[1:], seq["ends"][:-1], strict=True):
        if not (0.0 <= end - a0 <= max(v0, 1.0) * GIVE_WAY_TIME_S):
            continue
        la, lb = net.get_lane(a), net.get_lane(b)
        out[a[1]] = (
            a,
            b,
            abs(float(wrap_angle(lb.heading_at(0.0) - la.heading_at(la.length)))),
        )
    return out


def _merges_from_side(cache, index, through) -> bool:
    """Lane ``index`` ends at a node of the ego's path and joins it more sharply than the ego."""
    node = index[1]
    if node not in through:
        return False
    came, nxt, dh_ego = through[node]
    if index[:2] == came[:2]:  # the ego's own road
        return False
    net = cache.network
    if not cache.lane_successors(index, nxt[:2], strict=False):
        return False
    lane, lb = net.get_lane(index), net.get_lane(nxt)
    dh = abs(float(wrap_angle(lb.heading_at(0.0) - lane.heading_at(lane.length))))
    return dh > dh_ego + SIDE_MERGE_DH


def forecast(scenario, cache, times, through=None):
    """Forecast states of the road objects near the ego.

    Returns (objects, xy [A,T,2], heading [A,T], speed [A,T], length [A], width [A], lanes
    each agent occupies within the horizon [A sets]).
    """
    net = cache.network
    ego = scenario.ego
    objs = [
        o
        for o in scenario.others
        if o is not ego
        and getattr(o, "solid", True)
        and getattr(o, "collidable", True)
        and abs(o.position[0] - ego.position[0]) + abs(o.position[1] - ego.position[1])
        < FORECAST_RADIUS
    ]
    n_a, n_t = len(objs), len(times)
    xy = np.empty((n_a, n_t, 2))
    heading = np.empty((n_a, n_t))
    speed = np.empty((n_a, n_t))
    length = np.array([float(getattr(o, "LENGTH", 5.0)) for o in objs])
    width = np.array([float(getattr(o, "WIDTH", 2.0)) for o in objs])
    lane_sets: list[set] = [set() for _ in objs]  # lanes each agent occupies within the horizon
    ego_lane = tuple(ego.lane_index)
    ego_lane_obj = net.get_lane(ego_lane)
    s_ego = ego_lane_obj.local_coordinates(ego.position)[0]
    ego_priority = getattr(ego_lane_obj, "priority", 0)
    through = through or {}
    decay = np.exp(-times / LANE_TAU)  # lateral offset back to (or into) the lane centre
    lat = np.zeros((n_a, n_t))
    drifts = np.zeros(n_a, bool)  # moving agents (their heading drifts back to the lane centre)
    straight = np.zeros(n_a, bool)  # ... on a straight lane: positioned after the loop, at once
    station = np.empty((n_a, n_t))
    frame = np.empty((n_a, 3, 2))  # straight lane: start, direction, lateral direction
    for a, o in enumerate(objs):
        v0 = max(float(o.speed), 0.0)
        action = getattr(o, "action", None)
        acc = float(action.get("acceleration", 0.0)) if isinstance(action, dict) else 0.0
        if v0 < 0.05 or o.lane_index is None:
            xy[a] = o.position
            heading[a] = o.heading
            speed[a] = 0.0
            continue
        # speed profile: a braking leader (ahead in the ego's lane) keeps braking to a stop;
        # another braking agent stops at the end of its lane at the latest (giving way at a
        # junction), more gently if it has room (IDM braking is often transient); an
        # accelerating agent keeps accelerating for a while; anybody else keeps its speed
        own = o.lane
        own_s, own_lat = own.local_coordinates(o.position)
        leader = (
            tuple(o.lane_index) == ego_lane
            and (own_s if own is ego_lane_obj else ego_lane_obj.local_coordinates(o.position)[0])
            > s_ego
        )
        room = own.length - own_s - 0.5 * length[a]
        # (only agents without priority over the ego give way: highway-env lane priorities)
        gives_way = (
            getattr(own, "priority", 0) <= ego_priority
            and room > GIVE_WAY_MIN_ROOM
            and v0**2 / (2 * room) < GIVE_WAY_FACTOR * -acc
        )
        # an agent about to merge from a side road into the ego's path ahead gives way to it
        # (the ego on the through road, no lower lane priority): it stops at its lane end
        side_merge = (
            room > GIVE_WAY_MIN_ROOM
            and getattr(own, "priority", 0) <= ego_priority
            and _merges_from_side(cache, tuple(o.lane_index), through)
        )
        if side_merge:
            b = v0**2 / (2 * room)
            tt = np.minimum(times, v0 / b)
            s_t = v0 * tt - 0.5 * b * tt**2
            speed[a] = np.maximum(v0 - b * times, 0.0)
        elif acc > AGENT_ACCEL_MIN:
            v_cap = max(v0, float(getattr(o, "target_speed", v0) or v0))
            t_acc = np.minimum(times, min(AGENT_ACCEL_S, (v_cap - v0) / acc))
            s_t = v0 * times + acc * t_acc * (times - 0.5 * t_acc)
            speed[a] = v0 + acc * t_acc
        elif acc < -AGENT_BRAKE_MIN and (leader or gives_way):
            b = -acc if leader else min(-acc, v0**2 / (2 * max(room, 0.5)))
            tt = np.minimum(times, v0 / b)
            s_t = v0 * tt - 0.5 * b * tt**2
            speed[a] = np.maximum(v0 - b * times, 0.0)
        else:
            s_t = v0 * times
            speed[a] = v0
        index = getattr(o, "target_lane_index", None) or o.lane_index
        try:
            lane = net.get_lane(index)
        except (KeyError, IndexError):
            index, lane = o.lane_index, net.get_lane(o.lane_index)
        s0, lat0 = (own_s, own_lat) if lane is own else lane.local_coordinates(o.position)
        lane_sets[a].update((tuple(o.lane_index), tuple(index)))
        lat[a] = lat0 * decay
        drifts[a] = True
        if type(lane).__name__ == "StraightLane" and s0 + s_t[-1] <= lane.length + 5.0:  # fast path
            straight[a] = True
            station[a] = s0 + s_t
            frame[a] = lane.start, lane.direction, lane.direction_lateral
            heading[a] = lane.heading
        else:
            lanes, need, cur = [index], s0 + s_t[-1] + 5.0 - lane.length, index
            roads = [tuple(r[:2]) for r in (getattr(o, "route", None) or [])]
            while need > 0 and len(lanes) < 6:
                nxt = agent_next_road(cache, cur, roads)
                succ = cache.lane_successors(cur, nxt, strict=False) if nxt is not None else []
                if not succ:
                    break
                cur = (*nxt, succ[0])
                lanes.append(cur)
                need -= net.get_lane(cur).length
            lane_sets[a].update(tuple(li) for li in lanes)
            path = agent_path(cache, tuple(lanes), s0, s_t)
            if path is None:
                xy[a] = o.position
                heading[a] = o.heading
                drifts[a] = False
                continue
            c_xy, h = path
            xy[a, :, 0] = c_xy[:, 0] - np.sin(h) * lat[a]
            xy[a, :, 1] = c_xy[:, 1] + np.cos(h) * lat[a]
            heading[a] = h
    # straight lanes: start + station x direction + lateral offset x lateral direction
    f = frame[straight, None]  # [M, 1, 3, 2]
    xy[straight] = (
        f[..., 0, :]
        + station[straight][..., None] * f[..., 1, :]
        + lat[straight][..., None] * f[..., 2, :]
    )
    # heading while drifting back to the centre, and the true heading now
    heading[drifts] += np.arctan2(-lat[drifts] / LANE_TAU, np.maximum(speed[drifts], 1.0))
    heading[:, 0] = [o.heading for o in objs]
    return objs, xy, heading, speed, length, width, lane_sets


def agent_next_road(cache, index, route_roads):
    """The road an agent takes after lane ``index``: its route, else the straightest one."""
    net = cache.network
    road = tuple(index[:2])
    if road in route_roads:
        k = route_roads.index(road)
        if k + 1 < len(route_roads):
            return route_roads[k + 1]
    nexts = list(net.graph.get(index[1], {}).keys())
    if not nexts:
        return None
    if len(nexts) == 1:
        return (index[1], nexts[0])
    lane = net.get_lane(index)
    h_end = lane.heading_at(lane.length)
    best = min(
        nexts,
        key=lambda n: abs(wrap_angle(net.get_lane((index[1], n, 0)).heading_at(0.0) - h_end)),
    )
    return (index[1], best)


def frenet(cent, c_head, a_xy, a_head):
    """Forecasts [A, T] in every centreline's Frenet frame: station, offset, sample, heading."""
    # [L, A, T] each; projected every PROJ_EVERY steps, interpolated in between
    n_l, n_k = cent.shape[:2]
    n_a = len(a_xy)
    coarse = cent[:, ::PROJ_STRIDE]  # [L, Kc, 2]
    n_c = coarse.shape[1]
    pxy = a_xy[:, _PROJ_T]  # [A, Tp, 2]
    # nearest coarse sample: |p - c|^2 = |p|^2 - 2 p.c + |c|^2, one matrix product
    flat_c = coarse.reshape(-1, 2)
    d2 = 2.0 * pxy.reshape(-1, 2) @ flat_c.T
    d2 = np.subtract((flat_c**2).sum(-1), d2, out=d2)  # [A*Tp, L*Kc] (+|p|^2)
    kc = d2.reshape(n_a, len(_PROJ_T), n_l, n_c).argmin(axis=-1).transpose(2, 0, 1)  # [L, A, Tp]
    kf = np.minimum(kc * PROJ_STRIDE, n_k - 1)
    li_idx = np.arange(n_l)[:, None, None]
    hb = c_head[li_idx, kf]
    rel = pxy[None] - cent[li_idx, kf]
    cos_b, sin_b = np.cos(hb), np.sin(hb)
    sp = BRANCH_DS * kf + rel[..., 0] * cos_b + rel[..., 1] * sin_b
    lp = -rel[..., 0] * sin_b + rel[..., 1] * cos_b
    # linear interpolation in time to every simulation step
    a_s = sp[..., _PROJ_LO] * _PROJ_W_LO + sp[..., _PROJ_HI] * _PROJ_W_HI
    a_lat = lp[..., _PROJ_LO] * _PROJ_W_LO + lp[..., _PROJ_HI] * _PROJ_W_HI
    kr = np.minimum(np.maximum(np.rint(a_s / BRANCH_DS).astype(np.intp), 0), n_k - 1)
    phi = wrap_angle(a_head[None] - c_head[li_idx, kr])
    return a_s, a_lat, kr, phi


def agents_in_ego_lane(ego_index: tuple, a_lanes: list) -> np.ndarray:
    """Agents [A] in the ego's lane (or one leading into it) now: following it is their business."""
    return np.array(
        [
            ego_index in al
            or any(
                ego_index[:2] == li[:2] or ego_index[0] == li[1]
                for li in al
                if li[2] == ego_index[2]
            )
            for al in a_lanes
        ]
    )
