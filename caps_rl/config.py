"""Typed config schema of the continual DAgger run (``scripts/continual_train.py``).

Dataclasses registered in Hydra's ConfigStore: the yaml in ``configs/continual_train.yaml`` is
merged onto them, so an unknown key or a value of the wrong type fails at compose time with
OmegaConf's message naming the full key. What a type cannot say (ranges, names, consistency
between keys, a missing checkpoint on ``resume=true``) is checked by ``validate``, which raises
``ConfigError`` (a ValueError) naming the key, before the run writes anything.

The model sizes reuse the models' own dataclasses (``EncoderConfig``, ``DecoderConfig``,
``VQConfig``, ``FSQConfig``) so there is one list of model keys; their ``__post_init__`` range checks run when
``to_object`` builds them and are re-raised under the ``model.`` key.
"""

from __future__ import annotations

import os
import re
from dataclasses import asdict, dataclass, field, replace
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from caps_rl.checkpoint import CHECKPOINT_MARKER, latest_checkpoint
from caps_rl.clustering.oracle import ORACLE_CLUSTERS
from caps_rl.clustering.registry import NAMES, STRATEGIES
from caps_rl.data.collect import WorkerSettings
from caps_rl.data.sampler import UNLABELLED_MODES, WEIGHTINGS
from caps_rl.device import DEVICES, is_device
from caps_rl.errors import ConfigError, check_number
from caps_rl.eval.probe import KeyframeRule
from caps_rl.models.decoder import DecoderConfig
from caps_rl.models.encoder import EncoderConfig
from caps_rl.models.fsq import FSQConfig
from caps_rl.models.planner import QUANTIZERS, STAGE1_FUTURES, Stage1Config
from caps_rl.models.rvq import RVQConfig
from caps_rl.models.vq import VQConfig
from caps_rl.sim.perception import PERCEPTIONS, NoiseParams

SCHEMA_NAME = "continual_train_schema"


BETA_SCHEDULES = ("constant", "linear", "exponential")
SAMPLERS = NAMES  # clustering.registry owns the sampler names
LOGGER_MODES = ("offline", "online", "disabled")
EVAL_SUITES = ("quick", "val", "bench220")
# W&B's own spellings of WANDB_MODE -> ours
_WANDB_MODE_ALIASES = {
    "offline": "offline",
    "dryrun": "offline",
    "online": "online",
    "run": "online",
    "disabled": "disabled",
}


# ----------------------------------------------------------------------------- groups


@dataclass
class BetaConfig:
    """DAgger mixing: the expert drives an episode with probability beta_r in round r (beta_0 = 1).

    constant: beta_r = value; linear: beta_r = max(min, 1 - r / decay_rounds);
    exponential: beta_r = max(min, decay ** r).
    """

    schedule: str = "exponential"  # constant | linear | exponential
    value: float = 0.5  # constant
    decay: float = 0.5  # exponential: factor per round
    decay_rounds: int = 4  # linear: rounds until beta reaches min
    min: float = 0.0  # floor of linear / exponential


SELECTIVE_LABELERS = ("auto", "sampler")


@dataclass
class SelectiveConfig:
    """Selective capture (``caps_rl.data.selective``): a new sample of cluster c is kept with
    probability clamp(target_share / share_c, min_keep, 1), share_c = c's share of the buffer."""

    enabled: bool = False
    target_share: float = 0.05  # clusters under this share of the buffer keep every new sample
    min_keep: float = 0.1  # the keep probability never falls below this
    # where the cluster ids come from: auto = the sampler's own (caps*: stage I codes, endpoint /
    # anchor: k-means), and for a sampler without any (uniform, per) a CAPS stage I fitted for
    # capture only (its ids go into the buffer, the sampler ignores them); sampler = only the
    # sampler's own (uniform / per: a config error)
    labeler: str = "auto"


@dataclass
class CollectConfig(WorkerSettings):
    """Closed-loop DAgger collection on ``train_mix``: where it runs (``WorkerSettings``: workers,
    backend, ray_address, envs_per_worker, max_worker_restarts, max_episode_s) and what a round
    collects."""

    episodes_per_round: int = 8
    beta: BetaConfig = field(default_factory=BetaConfig)
    selective: SelectiveConfig = field(default_factory=SelectiveConfig)


@dataclass
class BufferConfig:
    """The on-disk TorchRL buffer (LazyMemmapStorage in ``run_dir/buffer``)."""

    capacity: int = 100_000  # [samples] oldest are overwritten beyond this


