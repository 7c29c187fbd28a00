"""Unit tests of the Bench2Drive-style metrics on hand-made episode logs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from caps_rl.eval import metrics as m

DT = m.DT


def make_log(
    n_steps: int = 100,
    speed: float = 10.0,
    route_length_m: float | None = None,
    offroad: np.ndarray | None = None,
    accel: np.ndarray | None = None,
    yaw_rate: np.ndarray | None = None,
    ttc: np.ndarray | None = None,
    traffic_speed: np.ndarray | None = None,
    **kw,
) -> m.EpisodeLog:
    """A straight drive at constant speed along +x; route = the driven distance unless given."""
    n = n_steps + 1
    t = DT * np.arange(n)
    x = speed * t
    progress = x.copy()
    kw.setdefault("completed", True)
    return m.EpisodeLog(
        t=t,
        x=x,
        y=np.zeros(n),
        heading=np.zeros(n),
        speed=np.full(n, speed),
        accel=np.zeros(n) if accel is None else accel,
        yaw_rate=np.zeros(n) if yaw_rate is None else yaw_rate,
        progress_m=progress,
        offroad=np.zeros(n, bool) if offroad is None else offroad,
        ttc=np.full(n, np.inf) if ttc is None else ttc,
        route_length_m=route_length_m if route_length_m is not None else float(x[-1]),
        time_limit_s=kw.pop("time_limit_s", 20.0),
        traffic_speed=traffic_speed,
        family=kw.pop("family", "cruise"),
        seed=kw.pop("seed", 0),
        **kw,
    )


def test_clean_completed_episode_scores_one_and_succeeds():
    log = make_log()
    assert m.route_completion(log) == 1.0
    assert m.infraction_penalty(log) == 1.0
    assert m.driving_score(log) == 1.0
    assert m.is_success(log)
    assert m.completion_time(log) == pytest.approx(10.0)


def test_route_completion_is_furthest_progress_over_length():
    log = make_log(route_length_m=400.0, completed=False)  # drove 100 m of 400 m
    assert m.route_completion(log) == pytest.approx(0.25)
    assert not m.is_success(log)
    assert math.isnan(m.completion_time(log))
    # progress that later falls back (e.g. the ego reverses) keeps its maximum
    log.progress_m[-10:-1] = 0.0
    assert m.route_completion(log) == pytest.approx(0.25)
    # and never exceeds 1
    log2 = make_log(route_length_m=50.0, completed=False)
    assert m.route_completion(log2) == 1.0


@pytest.mark.parametrize(
    ("n_vehicle", "n_static", "expected"),
    [
        (1, 0, 0.60),
        (2, 0, 0.36),
        (0, 1, 0.65),
        (0, 2, 0.65**2),
        (1, 1, 0.60 * 0.65),
        (3, 2, 0.6**3 * 0.65**2),
    ],
)
def test_collision_penalties_multiply(n_vehicle, n_static, expected):
    log = make_log(n_vehicle_collisions=n_vehicle, n_static_collisions=n_static)
    assert m.infraction_penalty(log) == pytest.approx(expected)
    assert not m.is_success(log)


def test_timeout_penalty():
    log = make_log(completed=False, timeout=True, route_length_m=200.0)
    assert m.infraction_penalty(log) == pytest.approx(0.70)
    assert m.driving_score(log) == pytest.approx(0.5 * 0.70)
    assert not m.is_success(log)


def test_offroad_penalty_is_distance_share():
    off = np.zeros(101, bool)
    off[76:] = True  # last 25 of 100 steps (constant speed) off the road
    log = make_log(offroad=off)
    assert m.offroad_fraction(log) == pytest.approx(0.25)
    assert m.infraction_penalty(log) == pytest.approx(0.75)
    assert not m.is_success(log)


def test_offroad_share_falls_back_to_time_when_standing():
    off = np.zeros(101, bool)
    off[51:] = True
    log = make_log(speed=0.0, offroad=off, route_length_m=100.0, completed=False)
    assert m.offroad_fraction(log) == pytest.approx(0.5)


def test_all_penalties_combine():
    off = np.zeros(101, bool)
    off[91:] = True  # 10 %
    log = make_log(
        offroad=off,
        n_vehicle_collisions=1,
        n_static_collisions=1,
        completed=False,
        timeout=True,
        route_length_m=400.0,
    )
    ip = 0.60 * 0.65 * 0.90 * 0.70
    assert m.infraction_penalty(log) == pytest.approx(ip)
    assert m.driving_score(log) == pytest.approx(0.25 * ip)


@pytest.mark.parametrize("seed", range(5))
def test_ds_is_rc_times_ip(seed):
    rng = np.random.default_rng(seed)
    n = 120
    off = rng.random(n + 1) < 0.2
    log = make_log(
        n_steps=n,
        offroad=off,
        n_vehicle_collisions=int(rng.integers(0, 3)),
        n_static_collisions=int(rng.integers(0, 3)),
        completed=False,
        timeout=bool(rng.integers(0, 2)),
        route_length_m=float(rng.uniform(50, 300)),
    )
    assert m.driving_score(log) == pytest.approx(
        m.route_completion(log) * m.infraction_penalty(log)
    )
    assert 0.0 <= m.driving_score(log) <= 1.0


def test_success_needs_time_limit():
    log = make_log(n_steps=200, time_limit_s=15.0)  # completed at 20 s > 15 s limit
    assert not m.is_success(log)
    assert m.is_success(make_log(n_steps=150, time_limit_s=15.0))  # exactly at the limit is fine


def test_success_fails_on_any_single_offroad_state():
    off = np.zeros(101, bool)
    off[50] = True
    log = make_log(offroad=off)
    assert not m.is_success(log)
    assert m.infraction_penalty(log) < 1.0


def test_min_ttc_capped_and_nan_safe():
    ttc = np.full(101, np.inf)
    assert m.min_ttc(make_log(ttc=ttc)) == m.TTC_CAP
    ttc[30] = 2.5
    ttc[31] = np.nan
    assert m.min_ttc(make_log(ttc=ttc)) == pytest.approx(2.5)
    ttc[40] = -1.0  # overlap: clamps to 0
    assert m.min_ttc(make_log(ttc=ttc)) == 0.0


def test_comfort_smooth_drive_is_comfortable():
    t = DT * np.arange(101)
    accel = 1.0 * np.sin(0.5 * t)  # gentle: |a| <= 1, |jerk| <= 0.5
    frac, ok = m.comfort(make_log(accel=accel))
    assert ok and frac == 1.0


@pytest.mark.parametrize(
    ("field", "value"),
    [("accel", 3.0), ("accel", -5.0), ("yaw_rate", 1.2), ("yaw_rate", -1.2)],
)
def test_comfort_bounds_violations(field, value):
    arr = np.zeros(101)
    arr[40:60] = value  # a 2 s violation (also a jerk / yaw-accel spike at its edges)
    frac, ok = m.comfort(make_log(**{field: arr}))
    assert not ok
    assert 0.5 < frac < 0.85


def test_comfort_jerk_and_yaw_accel_bounds():
    t = DT * np.arange(101)
    # accel oscillating inside [-2, 2] m/s2 but with jerk amplitude 2 * 4 = 8 m/s3
    frac, ok = m.comfort(make_log(accel=2.0 * np.sin(4.0 * t)))
    assert not ok and frac < 0.9
    sig = m.comfort_signals(make_log(accel=2.0 * np.sin(4.0 * t)))
    # the 0.7 s smoothing window attenuates this fast (1.6 s period) oscillation a little
    assert 6.0 < np.max(np.abs(sig["jerk"][10:-10])) <= 8.0
    # yaw rate inside 0.95 rad/s but its derivative 0.8 * 4 = 3.2 rad/s2 > 1.93
    frac, ok = m.comfort(make_log(yaw_rate=0.8 * np.sin(4.0 * t)))
    assert not ok


def test_savgol_derivative_of_quadratic_is_exact():
    t = DT * np.arange(50)
    v = 3.0 + 2.0 * t - 0.5 * t**2
    smooth, deriv = m._savgol(v, DT)
    np.testing.assert_allclose(smooth, v, atol=1e-9)
    np.testing.assert_allclose(deriv, 2.0 - t, atol=1e-9)
    # very short signals do not crash
    s, d = m._savgol(np.array([1.0, 2.0]), DT)
    assert d.shape == (2,)


def test_efficiency_relative_to_traffic():
    traffic = np.full(101, 20.0)
    traffic[:10] = np.nan
    assert m.efficiency(make_log(speed=10.0, traffic_speed=traffic)) == pytest.approx(0.5)
    assert math.isnan(m.efficiency(make_log()))
    assert math.isnan(m.efficiency(make_log(traffic_speed=np.full(101, np.nan))))


def test_log_validation():
    with pytest.raises(ValueError, match="ttc"):
        make_log(ttc=np.zeros(5))
    with pytest.raises(ValueError, match="route_length_m"):
        make_log(route_length_m=0.0)


def rows_for(family, logs):
    out = []
    for i, log in enumerate(logs):
        log.family, log.seed = family, i
        out.append(m.episode_metrics(log))
    return out


def test_aggregate_overall_and_per_family():
    cruise = rows_for("cruise", [make_log(), make_log(n_vehicle_collisions=1)])
    rare = rows_for(
        "hard_brake",
        [
            make_log(completed=False, timeout=True, route_length_m=200.0),
            make_log(ttc=np.full(101, 1.0)),
        ],
    )
    rows = cruise + rare + [m.error_row("hard_brake", 9, "expert", "RuntimeError: boom")]
    agg = m.aggregate(rows, family_order=("cruise", "dense", "hard_brake"))
    assert list(agg["families"]) == ["cruise", "hard_brake"]
    c, h, o = agg["families"]["cruise"], agg["families"]["hard_brake"], agg["overall"]
    assert c["n"] == 2 and c["errors"] == 0
    assert c["ds"] == pytest.approx(100 * (1.0 + 0.6) / 2)
    assert c["sr"] == pytest.approx(50.0)
    assert c["collisions"] == 1 and c["vehicle_collisions"] == 1
    assert h["n"] == 3 and h["errors"] == 1
    assert h["ds"] == pytest.approx(100 * (0.5 * 0.7 + 1.0 + 0.0) / 3)  # the error row scores 0
    assert h["sr"] == pytest.approx(100 / 3)
    assert h["timeouts"] == 1
    assert h["min_ttc_s"] == pytest.approx((m.TTC_CAP + 1.0) / 2)
    assert h["completion_time_s"] == pytest.approx(10.0)
    assert o["n"] == 5 and o["errors"] == 1
    assert o["ds"] == pytest.approx(100 * (1.0 + 0.6 + 0.35 + 1.0) / 5)
    assert o["sr"] == pytest.approx(40.0)
    assert o["rc"] == pytest.approx(100 * (1 + 1 + 0.5 + 1) / 5)
    assert set(o) == set(m.SUMMARY_FIELDS)


def test_summarize_empty_and_all_errors():
    assert m.summarize([])["n"] == 0
    s = m.summarize([m.error_row("cruise", 0, "expert", "x")])
    assert s["ds"] == 0.0 and s["sr"] == 0.0 and s["errors"] == 1 and math.isnan(s["comfort"])


def test_episode_row_is_json_serialisable():
    import json

    row = m.episode_metrics(make_log(traffic_speed=np.full(101, 12.0)))
    json.loads(json.dumps(row))
    assert row["success"] is True and row["ds"] == 1.0
