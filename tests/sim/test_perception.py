"""The noisy perception model: each noise term moves its statistic to its configured value, zero
noise is the privileged builder bit for bit, occlusion hides, masks stay consistent, replays repeat.

The statistics are measured over many frames of synthetic truths (objects at known ranges and
bearings around an ego at the origin), where the configured value is known exactly; the scene-level
properties on real caps-bench scenarios.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
from highway_env.vehicle.kinematics import Vehicle

from caps_rl.sim.contract import CONTROL_STEPS_PER_REPLAN, PAD_ID, REPLAN_DT, SCENE_SHAPES
from caps_rl.sim.perception import (
    HINDSIGHT_KEY,
    TRACK_ID_BASE,
    LanePoints,
    NoiseParams,
    NoisyPerception,
    PerceptionRecorder,
    hindsight_view,
    noise_params,
    visible_fraction,
)
from caps_rl.sim.scenarios import Scenario, ScenarioSpec
from caps_rl.sim.scene import SceneRecorder, build_scene, fill_hindsight

EGO = np.array([0.0, 0.0, 0.0, 20.0, 5.0, 2.0, 0.0])  # ego state at the origin, heading +x
KEY = (0, 7)  # (family id, seed) of the synthetic scenario


def _only(**terms) -> NoiseParams:
    """Zero noise but for the given terms."""
    return replace(NoiseParams.zero(), **terms)


def _ring(ranges, per_range: int = 8, speed: float = 10.0, heading: float = 0.0):
    """Truth of cars at each range, spread over bearings so that none hides another."""
    ids, feats = [], []
    for r_i, r in enumerate(ranges):
        for b in range(per_range):
            phi = 2 * math.pi * (b + 0.5 * r_i / len(ranges)) / per_range
            ids.append(1 + len(ids))
            feats.append((r * math.cos(phi), r * math.sin(phi), heading, speed, 5.0, 2.0, 0.0))
    return np.array(ids, dtype=np.int64), np.array(feats, dtype=np.float64)


def _frames(params: NoiseParams, ids, feats, n: int, lanes=None, move=None):
    """Run n frames of a static (or `move(frame) -> feats`) truth; list of (truth feats, dets)."""
    perc = NoisyPerception(params)
    out = []
    for f in range(n):
        truth = feats if move is None else move(f)
        out.append((truth, perc.detect(KEY, f, ids, truth, EGO, lanes)))
    return out


def _matched(frames):
    """(truth rows, detected rows) of every true positive of every frame."""
    t_rows, d_rows = [], []
    for truth, det in frames:
        real = det.true_ids != PAD_ID
        t_rows.append(truth[det.true_ids[real] - 1])
        d_rows.append(det.feats[real])
    return np.concatenate(t_rows), np.concatenate(d_rows)


# ----------------------------------------------------------------------------- each noise term


def test_position_error_is_radial_and_tangential_with_the_configured_std_at_each_range():
    p = _only(pos_sigma0_m=0.1, pos_sigma_radial_per_m=0.015, pos_sigma_tangential_per_m=0.004)
    ranges = (10.0, 30.0, 50.0)
    ids, feats = _ring(ranges, per_range=8)
    truth, det = _matched(_frames(p, ids, feats, 600))
    rel = truth[:, :2]
    d = np.hypot(rel[:, 0], rel[:, 1])
    los = rel / d[:, None]
    err = det[:, :2] - truth[:, :2]
    radial = (err * los).sum(1)
    tangential = err[:, 1] * los[:, 0] - err[:, 0] * los[:, 1]
    for r in ranges:
        at = np.abs(d - r) < 1e-6
        assert at.sum() == 8 * 600
        assert radial[at].std() == pytest.approx(float(p.sigma_radial(r)), rel=0.05), r
        assert tangential[at].std() == pytest.approx(float(p.sigma_tangential(r)), rel=0.05), r
        assert abs(radial[at].mean()) < 0.1 * float(p.sigma_radial(r)), "unbiased"
    assert radial[np.abs(d - 50) < 1e-6].std() > 2 * radial[np.abs(d - 10) < 1e-6].std()


def test_heading_speed_and_size_errors_have_the_configured_std():
    p = _only(heading_sigma_rad=0.09, speed_sigma_mps=0.2, size_sigma_rel=0.065)
    ids, feats = _ring((20.0, 40.0), per_range=8, speed=15.0, heading=0.3)
    truth, det = _matched(_frames(p, ids, feats, 500))
    dh = (det[:, 2] - truth[:, 2] + math.pi) % (2 * math.pi) - math.pi
    assert dh.std() == pytest.approx(0.09, rel=0.05)
    assert np.abs(dh).mean() == pytest.approx(0.09 * math.sqrt(2 / math.pi), rel=0.05)
    assert (det[:, 3] - truth[:, 3]).std() == pytest.approx(0.2, rel=0.05)
    assert (det[:, 4] / truth[:, 4] - 1).std() == pytest.approx(0.065, rel=0.05)
    assert (det[:, 5] / truth[:, 5] - 1).std() == pytest.approx(0.065, rel=0.05)
    assert np.array_equal(det[:, :2], truth[:, :2]), "position untouched when its terms are zero"


def test_detection_rate_falls_linearly_with_range_and_is_zero_beyond_it():
    p = _only(range_m=50.0, p_detect_near=0.95, p_detect_far=0.6)
    ranges = (5.0, 25.0, 45.0, 55.0)
    ids, feats = _ring(ranges, per_range=8)
    frames = _frames(p, ids, feats, 600)
    d = np.hypot(feats[:, 0], feats[:, 1])
    hits = np.zeros(len(ids))
    for _, det in frames:
        hits[det.true_ids - 1] += 1
    for r in ranges:
        rate = hits[np.abs(d - r) < 1e-6].sum() / (8 * 600)
        assert rate == pytest.approx(float(p.p_range(r)), abs=0.025), r
    assert hits[np.abs(d - 55) < 1e-6].sum() == 0, "beyond the range: never"


def test_false_positives_come_at_the_configured_rate_on_lanes_within_range():
    p = _only(fp_per_frame=0.5, fp_lateral_sigma_m=0.5, range_m=50.0)
    xs = np.arange(-200.0, 200.0, 2.0)
    lanes = LanePoints.of_points(
        np.stack([xs, np.full_like(xs, 3.5)], 1),
        np.tile([1.0, 0.0], (len(xs), 1)),
        np.full(len(xs), 30.0),
    )
    ids, feats = _ring((20.0,), per_range=4)
    frames = _frames(p, ids, feats, 2000, lanes=lanes)
    n_fp = np.array([(det.true_ids == PAD_ID).sum() for _, det in frames])
    assert n_fp.mean() == pytest.approx(0.5, abs=0.05)
    assert n_fp.var() == pytest.approx(0.5, rel=0.15), "Poisson"
    fp = np.concatenate([det.feats[det.true_ids == PAD_ID] for _, det in frames])
    assert np.hypot(fp[:, 0], fp[:, 1] - 3.5).max() <= 50.0 + 3.0
    assert abs(fp[:, 1].mean() - 3.5) < 0.05 and fp[:, 1].std() == pytest.approx(0.5, rel=0.1)
    assert (fp[:, 3] >= 0).all() and (fp[:, 3] <= 30.0).all() and (fp[:, 6] == 0).all()
    tracks = np.concatenate([det.track_ids[det.true_ids == PAD_ID] for _, det in frames])
    assert len(set(tracks.tolist())) == len(tracks) and (tracks >= TRACK_ID_BASE).all()


def test_latency_shows_the_truth_of_latency_frames_ago():
    p = _only(latency_frames=2)
    ids, feats = _ring((20.0, 40.0), per_range=4)
    speed = 12.0

    def move(f):
        out = feats.copy()
        out[:, 0] += speed * REPLAN_DT * f
        return out

    frames = _frames(p, ids, feats, 30, move=move)
    for f, (truth, det) in enumerate(frames):
        shift = truth[det.true_ids - 1, 0] - det.feats[:, 0]
        expected = speed * REPLAN_DT * min(f, 2)  # the first frames show the oldest one there is
        np.testing.assert_allclose(shift, expected, atol=1e-9)


def _switch_rate(frames) -> float:
    changes = total = 0
    prev: dict[int, int] = {}
    for _, det in frames:
        for u, tr in zip(det.true_ids.tolist(), det.track_ids.tolist(), strict=True):
            if u in prev:
                total += 1
                changes += int(prev[u] != tr)
            prev[u] = tr
    return changes / total


def test_isolated_objects_switch_to_fresh_ids_at_the_configured_rate():
    p = _only(id_switch_prob=0.02, id_switch_radius_m=8.0)
    ids, feats = _ring((20.0, 45.0), per_range=8)  # neighbours >= 15 m apart: no swap partner
    frames = _frames(p, ids, feats, 1500)
    assert _switch_rate(frames) == pytest.approx(0.02, abs=0.003)
    first = frames[0][1]
    assert first.track_ids.tolist() == first.true_ids.tolist(), "first tracks carry true ids"


def test_close_neighbours_swap_their_track_ids():
    p = _only(id_switch_prob=0.05, id_switch_radius_m=8.0)
    ids = np.array([1, 2], dtype=np.int64)
    feats = np.array([[20.0, 0.0, 0, 10, 5, 2, 0], [20.0, 3.5, 0, 10, 5, 2, 0]])
    frames = _frames(p, ids, feats, 400)
    seen = {tuple(det.track_ids.tolist()) for _, det in frames}
    assert seen == {(1, 2), (2, 1)}, "two tracks that trade places, no fresh ids"
    flips = sum(
        a[1].track_ids.tolist() != b[1].track_ids.tolist()
        for a, b in zip(frames, frames[1:], strict=False)
    )
    assert flips / 399 == pytest.approx(1 - (1 - 0.05) ** 2, abs=0.03)


def test_a_missed_object_keeps_its_track_for_max_missed_frames_then_gets_a_new_one():
    p = _only(max_missed_frames=2)
    perc = NoisyPerception(p)
    ids = np.array([5], dtype=np.int64)
    here = np.array([[20.0, 0.0, 0, 10, 5, 2, 0]])
    gone = np.zeros((0, 7))
    none = np.zeros(0, dtype=np.int64)
    seq = [here, gone, gone, here, gone, gone, gone, here]
    tracks = []
    for f, feats in enumerate(seq):
        det = perc.detect(KEY, f, ids if len(feats) else none, feats, EGO)
        tracks += det.track_ids.tolist()
    assert tracks[0] == tracks[1] == 5, "a 2-frame gap keeps the track"
    assert tracks[2] >= TRACK_ID_BASE, "a 3-frame gap starts a new one"


# ----------------------------------------------------------------------------- occlusion


def test_a_car_fully_behind_another_is_hidden_and_a_half_hidden_one_seen_less():
    front = (20.0, 0.0, 0.0, 10.0, 5.0, 2.0, 0.0)
    behind = (40.0, 0.0, 0.0, 10.0, 5.0, 2.0, 0.0)  # same bearing, half the angular width
    half = (40.0, 1.9, 0.0, 10.0, 5.0, 2.0, 0.0)  # its bearing interval half under the front car
    free = (20.0, -15.0, 0.0, 10.0, 5.0, 2.0, 0.0)
    feats = np.array([front, behind, half, free])
    vis = visible_fraction(feats[:, :2], feats, np.zeros(2))
    assert vis[0] == 1.0 and vis[3] == 1.0
    assert vis[1] == 0.0
    assert 0.2 < vis[2] < 0.8
    p = _only(occlusion=True, visible_full=0.6)
    ids = np.arange(1, 5, dtype=np.int64)
    hits = np.zeros(4)
    for _, det in _frames(p, ids, feats, 800):
        hits[det.true_ids - 1] += 1
    assert hits[0] == hits[3] == 800
    assert hits[1] == 0, "fully hidden: never detected"
    assert hits[2] / 800 == pytest.approx(min(1.0, vis[2] / 0.6), abs=0.05)


def test_occlusion_unions_several_partial_occluders():
    target = (40.0, 0.0, 0.0, 10.0, 5.0, 2.0, 0.0)
    left = (20.0, -0.6, 0.0, 10.0, 5.0, 2.0, 0.0)  # each covers one side of the target
    right = (20.0, 0.6, 0.0, 10.0, 5.0, 2.0, 0.0)
    both = np.array([target, left, right])
    vis = visible_fraction(both[:, :2], both, np.zeros(2))
    one = visible_fraction(both[:2, :2], both[:2], np.zeros(2))
    assert vis[0] == 0.0 and one[0] > 0.0, "together they hide it, one alone does not"


def _scenario(family: str = "cruise", seed: int = 0) -> Scenario:
    sc = Scenario(ScenarioSpec(family, seed))
    sc.reset()
    return sc


def test_in_a_scenario_a_car_right_behind_another_in_the_ego_lane_is_never_seen():
    sc = _scenario("cruise", 0)
    ego = sc.ego
    lane = sc.road.network.get_lane(ego.lane_index)
    s, _ = lane.local_coordinates(ego.position)
    sc.road.vehicles[:] = [ego]  # only the two test cars
    cars = []
    for ahead in (15.0, 30.0):
        car = Vehicle(sc.road, lane.position(s + ahead, 0.0), lane.heading_at(s + ahead), ego.speed)
        sc.road.vehicles.append(car)
        cars.append(car)
    sc.step(0.0, 0.0)  # the scenario gives them ids
    rec = PerceptionRecorder(_only(occlusion=True, range_m=50.0))
    ids = [sc.agent_id(c) for c in cars]
    for _ in range(30):
        rec.record(sc)
        seen = set(rec.true_ids(build_scene(rec, sc)["agents_id"]).tolist())
        assert ids[0] in seen and ids[1] not in seen


# ----------------------------------------------------------------------------- scene level


def _drive(sc: Scenario, recorders, n: int = 30):
    """Record and build every `n` replans of `sc` (coasting) with each recorder."""
    scenes = [[] for _ in recorders]
    for _ in range(n):
        for rec, out in zip(recorders, scenes, strict=True):
            rec.record(sc)
            td = build_scene(rec, sc, meta={"step": rec.n_frames - 1})
            if isinstance(rec, PerceptionRecorder):
                td[HINDSIGHT_KEY] = hindsight_view(rec, td)
            out.append(td)
        for _ in range(CONTROL_STEPS_PER_REPLAN):
            sc.step(0.0, 0.0)
        if sc.status()["done"]:
            break
    return [torch.stack(s) for s in scenes]


def _assert_equal(a, b, keys):
    for key in keys:
        assert torch.equal(a[key], b[key]), key


@pytest.mark.parametrize(("family", "seed"), [("dense", 0), ("roundabout", 1), ("merge", 2)])
def test_zero_noise_equals_the_privileged_builder_bit_for_bit(family, seed):
    priv, noisy = _drive(
        _scenario(family, seed), [SceneRecorder(), PerceptionRecorder(NoiseParams.zero())]
    )
    keys = [k for k in priv.keys(include_nested=True, leaves_only=True)]
    assert len(keys) == len(SCENE_SHAPES) + 5
    _assert_equal(priv, noisy, keys)
    assert torch.equal(noisy[HINDSIGHT_KEY, "agents_true_id"], noisy["agents_id"])
    # hindsight futures (taken from the truth the noisy scenes carry) equal the privileged ones
    fill_hindsight(priv)
    fill_hindsight(noisy)
    _assert_equal(priv, noisy, ["agents_future", "agents_future_mask", "ego_future"])
    assert bool(priv["agents_future_mask"].any())


def test_noisy_scenes_keep_the_contract_and_consistent_masks():
    sc = _scenario("dense", 1)
    (noisy,) = _drive(sc, [PerceptionRecorder(NoiseParams())], n=40)
    for key, (shape, dtype) in SCENE_SHAPES.items():
        assert noisy[key].shape[1:] == shape and noisy[key].dtype == dtype, key
    mask, past_mask = noisy["agents_mask"], noisy["agents_past_mask"]
    assert (noisy["agents_past"][~past_mask] == 0).all(), "masked frames are zero"
    assert (past_mask[:, :, -1] == mask).all(), "an agent is present now, a padded slot never"
    assert not past_mask[~mask].any()
    assert (noisy["agents_id"][~mask] == PAD_ID).all() and (noisy["agents_id"][mask] > 0).all()
    n = mask.sum(-1)
    assert (mask == (torch.arange(mask.shape[1]) < n[:, None])).all(), "valid slots first"
    for ids, m in zip(noisy["agents_id"], mask, strict=True):
        assert len(set(ids[m].tolist())) == int(m.sum()), "one slot per track"
    true = noisy[HINDSIGHT_KEY, "agents_true_id"]
    assert (true[~mask] == PAD_ID).all()
    d = noisy["agents_past"][..., -1, :2].norm(dim=-1)[mask]
    assert d.max() <= NoiseParams().range_m + 5.0, "nothing beyond the detection range"
    fill_hindsight(noisy)
    fm = noisy["agents_future_mask"]
    assert (noisy["agents_future"][~fm] == 0).all() and not fm[~mask].any()
    assert not fm[true == PAD_ID].any(), "false positives have no future"
    fp = mask & (true == PAD_ID)
    assert bool(fp.any()), "some false positives in 40 frames at 0.5 a frame"
    assert (noisy["agents_past_mask"][fp].sum(-1) == 1).all(), "a false positive lives one frame"
    assert (noisy["agents_past"][fp][:, -1, 4] <= 40.0).all(), "at most a lane's speed limit"
    assert bool(fm.any())


def test_noisy_history_differs_from_the_truth_and_hindsight_futures_are_true():
    sc_a, sc_b = _scenario("cruise", 3), _scenario("cruise", 3)
    (priv,) = _drive(sc_a, [SceneRecorder()])
    (noisy,) = _drive(sc_b, [PerceptionRecorder(NoiseParams())])
    fill_hindsight(priv)
    fill_hindsight(noisy)
    checked = 0
    for t in range(priv.batch_size[0]):
        p_ids = priv["agents_id"][t].tolist()
        for k, u in enumerate(noisy[HINDSIGHT_KEY, "agents_true_id"][t].tolist()):
            if u == PAD_ID or u not in p_ids:
                continue
            j = p_ids.index(u)
            assert torch.equal(noisy["agents_future"][t, k], priv["agents_future"][t, j])
            assert torch.equal(noisy["agents_future_mask"][t, k], priv["agents_future_mask"][t, j])
            assert not torch.equal(noisy["agents_past"][t, k, -1], priv["agents_past"][t, j, -1])
            checked += 1
    assert checked > 20


def test_a_scenario_replays_bit_for_bit_under_noise_and_another_seed_differs():
    runs = [_drive(_scenario("dense", s), [PerceptionRecorder(NoiseParams())])[0] for s in (4, 4)]
    keys = [k for k in runs[0].keys(include_nested=True, leaves_only=True)]
    _assert_equal(runs[0], runs[1], keys)
    # interleaved with another scenario in one process: still the same
    sc, other = _scenario("dense", 4), _scenario("cruise", 5)
    rec, rec_other = PerceptionRecorder(NoiseParams()), PerceptionRecorder(NoiseParams())
    for t in range(5):
        for s, r in ((other, rec_other), (sc, rec)):
            r.record(s)
            td = build_scene(r, s, meta={"step": r.n_frames - 1})
            for _ in range(CONTROL_STEPS_PER_REPLAN):
                s.step(0.0, 0.0)
        assert torch.equal(td["agents_past"], runs[0]["agents_past"][t])
    diff = _drive(_scenario("dense", 6), [PerceptionRecorder(NoiseParams())], n=5)[0]
    assert not torch.equal(diff["agents_past"], runs[0]["agents_past"][:5])


# ----------------------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("latency_frames", -1),
        ("latency_frames", 1.5),
        ("p_detect_near", 1.2),
        ("range_m", 0.0),
        ("pos_sigma0_m", -0.1),
        ("fp_per_frame", math.inf),
        ("id_switch_prob", 2.0),
        ("occlusion", "yes"),
    ],
)
def test_bad_noise_parameters_name_the_key_and_value(key, value):
    with pytest.raises(ValueError, match=rf"NoiseParams\.{key} .*{value!r}"):
        NoiseParams(**{key: value})


def test_noise_params_from_a_mapping_refuses_unknown_keys():
    assert noise_params({"latency_frames": 2}).latency_frames == 2
    assert noise_params(None) == NoiseParams()
    with pytest.raises(ValueError, match=r"NoiseParams\.latency_s is not a noise parameter"):
        noise_params({"latency_s": 0.2})


# ----------------------------------------------------------------------------- env and collection


def test_noisy_env_passes_its_specs_and_keeps_the_expert_and_ego_privileged():
    from torchrl.envs.utils import check_env_specs

    from caps_rl.sim.env import DrivingEnv, expert_policy

    specs = [ScenarioSpec("cut_in", 2)]
    priv, noisy = DrivingEnv(specs, seed=0), DrivingEnv(specs, seed=0, perception="noisy")
    check_env_specs(noisy)
    a, b = priv.rollout(12, expert_policy()), noisy.rollout(12, expert_policy())
    assert HINDSIGHT_KEY in b.keys() and HINDSIGHT_KEY not in a.keys()
    for key in ("expert_plan", "ego_past", "map", "map_mask", "route", "route_mask", "action"):
        assert torch.equal(a[key], b[key]), f"{key}: the expert plans on the truth"
    assert not torch.equal(a["agents_past"], b["agents_past"]), "the learner sees detections"
    with pytest.raises(ValueError, match="unknown perception 'lidar'"):
        DrivingEnv(specs, perception="lidar")


def test_collected_noisy_episodes_hold_the_scene_keys_only_with_true_futures():
    from caps_rl.data.collect import SAMPLE_KEYS, CollectorConfig, collect_episodes
    from caps_rl.sim.perception import perception_kwargs

    specs = [ScenarioSpec("cruise", 1)]
    cfg = CollectorConfig(workers=0, progress=False, max_episode_s=3.0)
    (priv,), _ = collect_episodes(specs, cfg=cfg, episode_ids=[0])
    kwargs = perception_kwargs("noisy", NoiseParams())
    (noisy,), _ = collect_episodes(specs, cfg=cfg, episode_ids=[0], env_kwargs=kwargs)
    assert set(noisy.keys()) == set(priv.keys()) == set(SAMPLE_KEYS)
    assert torch.equal(noisy["expert_plan"], priv["expert_plan"])
    assert torch.equal(noisy["ego_future"], priv["ego_future"])
    assert bool(noisy["agents_future_mask"].any())
    assert not torch.equal(noisy["agents_past"], priv["agents_past"])
