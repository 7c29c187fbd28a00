"""W&B dashboard of a continual run: scalars per round, cluster media, eval tables, videos, checkpoints.

Offline by default and never needs an account (``wandb sync <run_dir>/wandb/offline-run-*`` uploads
later); ``logger.mode=disabled`` (or ``WANDB_MODE=disabled``) turns every call into a no-op. The
run is created through TorchRL's ``WandbLogger`` (config, ``resume="allow"`` by id), but scalars
go straight to ``run.log`` with ``round`` as the x-axis of every group (``define_metric``): TorchRL's
per-group step counters would give each group its own x-axis instead.

Groups: ``collect/``, ``stage1/``, ``stage2/``, ``sampler/``, ``eval/``. The run id is kept by the
caller (in the checkpoint) and passed back on resume, so a resumed run continues the same W&B run.

``render_scene`` draws one scene TensorDict (ego, agents, map polylines, route, plans) as a
bird's-eye RGB image with matplotlib (Agg, headless).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

GROUPS = ("collect", "stage1", "stage2", "sampler", "clusters", "eval")  # clusters: diagnostics
STEP_KEY = "round"
IMAGE_INCHES = 2.4  # [in] side of one bird's-eye panel
IMAGE_DPI = 64
VIEW_BEHIND_M = 20.0  # [m] bird's-eye window behind the ego
VIEW_AHEAD_M = 70.0  # [m] ... ahead of it
VIEW_SIDE_M = 22.0  # [m] ... to each side
EGO_LENGTH_M, EGO_WIDTH_M = 5.0, 2.0  # [m] highway-env Vehicle size


# ----------------------------------------------------------------------------- bird's-eye images


def _box(
    ax, x: float, y: float, cos_h: float, sin_h: float, length: float, width: float, **kw
) -> None:
    from matplotlib.patches import Polygon

    dx, dy = np.array([cos_h, sin_h]), np.array([-sin_h, cos_h])
    hl, hw = length / 2.0, width / 2.0
    c = np.array([x, y])
    corners = [
        c + hl * dx + hw * dy,
        c + hl * dx - hw * dy,
        c - hl * dx - hw * dy,
        c - hl * dx + hw * dy,
    ]
    ax.add_patch(Polygon(corners, closed=True, **kw))


def draw_scene(ax, td, plan=None, title: str | None = None) -> None:
    """One panel: map (grey, route lanes darker), route (dotted), agents, ego, expert plan, ``plan``."""

    def arr(key):
        return np.asarray(td.get(key).detach().cpu().numpy()) if key in td.keys() else None

    poly, poly_mask = arr("map"), arr("map_mask")
    if poly is not None and poly_mask is not None:
        for m in range(poly.shape[0]):
            pts = poly[m][poly_mask[m]]
            if len(pts) < 2:
                continue
            on_route = bool(pts[:, 4].max() > 0.5) if pts.shape[1] > 4 else False
            ax.plot(pts[:, 0], pts[:, 1], color="0.45" if on_route else "0.78", lw=0.8, zorder=1)
    route, route_mask = arr("route"), arr("route_mask")
    if route is not None and route_mask is not None and route_mask.any():
        r = route[route_mask]
        ax.plot(r[:, 0], r[:, 1], ":", color="tab:purple", lw=1.0, zorder=2)
    agents, amask = arr("agents_past"), arr("agents_mask")
    if agents is not None and amask is not None:
        for a in np.flatnonzero(amask):
            x, y, c, s, _v, length, width, _is_veh, is_static = agents[a, -1, :9]
            color = "tab:red" if is_static > 0.5 else "tab:blue"
            _box(
                ax, x, y, c, s, max(length, 0.5), max(width, 0.5), color=color, alpha=0.8, zorder=3
            )
    _box(ax, 0.0, 0.0, 1.0, 0.0, EGO_LENGTH_M, EGO_WIDTH_M, color="tab:green", zorder=4)
    expert = arr("expert_plan")
    if expert is not None:
        ax.plot(expert[:, 0], expert[:, 1], "-", color="tab:orange", lw=1.4, zorder=5)
    if plan is not None:
        p = np.asarray(plan.detach().cpu().numpy() if hasattr(plan, "detach") else plan)
        ax.plot(p[:, 0], p[:, 1], "--", color="black", lw=1.2, zorder=6)
    ax.set_xlim(-VIEW_BEHIND_M, VIEW_AHEAD_M)
    ax.set_ylim(
        VIEW_SIDE_M, -VIEW_SIDE_M
    )  # +y is the driver's right: draw it downwards, as highway-env
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=6)


def render_scenes(
    scenes: Sequence[Any], plans: Sequence[Any] | None = None, titles: Sequence[str] | None = None
) -> np.ndarray:
    """Bird's-eye panels of scene TensorDicts side by side -> RGB uint8 ``[H, W, 3]``.

    Ego green at the origin heading right, vehicles blue, static objects red, map grey (route lanes
    darker), route dotted, the expert's plan orange, ``plans`` (e.g. the learner's) dashed black.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n = max(1, len(scenes))
    fig = Figure(figsize=(IMAGE_INCHES * n * 1.6, IMAGE_INCHES), dpi=IMAGE_DPI)
    axes = fig.subplots(1, n, squeeze=False)[0]
    for i, ax in enumerate(axes):
        if i < len(scenes):
            draw_scene(
                ax,
                scenes[i],
                plans[i] if plans is not None else None,
                titles[i] if titles is not None else None,
            )
        else:
            ax.axis("off")
    fig.tight_layout(pad=0.2)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba())[..., :3].copy()
    return img


