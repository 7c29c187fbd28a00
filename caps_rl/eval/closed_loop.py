"""Closed-loop rollouts: one scenario with one driver -> ``EpisodeLog``; a suite -> metric rows.

``run_suite`` fans scenarios out to worker processes ('spawn': no inherited simulator state, the
same code path on every OS). Each worker builds its own driver once and resets it per episode, and
every ``Scenario`` is deterministic from its spec, so a row does not depend on which worker ran
it. A scenario that raises becomes an error row (DS 0, a failure) instead of ending the suite.
"""

from __future__ import annotations

import math
import os
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Any

import numpy as np

from caps_rl.eval.metrics import DT, EpisodeLog, episode_metrics, error_row
from caps_rl.eval.policies import Driver, make_driver, route_from
from caps_rl.stops import children_ignore_sigint
from caps_rl.threads import one_math_thread

TRAFFIC_RADIUS = 50.0  # [m] vehicles this close count as the ego's surrounding traffic (efficiency)
LATERAL_MARGIN = 0.2  # [m] extra lateral clearance for "in the ego's path" (TTC)
LANE_END_MARGIN = 5.0  # [m] an object counts on a lane piece this far past its ends
STEP_SLACK = 50  # [steps] run_episode gives up this far past the time limit if done never comes


# ----------------------------------------------------------------------------- per-step measurements


def _next_lane(scenario, lane_index):
    """The lane after ``lane_index`` along the route (highway-env's next-lane rule), or None."""
    try:
        nxt = scenario.road.network.next_lane(
            lane_index,
            route=route_from(scenario.route, lane_index),
            position=scenario.ego.position,
            np_random=scenario.road.np_random,
        )
    except (KeyError, IndexError, ValueError):
        return None
    return None if nxt == lane_index else nxt


def leader_ttc(scenario) -> float:
    """Time-to-collision [s] to the nearest object ahead in the ego's path, ``inf`` if none closes in.

    Objects count when, on the ego's lane (or past its end, on the next lane of the route), they are
    ahead and their body (its footprint projected on the lane axes) overlaps the ego's lateral
    corridor. TTC = bumper gap / closing speed along the lane; 0 once the bodies overlap.
    """
    ego = scenario.ego
    others = [o for o in scenario.others if o is not ego]
    if not others:
        return math.inf
    network = scenario.road.network
    lane = network.get_lane(ego.lane_index)
    s_e, lat_e = lane.local_coordinates(ego.position)
    v_e = ego.speed * math.cos(ego.heading - lane.heading_at(s_e))
    lanes = [(lane, 0.0)]
    nxt = _next_lane(scenario, ego.lane_index)
    if nxt is not None:
        lanes.append((network.get_lane(nxt), lane.length))

    # lane coordinates one object at a time: highway-env lanes take single points (a CircularLane
    # would silently misread an array); N is the handful of objects around the ego
    n = len(others)
    s_o, lat_o, lane_heading = np.full(n, np.nan), np.full(n, np.nan), np.zeros(n)
    for j, o in enumerate(others):
        for ln, offset in lanes:
            s, lat = ln.local_coordinates(o.position)
            if not -LANE_END_MARGIN <= s <= ln.length + LANE_END_MARGIN:
                continue  # not along this lane piece (a curved lane maps far points anywhere)
            s_o[j], lat_o[j], lane_heading[j] = s + offset, lat, ln.heading_at(s)
            break
    speed = np.array([getattr(o, "speed", 0.0) for o in others], dtype=np.float64)
    heading = np.array([getattr(o, "heading", 0.0) for o in others], dtype=np.float64)
    length = np.array([getattr(o, "LENGTH", 2.0) for o in others], dtype=np.float64)
    width = np.array([getattr(o, "WIDTH", 2.0) for o in others], dtype=np.float64)

    # the other body's extent along / across the lane, from its heading relative to the lane
    dh = heading - lane_heading
    lon_ext = 0.5 * (length * np.abs(np.cos(dh)) + width * np.abs(np.sin(dh)))
    lat_ext = 0.5 * (length * np.abs(np.sin(dh)) + width * np.abs(np.cos(dh)))
    with np.errstate(invalid="ignore"):
        in_path = (s_o > s_e) & (np.abs(lat_o - lat_e) < ego.WIDTH / 2 + lat_ext + LATERAL_MARGIN)
    if not np.any(in_path):
        return math.inf
    gap = s_o - s_e - ego.LENGTH / 2 - lon_ext
    closing = v_e - speed * np.cos(dh)
    ttc = np.full(n, math.inf)
    ttc[in_path & (gap <= 0)] = 0.0
    approaching = in_path & (gap > 0) & (closing > 1e-6)
    ttc[approaching] = gap[approaching] / closing[approaching]
    return float(ttc.min())


