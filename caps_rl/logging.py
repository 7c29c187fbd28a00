"""W&B dashboard of a continual run: scalars per round, cluster media, eval tables, videos, checkpoints.

Offline by default and never needs an account (``wandb sync <run_dir>/wandb/offline-run-*`` uploads
later); ``logger.mode=disabled`` (or ``WANDB_MODE=disabled``) turns every call into a no-op. The
run is created through TorchRL's ``WandbLogger`` (config, ``resume="allow"`` by id), but scalars
go straight to ``run.log`` with ``round`` as the x-axis of every group (``define_metric``): TorchRL's
per-group step counters would give each group its own x-axis instead.

Groups: ``collect/``, ``stage1/``, ``stage2/``, ``sampler/``, ``eval/``. The run id is kept by the
caller (in the checkpoint) and passed back on resume, so a resumed run continues the same W&B run.

The cluster table's bird's-eye images are drawn by ``caps_rl.sim.render``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from torchrl.record.loggers.wandb import WandbLogger

from caps_rl.config import logger_mode
from caps_rl.sim.render import render_scenes

GROUPS = ("collect", "stage1", "stage2", "sampler", "clusters", "eval")  # clusters: diagnostics
STEP_KEY = "round"


# ----------------------------------------------------------------------------- bird's-eye images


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


__all__ = ["GROUPS", "RunLogger", "make_logger"]
