"""caps-bench scenarios: specs, suites, determinism, routes (short rollouts, highway-env style)."""

from __future__ import annotations

import collections

import numpy as np
import pytest
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.vehicle.behavior import IDMVehicle

from caps_rl.sim import scenarios as sc
from caps_rl.sim.scenarios import (
    BENCH_SEED0,
    FAMILIES,
    RARE_FAMILIES,
    Scenario,
    ScenarioSpec,
    suite,
)

SEED = BENCH_SEED0 + 3


def _snapshot(s: Scenario) -> np.ndarray:
    rows = [
        (s.agent_id(o), *o.position, o.heading, o.speed) for o in s.road.vehicles + s.road.objects
    ]
    return np.array(sorted(rows))


def _rollout(spec: ScenarioSpec, steps: int = 20) -> list[np.ndarray]:
    s = Scenario(spec)
    out = [_snapshot(s)]
    for i in range(steps):
        s.step(1.0 * np.sin(i / 4.0), 0.01 * np.sin(i / 6.0))
        out.append(_snapshot(s))
    return out


def _same(a: list[np.ndarray], b: list[np.ndarray]) -> bool:
    return len(a) == len(b) and all(
        x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a, b, strict=True)
    )


# ----------------------------------------------------------------------------- validation
@pytest.mark.parametrize(
    "family, seed, match",
    [
        ("highway", 0, "unknown scenario family 'highway'.*cruise"),
        ("cruise", -1, "seed must be >= 0, got -1"),
        ("cruise", 1.5, "seed must be an int"),
        ("cruise", True, "seed must be an int"),
    ],
)
def test_spec_rejects_bad_values(family, seed, match):
    with pytest.raises(ValueError, match=match):
        ScenarioSpec(family, seed)


def test_spec_family_id_and_rarity():
    spec = ScenarioSpec("cut_in", np.int64(5))
    assert spec.family_id == FAMILIES.index("cut_in") and spec.rare and isinstance(spec.seed, int)
    assert not ScenarioSpec("cruise", 0).rare


def test_suite_rejects_bad_arguments():
    with pytest.raises(ValueError, match="unknown suite 'bench'.*bench220"):
        suite("bench")
    with pytest.raises(ValueError, match="needs n_episodes"):
        suite("train_mix")
    with pytest.raises(ValueError, match="only applies to 'train_mix'"):
        suite("bench220", n_episodes=10)
    with pytest.raises(ValueError, match="n_episodes must be > 0"):
        suite("train_mix", n_episodes=0)
    with pytest.raises(ValueError, match="seed must be an int >= 0"):
        suite("train_mix", n_episodes=5, seed=-2)
    with pytest.raises(ValueError, match="needs a ScenarioSpec"):
        Scenario(("cruise", 0))


# ----------------------------------------------------------------------------- suites
def test_bench220_is_balanced_and_disjoint_from_training():
    specs = suite("bench220")
    assert len(specs) == 220 and len(set(specs)) == 220
    counts = collections.Counter(s.family for s in specs)
    assert set(counts) == set(FAMILIES) and set(counts.values()) == {20}
    assert min(s.seed for s in specs) >= BENCH_SEED0
    train = suite("train_mix", n_episodes=500, seed=1)
    assert max(s.seed for s in train) < BENCH_SEED0


def test_val_is_balanced_and_disjoint_from_bench220_quick_and_training():
    v = suite("val")
    assert len(v) == 110 and len(set(v)) == 110 and v == suite("val")
    assert set(collections.Counter(s.family for s in v).values()) == {10}
    seeds = {s.seed for s in v}
    assert not seeds & {s.seed for s in suite("bench220")}
    assert not seeds & {s.seed for s in suite("quick")}
    for mix_seed in range(3):
        assert not seeds & {s.seed for s in suite("train_mix", n_episodes=2000, seed=mix_seed)}


def test_quick_is_a_fixed_44_subset_of_bench220():
    q = suite("quick")
    assert len(q) == 44 and q == suite("quick")
    assert set(q) <= set(suite("bench220"))
    assert set(collections.Counter(s.family for s in q).values()) == {4}


def test_train_mix_is_imbalanced_about_8_percent_rare():
    specs = suite("train_mix", n_episodes=200, seed=0)
    assert len(specs) == 200 and len({(s.family, s.seed) for s in specs}) == 200
    rare = sum(s.family in RARE_FAMILIES for s in specs)
    assert rare == 16  # 8 % of 200
    counts = collections.Counter(s.family for s in specs)
    assert counts["cruise"] > counts["intersection"] > counts["cut_in"] > 0
    assert specs == sc.train_mix(200, 0) and specs != sc.train_mix(200, 1)
    assert [s.family for s in specs[:20]] != sorted(s.family for s in specs[:20])  # shuffled