def traffic_speed(scenario, radius: float = TRAFFIC_RADIUS) -> float:
    """Mean speed [m/s] of the vehicles (not static objects) within ``radius`` of the ego; nan if none."""
    from highway_env.vehicle.kinematics import Vehicle

    ego = scenario.ego
    vehicles = [o for o in scenario.others if isinstance(o, Vehicle) and o is not ego]
    if not vehicles:
        return math.nan
    pos = np.array([v.position for v in vehicles], dtype=np.float64)
    near = np.hypot(*(pos - np.asarray(ego.position)).T) < radius
    if not np.any(near):
        return math.nan
    return float(np.mean(np.array([v.speed for v in vehicles])[near]))


# ----------------------------------------------------------------------------- one episode


def _make_scenario(spec):
    from caps_rl.sim.scenarios import Scenario

    return Scenario(spec)


def run_episode(
    spec,
    driver: Driver,
    scenario_factory: Callable[[Any], Any] = _make_scenario,
    max_steps: int | None = None,
    on_step: Callable[[Any], None] | None = None,
) -> EpisodeLog:
    """Drive ``spec`` with ``driver`` until the scenario says done; record the episode log.

    ``max_steps`` (default: the time limit plus STEP_SLACK steps) guards against a scenario that
    never ends: exceeding it raises RuntimeError. ``on_step(scenario)`` is called after reset and
    after every step (e.g. to render frames).
    """
    scenario = scenario_factory(spec)  # a Scenario is reset by its constructor, ready to run
    driver.reset(scenario)
    limit = (
        max_steps
        if max_steps is not None
        else int(math.ceil(scenario.time_limit_s / DT)) + STEP_SLACK
    )

    rec: dict[str, list] = {
        k: []
        for k in (
            "t",
            "x",
            "y",
            "heading",
            "speed",
            "progress_m",
            "offroad",
            "ttc",
            "traffic_speed",
        )
    }
    n_vehicle = n_static = 0
    prev = {"collided_vehicle": False, "collided_static": False}

    def record() -> dict:
        nonlocal n_vehicle, n_static
        ego = scenario.ego
        st = scenario.status()
        rec["t"].append(float(scenario.time_s))
        rec["x"].append(float(ego.position[0]))
        rec["y"].append(float(ego.position[1]))
        rec["heading"].append(float(ego.heading))
        rec["speed"].append(float(ego.speed))
        rec["progress_m"].append(float(scenario.progress_m()))
        rec["offroad"].append(bool(st["offroad"]))
        rec["ttc"].append(leader_ttc(scenario))
        rec["traffic_speed"].append(traffic_speed(scenario))
        # count collision events (rising edges), whether the flags latch or not
        n_vehicle += int(bool(st["collided_vehicle"]) and not prev["collided_vehicle"])
        n_static += int(bool(st["collided_static"]) and not prev["collided_static"])
        prev["collided_vehicle"] = bool(st["collided_vehicle"])
        prev["collided_static"] = bool(st["collided_static"])
        if on_step is not None:
            on_step(scenario)
        return st

    status = record()
    steps = 0
    while not status["done"]:
        if steps >= limit:
            raise RuntimeError(
                f"scenario {spec} not done after {steps} steps (time limit {scenario.time_limit_s} s)"
            )
        accel, steer = driver.act(scenario)
        if not (math.isfinite(accel) and math.isfinite(steer)):
            raise ValueError(
                f"driver {driver.name!r} returned a non-finite action ({accel}, {steer})"
            )
        scenario.step(float(accel), float(steer))
        steps += 1
        status = record()

    arr = {k: np.asarray(v) for k, v in rec.items()}
    heading = arr["heading"]
    # realised accel / yaw rate: backward differences, the first state repeats the first step's
    accel = np.diff(arr["speed"], prepend=arr["speed"][:1]) / DT
    yaw_rate = np.diff(np.unwrap(heading), prepend=heading[:1]) / DT
    if len(accel) > 1:
        accel[0], yaw_rate[0] = accel[1], yaw_rate[1]
    return EpisodeLog(
        t=arr["t"],
        x=arr["x"],
        y=arr["y"],
        heading=heading,
        speed=arr["speed"],
        accel=accel,
        yaw_rate=yaw_rate,
        progress_m=arr["progress_m"],
        offroad=arr["offroad"],
        ttc=arr["ttc"],
        traffic_speed=arr["traffic_speed"],
        n_vehicle_collisions=n_vehicle,
        n_static_collisions=n_static,
        route_length_m=float(scenario.route_length_m),
        time_limit_s=float(scenario.time_limit_s),
        completed=bool(status["completed"]),
        timeout=bool(status["timeout"]),
        family=spec.family,
        seed=int(spec.seed),
        policy=getattr(driver, "name", type(driver).__name__),
    )


# ----------------------------------------------------------------------------- a suite

_WORKER: dict[str, Any] = {}


def _build_driver(policy: str | Callable[[], Driver], driver_kwargs: dict | None) -> Driver:
    if isinstance(policy, str):
        return make_driver(policy, **(driver_kwargs or {}))
    return policy(**(driver_kwargs or {}))


def _policy_name(policy) -> str:
    return (
        policy
        if isinstance(policy, str)
        else getattr(policy, "name", getattr(policy, "__name__", "driver"))
    )


