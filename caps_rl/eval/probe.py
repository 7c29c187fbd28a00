"""The key-frame probe (the paper's Fig. 3): where a scene's CAPS embedding jumps, something happened.

A scenario is driven by any policy and recorded (``caps_rl.eval.recording``): one scene per replan
(0.2 s), hindsight futures filled. The stage I model of a run encodes every scene: ``z_e`` (the
ego token of the encoder, which saw past and future), its code ``k`` (the cluster id) and the code
vector ``z_q = e_k``. The distance between consecutive embeddings,

    d_t = || z_t - z_{t-1} ||_2   (t >= 1; z = z_q by default, ``signal=continuous``: z = z_e),

jumps where the scene changes. **Detection rule** (``KeyframeRule``): the modified z-score of
Iglewicz and Hoaglin, ``z_t = (d_t - median d) / (1.4826 MAD d)``; when the MAD is 0 (most
consecutive frames share a code, so most d_t are 0) the scale is ``1.2533 x mean |d - median d|``
(the mean absolute deviation, scaled the same way). Frame t is a key frame when
``z_t > z_threshold`` (3.5, their recommended value) and no frame with a larger d_t within
``min_gap_s`` (1 s) was taken already (greedy, largest jump first).

``probe_figure`` writes one PNG: (a) bird's-eye frames at the key frames, (b) the ego path coloured
by cluster id and a t-SNE of the frame embeddings (scikit-learn), (c) the distance series with the
key frames, the threshold and the event's onset marked.

**Event onset** (``event_onset_s``): the first replan at which the scenario's event has triggered
(``caps_rl.sim.events``: a stalled car or a wreck is there from t = 0, a cut-in starts when the
cutter steers in, a hard brake when the lead brakes) and its nearest actor ahead is within the
ego's plan horizon: bumper gap <= max(3 s x ego speed, 20 m). The onset check
(``onset_check``) counts the scenarios where a key frame lies within ``window_s`` of the onset,
against the chance that as many frames drawn at random (uniformly, without replacement, among
the frames that can be key frames) do.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from tqdm import tqdm

from caps_rl.checkpoint import CheckpointError
from caps_rl.clustering.caps import VQ_KEYS
from caps_rl.eval.policies import check_policy, make_driver
from caps_rl.eval.recording import record_episode
from caps_rl.models.files import load_stage1
from caps_rl.sim.control import world_to_ego
from caps_rl.sim.render import draw_scene
from caps_rl.sim.scenarios import FAMILIES, SUITES, ScenarioSpec
from caps_rl.sim.scenarios import suite as suite_specs

MAD_TO_SIGMA = 1.4826  # [-] MAD of a normal distribution -> its standard deviation
MEANAD_TO_SIGMA = 1.2533  # [-] mean absolute deviation of a normal -> sigma (sqrt(pi / 2))
REPLAN_DT = 0.2  # [s] one frame per replan
ONSET_HORIZON_S = 3.0  # [s] the plan horizon: an event matters once its actor is this close in time
ONSET_MIN_GAP_M = 20.0  # [m] ... or this close in distance (a slow or stopped ego)
ONSET_FAMILIES = ("stalled_vehicle", "accident", "cut_in")
STRIP_FRAMES = 6  # key frames shown in the strip at most (the largest jumps)


KEYFRAME_SIGNALS = ("quantised", "continuous")


@dataclass
class KeyframeRule:
    """The key-frame probe's detection rule (``caps_rl.eval.probe``): frame t is a key frame when
    the modified z-score of ``d_t = |z_t - z_(t-1)|`` exceeds ``z_threshold``, the largest jump
    within ``min_gap_s`` kept."""

    signal: str = "quantised"  # quantised: z = z_q (the VQ code vector) | continuous: z = z_e
    z_threshold: float = 3.5  # [-] modified z-score a jump must exceed (Iglewicz-Hoaglin)
    min_gap_s: float = 1.0  # [s] key frames at least this far apart

    def __post_init__(self) -> None:
        if self.signal not in KEYFRAME_SIGNALS:
            raise ValueError(
                f"keyframes.signal must be one of {list(KEYFRAME_SIGNALS)}, got {self.signal!r}"
            )
        for name in ("z_threshold", "min_gap_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"keyframes.{name} must be a number >= 0, got {value!r}")


# ----------------------------------------------------------------------------- the rule


def distance_series(z: np.ndarray) -> np.ndarray:
    """``d[t] = |z[t] - z[t-1]|_2`` for t >= 1; ``d[0]`` is nan (no predecessor)."""
    z = np.asarray(z, dtype=np.float64)
    d = np.full(len(z), np.nan)
    if len(z) > 1:
        d[1:] = np.linalg.norm(np.diff(z, axis=0), axis=1)
    return d


def robust_zscore(d: np.ndarray) -> tuple[np.ndarray, float, float]:
    """(modified z-scores, median, scale) of a series; nan entries stay nan, a constant series
    scores 0 everywhere."""
    d = np.asarray(d, dtype=np.float64)
    ok = np.isfinite(d)
    z = np.full(len(d), np.nan)
    if not ok.any():
        return z, math.nan, 0.0
    x = d[ok]
    med = float(np.median(x))
    scale = MAD_TO_SIGMA * float(np.median(np.abs(x - med)))
    if scale <= 1e-12 * max(float(np.abs(x).max()), 1.0):
        scale = MEANAD_TO_SIGMA * float(np.mean(np.abs(x - med)))
    z[ok] = (x - med) / scale if scale > 0 else 0.0
    return z, med, scale


def detect_keyframes(d: np.ndarray, rule: KeyframeRule | None = None, dt: float = REPLAN_DT):
    """Indices (ascending) of the key frames of a distance series under ``rule``."""
    rule = rule or KeyframeRule()
    z, _, _ = robust_zscore(d)
    cand = np.flatnonzero(np.nan_to_num(z, nan=-np.inf) > rule.z_threshold)
    gap = int(round(rule.min_gap_s / dt))
    taken: list[int] = []
    for i in cand[np.argsort(-np.asarray(d)[cand], kind="stable")]:
        if all(abs(int(i) - j) >= max(gap, 1) for j in taken):
            taken.append(int(i))
    return np.array(sorted(taken), dtype=np.int64)


# ----------------------------------------------------------------------------- embeddings


@dataclass
class ProbeResult:
    """Stage I embeddings of a recorded episode and its key frames."""

    times: np.ndarray  # [T] s
    codes: np.ndarray  # [T] cluster ids
    z_e: np.ndarray  # [T, d] ego token
    z_q: np.ndarray  # [T, d] its code vector
    distance: np.ndarray  # [T] the rule's signal (nan at t = 0)
    zscore: np.ndarray  # [T]
    threshold: float  # the distance a key frame must exceed (median + z_threshold x scale)
    keyframes: np.ndarray  # frame indices
    rule: KeyframeRule = field(default_factory=KeyframeRule)

    @property
    def keyframe_times(self) -> np.ndarray:
        return self.times[self.keyframes]


def embed_scenes(model, scenes, batch_size: int = 256) -> tuple[np.ndarray, ...]:
    """(z_e [T, d], codes [T], z_q [T, d]) of a scene batch under a stage I model (eval mode)."""
    was = model.training
    model.eval()
    try:
        device = next(model.parameters()).device
        zs = []
        with torch.no_grad():
            for i in range(0, scenes.batch_size[0], batch_size):
                td = scenes[i : i + batch_size].select(*VQ_KEYS, strict=False).to(device)
                zs.append(model.encode(td).float())
            z_e = torch.cat(zs)
            codes = model.vq.assign(z_e)
            z_q = model.vq.code_vectors(codes)
    finally:
        model.train(was)
    return z_e.cpu().numpy(), codes.cpu().numpy().astype(np.int64), z_q.cpu().numpy()


def embed_recording(model, rec, rule: KeyframeRule | None = None) -> ProbeResult:
    """Encode the scenes of a recording (``record_episode(..., scenes=True)``) and detect its key
    frames."""
    if rec.scenes is None:
        raise ValueError("the recording has no scenes: record it with scenes=True")
    z_e, codes, z_q = embed_scenes(model, rec.scenes)
    times = np.array([round(f.t, 3) for f in rec.replan_frames])
    return detect(times, codes, z_e, z_q, rule or KeyframeRule())


def detect(times, codes, z_e, z_q, rule: KeyframeRule) -> ProbeResult:
    """The key frames of embeddings under ``rule`` (``embed_recording`` without the encoding)."""
    d = distance_series(z_q if rule.signal == "quantised" else z_e)
    z, med, scale = robust_zscore(d)
    return ProbeResult(
        times=np.asarray(times),
        codes=np.asarray(codes),
        z_e=z_e,
        z_q=z_q,
        distance=d,
        zscore=z,
        threshold=med + rule.z_threshold * scale if np.isfinite(med) else math.nan,
        keyframes=detect_keyframes(d, rule),
        rule=rule,
    )


def other_signal(result: ProbeResult) -> ProbeResult:
    """The same embeddings under the same rule on the other signal (quantised <-> continuous)."""
    sig = "continuous" if result.rule.signal == "quantised" else "quantised"
    rule = replace(result.rule, signal=sig)
    return detect(result.times, result.codes, result.z_e, result.z_q, rule)


# ----------------------------------------------------------------------------- onsets


def event_onset_s(rec) -> float | None:
    """When the scenario's event starts to matter (module docstring); None without an event or
    if it never does."""
    if not rec.events:
        return None
    for f in rec.replan_frames:
        if f.event_triggered and f.event_gap_m <= max(ONSET_HORIZON_S * f.speed, ONSET_MIN_GAP_M):
            return float(f.t)
    return None


def critical_onset_s(rec) -> float | None:
    """The first frame the expert calls critical (brakes harder than 3 m/s2 or leaves a blocked
    lane), a second, driver-side notion of onset; None if none is."""
    return next((round(float(f.t), 3) for f in rec.replan_frames if f.critical), None)


def near(times: np.ndarray, onset: float | None, window_s: float) -> np.ndarray:
    """Mask of the frames within ``window_s`` of ``onset`` (none without one)."""
    times = np.asarray(times, dtype=np.float64)
    if onset is None:
        return np.zeros(len(times), dtype=bool)
    return np.abs(times - onset) <= window_s + 1e-9


def random_hit_probability(n: int, m: int, k: int) -> float:
    """P(at least one of k frames drawn uniformly without replacement from n falls among m given
    ones) = 1 - C(n - m, k) / C(n, k)."""
    if k <= 0 or m <= 0 or n <= 0:
        return 0.0
    if k > n - m:
        return 1.0
    return 1.0 - math.comb(n - m, k) / math.comb(n, k)


def onset_row(rec, result: ProbeResult, window_s: float = 1.0) -> dict:
    """One scenario of the onset check: onset, key frames, hit, the random baseline."""
    onset = event_onset_s(rec)
    eligible = np.isfinite(result.distance)  # frames that can be key frames (t >= 1)
    win = near(result.times, onset, window_s)
    k = len(result.keyframes)
    return {
        "family": rec.spec.family,
        "seed": int(rec.spec.seed),
        "policy": rec.policy,
        "outcome": rec.outcome,
        "frames": int(len(result.times)),
        "onset_s": None if onset is None else round(onset, 3),
        "critical_onset_s": critical_onset_s(rec),
        "keyframes_s": [round(float(t), 2) for t in result.keyframe_times],
        "n_keyframes": k,
        "hit": bool(win[result.keyframes].any()) if k else False,
        "random_hit": random_hit_probability(int(eligible.sum()), int((win & eligible).sum()), k),
        "critical_hit": bool(
            near(result.times, critical_onset_s(rec), window_s)[result.keyframes].any()
        )
        if k
        else False,
        "clusters": int(len(np.unique(result.codes))),
    }


def summarise_onsets(rows: Sequence[dict]) -> dict:
    """Per family (and all together): scenarios with an onset, key-frame hit rate, the random
    baseline's expected rate, the same against the expert-critical onset, mean key frames."""
    out: dict[str, dict] = {}
    fams = list(dict.fromkeys(r["family"] for r in rows))
    for name, sel in [(f, [r for r in rows if r["family"] == f]) for f in fams] + [("all", rows)]:
        with_onset = [r for r in sel if r["onset_s"] is not None]
        n = len(with_onset)
        out[name] = {
            "scenarios": len(sel),
            "with_onset": n,
            "hit_rate": sum(r["hit"] for r in with_onset) / n if n else None,
            "random_rate": sum(r["random_hit"] for r in with_onset) / n if n else None,
            "critical_hit_rate": (
                sum(r["critical_hit"] for r in sel if r["critical_onset_s"] is not None)
                / max(1, sum(r["critical_onset_s"] is not None for r in sel))
            ),
            "mean_keyframes": float(np.mean([r["n_keyframes"] for r in sel])) if sel else 0.0,
            "mean_frames": float(np.mean([r["frames"] for r in sel])) if sel else 0.0,
        }
    return out


