"""Lane geometry of a highway-env RoadNetwork for the expert, cached per network.

Sampled lane centrelines, lane connectivity (from geometry: highway-env joins some lanes loosely),
the lane changes a route still needs, polylines along lane sequences, and the route's lane
sequence ahead of the ego (``route_position``, ``route_sequence``). All of it depends on the
network and the route only, so one cache serves every replan on it.
"""

from __future__ import annotations

import weakref

import numpy as np

BRANCH_DS = 1.0  # [m] sampling of branch centrelines (and of curved lanes)
BRANCH_LENGTH = 200.0  # [m] centreline length ahead of the ego
SEQ_BACK = 60.0  # [m] cached lane sequences start this far before their first lane (straight)
DEFAULT_LIMIT = 20.0  # [m/s] speed limit of a lane without one


def lane_s_samples(lane, n: int) -> np.ndarray:
    """Stations of a lane's ``n`` centreline samples (``NetworkCache.lane_points``)."""
    return np.array([0.0, lane.length]) if n == 2 else np.linspace(0.0, lane.length, n)


class NetworkCache:
    """Sampled lane centrelines and lane connectivity of one highway-env RoadNetwork."""

    def __init__(self, network) -> None:
        self.network = network
        self.points: dict = {}  # lane_index -> [n, 2] samples along the centreline
        self.successors: dict = {}  # (lane_index, next_road) -> [lane ids]
        self.costs: dict = {}  # route roads -> per-road arrays of lane changes still needed
        self.paths: dict = {}  # lane sequence -> its polyline from the first lane's start (lane_path)

    def lane_points(self, index) -> np.ndarray:
        """A lane's centreline samples: its two ends if straight, else every BRANCH_DS (cached)."""
        pts = self.points.get(index)
        if pts is None:
            lane = self.network.get_lane(index)
            if type(lane).__name__ == "StraightLane":
                n = 2
            else:
                n = max(2, int(np.ceil(lane.length / BRANCH_DS)) + 1)
            pts = np.array([lane.position(si, 0.0) for si in lane_s_samples(lane, n)])
            self.points[index] = pts
        return pts

    def lane_path(self, lanes: tuple) -> dict:
        """A lane sequence's polyline from its first lane's start, for ``agent_path`` (cached).

        The raw points (the first lane's samples at ``stations``, then ``_sequence_tail``), the
        deduplicated polyline (x, y) with per-segment lengths and headings, and each raw point's
        index in it (``index``, -1 where dropped as a near-duplicate, as ``sequence_points`` does).
        """
        path = self.paths.get(lanes)
        if path is None:
            first = self.network.get_lane(lanes[0])
            pts0 = self.lane_points(lanes[0])
            raw = np.vstack([pts0, *_sequence_tail(self, lanes, pts0[-1])])
            keep = np.concatenate([[True], np.linalg.norm(np.diff(raw, axis=0), axis=1) > 1e-6])
            pts = raw[keep]
            path = dict(
                stations=lane_s_samples(first, len(pts0)),
                index=np.where(keep, np.cumsum(keep) - 1, -1),
                x=pts[:, 0].copy(),
                y=pts[:, 1].copy(),
                seg=np.linalg.norm(np.diff(pts, axis=0), axis=1),
                seg_h=segment_headings(pts),
                end_dir=end_direction(pts[-1], pts[-2]) if len(pts) >= 2 else None,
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


def cache_for(network) -> NetworkCache:
    """The network's cache (one per RoadNetwork, dropped with it)."""
    cache = _CACHES.get(network)
    if cache is None:
        cache = NetworkCache(network)
        _CACHES[network] = cache
    return cache


def _sequence_start(lane, s0: float) -> np.ndarray:
    """World point at station ``s0`` of a sequence's first lane (on its backward extension if < 0)."""
    if s0 < 0:
        h = lane.heading_at(0.0)
        return lane.position(0.0, 0.0) + s0 * np.array([np.cos(h), np.sin(h)])
    return lane.position(min(s0, lane.length), 0.0)


def _sequence_tail(cache: NetworkCache, lanes, prev_end: np.ndarray) -> list[np.ndarray]:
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
                [lane.position(s_start, 0.0)[None], pts[lane_s_samples(lane, len(pts)) > s_start]]
            )
        chunks.append(pts)
        prev_end = pts[-1]
    return chunks