@dataclass
class SamplerConfig:
    """How stage II draws samples (``caps_rl.clustering.make_sampler``)."""

    name: str = (
        "caps"  # caps | caps_no_agents | caps_no_agents_map | uniform | endpoint | anchor | per
    )
    num_clusters: int = 64  # K of the VQ codebook / k-means
    alpha: float = 1.0  # priority n_c ** -alpha (1 balanced, 0 uniform)
    beta: float = 0.0  # importance-weight exponent (0: no weights)
    weighting: str = "inverse"  # inverse | effective_number | nested (two-level ids)
    nested_inner: int = 8  # weighting=nested: inner clusters per outer one (ids o * inner + i)
    effective_number_beta: float = 0.999  # b of (1 - b) / (1 - b ** n_c)
    # priority of unlabelled samples (cluster_id -1): "cluster" (pooled as one more cluster), "max"
    # (the rarest live cluster's), or a number >= 0 (absolute per-item priority)
    unlabelled_priority: float | str = "cluster"
    per_alpha: float = 0.6  # sampler=per: TorchRL PrioritizedSampler alpha
    per_beta: float = 0.4  # sampler=per: importance exponent
    per_eps: float = 1e-6  # sampler=per: added to the loss priority


@dataclass
class ModelConfig:
    """Sizes shared by the stage I model and the stage II planner (``caps_rl.models``).

    ``encoder.use_future`` is set by the trainer (True for stage I, False for the planner); the
    sampler's ablations switch off agents / map in the stage I encoder only.
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    quantizer: str = "vq"  # stage I's quantiser: vq (codebook, model.vq) | fsq (grid, model.fsq)
    vq: VQConfig = field(default_factory=VQConfig)
    fsq: FSQConfig = field(default_factory=FSQConfig)  # prod(levels) codes
    rvq: RVQConfig = field(default_factory=RVQConfig)  # quantizer=rvq: outer x inner codes
    vq_weight: float = 1.0  # weight of the quantiser's loss (VQ or FSQ) in stage I
    # what stage I's code encodes (caps_rl.models.planner.Stage1Config): the ego future it sees and
    # rebuilds (hindsight | expert), and conditional VQ (the decoder also gets a past-only token)
    stage1_future: str = "hindsight"
    conditional: bool = False


@dataclass
class Stage1Params:
    """Stage I every ``every`` rounds (always in round 0): warm-started re-fit, then re-cluster."""

    every: int = 1  # [rounds]
    steps: int = 60
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    relabel_batch_size: int = 256  # scenes per forward pass when re-clustering the buffer


@dataclass
class Stage2Params:
    """Stage II planner steps per round with the configured sampler."""

    steps: int = 300
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    # Polyak average of the planner's weights (decay per step, warmed up as min(d, (1+t)/(10+t))),
    # the planner that collects, is evaluated and saved; 0 = the raw weights. A constant-lr snapshot
    # is one draw from the optimiser's noise; closed-loop scores swing with it from seed to seed.
    ema_decay: float = 0.0


@dataclass
class EvalConfig:
    """Closed-loop evaluation of the learned planner."""

    every: int = 1  # [rounds] 0 = never during training
    suite: str = "val"  # choices are made on val; quick is a subset of bench220 (the test set)
    limit: int | None = 11  # n scenarios round-robin over the families (null: all 110 of val)
    final: bool = True  # final_suite once after the last round
    final_suite: str = "val"  # bench220 only for the final tables (scripts/benchmark.py)
    final_limit: int | None = (
        None  # first n bench220 scenarios round-robin over families (null: all 220)
    )
    workers: int = 2
    batch: int = 8  # scenarios a worker drives in lock-step, the planner planning them together
    videos: int = 1  # failed episodes recorded as videos per evaluation (0: none)
    probes: bool = True  # and the key-frame probe PNG of each (needs a stage I model)
    keyframes: KeyframeRule = field(default_factory=KeyframeRule)  # the probe's detection rule


@dataclass
class LoggerConfig:
    """W&B: never needs an account (offline by default, ``wandb sync`` later)."""

    mode: str | None = None  # offline | online | disabled; null: $WANDB_MODE, else offline
    project: str = "caps-rl"
    entity: str | None = None
    name: str | None = None  # run name (default: the run dir's name)
    dir: str | None = None  # where wandb/ goes (default: run_dir)
    cluster_examples: int = 3  # bird's-eye images per cluster in the cluster table
    table_clusters: int = 16  # clusters (largest first) in the table
    artifacts: bool = True  # checkpoints as W&B artifacts


@dataclass
class OfflineConfig:
    """An offline grid cell (caps_rl.experiments.offline_cell): stage I and stage II once on a
    fixed dataset instead of a continual run. Set by the offline presets; null for a continual run."""

    dataset: str | None = None  # a dataset of scripts/collect.py: its name under $CAPS_RL_DATA
    # (default <repo>/data) or a path
    episodes: int | None = None  # its first n episodes (None: all)
    build: str | None = None  # the command that builds the dataset (said when it is missing)
    # deferred re-weighting: this fraction of stage II's steps draws uniformly before the sampler's
    uniform_first: float = 0.0
    # the learning curve: stage II steps (ascending, below stage2.steps) after which the deployed
    # planner is also saved, for the grid to evaluate on val (the last point: the final planner)
    snapshots: list[int] = field(default_factory=list)
    # [steps] stage I's progress checkpoint in the run dir: a crash or stop mid-fit (an hour at the
    # largest rung) redoes at most this many steps; 0: none (the fit restarts from step 0)
    stage1_save_every: int = 1000


@dataclass
class TrainConfig:
    """The whole continual run: ``rounds`` x (collect -> stage I -> stage II -> eval -> checkpoint)."""

    rounds: int = 3
    run_dir: str = "runs/continual"
    resume: bool | None = (
        None  # null: resume when run_dir has a checkpoint; true: it must; false: it must not
    )
    seed: int = 0
    device: str = "cpu"
    threads: int = (
        1  # torch intra-op threads of the trainer process (0: torch's default); 1 is fastest
    )
    # on a shared 2-core machine (OpenMP threads spin-wait when the cores are oversubscribed)
    progress: bool = True  # tqdm bars per phase
    keep_checkpoints: int = 2  # complete round checkpoints kept on disk
    # what the learner's scenes show of the other agents, in collection and in every evaluation:
    # privileged (the truth) | noisy (the detector + tracker of caps_rl.sim.perception, `noise`);
    # the expert and its labels always see the truth
    perception: str = "privileged"
    noise: NoiseParams = field(default_factory=NoiseParams)  # used when perception=noisy
    collect: CollectConfig = field(default_factory=CollectConfig)
    buffer: BufferConfig = field(default_factory=BufferConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    stage1: Stage1Params = field(default_factory=Stage1Params)
    stage2: Stage2Params = field(default_factory=Stage2Params)
    eval: EvalConfig = field(default_factory=EvalConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    offline: OfflineConfig = field(default_factory=OfflineConfig)


def register() -> None:
    """Put the schema in Hydra's ConfigStore (idempotent)."""
    ConfigStore.instance().store(name=SCHEMA_NAME, node=TrainConfig)


