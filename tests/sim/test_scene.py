"""Scene tensors: contract shapes, ego frame, masks, map, route and hindsight futures."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
from highway_env.road.lane import CircularLane, PolyLane, SineLane, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle
from hypothesis import given, settings
from hypothesis import strategies as st

from caps_rl.sim import contract, scene
from caps_rl.sim.contract import N_AGENTS, N_POINTS, N_POLYLINES, PAD_ID, SCENE_SHAPES
from caps_rl.sim.control import plan_to_world, world_to_ego
from caps_rl.sim.scenarios import Scenario, ScenarioSpec
from caps_rl.sim.scene import SceneRecorder, build_scene, empty_scene, fill_hindsight, to_ego_frame


def _scenario(family: str = "cruise", seed: int = 0) -> Scenario:
    sc = Scenario(ScenarioSpec(family, seed))
    sc.reset()
    return sc


def _replan(sc: Scenario, accel: float = 0.0, steer: float = 0.0) -> None:
    for _ in range(contract.CONTROL_STEPS_PER_REPLAN):
        sc.step(accel, steer)


def _scene_now(sc: Scenario) -> tuple[SceneRecorder, object]:
    rec = SceneRecorder()
    rec.record(sc)
    return rec, build_scene(rec, sc)


def test_empty_scene_has_every_contract_key_shape_and_dtype():
    td = empty_scene()
    assert td.batch_size == torch.Size([])
    for key, (shape, dtype) in SCENE_SHAPES.items():
        assert td[key].shape == shape, key
        assert td[key].dtype == dtype, key
    assert set(td["meta"].keys()) == {"family", "seed", "episode", "step", "critical"}
    assert td["meta", "critical"].dtype == torch.bool
    assert td["cluster_id"].item() == -1
    assert (td["agents_id"] == PAD_ID).all()
    assert contract.PAST_STEPS == 11 and contract.FUTURE_STEPS == 15 and N_AGENTS == 16
    assert N_POLYLINES == 48 and N_POINTS == 20 and contract.ROUTE_POINTS == 20
    assert (
        contract.EGO_FEATURES,
        contract.AGENT_FEATURES,
        contract.MAP_FEATURES,
        contract.PLAN_FEATURES,
    ) == (
        7,
        9,
        7,
        4,
    )


@settings(max_examples=50, deadline=None)
@given(
    x=st.floats(-500, 500),
    y=st.floats(-500, 500),
    h=st.floats(-math.pi, math.pi),
    px=st.floats(-100, 100),
    py=st.floats(-100, 100),
)
def test_to_ego_frame_matches_the_tracker_transforms(x, y, h, px, py):
    ego = to_ego_frame(np.array([px, py]), np.array([x, y]), h)
    assert np.allclose(ego, world_to_ego(np.array([[px, py]]), x, y, h)[0, :2], atol=1e-9)
    back = plan_to_world(ego[None], x, y, h)[0]
    assert np.allclose(back, [px, py], atol=1e-6)


def test_build_scene_before_record_or_with_a_stale_frame_fails_loudly():
    sc = _scenario()
    with pytest.raises(ValueError, match="record"):
        build_scene(SceneRecorder(), sc)
    rec = SceneRecorder()
    rec.record(sc)
    _replan(sc)
    with pytest.raises(ValueError, match="record"):
        build_scene(rec, sc)


def test_ego_is_at_origin_heading_plus_x_and_history_is_behind():
    sc = _scenario()
    rec = SceneRecorder()
    rec.record(sc)
    for _ in range(12):
        _replan(sc)
        rec.record(sc)
    td = build_scene(rec, sc)
    now = td["ego_past"][-1]
    assert torch.allclose(now[:4], torch.tensor([0.0, 0.0, 1.0, 0.0]), atol=1e-5)
    assert now[4].item() == pytest.approx(sc.ego.speed, abs=1e-4)
    xs = td["ego_past"][:, 0]
    assert (xs[:-1] < xs[1:]).all(), "the past of a forward-driving ego lies behind it, in order"
    assert td["meta", "seed"].item() == 0
    assert td["meta", "family"].item() == 0  # FAMILIES.index("cruise")


def test_ego_past_before_the_episode_start_is_extrapolated_backwards():
    sc = _scenario()
    rec, td = _scene_now(sc)
    ego_past = td["ego_past"].numpy()
    v = sc.ego.speed
    expected_x = -v * contract.REPLAN_DT * np.arange(10, -1, -1)
    assert np.allclose(ego_past[:, 0], expected_x, atol=1e-4)
    assert np.allclose(ego_past[:, 5:], 0.0)


def test_ego_accel_and_yaw_rate_are_finite_differences():
    sc = _scenario()
    rec = SceneRecorder()
    rec.record(sc)
    v0, h0 = sc.ego.speed, sc.ego.heading
    _replan(sc, accel=2.0, steer=0.02)
    rec.record(sc)
    td = build_scene(rec, sc)
    accel, yaw_rate = td["ego_past"][-1, 5].item(), td["ego_past"][-1, 6].item()
    assert accel == pytest.approx((sc.ego.speed - v0) / contract.REPLAN_DT, abs=1e-4)
    assert yaw_rate == pytest.approx((sc.ego.heading - h0) / contract.REPLAN_DT, abs=1e-4)
    assert yaw_rate > 0, "positive steer turns right: positive yaw rate in highway-env's frame"


def _add_after_one_step(sc: Scenario, obj) -> None:
    """Add a road object, then step once so the scenario gives it its persistent id."""
    if isinstance(obj, Vehicle):
        sc.road.vehicles.append(obj)
    else:
        sc.road.objects.append(obj)
    sc.step(0.0, 0.0)


def _left_lane_agent(sc: Scenario, ahead: float) -> Vehicle:
    """A vehicle `ahead` m in front of the ego in the lane to its left, at the ego's speed."""
    _from, _to, lane_id = sc.ego.lane_index
    if lane_id == 0:  # make sure there is a lane on the left: move the ego one lane right
        right = sc.road.network.get_lane((_from, _to, 1))
        s, _ = right.local_coordinates(sc.ego.position)
        sc.ego.position = right.position(s, 0.0)
        sc.ego.heading = right.heading_at(s)
        sc.ego.lane_index, sc.ego.lane, lane_id = (_from, _to, 1), right, 1
    left = sc.road.network.get_lane((_from, _to, lane_id - 1))
    s, _ = left.local_coordinates(sc.ego.position)
    agent = Vehicle(
        sc.road, left.position(s + ahead, 0.0), left.heading_at(s + ahead), sc.ego.speed
    )
    _add_after_one_step(sc, agent)
    return agent


