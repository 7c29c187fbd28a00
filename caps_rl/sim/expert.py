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
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from caps_rl.sim.control import world_to_ego, wrap_angle

# -- time base --------------------------------------------------------------------------------
SIM_DT = 0.1  # [s] proposal simulation step
HORIZON_S = 4.0  # [s] proposal simulation horizon
N_SIM = int(round(HORIZON_S / SIM_DT))  # 40 steps
PLAN_DT = 0.2  # [s] plan waypoint spacing
PLAN_STEPS = 15  # waypoints (t = 0.2 .. 3.0 s)
PLAN_STRIDE = int(round(PLAN_DT / SIM_DT))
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

# -- proposals --------------------------------------------------------------------------------
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)  # of the lane speed limit
LANE_CHANGE_TIME = 3.0  # [s] blend duration of a normal lane change
EVASIVE_CHANGE_TIME = 1.8  # [s] blend duration of an evasive lane change (blocked lane only)
DOUBLE_CHANGE_STRETCH = 1.5  # [-] blend length factor when changing two lanes at once
KEEP_BLEND_TIME = 1.5  # [s] blend back to the current centreline
BLEND_MIN = 8.0  # [m] shortest blend length
BRANCH_DS = 1.0  # [m] sampling of branch centrelines
BRANCH_LENGTH = 200.0  # [m] centreline length ahead of the ego
_STATIONS = BRANCH_DS * np.arange(
    int(round(BRANCH_LENGTH / BRANCH_DS)) + 1
)  # [m] centreline samples [K]
SEQ_BACK = 60.0  # [m] cached lane sequences start this far before their first lane (straight)
PROJ_STRIDE = 4  # project on every 4th centreline sample (4 m), then refine on its tangent
CORRIDOR_MARGIN = 0.3  # [m] lateral margin of the IDM corridor (beyond the two half widths)
RELEVANT_LAT = 7.5  # [m] agents farther from a centreline than this are ignored for it
RELEVANT_BEHIND = 30.0  # [m] ... or farther behind the ego's station than this
RELEVANT_AHEAD = 60.0  # [m] ... or farther ahead than the ego can reach in the horizon plus this
FORECAST_RADIUS = 160.0  # [m] agents farther from the ego are not forecast
LANE_TAU = 0.8  # [s] time constant of a forecast agent's return to its lane centre

# -- longitudinal model (IDM / ACC) -----------------------------------------------------------
A_MAX = 3.0  # [m/s2] IDM maximum acceleration
B_COMFORT = 3.0  # [m/s2] IDM comfortable deceleration
B_MAX = 8.0  # [m/s2] hardest braking the ego can do (Scenario.ACCEL_RANGE)
B_EMERGENCY = 7.5  # [m/s2] emergency stop proposal
IDM_DELTA = 4  # [-] (hard-wired as r2 * r2 in the loop)
IDM_HEADWAY = 1.3  # [s]
IDM_S0 = 3.0  # [m] jam distance (bumper to bumper)
A_LAT_MAX = 4.5  # [m/s2] lateral acceleration bound that caps speed on curves
CURVE_DECEL = 2.0  # [m/s2] deceleration assumed when slowing for a curve or a limit ahead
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
DEFAULT_LIMIT = 20.0  # [m/s] speed limit of a lane without one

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


# ---------------------------------------------------------------------------------------------
# Road network geometry, cached per RoadNetwork


def _lane_s_samples(lane, n: int) -> np.ndarray:
    return np.array([0.0, lane.length]) if n == 2 else np.linspace(0.0, lane.length, n)


