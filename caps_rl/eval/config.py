"""Typed schema of ``scripts/evaluate.py`` (Hydra ConfigStore): unknown keys and wrong types fail.

Value checks that Hydra cannot express (names of policies, suites, families; ranges) live in
``validate`` and raise ValueError naming the bad value and what is valid.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, is_dataclass

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

from caps_rl.eval.policies import POLICIES, check_policy
from caps_rl.sim.perception import PERCEPTIONS, NoiseParams, noise_params
from caps_rl.sim.scenarios import FAMILIES, SUITES

SCHEMA_NAME = "evaluate_schema"
TRAIN_MIX_SEED = 0  # default seed of suite=train_mix
TRAIN_MIX_EPISODES = 200  # default size of suite=train_mix


@dataclass
class EvaluateConfig:
    """What scripts/evaluate.py evaluates, on what, and where the results go (the continual run's
    own evaluations are ``caps_rl.config.EvalConfig``, its ``eval`` group)."""

    policy: str = "expert"  # expert | idm | constant_velocity | checkpoint
    checkpoint: str | None = None  # path, for policy=checkpoint
    suite: str = "quick"  # bench220 | quick | val | train_mix
    families: list[str] | None = None  # keep only these families (default: all in the suite)
    limit: int | None = None  # first n scenarios (after the family filter), for quick runs
    seed: int | None = None  # train_mix only: the seed of the drawn mix (default 0)
    episodes: int | None = None  # train_mix only: number of episodes drawn (default 200)
    workers: int = 2  # worker processes (<= 1: run in this process)
    batch: int = 1  # scenarios a worker drives in lock-step (a learned planner plans them together)
    output: str | None = None  # JSON results path (written atomically); None: print only
    progress: bool = True  # tqdm bar
    video: bool = False  # save a GIF per failed scenario next to the output (needs rendering)
    video_dir: str | None = None  # default: <output stem>_videos/ or ./eval_videos/
    # what a learned planner (policy=checkpoint) sees of the other agents: privileged | noisy
    # (caps_rl/sim/perception.py; `noise` as in continual_train.yaml); the rule-based policies
    # always drive on the truth
    perception: str = "privileged"
    noise: NoiseParams = field(default_factory=NoiseParams)


# Hydra command-line flags that take the next argument as their value
_FLAGS_WITH_VALUE = {
    "--config-path",
    "-cp",
    "--config-name",
    "-cn",
    "--config-dir",
    "-cd",
    "--experimental-rerun",
    "--info",
    "-i",
}


def unknown_override_keys(argv: Sequence[str]) -> list[str]:
    """Top-level keys of ``key=value`` overrides in ``argv`` that EvaluateConfig does not have.

    Hydra already refuses them, but without saying which keys exist; the script checks first.
    ``hydra.*`` overrides and command-line flags are left to Hydra.
    """
    valid = {f.name for f in fields(EvaluateConfig)}
    bad, skip = [], False
    for arg in argv:
        if skip:
            skip = False
            continue
        if arg.startswith("-"):
            skip = arg in _FLAGS_WITH_VALUE
            continue
        if "=" not in arg:
            continue  # malformed: Hydra's parser reports it
        key = arg.split("=", 1)[0].lstrip("+~").split(".", 1)[0].split("[", 1)[0]
        if key == "hydra" or key.startswith("hydra/"):
            continue
        if key not in valid:
            bad.append(key)
    return bad


def valid_keys() -> list[str]:
    return [f.name for f in fields(EvaluateConfig)]


def register() -> None:
    """Put the schema in Hydra's ConfigStore (idempotent)."""
    ConfigStore.instance().store(name=SCHEMA_NAME, node=EvaluateConfig)


def noise_of(cfg) -> NoiseParams:
    """cfg.noise as NoiseParams (from a config node, a mapping or itself); ValueError naming a bad
    parameter ("NoiseParams.<key> must be ..., got <value>")."""
    noise = cfg.noise
    if OmegaConf.is_config(noise):
        noise = OmegaConf.to_container(noise, resolve=True)
    return noise_params(asdict(noise) if is_dataclass(noise) else noise)


def validate(cfg) -> None:
    """ValueError naming the first bad value and the valid ones."""
    check_policy(cfg.policy)
    if cfg.policy == "checkpoint" and not cfg.checkpoint:
        raise ValueError("policy=checkpoint needs checkpoint=PATH (a trained planner checkpoint)")
    if cfg.policy != "checkpoint" and cfg.checkpoint:
        raise ValueError(
            f"checkpoint={cfg.checkpoint!r} only applies to policy=checkpoint, not policy={cfg.policy!r} "
            f"(policies: {', '.join(POLICIES)})"
        )
    if cfg.suite not in SUITES:
        raise ValueError(f"unknown suite {cfg.suite!r}; valid suites: {', '.join(SUITES)}")
    if cfg.families is not None:
        if len(cfg.families) == 0:
            raise ValueError(f"families=[] selects nothing; valid families: {', '.join(FAMILIES)}")
        bad = [f for f in cfg.families if f not in FAMILIES]
        if bad:
            raise ValueError(f"unknown family {bad[0]!r}; valid families: {', '.join(FAMILIES)}")
    if cfg.limit is not None and cfg.limit < 1:
        raise ValueError(f"limit must be >= 1 (or null for all), got {cfg.limit}")
    if cfg.seed is not None and cfg.seed < 0:
        raise ValueError(f"seed must be >= 0, got {cfg.seed}")
    if cfg.episodes is not None and cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    if cfg.suite != "train_mix":
        for key in ("seed", "episodes"):
            if cfg[key] is not None:
                raise ValueError(
                    f"{key}={cfg[key]} only applies to suite=train_mix; suite={cfg.suite!r} is a fixed list"
                )
    if cfg.perception not in PERCEPTIONS:
        raise ValueError(
            f"unknown perception {cfg.perception!r}; valid perceptions: {', '.join(PERCEPTIONS)}"
        )
    noise_of(cfg)
    if cfg.perception != "privileged" and cfg.policy != "checkpoint":
        raise ValueError(
            f"perception={cfg.perception} only applies to policy=checkpoint (a learned planner); "
            f"policy={cfg.policy!r} drives on the truth"
        )
    if cfg.workers < 0:
        raise ValueError(f"workers must be >= 0, got {cfg.workers}")
    if cfg.batch < 1:
        raise ValueError(f"batch must be >= 1, got {cfg.batch}")
    if cfg.output is not None:
        if cfg.output == "" or os.path.isdir(cfg.output):
            raise ValueError(f"output={cfg.output!r} must be a file path (e.g. results.json)")
