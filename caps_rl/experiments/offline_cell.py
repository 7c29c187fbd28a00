"""One offline grid cell: the paper's setting on a fixed dataset (stage I once, stage II once).

The continual cells of the `bench` preset collect their own data; an offline cell (a preset whose
``offline.dataset`` is set) reads the first ``offline.episodes`` episodes of a fixed dataset built
by ``scripts/collect.py`` (caps_rl.data.dataset), then, with the variant's sampler:

1. stage I on the whole dataset (the samplers that need it: a fresh stage I of the variant's
   design, ``stage1.steps`` x ``stage1.batch_size`` uniform draws, then every sample labelled), or
   k-means for the trajectory baselines;
2. stage II, ``stage2.steps`` x ``stage2.batch_size`` draws through the sampler; with
   ``offline.uniform_first`` = f > 0, the first f of the steps draw uniformly and the sampler takes
   over for the rest (deferred re-weighting, Cao et al. 2019). After each step count listed in
   ``offline.snapshots`` the deployed planner is saved too (``planner_step<n>.pt``): the learning
   curve. The optimiser's learning rate is constant, so the snapshot after n steps is the planner
   an n-step cell trains, draw for draw (for the plain samplers; a deferred cell's switch point
   moves with its length).

A cell whose stage I another cell has already fitted (``stage1_from``: the grid passes the other
offline cells of its runs folder) copies that fit instead of fitting it again, when the two configs
differ only in keys stage I never reads (``STAGE1_FREE_KEYS``: the stage II budget, its curve and
deferral, where the cell lives). Stage I is seeded by the cell's seed alone, so the copy is the fit
it would have made, bit for bit on one machine: caps, caps_deferred and the caps learning curve of
one seed and size share one stage I.

Crash-safe by phase: stage I's model and cluster ids, then the planner, are written atomically
into the run dir as each phase ends, with the config they belong to; a re-run of the same cell
skips the finished phases (the phases are seeded from the cell's seed alone, so a re-run redoes
an interrupted phase bit for bit on one machine). Stage I, up to an hour at the largest rung, also
leaves a progress checkpoint every ``offline.stage1_save_every`` steps (``stage1_progress.pt``:
model, optimiser, generators, running statistics); a re-run continues the fit from it and ends
where the uninterrupted fit ends, bit for bit on one machine. Another config in the same run dir
is refused.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch
from torchrl.data import RandomSampler, TensorDictReplayBuffer

from caps_rl.checkpoint import save_checkpoint, write_json_atomic
from caps_rl.clustering.diagnostics import cluster_diagnostics, headline
from caps_rl.config import ConfigError, TrainConfig, as_dict, stage1_config
from caps_rl.data.buffer import stored_column, write_clusters
from caps_rl.data.dataset import dataset_info, is_dataset_dir, load_dataset_view
from caps_rl.models.files import load_stage1, planner_entries, trained_perception_entry
from caps_rl.models.planner import Planner, PlannerConfig, Stage1Model
from caps_rl.run import seeding
from caps_rl.run.state import REPO_ROOT
from caps_rl.stops import StopGuard
from caps_rl.train.clusters import make_strategy
from caps_rl.train.common import make_ema, make_optimizer, phase_settings
from caps_rl.train.stage1 import run_stage1
from caps_rl.train.stage2 import run_stage2

DATA_ENV = "CAPS_RL_DATA"  # where named datasets live (default: <repo>/data)
CELL_CONFIG = "offline_cell.json"
STAGE1_FILE, IDS_FILE = "stage1.pt", "cluster_ids.pt"
SCRATCH_NAME = "buffer"  # .buffer.scratch-*: a live buffer's copy of the dataset (before the view)
STAGE1_PROGRESS_FILE = "stage1_progress.pt"  # stage I's mid-fit checkpoint (removed at its end)
# the config keys that change no result of the cell (how it shows and checkpoints its progress):
# a re-run may set them otherwise in the same run dir
RUN_FREE_KEYS = (("progress",), ("offline", "stage1_save_every"))
# the config keys a stage I fit never reads: two cells that differ only here fit the same stage I
STAGE1_FREE_KEYS = (
    ("run_dir",),
    *RUN_FREE_KEYS,
    ("stage2", "steps"),
    ("offline", "uniform_first"),
    ("offline", "snapshots"),
)


def datasets_dir() -> Path:
    return Path(os.environ.get(DATA_ENV) or REPO_ROOT / "data")


def dataset_path(name: str) -> Path:
    """A dataset's directory: ``name`` itself if it is a path to one, else ``$CAPS_RL_DATA/name``."""
    given = Path(name).expanduser()
    if given.is_absolute() or is_dataset_dir(given):
        return given
    return datasets_dir() / name