def sequence_points(cache: NetworkCache, lanes: list, s0: float) -> np.ndarray:
    """World points along a lane sequence from station ``s0`` on the first lane (chords over gaps)."""
    first = cache.network.get_lane(lanes[0])
    pts0 = cache.lane_points(lanes[0])
    start = _sequence_start(first, s0)
    head = pts0[lane_s_samples(first, len(pts0)) > s0]
    tail = _sequence_tail(cache, lanes, head[-1] if len(head) else start)
    pts = np.vstack([start[None], head, *tail])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    return pts[np.concatenate([[True], seg > 1e-6])]


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length [N] of a polyline's points, 0 at the first."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def end_direction(last: np.ndarray, before: np.ndarray) -> np.ndarray:
    """Unit direction of a polyline's last segment (its straight extension)."""
    d = last - before
    return d / max(float(np.hypot(*d)), 1e-9)


def segment_headings(points: np.ndarray) -> np.ndarray:
    """Heading [N-1] of each segment of a polyline."""
    seg = np.diff(points, axis=0)
    return np.arctan2(seg[:, 1], seg[:, 0])


def along_xy(x: np.ndarray, y: np.ndarray, arc: np.ndarray, end_dir: np.ndarray, s) -> np.ndarray:
    """xy [N,2] at arc lengths ``s`` on the polyline (x, y), extended straight along ``end_dir``."""
    xy = np.empty((len(s), 2))
    xy[:, 0] = np.interp(s, arc, x)
    xy[:, 1] = np.interp(s, arc, y)
    xy += np.maximum(s - arc[-1], 0.0)[:, None] * end_dir
    return xy


def segment_value(values: np.ndarray, arc: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Per-segment ``values`` of the segments holding arc lengths ``s`` (the first one before the
    start, the last one past the end): ``values[clip(searchsorted(arc, s, "right") - 1, 0, n - 1)]``."""
    return values[np.searchsorted(arc[1:-1], s, side="right")]


def along(points: np.ndarray, arc: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """xy [N,2] and heading [N] at arc lengths ``s`` on a polyline, extended straight past its end."""
    xy = along_xy(points[:, 0], points[:, 1], arc, end_direction(points[-1], points[-2]), s)
    return xy, segment_value(segment_headings(points), arc, s)


def agent_path(cache: NetworkCache, lanes: tuple, s0: float, s: np.ndarray):
    """``along(pts, arc_length(pts), s)`` for ``pts = sequence_points(cache, lanes, s0)``, or None when
    ``pts`` has fewer than 2 points.

    Slices the lane sequence's cached polyline (``NetworkCache.lane_path``) at ``s0`` instead of
    rebuilding it: the same points, segment lengths and headings, so the same result bit for bit.
    Rebuilds where the slice's first point is one ``sequence_points`` would drop.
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
                path["end_dir"] if len(x) - m >= 2 else end_direction(np.array([x[m], y[m]]), start)
            )
            x, y = np.concatenate(([start[0]], x[m:])), np.concatenate(([start[1]], y[m:]))
            seg_h = np.concatenate(([np.arctan2(dy, dx)], path["seg_h"][m:]))
            return along_xy(x, y, arc, end_dir, s), segment_value(seg_h, arc, s)
    pts = sequence_points(cache, lanes, s0)
    if len(pts) < 2:
        return None
    return along(pts, arc_length(pts), s)


# -- the route's lane sequence ----------------------------------------------------------------
def route_position(scenario, cache):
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


def route_sequence(scenario, cache, roads, costs, k, index) -> dict:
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
    pts = np.vstack([back[None], sequence_points(cache, lanes, 0.0)])
    if len(pts) < 3:
        pts = np.vstack([pts[:2], pts[1:2] + np.array([np.cos(h0), np.sin(h0)])])
    arc = arc_length(pts)
    # lane-0 stations of its samples (SineLane stations are not arc lengths)
    n0 = len(cache.lane_points(index))
    s_first = lane_s_samples(first, n0)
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
        end_dir=end_direction(pts[-1], pts[-2]),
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
