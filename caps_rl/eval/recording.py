"""Recorded closed-loop episodes: what failure videos and the key-frame probe are made of.

``record_episode(spec, driver)`` drives one scenario exactly as ``run_episode`` does (recording
only reads the simulation, so the metric row is the row of an unrecorded run) and captures one
``Frame`` per replan (0.2 s) plus the final state:

- time, the ego's world pose and speed;
- the driver's plan (world frame) and, for the same state, the expert's plan: a shadow ``Expert``
  plans but never drives (the expert reads the scenario and draws no random numbers);
- the scene TensorDict of that state (``build_scene``; hindsight futures filled when the episode
  ends: what the stage I model encodes), and the expert's "critical" flag;
- the gap to the scenario's event actors (the stalled car, the wreck, the cutter ...) and whether
  the event has triggered (``caps_rl.sim.events``), for the probe's onset check;
- optionally highway-env's view of the ego (``render=True``): a larger window than highway-env's
  600 x 150 default, shifted along the ego's heading so that three quarters of it lie ahead.

``video_frames(recording, cluster_ids)`` draws on those views what a person needs to read a
failure: the learner's plan and the expert's plan, time, speed, the frame's cluster id (when a
stage I model labelled the scenes) and the infraction that ended the episode
(``describe_outcome``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from highway_env.vehicle.kinematics import Vehicle

from caps_rl.eval.metrics import EpisodeLog, episode_metrics
from caps_rl.eval.policies import ExpertDriver
from caps_rl.eval.rollout import EpisodeRun, make_scenario
from caps_rl.sim.control import plan_to_world, world_to_ego
from caps_rl.sim.expert import Expert
from caps_rl.sim.scene import SceneRecorder, build_scene, fill_hindsight

VIEW_WIDTH_PX, VIEW_HEIGHT_PX = 800, 320  # highway-env view of a video frame
VIEW_SCALING = 5.0  # [px/m]: 160 m x 64 m of road
VIEW_AHEAD = 0.25  # the ego sits this share of the view from its centre, against its heading
INFO_BAR_PX = 46  # text bar above the view
LEARNER_RGB = (200, 0, 160)  # magenta: the driver's (learner's) plan
EXPERT_RGB = (255, 140, 0)  # orange: the expert's plan for the same state
FAIL_RGB = (190, 0, 0)
TEXT_RGB = (20, 20, 20)
PLAN_WIDTH_PX = 3
REPLAN_EVERY = 2  # [control steps] a frame per replan (0.2 s), as the drivers replan


@dataclass
class Frame:
    """One captured state (at a replan, or the final state)."""

    t: float  # [s]
    step: int  # [control steps]
    pose: np.ndarray  # [3] world x, y, heading
    speed: float  # [m/s]
    learner_plan: np.ndarray | None  # [15, 4] world frame (None: the driver makes no plan)
    expert_plan: np.ndarray | None  # [15, 4] world frame (None: not asked for)
    critical: bool  # the expert's decision is critical (hard braking or leaving a blocked lane)
    event_triggered: bool  # some event of the scenario has started
    event_gap_m: float  # [m] bumper gap along the ego's heading to the nearest event actor ahead
    event_actors: np.ndarray | None = None  # [n, 2] world positions of the events' actors
    image: np.ndarray | None = None  # highway-env view, RGB uint8 [H, W, 3]
    origin: np.ndarray | None = None  # world position of the view's top-left pixel
    scaling: float = VIEW_SCALING  # [px/m] of the view
    final: bool = False  # the state the episode ended in (not a replan)


@dataclass
class EpisodeRecording:
    """A recorded episode: its log and metric row, its frames, the scenes at the replans."""

    spec: Any
    policy: str
    log: EpisodeLog
    row: dict
    frames: list[Frame]
    scenes: Any  # TensorDict [T] (one per replan frame, hindsight filled) or None
    outcome: str  # what ended the episode, in words (describe_outcome)
    events: list[dict] = field(default_factory=list)  # the scenario's event parameters

    @property
    def replan_frames(self) -> list[Frame]:
        """The frames at replans: frame k <-> scene k."""
        return [f for f in self.frames if not f.final]


# ----------------------------------------------------------------------------- events and outcome


def event_gap(scenario) -> float:
    """Bumper gap [m] along the ego's heading to the nearest actor of the scenario's events that
    is not behind the ego (inf when there is none)."""
    ego = scenario.ego
    fwd = np.array([math.cos(ego.heading), math.sin(ego.heading)])
    best = math.inf
    for e in getattr(scenario, "events", ()):
        for a in getattr(e, "actors", ()):
            lon = float((np.asarray(a.position) - np.asarray(ego.position)) @ fwd)
            gap = lon - 0.5 * (ego.LENGTH + getattr(a, "LENGTH", 2.0))
            if lon > 0 and gap < best:
                best = max(gap, 0.0)
    return best


def event_positions(scenario) -> np.ndarray:
    """World positions [n, 2] of the actors of the scenario's events."""
    pts = [
        np.asarray(a.position, dtype=np.float64)[:2]
        for e in getattr(scenario, "events", ())
        for a in getattr(e, "actors", ())
    ]
    return np.array(pts).reshape(-1, 2)