class _NetworkCache:
    """Sampled lane centrelines and lane connectivity of one highway-env RoadNetwork."""

    def __init__(self, network) -> None:
        self.network = network
        self.points: dict = {}  # lane_index -> [n, 2] samples along the centreline
        self.successors: dict = {}  # (lane_index, next_road) -> [lane ids]
        self.costs: dict = {}  # route roads -> per-road arrays of lane changes still needed
        self.paths: dict = {}  # lane sequence -> its polyline from the first lane's start (lane_path)

    def lane_points(self, index) -> np.ndarray:
        pts = self.points.get(index)
        if pts is None:
            lane = self.network.get_lane(index)
            if type(lane).__name__ == "StraightLane":
                n = 2
            else:
                n = max(2, int(np.ceil(lane.length / BRANCH_DS)) + 1)
            pts = np.array([lane.position(si, 0.0) for si in _lane_s_samples(lane, n)])
            self.points[index] = pts
        return pts

    def lane_path(self, lanes: tuple) -> dict:
        """A lane sequence's polyline from its first lane's start, for ``_agent_path`` (cached).

        The raw points (the first lane's samples at ``stations``, then ``_sequence_tail``), the
        deduplicated polyline (x, y) with per-segment lengths and headings, and each raw point's
        index in it (``index``, -1 where dropped as a near-duplicate, as ``_sequence_points`` does).
        """
        path = self.paths.get(lanes)
        if path is None:
            first = self.network.get_lane(lanes[0])
            pts0 = self.lane_points(lanes[0])
            raw = np.vstack([pts0, *_sequence_tail(self, lanes, pts0[-1])])
            keep = np.concatenate([[True], np.linalg.norm(np.diff(raw, axis=0), axis=1) > 1e-6])
            pts = raw[keep]
            path = dict(
                stations=_lane_s_samples(first, len(pts0)),
                index=np.where(keep, np.cumsum(keep) - 1, -1),
                x=pts[:, 0].copy(),
                y=pts[:, 1].copy(),
                seg=np.linalg.norm(np.diff(pts, axis=0), axis=1),
                seg_h=_seg_headings(pts),
                end_dir=_end_dir(pts[-1], pts[-2]) if len(pts) >= 2 else None,
            )
            self.paths[lanes] = path
        return path

    def lane_successors(self, index, next_road, strict: bool = True) -> list[int]:
        """Lanes of ``next_road`` continuing lane ``index``: its end meets their start, closest both ways.

        highway-env joins roundabout pieces loosely (gaps of ~5.6 m), so "meets" is "closest, < 8 m".
        ``strict=False`` (traffic forecasts): the closest lane of ``next_road``, as highway-env's
        vehicles do (they leave the roundabout from the inner lane, across the outer one).
        """
        if not strict:
            succ = self.lane_successors(index, next_road)
            if succ:
                return succ
            key = (index, next_road, "loose")
            succ = self.successors.get(key)
            if succ is None:
                net = self.network
                succ = []
                if next_road[0] == index[1] and next_road[1] in net.graph.get(index[1], {}):
                    end = net.get_lane(index).position(net.get_lane(index).length, 0.0)
                    there = net.graph[index[1]][next_road[1]]
                    d = [float(np.hypot(*(lane.position(0.0, 0.0) - end))) for lane in there]
                    if min(d) < 12.0:
                        succ = [int(np.argmin(d))]
                self.successors[key] = succ
            return succ
        key = (index, next_road)
        succ = self.successors.get(key)
        if succ is None:
            net = self.network
            _from, _to, i = index
            succ = []
            if next_road[0] == _to and next_road[1] in net.graph.get(_to, {}):
                here = net.graph[_from][_to]
                there = net.graph[_to][next_road[1]]
                ends = np.array([lane.position(lane.length, 0.0) for lane in here])
                starts = np.array([lane.position(0.0, 0.0) for lane in there])
                d = np.linalg.norm(ends[:, None, :] - starts[None, :, :], axis=-1)  # [here, there]
                i = 0 if i is None else i
                for j in range(len(there)):
                    if (
                        d[i, j] <= d[i].min() + 0.5
                        and d[i, j] <= d[:, j].min() + 0.5
                        and d[i, j] < 8.0
                    ):
                        succ.append(j)
            self.successors[key] = succ
        return succ

    def route_costs(self, roads: tuple) -> list[np.ndarray]:
        """Per route road, per lane: lane changes still needed to stay on the route (inf: never)."""
        costs = self.costs.get(roads)
        if costs is None:
            net = self.network
            n = len(roads)
            costs = [None] * n
            for k in range(n - 1, -1, -1):
                n_lanes = len(net.graph[roads[k][0]][roads[k][1]])
                if k == n - 1:
                    conn = np.zeros(n_lanes)
                else:
                    conn = np.full(n_lanes, np.inf)
                    for i in range(n_lanes):
                        succ = self.lane_successors((*roads[k], i), roads[k + 1])
                        if succ:
                            conn[i] = min(costs[k + 1][j] for j in succ)
                ids = np.arange(n_lanes)
                costs[k] = np.min(np.abs(ids[:, None] - ids[None, :]) + conn[None, :], axis=1)
            self.costs[roads] = costs
        return costs


_CACHES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _cache_for(network) -> _NetworkCache:
    cache = _CACHES.get(network)
    if cache is None:
        cache = _NetworkCache(network)
        _CACHES[network] = cache
    return cache


def _sequence_start(lane, s0: float) -> np.ndarray:
    """World point at station ``s0`` of a sequence's first lane (on its backward extension if < 0)."""
    if s0 < 0:
        h = lane.heading_at(0.0)
        return lane.position(0.0, 0.0) + s0 * np.array([np.cos(h), np.sin(h)])
    return lane.position(min(s0, lane.length), 0.0)


def _sequence_tail(cache: _NetworkCache, lanes, prev_end: np.ndarray) -> list[np.ndarray]:
    """Point chunks of ``lanes[1:]``, each from where the previous chunk ended (chords over gaps)."""
    net = cache.network
    chunks = []
    for index in lanes[1:]:
        lane = net.get_lane(index)
        pts = cache.lane_points(index)
        s_start = lane.local_coordinates(prev_end)[0]
        if s_start > 0.5:  # overlapping lanes: skip the part already covered
            s_start = min(s_start, lane.length)
            pts = np.vstack(
                [lane.position(s_start, 0.0)[None], pts[_lane_s_samples(lane, len(pts)) > s_start]]
            )
        chunks.append(pts)
        prev_end = pts[-1]
    return chunks


def _sequence_points(cache: _NetworkCache, lanes: list, s0: float) -> np.ndarray:
    """World points along a lane sequence from station ``s0`` on the first lane (chords over gaps)."""
    first = cache.network.get_lane(lanes[0])
    pts0 = cache.lane_points(lanes[0])
    start = _sequence_start(first, s0)
    head = pts0[_lane_s_samples(first, len(pts0)) > s0]
    tail = _sequence_tail(cache, lanes, head[-1] if len(head) else start)
    pts = np.vstack([start[None], head, *tail])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return pts[np.concatenate([[True], seg > 1e-6])]