def test_known_agent_20m_ahead_in_the_left_lane_lands_at_20_negative_y():
    sc = _scenario()
    agent = _left_lane_agent(sc, ahead=20.0)
    rec, td = _scene_now(sc)
    ids = td["agents_id"].tolist()
    assert sc.agent_id(agent) in ids
    i = ids.index(sc.agent_id(agent))
    x, y, c, s, v, length, width, is_vehicle, is_static = td["agents_past"][i, -1].tolist()
    lane_width = sc.road.network.get_lane(sc.ego.lane_index).width_at(0.0)
    assert x == pytest.approx(20.0, abs=0.5)
    assert y == pytest.approx(-lane_width, abs=0.5), "+y is to the driver's right: left lane y < 0"
    assert (c, s) == pytest.approx((1.0, 0.0), abs=1e-3)
    assert (v, length, width, is_vehicle, is_static) == pytest.approx(
        (sc.ego.speed, 5.0, 2.0, 1.0, 0.0), abs=1e-4
    )
    assert td["agents_mask"][i] and td["agents_past_mask"][i, -1]
    assert not td["agents_past_mask"][i, :-1].any(), "a fresh recorder has only the current frame"


def test_rotated_ego_frame_puts_points_where_the_rotation_says():
    sc = _scenario()
    agent = _left_lane_agent(sc, ahead=20.0)
    sc.ego.heading += 0.3  # a turned ego: the agent is now ahead-left at a rotated angle
    rec, td = _scene_now(sc)
    i = td["agents_id"].tolist().index(sc.agent_id(agent))
    expected = to_ego_frame(agent.position, sc.ego.position, sc.ego.heading)
    assert np.allclose(td["agents_past"][i, -1, :2].numpy(), expected, atol=1e-4)
    assert expected[1] < -5.0, "turned right by 0.3 rad, the agent is further to the left"
    dh = agent.heading - sc.ego.heading
    assert td["agents_past"][i, -1, 2:4].numpy() == pytest.approx(
        [math.cos(dh), math.sin(dh)], abs=1e-5
    )


def test_static_obstacle_is_typed_static():
    sc = _scenario()
    lane = sc.road.network.get_lane(sc.ego.lane_index)
    s, _ = lane.local_coordinates(sc.ego.position)
    obstacle = Obstacle(sc.road, lane.position(s + 30.0, 0.0), lane.heading_at(s + 30.0))
    _add_after_one_step(sc, obstacle)
    rec, td = _scene_now(sc)
    i = td["agents_id"].tolist().index(sc.agent_id(obstacle))
    feat = td["agents_past"][i, -1]
    expected = to_ego_frame(obstacle.position, sc.ego.position, sc.ego.heading)
    assert np.allclose(feat[:2].numpy(), expected, atol=1e-4)
    assert 25.0 < feat[0].item() < 30.0 and abs(feat[1].item()) < 0.5
    assert feat[4].item() == 0.0 and feat[7].item() == 0.0 and feat[8].item() == 1.0


