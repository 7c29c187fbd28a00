"""What the learner sees: the truth (`privileged`) or a camera-like detector and tracker (`noisy`).

The scene builder (`caps_rl.sim.scene`) turns a `SceneRecorder`'s history into tensors. Under
`perception=privileged` the recorder holds the simulator's truth. Under `perception=noisy` a
`PerceptionRecorder` sits between the truth and that builder: every frame (one per replan, 0.2 s)
the truth of the road objects goes through `NoisyPerception.detect` (latency, range, occlusion,
missed detections, position / heading / speed / size errors, false positives, track ids that can
switch), and the recorder's history, so `agents_past` over its 11 frames, is built from these
detections keyed by **track id**, not from the truth. The ego's own state (odometry), the map and
the route stay exact: only the other agents are perceived. The expert always plans on the truth,
so its labels (`expert_plan`) are privileged whatever the learner sees.

Hindsight futures (stage I input) stay true. Each noisy scene carries, under `HINDSIGHT_KEY`, the
privileged selection of agents (the truth the futures are taken from) and the true id of the object
each track slot is at the sample's time; `scene.fill_hindsight` fills `agents_future` of a track
slot with that object's true future (false positives: none), and the collector drops the key before
the buffer. Why truth: a driving log's futures are its offline annotations (nuScenes, nuPlan: human
or auto-labelled with full hindsight), not what the online detector reported later; the stage I
encoder then still sees exactly the learner's (noisy) past, and the futures only say what really
happened next.

Determinism. Every random draw of frame `f` of scenario (family, seed) comes from a generator
seeded with (salt, family id, seed, f): no global RNG, so a scenario replays bit for bit under
noise, whoever drives and in whatever process. The per-episode state (latency queue, tracks) is
deterministic from the frames already seen.

All parameters have units and a source (`NoiseParams`; the README's table). The figures are those
of the car class of camera 3D detectors on nuScenes (our agents are vehicles and obstacles):
- BEVFormer (Li et al., ECCV 2022, arXiv 2203.17270, Table 1): nuScenes test, all classes,
  mATE 0.582 m, mAOE 0.375 rad, mAVE 0.378 m/s (V2-99); FCOS3D mATE 0.690 m, mAVE 1.434 m/s.
- BEVDet4D long-term stereo R50 (the BEVDet repository, configs/bevdet/
  bevdet-r50-4dlongterm-stereo-cbgs.py, nuScenes val, per class): car AP 0.624, ATE 0.392 m,
  ASE 0.155, AOE 0.073 rad, AVE 0.248 m/s.
- nuScenes detection evaluation (devkit detection_cvpr_2019.json): class range 50 m for cars,
  trucks and buses; a detection is a true positive within 2 m of a ground-truth centre.
- LET-3D-AP (Hung et al., Waymo, arXiv 2206.07705): camera detectors' error is mostly along the line
  of sight and grows with range (the Waymo camera-only challenge tolerates 10 % of the range).
- nuScenes tracking test set, camera trackers (CRN, Kim et al., ICCV 2023, arXiv 2304.00670,
  Table 3): Sparse4D 19,626 FP / 1,090 id switches, QD-3DT 16,495 FP / 6,856 id switches over the
  6,008 test samples of seven classes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from caps_rl.sim.contract import AGENT_FEATURES, HINDSIGHT_KEY, N_AGENTS, PAD_ID, PAST_STEPS
from caps_rl.sim.scene import (
    AGENT_RANGE_M,
    SceneRecorder,
    _lane_attrs,
    agents_view,
    lane_segments,
    wrap_to_pi,
)

PERCEPTIONS = ("privileged", "noisy")
# ids of tracks that are not the first track of a true object (re-acquired after a loss, switched,
# false positives); true agent ids are small integers (ego 0), so the two ranges never meet
TRACK_ID_BASE = 1 << 40
_SALT = 0x9E3779B1  # separates the perception's random stream from the scenario's own
FP_LENGTH_M, FP_WIDTH_M = 5.0, 2.0  # [m] a false positive is car-sized (highway-env's vehicle)
_X, _Y, _H, _V, _LEN, _WID, _STATIC = range(7)  # the recorder's feature columns
MIN_SIZE_FACTOR = 0.2  # a size error never shrinks a box below this fraction


@dataclass
class NoiseParams:
    """The `noisy` perception model. Units in brackets; the source of each default beside it.

    Range d is the distance [m] from the ego to the object's centre at the time of the image. The
    defaults are a mid-range camera stack on nuScenes' car class (module docstring's sources).
    """

    # limited range: nothing farther is ever detected (nuScenes' class range for cars)
    range_m: float = 50.0  # [m]
    # detection probability of a fully visible object, linear in d from near (d = 0) to far
    # (d = range_m); mean 0.78 over 0-50 m (0.72 over the disk's area): above the car AP of 0.62
    # (BEVDet4D), as a detector's recall at its working point is (AP averages precision over recall)
    p_detect_near: float = 0.95  # [-]
    p_detect_far: float = 0.60  # [-]
    # occlusion: an object's visible fraction (of its angular extent seen from the ego, not covered
    # by nearer objects) scales its detection probability by min(1, visible / visible_full); fully
    # hidden objects (visible 0) are never detected
    occlusion: bool = True
    visible_full: float = 0.6  # [-] nuScenes' visibility bins: 0-40, 40-60, 60-80, 80-100 %
    # position error: Gaussian along the line of sight (depth) and across it, std growing with d;
    # mean Euclidean error 0.38 m at 20 m (car ATE 0.39 m, BEVDet4D) and 0.55 m averaged over the
    # 50 m disk (mATE 0.58 m, BEVFormer)
    pos_sigma0_m: float = 0.10  # [m] std of both components at d = 0
    pos_sigma_radial_per_m: float = 0.015  # [m/m] radial (depth) std growth per metre of range
    pos_sigma_tangential_per_m: float = 0.004  # [m/m] tangential std growth per metre of range
    # heading error: Gaussian, mean |error| = 0.8 sigma = 0.073 rad (car AOE, BEVDet4D)
    heading_sigma_rad: float = 0.09  # [rad]
    # speed error: Gaussian, per-axis std of a velocity error whose mean norm is the car AVE
    # 0.248 m/s (BEVDet4D): 0.248 / sqrt(pi / 2); clipped at 0 m/s
    speed_sigma_mps: float = 0.20  # [m/s]
    # size error: length and width each times (1 + N(0, sigma)); 1 - IoU of three such dimensions
    # is about 2.4 sigma = 0.155 (car ASE, BEVDet4D)
    size_sigma_rel: float = 0.065  # [-]
    # false positives: Poisson per frame, car-sized, on a lane centreline within range (lateral
    # offset N(0, fp_lateral_sigma_m), heading along the lane, speed U(0, lane limit)), one frame
    # each; Sparse4D's 3.3 FP per nuScenes sample cover seven classes in dense urban scenes
    fp_per_frame: float = 0.5  # [1/frame]
    fp_lateral_sigma_m: float = 0.5  # [m]
    # latency: frame t shows the detections of the truth at frame t - latency_frames (frames of
    # 0.2 s; BEVFormer runs at 1.7 to 2.3 FPS on its paper's GPU, deployed stacks at 5 to 10 Hz)
    latency_frames: int = 1  # [frames]
    # track ids: per frame, each detected object starts an id switch with this probability: it
    # swaps track ids with the nearest other detection within id_switch_radius_m, or (none near)
    # gets a fresh id; 1,090 to 6,856 switches on nuScenes test (Sparse4D to QD-3DT)
    id_switch_prob: float = 0.01  # [1/frame]
    id_switch_radius_m: float = 8.0  # [m]
    # a track survives this many missed frames in a row; an object re-detected later is a new track
    max_missed_frames: int = 2  # [frames]

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """ValueError "NoiseParams.<key> must be ..., got <value>" for the first bad parameter."""

        def bad(key: str, what: str) -> ValueError:
            return ValueError(f"NoiseParams.{key} must be {what}, got {getattr(self, key)!r}")

        def number(key: str) -> float:
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v):
                raise bad(key, "a number")
            return float(v)

        if not number("range_m") > 0:
            raise bad("range_m", "> 0 [m] (inf: no range limit)")
        for key in ("p_detect_near", "p_detect_far", "visible_full"):
            if not 0.0 <= number(key) <= 1.0:
                raise bad(key, "in [0, 1]")
        for key in (
            "pos_sigma0_m",
            "pos_sigma_radial_per_m",
            "pos_sigma_tangential_per_m",
            "heading_sigma_rad",
            "speed_sigma_mps",
            "size_sigma_rel",
            "fp_per_frame",
            "fp_lateral_sigma_m",
            "id_switch_radius_m",
        ):
            v = number(key)
            if not (v >= 0 and math.isfinite(v)):
                raise bad(key, ">= 0 and finite")
        if not 0.0 <= number("id_switch_prob") <= 1.0:
            raise bad("id_switch_prob", "in [0, 1]")
        for key in ("latency_frames", "max_missed_frames"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise bad(key, "an integer >= 0")
        if self.latency_frames > PAST_STEPS - 1:
            raise bad("latency_frames", f"<= {PAST_STEPS - 1} (the history's length)")
        if not isinstance(self.occlusion, bool):
            raise bad("occlusion", "true or false")

    @classmethod
    def zero(cls) -> NoiseParams:
        """No noise at all: the noisy builder then equals the privileged one bit for bit."""
        return cls(
            range_m=math.inf,
            p_detect_near=1.0,
            p_detect_far=1.0,
            occlusion=False,
            pos_sigma0_m=0.0,
            pos_sigma_radial_per_m=0.0,
            pos_sigma_tangential_per_m=0.0,
            heading_sigma_rad=0.0,
            speed_sigma_mps=0.0,
            size_sigma_rel=0.0,
            fp_per_frame=0.0,
            latency_frames=0,
            id_switch_prob=0.0,
        )

    def sigma_radial(self, d: np.ndarray) -> np.ndarray:
        """Std [m] of the position error along the line of sight at range d [m]."""
        return self.pos_sigma0_m + self.pos_sigma_radial_per_m * np.asarray(d)

    def sigma_tangential(self, d: np.ndarray) -> np.ndarray:
        """Std [m] of the position error across the line of sight at range d [m]."""
        return self.pos_sigma0_m + self.pos_sigma_tangential_per_m * np.asarray(d)

    def p_range(self, d: np.ndarray) -> np.ndarray:
        """Detection probability [-] of a fully visible object at range d [m] (0 beyond range_m)."""
        d = np.asarray(d, dtype=np.float64)
        frac = d / self.range_m if math.isfinite(self.range_m) else np.zeros_like(d)
        p = self.p_detect_near + (self.p_detect_far - self.p_detect_near) * frac
        return np.where(d <= self.range_m, p, 0.0)


def noise_params(noise: NoiseParams | Mapping[str, Any] | None) -> NoiseParams:
    """A NoiseParams from itself, a mapping of its fields (a config node) or None (defaults);
    ValueError naming an unknown key."""
    if noise is None:
        return NoiseParams()
    if isinstance(noise, NoiseParams):
        return noise
    valid = {f.name for f in fields(NoiseParams)}
    unknown = sorted(set(noise) - valid)
    if unknown:
        raise ValueError(
            f"NoiseParams.{unknown[0]} is not a noise parameter; valid: {sorted(valid)}"
        )
    return NoiseParams(**dict(noise))


def check_perception(name: str) -> str:
    if name not in PERCEPTIONS:
        raise ValueError(f"unknown perception {name!r}; valid: {', '.join(PERCEPTIONS)}")
    return name


# ----------------------------------------------------------------------------- geometry


def visible_fraction(xy: np.ndarray, feats: np.ndarray, sensor_xy: np.ndarray) -> np.ndarray:
    """Fraction [K] of each object's angular extent, seen from `sensor_xy`, that no nearer object
    covers (1: fully visible, 0: fully hidden). Footprints are the boxes (x, y, heading, length,
    width) of `feats`; the extent is the bearing interval spanned by a box's four corners; the
    covered part is the union of the nearer boxes' intervals (exact, vectorised over K x K)."""
    k = len(xy)
    if k < 2:
        return np.ones(k)
    rel = xy - sensor_xy
    d = np.hypot(rel[:, 0], rel[:, 1])
    centre = np.arctan2(rel[:, 1], rel[:, 0])
    c, s = np.cos(feats[:, _H]), np.sin(feats[:, _H])
    hl, hw = 0.5 * feats[:, _LEN], 0.5 * feats[:, _WID]
    sx = np.array([1.0, 1.0, -1.0, -1.0])
    sy = np.array([1.0, -1.0, 1.0, -1.0])
    cx = rel[:, 0:1] + c[:, None] * hl[:, None] * sx - s[:, None] * hw[:, None] * sy  # [K, 4]
    cy = rel[:, 1:2] + s[:, None] * hl[:, None] * sx + c[:, None] * hw[:, None] * sy
    off = wrap_to_pi(np.arctan2(cy, cx) - centre[:, None])
    lo, hi = off.min(axis=1), off.max(axis=1)  # [K] the extent around each centre bearing
    # occluder j's interval in target i's angles, clipped to i's extent; only nearer objects count
    dc = wrap_to_pi(centre[None, :] - centre[:, None])  # [i, j]
    a = np.minimum(np.maximum(dc + lo[None, :], lo[:, None]), hi[:, None])
    b = np.minimum(np.maximum(dc + hi[None, :], lo[:, None]), hi[:, None])
    nearer = d[None, :] < d[:, None]
    np.fill_diagonal(nearer, False)
    a = np.where(nearer, a, lo[:, None])
    b = np.where(nearer, b, lo[:, None])
    # union length of the intervals: sort by start, count what passes the running end
    order = np.argsort(a, axis=1, kind="stable")
    rows = np.arange(k)[:, None]
    a, b = a[rows, order], b[rows, order]
    run_end = np.maximum.accumulate(b, axis=1)
    prev_end = np.concatenate([lo[:, None], run_end[:, :-1]], axis=1)
    covered = np.maximum(b - np.maximum(a, prev_end), 0.0).sum(axis=1)
    width = hi - lo
    vis = 1.0 - covered / np.maximum(width, 1e-12)
    vis = np.where((width > 1e-12) & (d >= 1e-6), vis, 1.0)  # at the sensor: no bearing to speak of
    return np.minimum(np.maximum(vis, 0.0), 1.0)