# ----------------------------------------------------------------------------- building + checks


def to_config(cfg: Any) -> TrainConfig:
    """A ``TrainConfig`` (dataclasses all the way down) from a DictConfig, a dict or itself.

    Unknown keys / wrong types -> ConfigError naming the full key; the models' own range checks
    (``__post_init__``) are re-raised under ``model.``.
    """
    if isinstance(cfg, TrainConfig):
        obj = cfg
    else:
        try:
            if not OmegaConf.is_config(cfg):
                cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), cfg or {})
            elif OmegaConf.get_type(cfg) is not TrainConfig:
                cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), cfg)
            obj = OmegaConf.to_object(cfg)
        except OmegaConfBaseException as exc:
            key = getattr(exc, "full_key", None) or "config"
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise ConfigError(key, msg) from None
        except ValueError as exc:  # a model dataclass' __post_init__
            msg = str(exc)
            m = re.match(
                r"(EncoderConfig|DecoderConfig|VQConfig|FSQConfig|RVQConfig|NoiseParams)\.(\w+)",
                msg,
            )
            if m is not None:
                part = {
                    "EncoderConfig": "model.encoder",
                    "DecoderConfig": "model.decoder",
                    "VQConfig": "model.vq",
                    "FSQConfig": "model.fsq",
                    "RVQConfig": "model.rvq",
                    "NoiseParams": "noise",
                }[m[1]]
                raise ConfigError(f"{part}.{m[2]}", msg) from None
            m = re.match(r"keyframes\.(\w+)", msg)
            if m is not None:
                raise ConfigError(f"eval.keyframes.{m[1]}", msg) from None
            raise ConfigError("model", msg) from None
    validate(obj)
    return obj