def check_dataset(cfg: TrainConfig) -> Path:
    """The cell's dataset directory, checked to hold ``offline.episodes`` episodes; a ConfigError
    naming ``offline.dataset`` (with the command that builds it) or ``offline.episodes``."""
    path = dataset_path(cfg.offline.dataset)
    if not is_dataset_dir(path):
        raise ConfigError(
            "offline.dataset",
            f"{str(path)!r} is not a dataset (set ${DATA_ENV} or build it: "
            f"{cfg.offline.build or 'scripts/collect.py suite=train_mix ... output=' + str(path)})",
        )
    try:
        dataset_info(path, cfg.offline.episodes)
    except ValueError as exc:
        raise ConfigError("offline.episodes", str(exc).partition(": ")[2] or str(exc)) from None
    return path


def _write_atomic(path: Path, obj: Any) -> None:
    """A phase's output, JSON or torch, through caps_rl.checkpoint's atomic writers."""
    if path.suffix == ".json":
        write_json_atomic(str(path), obj)
    else:
        save_checkpoint(path, obj)


def _without(config: dict, paths: Iterable[tuple[str, ...]]) -> dict:
    """``config`` (``offline_cell.json``'s form: JSON values) less the keys at ``paths``."""
    key = json.loads(json.dumps(config, default=str))
    for path in paths:
        node = key
        for k in path[:-1]:
            node = node.get(k, {})
        node.pop(path[-1], None)
    return key


def stage1_key(config: dict) -> dict:
    """A cell's config (``offline_cell.json``'s form) less ``STAGE1_FREE_KEYS``."""
    return _without(config, STAGE1_FREE_KEYS)


def find_stage1(config: dict, candidates: Iterable[Path], samples: int) -> Path | None:
    """The run dir of another cell whose finished stage I this cell's config would fit: the same
    ``stage1_key`` and cluster ids for ``samples`` samples (the first such, in the given order)."""
    mine = stage1_key(config)
    for other in candidates:
        other = Path(other)
        saved = other / CELL_CONFIG
        if not (
            (other / STAGE1_FILE).is_file() and (other / IDS_FILE).is_file() and saved.is_file()
        ):
            continue
        try:
            same = stage1_key(json.loads(saved.read_text())) == mine
        except (OSError, ValueError):  # a half-written or foreign file: not a donor
            continue
        if same and len(torch.load(other / IDS_FILE, weights_only=True)) == samples:
            return other
    return None


def train_offline_cell(cfg: TrainConfig, print_fn=print, stage1_from: Iterable[Path] = ()) -> dict:
    """Train one offline cell into ``cfg.run_dir``; returns ``{"history": [record], "planner":
    path, "dataset": {...}}`` (one record: the phases' figures, as a trainer round's).
    ``stage1_from``: run dirs of other cells whose stage I this one may copy (``find_stage1``).

    The samples are read through `load_dataset_view` (the dataset's flat copy, shared by every
    cell of every rung, built by the first cell that needs it). SIGTERM or Ctrl-C raises
    `StopRequested` at once (after the file being written, never inside it); a re-run of the same
    cell continues from what was written."""
    with StopGuard() as guard:
        return _train_cell(cfg, print_fn, stage1_from, guard)


