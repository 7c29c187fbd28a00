"""highway-env's `Road.neighbour_vehicles`, the same answer at a fraction of the cost inside a step.

Every IDM car asks for its front and rear neighbours on its lane (and MOBIL on the lanes beside
it) once or more per step; highway-env answers each query by projecting every road object on the
lane (`lane.local_coordinates` + `lane.on_lane`): ~40 % of a simulation step here (cProfile of
`Scenario.step` over one scenario of each family, bench_eval's split). Between the start and the
end of `Road.act` no object moves (act only chooses actions), so each lane's projections are the
same for every query of that act: `NeighbourSearch.frozen()` computes them once per lane, on first
use, with the very calls highway-env makes, and answers every query from them with highway-env's
own rules (the connected-lane search, its order of lanes, its `<=` / `<` tie-breaks). Outside
`frozen()` a query is highway-env's own. Equal answers are tested (tests/sim/test_neighbours.py):
every vehicle's trajectory, bit for bit, in every family.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager, nullcontext

from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.objects import Landmark

NEIGHBOUR_MARGIN_M = 1.0  # [m] lateral margin of highway-env's on-lane test in this search


class NeighbourSearch:
    """`road.neighbour_vehicles` for one road instance (installed with `install`)."""

    def __init__(self, road: Road) -> None:
        self.road = road
        self._objects: list | None = None  # the road's objects while frozen
        self._size = 0
        self._columns: dict[int, list[float | None]] = {}  # id(lane) -> s of each object, or None

    @contextmanager
    def frozen(self) -> Iterator[None]:
        """Within the block no road object moves, joins or leaves (a `Road.act`)."""
        road = self.road
        self._objects = [v for v in road.vehicles + road.objects if not isinstance(v, Landmark)]
        self._size = len(road.vehicles) + len(road.objects)
        self._columns = {}
        try:
            yield
        finally:
            self._objects, self._columns = None, {}

    def _column(self, lane) -> list[float | None]:
        """Each object's longitudinal coordinate on `lane`, None where it is not on the lane."""
        column = self._columns.get(id(lane))
        if column is None:
            column = []
            for v in self._objects:
                s_v, lat_v = lane.local_coordinates(v.position)
                on = lane.on_lane(v.position, s_v, lat_v, margin=NEIGHBOUR_MARGIN_M)
                column.append(s_v if on else None)
            self._columns[id(lane)] = column
        return column

    def _search_lanes(self, lane, lane_index: LaneIndex) -> list[tuple[object, float]]:
        """(lane, offset into the query lane's frame): the lane itself, then, when the road
        searches connected lanes, the lanes that continue it and those that lead into it."""
        found = [(lane, 0.0)]
        if not self.road.neighbour_vehicles_connected_lanes:
            return found
        graph = self.road.network.graph
        start, end, k = lane_index
        for lanes in graph.get(end, {}).values():
            if lanes:
                found.append((lanes[k] if k < len(lanes) else lanes[0], lane.length))
        for ends in graph.values():
            lanes = ends.get(start)
            if lanes is None or not lanes:
                continue
            before = lanes[k] if k < len(lanes) else lanes[0]
            found.append((before, -before.length))
        return found

    def __call__(self, vehicle, lane_index: LaneIndex = None):
        road = self.road
        if self._objects is None or len(road.vehicles) + len(road.objects) != self._size:
            return Road.neighbour_vehicles(road, vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = road.network.get_lane(lane_index)
        s = lane.local_coordinates(vehicle.position)[0]
        searched = [
            (self._column(ln), offset) for ln, offset in self._search_lanes(lane, lane_index)
        ]
        s_front = s_rear = v_front = v_rear = None
        for j, v in enumerate(self._objects):
            if v is vehicle:
                continue
            for column, offset in searched:
                s_v = column[j]
                if s_v is None:
                    continue
                s_v += offset
                if s <= s_v and (s_front is None or s_v <= s_front):
                    s_front, v_front = s_v, v
                if s_v < s and (s_rear is None or s_v > s_rear):
                    s_rear, v_rear = s_v, v
                break  # the first lane it is on decides, as in highway-env
        return v_front, v_rear


def install(road: Road) -> NeighbourSearch:
    """Put a `NeighbourSearch` on this road instance (not the class); returns it."""
    search = NeighbourSearch(road)
    road.neighbour_vehicles = search
    return search


def act(road: Road) -> None:
    """`road.act()` with every neighbour query answered from the frozen projections."""
    with road.neighbour_vehicles.frozen():
        road.act()


@contextmanager
def highway_env_search() -> Iterator[None]:
    """While the block runs, every road's queries take highway-env's own path (the baseline the
    frozen search is compared with: bench_eval's `today`, the bit-equality tests)."""
    frozen = NeighbourSearch.frozen
    NeighbourSearch.frozen = lambda self: nullcontext()
    try:
        yield
    finally:
        NeighbourSearch.frozen = frozen
