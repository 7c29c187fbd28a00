"""Ego-frame transforms and the one tracker that executes any plan (expert's or learned).

Frames follow highway-env: world y points down on screen, headings turn from +x towards +y, so in
the ego frame (ego at the origin, heading +x) **+y is to the driver's right**. A plan is ``[T, 4]``:
x, y, heading, speed at 0.2 s steps (t = 0.2 .. 3.0 s).

The tracker is pure pursuit on the plan polyline (speed-dependent lookahead) plus a speed PID with
feed-forward from the plan's acceleration, solved through the kinematic bicycle relation that
highway-env's ``Vehicle.step`` integrates:

    beta = arctan(1/2 tan(steering));  heading rate = v sin(beta) / (L / 2);  velocity along heading + beta
"""

from __future__ import annotations

import numpy as np

from caps_rl.sim.contract import DT

PLAN_DT = 0.2  # [s] spacing of plan waypoints
ACCEL_RANGE = (-8.0, 4.0)  # [m/s2] matches Scenario.ACCEL_RANGE
STEER_MAX = (
    0.6  # [rad] matches Scenario.STEER_RANGE (pi/4 is violent; the 9 m right turn needs 0.52)
)
VEHICLE_LENGTH = 5.0  # [m] highway_env Vehicle.LENGTH

LOOKAHEAD_TIME = 0.45  # [s] lookahead distance grows with speed
LOOKAHEAD_MIN = 4.0  # [m]
LOOKAHEAD_MAX = 20.0  # [m]
PATH_EXTENSION = 60.0  # [m] the plan polyline is extended along its end headings
KP_SPEED = 2.0  # [1/s] speed error -> acceleration
KI_SPEED = 0.1  # [1/s2]
KD_SPEED = 0.0  # [-]
INTEGRAL_MAX = 2.0  # [m] anti wind-up bound of the integrated speed error


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def world_to_ego(traj_world: np.ndarray, x: float, y: float, heading: float) -> np.ndarray:
    """World ``[..., >=2]`` (x, y[, heading[, speed ...]]) -> ego frame of the pose (x, y, heading)."""
    traj = np.asarray(traj_world, dtype=np.float64)
    out = traj.copy()
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = traj[..., 0] - x, traj[..., 1] - y
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    if traj.shape[-1] > 2:
        out[..., 2] = wrap_angle(traj[..., 2] - heading)
    return out


def plan_to_world(plan_ego: np.ndarray, x: float, y: float, heading: float) -> np.ndarray:
    """Ego-frame ``[..., >=2]`` (x, y[, heading[, speed ...]]) -> world; inverse of world_to_ego."""
    plan = np.asarray(plan_ego, dtype=np.float64)
    out = plan.copy()
    c, s = np.cos(heading), np.sin(heading)
    out[..., 0] = x + c * plan[..., 0] - s * plan[..., 1]
    out[..., 1] = y + s * plan[..., 0] + c * plan[..., 1]
    if plan.shape[-1] > 2:
        out[..., 2] = wrap_angle(plan[..., 2] + heading)
    return out


def steering_for_curvature(curvature: np.ndarray | float, length: float = VEHICLE_LENGTH):
    """Steering angle whose steady-state path curvature is ``curvature`` [1/m] (highway-env bicycle)."""
    sin_beta = np.clip(np.asarray(curvature) * length / 2, -1.0, 1.0)
    return np.arctan(2 * np.tan(np.arcsin(sin_beta)))


