"""An evaluation run end to end: config -> scenarios -> rollouts -> suite scores -> table + JSON.

``evaluate(cfg)`` is what ``scripts/evaluate.py`` calls (and what the continual trainer can call);
the JSON is written atomically (temp file + ``os.replace``), so a crash leaves no half file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, is_dataclass

from omegaconf import OmegaConf

from caps_rl.checkpoint import write_json_atomic
from caps_rl.eval.closed_loop import evaluate_suite, limit_specs
from caps_rl.eval.config import TRAIN_MIX_EPISODES, TRAIN_MIX_SEED, noise_of, validate
from caps_rl.models.files import trained_perception
from caps_rl.sim.perception import perception_kwargs
from caps_rl.sim.scenarios import suite

# (json key, header, format) of the printed table
TABLE_COLUMNS = (
    ("n", "n", "{:d}"),
    ("ds", "DS", "{:.1f}"),
    ("sr", "SR%", "{:.1f}"),
    ("rc", "RC%", "{:.1f}"),
    ("collisions", "coll", "{:d}"),
    ("offroad", "offrd", "{:d}"),
    ("timeouts", "tmout", "{:d}"),
    ("completion_time_s", "t_done[s]", "{:.1f}"),
    ("min_ttc_s", "minTTC[s]", "{:.2f}"),
    ("comfort", "comf%", "{:.0f}"),
    ("efficiency", "eff", "{:.2f}"),
    ("errors", "err", "{:d}"),
)


def select_specs(
    suite_name: str,
    families: Sequence[str] | None = None,
    limit: int | None = None,
    seed: int | None = None,
    episodes: int | None = None,
) -> list:
    """The suite's specs, filtered to ``families`` (kept in suite order) and cut to the ``prefix``
    of ``limit`` (``closed_loop.limit_specs``)."""
    if suite_name == "train_mix":
        n = TRAIN_MIX_EPISODES if episodes is None else episodes
        specs = list(
            suite("train_mix", n_episodes=n, seed=TRAIN_MIX_SEED if seed is None else seed)
        )
    else:
        specs = list(suite(suite_name))
    if families:
        wanted = set(families)
        specs = [s for s in specs if s.family in wanted]
    return limit_specs(specs, limit, "prefix")


def _fmt(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if "d" in fmt:
        return fmt.format(int(value))
    return fmt.format(float(value))


def format_table(result: Mapping, title: str = "") -> str:
    """Per-family rows then the overall row, fixed-width."""
    names = list(result["families"]) + ["overall"]
    width = max([len(n) for n in names] + [8])
    cols = [(key, head, fmt, max(len(head), 6)) for key, head, fmt in TABLE_COLUMNS]
    header = f"{'family':<{width}}  " + "  ".join(f"{h:>{w}}" for _, h, _, w in cols)
    lines = [title] if title else []
    lines += [header, "-" * len(header)]

    def row(name: str, summary: Mapping) -> str:
        return f"{name:<{width}}  " + "  ".join(
            f"{_fmt(summary.get(k), f):>{w}}" for k, _, f, w in cols
        )

    for fam, summary in result["families"].items():
        lines.append(row(fam, summary))
    lines.append("-" * len(header))
    lines.append(row("overall", result["overall"]))
    return "\n".join(lines)


def evaluate(cfg, print_fn=print) -> dict:
    """Run the evaluation described by an ``EvaluateConfig`` (or a DictConfig of it); return the result
    dict (``overall``, ``families``, ``scenarios``, ``config``, ``wall_s``) and write it to
    ``cfg.output`` if set. ValueError on bad values (before any rollout)."""
    validate(cfg)
    specs = select_specs(cfg.suite, cfg.families, cfg.limit, cfg.seed, cfg.episodes)
    if not specs:
        raise ValueError(
            f"no scenarios left: suite={cfg.suite!r} families={list(cfg.families or [])} limit={cfg.limit}"
        )
    driver_kwargs = (
        {"checkpoint": cfg.checkpoint, **perception_kwargs(cfg.perception, noise_of(cfg))}
        if cfg.policy == "checkpoint"
        else {}
    )
    trained = None
    if cfg.policy == "checkpoint":
        trained = trained_perception(cfg.checkpoint)
        if trained is not None and trained["perception"] != cfg.perception:
            print_fn(
                f"note: the planner was trained under perception={trained['perception']} and is "
                f"evaluated under perception={cfg.perception} (pass perception="
                f"{trained['perception']} to evaluate it as trained)"
            )
    video_dir = _video_dir(cfg) if cfg.video else None
    result = evaluate_suite(
        specs,
        cfg.policy,
        workers=cfg.workers,
        batch=cfg.batch,
        progress=cfg.progress,
        driver_kwargs=driver_kwargs,
        video_dir=video_dir,
    )
    rows, wall = result["scenarios"], result["wall_s"]
    result["config"] = _config_dict(cfg)
    result["trained_perception"] = trained
    title = (
        f"policy={cfg.policy} suite={cfg.suite} scenarios={len(specs)} workers={cfg.workers} "
        f"wall={wall:.1f}s"
    )
    print_fn(format_table(result, title))
    errors = [r for r in rows if r.get("status") != "ok"]
    for r in errors[:5]:
        print_fn(f"error in {r['family']}/{r['seed']}: {r.get('error')}")
    if cfg.output:
        write_json_atomic(cfg.output, result)
        print_fn(f"wrote {cfg.output}")
    return result


def _config_dict(cfg) -> dict:
    if OmegaConf.is_config(cfg):
        return OmegaConf.to_container(cfg, resolve=True)
    return asdict(cfg) if is_dataclass(cfg) else dict(cfg)


def _video_dir(cfg) -> str:
    if cfg.video_dir:
        return cfg.video_dir
    if cfg.output:
        stem, _ = os.path.splitext(cfg.output)
        return stem + "_videos"
    return "eval_videos"
