"""ContinualTrainer: the continual DAgger loop of caps-rl, crash-safe round by round.

A round r (docs/design.md, "The loop"):
1. **collect** ``collect.episodes_per_round`` episodes of ``train_mix`` in worker processes (or Ray),
   the expert driving an episode with probability beta_r and the learned planner otherwise; every
   state labelled with the expert's plan, hindsight futures filled at episode end. Each new episode
   gets its cluster ids from the current clusterer at once, then goes into the buffer (non-finite
   samples refused and counted); with ``collect.selective.enabled`` the samples of clusters that
   already fill the buffer are thinned first (``caps_rl.data.selective``).
2. **stage I** every ``stage1.every`` rounds (always in round 0): warm-started re-fit of the stage I
   model (or the k-means of a trajectory baseline), then the whole buffer re-clustered and the
   sampler updated.
3. **stage II**: planner steps with the configured sampler.
4. **evaluate** on ``eval.suite`` every ``eval.every`` rounds (and ``eval.final_suite`` once at the
   end if ``eval.final``).
5. **checkpoint**: the round's new samples as an immutable data log, then the models, optimisers,
   TorchRL's writer and sampler dumps, the cluster ids, counters, the per-round history and the
   W&B run id, written to a temp directory renamed to ``checkpoints/round_XXXX`` only when complete
   (``caps_rl.train.checkpointing``). No RNG state: every phase is seeded from (seed, round, label)
   (``caps_rl.run.seeding``). A crash at any point leaves the last complete round; re-running with
   the same ``run_dir`` (or ``resume=true``) loads it and redoes the interrupted round with the same
   episode ids, so no sample of a completed round is lost or duplicated.

The run directory's layout: ``caps_rl.run.state``. What a run prints and writes at its end:
``caps_rl.train.summary``.
"""

from __future__ import annotations

import glob
import json
import os
import random
import shutil
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from caps_rl.checkpoint import (
    write_json_atomic,
)
from caps_rl.clustering.caps import VQClusterer
from caps_rl.config import (
    ConfigError,
    TrainConfig,
    as_dict,
    beta_at,
    check_resume,
    logger_mode,
    stage1_config,
    to_config,
)
from caps_rl.data.buffer import (
    add_samples,
    finite_mask,
    stored_column,
)
from caps_rl.data.collect import (
    CollectorConfig,
    CollectStats,
    EpisodeCollector,
    in_episode_order,
    worker_settings,
)
from caps_rl.data.selective import CaptureStats, keep_draws, keep_probability
from caps_rl.eval.closed_loop import eval_specs, evaluate_spec, evaluate_suite
from caps_rl.logging import RunLogger, make_logger
from caps_rl.models.planner import Planner, PlannerConfig, Stage1Model
from caps_rl.run import seeding
from caps_rl.run.seeding import (
    EPISODE_STRIDE,
    round_specs,
    seed_phase,
)
from caps_rl.run.state import (
    RunIOError,
    check_free_space,
    is_write_failure,
)
from caps_rl.sim.contract import UNLABELLED
from caps_rl.sim.perception import perception_kwargs
from caps_rl.stops import StopGuard, StopRequested
from caps_rl.train.checkpointing import RoundCheckpoints
from caps_rl.train.clusters import buffer_cluster_stats, make_strategy, pick_examples, plans_of
from caps_rl.train.common import make_ema, make_optimizer, phase_settings
from caps_rl.train.stage1 import run_stage1
from caps_rl.train.stage2 import run_stage2
from caps_rl.train.summary import RunReport