def render_frame(scenario) -> np.ndarray | None:
    """RGB frame of the scenario (highway-env's offscreen viewer); None if rendering is unavailable.

    Rendering only draws: it does not touch the simulation state, so a recorded run scores the same.
    """
    env = scenario.env
    if getattr(env, "render_mode", None) != "rgb_array":
        env.render_mode = "rgb_array"
    return env.render()


VIDEO_EVERY = 2  # [control steps] a frame every 0.2 s (5 fps)


def save_gif(frames: Sequence[np.ndarray], path: str, fps: float = 1.0 / (VIDEO_EVERY * DT)) -> str:
    """Write frames as an animated GIF (Pillow, a matplotlib dependency)."""
    from PIL import Image

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


def evaluate_spec(
    spec,
    policy,
    driver_kwargs: dict | None = None,
    video_dir: str | None = None,
    scenario_factory: Callable[[Any], Any] | None = None,
) -> dict:
    """One scenario -> its metric row; any exception becomes an error row.

    The driver is built once per process (cached) and reset per episode. With ``video_dir``, a
    failed scenario (no success) leaves ``<family>_<seed>_<policy>.gif`` there (row key ``video``).
    """
    key = (_policy_name(policy), repr(sorted((driver_kwargs or {}).items())))
    frames: list[np.ndarray] = []
    counter = {"n": 0}

    def grab(scenario) -> None:
        if counter["n"] % VIDEO_EVERY == 0:
            frame = render_frame(scenario)
            if frame is not None:
                frames.append(frame)
        counter["n"] += 1

    try:
        if _WORKER.get("key") != key:
            _WORKER["driver"] = _build_driver(policy, driver_kwargs)
            _WORKER["key"] = key
        log = run_episode(
            spec,
            _WORKER["driver"],
            scenario_factory=scenario_factory or _make_scenario,
            on_step=grab if video_dir else None,
        )
        row = episode_metrics(log)
    except Exception as exc:  # noqa: BLE001 - recorded, not swallowed: the row carries it
        _WORKER.pop("key", None)  # rebuild the driver next time, its state may be broken
        row = error_row(
            spec.family, spec.seed, _policy_name(policy), f"{type(exc).__name__}: {exc}"
        )
        row["traceback"] = traceback.format_exc(limit=-6)
    if video_dir and frames and not row.get("success", False):
        name = f"{spec.family}_{spec.seed}_{_policy_name(policy)}.gif"
        try:
            row["video"] = save_gif(frames, os.path.join(video_dir, name))
        except Exception as exc:  # noqa: BLE001 - a video is a bonus; the score stands
            row["video_error"] = f"{type(exc).__name__}: {exc}"
    return row


def run_suite(
    specs: Sequence,
    policy: str | Callable[..., Driver],
    workers: int = 1,
    progress: bool = True,
    driver_kwargs: dict | None = None,
    video_dir: str | None = None,
    scenario_factory: Callable[[Any], Any] | None = None,
) -> list[dict]:
    """Run every spec closed loop; rows in the order of ``specs``.

    ``policy`` is a registry name (``make_driver``) or a picklable driver factory. ``workers`` <= 1
    runs in this process; more uses that many 'spawn' worker processes. A scenario that raises, or
    a worker that dies, gives an error row for that scenario. ``video_dir``: GIFs of failures.
    ``scenario_factory(spec)`` replaces ``Scenario`` (tests; must be picklable with workers > 1).
    """
    from tqdm import tqdm

    specs = list(specs)
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    _build_driver(policy, driver_kwargs)  # fail fast (bad name / kwargs) before any rollout
    name = _policy_name(policy)
    rows: list[dict | None] = [None] * len(specs)
    bar = tqdm(
        total=len(specs), desc=f"eval {name}", unit="scn", disable=not progress, dynamic_ncols=True
    )
    try:
        if workers <= 1 or len(specs) <= 1:
            for i, spec in enumerate(specs):
                rows[i] = evaluate_spec(spec, policy, driver_kwargs, video_dir, scenario_factory)
                bar.update(1)
        else:
            ctx = get_context("spawn")
            pool = ProcessPoolExecutor(
                max_workers=min(workers, len(specs)), mp_context=ctx, initializer=one_math_thread
            )
            try:
                with children_ignore_sigint():  # the workers start on submit
                    futures = {
                        pool.submit(
                            evaluate_spec, spec, policy, driver_kwargs, video_dir, scenario_factory
                        ): i
                        for i, spec in enumerate(specs)
                    }
                for fut in as_completed(futures):
                    i = futures[fut]
                    try:
                        rows[i] = fut.result()
                    except BrokenProcessPool as exc:
                        rows[i] = error_row(
                            specs[i].family, specs[i].seed, name, f"worker died: {exc}"
                        )
                    bar.update(1)
            except BaseException:  # a stop or a bug here: do not wait for the rest of the suite
                workers_now = list((pool._processes or {}).values())  # no public handle on them
                pool.shutdown(wait=False, cancel_futures=True)
                for proc in workers_now:  # a running scenario would finish first otherwise
                    proc.terminate()
                raise
            pool.shutdown()
    finally:
        bar.close()
    return rows  # type: ignore[return-value]