def test_agents_are_the_nearest_present_ones_and_padding_is_zero_and_masked():
    sc = _scenario("dense", 0)
    rec, td = _scene_now(sc)
    mask = td["agents_mask"]
    n = int(mask.sum())
    assert mask[:n].all() and not mask[n:].any(), "valid agents first, then padding"
    d = td["agents_past"][:n, -1, :2].norm(dim=-1)
    assert (d[:-1] <= d[1:] + 1e-4).all(), "sorted nearest first"
    others = [
        o for o in sc.others if np.linalg.norm(o.position - sc.ego.position) <= scene.AGENT_RANGE_M
    ]
    assert n == min(N_AGENTS, len(others))
    if n < N_AGENTS:
        assert (td["agents_past"][n:] == 0).all()
        assert not td["agents_past_mask"][n:].any()
        assert (td["agents_id"][n:] == PAD_ID).all()
    assert (td["agents_past"][~td["agents_past_mask"]] == 0).all()
    assert 0 not in td["agents_id"].tolist(), "the ego (id 0) is not an agent"


def test_map_polylines_ego_lane_route_flags_and_padding():
    sc = _scenario()
    rec, td = _scene_now(sc)
    m, mask = td["map"], td["map_mask"]
    n = int(mask.all(-1).sum())
    assert n > 0 and mask[:n].all() and not mask[n:].any()
    assert (m[n:] == 0).all(), "padded polylines are zero"
    # some polyline point lies on the ego's lane centre near the origin, running along +x
    pts = m[:n].reshape(-1, contract.MAP_FEATURES)
    near = pts[pts[:, :2].norm(dim=-1) < 1.5]
    assert len(near) > 0
    assert (near[:, 2] > 0).all() and (near[:, 3].abs() < 0.05 * near[:, 2]).all()
    assert set(pts[:, 6].unique().tolist()) <= {0.0, 1.0, 2.0}
    assert set(pts[:, 4].unique().tolist()) <= {0.0, 1.0}
    assert near[:, 4].max().item() == 1.0, "the ego's lane is on its route"
    assert near[0, 5].item() == pytest.approx(sc.speed_limit_mps(sc.ego.lane_index), abs=1e-4)
    d = m[:n, :, :2].norm(dim=-1).min(dim=-1).values
    assert (d[:-1] <= d[1:] + 1e-4).all(), "nearest polylines first"


def test_lane_segments_split_long_lanes_and_are_cached():
    net = RoadNetwork.straight_road_network(lanes=3, length=1000.0)
    segs = scene.lane_segments(net)
    assert scene.lane_segments(net) is segs
    assert len(segs.lane_index) == 3
    assert len(segs.seg_xy) == 3 * math.ceil(1000.0 / scene.SEGMENT_LENGTH_M)
    step = np.linalg.norm(np.diff(segs.seg_xy, axis=1), axis=-1)
    assert step.max() <= scene.SEGMENT_LENGTH_M / (N_POINTS - 1) + 1e-9
    # outer lanes have a continuous side line, the middle one only striped ones
    assert segs.boundary.tolist() == [2.0, 1.0, 2.0]


@pytest.mark.parametrize(
    "lane",
    [
        StraightLane([0, 0], [80, 30]),
        SineLane([0, 4], [120, 4], amplitude=3.0, pulsation=0.05, phase=0.3),
        CircularLane([10, -5], 20.0, 0.3, 2.5, clockwise=True),
        CircularLane([10, -5], 24.0, 2.5, 0.3, clockwise=False),
        PolyLane([[0, 0], [10, 1], [25, 5], [40, 12]], [[0, 2], [40, 2]], [[0, -2], [40, -2]]),
    ],
    ids=["straight", "sine", "circle_cw", "circle_ccw", "poly"],
)
def test_vectorised_lane_sampling_matches_lane_position(lane):
    s = np.linspace(0.0, lane.length, 37)
    expected = np.array([lane.position(float(si), 0.0) for si in s])
    assert np.allclose(scene._sample_lane(lane, s), expected, atol=1e-9)


def test_route_points_start_at_the_ego_projection_5m_apart():
    sc = _scenario()
    rec, td = _scene_now(sc)
    route, mask = td["route"], td["route_mask"]
    assert mask[0]
    assert route[0].norm().item() < 2.5, "point 0 is the ego's projection on the route"
    k = int(mask.sum())
    steps = (route[1:k] - route[: k - 1]).norm(dim=-1)
    assert torch.allclose(steps, torch.full_like(steps, scene.ROUTE_SPACING_M), atol=0.2)
    assert (route[1:k, 0] > route[: k - 1, 0]).all(), "the route runs ahead (+x)"
    assert (route[k:] == 0).all()