# ----------------------------------------------------------------------------- the model


@dataclass(frozen=True)
class LanePoints:
    """Where false positives appear: lane centreline segments (world frame) with their unit
    directions, the speed limit of each segment's lane [m/s], and each segment's bounding circle."""

    xy: np.ndarray  # [S, P, 2]
    direction: np.ndarray  # [S, P, 2]
    speed_limit: np.ndarray  # [S]
    centre: np.ndarray  # [S, 2]
    radius: np.ndarray  # [S]

    @classmethod
    def of_points(cls, xy: np.ndarray, direction: np.ndarray, speed_limit: np.ndarray):
        """Single points as one-point segments (tests, synthetic roads)."""
        xy = np.asarray(xy, dtype=np.float64)
        return cls(
            xy[:, None],
            np.asarray(direction)[:, None],
            np.asarray(speed_limit),
            xy,
            np.zeros(len(xy)),
        )


@dataclass
class Detections:
    """One frame's output: tracks (ids [D], world-frame states [D, 7]) and, for hindsight only, the
    true agent id each track is (PAD_ID for a false positive)."""

    track_ids: np.ndarray
    feats: np.ndarray
    true_ids: np.ndarray


def _frame_rng(key: tuple[int, int], frame: int) -> np.random.Generator:
    family, seed = key
    return np.random.default_rng([_SALT, int(family) + 1, int(seed) + 1, int(frame)])