# ----------------------------------------------------------------------------- determinism
@pytest.mark.parametrize("family", FAMILIES)
def test_same_spec_replays_bit_for_bit(family):
    spec = ScenarioSpec(family, SEED)
    assert _same(_rollout(spec), _rollout(spec))


def test_reset_replays_the_episode():
    s = Scenario(ScenarioSpec("merge", SEED))
    first = _snapshot(s)
    for _ in range(15):
        s.step(2.0, 0.0)
    s.reset()
    assert s.time_s == 0.0 and np.array_equal(_snapshot(s), first)


def test_intersection_does_not_leak_into_other_families():
    specs = [ScenarioSpec("cruise", SEED), ScenarioSpec("roundabout", SEED)]
    ref = [_rollout(spec, 15) for spec in specs]
    before = {k: v for k, v in vars(IDMVehicle).items() if k.isupper()}  # its constants
    _rollout(ScenarioSpec("intersection", SEED), 15)
    assert {k: v for k, v in vars(IDMVehicle).items() if k.isupper()} == before
    IntersectionEnv()  # a raw highway-env intersection overwrites IDMVehicle class attributes
    try:
        assert IDMVehicle.DISTANCE_WANTED == 7
        again = [_rollout(spec, 15) for spec in specs]
    finally:
        for k, v in before.items():  # all of them: COMFORT_ACC_MIN leaked into later tests
            setattr(IDMVehicle, k, v)
    assert all(_same(a, b) for a, b in zip(ref, again, strict=True))


def test_different_seeds_give_different_episodes():
    a = Scenario(ScenarioSpec("cruise", 1))
    b = Scenario(ScenarioSpec("cruise", 2))
    assert not np.array_equal(_snapshot(a), _snapshot(b))


# ----------------------------------------------------------------------------- routes
@pytest.mark.parametrize("family", FAMILIES)
def test_route_polyline_is_connected_from_ego_to_goal(family):
    for seed in (BENCH_SEED0, BENCH_SEED0 + 1):
        s = Scenario(ScenarioSpec(family, seed))
        net = s.road.network
        # lanes are consecutive in the road graph
        for a, b in zip(s.route[:-1], s.route[1:], strict=True):
            assert a[1] == b[0], (a, b)
            net.get_lane(b)
        assert s.route[0] == s.ego_lane and s.ego.lane_index == s.route[0]
        pts = s.route_polyline
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        assert pts.shape[1] == 2 and len(pts) > 10
        assert seg.max() <= 2.0 and seg.min() > 0.0
        assert np.linalg.norm(pts[0] - s.ego.position) < 0.5
        assert np.isclose(s.route_length_m, seg.sum())
        # plausible: a careful driver makes it at a fraction of the limits, but not parked
        top = max(s.speed_limit_mps(li) for li in s.route)
        assert 15.0 <= s.time_limit_s <= 20.0
        assert 60.0 <= s.route_length_m <= 0.8 * top * s.time_limit_s
        # the goal lies on the last route lane
        last = net.get_lane(s.route[-1])
        _, lat = last.local_coordinates(s.goal)
        assert abs(lat) < 0.5 and last.on_lane(s.goal)
        assert s.progress_m() == pytest.approx(0.0, abs=0.5)


def test_routes_take_the_exit_turns_and_roundabout_exits():
    ex = Scenario(ScenarioSpec("exit", SEED))
    assert ex.route[-1] == ("2", "exit", 0) and ex.route[1] == ("1", "2", 4)
    turns = set()
    for seed in range(BENCH_SEED0, BENCH_SEED0 + 8):
        r = Scenario(ScenarioSpec("roundabout", seed))
        node = {"right": "ex", "straight": "nx", "left": "wx"}[r.layout.info["turn"]]
        assert r.route[-2] == (node, node + "s", 0) and r.route[-1][0] == node + "s"
        i = Scenario(ScenarioSpec("intersection", seed))
        k = {"right": 3, "straight": 2, "left": 1}[i.layout.info["turn"]]
        assert i.route[1] == ("ir0", f"il{k}", 0) and i.route[2] == (f"il{k}", f"o{k}", 0)
        turns.add(i.layout.info["turn"])
    assert len(turns) >= 2


