"""Tracker behaviour tests in highway-env's style: a real Scenario (ContinuousAction at 10 Hz, the
ego is highway-env's kinematic bicycle) on an emptied road, driven through ``Scenario.step``."""

from __future__ import annotations

import numpy as np
import pytest

from caps_rl.sim.control import (
    ACCEL_RANGE,
    STEER_MAX,
    Tracker,
    plan_to_world,
    steering_for_curvature,
    world_to_ego,
)
from caps_rl.sim.scenarios import Scenario, ScenarioSpec

DT = 0.1  # [s]
REPLAN_EVERY = 2  # [steps] 5 Hz plans, as the drivers do
PLAN_TIMES = 0.2 * np.arange(1, 16)  # [s]


# -- frames -------------------------------------------------------------------------------------
def test_ego_frame_is_x_forward_y_right():
    # heading 0: world +y (down on screen) is the driver's right
    p = world_to_ego(np.array([[10.0, 3.0, 0.2, 5.0]]), 0.0, 0.0, 0.0)
    np.testing.assert_allclose(p[0], [10.0, 3.0, 0.2, 5.0])
    # facing world +y, world +x is on the driver's left (ego y < 0)
    p = world_to_ego(np.array([[1.0, 0.0]]), 0.0, 0.0, np.pi / 2)
    np.testing.assert_allclose(p[0], [0.0, -1.0], atol=1e-12)


def test_plan_to_world_inverts_world_to_ego():
    rng = np.random.default_rng(0)
    plan = rng.normal(size=(15, 4)) * [20.0, 3.0, 0.3, 5.0]
    for x, y, h in rng.normal(size=(10, 3)) * [100.0, 100.0, 3.0]:
        back = world_to_ego(plan_to_world(plan, x, y, h), x, y, h)
        np.testing.assert_allclose(back[:, :2], plan[:, :2], atol=1e-9)
        np.testing.assert_allclose(np.cos(back[:, 2] - plan[:, 2]), 1.0, atol=1e-12)
        np.testing.assert_allclose(back[:, 3], plan[:, 3])


def test_steering_for_curvature_matches_the_bicycle_relation():
    # highway-env: beta = arctan(tan(delta) / 2), heading rate = v sin(beta) / (L / 2)
    kappa = 1.0 / 9.0  # the intersection's right turn
    delta = steering_for_curvature(kappa)
    beta = np.arctan(0.5 * np.tan(delta))
    assert np.isclose(np.sin(beta) / 2.5, kappa)
    assert delta < STEER_MAX


def test_tracker_rejects_bad_plans():
    tr = Tracker()
    with pytest.raises(ValueError, match="plan_world"):
        tr.act(np.zeros((15, 3)), 0.0, 0.0, 0.0, 10.0)
    with pytest.raises(ValueError, match="non-finite"):
        tr.act(np.full((15, 4), np.nan), 0.0, 0.0, 0.0, 10.0)
    with pytest.raises(ValueError, match="accel_range"):
        Tracker(accel_range=(1.0, 4.0))


# -- closed loop on highway-env -----------------------------------------------------------------
def _empty_road(speed: float) -> Scenario:
    """A 4-lane highway scenario with every other road object removed; ego heading +x."""
    sc = Scenario(ScenarioSpec("cruise", 3))
    sc.road.vehicles[:] = [sc.ego]
    sc.road.objects.clear()
    sc.ego.speed = speed
    sc.ego.heading = 0.0
    return sc