# ----------------------------------------------------------------------------- the figure


def _palette(codes: np.ndarray) -> dict[int, tuple]:
    """A colour per cluster id present (ordered by first appearance: neighbours in time differ)."""
    from matplotlib import colormaps

    cmap = colormaps["tab20"]
    order = list(dict.fromkeys(int(c) for c in codes))
    return {c: cmap(i % 20) for i, c in enumerate(order)}


def _tsne(z: np.ndarray, seed: int = 0) -> np.ndarray | None:
    if len(z) < 5:
        return None
    from sklearn.manifold import TSNE

    perplexity = float(min(30.0, max(2.0, (len(z) - 1) / 3.0)))
    return TSNE(
        n_components=2, perplexity=perplexity, init="pca", random_state=seed, max_iter=500
    ).fit_transform(np.asarray(z, dtype=np.float64))


def _letters(n: int) -> list[str]:
    return [chr(ord("A") + i) if i < 26 else f"K{i}" for i in range(n)]


def probe_figure(rec, result: ProbeResult, path: str, dpi: int = 90, window_s: float = 1.0) -> str:
    """Write the probe PNG of a recording (module docstring); returns ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    frames = rec.replan_frames
    times, codes, kf = result.times, result.codes, result.keyframes
    letters = dict(zip(kf.tolist(), _letters(len(kf)), strict=True))
    colours = _palette(codes)
    onset = event_onset_s(rec)

    fig = Figure(figsize=(16, 9.5), dpi=dpi)
    grid = fig.add_gridspec(3, 1, height_ratios=[0.55, 1.25, 0.85], hspace=0.32)

    # (a) the strip: the largest jumps, in time order
    shown = kf
    if len(kf) > STRIP_FRAMES:
        shown = np.sort(kf[np.argsort(-result.distance[kf], kind="stable")[:STRIP_FRAMES]])
    note = ""
    if len(shown) == 0:  # nothing detected: evenly spaced frames, said so
        shown = np.unique(np.linspace(0, len(frames) - 1, 4).round().astype(int))
        note = " (no key frame detected: evenly spaced frames)"
    strip = grid[0].subgridspec(1, max(len(shown), 5), wspace=0.04)
    for j, i in enumerate(shown):
        ax = fig.add_subplot(strip[0, j])
        f = frames[i]
        plan = None
        if f.learner_plan is not None and rec.policy != "expert":
            plan = world_to_ego(f.learner_plan, *f.pose)
        label = letters.get(int(i), "")
        draw_scene(
            ax,
            rec.scenes[int(i)],
            plan,
            f"{label + '  ' if label else ''}t = {f.t:.1f} s  cluster {int(codes[i])}",
        )
        ax.title.set_fontsize(10)
        for side in ax.spines.values():
            side.set_edgecolor(colours[int(codes[i])])
            side.set_linewidth(3)
    fig.text(
        0.01,
        0.958,
        f"(a) key frames{note}: ego green, vehicles blue, static red, expert plan orange"
        + ("" if rec.policy == "expert" else ", learner plan dashed"),
        fontsize=11,
        va="top",
    )

    # (b) path coloured by cluster id | t-SNE of z_e
    mid = grid[1].subgridspec(1, 2, wspace=0.15, width_ratios=[1.5, 1.0])
    ax = fig.add_subplot(mid[0, 0])
    xy = np.array([f.pose[:2] for f in frames])
    ax.plot(xy[:, 0], xy[:, 1], "-", color="0.8", lw=1, zorder=1)
    ax.scatter(xy[:, 0], xy[:, 1], c=[colours[int(c)] for c in codes], s=28, zorder=2)
    actors = frames[0].event_actors if frames and frames[0].event_actors is not None else None
    if actors is not None and len(actors):
        ax.scatter(actors[:, 0], actors[:, 1], marker="X", s=90, c="tab:red", zorder=3)
    for i, lab in letters.items():
        ax.annotate(
            lab,
            xy[i],
            xytext=(0, -14),
            textcoords="offset points",
            ha="center",
            fontsize=11,
            weight="bold",
        )
        ax.scatter(*xy[i], s=110, facecolors="none", edgecolors="black", zorder=4)
    span = max(xy[:, 1].max() - xy[:, 1].min(), 24.0) if len(xy) else 24.0
    cy = 0.5 * (xy[:, 1].max() + xy[:, 1].min()) if len(xy) else 0.0
    ax.set_ylim(cy + 0.6 * span, cy - 0.6 * span)  # +y down, as highway-env draws it
    ax.set_xlabel("world x [m]")
    ax.set_ylabel("world y [m]")
    ax.set_title("(b) ego path coloured by cluster id (X: event actors)", fontsize=11, loc="left")
    ax2 = fig.add_subplot(mid[0, 1])
    emb = _tsne(result.z_e)
    if emb is not None:
        ax2.plot(emb[:, 0], emb[:, 1], "-", color="0.85", lw=0.8, zorder=1)
        ax2.scatter(emb[:, 0], emb[:, 1], c=[colours[int(c)] for c in codes], s=28, zorder=2)
        for i, lab in letters.items():
            ax2.annotate(
                lab, emb[i], xytext=(4, 4), textcoords="offset points", fontsize=11, weight="bold"
            )
    else:
        ax2.text(0.5, 0.5, "too few frames for t-SNE", ha="center", transform=ax2.transAxes)
    from matplotlib.lines import Line2D

    handles = [
        Line2D([], [], marker="o", ls="", color=colours[c], label=f"cluster {c}")
        for c in list(colours)[:14]
    ]
    ax2.legend(handles=handles, fontsize=8, loc="center left", bbox_to_anchor=(1.0, 0.5))
    ax2.set_xticks([])
    ax2.set_yticks([])
    ax2.set_title("t-SNE of the frame embeddings z_e", fontsize=11, loc="left")

    # (c) the distance series
    ax3 = fig.add_subplot(grid[2])
    ax3.plot(
        times, result.distance, "-o", ms=3, color="tab:blue", label=f"|Δz| ({result.rule.signal})"
    )
    other = distance_series(result.z_e if result.rule.signal == "quantised" else result.z_q)
    axr = ax3.twinx()
    axr.plot(times, other, "-", color="0.7", lw=0.8)
    axr.set_ylabel("other signal", color="0.5", fontsize=9)
    axr.tick_params(labelsize=8, colors="0.5")
    if np.isfinite(result.threshold):
        ax3.axhline(
            result.threshold,
            color="tab:blue",
            ls=":",
            lw=1,
            label=f"threshold (z > {result.rule.z_threshold:g})",
        )
    for i, lab in letters.items():
        ax3.axvline(times[i], color="black", ls="--", lw=1)
        ax3.text(
            times[i],
            1.01,
            lab,
            transform=ax3.get_xaxis_transform(),
            ha="center",
            fontsize=11,
            weight="bold",
        )
    if onset is not None:
        ax3.axvline(onset, color="tab:red", lw=2, label="event onset")
        ax3.axvspan(onset - window_s, onset + window_s, color="tab:red", alpha=0.08)
    crit = critical_onset_s(rec)
    if crit is not None:
        ax3.axvline(crit, color="tab:purple", ls=":", lw=2, label="expert first critical")
    ax3.set_xlabel("time [s]")
    ax3.set_ylabel("embedding distance")
    ax3.set_xlim(times.min() - 0.2 if len(times) else 0, times.max() + 0.2 if len(times) else 1)
    ax3.legend(fontsize=9, loc="upper right")
    ax3.set_title(
        "(c) distance between consecutive embeddings; dashed: key frames", fontsize=11, loc="left"
    )

    rule = result.rule
    fig.suptitle(
        f"{rec.spec.family} seed {rec.spec.seed}  ·  policy {rec.policy}  ·  {rec.outcome}  ·  "
        f"{len(np.unique(codes))} clusters over {len(codes)} frames  ·  rule: modified z of "
        f"|Δz_{'q' if rule.signal == 'quantised' else 'e'}| > {rule.z_threshold:g}, "
        f"≥ {rule.min_gap_s:g} s apart",
        fontsize=12,
        y=0.995,
    )
    fig.subplots_adjust(left=0.05, right=0.93, top=0.9, bottom=0.06)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    FigureCanvasAgg(fig).print_png(path)
    return path


# ----------------------------------------------------------------------------- entry points


def model_files(path: str) -> tuple[str | None, str]:
    """(planner file or None, stage I file) of ``path``: a run dir (its newest ``models/round_*``),
    a models folder, a ``stage1.pt`` / ``planner.pt`` (the other one beside it), or a train_offline
    ``checkpoint.pt`` (both in one file). ValueError if no stage I file is there."""
    p = os.path.abspath(path)
    if os.path.isdir(p):
        models = os.path.join(p, "models")
        if os.path.isdir(models):
            rounds = sorted(
                d
                for d in os.listdir(models)
                if d.startswith("round_") and os.path.isfile(os.path.join(models, d, "stage1.pt"))
            )
            if not rounds:
                raise CheckpointError(p, "run", "no models/round_*/stage1.pt (no stage I saved)")
            p = os.path.join(models, rounds[-1])
        if os.path.isfile(os.path.join(p, "checkpoint.pt")) and not os.path.isfile(
            os.path.join(p, "stage1.pt")
        ):
            return os.path.join(p, "checkpoint.pt"), os.path.join(p, "checkpoint.pt")
        planner = os.path.join(p, "planner.pt")
        return (planner if os.path.isfile(planner) else None), os.path.join(p, "stage1.pt")
    folder, name = os.path.split(p)
    if name == "stage1.pt":
        planner = os.path.join(folder, "planner.pt")
        return (planner if os.path.isfile(planner) else None), p
    if name == "planner.pt":
        return p, os.path.join(folder, "stage1.pt")
    return p, p  # a train_offline checkpoint holds both


def _driver(policy: str, planner: str | None):
    if policy == "checkpoint":
        if planner is None:
            raise ValueError("policy=checkpoint needs a planner.pt beside the stage I file")
        return make_driver("checkpoint", checkpoint=planner)
    return make_driver(policy)


def probe_scenario(
    checkpoint: str,
    family: str,
    seed: int,
    policy: str = "expert",
    output: str | None = None,
    rule: KeyframeRule | None = None,
    model=None,
    driver=None,
    window_s: float = 1.0,
) -> dict:
    """Drive (family, seed) with ``policy``, probe it with the stage I model of ``checkpoint``,
    write the PNG (``output``; None: no figure). Returns the onset row plus ``png``."""
    planner_path, stage1_path = model_files(checkpoint)
    model = model or load_stage1(stage1_path)
    driver = driver or _driver(policy, planner_path)
    rec = record_episode(ScenarioSpec(family, int(seed)), driver, render=False)
    result = embed_recording(model, rec, rule)
    row = onset_row(rec, result, window_s)
    row["other_signal"] = onset_row(rec, other_signal(result), window_s)
    row["other_signal"]["signal"] = other_signal(result).rule.signal
    if output:
        row["png"] = probe_figure(rec, result, output, window_s=window_s)
    return row


def onset_check(
    checkpoint: str,
    suite: str = "val",
    families: Sequence[str] = ONSET_FAMILIES,
    policy: str = "expert",
    rule: KeyframeRule | None = None,
    window_s: float = 1.0,
    figure_dir: str | None = None,
    progress: bool = True,
) -> dict:
    """The onset check over the scenarios of ``families`` in ``suite`` (module docstring):
    ``{"rows": [...], "summary": summarise_onsets(rows), ...}``."""
    planner_path, stage1_path = model_files(checkpoint)
    model = load_stage1(stage1_path)
    driver = _driver(policy, planner_path)
    specs = [s for s in suite_specs(suite) if s.family in set(families)]
    rows = []
    for spec in tqdm(specs, desc="probe", unit="scn", disable=not progress):
        out = None
        if figure_dir:
            out = os.path.join(figure_dir, f"{spec.family}_{spec.seed}_{policy}.png")
        rows.append(
            probe_scenario(
                checkpoint, spec.family, spec.seed, policy, out, rule, model, driver, window_s
            )
        )
    return {
        "checkpoint": os.path.abspath(checkpoint),
        "stage1": stage1_path,
        "suite": suite,
        "policy": policy,
        "rule": vars(rule or KeyframeRule()),
        "window_s": window_s,
        "rows": rows,
        "summary": summarise_onsets(rows),
        "other_signal": (rows[0]["other_signal"]["signal"] if rows else None),
        "summary_other_signal": summarise_onsets([r["other_signal"] for r in rows]),
    }


__all__ = [
    "KeyframeRule",
    "ProbeConfig",
    "format_onsets",
    "main",
    "register",
    "ProbeResult",
    "critical_onset_s",
    "detect_keyframes",
    "detect",
    "distance_series",
    "other_signal",
    "embed_recording",
    "embed_scenes",
    "event_onset_s",
    "model_files",
    "onset_check",
    "onset_row",
    "probe_figure",
    "probe_scenario",
    "random_hit_probability",
    "robust_zscore",
    "summarise_onsets",
]


# ----------------------------------------------------------------------------- the script


SCHEMA_NAME = "probe_schema"


@dataclass
class ProbeConfig:
    """``scripts/probe.py``: one scenario's probe PNG, or (``onset=true``) the onset check."""

    checkpoint: str | None = None  # a run dir, models folder, stage1.pt or train_offline checkpoint
    family: str = "accident"
    seed: int | None = None  # scenario seed; null: the first seed of `family` in `suite`
    suite: str = "val"  # where seed=null and the onset check take their scenarios
    policy: str = "expert"  # who drives: expert | idm | constant_velocity | checkpoint (the run's)
    output: str | None = None  # PNG (one scenario) or JSON (onset); null: probes/<...>
    keyframes: KeyframeRule = field(default_factory=KeyframeRule)
    onset: bool = False  # the onset check over `families` of `suite` instead of one scenario
    families: list[str] = field(default_factory=lambda: list(ONSET_FAMILIES))
    window_s: float = 1.0  # [s] a key frame this close to the onset is a hit
    figures: bool = True  # onset check: a PNG per scenario beside the JSON
    progress: bool = True