def _snapshots(steps: list, total) -> None:
    """``offline.snapshots``: integers, strictly ascending, each in [1, stage2.steps)."""
    for i, n in enumerate(steps):
        check_number(f"offline.snapshots[{i}]", n, 1, integer=True)
        if n >= total:
            raise ConfigError(
                f"offline.snapshots[{i}]",
                f"{n} is not below stage2.steps={total} (the final planner is the last point)",
            )
        if i and n <= steps[i - 1]:
            raise ConfigError(
                f"offline.snapshots[{i}]", f"{n} does not follow {steps[i - 1]}: must ascend"
            )


def _choice(key: str, value, valid: tuple[str, ...]) -> None:
    if value not in valid:
        raise ConfigError(key, f"unknown value {value!r}; valid: {', '.join(valid)}")


def logger_mode(cfg: LoggerConfig) -> str:
    """The effective W&B mode: ``logger.mode`` if set, else ``$WANDB_MODE``, else offline."""
    if cfg.mode is not None:
        return cfg.mode
    env = os.environ.get("WANDB_MODE", "").strip().lower()
    if not env:
        return "offline"
    if env not in _WANDB_MODE_ALIASES:
        raise ConfigError(
            "logger.mode", f"WANDB_MODE={env!r} is not one of {', '.join(_WANDB_MODE_ALIASES)}"
        )
    return _WANDB_MODE_ALIASES[env]