def _actor_name(scenario, agent_id: int) -> str:
    """A person's name for the road object with ``agent_id`` (what the ego collided with)."""
    obj = next((o for o in scenario.others if scenario.agent_id(o) == agent_id), None)
    if obj is None:
        return "an object"
    for e in getattr(scenario, "events", ()):
        if any(a is obj for a in getattr(e, "actors", ())):
            role = {
                "stalled_vehicle": "the stalled car",
                "accident": "the wreck",
                "hard_brake": "the braking lead",
                "cut_in": "the cutting-in car",
                "aggressive_merge": "the merging car",
            }.get(e.name, f"the {e.name} actor")
            return role
    return "a vehicle" if isinstance(obj, Vehicle) else "a static object"


def describe_outcome(scenario, row: dict) -> str:
    """What ended the episode: the first collision (with what, when), else a timeout, with the
    share driven off-road; 'route completed' for a success."""
    parts = []
    collisions = list(getattr(scenario, "collisions", ()))
    if collisions:
        t, aid, _kind = collisions[0]
        parts.append(f"collision with {_actor_name(scenario, aid)} at {t:.1f} s")
    elif row.get("timeout"):
        parts.append(
            f"timeout at {row.get('duration_s', 0.0):.1f} s ({row.get('rc', 0.0):.0%} of the route)"
        )
    if row.get("offroad"):
        parts.append(f"off-road {row.get('offroad_fraction', 0.0):.0%} of the way")
    if not parts:
        return "route completed" if row.get("completed") else "episode ended"
    return ", ".join(parts)


# ----------------------------------------------------------------------------- the view


def _configure_view(env) -> None:
    """A larger view than highway-env's default, before its viewer exists (then it is fixed)."""
    if getattr(env, "viewer", None) is None:
        env.config.update(
            screen_width=VIEW_WIDTH_PX,
            screen_height=VIEW_HEIGHT_PX,
            scaling=VIEW_SCALING,
            centering_position=[0.5 - VIEW_AHEAD, 0.5],
        )
    if getattr(env, "render_mode", None) != "rgb_array":
        env.render_mode = "rgb_array"


def render_view(scenario) -> tuple[np.ndarray | None, np.ndarray | None, float]:
    """highway-env's view of the ego, shifted along its heading; (image, world origin of its
    top-left pixel, px/m). Rendering only draws: it does not touch the simulation state."""
    env = scenario.env
    _configure_view(env)
    h = float(scenario.ego.heading)
    viewer = getattr(env, "viewer", None)
    if viewer is not None:  # keep more road ahead than behind whatever the ego's heading
        viewer.sim_surface.centering_position = [
            0.5 - VIEW_AHEAD * math.cos(h),
            0.5 - VIEW_AHEAD * math.sin(h),
        ]
    image = env.render()
    viewer = env.viewer
    surface = viewer.sim_surface
    if image is None:
        return None, None, float(surface.scaling)
    return np.asarray(image), np.array(surface.origin, dtype=np.float64), float(surface.scaling)


# ----------------------------------------------------------------------------- recording