def _path_polyline(plan_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plan points with straight extensions before/after, duplicates dropped -> (points [K,2], arc [K])."""
    pts = plan_world[:, :2]
    h0, h1 = plan_world[0, 2], plan_world[-1, 2]
    back = pts[0] - PATH_EXTENSION * np.array([np.cos(h0), np.sin(h0)])
    ahead = pts[-1] + PATH_EXTENSION * np.array([np.cos(h1), np.sin(h1)])
    pts = np.vstack([back, pts, ahead])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-3])
    pts = pts[keep]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    return pts, arc


def project_on_polyline(points: np.ndarray, arc: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """Arc length and signed lateral offset (+ right of the path) of ``xy`` on a polyline."""
    a, b = points[:-1], points[1:]
    ab = b - a
    seg_len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / seg_len2, 0.0, 1.0)
    foot = a + t[:, None] * ab
    d2 = np.sum((xy - foot) ** 2, axis=1)
    i = int(np.argmin(d2))
    seg_len = np.sqrt(seg_len2[i])
    cross = (ab[i, 0] * (xy[1] - a[i, 1]) - ab[i, 1] * (xy[0] - a[i, 0])) / seg_len
    return float(arc[i] + t[i] * seg_len), float(cross)


def interpolate_polyline(points: np.ndarray, arc: np.ndarray, s: float) -> np.ndarray:
    """World point at arc length ``s`` (clamped to the polyline)."""
    s = float(np.clip(s, arc[0], arc[-1]))
    return np.array([np.interp(s, arc, points[:, 0]), np.interp(s, arc, points[:, 1])])


class Tracker:
    """Pure pursuit + speed PID that turns a world-frame plan into (accel [m/s2], steer [rad]).

    The speed reference is the plan's speed profile in time since the plan was received (a plan that
    differs from the previous call's restarts the clock); steering is pure pursuit on the plan path.
    """

    def __init__(
        self,
        accel_range: tuple[float, float] = ACCEL_RANGE,
        steer_range: tuple[float, float] = (-STEER_MAX, STEER_MAX),
        length: float = VEHICLE_LENGTH,
        dt: float = DT,
        plan_dt: float = PLAN_DT,
    ) -> None:
        if accel_range[0] >= 0 or accel_range[1] <= 0:
            raise ValueError(f"accel_range must straddle 0, got {accel_range}")
        if steer_range[0] >= 0 or steer_range[1] <= 0:
            raise ValueError(f"steer_range must straddle 0, got {steer_range}")
        self.accel_range = (float(accel_range[0]), float(accel_range[1]))
        self.steer_range = (float(steer_range[0]), float(steer_range[1]))
        self.length = float(length)
        self.dt = float(dt)
        self.plan_dt = float(plan_dt)
        self.reset()

    def reset(self) -> None:
        """Forget the current plan and the PID state (call at every episode start)."""
        self._plan: np.ndarray | None = None
        self._t = 0.0  # [s] time since the current plan arrived
        self._v0 = 0.0  # [m/s] ego speed when the plan arrived
        self._integral = 0.0  # [m]
        self._prev_err = 0.0  # [m/s]
        self.last_lookahead_point: np.ndarray | None = None
        self._path: tuple[np.ndarray, np.ndarray] | None = None

    def _speed_ref(self, t: float) -> float:
        speeds = self._plan[:, 3]
        times = self.plan_dt * np.arange(len(speeds) + 1)
        return float(np.interp(t, times, np.concatenate([[self._v0], speeds])))

    def act(
        self, plan_world: np.ndarray, x: float, y: float, heading: float, speed: float
    ) -> tuple[float, float]:
        """(accel, steer) for the next control step, clamped to the configured ranges."""
        plan = np.asarray(plan_world, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] < 4 or plan.shape[0] < 1:
            raise ValueError(f"plan_world must be [T, 4] (x, y, heading, speed), got {plan.shape}")
        if not np.all(np.isfinite(plan)):
            raise ValueError("plan_world contains non-finite values")
        if (
            self._plan is None
            or plan.shape != self._plan.shape
            or not np.array_equal(plan, self._plan)
        ):
            self._plan = plan.copy()
            self._t = 0.0
            self._v0 = float(speed)
            self._path = _path_polyline(plan)
        else:
            self._t += self.dt

        # 1. speed: feed-forward along the profile + PID on the error at the current time
        v_now, v_next = self._speed_ref(self._t), self._speed_ref(self._t + self.dt)
        a_ff = (v_next - v_now) / self.dt
        err = v_now - speed
        self._integral = float(np.clip(self._integral + err * self.dt, -INTEGRAL_MAX, INTEGRAL_MAX))
        a_cmd = (
            a_ff
            + KP_SPEED * err
            + KI_SPEED * self._integral
            + KD_SPEED * (err - self._prev_err) / self.dt
        )
        self._prev_err = err
        if v_next >= 0.0:
            a_cmd = max(a_cmd, -max(speed, 0.0) / self.dt)  # never reverse when the plan does not
        accel = float(np.clip(a_cmd, *self.accel_range))

        # 2. steering: pure pursuit on the plan path through the bicycle relation
        points, arc = self._path
        pos = np.array([x, y], dtype=np.float64)
        s, _ = project_on_polyline(points, arc, pos)
        lookahead = float(
            np.clip(LOOKAHEAD_TIME * abs(speed) + LOOKAHEAD_MIN, LOOKAHEAD_MIN, LOOKAHEAD_MAX)
        )
        target = interpolate_polyline(points, arc, s + lookahead)
        self.last_lookahead_point = target
        d = target - pos
        dist = max(float(np.hypot(*d)), 1e-3)
        alpha = float(wrap_angle(np.arctan2(d[1], d[0]) - heading))
        # circle tangent to the velocity (heading + beta) through the target: tan(beta) = L sin(a) / (d + L cos(a))
        tan_beta = self.length * np.sin(alpha) / max(dist + self.length * np.cos(alpha), 1e-3)
        steer = float(np.arctan(2.0 * tan_beta))
        if speed < 0:
            steer = -steer
        steer = float(np.clip(steer, *self.steer_range))
        return accel, steer