def register() -> None:
    """Put the schema in Hydra's ConfigStore (idempotent)."""
    ConfigStore.instance().store(name=SCHEMA_NAME, node=ProbeConfig)


def format_onsets(summary: dict, window_s: float) -> str:
    """The onset check as a table: family, scenarios, hit rate, random baseline, key frames."""
    lines = [
        f"{'family':18s} {'n':>3s} {'onset':>5s} {'hit@' + format(window_s, 'g') + 's':>8s} "
        f"{'random':>7s} {'hit@critical':>12s} {'keyframes':>9s} {'frames':>6s}"
    ]
    for fam, s in summary.items():

        def pct(v):
            return "   -" if v is None else f"{100 * v:5.1f}%"

        lines.append(
            f"{fam:18s} {s['scenarios']:3d} {s['with_onset']:5d} {pct(s['hit_rate']):>8s} "
            f"{pct(s['random_rate']):>7s} {pct(s['critical_hit_rate']):>12s} "
            f"{s['mean_keyframes']:9.1f} {s['mean_frames']:6.1f}"
        )
    return "\n".join(lines)


def main(cfg) -> dict:
    """What ``scripts/probe.py`` runs (a validated ``ProbeConfig`` or DictConfig)."""
    if OmegaConf.is_config(cfg):
        cfg = OmegaConf.to_object(cfg)
    if not cfg.checkpoint:
        raise ValueError("checkpoint=PATH is required (a run dir or a stage1.pt)")
    check_policy(cfg.policy)
    if cfg.suite not in SUITES:
        raise ValueError(f"unknown suite {cfg.suite!r}; valid suites: {', '.join(SUITES)}")
    for fam in [cfg.family, *cfg.families]:
        if fam not in FAMILIES:
            raise ValueError(f"unknown family {fam!r}; valid families: {', '.join(FAMILIES)}")
    if cfg.onset:
        out = cfg.output or os.path.join("probes", f"onset_{cfg.suite}_{cfg.policy}.json")
        res = onset_check(
            cfg.checkpoint,
            cfg.suite,
            cfg.families,
            cfg.policy,
            cfg.keyframes,
            cfg.window_s,
            os.path.splitext(out)[0] if cfg.figures else None,
            cfg.progress,
        )
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out, "w") as f:
            json.dump(res, f, indent=1, default=float)
        print(f"key frames on {cfg.keyframes.signal} embeddings (the configured rule):")
        print(format_onsets(res["summary"], cfg.window_s))
        print(f"the same rule on {res['other_signal']} embeddings (same rollouts):")
        print(format_onsets(res["summary_other_signal"], cfg.window_s))
        print(f"wrote {out}")
        return res
    seed = cfg.seed
    if seed is None:
        seed = next(s.seed for s in suite_specs(cfg.suite) if s.family == cfg.family)
    out = cfg.output or os.path.join("probes", f"{cfg.family}_{seed}_{cfg.policy}.png")
    row = probe_scenario(
        cfg.checkpoint, cfg.family, seed, cfg.policy, out, cfg.keyframes, window_s=cfg.window_s
    )
    print(
        f"{cfg.family} seed {seed} ({cfg.policy}): {row['outcome']}; {row['frames']} frames, "
        f"{row['clusters']} clusters, key frames at {row['keyframes_s']} s, event onset "
        f"{row['onset_s']} s -> {'hit' if row['hit'] else 'miss'} (random {row['random_hit']:.0%})"
    )
    print(f"wrote {row['png']}")
    return row
