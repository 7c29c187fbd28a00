"""The offline CAPS pipeline as the paper runs it: expert data -> stage I -> cluster ids -> stage II.

`collect_dataset(cfg)` is `scripts/collect.py`: expert-driven episodes of a suite into a buffer
directory, saved atomically every `save_every` episodes, so a re-run with the same config continues
where the last save left off. `train_offline(cfg)` is `scripts/train_offline.py`: load the data with
the chosen sampler, stage I (for the CAPS variants) or k-means (endpoint, anchor), cluster ids
written into the (live copy of the) buffer, stage II, and one checkpoint dict in `RUN/checkpoint.pt`
(planner, optimiser, stage I model, config, counters, sampler state, cluster ids) that
`scripts/evaluate.py policy=checkpoint checkpoint=RUN/checkpoint.pt` can drive.

The config schemas are dataclasses in Hydra's ConfigStore (unknown key or wrong type: an error at
compose time); `validate_*` check values and paths before anything is written (ConfigError, a
ValueError naming the key).
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf

from caps_rl.checkpoint import save_checkpoint
from caps_rl.clustering import make_sampler
from caps_rl.clustering.registry import NAMES
from caps_rl.config import (
    ConfigError,
    ModelConfig,
    SamplerConfig,
    check_codes,
    sampler_needs_stage1,
    stage1_config,
)
from caps_rl.data.buffer import is_buffer_dir, read_manifest, scratch_for, stored_column
from caps_rl.data.collect import CollectorConfig, WorkerSettings, worker_settings
from caps_rl.data.dataset import build_dataset, dataset_info, is_dataset_dir, load_dataset
from caps_rl.eval.report import select_specs
from caps_rl.models.files import planner_entries
from caps_rl.models.planner import QUANTIZERS, Planner, PlannerConfig, Stage1Model
from caps_rl.sim.perception import PERCEPTIONS, NoiseParams, noise_params, perception_kwargs
from caps_rl.sim.scenarios import FAMILIES, SUITES
from caps_rl.train.common import make_optimizer
from caps_rl.train.stage1 import Stage1RunConfig, run_stage1
from caps_rl.train.stage2 import Stage2RunConfig, run_stage2

COLLECT_SCHEMA = "collect_schema"
TRAIN_OFFLINE_SCHEMA = "train_offline_schema"
COLLECTION_KIND = "caps-rl-collection"
ENV_RAISED = "env raised"  # EpisodeResult.error of an episode whose simulator raised
CHECKPOINT_NAME = "checkpoint.pt"
MAX_EPISODE_S = 20.0  # [s] longest time limit of a scenario (docs/design.md, "Scenarios")
SAMPLES_PER_EPISODE_MAX = int(math.ceil(MAX_EPISODE_S / 0.2)) + 1  # capacity bound per episode


# --- schemas -------------------------------------------------------------------------------------


@dataclass
class CollectRunConfig(WorkerSettings):
    """`scripts/collect.py`: expert episodes of a suite into a buffer directory (where the
    collection runs: ``WorkerSettings``, the fields a continual run's ``collect`` group shares)."""

    output: str = MISSING  # buffer directory (created; must be empty unless resuming or overwrite)
    suite: str = "train_mix"  # train_mix | bench220 | quick
    episodes: int = 200  # train_mix: episodes drawn
    seed: int = 0  # train_mix: seed of the draw
    families: list[str] | None = None  # keep only these families
    limit: int | None = None  # first n scenarios after the family filter
    capacity: int | None = None  # most samples the dataset may hold (None: no cap)
    # [episodes] per shard: a shard is written once, atomically, when its last episode is in (what
    # a crash can lose); any prefix of the dataset loads (train_offline's `episodes`)
    save_every: int = 25
    overwrite: bool = False  # replace a non-empty output that is not this collection
    progress: bool = True
    # the agents of the stored scenes: privileged (the truth) | noisy (caps_rl.sim.perception); the
    # expert drives on the truth and its labels stay privileged
    perception: str = "privileged"
    noise: NoiseParams = field(default_factory=NoiseParams)


@dataclass
class Stage2Settings:
    """Stage II of train_offline (its number of steps is the top-level `steps`)."""

    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0


@dataclass
class Stage1Settings(Stage2Settings):
    """Stage I of train_offline (caps* samplers): fit, then label the whole buffer."""

    steps: int = 200
    relabel_batch_size: int = 256  # scenes per forward pass when labelling the buffer


@dataclass
class TrainOfflineConfig:
    """`scripts/train_offline.py`: stage I + cluster ids + stage II on a collected buffer."""

    data: str = MISSING  # dataset directory written by scripts/collect.py (never modified)
    episodes: int | None = None  # train on the dataset's first n episodes (None: all of it)
    output: str = MISSING  # run directory: checkpoint.pt, stats.json, config.yaml
    steps: int = 200  # stage II steps (shorthand for stage2.steps)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    stage1: Stage1Settings = field(default_factory=Stage1Settings)
    stage2: Stage2Settings = field(default_factory=Stage2Settings)
    seed: int = 0
    device: str = "cpu"
    threads: int = 0  # torch threads (0: leave torch's default)
    overwrite: bool = False  # replace a non-empty output directory
    progress: bool = True


def register() -> None:
    """Put both schemas in Hydra's ConfigStore (idempotent)."""
    cs = ConfigStore.instance()
    cs.store(name=COLLECT_SCHEMA, node=CollectRunConfig)
    cs.store(name=TRAIN_OFFLINE_SCHEMA, node=TrainOfflineConfig)


def _plain(cfg: Any) -> Any:
    return OmegaConf.to_container(cfg, resolve=True) if OmegaConf.is_config(cfg) else cfg


# --- paths -----------------------------------------------------------------------------------------


def _check_output_path(key: str, value: str) -> Path:
    if not value or not str(value).strip():
        raise ConfigError(key, "must be a directory path, got an empty string")
    path = Path(value).expanduser()
    if path.exists() and not path.is_dir():
        raise ConfigError(key, f"{str(path)!r} exists and is not a directory")
    parent = path.absolute().parent
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir() or not os.access(parent, os.W_OK):
        raise ConfigError(
            key, f"cannot create {str(path)!r}: {str(parent)!r} is not a writable directory"
        )
    return path


def _non_empty(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def _clean_stale(path: Path) -> None:
    """Remove temp/scratch siblings a killed run left next to `path`."""
    parent = path.absolute().parent
    if not parent.is_dir():
        return
    for p in parent.glob(f".{path.name}.*"):
        if p.is_dir() and (".tmp-" in p.name or ".scratch-" in p.name):
            shutil.rmtree(p, ignore_errors=True)


# --- collect ---------------------------------------------------------------------------------------


def select_collect_specs(cfg: CollectRunConfig) -> list:
    return select_specs(cfg.suite, cfg.families, cfg.limit, seed=cfg.seed, episodes=cfg.episodes)


def validate_collect(cfg: CollectRunConfig) -> None:
    if cfg.suite not in SUITES:
        raise ConfigError("suite", f"unknown suite {cfg.suite!r}; valid: {', '.join(SUITES)}")
    if cfg.episodes < 1:
        raise ConfigError("episodes", f"must be >= 1, got {cfg.episodes}")
    if cfg.seed < 0:
        raise ConfigError("seed", f"must be >= 0, got {cfg.seed}")
    if cfg.families is not None:
        bad = [f for f in cfg.families if f not in FAMILIES]
        if bad or not cfg.families:
            raise ConfigError(
                "families",
                f"unknown family {bad[0] if bad else '[]'!r}; valid: {', '.join(FAMILIES)}",
            )
    if cfg.limit is not None and cfg.limit < 1:
        raise ConfigError("limit", f"must be >= 1 (or null), got {cfg.limit}")
    cfg.check_workers("")
    if cfg.capacity is not None and cfg.capacity < 1:
        raise ConfigError("capacity", f"must be >= 1 (or null), got {cfg.capacity}")
    if cfg.save_every < 1:
        raise ConfigError("save_every", f"must be >= 1, got {cfg.save_every}")
    if cfg.perception not in PERCEPTIONS:
        raise ConfigError(
            "perception", f"unknown perception {cfg.perception!r}; valid: {', '.join(PERCEPTIONS)}"
        )
    _check_output_path("output", cfg.output)


def _collection_key(cfg: CollectRunConfig, specs: list) -> dict:
    """What must match for a re-run to continue a collection."""
    return {
        "suite": cfg.suite,
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "families": list(cfg.families) if cfg.families else None,
        "limit": cfg.limit,
        "max_episode_s": cfg.max_episode_s,
        "specs": [[s.family, int(s.seed)] for s in specs],
        # a collection's perception is part of what it is (a privileged key stays as it was)
        **perception_kwargs(cfg.perception, cfg.noise),
    }


def collect_dataset(cfg: Any) -> dict:
    """Run `scripts/collect.py`: build (or continue) the sharded dataset `output`
    (caps_rl.data.dataset); returns the collection summary (also printed by the script)."""
    cfg = cfg if isinstance(cfg, CollectRunConfig) else CollectRunConfig(**_plain(cfg))
    if not isinstance(cfg.noise, NoiseParams):
        try:
            cfg.noise = noise_params(cfg.noise)
        except ValueError as exc:
            m = re.match(r"NoiseParams\.(\w+)", str(exc))
            raise ConfigError(f"noise.{m[1]}" if m else "noise", str(exc)) from None
    validate_collect(cfg)
    specs = select_collect_specs(cfg)
    if not specs:
        raise ConfigError("families", "the suite / families / limit selection holds no scenario")
    out = _check_output_path("output", cfg.output)
    _clean_stale(out)
    ccfg = CollectorConfig(
        **worker_settings(cfg),
        beta=1.0,
        seed=cfg.seed,
        progress=cfg.progress,
    )
    config = asdict(cfg)
    config.pop("progress")
    try:
        return build_dataset(
            out,
            specs,
            _collection_key(cfg, specs),
            collect_cfg=ccfg,
            shard_episodes=cfg.save_every,
            env_kwargs=perception_kwargs(cfg.perception, cfg.noise),
            config=config,
            overwrite=cfg.overwrite,
            max_samples=cfg.capacity,
            log=(lambda msg: print(msg, flush=True)) if cfg.progress else (lambda msg: None),
        )
    except ValueError as exc:
        what, _, rest = str(exc).partition(": ")
        if what in ("output", "capacity"):
            raise ConfigError(what, rest) from None
        raise


# --- train offline ---------------------------------------------------------------------------------


def validate_train_offline(cfg: TrainOfflineConfig) -> None:
    if not cfg.data or not (is_dataset_dir(cfg.data) or is_buffer_dir(cfg.data)):
        raise ConfigError(
            "data", f"{cfg.data!r} is not a dataset directory written by scripts/collect.py"
        )
    if cfg.episodes is not None:
        if not is_dataset_dir(cfg.data):
            raise ConfigError(
                "episodes", f"{cfg.data!r} is a single buffer directory: it loads only whole"
            )
        try:
            dataset_info(cfg.data, cfg.episodes)
        except ValueError as exc:
            raise ConfigError("episodes", str(exc).partition(": ")[2]) from None
    if cfg.sampler.name not in NAMES:
        raise ConfigError(
            "sampler.name", f"unknown sampler {cfg.sampler.name!r}; valid: {', '.join(NAMES)}"
        )
    for key, value in (("steps", cfg.steps), ("stage1.steps", cfg.stage1.steps)):
        if value < 0:
            raise ConfigError(key, f"must be >= 0, got {value}")
    for stage in ("stage1", "stage2"):
        sc = getattr(cfg, stage)
        for name in ("batch_size", "relabel_batch_size"):
            if hasattr(sc, name) and getattr(sc, name) < 1:
                raise ConfigError(f"{stage}.{name}", f"must be >= 1, got {getattr(sc, name)}")
        for name in ("lr", "weight_decay", "grad_clip"):
            if getattr(sc, name) < 0:
                raise ConfigError(f"{stage}.{name}", f"must be >= 0, got {getattr(sc, name)}")
    if cfg.sampler.num_clusters < 1:
        raise ConfigError("sampler.num_clusters", f"must be >= 1, got {cfg.sampler.num_clusters}")

    if cfg.model.quantizer not in QUANTIZERS:
        raise ConfigError(
            "model.quantizer",
            f"unknown value {cfg.model.quantizer!r}; valid: {', '.join(QUANTIZERS)}",
        )
    if cfg.model.quantizer == "fsq" and sampler_needs_stage1(cfg.sampler.name):
        # the VQ's n_codes is set to sampler.num_clusters; an FSQ grid cannot be: it must match
        check_codes(cfg.model, cfg.sampler.num_clusters, f"for sampler={cfg.sampler.name}")
    if cfg.sampler.alpha < 0 or cfg.sampler.beta < 0:
        raise ConfigError(
            "sampler.alpha",
            f"alpha and beta must be >= 0, got {cfg.sampler.alpha}, {cfg.sampler.beta}",
        )
    if cfg.threads < 0:
        raise ConfigError("threads", f"must be >= 0, got {cfg.threads}")
    out = _check_output_path("output", cfg.output)
    if Path(cfg.data).absolute() == out.absolute():
        raise ConfigError("output", "must not be the data directory")
    if _non_empty(out) and not cfg.overwrite:
        raise ConfigError(
            "output", f"{str(out)!r} exists and is not empty; pass overwrite=true or choose another"
        )


def _model_configs(cfg: TrainOfflineConfig, variant: str | None):
    """(Stage1Config or None, PlannerConfig) from the shared model sizes."""
    m = cfg.model
    planner_cfg = PlannerConfig(encoder=replace(m.encoder, use_future=False), decoder=m.decoder)
    stage1_cfg = None
    if variant is not None:
        stage1_cfg = stage1_config(m, variant, n_codes=cfg.sampler.num_clusters)
    return stage1_cfg, planner_cfg


def _to_object(cfg: Any) -> TrainOfflineConfig:
    if isinstance(cfg, TrainOfflineConfig):
        return cfg
    if OmegaConf.is_config(cfg):
        try:
            return OmegaConf.to_object(cfg)
        except (ValueError, TypeError) as exc:  # a model dataclass' __post_init__ range check
            raise ConfigError("model", str(exc)) from exc
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainOfflineConfig), cfg))