def test_progress_advances_along_the_route_and_completes():
    s = Scenario(ScenarioSpec("cruise", SEED))
    last = 0.0
    while not s.status()["done"]:
        s.step(0.0, 0.0)  # straight highway: keep lane and speed
        assert s.progress_m() >= last - 1e-9
        last = s.progress_m()
    st = s.status()
    assert st["completed"] and not st["timeout"] and st["done"]
    assert s.time_s < s.time_limit_s


def test_exit_not_taken_is_not_completed():
    s = Scenario(ScenarioSpec("exit", SEED))
    for _ in range(60):  # 6 s straight ahead: stays on the highway, passes the exit lane
        s.step(0.0, 0.0)
        if s.status()["done"]:
            break
    assert not s.status()["completed"]
    assert s.progress_m() < s.route_length_m - 30.0


def test_timeout_at_the_time_limit():
    s = Scenario(ScenarioSpec("dense", SEED))
    s.step(-8.0, 0.0)
    while s.ego.speed > 0.0:
        s.step(-8.0, 0.0)
    n = 0
    while not s.status()["done"]:
        s.step(0.0, 0.0)
        n += 1
    st = s.status()
    assert st["timeout"] or st["collided_vehicle"]  # standing still: timeout (or rear-ended)
    if st["timeout"]:
        assert s.time_s == pytest.approx(s.time_limit_s)


# ----------------------------------------------------------------------------- stepping, ids
def test_step_units_clipping_and_no_reverse():
    s = Scenario(ScenarioSpec("cruise", SEED))
    v0 = s.ego.speed
    s.step(100.0, 0.0)  # clipped to +4 m/s2
    assert s.ego.speed == pytest.approx(v0 + 4.0 * sc.DT)
    assert s.time_s == pytest.approx(0.1)
    for _ in range(40):
        s.step(-100.0, 0.0)  # clipped to -8 m/s2, and braking never reverses
        assert s.ego.speed >= 0.0
    assert s.ego.speed == 0.0
    assert (
        Scenario.ACCEL_RANGE == (-8.0, 4.0) and Scenario.STEER_RANGE[0] == -Scenario.STEER_RANGE[1]
    )
    with pytest.raises(ValueError, match="finite"):
        s.step(float("nan"), 0.0)
    assert set(s.status()) == {
        "completed",
        "collided_vehicle",
        "collided_static",
        "offroad",
        "timeout",
        "done",
    }


def test_steer_goes_through_continuous_action():
    s = Scenario(ScenarioSpec("cruise", SEED))
    s.step(0.0, 0.1)
    assert s.ego.action["steering"] == pytest.approx(0.1)
    assert s.ego.action["acceleration"] == pytest.approx(0.0)


def test_agent_ids_are_persistent_and_unique():
    s = Scenario(ScenarioSpec("intersection", SEED))
    assert s.agent_id(s.ego) == 0
    ids = {id(o): s.agent_id(o) for o in s.others}
    assert len(set(ids.values())) == len(ids) and 0 not in ids.values()
    seen = dict(ids)
    for _ in range(40):  # intersection traffic keeps spawning
        s.step(0.0, 0.0)
        for o in s.others:
            if id(o) in seen:
                assert s.agent_id(o) == seen[id(o)]
            else:
                assert s.agent_id(o) not in seen.values()
                seen[id(o)] = s.agent_id(o)
    assert len(seen) > len(ids)
    with pytest.raises(KeyError):
        s.agent_id(object())


def test_others_include_static_objects_and_vehicle_counts():
    merge = Scenario(ScenarioSpec("merge", SEED))
    assert any(o in merge.road.objects for o in merge.others)  # the ramp-end obstacle
    assert merge.ego not in merge.others
    for family in FAMILIES:
        s = Scenario(ScenarioSpec(family, SEED))
        near = [o for o in s.others if np.hypot(*(o.position - s.ego.position)) < 300]
        assert 4 <= len(near) <= 25, (family, len(near))


def test_collision_is_recorded_with_the_other_agent():
    s = Scenario(ScenarioSpec("stalled_vehicle", SEED))
    stalled = s.events[0].vehicle
    while not s.status()["done"]:
        s.step(0.0, 0.0)
    st = s.status()
    assert st["collided_vehicle"] and not st["collided_static"] and not st["completed"]
    assert s.collisions[0][1] == s.agent_id(stalled) and s.collisions[0][2] == "vehicle"


def test_speed_limits_and_render_off():
    s = Scenario(ScenarioSpec("intersection", SEED))
    assert s.speed_limit_mps(s.route[0]) == pytest.approx(10.0)
    assert s.env.render_mode is None and s.env.viewer is None
    h = Scenario(ScenarioSpec("cruise", SEED))
    assert h.speed_limit_mps(h.route[0]) == pytest.approx(30.0)