def _train_cell(cfg: TrainConfig, print_fn, stage1_from: Iterable[Path], guard: StopGuard) -> dict:
    def write(file: Path, obj: Any) -> None:
        with guard.critical():  # a stop waits for the file: each is whole or absent
            _write_atomic(file, obj)

    path = check_dataset(cfg)
    run_dir = Path(cfg.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    mine = as_dict(cfg)
    saved = run_dir / CELL_CONFIG
    if saved.is_file():
        if _without(json.loads(saved.read_text()), RUN_FREE_KEYS) != _without(mine, RUN_FREE_KEYS):
            raise ConfigError(
                "run_dir", f"{str(run_dir)!r} holds an offline cell of another config"
            )
    else:
        write(saved, mine)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    rec: dict[str, Any] = {"round": 0}
    t0 = time.perf_counter()
    for stale in run_dir.glob(f".{SCRATCH_NAME}.scratch-*"):  # left by a try of an older version
        shutil.rmtree(stale, ignore_errors=True)
    info = dataset_info(path, cfg.offline.episodes)
    strategy = make_strategy(replace(cfg, buffer=replace(cfg.buffer, capacity=info["samples"])))
    rb, _ = load_dataset_view(
        path,
        episodes=cfg.offline.episodes,
        sampler=strategy.sampler,
        batch_size=cfg.stage2.batch_size,
        log=print_fn,
    )
    rec.update(buffer=len(rb), samples=len(rb), load_s=time.perf_counter() - t0)
    print_fn(f"[offline] {path.name}: {info['episodes']} episodes, {len(rb)} samples")
    m = cfg.model
    torch.manual_seed(cfg.seed)
    tick = time.perf_counter()
    s1_file, ids_file = run_dir / STAGE1_FILE, run_dir / IDS_FILE
    if strategy.needs_stage1 and not (s1_file.is_file() and ids_file.is_file()):
        others = [d for d in stage1_from if Path(d).resolve() != run_dir.resolve()]
        donor = find_stage1(mine, others, len(rb))
        if donor is not None:  # the same fit, made by another cell: copied, not refitted
            for name in (STAGE1_FILE, IDS_FILE):
                write(run_dir / name, torch.load(donor / name, weights_only=True))
            rec["stage1_from"] = f"{donor.parent.name}/{donor.name}"
            print_fn(f"[offline] stage I of the same fit copied from {donor}")
    if strategy.needs_stage1:
        if s1_file.is_file() and ids_file.is_file():
            model = load_stage1(s1_file)
            ids = torch.load(ids_file, weights_only=True)
            write_clusters(rb, torch.arange(len(rb)), ids)  # and the sampler's counts
            print_fn(f"[offline] stage I done before: {s1_file}")
        else:
            model = Stage1Model(stage1_config(m, strategy.stage1_variant, cfg.sampler.num_clusters))
            opt = make_optimizer(model, cfg.stage1)
            progress_file = run_dir / STAGE1_PROGRESS_FILE
            resume = None
            if progress_file.is_file():
                resume = torch.load(progress_file, weights_only=True)
                rec["stage1_resumed_at"] = int(resume["step"])
                print_fn(f"[offline] stage I resumed after step {resume['step']}")
            stats = run_stage1(
                model,
                rb,
                phase_settings(cfg, cfg.stage1, 0, seeding.STAGE1_SALT),
                optimizer=opt,
                strategy=strategy,
                resume=resume,
                save_every=cfg.offline.stage1_save_every,
                save=lambda state: write(progress_file, state),
            )
            rec["stage1_loss"] = stats.get("loss_last")
            write(s1_file, {"stage1_cfg": asdict(model.cfg), "stage1": model.state_dict()})
            write(ids_file, stored_column(rb, "cluster_id"))
            progress_file.unlink(missing_ok=True)
    elif strategy.labels is not None:  # k-means baselines, the oracle: nothing to train
        strategy.recluster(rb, batch_size=cfg.stage1.relabel_batch_size, progress=cfg.progress)
    rec["stage1_s"] = time.perf_counter() - tick
    ids = stored_column(rb, "cluster_id").long()
    if bool((ids >= 0).any()):
        rec["clusters"] = headline(
            cluster_diagnostics(
                ids,
                stored_column(rb, ("meta", "family")),
                stored_column(rb, ("meta", "critical")),
                cfg.sampler.num_clusters,
                nested_inner=cfg.sampler.nested_inner
                if cfg.sampler.weighting == "nested"
                else None,
            )
        )
    tick = time.perf_counter()
    planner_file = run_dir / "planner.pt"
    if planner_file.is_file():
        print_fn(f"[offline] stage II done before: {planner_file}")
        done = json.loads((run_dir / "stage2.json").read_text())
        rec.update(done)
    else:
        torch.manual_seed(cfg.seed)
        planner = Planner(
            PlannerConfig(encoder=replace(m.encoder, use_future=False), decoder=m.decoder)
        )
        opt = make_optimizer(planner, cfg.stage2)
        ema = make_ema(planner, cfg.stage2.ema_decay)
        steps = cfg.stage2.steps
        first = int(round(cfg.offline.uniform_first * steps))
        deployed = planner if ema is None else ema.module

        trained = trained_perception_entry(cfg.perception, cfg.noise)
        snapshots: dict[str, str] = {}

        def snapshot(offset: int):
            """on_step of a stage II part that starts after ``offset`` steps."""
            wanted = set(cfg.offline.snapshots)

            def on_step(done_steps: int) -> None:
                if offset + done_steps in wanted:
                    file = run_dir / snapshot_name(offset + done_steps)
                    write(file, {**planner_entries(deployed), "trained_perception": trained})
                    snapshots[str(offset + done_steps)] = file.name

            return on_step

        stats: dict[str, Any] = {}
        if first:  # deferred re-weighting: uniform draws from the same storage first
            uniform = TensorDictReplayBuffer(
                storage=rb.storage, sampler=RandomSampler(), batch_size=cfg.stage2.batch_size
            )
            run = {**phase_settings(cfg, cfg.stage2, 0, seeding.STAGE2_SALT), "steps": first}
            stats["uniform"] = run_stage2(planner, opt, uniform, run, ema=ema, on_step=snapshot(0))
        if steps - first:
            salt = seeding.STAGE2_AFTER_UNIFORM_SALT if first else seeding.STAGE2_SALT
            run = {**phase_settings(cfg, cfg.stage2, 0, salt), "steps": steps - first}
            stats["sampler"] = run_stage2(
                planner, opt, rb, run, strategy=strategy, ema=ema, on_step=snapshot(first)
            )
        last = stats.get("sampler") or stats.get("uniform") or {}
        done = {
            "stage2_loss": last.get("loss_last"),
            "draw_rare_share": _mean_draw(stats, "draw/rare_share"),
            "draw_critical_share": _mean_draw(stats, "draw/critical_share"),
            "stage2_draws": steps * cfg.stage2.batch_size,
            "snapshots": snapshots,
        }
        write(run_dir / "stage2.json", done)
        write(planner_file, {**planner_entries(deployed), "trained_perception": trained})
        rec.update(done)
    rec["stage2_s"] = time.perf_counter() - tick
    rec["wall_s"] = time.perf_counter() - t0
    dataset = {
        "name": path.name,
        "episodes": info["episodes"],
        "samples": info["samples"],
        "rare_episodes": info["rare_episodes"],
    }
    snapshots = {int(n): run_dir / f for n, f in (rec.get("snapshots") or {}).items()}
    return {
        "history": [rec],
        "planner": planner_file,
        "dataset": dataset,
        "rounds": 1,
        "snapshots": snapshots,
    }


def snapshot_name(steps: int) -> str:
    """The file of the learning-curve snapshot after ``steps`` stage II steps, in the run dir."""
    return f"planner_step{steps:07d}.pt"


def _mean_draw(stats: dict, key: str) -> float | None:
    """A draw share over both parts of stage II, weighted by their steps."""
    parts = [(s.get(key), s.get("steps", 0)) for s in stats.values() if s.get(key) is not None]
    total = sum(n for _, n in parts)
    if not parts:
        return None
    if not total:
        return parts[-1][0]
    return sum(v * n for v, n in parts) / total


__all__ = [
    "DATA_ENV",
    "check_dataset",
    "dataset_path",
    "datasets_dir",
    "find_stage1",
    "snapshot_name",
    "stage1_key",
    "train_offline_cell",
]