def validate(cfg: TrainConfig) -> None:
    """Ranges, names and cross-key consistency; ConfigError naming the first bad key."""
    check_number("rounds", cfg.rounds, 1, integer=True)
    if not isinstance(cfg.run_dir, str) or not cfg.run_dir.strip():
        raise ConfigError("run_dir", f"must be a non-empty path, got {cfg.run_dir!r}")
    if os.path.exists(cfg.run_dir) and not os.path.isdir(cfg.run_dir):
        raise ConfigError("run_dir", f"{cfg.run_dir!r} exists and is not a directory")
    check_number("seed", cfg.seed, 0, integer=True)
    if not is_device(cfg.device):
        raise ConfigError("device", f"unknown device {cfg.device!r}; valid: {DEVICES}")
    check_number("keep_checkpoints", cfg.keep_checkpoints, 1, integer=True)
    off = cfg.offline
    if off.episodes is not None:
        check_number("offline.episodes", off.episodes, 1, integer=True)
    check_number("offline.uniform_first", off.uniform_first, 0.0, 1.0)
    check_number("offline.stage1_save_every", off.stage1_save_every, 0, integer=True)
    _snapshots(list(off.snapshots), cfg.stage2.steps)
    _choice("perception", cfg.perception, PERCEPTIONS)
    if not isinstance(cfg.noise, NoiseParams):
        raise ConfigError("noise", f"must be a NoiseParams, got {cfg.noise!r}")
    try:
        cfg.noise.check()
    except ValueError as exc:
        m = re.match(r"NoiseParams\.(\w+)", str(exc))
        raise ConfigError(f"noise.{m[1]}" if m else "noise", str(exc)) from None
    check_number("threads", cfg.threads, 0, integer=True)

    c = cfg.collect
    c.check_workers("collect.")
    check_number("eval.batch", cfg.eval.batch, 1, integer=True)
    check_number("collect.episodes_per_round", c.episodes_per_round, 1, integer=True)
    b = c.beta
    _choice("collect.beta.schedule", b.schedule, BETA_SCHEDULES)
    check_number("collect.beta.value", b.value, 0.0, 1.0)
    check_number("collect.beta.decay", b.decay, 0.0, 1.0)
    check_number("collect.beta.decay_rounds", b.decay_rounds, 1, integer=True)
    check_number("collect.beta.min", b.min, 0.0, 1.0)
    sel = c.selective
    if not isinstance(sel.enabled, bool):
        raise ConfigError("collect.selective.enabled", f"must be a bool, got {sel.enabled!r}")
    check_number("collect.selective.target_share", sel.target_share, 0.0, 1.0, lo_open=True)
    check_number("collect.selective.min_keep", sel.min_keep, 0.0, 1.0)
    _choice("collect.selective.labeler", sel.labeler, SELECTIVE_LABELERS)

    check_number("buffer.capacity", cfg.buffer.capacity, 1, integer=True)

    s = cfg.sampler
    _choice("sampler.name", s.name, SAMPLERS)
    check_number("sampler.num_clusters", s.num_clusters, 2, integer=True)
    if s.name == "caps_oracle":
        if s.num_clusters < ORACLE_CLUSTERS:
            raise ConfigError(
                "sampler.num_clusters",
                f"{s.num_clusters} is below the {ORACLE_CLUSTERS} (family, critical) clusters "
                "of sampler.name=caps_oracle",
            )
    check_number("sampler.alpha", s.alpha, 0.0)
    check_number("sampler.beta", s.beta, 0.0, 1.0)
    _choice("sampler.weighting", s.weighting, WEIGHTINGS)
    if s.weighting == "nested":
        check_number("sampler.nested_inner", s.nested_inner, 1, integer=True)
        if s.num_clusters % s.nested_inner:
            raise ConfigError(
                "sampler.nested_inner",
                f"{s.nested_inner} must divide sampler.num_clusters={s.num_clusters} (ids are "
                "outer * nested_inner + inner)",
            )
    check_number(
        "sampler.effective_number_beta",
        s.effective_number_beta,
        0.0,
        1.0,
        lo_open=True,
        hi_open=True,
    )
    if isinstance(s.unlabelled_priority, str):
        _choice("sampler.unlabelled_priority", s.unlabelled_priority, UNLABELLED_MODES)
    else:
        check_number("sampler.unlabelled_priority", s.unlabelled_priority, 0.0)
    check_number("sampler.per_alpha", s.per_alpha, 0.0)
    check_number("sampler.per_beta", s.per_beta, 0.0, 1.0)
    check_number("sampler.per_eps", s.per_eps, 0.0, lo_open=True)
    m = cfg.model
    _choice("model.quantizer", m.quantizer, QUANTIZERS)
    _choice("model.stage1_future", m.stage1_future, STAGE1_FUTURES)
    if sampler_needs_stage1(s.name):
        check_codes(m, s.num_clusters, f"for sampler={s.name}")
    if sel.enabled and not sampler_has_clusters(s.name):
        if sel.labeler == "sampler":
            raise ConfigError(
                "collect.selective.labeler",
                f"sampler={s.name} has no cluster ids for selective capture to thin by; use "
                "collect.selective.labeler=auto (a CAPS stage I labels the buffer) or a "
                "clustering sampler",
            )
        check_codes(m, s.num_clusters, f"for collect.selective with sampler={s.name}")

    check_number("model.vq_weight", cfg.model.vq_weight, 0.0)

    for name, st in (("stage1", cfg.stage1), ("stage2", cfg.stage2)):
        check_number(f"{name}.steps", st.steps, 0, integer=True)
        check_number(f"{name}.batch_size", st.batch_size, 1, integer=True)
        check_number(f"{name}.lr", st.lr, 0.0, lo_open=True)
        check_number(f"{name}.weight_decay", st.weight_decay, 0.0)
        check_number(f"{name}.grad_clip", st.grad_clip, 0.0)
    check_number("stage2.ema_decay", cfg.stage2.ema_decay, 0.0, 1.0, hi_open=True)
    check_number("stage1.every", cfg.stage1.every, 1, integer=True)
    check_number("stage1.relabel_batch_size", cfg.stage1.relabel_batch_size, 1, integer=True)

    e = cfg.eval
    check_number("eval.every", e.every, 0, integer=True)
    _choice("eval.suite", e.suite, EVAL_SUITES)
    if e.limit is not None:
        check_number("eval.limit", e.limit, 1, integer=True)
    _choice("eval.final_suite", e.final_suite, EVAL_SUITES)
    if e.final_limit is not None:
        check_number("eval.final_limit", e.final_limit, 1, integer=True)
    check_number("eval.workers", e.workers, 0, integer=True)
    check_number("eval.videos", e.videos, 0, integer=True)

    lg = cfg.logger
    if lg.mode is not None:
        _choice("logger.mode", lg.mode, LOGGER_MODES)
    logger_mode(lg)
    if not isinstance(lg.project, str) or not lg.project:
        raise ConfigError("logger.project", f"must be a non-empty name, got {lg.project!r}")
    check_number("logger.cluster_examples", lg.cluster_examples, 0, integer=True)
    check_number("logger.table_clusters", lg.table_clusters, 0, integer=True)

    check_resume(cfg)