def _episode(sc: Scenario, n: int) -> tuple[object, list[dict]]:
    """n samples with a gently steering ego, plus the world truth at every sample."""
    rec = SceneRecorder()
    samples, truth = [], []
    for k in range(n):
        if k:
            _replan(sc, accel=0.5, steer=0.01 * math.sin(k / 3))
        rec.record(sc)
        samples.append(build_scene(rec, sc, meta={"episode": 7, "step": k}))
        truth.append(
            {
                "ego": (sc.ego.position.copy(), sc.ego.heading, sc.ego.speed),
                "agents": {sc.agent_id(o): (o.position.copy(), o.heading) for o in sc.others},
            }
        )
    return torch.stack(samples), truth


def test_hindsight_futures_match_what_happened():
    sc = _scenario("dense", 1)
    ep, truth = _episode(sc, 30)
    fill_hindsight(ep)
    T = 30
    for k in (0, 5, 20):
        p0, h0, _ = truth[k]["ego"]
        for j in range(contract.FUTURE_STEPS):
            if k + j + 1 >= T:
                assert not ep["ego_future_mask"][k, j]
                assert (ep["ego_future"][k, j] == 0).all()
                continue
            p, h, v = truth[k + j + 1]["ego"]
            assert ep["ego_future_mask"][k, j]
            got = ep["ego_future"][k, j].numpy()
            assert np.allclose(got[:2], to_ego_frame(p, p0, h0), atol=1e-3)
            assert got[2] == pytest.approx(scene.wrap_to_pi(h - h0), abs=1e-4)
            assert got[3] == pytest.approx(v, abs=1e-4)
        # agents: every valid future step is the agent's true pose in sample k's frame
        fut, fmask = ep["agents_future"][k], ep["agents_future_mask"][k]
        assert fmask.any()
        for i in range(N_AGENTS):
            a = int(ep["agents_id"][k, i])
            for j in torch.nonzero(fmask[i]).flatten().tolist():
                pa, ha = truth[k + j + 1]["agents"][a]
                assert np.allclose(fut[i, j, :2].numpy(), to_ego_frame(pa, p0, h0), atol=1e-3)
                dh = ha - h0
                assert fut[i, j, 2:4].numpy() == pytest.approx(
                    [math.cos(dh), math.sin(dh)], abs=1e-4
                )
        assert (fut[~fmask] == 0).all()
    assert not ep["agents_future_mask"][~ep["agents_mask"]].any()


def test_hindsight_ego_future_equals_later_ego_past_in_the_right_frame():
    """Frame-free check: sample k+10's ego_past holds poses k .. k+10 in its own frame."""
    sc = _scenario()
    ep, _ = _episode(sc, 16)
    fill_hindsight(ep)
    k, m = 2, 12
    past = ep["ego_past"][m].double()  # poses of samples k .. m in frame m
    origin = past[0]
    h0 = math.atan2(origin[3], origin[2])
    for j in range(m - k):
        p = past[j + 1]
        expected = to_ego_frame(p[:2].numpy(), origin[:2].numpy(), h0)
        assert np.allclose(ep["ego_future"][k, j, :2].numpy(), expected, atol=1e-3)
        assert ep["ego_future"][k, j, 3].item() == pytest.approx(p[4].item(), abs=1e-4)


def test_fill_hindsight_rejects_non_consecutive_or_mixed_episodes():
    sc = _scenario()
    ep, _ = _episode(sc, 4)
    with pytest.raises(ValueError, match="meta.step"):
        fill_hindsight(ep[torch.tensor([0, 2, 3])])
    ep["meta", "episode"][1] = 8
    with pytest.raises(ValueError, match="episode"):
        fill_hindsight(ep)


def test_build_scene_speed(capsys):
    sc = _scenario("dense", 0)
    rec = SceneRecorder()
    for _ in range(11):
        rec.record(sc)
        _replan(sc)
    rec.record(sc)
    build_scene(rec, sc)
    n = 50
    t0 = time.perf_counter()
    for _ in range(n):
        build_scene(rec, sc)
    ms = (time.perf_counter() - t0) / n * 1e3
    with capsys.disabled():
        print(f"\nbuild_scene: {ms:.2f} ms per call ({len(sc.others)} other road objects)")
    assert ms < 20.0


def test_squared_distances_match_numpys_row_sums_bit_for_bit():
    rng = np.random.default_rng(0)
    xy = rng.normal(scale=100.0, size=(50, 20, 2))
    origin = rng.normal(scale=100.0, size=2)
    np.testing.assert_array_equal(scene._sq_dist(xy, origin), ((xy - origin) ** 2).sum(-1))