class _Capture:
    """Wraps a driver: after every replan (the driver's plan for the state is fresh, the state not
    yet stepped) it captures a Frame, the scene and the shadow expert's plan."""

    def __init__(self, driver, *, render: bool, scenes: bool, expert: bool) -> None:
        self.driver = driver
        self.name = getattr(driver, "name", type(driver).__name__)
        self.render, self.want_scenes, self.want_expert = render, scenes, expert
        self.frames: list[Frame] = []
        self.scene_list: list = []
        self._step = 0
        self._expert = None
        self._recorder = None

    def reset(self, scenario) -> None:
        self.driver.reset(scenario)
        self.frames, self.scene_list, self._step = [], [], 0
        self._own_expert = isinstance(self.driver, ExpertDriver)
        if self.want_expert and not self._own_expert:
            self._expert = Expert()
        self._recorder = SceneRecorder() if self.want_scenes else None

    def _replans(self) -> bool:
        wants = getattr(self.driver, "wants_plan", None)
        return bool(wants()) if callable(wants) else self._step % REPLAN_EVERY == 0

    def act(self, scenario) -> tuple[float, float]:
        replan = self._replans()
        action = self.driver.act(scenario)
        if replan:
            self.capture(scenario)
        self._step += 1
        return action

    def capture(self, scenario, final: bool = False) -> None:
        ego = scenario.ego
        x, y, h = float(ego.position[0]), float(ego.position[1]), float(ego.heading)
        learner = getattr(self.driver, "plan_world", None)
        learner = None if learner is None else np.array(learner, dtype=np.float64)
        expert_world, critical, expert_ego = None, False, None
        if self._own_expert:
            expert_world = learner
            critical = bool(getattr(self.driver.expert.last_decision, "critical", False))
        elif self._expert is not None and not final:
            expert_ego = np.asarray(self._expert.plan(scenario), dtype=np.float64)
            expert_world = plan_to_world(expert_ego, x, y, h)
            critical = bool(getattr(self._expert.last_decision, "critical", False))
        triggered = any(getattr(e, "triggered", False) for e in getattr(scenario, "events", ()))
        frame = Frame(
            t=float(scenario.time_s),
            step=self._step,
            pose=np.array([x, y, h]),
            speed=float(ego.speed),
            learner_plan=learner,
            expert_plan=expert_world,
            critical=critical,
            event_triggered=triggered,
            event_gap_m=event_gap(scenario),
            event_actors=event_positions(scenario),
            final=final,
        )
        if self.render:
            frame.image, frame.origin, frame.scaling = render_view(scenario)
        self.frames.append(frame)
        if self._recorder is not None and not final:
            self._recorder.record(scenario)
            if expert_ego is None and expert_world is not None:
                expert_ego = world_to_ego(expert_world, x, y, h)
            meta = {"step": len(self.scene_list), "critical": critical}
            self.scene_list.append(build_scene(self._recorder, scenario, expert_ego, meta=meta))


def record_episode(
    spec,
    driver,
    *,
    render: bool = True,
    scenes: bool = True,
    expert: bool = True,
    scenario_factory: Callable[[Any], Any] | None = None,
) -> EpisodeRecording:
    """Drive ``spec`` with ``driver`` (as ``run_episode``) and record it (see module docstring).

    render: highway-env views for a video; scenes: scene TensorDicts (hindsight filled) for
    stage I; expert: the shadow expert's plan (and critical flag) at every frame.
    """
    cap = _Capture(driver, render=render, scenes=scenes, expert=expert)
    run = EpisodeRun(spec, scenario_factory or make_scenario)
    cap.reset(run.scenario)
    while not run.done:
        accel, steer = cap.act(run.scenario)
        run.step(accel, steer, cap.name)
    cap.capture(run.scenario, final=True)
    log = run.log(cap.name)
    row = episode_metrics(log)
    stacked = None
    if cap.scene_list:
        stacked = fill_hindsight(torch.stack(cap.scene_list))
    params = getattr(run.scenario, "event_params", None)
    return EpisodeRecording(
        spec=spec,
        policy=cap.name,
        log=log,
        row=row,
        frames=cap.frames,
        scenes=stacked,
        outcome=describe_outcome(run.scenario, row),
        events=params() if callable(params) else [],
    )


# ----------------------------------------------------------------------------- video frames