def _drive(reference, duration_s: float, v0: float):
    """Track a time-parametrised world reference (t -> x, y, heading, speed) from the ego's start.

    Returns (max lateral error to the reference path [m], speed errors [m/s] per step, scenario,
    the ego's start position).
    """
    sc = _empty_road(v0)
    x0, y0 = sc.ego.position.copy()
    tr = Tracker(accel_range=sc.ACCEL_RANGE, steer_range=sc.STEER_RANGE)
    dense_t = np.linspace(0.0, duration_s + 3.0, 6000)
    path = np.stack(reference(dense_t)[:2], -1) + [x0, y0]
    lat_err, v_err = [], []
    plan = None
    for k in range(int(round(duration_s / DT))):
        t = k * DT
        if k % REPLAN_EVERY == 0:
            plan = np.stack(reference(t + PLAN_TIMES), -1)
            plan[:, 0] += x0
            plan[:, 1] += y0
        e = sc.ego
        accel, steer = tr.act(plan, e.position[0], e.position[1], e.heading, e.speed)
        assert ACCEL_RANGE[0] <= accel <= ACCEL_RANGE[1]
        assert sc.STEER_RANGE[0] <= steer <= sc.STEER_RANGE[1]
        sc.step(accel, steer)
        lat_err.append(np.min(np.hypot(*(path - sc.ego.position).T)))
        v_err.append(abs(sc.ego.speed - reference(np.array([t + DT]))[3][0]))
    assert not sc.ego.crashed
    return max(lat_err), np.array(v_err), sc, np.array([x0, y0])


def _const(v):
    return lambda t: v + 0.0 * np.asarray(t)


def test_follows_a_straight_plan():
    v = 25.0
    err, v_err, _, _ = _drive(lambda t: (v * t, 0 * t, 0 * t, _const(v)(t)), 8.0, v)
    assert err < 0.5
    assert v_err.max() < 0.3


@pytest.mark.parametrize("v, duration", [(25.0, 3.0), (30.0, 2.5)])
def test_follows_a_lane_change(v, duration):
    """4 m to the left (one highway lane), smooth cosine blend."""

    def ref(t, t0=1.0):
        t = np.asarray(t, dtype=float)
        u = np.clip((t - t0) / duration, 0.0, 1.0)
        y = -4.0 * (1.0 - np.cos(np.pi * u)) / 2.0
        dy = np.where(
            (t > t0) & (t < t0 + duration), -2.0 * np.pi / duration * np.sin(np.pi * u), 0.0
        )
        return v * t, y, np.arctan2(dy, v), _const(v)(t)

    err, v_err, sc, start = _drive(ref, 6.0, v)
    assert err < 0.5
    assert abs(sc.ego.position[1] - (start[1] - 4.0)) < 0.2  # settled on the next lane's centre
    assert abs(sc.ego.heading) < 0.02


@pytest.mark.parametrize("radius, v", [(60.0, 15.0), (12.0, 6.0), (150.0, 25.0)])
def test_follows_a_constant_curvature_arc(radius, v):
    def ref(t):
        th = v * np.asarray(t, dtype=float) / radius
        return radius * np.sin(th), radius * (1.0 - np.cos(th)), th, _const(v)(t)

    err, v_err, _, _ = _drive(ref, 6.0, v)
    assert err < 0.5
    assert v_err.max() < 0.3


def test_tracks_a_speed_profile():
    knots_t, knots_v = [0, 2, 5, 7, 10, 13], [25, 25, 10, 10, 20, 20]

    def speed(t):
        return np.interp(t, knots_t, knots_v)

    def ref(t):
        tt = np.linspace(0.0, 15.0, 3001)
        s = np.concatenate([[0.0], np.cumsum(speed(tt[1:]) * np.diff(tt))])
        x = np.interp(t, tt, s)
        return x, 0 * x, 0 * x, speed(t)

    err, v_err, _, _ = _drive(ref, 10.0, 25.0)
    assert err < 0.5
    assert v_err.max() < 0.5


def test_stops_without_reversing():
    v0 = 12.0

    def ref(t):  # brake at 4 m/s2 to a stop, then stand
        t = np.asarray(t, dtype=float)
        tt = np.minimum(t, v0 / 4.0)
        return v0 * tt - 2.0 * tt**2, 0 * t, 0 * t, np.maximum(v0 - 4.0 * t, 0.0)

    _, v_err, sc, _ = _drive(ref, 6.0, v0)
    assert sc.ego.speed == pytest.approx(0.0, abs=0.05)
    assert v_err.max() < 0.5
