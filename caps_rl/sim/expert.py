"""Privileged rule-based expert in the spirit of PDM-Closed (Dauner et al. 2023).

Every replan (``Expert.plan``):
1. branches: the ego's lane and the adjacent lanes that lie on or lead toward the route (two lanes
   over when its lane is blocked); each is a centreline ahead along the route's lane sequence
   (lane connectivity from geometry; a lane that leaves the route ends in a dead end) with a smooth
   lateral blend from the ego's pose into it;
2. forecasts: every other road object moves along its own lane (its target lane while it changes
   lanes, then its route); constant speed, except that a braking leader keeps braking, another
   braking agent stops at its lane end at the latest (giving way), an accelerating agent keeps
   accelerating for 2 s; static objects stay. Forecasts are projected into each centreline's
   Frenet frame (station, lateral offset, relative heading);
3. proposals = branch x target speed (fractions of the speed limit) + a yield stop before the first
   crossing conflict + an emergency stop, each simulated 4 s at 0.1 s with IDM (ACC variant) against
   the nearest forecast agent laterally overlapping the ego, vectorised over proposals x agents
   (one loop over time, none over simulator copies);
4. scores: multiplicative "no at-fault collision" (oriented boxes; rear-ended is not at fault,
   crossing traffic needs a time gap, a new follower must not need to brake harder than
   B_FOLLOWER, the ego must not stand in a conflict zone) and "drivable" (dead ends), then a
   weighted sum of progress, time-to-collision, comfort and route lane, minus lane-change costs,
   plus hysteresis on the previous lane and speed;
5. the best proposal's first 3 s at 0.2 s is the plan, in the ego frame (+y = driver's right).

``Expert.plan`` runs these steps in order, one method or function each. Lane geometry and the
route's lane sequences are in ``lane_geometry``, the forecasts and their projection in
``expert_forecast``, the time base and the IDM simulation in ``expert_rollout``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from caps_rl.sim.control import world_to_ego, wrap_angle
from caps_rl.sim.expert_forecast import agents_in_ego_lane, forecast, frenet, through_nodes
from caps_rl.sim.expert_rollout import A_MAX, HORIZON_S, N_SIM, SIM_DT, idm_rollout
from caps_rl.sim.lane_geometry import (
    BRANCH_DS,
    BRANCH_LENGTH,
    along_xy,
    cache_for,
    route_position,
    route_sequence,
)

# -- plan (the simulation's time base is in expert_rollout) -----------------------------------
PLAN_DT = 0.2  # [s] plan waypoint spacing
PLAN_STEPS = 15  # waypoints (t = 0.2 .. 3.0 s)
PLAN_STRIDE = int(round(PLAN_DT / SIM_DT))
_N_PLAN = PLAN_STEPS * PLAN_STRIDE  # simulation steps the plan covers (3 s)

# -- proposals --------------------------------------------------------------------------------
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the lane speed limit
LANE_CHANGE_TIME = 3.0  # [s] blend duration of a normal lane change
EVASIVE_CHANGE_TIME = 1.8  # [s] blend duration of an evasive lane change (blocked lane only)
DOUBLE_CHANGE_STRETCH = 1.5  # [-] blend length factor when changing two lanes at once
KEEP_BLEND_TIME = 1.5  # [s] blend back to the current centreline
BLEND_MIN = 8.0  # [m] shortest blend length
_STATIONS = BRANCH_DS * np.arange(
    int(round(BRANCH_LENGTH / BRANCH_DS)) + 1
)  # [m] centreline samples [K]
CORRIDOR_MARGIN = 0.3  # [m] lateral margin of the IDM corridor (beyond the two half widths)
RELEVANT_LAT = 7.5  # [m] agents farther from a centreline than this are ignored for it
RELEVANT_BEHIND = 30.0  # [m] ... or farther behind the ego's station than this
RELEVANT_AHEAD = 60.0  # [m] ... or farther ahead than the ego can reach in the horizon plus this

# -- speeds (the IDM / ACC model itself is in expert_rollout) ---------------------------------
B_EMERGENCY = 7.5  # [m/s2] emergency stop proposal
A_LAT_MAX = 4.5  # [m/s2] lateral acceleration bound that caps speed on curves
CURVE_DECEL = 2.0  # [m/s2] deceleration assumed when slowing for a curve or a limit ahead

# -- scoring ----------------------------------------------------------------------------------
W_PROGRESS, W_TTC, W_COMFORT, W_ROUTE = 5.0, 5.0, 2.0, 3.0
W_TOTAL = W_PROGRESS + W_TTC + W_COMFORT + W_ROUTE
LANE_CHANGE_COST = 0.6  # [score points] per lane change (no needless weaving)
ROUTE_URGENT_M = 200.0  # [m] the route-lane weight grows once the ego's lane ends closer than this
ROUTE_URGENT_S = 10.0  # [s] ... or than this many seconds at its speed
ROUTE_URGENCY_GAIN = 5.0  # [-] route-lane weight factor - 1 at the dead end
EVASIVE_COST = 0.3  # [score points] extra for the evasive blend
HYSTERESIS_BONUS = 1.0  # [score points] for keeping the previous target lane
SPEED_HYSTERESIS_BONUS = 0.5  # [score points] for keeping the previous speed fraction
TTC_HORIZON_S = 2.5  # [s] window in which time-to-collision is scored
TTC_GOOD = 3.0  # [s] time-to-collision with full score
COMFORT_ACCEL = 4.0  # [m/s2] |accel| above this within the plan loses the comfort score
CRITICAL_DECEL = 3.0  # [m/s2] plan decelerations harder than this mark the frame critical
STOPPED_SPEED = 0.5  # [m/s] agents slower than this are not crossing anybody
BLOCKED_SPEED = 1.0  # [m/s] an object slower than this ahead in the lane blocks it
CROSSING_COS = 0.85  # [-] agents heading more than ~32 deg off the path cross it
MARGIN_LON = 0.5  # [m] the ego's footprint is this much longer at each end in the collision check
MARGIN_LAT = 0.25  # [m] ... and this much wider on each side (tracking error, forecast error)
YIELD_MARGIN = 2.0  # [m] the yield proposal stops this far before a crossing conflict
JUNCTION_MARGIN = (
    1.0  # [m] ... and with its nose this far before the junction node beyond which it lies
)
ZONE_MIN_SPEED = 1.0  # [m/s] slower than this inside a conflict zone counts as blocking it
COMMIT_S = (
    1.0  # [s] a conflict zone within ego length + this x speed ahead is one the ego is entering
)
COMMIT_SPEED = 2.0  # [m/s] ... when it moves faster than this
CROSS_AFTER_STEPS = 6  # [steps] crossing agents must pass >= 0.6 s after the ego
CROSS_BEFORE_STEPS = 3  # [steps] ... or >= 0.3 s before it
B_FOLLOWER = 4.0  # [m/s2] hardest braking the ego may impose on a new follower (MOBIL's b_safe)
FOLLOWER_GAP = 1.0  # [m] smallest bumper gap left to a new follower
B_FOLLOWER_URGENT = 6.0  # [m/s2] ... when the lane change is mandatory (the ego's lane ends soon)
URGENT_DEAD_END_M = 80.0  # [m] a dead end closer than this (or URGENT_DEAD_END_S x speed) is urgent
URGENT_DEAD_END_S = 6.0  # [s]


@dataclass
class ExpertDecision:
    lane_offset: int = 0  # -1 left, 0 keep, +1 right (highway-env lane ids grow to the right)
    target_speed: float = 0.0  # [m/s] of the chosen proposal (0 for the emergency stop)
    emergency: bool = False
    critical: bool = False  # brakes harder than 3 m/s2 within the plan or leaves a blocked lane


def _gradient(f: np.ndarray, dx: float = 1.0) -> np.ndarray:
    """``np.gradient(f, dx, axis=1)`` (uniform spacing, first-order edges), without its overhead."""
    out = np.empty_like(f)
    out[:, 1:-1] = (f[:, 2:] - f[:, :-2]) / (2.0 * dx)
    out[:, 0] = (f[:, 1] - f[:, 0]) / dx
    out[:, -1] = (f[:, -1] - f[:, -2]) / dx
    return out


def _unwrap(h: np.ndarray) -> np.ndarray:
    """``np.unwrap(h, axis=1)``, short-cut where no step needs a correction (most centrelines)."""
    if not (np.abs(np.diff(h, axis=1)) < np.pi).all():
        return np.unwrap(h, axis=1)
    out = h.copy()
    out[:, 1:] += 0.0  # unwrap adds its (zero) corrections there, which turns -0.0 into 0.0
    return out


def _circular_mean3(x: np.ndarray) -> np.ndarray:
    """``(x + roll(x, 1) + roll(x, -1)) / 3`` along axis 1, in that order of additions."""
    padded = np.concatenate([x[:, -1:], x, x[:, :1]], axis=1)
    return (x + padded[:, :-2] + padded[:, 2:]) / 3.0


def _boxes_overlap(dx, dy, h1, h2, l1, w1, l2, w2) -> np.ndarray:
    """Separating-axis test of oriented boxes (broadcast): box 2 at offset (dx, dy) from box 1.

    h1, h2 headings; l*, w* half length / half width. True where they overlap.
    """
    c1, s1 = np.cos(h1), np.sin(h1)
    c2, s2 = np.cos(h2), np.sin(h2)
    cd, sd = np.abs(np.cos(h2 - h1)), np.abs(np.sin(h2 - h1))
    sep = np.abs(dx * c1 + dy * s1) > l1 + l2 * cd + w2 * sd
    sep |= np.abs(-dx * s1 + dy * c1) > w1 + l2 * sd + w2 * cd
    sep |= np.abs(dx * c2 + dy * s2) > l2 + l1 * cd + w1 * sd
    sep |= np.abs(-dx * s2 + dy * c2) > w2 + l1 * sd + w1 * cd
    return ~sep


# ---------------------------------------------------------------------------------------------
# The stages of one replan (``Expert.plan``): what each step hands on, and its pure pieces


@dataclass
class _Lanes:
    """Step 1: the target lanes (L, the ego's first) and their centrelines (K stations)."""

    roads: tuple  # the route's roads
    k: int  # index of the ego's road in them
    costs: list  # per route road, per lane: lane changes still needed (route_costs)
    cur_index: tuple  # the ego's lane
    cur_id: int  # ... its id on roads[k]
    cur_cost: float  # ... and the lane changes it still needs
    targets: list  # [L] target lane ids on roads[k], cur_id first
    cent: np.ndarray  # [L, K, 2] centrelines ahead along the route
    c_head: np.ndarray  # [L, K] [rad] their headings
    limits: np.ndarray  # [L, K] [m/s] speed limits
    v_allow: np.ndarray  # [L, K] [m/s] allowed speed (limit and curvature, previewed)
    dead: np.ndarray  # [L] [m] station of the dead end (inf: none)
    d0s: list  # [L] [m] the ego's lateral offset from each centreline
    e0s: list  # [L] [rad] ... and its heading error
    junction: float  # [m] station of the next junction node on the ego's lane


@dataclass
class _Agents:
    """Step 2: the forecast agents that matter (A) in each centreline's Frenet frame."""

    # [L, A, T] unless noted; None when n == 0 (nothing to avoid)
    objs: list  # every forecast road object
    n: int  # agents kept
    keep: np.ndarray | None = None  # [A] their indices in objs
    s: np.ndarray | None = None  # [m] station
    lat: np.ndarray | None = None  # [m] lateral offset
    vs: np.ndarray | None = None  # [m/s] speed along the centreline
    ext_s: np.ndarray | None = None  # [m] half extent of the footprint along the centreline
    ext_l: np.ndarray | None = None  # [m] ... and across it
    phi: np.ndarray | None = None  # [rad] heading relative to the centreline
    kr: np.ndarray | None = None  # nearest centreline sample
    relevant: np.ndarray | None = None  # near enough to matter
    angled: np.ndarray | None = None  # moving at an angle to the centreline
    crossing: np.ndarray | None = None  # ... and not merging into it (crossing it)
    speed: np.ndarray | None = None  # [A, T] [m/s]
    length: np.ndarray | None = None  # [A] [m]
    width: np.ndarray | None = None  # [A] [m]
    in_ego_lane: np.ndarray | None = None  # [A] in the ego's lane (or one leading into it) now


@dataclass
class _Branches:
    """Lateral branches (B): a target lane and a blend from the ego's pose into its centreline."""

    lane: np.ndarray  # [B] index into the targets
    d: np.ndarray  # [B, K] [m] lateral offset from the target centreline
    dd: np.ndarray  # [B, K] its slope along the centreline
    evasive: list  # [B] the short (evasive) blend


@dataclass
class _Proposals:
    """Step 3: the proposals (P): a branch and a speed fraction, a yield stop, an emergency stop."""

    branch: np.ndarray  # [P] index into the branches
    frac: np.ndarray  # [P] speed fraction of the limit
    emerg: np.ndarray  # [P] the emergency stop (the last)
    yield_: np.ndarray  # [P] the yield stop (just before it, when there is one)
    lane: np.ndarray  # [P] index into the targets
    pd: np.ndarray  # [P, K] [m] lateral offset of the path from the target centreline
    row_k: np.ndarray  # [P] row offsets into flattened [P, K] tables
    route_gain: np.ndarray  # [P] lane changes gained toward the route (> 0: toward it)
    v_des: np.ndarray  # [P, K] [m/s] desired speed
    wall: np.ndarray  # [P] [m] ego centre station of a standing obstacle (dead end, yield line)
    a_hi: np.ndarray  # [P] [m/s2] acceleration cap


@dataclass
class _AgentsAlong:
    """The kept agents in each proposal's target frame [P, A, T] (``_Agents`` rows by lane)."""

    s: np.ndarray  # [m] station
    lat: np.ndarray  # [m] lateral offset
    vs: np.ndarray  # [m/s] speed along the path
    ext_s: np.ndarray  # [m] half extents along ...
    ext_l: np.ndarray  # [m] ... and across the path
    rel: np.ndarray  # relevant
    cross: np.ndarray  # crossing
    half: np.ndarray  # [m] IDM corridor half width (-1: never a leader)


@dataclass
class _Rollout:
    """Every proposal simulated (``idm_rollout``): [P, T + 1] states, [P, T] the rest."""

    s: np.ndarray  # [m] station
    v: np.ndarray  # [m/s] speed
    a: np.ndarray  # [m/s2] acceleration
    gap: np.ndarray  # [m] gap to the leader (or wall)
    dv: np.ndarray  # [m/s] closing speed


@dataclass
class _EgoAlong:
    """The ego along each proposal [P, T + 1], for the collision checks."""

    ke: np.ndarray  # nearest centreline sample
    d: np.ndarray  # [m] lateral offset
    psi: np.ndarray  # [rad] heading relative to the centreline
    ext_s: np.ndarray  # [m] half extents of the footprint along ...
    ext_l: np.ndarray  # [m] ... and across the centreline


@dataclass
class _Gaps:
    """Agents less the ego along each proposal [P, A, T], for the collision checks."""

    ds: np.ndarray  # [m] station
    dl: np.ndarray  # [m] lateral offset
    abs_dl: np.ndarray  # [m] |dl|
    reach_l: np.ndarray  # [m] lateral distance at which the footprints touch


@dataclass
class _Scores:
    """Step 4's score [P] and its terms (kept for debug)."""

    score: np.ndarray
    prog: np.ndarray
    ttc: np.ndarray
    comfort: np.ndarray
    route: np.ndarray


def _allowed_speed(cent: np.ndarray, limits: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centreline headings and the speed [L, K] limit and curvature allow, slowing down ahead."""
    s_grid = _STATIONS  # [K]
    tang = _gradient(cent)
    c_head = _unwrap(np.arctan2(tang[..., 1], tang[..., 0]))  # [L, K]
    curv = _circular_mean3(_gradient(c_head) / BRANCH_DS)
    # allowed speed from the limit and the curvature, previewed with a comfortable deceleration
    v_cap = np.minimum(limits, np.sqrt(A_LAT_MAX / np.maximum(np.abs(curv), 1e-4)))
    v2 = v_cap**2 + 2 * CURVE_DECEL * s_grid
    v_allow = np.sqrt(
        np.maximum(
            np.minimum.accumulate(v2[:, ::-1], axis=1)[:, ::-1] - 2 * CURVE_DECEL * s_grid, 0.0
        )
    )
    return c_head, v_allow


def _relevant(a_s, a_lat, phi, a_len, a_wid, lanes: _Lanes, v0, ego_len, ego_wid) -> np.ndarray:
    """Agents [L, A, T] near enough to a centreline to matter, less any overlapping the ego now."""
    s_reach = v0 * HORIZON_S + 0.5 * A_MAX * HORIZON_S**2 + RELEVANT_AHEAD
    relevant = (np.abs(a_lat) < RELEVANT_LAT) & (a_s > -RELEVANT_BEHIND) & (a_s < s_reach)
    # an agent overlapping the ego now (a crash in progress) cannot be avoided: ignore it
    overlap_now = _boxes_overlap(
        a_s[..., 0],
        a_lat[..., 0] - np.array(lanes.d0s)[:, None],
        np.array(lanes.e0s)[:, None],
        phi[..., 0],
        ego_len / 2,
        ego_wid / 2,
        a_len[None] / 2,
        a_wid[None] / 2,
    )  # [L, A]
    relevant &= ~overlap_now[:, :, None]
    return relevant


def _conflict_zones(ag: _Agents, lanes: _Lanes, ego_len, ego_wid) -> tuple[np.ndarray, float]:
    """Where the ego must not stop [L, K], and the first crossing conflict on its lane (yield)."""
    # conflict zones: ego-centre stations of each target centreline where the ego would overlap
    # an agent that crosses or merges at an angle, at any time of the horizon (no stopping there)
    n_l, n_k = lanes.cent.shape[:2]
    yield_s = np.inf  # first station of the ego's lane that a crossing agent will occupy
    zone = np.zeros((n_l, n_k), bool)
    if ag.n:
        a_s, ext_s = ag.s, ag.ext_s
        on_path = (
            ag.angled & ag.relevant & (np.abs(ag.lat) < ag.ext_l + ego_wid / 2 + CORRIDOR_MARGIN)
        )  # [L, A, T]
        il, ia_, it = np.nonzero(on_path)
        if il.size:
            lo = np.floor((a_s[il, ia_, it] - ext_s[il, ia_, it] - ego_len / 2) / BRANCH_DS)
            hi = np.ceil((a_s[il, ia_, it] + ext_s[il, ia_, it] + ego_len / 2) / BRANCH_DS)
            lo, hi = (np.minimum(np.maximum(x, 0), n_k).astype(np.intp) for x in (lo, hi))
            marks = np.zeros((n_l, n_k + 1))
            np.add.at(marks, (il, lo), 1.0)
            np.add.at(marks, (il, hi), -1.0)
            zone = np.cumsum(marks, axis=1)[:, :n_k] > 0.5
        conflict = np.where(on_path[0] & (a_s[0] > 0), a_s[0] - ext_s[0], np.inf)
        yield_s = float(conflict.min()) if conflict.size else np.inf
    return zone, yield_s


def _ego_lane_blocked(ag: _Agents, v0, ego_wid) -> bool:
    """The ego's lane is blocked: a slow or static agent ahead in it within reach."""
    if not ag.n:
        return False
    a_s, ext_l = ag.s, ag.ext_l
    in_lane0 = ag.relevant[0, :, 0] & (np.abs(ag.lat[0, :, 0]) < ext_l[0, :, 0] + ego_wid / 2)
    ahead0 = in_lane0 & (a_s[0, :, 0] > 0) & (a_s[0, :, 0] < v0 * HORIZON_S + 30.0)
    return bool(np.any(ahead0 & (ag.speed[:, 0] < BLOCKED_SPEED)))


def _lateral_branches(lanes: _Lanes, cur_blocked: bool, v0) -> _Branches:
    """Step 2: smooth blends d(s) [B, K] from the ego's pose into each target lane's centreline."""
    # a keep blend on the ego's lane; a lane change, and an evasive one when its lane is blocked
    s_grid = _STATIONS
    cur_id, d0s, e0s = lanes.cur_id, lanes.d0s, lanes.e0s
    branch_lane, branch_d, branch_evasive = [], [], []
    for li, j in enumerate(lanes.targets):
        if j == cur_id:
            blends = [(KEEP_BLEND_TIME, False)]
        else:
            blends = [(LANE_CHANGE_TIME, False)] + (
                [(EVASIVE_CHANGE_TIME, True)] if cur_blocked else []
            )
        n_over = abs(j - cur_id)
        for tb, evasive in blends:
            length = max(BLEND_MIN, v0 * tb) * (1.0 if n_over <= 1 else DOUBLE_CHANGE_STRETCH)
            u = np.minimum(s_grid / length, 1.0)
            u2, u3 = u**2, u**3
            h00 = 2 * u3 - 3 * u2 + 1
            h10 = u3 - 2 * u2 + u
            branch_lane.append(li)
            branch_d.append(d0s[li] * h00 + length * np.tan(min(max(e0s[li], -0.5), 0.5)) * h10)
            branch_evasive.append(evasive)
    branch_d = np.stack(branch_d)  # [B, K]
    return _Branches(
        np.array(branch_lane), branch_d, _gradient(branch_d, BRANCH_DS), branch_evasive
    )


def _proposals(lanes: _Lanes, branches: _Branches, yield_s: float, ego_len) -> _Proposals:
    """Step 3: branch x speed fraction, a yield stop and an emergency stop, ready to simulate."""
    fr = np.array(SPEED_FRACTIONS)
    n_b = len(branches.lane)
    n_k = lanes.cent.shape[1]
    # a yield proposal (stop before the first crossing conflict) when there is one
    n_yield = int(np.isfinite(yield_s))
    p_branch = np.concatenate([np.repeat(np.arange(n_b), len(fr)), [0] * n_yield, [0]]).astype(
        np.intp
    )
    p_frac = np.concatenate([np.tile(fr, n_b), [1.0] * n_yield, [0.0]])
    p_emerg = np.zeros(len(p_branch), bool)
    p_emerg[-1] = True
    p_yield = np.zeros(len(p_branch), bool)
    p_yield[len(p_branch) - 1 - n_yield : len(p_branch) - 1] = True
    n_p = len(p_branch)
    rows = np.arange(n_p)
    p_lane = branches.lane[p_branch]
    pd = branches.d[p_branch]  # [P, K]
    tgt_route_gain = (
        lanes.cur_cost - lanes.costs[lanes.k][np.array(lanes.targets)[p_lane]]
    )  # > 0: toward the route
    v_des_tab = np.minimum(p_frac[:, None] * lanes.limits[p_lane], lanes.v_allow[p_lane])  # [P, K]
    wall = lanes.dead[p_lane] - ego_len / 2  # [P] ego centre station where it hits the dead end
    # the yield stop: before the first crossing conflict, and before the junction node ahead
    # when the conflict lies beyond it (stop where the ego blocks nobody and everybody sees it)
    junction = lanes.junction
    y_wall = yield_s - ego_len / 2 - YIELD_MARGIN
    if yield_s >= junction:
        y_wall = min(y_wall, junction - ego_len / 2 - JUNCTION_MARGIN)
    wall = np.where(p_yield, np.minimum(wall, y_wall), wall)
    row_k = rows * n_k  # row offsets into the flattened [P, K] tables
    a_hi = np.where(p_emerg, -B_EMERGENCY, A_MAX)  # the emergency stop brakes at B_EMERGENCY
    return _Proposals(
        p_branch, p_frac, p_emerg, p_yield, p_lane, pd, row_k, tgt_route_gain, v_des_tab, wall, a_hi
    )


def _agents_along(ag: _Agents, props: _Proposals, ego_wid) -> _AgentsAlong | None:
    """The agents in each proposal's frame, with the IDM corridor half width (None: no agents)."""
    if not ag.n:
        return None
    p_lane = props.lane
    P_s = ag.s[p_lane]  # [P, A, T]
    P_lat = ag.lat[p_lane]
    P_vs = ag.vs[p_lane]
    P_exts, P_extl = ag.ext_s[p_lane], ag.ext_l[p_lane]
    P_rel, P_cross = ag.relevant[p_lane], ag.crossing[p_lane]
    # corridor half width; -1 where irrelevant, so the test fails
    P_half = np.where(P_rel, P_extl + ego_wid / 2 + CORRIDOR_MARGIN, -1.0)
    # ... and only agents the ego still overlaps laterally when it reaches their station
    d_there = props.pd.take(ag.kr[p_lane] + props.row_k[:, None, None])
    P_half = np.where(np.abs(P_lat - d_there) < P_half, P_half, -1.0)
    return _AgentsAlong(P_s, P_lat, P_vs, P_exts, P_extl, P_rel, P_cross, P_half)


def _simulate(props: _Proposals, along: _AgentsAlong | None, v0, ego_len) -> _Rollout:
    """Every proposal driven over the horizon with IDM behind its leader (``idm_rollout``)."""
    agents = (
        (along.s, along.s - along.ext_s - ego_len / 2, along.lat, along.half, along.vs)
        if along is not None
        else None
    )
    return _Rollout(
        *idm_rollout(
            v0, props.wall, props.a_hi, props.pd, 1.0 / np.maximum(props.v_des, 0.1), agents
        )
    )


def _ego_along(
    roll: _Rollout, props: _Proposals, branches: _Branches, ego_len, ego_wid
) -> _EgoAlong:
    """The ego's place, heading and footprint along each proposal's path, at every step."""
    n_k = branches.d.shape[1]
    ke = np.minimum(np.rint(roll.s / BRANCH_DS).astype(np.intp), n_k - 1)  # [P, T]
    d_e = props.pd.take(ke + props.row_k[:, None])
    psi = np.arctan(branches.dd.take(ke + (props.branch * n_k)[:, None]))
    cos_psi, sin_psi = np.abs(np.cos(psi)), np.abs(np.sin(psi))
    e_ext_s = 0.5 * (ego_len * cos_psi + ego_wid * sin_psi)
    e_ext_l = 0.5 * (ego_len * sin_psi + ego_wid * cos_psi)
    return _EgoAlong(ke, d_e, psi, e_ext_s, e_ext_l)


def _contacts(
    ag: _Agents, along: _AgentsAlong, props, eg: _EgoAlong, gaps: _Gaps, ego_len, ego_wid
):
    """At-fault contacts [P, A, T]: overlapping footprints, unless first hit from behind."""
    n_p, n_a = len(props.branch), ag.n
    ds_, dl_, abs_dl, reach_l = gaps.ds, gaps.dl, gaps.abs_dl, gaps.reach_l
    # footprints overlap: bounding boxes in the Frenet frame, then exact oriented boxes
    cand = (np.abs(ds_) < along.ext_s + eg.ext_s[:, None, :] + MARGIN_LON) & (
        abs_dl < reach_l + MARGIN_LAT
    )
    cand &= along.rel
    fault = np.zeros_like(cand)  # [P, A, T]
    ip, ia, it = np.nonzero(cand)
    if ip.size:
        hit = np.zeros_like(cand)
        hit[ip, ia, it] = _boxes_overlap(
            ds_[ip, ia, it],
            dl_[ip, ia, it],
            eg.psi[ip, it],
            ag.phi[props.lane[ip], ia, it],
            ego_len / 2 + MARGIN_LON,
            ego_wid / 2 + MARGIN_LAT,
            ag.length[ia] / 2,
            ag.width[ia] / 2,
        )
        # at fault unless hit from behind by an agent moving along the ego's path (crossing
        # traffic always counts; cutting in front of traffic is judged below), judged at
        # first contact (a forecast agent drives on through the ego afterwards)
        first_hit = np.argmax(hit, axis=2).ravel() + (N_SIM + 1) * np.arange(n_p * n_a)  # flat
        rear_first = (ds_.take(first_hit) < -0.5 * ego_len) & ~along.cross.take(first_hit)
        fault = hit & ~rear_first.reshape(n_p, n_a, 1)
    return fault


def _crossing_buffers(along: _AgentsAlong, roll: _Rollout, eg: _EgoAlong) -> list[np.ndarray]:
    """Crossing traffic also needs a time gap: ego footprints too close to it in time [P, A, T]."""
    # per shift: the moving ego's footprint at t overlaps where a crossing agent is
    # CROSS_AFTER_STEPS later or CROSS_BEFORE_STEPS earlier
    cross = along.cross & along.rel
    if not cross.any():
        return []
    P_s, P_lat, P_exts, P_extl = along.s, along.lat, along.ext_s, along.ext_l
    s_e, d_e = roll.s, eg.d
    t_idx = np.arange(N_SIM + 1)
    moving = (roll.v > STOPPED_SPEED)[:, None, :]
    out = []
    for shift in (CROSS_AFTER_STEPS, -CROSS_BEFORE_STEPS):
        ts = np.clip(t_idx + shift, 0, N_SIM)
        near = (
            np.abs(P_s[:, :, ts] - s_e[:, None, :]) < P_exts[:, :, ts] + eg.ext_s[:, None, :]
        ) & (np.abs(P_lat[:, :, ts] - d_e[:, None, :]) < P_extl[:, :, ts] + eg.ext_l[:, None, :])
        out.append(near & cross[:, :, ts] & moving)
    return out


def _cut_ins(ag: _Agents, along: _AgentsAlong, lanes: _Lanes, props, roll: _Rollout, eg, gaps, v0):
    """New followers the ego cuts in front of too hard [P, A, T] (None: no new follower)."""
    # a new follower (an agent not in the ego's lane now that the ego moves in front of: lane
    # change, merge) must not need to brake harder than B_FOLLOWER to stay behind
    ds_, abs_dl, reach_l = gaps.ds, gaps.abs_dl, gaps.reach_l
    beside = abs_dl < reach_l
    behind = beside & (ds_ < 0) & along.rel & ~along.cross & ~ag.in_ego_lane[None, :, None]
    if not behind.any():
        return None
    gap_f = np.maximum(-ds_ - along.ext_s - eg.ext_s[:, None, :], 0.1)
    closing = np.maximum(along.vs - roll.v[:, None, :], 0.0)
    # a mandatory lane change toward the route before the ego's lane ends may ask more
    dead = lanes.dead
    urgent = np.isfinite(dead[0]) and dead[0] < max(URGENT_DEAD_END_M, URGENT_DEAD_END_S * v0)
    b_follow = np.where(urgent & (props.route_gain > 0), B_FOLLOWER_URGENT, B_FOLLOWER)[
        :, None, None
    ]
    return behind & ((closing**2 > 2.0 * b_follow * gap_f) | (gap_f < FOLLOWER_GAP))


def _undrivable_times(collide_t, roll: _Rollout, props: _Proposals, zone, eg: _EgoAlong):
    """``collide_t`` [P], set to the horizon for a proposal hitting its wall or stuck in a zone."""
    wall_hit = roll.s[:, -1] > props.wall
    collide_t = np.where(wall_hit & ~np.isfinite(collide_t), HORIZON_S, collide_t)
    # standing (or ending the horizon slow) inside a conflict zone blocks crossing traffic
    in_zone = zone[props.lane[:, None], eg.ke]  # [P, T]
    slow = roll.v < ZONE_MIN_SPEED
    stuck = in_zone & slow
    stuck[:, 0] = False  # where it is now is not a choice any more
    stuck_t = np.where(stuck.any(axis=1), np.argmax(stuck, axis=1) * SIM_DT, np.inf)
    return np.where(
        ~np.isfinite(collide_t), np.where(np.isfinite(stuck_t), HORIZON_S, np.inf), collide_t
    )


def _waypoints(lanes: _Lanes, branches: _Branches, props, roll: _Rollout, best: int, ego):
    """The best proposal's first 3 s at 0.2 s, in the ego frame (x, y, heading, speed)."""
    cent, c_head = lanes.cent, lanes.c_head
    n_k = cent.shape[1]
    idx = np.arange(PLAN_STRIDE, _N_PLAN + 1, PLAN_STRIDE)
    b, li = props.branch[best], branches.lane[props.branch[best]]
    kf_plan = roll.s[best, idx] / BRANCH_DS
    k0 = np.minimum(np.maximum(np.floor(kf_plan).astype(np.intp), 0), n_k - 2)
    w = np.clip(kf_plan - k0, 0.0, 1.0)
    c_xy = cent[li, k0] * (1 - w)[:, None] + cent[li, k0 + 1] * w[:, None]
    ch = c_head[li, k0] * (1 - w) + c_head[li, k0 + 1] * w
    dl = branches.d[b, k0] * (1 - w) + branches.d[b, k0 + 1] * w
    ddl = branches.dd[b, k0] * (1 - w) + branches.dd[b, k0 + 1] * w
    plan_world = np.stack(
        [
            c_xy[:, 0] - np.sin(ch) * dl,
            c_xy[:, 1] + np.cos(ch) * dl,
            ch + np.arctan(ddl),
            roll.v[best, idx],
        ],
        -1,
    )
    x0, y0, h0 = float(ego.position[0]), float(ego.position[1]), float(ego.heading)
    return world_to_ego(plan_world, x0, y0, h0)


# ---------------------------------------------------------------------------------------------
# Expert


class Expert:
    """PDM-Closed-style planner: ``plan(scenario) -> [15, 4]`` ego-frame (x, y, heading, speed).

    ``lane_changes=False`` restricts it to the ego's lane (a PDM-Closed without lateral options).
    """

    def __init__(self, lane_changes: bool = True, keep_debug: bool = False) -> None:
        self.lane_changes = bool(lane_changes)
        self.keep_debug = bool(keep_debug)  # record which agents make each proposal collide
        self.reset()

    def reset(self) -> None:
        """Forget the previous decision (hysteresis); call between episodes."""
        self.last_decision = ExpertDecision()
        self._prev_target = None  # lane index the previous plan drove to
        self._prev_frac = None  # speed fraction of the previous plan (None: a stop)
        self._prev_key = None
        self._prev_time = -np.inf
        self.debug: dict = {}

    # -- main ---------------------------------------------------------------------------------

    def plan(self, scenario) -> np.ndarray:
        """Plan [15, 4] in the ego frame (x, y, heading, speed) for the scenario's current state."""
        ego = scenario.ego
        cache = cache_for(scenario.road.network)
        self._forget_other_episodes(scenario)
        v0 = max(float(ego.speed), 0.0)
        ego_len, ego_wid = float(ego.LENGTH), float(ego.WIDTH)
        # 1. target lanes: the ego's lane, and its neighbours on / toward the route
        lanes = self._target_lanes(scenario, cache, v0)
        # 2. forecasts on every target centreline, the conflicts they make, lateral branches
        ag = self._agents_on_centrelines(scenario, cache, lanes, v0, ego_len, ego_wid)
        zone, yield_s = _conflict_zones(ag, lanes, ego_len, ego_wid)
        cur_blocked = _ego_lane_blocked(ag, v0, ego_wid)
        branches = _lateral_branches(lanes, cur_blocked, v0)
        # 3. proposals: branch x speed fraction, + a yield stop, + an emergency stop; simulated
        props = _proposals(lanes, branches, yield_s, ego_len)
        along = _agents_along(ag, props, ego_wid)
        roll = _simulate(props, along, v0, ego_len)
        # 4. scoring: no at-fault collision and drivable (multiplicative), then weighted terms
        eg = _ego_along(roll, props, branches, ego_len, ego_wid)
        collide_t = self._collision_times(
            scenario, lanes, ag, along, props, roll, eg, v0, ego_len, ego_wid
        )
        collide_t = _undrivable_times(collide_t, roll, props, zone, eg)
        ok = ~np.isfinite(collide_t)  # multiplicative: no at-fault collision, stays drivable
        scores = self._score(lanes, branches, props, roll, ok, v0)
        best = self._choose(props, roll, zone, ok, scores.score, collide_t, v0, ego_len)
        # 5. the best proposal's first 3 s at 0.2 s, in the ego frame
        plan = _waypoints(lanes, branches, props, roll, best, ego)
        self._remember(
            lanes, branches, props, roll, best, ok, cur_blocked, yield_s, scores, collide_t
        )
        return plan

    def _forget_other_episodes(self, scenario) -> None:
        """Drop the hysteresis when the scenario changed or went back in time (a new episode)."""
        net = scenario.road.network
        key = (id(scenario), id(net))
        time_s = float(getattr(scenario, "time_s", 0.0))
        if key != self._prev_key or time_s < self._prev_time:
            self._prev_target = self._prev_frac = None
        self._prev_key, self._prev_time = key, time_s

    # -- 1. target lanes and their centrelines ------------------------------------------------

    def _target_lanes(self, scenario, cache, v0: float) -> _Lanes:
        """Step 1: the target lanes on the ego's road, their centrelines and allowed speeds."""
        roads, k, cur_index, _ = route_position(scenario, cache)
        costs = cache.route_costs(roads)
        cur_id = int(cur_index[2])
        cur_cost = costs[k][cur_id]
        targets = self._target_ids(scenario, cur_index, costs[k], cur_id, cur_cost, v0)
        cent, dead, limits, d0s, e0s, junction = self._centrelines(
            scenario, cache, roads, costs, k, targets, cur_id
        )
        c_head, v_allow = _allowed_speed(cent, limits)
        return _Lanes(
            roads=roads,
            k=k,
            costs=costs,
            cur_index=cur_index,
            cur_id=cur_id,
            cur_cost=cur_cost,
            targets=targets,
            cent=cent,
            c_head=c_head,
            limits=limits,
            v_allow=v_allow,
            dead=dead,
            d0s=d0s,
            e0s=e0s,
            junction=junction,
        )

    def _target_ids(self, scenario, cur_index, lane_costs, cur_id, cur_cost, v0) -> list[int]:
        """The ego's lane id, then its neighbours that lead no farther from the route."""
        targets = [cur_id]
        if self.lane_changes:
            # two lanes over only when the ego's lane is blocked (a wreck over two lanes)
            reach = (1, 2) if self._lane_blocked(scenario, cur_index, v0) else (1,)
            for n_over in reach:
                for j in (cur_id - n_over, cur_id + n_over):
                    if (
                        0 <= j < len(lane_costs)
                        and np.isfinite(lane_costs[j])
                        and (lane_costs[j] <= cur_cost or not np.isfinite(cur_cost))
                    ):
                        targets.append(j)
        return targets

    @staticmethod
    def _lane_blocked(scenario, index, v0) -> bool:
        """A slow or static object ahead in the ego's lane within reach (cheap lane-coordinate test)."""
        lane = scenario.road.network.get_lane(index)
        ego = scenario.ego
        s_ego = lane.local_coordinates(ego.position)[0]
        reach = v0 * HORIZON_S + 30.0
        for o in scenario.others:
            if o.speed >= BLOCKED_SPEED or not getattr(o, "solid", True):
                continue
            if (
                abs(o.position[0] - ego.position[0]) + abs(o.position[1] - ego.position[1])
                > 2 * reach
            ):
                continue
            s, lat = lane.local_coordinates(o.position)
            if 0.0 < s - s_ego < reach and abs(lat) < 0.5 * lane.width_at(s) + 0.5 * float(
                getattr(o, "WIDTH", 2.0)
            ):
                return True
        return False

    def _centrelines(self, scenario, cache, roads, costs, k, targets, cur_id):
        """Each target lane's centreline, dead end, limits, and the ego's offset and heading."""
        ego, net = scenario.ego, scenario.road.network
        h0 = float(ego.heading)
        cent, dead, limits, d0s, e0s = [], [], [], [], []
        junction = np.inf
        for j in targets:
            index = (*roads[k], j)
            lane = net.get_lane(index)
            s_l, lat_l = lane.local_coordinates(ego.position)
            xy, dead_end, lim = self._centreline(scenario, cache, roads, costs, k, index, s_l)
            if j == cur_id:
                junction, self._a0_cur = self._junction, self._a0
            cent.append(xy)
            dead.append(dead_end)
            limits.append(lim)
            d0s.append(lat_l)
            e0s.append(float(wrap_angle(h0 - lane.heading_at(s_l))))
        cent, limits, dead = np.stack(cent), np.stack(limits), np.array(dead)  # [L,K,2], [L,K], [L]
        return cent, dead, limits, d0s, e0s, junction

    def _centreline(self, scenario, cache, roads, costs, k, index, s0):
        """Uniform centreline [K,2] from the ego's station along the route, dead end [m], limits [K]."""
        seq = route_sequence(scenario, cache, roads, costs, k, index)
        s_first, arc_first = seq["s_first"], seq["arc_first"]
        if s0 <= s_first[-1]:
            a0 = float(np.interp(s0, s_first, arc_first)) if s0 >= 0 else arc_first[0] + s0
        else:
            a0 = arc_first[-1] + (s0 - s_first[-1])
        s = a0 + _STATIONS
        xy = along_xy(seq["x"], seq["y"], seq["arc"], seq["end_dir"], s)
        which = np.minimum(np.searchsorted(seq["ends"], s), len(seq["limits"]) - 1)
        dead = float(seq["arc"][-1] - a0) if seq["dead"] else np.inf
        self._a0 = a0
        ahead = seq["junctions"] - a0
        ahead = ahead[ahead > -0.5]
        self._junction = (
            float(ahead[0]) if ahead.size else np.inf
        )  # station of the next junction node
        return xy, dead, seq["limits"][which]

    # -- 2. forecasts on the centrelines ------------------------------------------------------

    def _agents_on_centrelines(self, scenario, cache, lanes: _Lanes, v0, ego_len, ego_wid):
        """Step 2: the forecasts on every target centreline (Frenet), kept where they matter."""
        roads, costs, k = lanes.roads, lanes.costs, lanes.k
        times = SIM_DT * np.arange(N_SIM + 1)
        seq0 = route_sequence(scenario, cache, roads, costs, k, lanes.cur_index)
        through = through_nodes(cache, seq0, self._a0_cur, v0)
        objs, a_xy, a_head, a_speed, a_len, a_wid, a_lanes = forecast(
            scenario, cache, times, through
        )
        n_a = len(objs)
        if not n_a:
            return _Agents(objs, 0)
        a_s, a_lat, kr, phi = frenet(lanes.cent, lanes.c_head, a_xy, a_head)
        cos_phi = np.cos(phi)
        cphi, sphi = np.abs(cos_phi), np.abs(np.sin(phi))
        ext_s = 0.5 * (a_len[None, :, None] * cphi + a_wid[None, :, None] * sphi)
        ext_l = 0.5 * (a_len[None, :, None] * sphi + a_wid[None, :, None] * cphi)
        a_vs = a_speed[None] * cos_phi  # speed along the centreline
        # agents whose lanes join a target centreline's lanes merge into the ego's path (they
        # will follow or lead it); the others that move across it at an angle cross it
        ego_lanes = [
            route_sequence(scenario, cache, roads, costs, k, (*roads[k], j))["lanes"]
            for j in lanes.targets
        ]
        shares = np.array([[not el.isdisjoint(al) for al in a_lanes] for el in ego_lanes])  # [L, A]
        angled = (cphi < CROSSING_COS) & (
            a_speed[None] > STOPPED_SPEED
        )  # moving at an angle to the path
        crossing = angled & ~shares[:, :, None]
        in_ego_lane = agents_in_ego_lane(tuple(scenario.ego.lane_index), a_lanes)
        relevant = _relevant(a_s, a_lat, phi, a_len, a_wid, lanes, v0, ego_len, ego_wid)
        # keep the agents that matter to some centreline (cheaper loops below)
        keep = np.flatnonzero(relevant.any(axis=(0, 2)))
        if len(keep) < n_a:
            a_s, a_lat, a_vs, ext_s, ext_l, relevant, crossing, kr, phi, angled = (
                x[:, keep]
                for x in (a_s, a_lat, a_vs, ext_s, ext_l, relevant, crossing, kr, phi, angled)
            )
            a_speed, a_len, a_wid, in_ego_lane = (
                a_speed[keep],
                a_len[keep],
                a_wid[keep],
                in_ego_lane[keep],
            )
            n_a = len(keep)
        return _Agents(
            objs=objs,
            n=n_a,
            keep=keep,
            s=a_s,
            lat=a_lat,
            vs=a_vs,
            ext_s=ext_s,
            ext_l=ext_l,
            phi=phi,
            kr=kr,
            relevant=relevant,
            angled=angled,
            crossing=crossing,
            speed=a_speed,
            length=a_len,
            width=a_wid,
            in_ego_lane=in_ego_lane,
        )

    # -- 4. scoring and the choice ------------------------------------------------------------

    def _collision_times(self, scenario, lanes, ag, along, props, roll, eg, v0, ego_len, ego_wid):
        """Step 4: the first time [P] each proposal collides at fault with an agent (inf: never)."""
        n_p, n_a = len(props.branch), ag.n
        collide_t = np.full(n_p, np.inf)
        if not n_a:
            return collide_t
        ds_ = along.s - roll.s[:, None, :]
        dl_ = along.lat - eg.d[:, None, :]
        abs_dl = np.abs(dl_)
        reach_l = along.ext_l + eg.ext_l[:, None, :]  # lateral distance of the footprints touching
        gaps = _Gaps(ds_, dl_, abs_dl, reach_l)
        fault = _contacts(ag, along, props, eg, gaps, ego_len, ego_wid)
        any_t = fault.any(axis=1)  # [P, T]
        for buffered in _crossing_buffers(along, roll, eg):
            any_t |= buffered.any(axis=1)
            if self.keep_debug:
                fault = fault | buffered
        cut = _cut_ins(ag, along, lanes, props, roll, eg, gaps, v0)
        if cut is not None:
            any_t |= cut.any(axis=1)
            if self.keep_debug:
                fault = fault | cut
        if self.keep_debug:
            self._fault_agents = [
                sorted(
                    {
                        scenario.agent_id(ag.objs[ag.keep[a]])
                        for a in np.flatnonzero(fault[p].any(axis=1))
                    }
                )
                for p in range(n_p)
            ]
        first = np.argmax(any_t, axis=1)
        return np.where(any_t.any(axis=1), first * SIM_DT, np.inf)

    def _score(self, lanes: _Lanes, branches, props: _Proposals, roll: _Rollout, ok, v0) -> _Scores:
        """Step 4: progress, time-to-collision, comfort, route lane, lane changes and hysteresis."""
        n_p = len(props.branch)
        p_branch, p_frac, p_lane = props.branch, props.frac, props.lane
        costs, k, cur_cost, dead = lanes.costs, lanes.k, lanes.cur_cost, lanes.dead
        progress = roll.s[:, -1]
        best_prog = progress[ok].max() if ok.any() else progress.max()
        prog_score = progress / best_prog if best_prog > 5.0 else np.ones(n_p)
        n_ttc = int(round(TTC_HORIZON_S / SIM_DT))
        dv_w = roll.dv[:, :n_ttc]
        ttc = np.where(
            dv_w > 0.1, np.maximum(roll.gap[:, :n_ttc], 0.0) / np.maximum(dv_w, 0.1), np.inf
        )
        ttc_score = np.clip(ttc.min(axis=1) / TTC_GOOD, 0.0, 1.0)
        comfort = (np.abs(roll.a[:, :_N_PLAN]).max(axis=1) <= COMFORT_ACCEL).astype(float)
        target_ids = np.array(lanes.targets)[p_lane]
        tgt_cost = costs[k][target_ids]
        cc = cur_cost if np.isfinite(cur_cost) else tgt_cost.max()
        route_score = np.clip(0.5 - 0.5 * (tgt_cost - cc), 0.0, 1.0)  # 1 toward, .5 same, 0 away
        lane_change = np.abs(target_ids - lanes.cur_id)
        # the route lane matters more the closer the ego's lane ends (a mandatory lane change)
        w_route = W_ROUTE
        if cur_cost > 0 and np.isfinite(dead[0]):
            d_urgent = max(ROUTE_URGENT_M, ROUTE_URGENT_S * v0)
            w_route = W_ROUTE * (
                1.0 + ROUTE_URGENCY_GAIN * float(np.clip(1.0 - dead[0] / d_urgent, 0.0, 1.0))
            )
        bonus = np.zeros(n_p)
        if self._prev_target is not None and self._prev_target[:2] == lanes.roads[k]:
            bonus = np.where(target_ids == self._prev_target[2], HYSTERESIS_BONUS, 0.0)
        if self._prev_frac is not None:  # keep the speed class too (no go / stop dithering)
            same = np.abs(p_frac - self._prev_frac) <= 1e-8 + 1e-5 * abs(
                self._prev_frac
            )  # = np.isclose
            bonus = bonus + np.where(same & ~props.emerg, SPEED_HYSTERESIS_BONUS, 0.0)
        score = (
            W_PROGRESS * prog_score
            + W_TTC * ttc_score
            + W_COMFORT * comfort
            + w_route * route_score
            - LANE_CHANGE_COST * lane_change
            - EVASIVE_COST * np.array(branches.evasive)[p_branch]
            + bonus
        ) / W_TOTAL
        return _Scores(score, prog_score, ttc_score, comfort, route_score)

    def _choose(
        self, props: _Proposals, roll: _Rollout, zone, ok, score, collide_t, v0, ego_len
    ) -> int:
        """The best safe proposal; else the way through a committed zone, or the latest crash."""
        n_k = zone.shape[1]
        progress = roll.s[:, -1]
        # committed: going through a conflict zone now (it starts within reach of the ego's nose);
        # stopping there would block the crossing traffic, so going on is the only way out
        reach = int(min(n_k - 1, (ego_len + v0 * COMMIT_S) / BRANCH_DS))
        committed = (
            self._prev_frac is not None and v0 > COMMIT_SPEED and bool(zone[0, : reach + 1].any())
        )
        if ok.any():
            return int(np.argmax(np.where(ok, score, -np.inf)))
        if committed:  # every proposal collides: the fastest way through
            return int(np.argmax(np.where(props.emerg | props.yield_, -np.inf, progress)))
        # every proposal collides: postpone the collision as long as possible, then slow down
        return int(np.lexsort((-progress, -collide_t))[0])

    # -- 5. the decision ----------------------------------------------------------------------

    def _remember(
        self, lanes, branches, props, roll, best, ok, cur_blocked, yield_s, scores, collide_t
    ) -> None:
        """Step 5: the decision (``last_decision``), the next replan's hysteresis, the debug."""
        li = branches.lane[props.branch[best]]
        p_lane, p_emerg = props.lane, props.emerg
        target_id = lanes.targets[li]
        keep_ok = ok[(p_lane == 0) & ~p_emerg]
        avoid = target_id != lanes.cur_id and (cur_blocked or not keep_ok.any())
        self.last_decision = ExpertDecision(
            lane_offset=int(np.sign(target_id - lanes.cur_id)),
            target_speed=float(props.frac[best] * lanes.limits[li, 0]),
            emergency=bool(p_emerg[best]),
            critical=bool(roll.a[best, :_N_PLAN].min() < -CRITICAL_DECEL or avoid),
        )
        self._prev_target = (*lanes.roads[lanes.k], target_id)
        self._prev_frac = None if p_emerg[best] or props.yield_[best] else float(props.frac[best])
        self.debug = dict(
            targets=lanes.targets,
            p_branch=props.branch,
            p_frac=props.frac,
            p_lane=p_lane,
            score=scores.score,
            collide_t=collide_t,
            prog=scores.prog,
            ttc=scores.ttc,
            comfort=scores.comfort,
            route=scores.route,
            best=best,
            a_min=roll.a[:, :_N_PLAN].min(axis=1),
            s_end=roll.s[:, -1],
            v_end=roll.v[:, -1],
            blocked=cur_blocked,
            yield_s=yield_s,
        )
