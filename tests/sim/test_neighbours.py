"""The frozen neighbour search answers as highway-env's own, bit for bit, in every family."""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.road import Road

from caps_rl.sim import neighbours
from caps_rl.sim.scenarios import FAMILIES, Scenario, ScenarioSpec

STEPS = 60  # [steps] 6 s: lane changes, merges and junction traffic have happened by then


def _state(s: Scenario) -> list[tuple]:
    return [
        (s.agent_id(o), *map(float, o.position), float(o.heading), float(o.speed), o.lane_index)
        for o in s.road.vehicles + s.road.objects
    ]


def _rollout(spec: ScenarioSpec) -> tuple[list[list[tuple]], list[tuple]]:
    s = Scenario(spec)
    states = [_state(s)]
    for i in range(STEPS):
        s.step(1.5 * np.sin(i / 5.0), 0.02 * np.sin(i / 7.0))
        states.append(_state(s))
    return states, s.collisions


@pytest.mark.parametrize("family", FAMILIES)
def test_trajectories_equal_with_and_without_the_frozen_search(family, monkeypatch):
    spec = ScenarioSpec(family, 1_234_567)
    plain_calls = []
    highway_env_search = Road.neighbour_vehicles

    def counted(road, vehicle, lane_index=None):
        plain_calls.append(1)
        return highway_env_search(road, vehicle, lane_index)

    monkeypatch.setattr(Road, "neighbour_vehicles", counted)
    fast = _rollout(spec)
    assert not plain_calls  # every query of a step was answered from the frozen projections

    with neighbours.highway_env_search():
        plain = _rollout(spec)
    assert len(plain_calls) > STEPS  # every query took highway-env's path
    assert fast == plain


def test_a_changed_road_falls_back_to_highway_env(monkeypatch):
    s = Scenario(ScenarioSpec("dense", 7))
    search = s.road.neighbour_vehicles
    assert isinstance(search, neighbours.NeighbourSearch)
    ego = s.ego
    with search.frozen():
        gone = s.road.vehicles.pop()
        calls = []
        monkeypatch.setattr(Road, "neighbour_vehicles", lambda *a: calls.append(a) or (None, None))
        assert search(ego) == (None, None) and len(calls) == 1  # a car left: highway-env's answer
        s.road.vehicles.append(gone)


def _all_answers(s: Scenario, search) -> list[tuple]:
    """Front and rear of every road vehicle on every lane of the network (connected lanes and
    lanes the vehicle is far from included), as the ids of what was found."""
    ids = []
    for lane_index in s.road.network.lanes_dict():
        for v in s.road.vehicles:
            found = search(v, lane_index)
            ids.append(tuple(None if o is None else id(o) for o in found))
    return ids


@pytest.mark.parametrize("family", FAMILIES)
def test_every_query_answers_as_highway_env(family):
    """Query by query on real states: the frozen search and highway-env's agree on every lane."""
    s = Scenario(ScenarioSpec(family, 424_242))
    search = s.road.neighbour_vehicles
    for i in range(30):
        if i % 10 == 0:
            with search.frozen():
                fast = _all_answers(s, search)
            plain = _all_answers(s, lambda v, ln: Road.neighbour_vehicles(s.road, v, ln))
            assert fast == plain
        s.step(1.0, 0.01 * np.sin(i / 5.0))


def test_ties_break_as_in_highway_env():
    """Two cars at exactly the same longitudinal position, and one level with the asking car: the
    front is the later of equals, a car level with the asker is in front, the rear the earlier."""
    s = Scenario(ScenarioSpec("cruise", 11))
    road, ego = s.road, s.ego
    lane_index = ego.lane_index
    others = [v for v in road.vehicles if v is not ego][:4]
    x, y = float(ego.position[0]), float(ego.position[1])
    for v, (dx, dy) in zip(
        others, [(12.0, 0.0), (12.0, 0.4), (-9.0, 0.0), (-9.0, -0.4)], strict=True
    ):
        v.position = np.array([x + dx, y + dy])
    search = road.neighbour_vehicles
    for probe in (ego, others[0], others[2]):
        with search.frozen():
            fast = search(probe, lane_index)
        assert fast == Road.neighbour_vehicles(road, probe, lane_index)
    level = others[3]
    level.position = np.array([x, y + 0.4])
    with search.frozen():
        assert search(ego, lane_index) == Road.neighbour_vehicles(road, ego, lane_index)
        assert search(ego, lane_index)[0] is level