class ContinualTrainer(RoundCheckpoints, RunReport):
    """The continual DAgger run of a ``TrainConfig`` (see module docstring).

    cfg: a TrainConfig, DictConfig or dict (validated here, before anything is written).
    env_kwargs: extra arguments of the collection env (picklable; tests inject a scenario factory).
    print_fn: where phase lines and the summary go.
    """

    def __init__(
        self,
        cfg: Any,
        *,
        env_kwargs: Mapping[str, Any] | None = None,
        print_fn: Callable[[str], None] = print,
    ) -> None:
        self.cfg: TrainConfig = to_config(cfg)
        if self.cfg.offline.dataset is not None:
            raise ConfigError(
                "offline.dataset",
                f"{self.cfg.offline.dataset!r} makes this an offline grid cell: run it with "
                "scripts/benchmark.py (caps_rl.experiments.offline_cell), not as a continual run",
            )
        self.resume_from = check_resume(self.cfg)
        # the learner's perception (collection and every evaluation; {} = privileged)
        self.perception_kwargs = perception_kwargs(self.cfg.perception, self.cfg.noise)
        self.env_kwargs = {**self.perception_kwargs, **dict(env_kwargs or {})}
        self.print = print_fn
        self.run_dir = os.path.abspath(self.cfg.run_dir)
        self.device = torch.device(self.cfg.device)
        # counters (all restored on resume)
        self.round = 0  # next round to run
        self.samples_written = 0  # ever inserted (the buffer keeps the newest `capacity`)
        self.refused = 0  # non-finite samples refused at insertion, ever
        self.dropped = 0  # episodes dropped (env raised / worker died), ever
        self.stage1_fitted = False
        self.history: list[dict] = []
        self.data_rounds: dict[int, tuple[int, int]] = {}  # round -> global write range [w0, w1)
        self.checkpoint_written: dict[int, int] = {}  # checkpoint round -> samples_written then
        self._round_slots: list[torch.Tensor] = []
        self._round_w0 = 0
        self.final_eval: dict | None = None
        self.run_id: str | None = None
        self.resumed_at: int | None = None
        self.logger = None
        self._wandb_mode, self._wandb_path = "disabled", "disabled"
        self._episode_collector = None
        self._guard = StopGuard()  # replaced by the active one while run() runs
        self._active_round = 0  # the round run_round is in (for the stop message)
        self._check_frozen()
        self._build()

    def _build(self) -> None:
        cfg = self.cfg
        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        np.random.seed(cfg.seed % 2**32)
        random.seed(cfg.seed)
        m = cfg.model
        self.planner_cfg = PlannerConfig(
            encoder=replace(m.encoder, use_future=False), decoder=m.decoder
        )
        self.planner = Planner(self.planner_cfg).to(self.device)
        self.planner_opt = make_optimizer(self.planner, cfg.stage2)  # fused AdamW where it can
        self.planner_ema = make_ema(self.planner, cfg.stage2.ema_decay)  # None: raw weights
        self.strategy = make_strategy(cfg)
        self.stage1_model = None
        self.stage1_opt = None
        sel = cfg.collect.selective
        self.capture = sel if sel.enabled else None  # selective capture's settings, or None
        self._capture_stats = None  # CaptureStats of the round being collected
        # a sampler without cluster ids of its own gets a CAPS stage I for selective capture only
        self.capture_stage1 = self.capture is not None and self.strategy.labels is None
        if self.strategy.needs_stage1 or self.capture_stage1:
            s1 = stage1_config(m, self.strategy.stage1_variant or "caps")
            self.stage1_model = Stage1Model(s1).to(self.device)
            self.stage1_opt = make_optimizer(self.stage1_model, cfg.stage1)

    @property
    def deployed(self):
        """The planner that collects, is evaluated and saved: the weights' moving average when
        ``stage2.ema_decay`` > 0, else the trained weights themselves."""
        return self.planner if self.planner_ema is None else self.planner_ema.module

    @property
    def has_stage1(self) -> bool:
        """Whether this run has a stage I (VQ re-fit or k-means) that clusters the buffer: the
        sampler's own, or the one selective capture fits for a sampler without clusters."""
        return self.strategy.labels is not None or self.stage1_model is not None

    # ------------------------------------------------------------------ labelling
    def label(self, samples: TensorDictBase) -> torch.Tensor:
        """Cluster ids (int16 [B]) of new samples from the current clusterer; -1 before its first fit."""
        if self.capture_stage1 and self.stage1_fitted:  # the capture-only stage I's codes
            bs = self.cfg.stage1.relabel_batch_size
            return VQClusterer(self.stage1_model, batch_size=bs).assign(samples)
        return self.strategy.label(samples)

    def _capture(
        self, samples: TensorDictBase, ids: torch.Tensor, ok: torch.Tensor
    ) -> torch.Tensor:
        """Selective capture of labelled new samples: bool [B], False for the samples it drops.

        Only finite samples are offered (the others stay for ``add_samples`` to refuse and count);
        the shares are the buffer's as it stands, the draws a function of (seed, episode, step).
        """
        sel = self.capture
        stored = (
            stored_column(self.rb, "cluster_id").long()
            if len(self.rb)
            else torch.zeros(0, dtype=torch.long)
        )
        counts = torch.bincount(stored[stored >= 0], minlength=self.cfg.sampler.num_clusters)
        offered = ids[ok]
        p = keep_probability(offered, counts, sel.target_share, sel.min_keep)
        u = keep_draws(
            self.cfg.seed, samples.get(("meta", "episode"))[ok], samples.get(("meta", "step"))[ok]
        )
        kept = u < p
        if self._capture_stats is not None:
            self._capture_stats.add(offered, kept, p)
        keep = torch.ones(samples.batch_size[0], dtype=torch.bool)
        keep[ok] = kept
        return keep

    def insert(self, samples: TensorDictBase) -> tuple[int, int]:
        """Label and add samples [B] to the buffer; (added, refused) (non-finite ones are refused)."""
        samples = samples.clone()
        ok = finite_mask(samples)
        ids = torch.full((samples.batch_size[0],), UNLABELLED, dtype=torch.int16)
        if bool(ok.any()):
            ids[ok] = self.label(samples[ok])
        samples.set("cluster_id", ids)
        if self.capture is not None:
            keep = self._capture(samples, ids, ok)
            if not bool(keep.any()):
                return 0, 0  # the whole episode thinned away (it held no non-finite sample)
            if not bool(keep.all()):
                samples = samples[keep]
        check_free_space(
            os.path.join(self.run_dir, "buffer") if len(self.rb) else self.run_dir,
            samples.bytes(),
            "the live replay buffer",
        )
        res = add_samples(self.rb, samples)
        if res.added:
            self._round_slots.append(res.index.reshape(-1).long().cpu())
        self.samples_written += res.added
        self.refused += res.refused
        return res.added, res.refused

    # ------------------------------------------------------------------ phases
    def _phase(self, r: int, label: str, text: str | None = None) -> None:
        """Announce a phase of round r (``text``, default its label) and seed it from its label
        (``seeding.seed_phase``): what is printed does not change what is drawn."""
        self.print(f"[round {r}] {text or label}")
        sys.stdout.flush()
        seed_phase(self.cfg.seed, r, label)

    def _collector(self):
        """The persistent collection workers (started on first use, kept between rounds)."""
        if self._episode_collector is None:
            c = self.cfg.collect
            ccfg = CollectorConfig(
                **worker_settings(c),
                seed=self.cfg.seed * 7919,
                progress=self.cfg.progress,
                # the learner's plans on `device` (a GPU with device=cuda) in worker processes;
                # Ray's remote collectors are given no GPU and plan on their CPUs
                device=self.cfg.device if c.backend == "process" else "cpu",
            )
            self._episode_collector = EpisodeCollector(
                ccfg, planner_cfg=self.planner_cfg, env_kwargs=self.env_kwargs
            )
        return self._episode_collector

    def close(self) -> None:
        """Stop the collection workers (idempotent)."""
        if self._episode_collector is not None:
            self._episode_collector.close()
            self._episode_collector = None

    def collect(self, r: int) -> dict:
        """Collect round r's episodes; they enter the buffer in episode-id order (not in the order
        the workers finish them), so the same samples land in the same slots for any number of
        workers and any timing."""
        cfg = self.cfg
        self._capture_stats = CaptureStats() if self.capture is not None else None
        beta = beta_at(cfg.collect.beta, r)
        specs = round_specs(cfg.seed, r, cfg.collect.episodes_per_round)
        ids = [r * EPISODE_STRIDE + i for i in range(len(specs))]
        stats = CollectStats()
        added = refused = 0
        planner = self.deployed if beta < 1.0 else None
        was_training = self.deployed.training
        self.deployed.eval()
        try:
            results = self._collector().collect(
                specs, episode_ids=ids, beta=beta, planner=planner, stats=stats
            )
            for result in in_episode_order(results, ids):
                if result.samples is not None:
                    a, f = self.insert(result.samples)
                    added += a
                    refused += f
        finally:
            self.deployed.train(was_training)
        self.dropped += stats.dropped
        d = stats.as_dict()
        out = {f"collect/{k}": v for k, v in d.items()}
        out.update(
            {
                "collect/beta": beta,
                "collect/added": added,
                "collect/refused": refused,
                "collect/buffer_size": len(self.rb),
                "collect/samples_written": self.samples_written,
                "collect/overwritten": self.samples_written - len(self.rb),
                "collect/dropped_total": self.dropped,
                "collect/refused_total": self.refused,
                "collect/steps_per_s": d["samples_per_s"],  # one env step = one replan = one sample
            }
        )
        if self._capture_stats is not None:
            out.update(
                {f"collect/selective/{k}": v for k, v in self._capture_stats.as_dict().items()}
            )
        for e in stats.errors[:5]:
            self.print(f"[round {r}] collect: {e}")
        return out

    def stage1(self, r: int) -> dict:
        """Re-fit the clusterer (warm start) on the buffer, re-cluster every stored sample."""
        cfg = self.cfg
        if len(self.rb) == 0:
            self.print(f"[round {r}] stage1: empty buffer, skipped")
            return {}
        if self.stage1_model is not None:
            stats = run_stage1(
                self.stage1_model,
                self.rb,
                phase_settings(cfg, cfg.stage1, r, seeding.STAGE1_SALT),
                optimizer=self.stage1_opt,
                strategy=self.strategy,
            )
        else:  # k-means baselines: re-fit on the stored plans
            if len(self.rb) < cfg.sampler.num_clusters:
                self.print(
                    f"[round {r}] stage1: {len(self.rb)} samples < {cfg.sampler.num_clusters} "
                    "clusters; k-means skipped"
                )
                return {}
            t0 = time.perf_counter()
            stats = self.strategy.recluster(
                self.rb, batch_size=cfg.stage1.relabel_batch_size, progress=cfg.progress
            )
            stats["kmeans_s"] = time.perf_counter() - t0
        self.stage1_fitted = True
        return {f"stage1/{k}": v for k, v in stats.items()}

    def stage2(self, r: int) -> dict:
        if len(self.rb) == 0 or self.cfg.stage2.steps == 0:
            return {}
        stats = run_stage2(
            self.planner,
            self.planner_opt,
            self.rb,
            phase_settings(self.cfg, self.cfg.stage2, r, seeding.STAGE2_SALT),
            strategy=self.strategy,
            ema=self.planner_ema,
        )
        return {f"stage2/{k}": v for k, v in stats.items()}

    def sampler_stats(self) -> dict:
        """The buffer's cluster figures for the logger (``clusters.buffer_cluster_stats``)."""
        return buffer_cluster_stats(self.rb, self.cfg.sampler)

    def cluster_examples(
        self, ids: torch.Tensor, clusters: list[int], per_cluster: int
    ) -> dict[int, list]:
        """Up to ``per_cluster`` stored scenes of each cluster (evenly spaced over the buffer)."""
        out: dict[int, list] = {}
        for c, pick in pick_examples(ids, clusters, per_cluster).items():
            td = self.rb.storage.get(pick)
            out[c] = [td[i] for i in range(td.batch_size[0])]
        return out

    def _plans_of(self, examples: Mapping[int, list]) -> dict[int, list]:
        """The deployed planner's plan for each example scene (drawn beside the expert's)."""
        return plans_of(self.deployed, examples, self.device)

    def evaluate(self, r: int, suite_name: str, limit: int | None, prefix: str) -> dict:
        """Closed loop of the current planner over a suite; result dict of ``metrics.aggregate``."""
        cfg = self.cfg
        ckpt = os.path.join(self.run_dir, "models", f"round_{r:04d}", "planner.pt")
        if not os.path.isfile(ckpt):
            self._save_models(r)
        specs = eval_specs(suite_name, limit)
        result = evaluate_suite(
            specs,
            "checkpoint",
            workers=cfg.eval.workers,
            batch=cfg.eval.batch,
            progress=cfg.progress,
            driver_kwargs={"checkpoint": ckpt, **self.perception_kwargs},
        )
        rows = result["scenarios"]
        videos: list[str] = []
        failed = [
            s
            for s, row in zip(specs, rows, strict=True)
            if not row.get("success", False) and row.get("status") == "ok"
        ]
        tag = f"{prefix.replace('/', '_')}_round_{r:04d}"
        video_dir = os.path.join(self.run_dir, "eval", "videos", tag)
        stage1 = os.path.join(os.path.dirname(ckpt), "stage1.pt")
        stage1 = stage1 if os.path.isfile(stage1) else None  # cluster ids on the frames
        probes: list[str] = []
        for spec in failed[: cfg.eval.videos]:
            row = evaluate_spec(
                spec,
                "checkpoint",
                {"checkpoint": ckpt, **self.perception_kwargs},
                video_dir=video_dir,
                stage1=stage1,
                probe_dir=os.path.join(self.run_dir, "eval", "probes", tag)
                if cfg.eval.probes
                else None,
                keyframes=cfg.eval.keyframes,
            )
            if row.get("video"):
                videos.append(row["video"])
            if row.get("probe"):
                probes.append(row["probe"])
        result["videos"] = videos
        result["probes"] = probes
        write_json_atomic(
            os.path.join(self.run_dir, "eval", f"{prefix}_round_{r:04d}.json"), result
        )
        return result

    # ------------------------------------------------------------------ the loop
    def _due_eval(self, r: int) -> bool:
        every = self.cfg.eval.every
        return every > 0 and ((r + 1) % every == 0 or r == self.cfg.rounds - 1)

    def run_round(self, r: int) -> dict:
        cfg = self.cfg
        self._active_round = r
        t0 = time.perf_counter()
        rec: dict[str, Any] = {"round": r}
        self._round_slots = []
        self._round_w0 = self.samples_written
        shutil.rmtree(
            os.path.join(self.run_dir, "models", f"round_{r:04d}"), ignore_errors=True
        )  # a redo
        tick = time.perf_counter()

        def lap(name: str) -> None:
            nonlocal tick
            now = time.perf_counter()
            rec[f"{name}_s"] = now - tick
            tick = now

        self._phase(r, seeding.COLLECT)
        m = self.collect(r)
        lap("collect")
        self.logger.log_scalars(r, m)
        rec.update(
            beta=m["collect/beta"],
            episodes=int(m["collect/episodes"]),
            samples=int(m["collect/added"]),
            dropped=int(m["collect/dropped"]),
            refused=int(m["collect/refused"]),
            collect_sps=float(m["collect/samples_per_s"]),
            expert_share=float(m["collect/expert_share"]),
        )
        if self._capture_stats is not None:
            cs = self._capture_stats
            rec.update(
                selective_offered=cs.offered,
                selective_kept=cs.kept,
                selective_kept_fraction=cs.kept_fraction,
                selective_thinned=cs.thinned(),  # cluster id -> [offered, kept], thinned ones
            )
        if r % cfg.stage1.every == 0 and self.has_stage1:
            self._phase(r, seeding.STAGE1)
            m = self.stage1(r)
            self.logger.log_scalars(r, m)
            rec["stage1_loss"] = m.get("stage1/loss")
            rec["stage1_perplexity"] = m.get("stage1/perplexity")
            lap("stage1")
        st = self.sampler_stats()
        self.logger.log_scalars(r, st["scalars"])
        order = [int(i) for i in np.argsort(-st["counts"], kind="stable") if st["counts"][i] > 0]
        order = order[: cfg.logger.table_clusters]
        if self.logger.enabled:
            examples = self.cluster_examples(st["ids"], order, cfg.logger.cluster_examples)
            self.logger.log_clusters(
                r,
                st["counts"],
                st["probs"],
                st["weights"],
                examples,
                max_clusters=cfg.logger.table_clusters,
                plans=self._plans_of(examples),
            )
        rec["clusters_used"] = int((st["counts"] > 0).sum())
        labelled = int(st["counts"].sum())
        rec["largest_cluster_share"] = float(st["counts"].max() / labelled) if labelled else None
        rec["max_cluster_probability"] = float(st["probs"].max()) if len(st["probs"]) else None
        rec["buffer_cluster_entropy"] = st["composition"]["cluster_entropy"]
        rec["buffer_rare_share"] = st["composition"]["rare_share"]
        if st["diagnostics"] is not None:
            rec["clusters"] = st["diagnostics"]
        lap("sampler_log")
        self._phase(r, seeding.STAGE2)
        m = self.stage2(r)
        lap("stage2")
        self.logger.log_scalars(r, m)
        rec["stage2_loss"] = m.get("stage2/loss")
        rec["draw_rare_share"] = m.get("stage2/draw/rare_share")
        rec["draw_critical_share"] = m.get("stage2/draw/critical_share")
        if self._due_eval(r):
            self._phase(r, seeding.eval_label(cfg.eval.suite))
            result = self.evaluate(r, cfg.eval.suite, cfg.eval.limit, "eval")
            self.logger.log_eval(
                r, result, prefix="eval", videos=result["videos"], images=result["probes"]
            )
            rec.update(
                eval_suite=cfg.eval.suite,
                eval_ds=result["overall"].get("ds"),
                eval_sr=result["overall"].get("sr"),
                eval_rc=result["overall"].get("rc"),
                eval_n=result["overall"].get("n"),
            )
            lap("eval")
        rec["buffer"] = len(self.rb)
        rec["wall_s"] = time.perf_counter() - t0
        self.history.append(rec)
        self.round = r + 1
        self._phase(r, seeding.CHECKPOINT)
        rec["checkpoint_s"] = 0.0
        with self._guard.critical():  # a stop waits for the commit
            folder = self._save_models(r)
            self.save_checkpoint()
        self.logger.log_checkpoint(folder, r)
        lap("checkpoint")
        self.history[-1] = rec
        return rec

    def run(self) -> dict:
        """All remaining rounds, the final evaluation, the summary (printed, returned, summary.json).

        SIGTERM or Ctrl-C stops the run at the next safe point (never inside the checkpoint
        write): workers, Ray and the W&B run are closed and `StopRequested` is raised; the last
        complete round's checkpoint is what the same command resumes from.
        """
        with StopGuard() as self._guard:
            return self._run()

    def _run(self) -> dict:
        cfg = self.cfg
        t_start = time.perf_counter()
        self._open_run_dir()
        if self.resumed_at is not None:
            self.print(
                f"resuming {self.run_dir} after round {self.resumed_at - 1} "
                f"({len(self.rb)} samples in the buffer)"
            )
        final_path = os.path.join(self.run_dir, "eval", f"final_round_{cfg.rounds - 1:04d}.json")
        done = self.round >= cfg.rounds and not (cfg.eval.final and not os.path.isfile(final_path))
        if done:  # a finished run re-run: report it, do not open an empty W&B segment
            self.print(
                f"{self.run_dir} already holds all {cfg.rounds} rounds (rounds=N continues it)"
            )
            self.logger = RunLogger("disabled", self.run_dir, run_id=self.run_id)
            self._wandb_mode = logger_mode(cfg.logger)
            segments = sorted(
                glob.glob(os.path.join(self.run_dir, "wandb", f"offline-run-*-{self.run_id}"))
            )
            self._wandb_path = (
                segments[-1] if segments and self._wandb_mode == "offline" else self.run_id
            )
        else:
            self.logger = make_logger(
                cfg.logger, self.run_dir, config=as_dict(cfg), run_id=self.run_id
            )
            self.run_id = self.logger.run_id
            self._wandb_mode, self._wandb_path = self.logger.mode, self.logger.run_path
        exit_code = 1
        stop: StopRequested | None = None
        try:
            for r in range(self.round, cfg.rounds):
                try:
                    rec = self.run_round(r)
                except Exception as exc:
                    if not is_write_failure(exc):
                        raise
                    raise RunIOError(self._write_failure_line(r, exc)) from exc
                self.print(self._round_line(rec))
            if cfg.eval.final and not os.path.isfile(final_path):
                r = cfg.rounds - 1
                self._phase(r, seeding.final_eval_label(cfg.eval.final_suite))
                result = self.evaluate(
                    r, cfg.eval.final_suite, cfg.eval.final_limit, "final"
                )  # writes final_path last
                self.logger.log_eval(
                    r,
                    result,
                    prefix="eval/final",
                    videos=result["videos"],
                    images=result["probes"],
                )
            if cfg.eval.final and os.path.isfile(final_path):
                with open(final_path) as f:
                    overall = json.load(f)["overall"]
                self.final_eval = {k: overall.get(k) for k in ("ds", "sr", "rc", "n")}
                self.final_eval["suite"] = cfg.eval.final_suite
            summary = self.summary(time.perf_counter() - t_start)
            self.logger.summary(
                {
                    "rounds": summary["rounds"],
                    "samples_written": summary["samples_written"],
                    "clusters_used": summary["clusters_used"],
                }
            )
            exit_code = 0
        except StopRequested as exc:
            stop, exit_code = exc, exc.exit_code
            self._guard.hold()  # a second signal must not cut the clean-up short
            self.print(f"{exc}: stopping (closing workers and the W&B run)")
        finally:
            self.close()
            self.logger.finish(exit_code=exit_code)
        if stop is not None:
            self.print(self._stopped_line(stop))
            raise stop
        self.print(self.format_summary(summary))
        return summary


def run(cfg: Any, **kwargs: Any) -> dict:
    """Build a ContinualTrainer for ``cfg`` and run it (what ``scripts/continual_train.py`` calls)."""
    return ContinualTrainer(cfg, **kwargs).run()


__all__ = ["ContinualTrainer", "EPISODE_STRIDE", "eval_specs", "round_specs", "run"]
