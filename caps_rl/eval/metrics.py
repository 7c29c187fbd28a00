"""Bench2Drive-style closed-loop metrics (docs/design.md, "Metrics") as pure functions of an ``EpisodeLog``.

Per scenario: route completion RC, infraction penalty IP, driving score DS = RC x IP, success,
completion time, min time-to-collision, comfort and efficiency. Per suite: the same aggregated
overall and per family (``aggregate``). Nothing here touches the simulator, so every rule is
unit-testable on hand-made logs.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from caps_rl.sim.contract import DT

# Infraction penalties (Bench2Drive / CARLA leaderboard coefficients)
PENALTY_VEHICLE_COLLISION = 0.60  # [-] per collision with another vehicle
PENALTY_STATIC_COLLISION = 0.65  # [-] per collision with a static object (obstacle, wreck)
PENALTY_TIMEOUT = 0.70  # [-] once, when the time limit ran out before the goal

# Comfort bounds (Bench2Drive, after nuPlan)
LON_ACCEL_MIN = -4.05  # [m/s2]
LON_ACCEL_MAX = 2.40  # [m/s2]
JERK_MAX = 4.13  # [m/s3] absolute longitudinal jerk
YAW_RATE_MAX = 0.95  # [rad/s] absolute
YAW_ACCEL_MAX = 1.93  # [rad/s2] absolute
# Signals are smoothed with a local quadratic (Savitzky-Golay) fit before differentiating, as nuPlan
# does: a raw 10 Hz finite difference turns a 0.5 m/s2 command step into 5 m/s3 of "jerk".
SMOOTH_WINDOW = 7  # [steps] 0.7 s at 10 Hz
SMOOTH_ORDER = 2  # [-]

TTC_CAP = 10.0  # [s] min TTC is reported capped (no closing leader = TTC_CAP), so means stay finite
MIN_MOVED_M = (
    1.0  # [m] below this total distance the off-road share is measured in time, not distance
)
COMPLETION_EPS = 1e-9  # [s] tolerance on "completed within the time limit"


@dataclass
class EpisodeLog:
    """Everything a closed-loop episode leaves behind, one entry per recorded state.

    Arrays have length N (N = control steps + 1: the initial state, then the state after each
    0.1 s step). ``accel`` and ``yaw_rate`` are the realised ones (finite differences of speed and
    heading); ``ttc`` is the time-to-collision to the leader in the ego's lane at that state
    (``inf`` when there is none or it is not closing in); ``traffic_speed`` the mean speed of the
    moving vehicles around the ego (``nan`` when there are none).
    """

    t: np.ndarray  # [s]
    x: np.ndarray  # [m] world
    y: np.ndarray  # [m] world
    heading: np.ndarray  # [rad]
    speed: np.ndarray  # [m/s]
    accel: np.ndarray  # [m/s2]
    yaw_rate: np.ndarray  # [rad/s]
    progress_m: np.ndarray  # [m] arc length along the route
    offroad: np.ndarray  # bool
    ttc: np.ndarray  # [s]
    n_vehicle_collisions: int = 0
    n_static_collisions: int = 0
    route_length_m: float = 1.0  # [m]
    time_limit_s: float = 20.0  # [s]
    completed: bool = False
    timeout: bool = False
    traffic_speed: np.ndarray | None = None  # [m/s]
    dt: float = DT  # [s]
    family: str = ""
    seed: int = -1
    policy: str = ""
    extra: dict = field(default_factory=dict)  # free-form per-episode info (not a metric input)

    _ARRAYS = (
        "t",
        "x",
        "y",
        "heading",
        "speed",
        "accel",
        "yaw_rate",
        "progress_m",
        "offroad",
        "ttc",
    )

    def __post_init__(self) -> None:
        for name in self._ARRAYS:
            setattr(self, name, np.asarray(getattr(self, name)))
        self.offroad = self.offroad.astype(bool)
        n = len(self.t)
        if n == 0:
            raise ValueError("EpisodeLog needs at least one recorded state (t is empty)")
        for name in self._ARRAYS:
            if getattr(self, name).shape != (n,):
                raise ValueError(
                    f"EpisodeLog.{name} has shape {getattr(self, name).shape}, expected ({n},)"
                )
        if self.traffic_speed is not None:
            self.traffic_speed = np.asarray(self.traffic_speed, dtype=np.float64)
            if self.traffic_speed.shape != (n,):
                raise ValueError(
                    f"EpisodeLog.traffic_speed has shape {self.traffic_speed.shape}, expected ({n},)"
                )
        if self.route_length_m <= 0:
            raise ValueError(f"EpisodeLog.route_length_m must be > 0, got {self.route_length_m}")
        if self.n_vehicle_collisions < 0 or self.n_static_collisions < 0:
            raise ValueError("EpisodeLog collision counts must be >= 0")

    @property
    def duration_s(self) -> float:
        """Time driven [s] (last recorded state minus first)."""
        return float(self.t[-1] - self.t[0])

    def to_dict(self) -> dict:
        """JSON-friendly dict (arrays as lists), e.g. for saving failure traces."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.tolist() if isinstance(v, np.ndarray) else v
        return out