def _arc(points: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _end_dir(last: np.ndarray, before: np.ndarray) -> np.ndarray:
    """Unit direction of a polyline's last segment (its straight extension)."""
    d = last - before
    return d / max(float(np.hypot(*d)), 1e-9)


def _seg_headings(points: np.ndarray) -> np.ndarray:
    """Heading [N-1] of each segment of a polyline."""
    seg = np.diff(points, axis=0)
    return np.arctan2(seg[:, 1], seg[:, 0])


def _along_xy(x: np.ndarray, y: np.ndarray, arc: np.ndarray, end_dir: np.ndarray, s) -> np.ndarray:
    """xy [N,2] at arc lengths ``s`` on the polyline (x, y), extended straight along ``end_dir``."""
    xy = np.empty((len(s), 2))
    xy[:, 0] = np.interp(s, arc, x)
    xy[:, 1] = np.interp(s, arc, y)
    xy += np.maximum(s - arc[-1], 0.0)[:, None] * end_dir
    return xy


def _seg_value(values: np.ndarray, arc: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Per-segment ``values`` of the segments holding arc lengths ``s`` (the first one before the
    start, the last one past the end): ``values[clip(searchsorted(arc, s, "right") - 1, 0, n - 1)]``."""
    return values[np.searchsorted(arc[1:-1], s, side="right")]


def _along(points: np.ndarray, arc: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """xy [N,2] and heading [N] at arc lengths ``s`` on a polyline, extended straight past its end."""
    xy = _along_xy(points[:, 0], points[:, 1], arc, _end_dir(points[-1], points[-2]), s)
    return xy, _seg_value(_seg_headings(points), arc, s)


def _agent_path(cache: _NetworkCache, lanes: tuple, s0: float, s: np.ndarray):
    """``_along(pts, _arc(pts), s)`` for ``pts = _sequence_points(cache, lanes, s0)``, or None when
    ``pts`` has fewer than 2 points.

    Slices the lane sequence's cached polyline (``_NetworkCache.lane_path``) at ``s0`` instead of
    rebuilding it: the same points, segment lengths and headings, so the same result bit for bit.
    Rebuilds where the slice's first point is one ``_sequence_points`` would drop.
    """
    path = cache.lane_path(lanes)
    j = int(np.searchsorted(path["stations"], s0, side="right"))  # first raw point beyond s0
    m = int(path["index"][j]) if j < len(path["index"]) else -1  # ... in the deduplicated polyline
    if m >= 0:
        x, y = path["x"], path["y"]
        start = _sequence_start(cache.network.get_lane(lanes[0]), s0)
        dx, dy = x[m] - start[0], y[m] - start[1]
        seg0 = np.sqrt(dx * dx + dy * dy)
        if seg0 > 1e-6:
            arc = np.concatenate(([0.0, seg0], path["seg"][m:])).cumsum()
            end_dir = (
                path["end_dir"] if len(x) - m >= 2 else _end_dir(np.array([x[m], y[m]]), start)
            )
            x, y = np.concatenate(([start[0]], x[m:])), np.concatenate(([start[1]], y[m:]))
            seg_h = np.concatenate(([np.arctan2(dy, dx)], path["seg_h"][m:]))
            return _along_xy(x, y, arc, end_dir, s), _seg_value(seg_h, arc, s)
    pts = _sequence_points(cache, lanes, s0)
    if len(pts) < 2:
        return None
    return _along(pts, _arc(pts), s)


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


def _idm_rollout(v0: float, wall, a_hi, path_d, inv_v_des, agents=None):
    """Every proposal driven N_SIM steps of SIM_DT with IDM (ACC variant) behind its leader.

    wall [P]: station of a standing obstacle (dead end, yield line); a_hi [P]: acceleration cap;
    path_d, inv_v_des [P, K]: lateral offset of the path and 1 / desired speed at each station
    (BRANCH_DS apart); agents: None or the forecasts along each proposal [P, A, T + 1]: station,
    station of the rear bumper less half the ego, lateral offset, corridor half width (< 0 where
    never a leader) and speed along the path.
    Returns station, speed [P, T + 1], acceleration, gap to the leader (or wall), closing speed [P, T].
    """
    n_p, n_k = path_d.shape
    n_a = 0 if agents is None else agents[0].shape[1]
    # leader candidates, time-major [5, T + 1, P, 1 + A] (contiguous per step); column 0 is the
    # wall: a standing leader, always ahead and overlapping (argmin takes the first of equal gaps,
    # so a tie goes to the wall, as does "an agent only leads when it is closer than the wall")
    cand = np.empty((5, N_SIM + 1, n_p, 1 + n_a))
    for c, wall_value in zip(cand, (np.inf, wall, 0.0, np.inf, 0.0), strict=True):
        c[..., 0] = wall_value
    if agents is not None:
        for c, x in zip(cand, agents, strict=True):
            c[..., 1:] = x.transpose(2, 0, 1)
    cand_s, cand_gap, cand_lat, cand_half, cand_vs = cand
    no_gap = np.full((n_p, 1 + n_a), np.inf)
    row_a = np.arange(n_p) * (1 + n_a)  # row offsets into a flattened [P, 1 + A] step
    table = np.stack([path_d, inv_v_des], axis=-1).reshape(-1, 2)  # [P*K, 2]: one gather a step
    row_k = np.arange(n_p) * n_k
    # the model's constants as [P] vectors: numpy takes array operands faster than Python scalars
    consts = np.array(
        [
            0.0,
            1.0,
            0.1,
            A_MAX,
            -B_COMFORT,
            IDM_S0,
            IDM_HEADWAY,
            1.0 / (2.0 * np.sqrt(A_MAX * B_COMFORT)),
            -0.5,
            B_COMFORT,
            1 / B_COMFORT,
            -1.0 / SIM_DT,
            -B_MAX,
            SIM_DT,
            0.5 * SIM_DT,
        ]
    )
    (
        zero,
        one,
        gap_min,
        a_max,
        free_min,
        jam,
        headway,
        inv_2sab,
        cah,
        b_comf,
        inv_b_comf,
        stop,
        b_max,
        dt,
        half_dt,
    ) = np.repeat(consts[:, None], n_p, axis=1)
    s_e = np.zeros((N_SIM + 1, n_p))
    v_e = np.zeros((N_SIM + 1, n_p))
    v_e[0] = v0
    a_e, gap_t, dv_t = (np.empty((N_SIM, n_p)) for _ in range(3))
    for t in range(N_SIM):
        s, v = s_e[t], v_e[t]
        ki = np.minimum((s * (1.0 / BRANCH_DS)).astype(np.intp), n_k - 1)
        d_now, inv_vdes = table.take(ki + row_k, axis=0).T
        # leader: nearest candidate ahead overlapping the ego's current lateral offset
        sc = s[:, None]
        ahead = cand_s[t] > sc
        ahead &= np.abs(cand_lat[t] - d_now[:, None]) < cand_half[t]
        g = np.where(ahead, cand_gap[t] - sc, no_gap)
        ia = g.argmin(axis=1) + row_a
        gap = g.take(ia)
        dv = np.subtract(v, cand_vs[t].take(ia), out=dv_t[t])
        gap_t[t] = gap
        inv_gap = one / np.maximum(gap, gap_min)  # 0 on a free road
        # IDM: free-road term (capped braking above the desired speed) + interaction
        r2 = v * inv_vdes
        r2 *= r2
        free = np.maximum(a_max - a_max * r2 * r2, free_min)  # IDM_DELTA = 4
        s_star = jam + np.maximum(v * (headway + dv * inv_2sab), zero)
        a_idm = free - a_max * (s_star * inv_gap) ** 2
        # ACC model (Kesting et al. 2010, coolness 1): no over-braking where the constant-
        # acceleration heuristic (leader at constant speed) finds the situation uncritical
        a_cah = np.maximum(dv, zero) ** 2 * (cah * inv_gap)
        acc = np.where(
            a_idm >= a_cah, a_idm, a_cah + b_comf * np.tanh((a_idm - a_cah) * inv_b_comf)
        )
        acc = np.maximum(
            np.minimum(acc, a_hi), np.maximum(v * stop, b_max), out=a_e[t]
        )  # never reverse
        v_next = np.add(v, acc * dt, out=v_e[t + 1])
        np.add(s, (v + v_next) * half_dt, out=s_e[t + 1])
    return s_e.T, v_e.T, a_e.T, gap_t.T, dv_t.T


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

    # -- 1. route and branches ----------------------------------------------------------------
    @staticmethod
    def _route_position(scenario, cache):
        """(route roads, index k of the ego's road in them, ego lane index, station on it)."""
        ego, net = scenario.ego, cache.network
        roads = tuple(tuple(r[:2]) for r in scenario.route)
        index = ego.lane_index
        if index is None or tuple(index[:2]) not in roads:
            # off the route's roads (junction overlap, pushed off): closest lane of a route road
            best_d = np.inf
            for f, t in roads:
                for i, lane in enumerate(net.graph[f][t]):
                    d = lane.distance_with_heading(ego.position, ego.heading)
                    if d < best_d:
                        index, best_d = (f, t, i), d
        k = roads.index(tuple(index[:2]))
        s0 = net.get_lane(index).local_coordinates(ego.position)[0]
        # past the end of its lane: continue on the successor along the route
        while k + 1 < len(roads) and s0 > net.get_lane(index).length:
            succ = cache.lane_successors(index, roads[k + 1])
            if not succ:
                break
            index = (*roads[k + 1], succ[0])
            k += 1
            s0 = net.get_lane(index).local_coordinates(ego.position)[0]
        return roads, k, index, s0

    @staticmethod
    def _sequence(scenario, cache, roads, costs, k, index) -> dict:
        """Route lane sequence from the start of lane ``index`` (cached): polyline, arcs, limits."""
        key = ("seq", roads, k, index)
        seq = cache.points.get(key)
        if seq is not None:
            return seq
        net = cache.network
        first = net.get_lane(index)
        lanes, total, dead, kk, cur = [index], first.length, False, k, index
        while total < first.length + BRANCH_LENGTH + 10.0:  # enough ahead of any station on lane 0
            if kk + 1 >= len(roads):
                break  # route ends: straight extension, no wall
            succ = cache.lane_successors(cur, roads[kk + 1])
            if not succ:
                dead = True
                break
            cur = (*roads[kk + 1], min(succ, key=lambda j: costs[kk + 1][j]))
            lanes.append(cur)
            total += net.get_lane(cur).length
            kk += 1
        h0 = first.heading_at(0.0)
        back = first.position(0.0, 0.0) - SEQ_BACK * np.array([np.cos(h0), np.sin(h0)])
        pts = np.vstack([back[None], _sequence_points(cache, lanes, 0.0)])
        if len(pts) < 3:
            pts = np.vstack([pts[:2], pts[1:2] + np.array([np.cos(h0), np.sin(h0)])])
        arc = _arc(pts)
        # lane-0 stations of its samples (SineLane stations are not arc lengths)
        n0 = len(cache.lane_points(index))
        s_first = _lane_s_samples(first, n0)
        arc_first = arc[1 : 1 + n0]
        # arc where each lane of the sequence ends (speed limits apply up to there)
        ends, acc = [], arc_first[-1]
        for li in lanes[1:]:
            acc = acc + net.get_lane(li).length
            ends.append(acc)
        limits = np.array([scenario.speed_limit_mps(i) for i in lanes], dtype=np.float64)
        limits = np.where(np.isfinite(limits) & (limits > 0), limits, DEFAULT_LIMIT)
        # junction nodes passed between consecutive lanes (a branch or a merge): natural stop lines
        n_in: dict = {}
        for tos in net.graph.values():
            for t in tos:
                n_in[t] = n_in.get(t, 0) + 1
        all_ends = [arc_first[-1]] + ends
        junctions = [
            all_ends[i]
            for i, li in enumerate(lanes[:-1])
            if len(net.graph.get(li[1], {})) > 1 or n_in.get(li[1], 0) > 1
        ]
        seq = dict(
            pts=pts,
            x=pts[:, 0].copy(),
            y=pts[:, 1].copy(),
            end_dir=_end_dir(pts[-1], pts[-2]),
            arc=arc,
            s_first=s_first,
            arc_first=arc_first,
            ends=np.array(all_ends),
            limits=limits,
            dead=dead,
            lanes={tuple(li) for li in lanes},
            junctions=np.array(junctions),
            lane_list=[tuple(li) for li in lanes],
        )
        cache.points[key] = seq
        return seq

    def _centreline(self, scenario, cache, roads, costs, k, index, s0):
        """Uniform centreline [K,2] from the ego's station along the route, dead end [m], limits [K]."""
        seq = self._sequence(scenario, cache, roads, costs, k, index)
        s_first, arc_first = seq["s_first"], seq["arc_first"]
        if s0 <= s_first[-1]:
            a0 = float(np.interp(s0, s_first, arc_first)) if s0 >= 0 else arc_first[0] + s0
        else:
            a0 = arc_first[-1] + (s0 - s_first[-1])
        s = a0 + _STATIONS
        xy = _along_xy(seq["x"], seq["y"], seq["arc"], seq["end_dir"], s)
        which = np.minimum(np.searchsorted(seq["ends"], s), len(seq["limits"]) - 1)
        dead = float(seq["arc"][-1] - a0) if seq["dead"] else np.inf
        self._a0 = a0
        ahead = seq["junctions"] - a0
        ahead = ahead[ahead > -0.5]
        self._junction = (
            float(ahead[0]) if ahead.size else np.inf
        )  # station of the next junction node
        return xy, dead, seq["limits"][which]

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

    # -- 2. forecasts -------------------------------------------------------------------------
    @staticmethod
    def _through_nodes(cache, seq, a0, v0) -> dict:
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

    @staticmethod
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

    def _forecast(self, scenario, cache, times, through=None):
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
                and (
                    own_s if own is ego_lane_obj else ego_lane_obj.local_coordinates(o.position)[0]
                )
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
                and self._merges_from_side(cache, tuple(o.lane_index), through)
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
            if (
                type(lane).__name__ == "StraightLane" and s0 + s_t[-1] <= lane.length + 5.0
            ):  # fast path
                straight[a] = True
                station[a] = s0 + s_t
                frame[a] = lane.start, lane.direction, lane.direction_lateral
                heading[a] = lane.heading
            else:
                lanes, need, cur = [index], s0 + s_t[-1] + 5.0 - lane.length, index
                roads = [tuple(r[:2]) for r in (getattr(o, "route", None) or [])]
                while need > 0 and len(lanes) < 6:
                    nxt = self._agent_next_road(cache, cur, roads)
                    succ = cache.lane_successors(cur, nxt, strict=False) if nxt is not None else []
                    if not succ:
                        break
                    cur = (*nxt, succ[0])
                    lanes.append(cur)
                    need -= net.get_lane(cur).length
                lane_sets[a].update(tuple(li) for li in lanes)
                path = _agent_path(cache, tuple(lanes), s0, s_t)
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

    @staticmethod
    def _agent_next_road(cache, index, route_roads):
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

    # -- main ---------------------------------------------------------------------------------
    def plan(self, scenario) -> np.ndarray:
        """Plan [15, 4] in the ego frame (x, y, heading, speed) for the scenario's current state."""
        ego = scenario.ego
        net = scenario.road.network
        cache = _cache_for(net)
        key = (id(scenario), id(net))
        time_s = float(getattr(scenario, "time_s", 0.0))
        if key != self._prev_key or time_s < self._prev_time:
            self._prev_target = self._prev_frac = None
        self._prev_key, self._prev_time = key, time_s
        x0, y0, h0 = float(ego.position[0]), float(ego.position[1]), float(ego.heading)
        v0 = max(float(ego.speed), 0.0)
        ego_len, ego_wid = float(ego.LENGTH), float(ego.WIDTH)
        times = SIM_DT * np.arange(N_SIM + 1)

        # 1. target lanes: the ego's lane, and its neighbours on / toward the route
        roads, k, cur_index, _ = self._route_position(scenario, cache)
        costs = cache.route_costs(roads)
        cur_id = int(cur_index[2])
        cur_cost = costs[k][cur_id]
        targets = [cur_id]
        if self.lane_changes:
            # two lanes over only when the ego's lane is blocked (a wreck over two lanes)
            reach = (1, 2) if self._lane_blocked(scenario, cur_index, v0) else (1,)
            for n_over in reach:
                for j in (cur_id - n_over, cur_id + n_over):
                    if (
                        0 <= j < len(costs[k])
                        and np.isfinite(costs[k][j])
                        and (costs[k][j] <= cur_cost or not np.isfinite(cur_cost))
                    ):
                        targets.append(j)
        n_l = len(targets)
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
        n_k = cent.shape[1]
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

        # 2. forecasts, projected on every target centreline (Frenet: station, lateral offset)
        seq0 = self._sequence(scenario, cache, roads, costs, k, cur_index)
        through = self._through_nodes(cache, seq0, self._a0_cur, v0)
        objs, a_xy, a_head, a_speed, a_len, a_wid, a_lanes = self._forecast(
            scenario, cache, times, through
        )
        n_a = len(objs)
        if n_a:
            coarse = cent[:, ::PROJ_STRIDE]  # [L, Kc, 2]
            n_c = coarse.shape[1]
            pxy = a_xy[:, _PROJ_T]  # [A, Tp, 2]
            # nearest coarse sample: |p - c|^2 = |p|^2 - 2 p.c + |c|^2, one matrix product
            flat_c = coarse.reshape(-1, 2)
            d2 = 2.0 * pxy.reshape(-1, 2) @ flat_c.T
            d2 = np.subtract((flat_c**2).sum(-1), d2, out=d2)  # [A*Tp, L*Kc] (+|p|^2)
            kc = (
                d2.reshape(n_a, len(_PROJ_T), n_l, n_c).argmin(axis=-1).transpose(2, 0, 1)
            )  # [L, A, Tp]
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
            cos_phi = np.cos(phi)
            cphi, sphi = np.abs(cos_phi), np.abs(np.sin(phi))
            ext_s = 0.5 * (a_len[None, :, None] * cphi + a_wid[None, :, None] * sphi)
            ext_l = 0.5 * (a_len[None, :, None] * sphi + a_wid[None, :, None] * cphi)
            a_vs = a_speed[None] * cos_phi  # speed along the centreline
            # agents whose lanes join a target centreline's lanes merge into the ego's path (they
            # will follow or lead it); the others that move across it at an angle cross it
            ego_lanes = [
                self._sequence(scenario, cache, roads, costs, k, (*roads[k], j))["lanes"]
                for j in targets
            ]
            shares = np.array(
                [[not el.isdisjoint(al) for al in a_lanes] for el in ego_lanes]
            )  # [L, A]
            angled = (cphi < CROSSING_COS) & (
                a_speed[None] > STOPPED_SPEED
            )  # moving at an angle to the path
            crossing = angled & ~shares[:, :, None]
            # agents in the ego's lane (or one leading into it) now: their following is their business
            ego_index = tuple(scenario.ego.lane_index)
            in_ego_lane = np.array(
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
            s_reach = v0 * HORIZON_S + 0.5 * A_MAX * HORIZON_S**2 + RELEVANT_AHEAD
            relevant = (np.abs(a_lat) < RELEVANT_LAT) & (a_s > -RELEVANT_BEHIND) & (a_s < s_reach)
            # an agent overlapping the ego now (a crash in progress) cannot be avoided: ignore it
            overlap_now = _boxes_overlap(
                a_s[..., 0],
                a_lat[..., 0] - np.array(d0s)[:, None],
                np.array(e0s)[:, None],
                phi[..., 0],
                ego_len / 2,
                ego_wid / 2,
                a_len[None] / 2,
                a_wid[None] / 2,
            )  # [L, A]
            relevant &= ~overlap_now[:, :, None]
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
        # the ego's lane is blocked: a slow or static object ahead in it within reach
        cur_blocked = False
        yield_s = np.inf  # first station of the ego's lane that a crossing agent will occupy
        # conflict zones: ego-centre stations of each target centreline where the ego would overlap
        # an agent that crosses or merges at an angle, at any time of the horizon (no stopping there)
        zone = np.zeros((n_l, n_k), bool)
        if n_a:
            on_path = (
                angled & relevant & (np.abs(a_lat) < ext_l + ego_wid / 2 + CORRIDOR_MARGIN)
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
        if n_a:
            in_lane0 = relevant[0, :, 0] & (np.abs(a_lat[0, :, 0]) < ext_l[0, :, 0] + ego_wid / 2)
            ahead0 = in_lane0 & (a_s[0, :, 0] > 0) & (a_s[0, :, 0] < v0 * HORIZON_S + 30.0)
            cur_blocked = bool(np.any(ahead0 & (a_speed[:, 0] < BLOCKED_SPEED)))

        # lateral branches: (target lane, blend) -> offset d(s) from the target centreline [B, K]
        branch_lane, branch_d, branch_evasive = [], [], []
        for li, j in enumerate(targets):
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
        branch_lane = np.array(branch_lane)
        branch_d = np.stack(branch_d)  # [B, K]
        branch_dd = _gradient(branch_d, BRANCH_DS)
        n_b = len(branch_lane)

        # 3. proposals: branch x speed fraction, + an emergency stop on the ego's lane branch
        fr = np.array(SPEED_FRACTIONS)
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
        p_lane = branch_lane[p_branch]
        pd = branch_d[p_branch]  # [P, K]
        tgt_route_gain = cur_cost - costs[k][np.array(targets)[p_lane]]  # > 0: toward the route
        v_des_tab = np.minimum(p_frac[:, None] * limits[p_lane], v_allow[p_lane])  # [P, K]
        wall = dead[p_lane] - ego_len / 2  # [P] ego centre station where it hits the dead end
        # the yield stop: before the first crossing conflict, and before the junction node ahead
        # when the conflict lies beyond it (stop where the ego blocks nobody and everybody sees it)
        y_wall = yield_s - ego_len / 2 - YIELD_MARGIN
        if yield_s >= junction:
            y_wall = min(y_wall, junction - ego_len / 2 - JUNCTION_MARGIN)
        wall = np.where(p_yield, np.minimum(wall, y_wall), wall)
        row_k = rows * n_k  # row offsets into the flattened [P, K] tables
        if n_a:
            P_s = a_s[p_lane]  # [P, A, T]
            P_lat = a_lat[p_lane]
            P_vs = a_vs[p_lane]
            P_exts, P_extl = ext_s[p_lane], ext_l[p_lane]
            P_rel, P_cross = relevant[p_lane], crossing[p_lane]
            # corridor half width; -1 where irrelevant, so the test fails
            P_half = np.where(P_rel, P_extl + ego_wid / 2 + CORRIDOR_MARGIN, -1.0)
            # ... and only agents the ego still overlaps laterally when it reaches their station
            d_there = pd.take(kr[p_lane] + row_k[:, None, None])
            P_half = np.where(np.abs(P_lat - d_there) < P_half, P_half, -1.0)
        a_hi = np.where(p_emerg, -B_EMERGENCY, A_MAX)  # the emergency stop brakes at B_EMERGENCY
        agents = (P_s, P_s - P_exts - ego_len / 2, P_lat, P_half, P_vs) if n_a else None
        s_e, v_e, a_e, gap_t, dv_t = _idm_rollout(
            v0, wall, a_hi, pd, 1.0 / np.maximum(v_des_tab, 0.1), agents
        )

        # 4. scoring
        ke = np.minimum(np.rint(s_e / BRANCH_DS).astype(np.intp), n_k - 1)  # [P, T]
        d_e = pd.take(ke + row_k[:, None])
        psi = np.arctan(branch_dd.take(ke + (p_branch * n_k)[:, None]))
        cos_psi, sin_psi = np.abs(np.cos(psi)), np.abs(np.sin(psi))
        e_ext_s = 0.5 * (ego_len * cos_psi + ego_wid * sin_psi)
        e_ext_l = 0.5 * (ego_len * sin_psi + ego_wid * cos_psi)
        collide_t = np.full(n_p, np.inf)
        if n_a:
            ds_ = P_s - s_e[:, None, :]
            dl_ = P_lat - d_e[:, None, :]
            abs_dl = np.abs(dl_)
            reach_l = P_extl + e_ext_l[:, None, :]  # lateral distance of the footprints touching
            # footprints overlap: bounding boxes in the Frenet frame, then exact oriented boxes
            cand = (np.abs(ds_) < P_exts + e_ext_s[:, None, :] + MARGIN_LON) & (
                abs_dl < reach_l + MARGIN_LAT
            )
            cand &= P_rel
            fault = np.zeros_like(cand)  # [P, A, T]
            ip, ia, it = np.nonzero(cand)
            if ip.size:
                hit = np.zeros_like(cand)
                hit[ip, ia, it] = _boxes_overlap(
                    ds_[ip, ia, it],
                    dl_[ip, ia, it],
                    psi[ip, it],
                    phi[p_lane[ip], ia, it],
                    ego_len / 2 + MARGIN_LON,
                    ego_wid / 2 + MARGIN_LAT,
                    a_len[ia] / 2,
                    a_wid[ia] / 2,
                )
                # at fault unless hit from behind by an agent moving along the ego's path (crossing
                # traffic always counts; cutting in front of traffic is judged below), judged at
                # first contact (a forecast agent drives on through the ego afterwards)
                first_hit = np.argmax(hit, axis=2).ravel() + (N_SIM + 1) * np.arange(
                    n_p * n_a
                )  # flat
                rear_first = (ds_.take(first_hit) < -0.5 * ego_len) & ~P_cross.take(first_hit)
                fault = hit & ~rear_first.reshape(n_p, n_a, 1)
            any_t = fault.any(axis=1)  # [P, T]
            # crossing traffic also needs a time gap: the ego's footprint at t must be clear of
            # where a crossing agent is CROSS_AFTER_STEPS later and CROSS_BEFORE_STEPS earlier
            cross = P_cross & P_rel
            if cross.any():
                t_idx = np.arange(N_SIM + 1)
                moving = (v_e > STOPPED_SPEED)[:, None, :]
                for shift in (CROSS_AFTER_STEPS, -CROSS_BEFORE_STEPS):
                    ts = np.clip(t_idx + shift, 0, N_SIM)
                    near = (
                        np.abs(P_s[:, :, ts] - s_e[:, None, :])
                        < P_exts[:, :, ts] + e_ext_s[:, None, :]
                    ) & (
                        np.abs(P_lat[:, :, ts] - d_e[:, None, :])
                        < P_extl[:, :, ts] + e_ext_l[:, None, :]
                    )
                    buffered = near & cross[:, :, ts] & moving
                    any_t |= buffered.any(axis=1)
                    if self.keep_debug:
                        fault = fault | buffered
            # a new follower (an agent not in the ego's lane now that the ego moves in front of:
            # lane change, merge) must not need to brake harder than B_FOLLOWER to stay behind
            beside = abs_dl < reach_l
            behind = beside & (ds_ < 0) & P_rel & ~P_cross & ~in_ego_lane[None, :, None]
            if behind.any():
                gap_f = np.maximum(-ds_ - P_exts - e_ext_s[:, None, :], 0.1)
                closing = np.maximum(P_vs - v_e[:, None, :], 0.0)
                # a mandatory lane change toward the route before the ego's lane ends may ask more
                urgent = np.isfinite(dead[0]) and dead[0] < max(
                    URGENT_DEAD_END_M, URGENT_DEAD_END_S * v0
                )
                b_follow = np.where(urgent & (tgt_route_gain > 0), B_FOLLOWER_URGENT, B_FOLLOWER)[
                    :, None, None
                ]
                cut = behind & ((closing**2 > 2.0 * b_follow * gap_f) | (gap_f < FOLLOWER_GAP))
                any_t |= cut.any(axis=1)
                if self.keep_debug:
                    fault = fault | cut
            if self.keep_debug:
                self._fault_agents = [
                    sorted(
                        {
                            scenario.agent_id(objs[keep[a]])
                            for a in np.flatnonzero(fault[p].any(axis=1))
                        }
                    )
                    for p in range(n_p)
                ]
            first = np.argmax(any_t, axis=1)
            collide_t = np.where(any_t.any(axis=1), first * SIM_DT, np.inf)
        wall_hit = s_e[:, -1] > wall
        collide_t = np.where(wall_hit & ~np.isfinite(collide_t), HORIZON_S, collide_t)
        # standing (or ending the horizon slow) inside a conflict zone blocks crossing traffic
        in_zone = zone[p_lane[:, None], ke]  # [P, T]
        slow = v_e < ZONE_MIN_SPEED
        stuck = in_zone & slow
        stuck[:, 0] = False  # where it is now is not a choice any more
        stuck_t = np.where(stuck.any(axis=1), np.argmax(stuck, axis=1) * SIM_DT, np.inf)
        collide_t = np.where(
            ~np.isfinite(collide_t), np.where(np.isfinite(stuck_t), HORIZON_S, np.inf), collide_t
        )
        ok = ~np.isfinite(collide_t)  # multiplicative: no at-fault collision, stays drivable

        progress = s_e[:, -1]
        best_prog = progress[ok].max() if ok.any() else progress.max()
        prog_score = progress / best_prog if best_prog > 5.0 else np.ones(n_p)
        n_ttc = int(round(TTC_HORIZON_S / SIM_DT))
        dv_w = dv_t[:, :n_ttc]
        ttc = np.where(
            dv_w > 0.1, np.maximum(gap_t[:, :n_ttc], 0.0) / np.maximum(dv_w, 0.1), np.inf
        )
        ttc_score = np.clip(ttc.min(axis=1) / TTC_GOOD, 0.0, 1.0)
        n_plan = PLAN_STEPS * PLAN_STRIDE
        comfort = (np.abs(a_e[:, :n_plan]).max(axis=1) <= COMFORT_ACCEL).astype(float)
        target_ids = np.array(targets)[p_lane]
        tgt_cost = costs[k][target_ids]
        cc = cur_cost if np.isfinite(cur_cost) else tgt_cost.max()
        route_score = np.clip(0.5 - 0.5 * (tgt_cost - cc), 0.0, 1.0)  # 1 toward, .5 same, 0 away
        lane_change = np.abs(target_ids - cur_id)
        # the route lane matters more the closer the ego's lane ends (a mandatory lane change)
        w_route = W_ROUTE
        if cur_cost > 0 and np.isfinite(dead[0]):
            d_urgent = max(ROUTE_URGENT_M, ROUTE_URGENT_S * v0)
            w_route = W_ROUTE * (
                1.0 + ROUTE_URGENCY_GAIN * float(np.clip(1.0 - dead[0] / d_urgent, 0.0, 1.0))
            )
        bonus = np.zeros(n_p)
        if self._prev_target is not None and self._prev_target[:2] == roads[k]:
            bonus = np.where(target_ids == self._prev_target[2], HYSTERESIS_BONUS, 0.0)
        if self._prev_frac is not None:  # keep the speed class too (no go / stop dithering)
            same = np.abs(p_frac - self._prev_frac) <= 1e-8 + 1e-5 * abs(
                self._prev_frac
            )  # = np.isclose
            bonus = bonus + np.where(same & ~p_emerg, SPEED_HYSTERESIS_BONUS, 0.0)
        score = (
            W_PROGRESS * prog_score
            + W_TTC * ttc_score
            + W_COMFORT * comfort
            + w_route * route_score
            - LANE_CHANGE_COST * lane_change
            - EVASIVE_COST * np.array(branch_evasive)[p_branch]
            + bonus
        ) / W_TOTAL
        # committed: going through a conflict zone now (it starts within reach of the ego's nose);
        # stopping there would block the crossing traffic, so going on is the only way out
        reach = int(min(n_k - 1, (ego_len + v0 * COMMIT_S) / BRANCH_DS))
        committed = (
            self._prev_frac is not None and v0 > COMMIT_SPEED and bool(zone[0, : reach + 1].any())
        )
        if ok.any():
            best = int(np.argmax(np.where(ok, score, -np.inf)))
        elif committed:  # every proposal collides: the fastest way through
            best = int(np.argmax(np.where(p_emerg | p_yield, -np.inf, progress)))
        else:  # every proposal collides: postpone the collision as long as possible, then slow down
            best = int(np.lexsort((-progress, -collide_t))[0])

        # 5. the best proposal's first 3 s at 0.2 s, in the ego frame
        idx = np.arange(PLAN_STRIDE, n_plan + 1, PLAN_STRIDE)
        b, li = p_branch[best], branch_lane[p_branch[best]]
        kf_plan = s_e[best, idx] / BRANCH_DS
        k0 = np.minimum(np.maximum(np.floor(kf_plan).astype(np.intp), 0), n_k - 2)
        w = np.clip(kf_plan - k0, 0.0, 1.0)
        c_xy = cent[li, k0] * (1 - w)[:, None] + cent[li, k0 + 1] * w[:, None]
        ch = c_head[li, k0] * (1 - w) + c_head[li, k0 + 1] * w
        dl = branch_d[b, k0] * (1 - w) + branch_d[b, k0 + 1] * w
        ddl = branch_dd[b, k0] * (1 - w) + branch_dd[b, k0 + 1] * w
        plan_world = np.stack(
            [
                c_xy[:, 0] - np.sin(ch) * dl,
                c_xy[:, 1] + np.cos(ch) * dl,
                ch + np.arctan(ddl),
                v_e[best, idx],
            ],
            -1,
        )
        plan = world_to_ego(plan_world, x0, y0, h0)

        target_id = targets[li]
        keep_ok = ok[(p_lane == 0) & ~p_emerg]
        avoid = target_id != cur_id and (cur_blocked or not keep_ok.any())
        self.last_decision = ExpertDecision(
            lane_offset=int(np.sign(target_id - cur_id)),
            target_speed=float(p_frac[best] * limits[li, 0]),
            emergency=bool(p_emerg[best]),
            critical=bool(a_e[best, :n_plan].min() < -CRITICAL_DECEL or avoid),
        )
        self._prev_target = (*roads[k], target_id)
        self._prev_frac = None if p_emerg[best] or p_yield[best] else float(p_frac[best])
        self.debug = dict(
            targets=targets,
            p_branch=p_branch,
            p_frac=p_frac,
            p_lane=p_lane,
            score=score,
            collide_t=collide_t,
            prog=prog_score,
            ttc=ttc_score,
            comfort=comfort,
            route=route_score,
            best=best,
            a_min=a_e[:, :n_plan].min(axis=1),
            s_end=s_e[:, -1],
            v_end=v_e[:, -1],
            blocked=cur_blocked,
            yield_s=yield_s,
        )
        return plan
