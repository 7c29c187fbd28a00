"""The key-frame probe (caps_rl.eval.probe): the detection rule, the onset check, the figure."""

from __future__ import annotations

import math
import os
from types import SimpleNamespace

import numpy as np
import pytest
from probe_fixtures import stalled_spec, tiny_stage1

from caps_rl.checkpoint import CheckpointError
from caps_rl.eval import probe as pr
from caps_rl.eval.probe import KeyframeRule


def test_distance_series():
    z = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 4.0]])
    d = pr.distance_series(z)
    assert math.isnan(d[0]) and d[1:].tolist() == [5.0, 0.0]


def test_rule_finds_a_planted_jump_in_noise():
    rng = np.random.default_rng(0)
    z = np.cumsum(rng.normal(0, 0.05, size=(120, 8)), axis=0)  # a slowly drifting embedding
    z[60:] += 2.0  # the scene changes at frame 60
    assert pr.detect_keyframes(pr.distance_series(z)).tolist() == [60]


def test_rule_is_quiet_without_a_jump():
    rng = np.random.default_rng(1)
    d = np.abs(rng.normal(1.0, 0.1, size=200))
    d[0] = np.nan
    assert len(pr.detect_keyframes(d)) == 0
    assert len(pr.detect_keyframes(np.full(50, 0.3))) == 0  # constant: z = 0 everywhere


def test_rule_when_most_frames_share_a_code():
    d = np.zeros(60)
    d[0] = np.nan
    d[[10, 40]] = [0.8, 0.5]  # quantised: the code changes twice
    z, med, scale = pr.robust_zscore(d)
    assert med == 0.0 and scale > 0  # MAD is 0: the mean absolute deviation scales it
    assert pr.detect_keyframes(d).tolist() == [10, 40]


def test_min_gap_keeps_the_larger_jump():
    d = np.zeros(60)
    d[[20, 22]] = [3.0, 5.0]
    assert pr.detect_keyframes(d, KeyframeRule(min_gap_s=1.0)).tolist() == [22]
    assert pr.detect_keyframes(d, KeyframeRule(min_gap_s=0.0)).tolist() == [20, 22]
    assert pr.detect_keyframes(d, KeyframeRule(z_threshold=1e9)).tolist() == []


def test_rule_checks_its_values():
    with pytest.raises(ValueError, match="keyframes.signal"):
        KeyframeRule(signal="raw")
    with pytest.raises(ValueError, match="keyframes.z_threshold"):
        KeyframeRule(z_threshold=-1)


def test_random_baseline_is_exact():
    assert pr.random_hit_probability(10, 2, 1) == pytest.approx(0.2)
    assert pr.random_hit_probability(10, 2, 2) == pytest.approx(1 - 28 / 45)
    assert pr.random_hit_probability(10, 2, 0) == 0.0
    assert pr.random_hit_probability(10, 0, 3) == 0.0
    assert pr.random_hit_probability(10, 8, 3) == 1.0
    rng = np.random.default_rng(0)
    draws = [bool(set(rng.choice(30, 3, replace=False)) & {4, 5, 6, 7, 8}) for _ in range(20000)]
    assert np.mean(draws) == pytest.approx(pr.random_hit_probability(30, 5, 3), abs=0.01)


def _frame(t, speed, gap, triggered=True, critical=False):
    return SimpleNamespace(
        t=t, speed=speed, event_gap_m=gap, event_triggered=triggered, critical=critical
    )


def test_event_onset_is_when_the_event_enters_the_plan_horizon():
    # 20 m/s: the horizon is 60 m; the actor is 100 m, 70 m, 50 m, 30 m ahead
    frames = [_frame(0.2 * k, 20.0, g) for k, g in enumerate([100, 70, 50, 30])]
    rec = SimpleNamespace(events=[{"name": "stalled_vehicle"}], replan_frames=frames)
    assert pr.event_onset_s(rec) == pytest.approx(0.4)
    # not triggered yet (a cut-in before the cutter steers in): no onset however close
    rec.replan_frames = [_frame(0.2 * k, 20.0, 10.0, triggered=k >= 3) for k in range(5)]
    assert pr.event_onset_s(rec) == pytest.approx(0.6)
    # a stopped ego: 20 m is close enough
    rec.replan_frames = [_frame(0.2 * k, 0.0, g) for k, g in enumerate([40, 25, 15])]
    assert pr.event_onset_s(rec) == pytest.approx(0.4)
    assert pr.event_onset_s(SimpleNamespace(events=[], replan_frames=frames)) is None