# ----------------------------------------------------------------------------- per episode


def route_completion(log: EpisodeLog) -> float:
    """RC in [0, 1]: the furthest point reached along the route over its length (1 when completed)."""
    if log.completed:
        return 1.0
    return float(np.clip(np.max(log.progress_m) / log.route_length_m, 0.0, 1.0))


def offroad_fraction(log: EpisodeLog) -> float:
    """Share of the driven distance spent off the road (share of time if the ego barely moved).

    A step counts as off-road when the state it ends in is off-road.
    """
    if len(log.t) < 2:
        return float(log.offroad[0])
    step_m = np.hypot(np.diff(log.x), np.diff(log.y))
    off = log.offroad[1:]
    total = float(step_m.sum())
    if total < MIN_MOVED_M:
        return float(off.mean())
    return float(np.clip(step_m[off].sum() / total, 0.0, 1.0))


def infraction_penalty(log: EpisodeLog) -> float:
    """IP = 0.60^vehicle collisions x 0.65^static collisions x (1 - off-road share) x 0.70 on timeout."""
    ip = PENALTY_VEHICLE_COLLISION**log.n_vehicle_collisions
    ip *= PENALTY_STATIC_COLLISION**log.n_static_collisions
    ip *= 1.0 - offroad_fraction(log)
    if log.timeout:
        ip *= PENALTY_TIMEOUT
    return float(ip)


def driving_score(log: EpisodeLog) -> float:
    """DS = RC x IP, in [0, 1]."""
    return route_completion(log) * infraction_penalty(log)


def completion_time(log: EpisodeLog) -> float:
    """Time to reach the goal [s]; ``nan`` when the route was not completed."""
    return log.duration_s if log.completed else math.nan


def has_infraction(log: EpisodeLog) -> bool:
    """Any collision, any off-road state, or a timeout."""
    return bool(
        log.n_vehicle_collisions > 0
        or log.n_static_collisions > 0
        or np.any(log.offroad)
        or log.timeout
    )


def is_success(log: EpisodeLog) -> bool:
    """Route completed within the time limit with no infraction (collision, off-road, timeout)."""
    return bool(
        log.completed
        and log.duration_s <= log.time_limit_s + COMPLETION_EPS
        and not has_infraction(log)
    )


def min_ttc(log: EpisodeLog) -> float:
    """Smallest time-to-collision to the lane leader over the episode [s], capped at TTC_CAP."""
    ttc = np.asarray(log.ttc, dtype=np.float64)
    ttc = ttc[~np.isnan(ttc)]
    if ttc.size == 0:
        return TTC_CAP
    return float(np.clip(ttc.min(), 0.0, TTC_CAP))