class NoisyPerception:
    """Detector + tracker with per-episode state; `reset()` at every episode start."""

    def __init__(self, params: NoiseParams | Mapping[str, Any] | None = None) -> None:
        self.params = noise_params(params)
        self.reset()

    def reset(self) -> None:
        self._queue: deque = deque(maxlen=self.params.latency_frames + 1)
        self._track: dict[int, int] = {}  # true id -> its current track id
        self._last_seen: dict[int, int] = {}  # true id -> frame of its last detection
        self._tracked: set[int] = set()  # true ids that ever had a track
        self._next_track = TRACK_ID_BASE

    def _fresh(self) -> int:
        self._next_track += 1
        return self._next_track - 1

    def detect(
        self,
        key: tuple[int, int],
        frame: int,
        ids: np.ndarray,
        feats: np.ndarray,
        ego: np.ndarray,
        lanes: LanePoints | None = None,
    ) -> Detections:
        """Detections at `frame` of scenario `key` = (family id, seed), given this frame's truth:
        the other objects' ids [K] and states [K, 7] (world frame), the ego state [7], and the lanes
        false positives are placed on (None: no false positives)."""
        p = self.params
        self._queue.append((ids, feats, ego))
        ids, feats, ego = self._queue[0]  # the truth latency_frames ago (the oldest at the start)
        k = len(ids)
        rng = _frame_rng(key, frame)
        u_detect = rng.random(k)
        z = rng.standard_normal((k, 6))
        u_switch = rng.random(k)
        n_fp = int(rng.poisson(p.fp_per_frame)) if p.fp_per_frame > 0 else 0
        u_fp = rng.random((n_fp, 3))
        z_fp = rng.standard_normal(n_fp)

        # 1. which objects are detected: range, occlusion, chance
        xy = feats[:, _X : _Y + 1]
        rel = xy - ego[_X : _Y + 1]
        d = np.hypot(rel[:, 0], rel[:, 1])
        prob = p.p_range(d)
        if p.occlusion and k:
            # only objects in range can be detected, and only nearer ones occlude them
            near = np.flatnonzero(d <= p.range_m)
            vis = np.ones(k)
            vis[near] = visible_fraction(xy[near], feats[near], ego[_X : _Y + 1])
            scale = np.minimum(1.0, vis / p.visible_full) if p.visible_full > 0 else 1.0
            prob = np.where(vis > 0.0, prob * scale, 0.0)
        det = np.flatnonzero(u_detect < prob)

        # 2. what a detection reports: the truth plus errors (each term skipped when zero, so the
        # zero-noise model reproduces the truth bit for bit)
        out = feats[det].copy()
        if len(det):
            dd, zz = d[det], z[det]
            if (
                p.pos_sigma0_m > 0
                or p.pos_sigma_radial_per_m > 0
                or p.pos_sigma_tangential_per_m > 0
            ):
                los = np.where(dd[:, None] > 1e-6, rel[det] / np.maximum(dd, 1e-6)[:, None], [1, 0])
                perp = np.stack([-los[:, 1], los[:, 0]], axis=1)
                er, et = p.sigma_radial(dd) * zz[:, 0], p.sigma_tangential(dd) * zz[:, 1]
                out[:, _X : _Y + 1] += los * er[:, None] + perp * et[:, None]
            if p.heading_sigma_rad > 0:
                out[:, _H] = wrap_to_pi(out[:, _H] + p.heading_sigma_rad * zz[:, 2])
            if p.speed_sigma_mps > 0:
                out[:, _V] = np.maximum(out[:, _V] + p.speed_sigma_mps * zz[:, 3], 0.0)
            if p.size_sigma_rel > 0:
                out[:, _LEN] *= np.maximum(1.0 + p.size_sigma_rel * zz[:, 4], MIN_SIZE_FACTOR)
                out[:, _WID] *= np.maximum(1.0 + p.size_sigma_rel * zz[:, 5], MIN_SIZE_FACTOR)

        # 3. track ids: a true object keeps its track while it is missed at most max_missed_frames
        # in a row; its first track carries its true id, later ones fresh ids
        true_ids = ids[det]
        tracks = np.empty(len(det), dtype=np.int64)
        for n, u in enumerate(true_ids.tolist()):
            tr = self._track.get(u)
            if tr is None or frame - self._last_seen[u] > p.max_missed_frames + 1:
                tr = self._fresh() if u in self._tracked else u
                self._tracked.add(u)
            tracks[n] = tr
            self._last_seen[u] = frame
        switching = np.flatnonzero(u_switch[det] < p.id_switch_prob) if p.id_switch_prob > 0 else []
        if len(switching):
            self._switch(tracks, out[:, _X : _Y + 1], switching)
        for u, tr in zip(true_ids.tolist(), tracks.tolist(), strict=True):
            self._track[u] = tr

        # 4. false positives on the lanes within range
        if n_fp and lanes is not None and len(lanes.xy):
            fp = self._false_positives(lanes, ego, u_fp, z_fp)
            out = np.concatenate([out, fp])
            tracks = np.concatenate(
                [tracks, np.array([self._fresh() for _ in range(len(fp))], dtype=np.int64)]
            )
            true_ids = np.concatenate([true_ids, np.full(len(fp), PAD_ID, dtype=np.int64)])
        return Detections(tracks, out, true_ids)

    def _switch(self, tracks: np.ndarray, xy: np.ndarray, switching: np.ndarray) -> None:
        """Id switches, in place: each switching detection swaps its track id with the nearest
        other detection within id_switch_radius_m (both switch), or takes a fresh id."""
        d2 = (xy[:, None, 0] - xy[None, :, 0]) ** 2 + (xy[:, None, 1] - xy[None, :, 1]) ** 2
        np.fill_diagonal(d2, np.inf)
        done = np.zeros(len(tracks), dtype=bool)
        r2 = self.params.id_switch_radius_m**2
        for i in switching.tolist():  # a few events per episode: a loop over events, not points
            if done[i]:
                continue
            cand = np.where(done, np.inf, d2[i])
            j = int(np.argmin(cand))
            if cand[j] <= r2:
                tracks[i], tracks[j] = tracks[j], tracks[i]
                done[j] = True
            else:
                tracks[i] = self._fresh()
            done[i] = True

    def _false_positives(
        self, lanes: LanePoints, ego: np.ndarray, u: np.ndarray, z: np.ndarray
    ) -> np.ndarray:
        p = self.params
        reach = min(p.range_m, AGENT_RANGE_M)
        cx, cy = lanes.centre[:, 0] - ego[_X], lanes.centre[:, 1] - ego[_Y]
        segs = np.flatnonzero(np.hypot(cx, cy) - lanes.radius <= reach)  # segments that reach in
        pts = lanes.xy[segs].reshape(-1, 2)
        dx, dy = pts[:, 0] - ego[_X], pts[:, 1] - ego[_Y]
        near = np.flatnonzero(dx * dx + dy * dy <= reach * reach)
        if not len(near):
            return np.zeros((0, 7))
        pick = near[np.minimum((u[:, 0] * len(near)).astype(np.int64), len(near) - 1)]
        n_points = lanes.xy.shape[1]
        dirs = lanes.direction[segs].reshape(-1, 2)[pick]
        normal = np.stack([-dirs[:, 1], dirs[:, 0]], axis=1)
        fp = np.zeros((len(pick), 7))
        fp[:, _X : _Y + 1] = pts[pick] + normal * (p.fp_lateral_sigma_m * z)[:, None]
        fp[:, _H] = np.arctan2(dirs[:, 1], dirs[:, 0])
        fp[:, _V] = u[:, 1] * lanes.speed_limit[segs[pick // n_points]]
        fp[:, _LEN], fp[:, _WID] = FP_LENGTH_M, FP_WIDTH_M
        return fp


# ----------------------------------------------------------------------------- the recorder


def _scenario_key(scenario) -> tuple[int, int]:
    spec = getattr(scenario, "spec", None)
    family = getattr(spec, "family_id", None)
    return (-1 if family is None else int(family), int(getattr(spec, "seed", -1)))


class PerceptionRecorder(SceneRecorder):
    """A `SceneRecorder` whose agents are the `NoisyPerception` tracks of the truth (see the module
    docstring); `build_scene` reads it like the privileged one. `truth` is the privileged recorder
    of the same frames (for the hindsight futures)."""

    def __init__(self, noise: NoiseParams | Mapping[str, Any] | None = None, capacity: int = 64):
        self.perception = NoisyPerception(noise)
        self.truth = SceneRecorder(capacity)
        super().__init__(capacity)

    def reset(self) -> None:
        super().reset()
        self.truth.reset()
        self.perception.reset()
        self._now_true: dict[int, int] = {}
        self._lanes: tuple[Any, LanePoints] | None = None

    def _lane_points(self, scenario):
        """Lane centreline points, directions and speed limits (static per episode): where false
        positives appear."""
        network = scenario.road.network
        if self._lanes is not None and self._lanes[0] is network:
            return self._lanes[1]

        segs = lane_segments(network)
        _, limits = _lane_attrs(self, scenario, segs)
        tangent = np.gradient(segs.seg_xy, axis=1)  # [S, P, 2]
        norm = np.maximum(np.hypot(tangent[..., 0], tangent[..., 1]), 1e-9)[..., None]
        lanes = LanePoints(
            segs.seg_xy, tangent / norm, limits[segs.seg_lane], segs.seg_centre, segs.seg_radius
        )
        self._lanes = (network, lanes)
        return lanes

    def record(self, scenario) -> None:
        ids, feats, t = self.read(scenario)
        self.truth.append(ids, feats, t)
        dets = self.perception.detect(
            _scenario_key(scenario),
            self.n_frames,
            ids[1:],
            feats[1:],
            feats[0],
            self._lane_points(scenario) if self.perception.params.fp_per_frame > 0 else None,
        )
        self.append(
            np.concatenate([ids[:1], dets.track_ids]), np.concatenate([feats[:1], dets.feats]), t
        )
        self._now_true = dict(zip(dets.track_ids.tolist(), dets.true_ids.tolist(), strict=True))

    def true_ids(self, track_ids: np.ndarray | torch.Tensor) -> np.ndarray:
        """The true agent id each track id of this frame is (PAD_ID: padding, false positive)."""
        tracks = np.asarray(track_ids).tolist()
        return np.array([self._now_true.get(t, PAD_ID) for t in tracks], dtype=np.int64)


def make_recorder(
    perception: str = "privileged", noise: NoiseParams | Mapping[str, Any] | None = None
) -> SceneRecorder:
    """The scene recorder of a perception mode: the truth, or the noisy detector + tracker."""
    check_perception(perception)
    return SceneRecorder() if perception == "privileged" else PerceptionRecorder(noise)


def hindsight_view(recorder: PerceptionRecorder, scene: TensorDict) -> TensorDict:
    """What `scene.fill_hindsight` needs for true futures of a noisy scene (HINDSIGHT_KEY): the
    privileged agents of this frame and the true id of every track slot of `scene`."""
    ego_states, _, _ = recorder.truth.ego_history()
    now = ego_states[-1]
    past, past_mask, ids, mask = agents_view(recorder.truth, np.array([now[_X], now[_Y], now[_H]]))
    return TensorDict(
        {
            "agents_true_id": torch.from_numpy(recorder.true_ids(scene["agents_id"])),
            "agents_past": torch.from_numpy(past.astype(np.float32)),
            "agents_past_mask": torch.from_numpy(past_mask),
            "agents_id": torch.from_numpy(ids),
            "agents_mask": torch.from_numpy(mask),
        },
        batch_size=[],
    )


HINDSIGHT_SHAPES: dict[str, tuple[tuple[int, ...], torch.dtype]] = {
    "agents_true_id": ((N_AGENTS,), torch.int64),
    "agents_past": ((N_AGENTS, PAST_STEPS, AGENT_FEATURES), torch.float32),
    "agents_past_mask": ((N_AGENTS, PAST_STEPS), torch.bool),
    "agents_id": ((N_AGENTS,), torch.int64),
    "agents_mask": ((N_AGENTS,), torch.bool),
}


def perception_kwargs(perception: str, noise: NoiseParams | Mapping[str, Any] | None) -> dict:
    """The env / driver keyword arguments of a perception mode: {} for privileged (the defaults, so
    privileged runs build exactly what they built before), else perception and noise as a dict."""
    check_perception(perception)
    if perception == "privileged":
        return {}
    return {"perception": perception, "noise": asdict(noise_params(noise))}


__all__ = [
    "Detections",
    "LanePoints",
    "HINDSIGHT_KEY",
    "HINDSIGHT_SHAPES",
    "NoiseParams",
    "NoisyPerception",
    "PERCEPTIONS",
    "PerceptionRecorder",
    "TRACK_ID_BASE",
    "check_perception",
    "hindsight_view",
    "make_recorder",
    "noise_params",
    "perception_kwargs",
    "visible_fraction",
]