_FONTS: dict[int, Any] = {}


def _font(size: int):
    from PIL import ImageFont

    if size not in _FONTS:
        try:
            _FONTS[size] = ImageFont.load_default(size=size)
        except (TypeError, OSError):  # a Pillow without FreeType: the fixed bitmap font
            _FONTS[size] = ImageFont.load_default()
    return _FONTS[size]


def _plan_pixels(plan: np.ndarray, pose: np.ndarray, origin: np.ndarray, scaling: float):
    """Pixel points of a world plan, starting at the ego."""
    pts = np.vstack([pose[None, :2], np.asarray(plan)[:, :2]])
    px = (pts - origin[None, :]) * scaling
    return [(float(a), float(b)) for a, b in px]


def draw_frame(
    frame: Frame,
    header: str,
    outcome: str,
    cluster_id: int | None = None,
    failed: bool = True,
) -> np.ndarray:
    """One annotated video frame: the view with both plans drawn on it under a text bar."""
    from PIL import Image, ImageDraw

    view = Image.fromarray(np.asarray(frame.image, dtype=np.uint8)).convert("RGB")
    w, h = view.size
    canvas = Image.new("RGB", (w, h + INFO_BAR_PX), (255, 255, 255))
    canvas.paste(view, (0, INFO_BAR_PX))
    draw = ImageDraw.Draw(canvas)
    if frame.origin is not None:
        origin = frame.origin - np.array([0.0, INFO_BAR_PX / frame.scaling])
        for plan, rgb in ((frame.expert_plan, EXPERT_RGB), (frame.learner_plan, LEARNER_RGB)):
            if plan is None:
                continue
            pts = _plan_pixels(plan, frame.pose, origin, frame.scaling)
            draw.line(pts, fill=rgb, width=PLAN_WIDTH_PX, joint="curve")
            for px, py in pts[5::5]:  # a dot a second
                draw.ellipse((px - 3, py - 3, px + 3, py + 3), fill=rgb)
        ex, ey = (frame.pose[:2] - origin) * frame.scaling
        draw.text((ex - 9, ey - 22), "ego", fill=(255, 255, 255), font=_font(12))
    small, big = _font(13), _font(15)
    cluster = "-" if cluster_id is None else str(int(cluster_id))
    line1 = f"{header}   t {frame.t:4.1f} s   {frame.speed:4.1f} m/s   cluster {cluster}"
    draw.text((6, 3), line1, fill=TEXT_RGB, font=big)
    ended = ("ENDED: " if frame.final else "ends: ") + outcome
    draw.text((6, 24), ended, fill=FAIL_RGB if failed else (0, 120, 0), font=small)
    # legend, right-aligned on the second line
    x = w - 6
    for label, rgb in (("expert plan", EXPERT_RGB), ("learner plan", LEARNER_RGB)):
        tw = draw.textlength(label, font=small)
        x -= tw
        draw.text((x, 24), label, fill=TEXT_RGB, font=small)
        x -= 22
        draw.line([(x, 32), (x + 16, 32)], fill=rgb, width=PLAN_WIDTH_PX)
        x -= 14
    return np.asarray(canvas)


def video_frames(rec: EpisodeRecording, cluster_ids: Sequence[int] | None = None) -> list:
    """Annotated frames of a recording made with ``render=True`` (see ``draw_frame``).

    cluster_ids: one per replan frame (stage I labels of ``rec.scenes``); the final frame shows
    the last one.
    """
    header = f"{rec.spec.family} seed {rec.spec.seed}  {rec.policy}"
    failed = not rec.row.get("success", False)
    out, k = [], 0
    for f in rec.frames:
        if f.image is None:
            continue
        cid = None
        if cluster_ids is not None and len(cluster_ids):
            cid = cluster_ids[min(k, len(cluster_ids) - 1)]
        out.append(draw_frame(f, header, rec.outcome, cid, failed))
        k += 0 if f.final else 1
    if out:  # hold the final state a second so that the end can be read
        out.extend([out[-1]] * 4)
    return out


__all__ = [
    "EpisodeRecording",
    "Frame",
    "describe_outcome",
    "draw_frame",
    "event_gap",
    "record_episode",
    "render_view",
    "video_frames",
]