def _savgol(values: np.ndarray, dt: float, window: int = SMOOTH_WINDOW, order: int = SMOOTH_ORDER):
    """(smoothed values, first derivative) by a local polynomial fit on each sliding window.

    Vectorised: one least-squares solve for the window shape, applied to every window; windows are
    shifted inwards at the ends (no padding artefacts).
    """
    v = np.asarray(values, dtype=np.float64)
    n = v.size
    w = min(window, n)
    if w < order + 2:  # too short to fit: plain finite differences
        deriv = np.gradient(v, dt) if n > 1 else np.zeros_like(v)
        return v.copy(), deriv
    u = np.arange(w, dtype=np.float64)
    vander = np.vander(u, order + 1, increasing=True)  # [w, order+1]
    solve = np.linalg.pinv(vander)  # [order+1, w]
    start = np.clip(np.arange(n) - w // 2, 0, n - w)
    windows = np.lib.stride_tricks.sliding_window_view(v, w)[start]  # [n, w]
    coef = windows @ solve.T  # [n, order+1]
    pos = (np.arange(n) - start).astype(np.float64)[
        :, None
    ]  # position of each sample in its window
    powers = np.arange(order + 1)
    smooth = np.sum(coef * pos**powers, axis=1)
    dcoef = coef[:, 1:] * powers[1:]
    deriv = np.sum(dcoef * pos ** (powers[1:] - 1), axis=1) / dt
    return smooth, deriv


def comfort_signals(log: EpisodeLog) -> dict[str, np.ndarray]:
    """Smoothed longitudinal accel, jerk, yaw rate and yaw accel per state."""
    accel, jerk = _savgol(log.accel, log.dt)
    yaw_rate, yaw_accel = _savgol(log.yaw_rate, log.dt)
    return {"accel": accel, "jerk": jerk, "yaw_rate": yaw_rate, "yaw_accel": yaw_accel}


def comfort(log: EpisodeLog) -> tuple[float, bool]:
    """(share of states inside all Bench2Drive comfort bounds, comfortable = every state inside)."""
    s = comfort_signals(log)
    ok = (
        (s["accel"] >= LON_ACCEL_MIN)
        & (s["accel"] <= LON_ACCEL_MAX)
        & (np.abs(s["jerk"]) <= JERK_MAX)
        & (np.abs(s["yaw_rate"]) <= YAW_RATE_MAX)
        & (np.abs(s["yaw_accel"]) <= YAW_ACCEL_MAX)
    )
    return float(ok.mean()), bool(ok.all())


def efficiency(log: EpisodeLog) -> float:
    """Mean ego speed over mean surrounding-traffic speed, on states with moving traffic; nan if none."""
    if log.traffic_speed is None:
        return math.nan
    valid = np.isfinite(log.traffic_speed) & (log.traffic_speed > 0.1)
    if not np.any(valid):
        return math.nan
    return float(np.mean(log.speed[valid]) / np.mean(log.traffic_speed[valid]))


def episode_metrics(log: EpisodeLog) -> dict:
    """One scenario's row: identity, every metric and the raw infraction counts (JSON-friendly)."""
    comfort_frac, comfortable = comfort(log)
    return {
        "family": log.family,
        "seed": int(log.seed),
        "policy": log.policy,
        "status": "ok",
        "ds": driving_score(log),
        "rc": route_completion(log),
        "ip": infraction_penalty(log),
        "success": is_success(log),
        "completed": bool(log.completed),
        "timeout": bool(log.timeout),
        "vehicle_collisions": int(log.n_vehicle_collisions),
        "static_collisions": int(log.n_static_collisions),
        "offroad": bool(np.any(log.offroad)),
        "offroad_fraction": offroad_fraction(log),
        "completion_time_s": completion_time(log),
        "duration_s": log.duration_s,
        "time_limit_s": float(log.time_limit_s),
        "route_length_m": float(log.route_length_m),
        "min_ttc_s": min_ttc(log),
        "comfort_fraction": comfort_frac,
        "comfortable": comfortable,
        "efficiency": efficiency(log),
        "steps": len(log.t) - 1,
    }


# the discrete outcome of a row: what two runs of one scenario must agree on, whatever the float
# rounding of the planner (a batched matrix product is not bit-equal to a batch of one)
OUTCOME_KEYS = (
    "status",
    "success",
    "completed",
    "timeout",
    "vehicle_collisions",
    "static_collisions",
    "offroad",
    "steps",
)


def error_row(family: str, seed: int, policy: str, error: str) -> dict:
    """Row for a scenario that raised: it scores DS 0 and is a failure, and carries the message."""
    return {
        "family": family,
        "seed": int(seed),
        "policy": policy,
        "status": "error",
        "error": error,
    }


# ----------------------------------------------------------------------------- per suite

SUMMARY_FIELDS = (
    "n",
    "errors",
    "ds",
    "sr",
    "rc",
    "collisions",
    "vehicle_collisions",
    "static_collisions",
    "offroad",
    "timeouts",
    "completion_time_s",
    "min_ttc_s",
    "comfort",
    "comfort_fraction",
    "efficiency",
)


def _nanmean(values: Sequence[float]) -> float:
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    return float(arr.mean()) if arr.size else math.nan


def summarize(rows: Sequence[Mapping]) -> dict:
    """Suite scores of a set of scenario rows.

    ``ds`` = mean DS x 100, ``sr`` = success rate %, ``rc`` = mean RC %; errored scenarios count
    with DS 0, RC 0 and as failures (a crashing policy must not look good) and are counted in
    ``errors``. Counts: ``collisions`` (vehicle + static events), ``offroad`` and ``timeouts``
    (episodes). Means over episodes that have the value: completion time (completed ones), min TTC
    (capped at TTC_CAP), ``comfort`` (% comfortable episodes), comfort fraction, efficiency.
    """
    ok = [r for r in rows if r.get("status") == "ok"]
    n = len(rows)
    out = {"n": n, "errors": n - len(ok)}
    if n == 0:
        out.update({k: math.nan for k in SUMMARY_FIELDS if k not in out})
        return out
    out["ds"] = 100.0 * sum(r["ds"] for r in ok) / n
    out["sr"] = 100.0 * sum(bool(r["success"]) for r in ok) / n
    out["rc"] = 100.0 * sum(r["rc"] for r in ok) / n
    out["vehicle_collisions"] = int(sum(r["vehicle_collisions"] for r in ok))
    out["static_collisions"] = int(sum(r["static_collisions"] for r in ok))
    out["collisions"] = out["vehicle_collisions"] + out["static_collisions"]
    out["offroad"] = int(sum(bool(r["offroad"]) for r in ok))
    out["timeouts"] = int(sum(bool(r["timeout"]) for r in ok))
    out["completion_time_s"] = _nanmean([r["completion_time_s"] for r in ok])
    out["min_ttc_s"] = _nanmean([r["min_ttc_s"] for r in ok])
    out["comfort"] = 100.0 * sum(bool(r["comfortable"]) for r in ok) / len(ok) if ok else math.nan
    out["comfort_fraction"] = _nanmean([r["comfort_fraction"] for r in ok])
    out["efficiency"] = _nanmean([r["efficiency"] for r in ok])
    return {k: out[k] for k in SUMMARY_FIELDS}


def aggregate(rows: Iterable[Mapping], family_order: Sequence[str] | None = None) -> dict:
    """``{"overall": summary, "families": {family: summary}}`` over scenario rows.

    Families appear in ``family_order`` (those present), then any others in order of appearance.
    """
    rows = list(rows)
    by_family: dict[str, list[Mapping]] = {}
    for r in rows:
        by_family.setdefault(r["family"], []).append(r)
    order = [f for f in (family_order or ()) if f in by_family]
    order += [f for f in by_family if f not in order]
    return {
        "overall": summarize(rows),
        "families": {f: summarize(by_family[f]) for f in order},
    }