def render_scene(scene, plan=None, title: str | None = None) -> np.ndarray:
    """One scene TensorDict -> RGB uint8 image (see ``render_scenes``)."""
    return render_scenes(
        [scene], None if plan is None else [plan], None if title is None else [title]
    )


# ----------------------------------------------------------------------------- the run logger


@contextlib.contextmanager
def _keep_env(name: str):
    """TorchRL's WandbLogger sets WANDB_MODE=dryrun for offline runs: keep the process env as it was."""
    old = os.environ.get(name)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def _scalar(value) -> float | int | None:
    if hasattr(value, "item"):
        value = value.item()
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, (int, float)):
        return value
    return None


class RunLogger:
    """One W&B run of a continual training (see module docstring).

    mode: offline | online | disabled. ``run_id``: the id to resume (from the checkpoint) or None for
    a new run. ``dir``: where ``wandb/`` is written.
    """

    def __init__(
        self,
        mode: str,
        dir: str,
        project: str = "caps-rl",
        name: str | None = None,
        config: Mapping | None = None,
        run_id: str | None = None,
        entity: str | None = None,
        artifacts: bool = True,
    ) -> None:
        if mode not in ("offline", "online", "disabled"):
            raise ValueError(f"logger mode must be offline, online or disabled, got {mode!r}")
        self.mode = mode
        self.artifacts = bool(artifacts)
        self._run = None
        self._tlogger = None
        self._data_dir_set = False
        if mode == "disabled":
            self.run_id = run_id
            return
        import wandb
        from torchrl.record.loggers.wandb import WandbLogger

        os.makedirs(dir, exist_ok=True)
        # media of tables (cluster images) and artifacts are staged under $WANDB_DATA_DIR, by default in
        # the home directory: keep them with the run (wandb sync reads them from there)
        self._data_dir_set = "WANDB_DATA_DIR" not in os.environ
        if self._data_dir_set:
            os.environ["WANDB_DATA_DIR"] = os.path.join(os.path.abspath(dir), "wandb", "data")
        settings = wandb.Settings(x_disable_stats=True, silent=True, save_code=False)
        with _keep_env("WANDB_MODE"):
            self._tlogger = WandbLogger(
                exp_name=name or "continual",
                offline=mode == "offline",
                save_dir=dir,
                id=run_id,
                project=project,
                log_env_packages=False,
                mode=mode,
                entity=entity,
                settings=settings,
                config=dict(config or {}),
            )
        self._run = self._tlogger.experiment
        self.run_id = self._run.id
        self._run.define_metric(STEP_KEY)
        for group in GROUPS:
            self._run.define_metric(f"{group}/*", step_metric=STEP_KEY)

    # --- identity ---------------------------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        return self._run is not None

    @property
    def run_dir(self) -> str | None:
        """The local run folder (``.../wandb/offline-run-*``) or None when disabled."""
        if self._run is None:
            return None
        return os.path.dirname(self._run.dir.rstrip("/"))

    @property
    def run_path(self) -> str:
        """``entity/project/id`` online; the local run folder offline; 'disabled' otherwise."""
        if self._run is None:
            return "disabled"
        if self.mode == "offline":
            return self.run_dir or ""
        return (
            "/".join(str(p) for p in self._run.path.split("/"))
            if isinstance(self._run.path, str)
            else str(self._run.path)
        )

    # --- scalars ------------------------------------------------------------------------------------
    def log_scalars(self, round_idx: int, metrics: Mapping[str, Any]) -> dict[str, float]:
        """Numbers (python, numpy, 0-d tensors) of ``metrics`` at ``round``; others are skipped.

        Keys must start with one of GROUPS (``collect/``...): the dashboard's panels are by group.
        """
        out: dict[str, Any] = {}
        for key, value in metrics.items():
            if key.split("/", 1)[0] not in GROUPS or "/" not in key:
                raise ValueError(
                    f"metric {key!r} must start with one of {', '.join(g + '/' for g in GROUPS)}"
                )
            v = _scalar(value)
            if v is not None:
                out[key] = v
        if self._run is not None and out:
            self._run.log({STEP_KEY: int(round_idx), **out})
        return out

    # --- sampler / clusters -------------------------------------------------------------------------
    def log_clusters(
        self,
        round_idx: int,
        counts: Sequence[int],
        probabilities: Sequence[float],
        weights: Sequence[float] | None = None,
        examples: Mapping[int, Sequence[Any]] | None = None,
        max_clusters: int = 16,
        plans: Mapping[int, Sequence[Any]] | None = None,
    ) -> None:
        """Cluster histogram, per-cluster sampling probability (bar chart) and a table of the
        ``max_clusters`` largest clusters with counts, weights and bird's-eye example images
        (``examples[c]``: scene TensorDicts; ``plans[c]``: the learner's plan of each, drawn dashed)."""
        if self._run is None:
            return
        import wandb

        counts = np.asarray(counts, dtype=np.int64)
        probs = np.asarray(probabilities, dtype=np.float64)
        k = len(counts)
        ids = np.arange(k)
        payload: dict[str, Any] = {STEP_KEY: int(round_idx)}
        # histogram of the samples over cluster ids (one bin per cluster)
        payload["sampler/cluster_histogram"] = wandb.Histogram(
            np_histogram=(counts.astype(np.float64), np.arange(k + 1, dtype=np.float64) - 0.5)
        )
        prob_table = wandb.Table(
            columns=["cluster", "probability"],
            data=[[int(i), float(p)] for i, p in zip(ids, probs, strict=True)],
        )
        payload["sampler/cluster_probability"] = wandb.plot.bar(
            prob_table, "cluster", "probability", title="per-cluster sampling probability"
        )
        share = counts / max(int(counts.sum()), 1)
        cols = ["cluster", "count", "share", "probability", "weight", "examples"]
        table = wandb.Table(columns=cols)
        order = [int(i) for i in np.argsort(-counts, kind="stable") if counts[i] > 0][:max_clusters]
        for c in order:
            ex = list((examples or {}).get(c, ()))
            pl = (plans or {}).get(c)
            image = wandb.Image(render_scenes(ex, pl), caption=f"cluster {c}") if ex else None
            w = float(weights[c]) if weights is not None else float("nan")
            table.add_data(c, int(counts[c]), float(share[c]), float(probs[c]), w, image)
        payload["sampler/clusters"] = table
        self._run.log(payload)

    # --- evaluation ---------------------------------------------------------------------------------
    def log_eval(
        self,
        round_idx: int,
        result: Mapping,
        prefix: str = "eval",
        videos: Sequence[str] = (),
        images: Sequence[str] = (),
    ) -> None:
        """Suite result of ``caps_rl.eval.metrics.aggregate`` (``overall`` + ``families``): scalars
        ``eval/ds``, ``eval/sr``, ``eval/rc`` and per family, a per-family table, failure videos
        (``failure_video_<i>``) and the key-frame probe PNGs of the failures (``failure_probe_<i>``)."""
        overall = result.get("overall", {})
        scalars = {
            f"{prefix}/{k}": overall.get(k)
            for k in ("ds", "sr", "rc", "collisions", "offroad", "timeouts")
        }
        for fam, summary in result.get("families", {}).items():
            for k in ("ds", "sr", "rc"):
                scalars[f"{prefix}/{k}/{fam}"] = summary.get(k)
        scalars = {k: v for k, v in scalars.items() if _scalar(v) is not None}
        self.log_scalars(round_idx, scalars)
        if self._run is None:
            return
        import wandb

        cols = ["family", "n", "ds", "sr", "rc", "collisions", "offroad", "timeouts"]
        rows = [
            [fam] + [s.get(c) for c in cols[1:]] for fam, s in result.get("families", {}).items()
        ]
        rows.append(["overall"] + [overall.get(c) for c in cols[1:]])
        payload: dict[str, Any] = {
            STEP_KEY: int(round_idx),
            f"{prefix}/families": wandb.Table(columns=cols, data=rows),
        }
        for i, path in enumerate(videos):
            if path and os.path.isfile(path):
                payload[f"{prefix}/failure_video_{i}"] = wandb.Video(
                    path, caption=os.path.basename(path), format="gif"
                )
        for i, path in enumerate(images):
            if path and os.path.isfile(path):
                payload[f"{prefix}/failure_probe_{i}"] = wandb.Image(
                    path, caption=os.path.basename(path)
                )
        self._run.log(payload)

    # --- checkpoints --------------------------------------------------------------------------------
    def log_checkpoint(self, path: str, round_idx: int) -> None:
        """``path`` (a file or folder) as a model artifact of this run, alias ``round_<r>``.

        Files are added with the immutable policy: nothing is copied; they must stay where they are
        until ``wandb sync`` (the trainer never deletes its model files).
        """
        if self._run is None or not self.artifacts:
            return
        import wandb

        art = wandb.Artifact(
            f"checkpoint-{self.run_id}", type="model", metadata={"round": int(round_idx)}
        )
        if os.path.isdir(path):
            for name in sorted(os.listdir(path)):
                full = os.path.join(path, name)
                if os.path.isfile(full):
                    art.add_file(full, name=name, policy="immutable")
        else:
            art.add_file(path, policy="immutable")
        self._run.log_artifact(art, aliases=[f"round_{int(round_idx)}", "latest"])

    def summary(self, values: Mapping[str, Any]) -> None:
        if self._run is not None:
            for k, v in values.items():
                self._run.summary[k] = v

    def finish(self, exit_code: int = 0) -> None:
        if self._run is not None:
            self._run.finish(exit_code=exit_code)
            self._run = None
        if self._data_dir_set:
            os.environ.pop("WANDB_DATA_DIR", None)
            self._data_dir_set = False


def make_logger(
    cfg, run_dir: str, config: Mapping | None = None, run_id: str | None = None
) -> RunLogger:
    """A ``RunLogger`` from a ``caps_rl.config.LoggerConfig`` (mode resolved against $WANDB_MODE)."""
    from caps_rl.config import logger_mode

    return RunLogger(
        mode=logger_mode(cfg),
        dir=cfg.dir or run_dir,
        project=cfg.project,
        name=cfg.name or os.path.basename(os.path.abspath(run_dir)),
        config=config,
        run_id=run_id,
        entity=cfg.entity,
        artifacts=cfg.artifacts,
    )


__all__ = ["GROUPS", "RunLogger", "draw_scene", "make_logger", "render_scene", "render_scenes"]