def train_offline(cfg: Any) -> dict:
    """Run `scripts/train_offline.py`; returns the run summary (stats of both stages, paths)."""
    raw = cfg
    cfg = _to_object(cfg)
    validate_train_offline(cfg)
    out = _check_output_path("output", cfg.output)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    sc = cfg.sampler
    strategy = None
    t_start = time.perf_counter()
    scratch = scratch_for(out)
    try:
        if is_dataset_dir(cfg.data):
            held = dataset_info(cfg.data, cfg.episodes)["samples"]
            capacity = max(held, 1)
        else:  # a single buffer directory (an older collect.py): its own capacity
            held = read_manifest(cfg.data)["len"]
            capacity = read_manifest(cfg.data)["capacity"]
        if held == 0:
            raise ConfigError("data", f"{cfg.data!r} holds no samples")
        strategy = make_sampler(
            sc.name,
            capacity,
            num_clusters=sc.num_clusters,
            alpha=sc.alpha,
            beta=sc.beta,
            weighting=sc.weighting,
            nested_inner=sc.nested_inner,
            unlabelled_priority=sc.unlabelled_priority,
            effective_number_beta=sc.effective_number_beta,
            per_alpha=sc.per_alpha,
            per_beta=sc.per_beta,
            per_eps=sc.per_eps,
            seed=cfg.seed,
        )
        stage1_cfg, planner_cfg = _model_configs(cfg, strategy.stage1_variant)
        rb, data_info = load_dataset(
            cfg.data,
            episodes=cfg.episodes,
            sampler=strategy.sampler,
            batch_size=cfg.stage2.batch_size,
            scratch_dir=scratch,
        )
        if _non_empty(out):  # overwrite=true (validated)
            shutil.rmtree(out)
        out.mkdir(parents=True, exist_ok=True)
        stats: dict[str, Any] = {"samples": len(rb), "sampler": sc.name}
        stage1_model = stage1_opt = None
        s1 = asdict(cfg.stage1)
        common = dict(device=cfg.device, progress=cfg.progress, seed=cfg.seed)
        if strategy.needs_stage1:
            stage1_model = Stage1Model(stage1_cfg)
            run1 = Stage1RunConfig(**{k: s1[k] for k in s1}, **common)
            stage1_opt = make_optimizer(stage1_model, run1)
            stats["stage1"] = run_stage1(
                stage1_model, rb, run1, optimizer=stage1_opt, strategy=strategy
            )
        else:
            t0 = time.perf_counter()
            stats["clustering"] = {
                **strategy.recluster(rb, progress=cfg.progress),
                "wall_s": time.perf_counter() - t0,
            }
        torch.manual_seed(cfg.seed)
        planner = Planner(planner_cfg)
        s2 = {**asdict(cfg.stage2), "steps": cfg.steps}
        run2 = Stage2RunConfig(**s2, **common)
        optimizer = make_optimizer(planner, run2)
        stats["stage2"] = run_stage2(planner, optimizer, rb, run2, strategy=strategy)
        if strategy.labels is not None:
            stats["sampler_stats"] = _sampler_scalars(strategy.sampler)
        stats["wall_s"] = time.perf_counter() - t_start
        config = _plain(raw) if OmegaConf.is_config(raw) else asdict(cfg)
        checkpoint = {
            **planner_entries(planner),
            "optimizer": optimizer.state_dict(),
            "stage1_cfg": asdict(stage1_cfg) if stage1_cfg is not None else None,
            "stage1": stage1_model.state_dict() if stage1_model is not None else None,
            "stage1_optimizer": stage1_opt.state_dict() if stage1_opt is not None else None,
            "config": config,
            "counters": {
                "stage1_steps": cfg.stage1.steps if stage1_model is not None else 0,
                "stage2_steps": cfg.steps,
                "samples": len(rb),
                "data": str(Path(cfg.data).absolute()),
                "data_episodes": data_info.get("episodes"),
            },
            "sampler": {
                "name": sc.name,
                "state": strategy.sampler.state_dict(),
                "strategy": strategy.state_dict(),
            },
            "cluster_ids": stored_column(rb, "cluster_id"),
            "stats": stats,
        }
        path = save_checkpoint(out / CHECKPOINT_NAME, checkpoint)
        with open(out / "stats.json", "w") as f:
            json.dump(stats, f, indent=1, default=float)
        OmegaConf.save(OmegaConf.create(config), out / "config.yaml")
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return {"checkpoint": str(path), **stats}


def _sampler_scalars(sampler) -> dict[str, float]:
    stats = getattr(sampler, "stats", None)
    if stats is None:
        return {}
    return {k: v for k, v in stats().items() if not isinstance(v, list)}


__all__ = [
    "CHECKPOINT_NAME",
    "CollectRunConfig",
    "Stage1Settings",
    "Stage2Settings",
    "TrainOfflineConfig",
    "collect_dataset",
    "register",
    "train_offline",
    "validate_collect",
    "validate_train_offline",
]