def sampler_has_clusters(name: str) -> bool:
    """Whether sampler ``name`` labels the buffer itself (caps*: stage I codes, endpoint / anchor:
    k-means); uniform and per do not."""
    return STRATEGIES[name][0] is not None


def sampler_needs_stage1(name: str) -> bool:
    """Whether sampler ``name``'s cluster ids are stage I codes (caps and its ablations; not the
    k-means baselines, nor caps_oracle's privileged ids)."""
    return STRATEGIES[name][0] == "vq"


def stage1_config(m: ModelConfig, variant: str = "caps", n_codes: int | None = None):
    """The `Stage1Config` of the shared model sizes: the encoder with hindsight futures, ``m``'s
    decoder and quantiser; ``n_codes`` overrides the VQ's code count (None: ``m.vq.n_codes``)."""
    return Stage1Config.variant(
        variant,
        encoder=replace(m.encoder, use_future=True),
        decoder=m.decoder,
        vq=m.vq if n_codes is None else replace(m.vq, n_codes=n_codes),
        vq_weight=m.vq_weight,
        quantizer=m.quantizer,
        fsq=m.fsq,
        rvq=m.rvq,
        future=m.stage1_future,
        conditional=m.conditional,
    )


def check_codes(m: ModelConfig, num_clusters: int, why: str) -> None:
    """The stage I quantiser labels ``num_clusters`` clusters: ``model.vq.n_codes`` (vq),
    ``prod(model.fsq.levels)`` (fsq) or outer x inner (rvq) must equal it; ConfigError naming that
    key otherwise."""
    have, key, what = {
        "rvq": (
            m.rvq.n_codes,
            "model.rvq",
            f"outer {m.rvq.outer} x inner {m.rvq.inner} = {m.rvq.n_codes} codes must equal",
        ),
        "fsq": (
            m.fsq.n_codes,
            "model.fsq.levels",
            f"{list(m.fsq.levels)} give {m.fsq.n_codes} codes; their product must equal",
        ),
    }.get(m.quantizer, (m.vq.n_codes, "model.vq.n_codes", f"{m.vq.n_codes} must equal"))
    if have != num_clusters:
        raise ConfigError(key, f"{what} sampler.num_clusters={num_clusters} {why}")


def check_resume(cfg: TrainConfig) -> str | None:
    """The checkpoint to resume from (None: a fresh run); ConfigError for an impossible request."""
    ckpt = latest_checkpoint(cfg.run_dir)
    if cfg.resume is True and ckpt is None:
        raise ConfigError(
            "resume",
            f"resume=true but run_dir={cfg.run_dir!r} holds no complete checkpoint "
            "(checkpoints/round_*/" + CHECKPOINT_MARKER + ")",
        )
    if cfg.resume is False and ckpt is not None:
        raise ConfigError(
            "resume",
            f"resume=false but run_dir={cfg.run_dir!r} already holds a run ({ckpt}); "
            "use a new run_dir or resume=true",
        )
    return ckpt


def beta_at(cfg: BetaConfig, round_idx: int) -> float:
    """DAgger beta of round ``round_idx`` (1.0 in round 0: the expert drives first)."""
    if round_idx <= 0:
        return 1.0
    if cfg.schedule == "constant":
        return float(cfg.value)
    if cfg.schedule == "linear":
        return float(max(cfg.min, 1.0 - round_idx / cfg.decay_rounds))
    if cfg.schedule == "exponential":
        return float(max(cfg.min, cfg.decay**round_idx))
    raise ConfigError(
        "collect.beta.schedule",
        f"unknown value {cfg.schedule!r}; valid: {', '.join(BETA_SCHEDULES)}",
    )


def as_dict(cfg: TrainConfig) -> dict:
    """Plain nested dict (for W&B and the checkpoint)."""
    return asdict(cfg)


__all__ = [
    "BetaConfig",
    "BufferConfig",
    "CollectConfig",
    "ConfigError",
    "EvalConfig",
    "LoggerConfig",
    "ModelConfig",
    "SamplerConfig",
    "SelectiveConfig",
    "Stage1Params",
    "Stage2Params",
    "TrainConfig",
    "as_dict",
    "beta_at",
    "check_resume",
    "latest_checkpoint",
    "logger_mode",
    "register",
    "to_config",
    "validate",
]