def test_onset_summary_counts_hits_and_the_baseline():
    rows = [
        {
            "family": "cut_in",
            "onset_s": 2.0,
            "hit": True,
            "random_hit": 0.25,
            "n_keyframes": 2,
            "frames": 50,
            "critical_onset_s": 1.8,
            "critical_hit": True,
        },
        {
            "family": "cut_in",
            "onset_s": 3.0,
            "hit": False,
            "random_hit": 0.15,
            "n_keyframes": 1,
            "frames": 40,
            "critical_onset_s": None,
            "critical_hit": False,
        },
        {
            "family": "cut_in",
            "onset_s": None,
            "hit": False,
            "random_hit": 0.0,
            "n_keyframes": 0,
            "frames": 30,
            "critical_onset_s": None,
            "critical_hit": False,
        },
    ]
    s = pr.summarise_onsets(rows)["cut_in"]
    assert s["scenarios"] == 3 and s["with_onset"] == 2
    assert s["hit_rate"] == 0.5 and s["random_rate"] == pytest.approx(0.2)
    assert s["critical_hit_rate"] == 1.0 and s["mean_keyframes"] == 1.0


def test_model_files_resolves_runs_and_files(tmp_path):
    run = tmp_path / "run"
    for r in (0, 1):
        (run / "models" / f"round_{r:04d}").mkdir(parents=True)
        (run / "models" / f"round_{r:04d}" / "stage1.pt").write_bytes(b"x")
        (run / "models" / f"round_{r:04d}" / "planner.pt").write_bytes(b"x")
    newest = run / "models" / "round_0001"
    assert pr.model_files(str(run)) == (str(newest / "planner.pt"), str(newest / "stage1.pt"))
    assert pr.model_files(str(newest / "stage1.pt"))[0] == str(newest / "planner.pt")
    offline = tmp_path / "checkpoint.pt"
    assert pr.model_files(str(offline)) == (str(offline), str(offline))
    (tmp_path / "empty" / "models").mkdir(parents=True)
    with pytest.raises(CheckpointError, match="no stage I saved"):
        pr.model_files(str(tmp_path / "empty"))


def test_load_stage1_refuses_a_planner(tmp_path):
    from caps_rl.checkpoint import save_checkpoint
    from caps_rl.models.files import load_stage1, planner_entries
    from caps_rl.models.planner import Planner

    path = save_checkpoint(tmp_path / "planner.pt", planner_entries(Planner()))
    with pytest.raises(CheckpointError, match="without a stage I model") as err:
        load_stage1(path)
    assert "\n" not in str(err.value)
    model = load_stage1(tiny_stage1(tmp_path / "stage1.pt"))
    assert not model.training and model.cfg.vq.n_codes == 8


def test_probe_png_of_a_scenario(tmp_path):
    from PIL import Image

    stage1 = tiny_stage1(tmp_path / "stage1.pt")
    spec = stalled_spec()
    out = tmp_path / "probe.png"
    row = pr.probe_scenario(str(stage1), spec.family, spec.seed, "constant_velocity", str(out))
    assert row["outcome"].startswith("collision with the stalled car")
    assert row["frames"] >= 10 and row["onset_s"] is not None
    assert row["other_signal"]["signal"] == "continuous"
    with Image.open(out) as im:
        img = np.asarray(im.convert("RGB"))
    assert img.shape[:2] == (int(9.5 * 90), 16 * 90)  # 16 x 9.5 in at 90 dpi
    h = img.shape[0]
    bands = [img[int(a * h) : int(b * h)] for a, b in ((0.06, 0.24), (0.3, 0.66), (0.74, 0.95))]
    for band in bands:  # three panels, each with something drawn
        assert (band.min(axis=2) < 200).mean() > 0.01
    green = np.array([44, 160, 44])  # the ego (tab:green) in the bird's-eye strip
    assert (np.abs(bands[0].astype(int) - green).sum(axis=2) < 30).sum() > 20
    blue = np.array([31, 119, 180])  # the distance series (tab:blue)
    assert (np.abs(bands[2].astype(int) - blue).sum(axis=2) < 30).sum() > 50
    assert os.path.getsize(out) > 50_000
