"""The benchmark grid: one continual run per (preset, variant, seed) cell, cached and resumable.

A cell trains with `ContinualTrainer` on the preset's budget (the same for every cell of a table)
and then evaluates its final planner on the grid's final suites (`bench220` for the tables, `val`
for choices). A finished cell is one small JSON under ``results/<preset>/`` (config, commit, wall
time per phase, per-round history, every scenario row of every final eval) and its final planner
beside it; both are committed, so anyone can regenerate the report or evaluate the planner.

Caching. A cell whose JSON exists is skipped; one that lacks a final suite of the grid gets it
from its committed planner (no retraining: `add_suites`). A cell interrupted in training resumes through the
trainer's own exact resume (same run dir); one interrupted in its final evaluation reuses the
suites already evaluated. So a grid can be completed over several sittings and machines.

Variants. A variant is a name for a list of continual_train overrides (``GridConfig.variants``);
a plain sampler name means ``sampler.name=<name>``. ``expert`` is the privileged rule-based
planner evaluated on the same suites (no training; one "seed").
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from hydra.errors import HydraException
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from caps_rl.checkpoint import write_json_atomic
from caps_rl.config import SAMPLERS, ConfigError, as_dict, to_config, validate
from caps_rl.config import register as register_train
from caps_rl.eval.closed_loop import eval_specs, evaluate_suite
from caps_rl.experiments.offline_cell import CELL_CONFIG, train_offline_cell
from caps_rl.run.state import REPO_ROOT, portable_path
from caps_rl.sim.perception import PERCEPTIONS, perception_kwargs
from caps_rl.train.trainer import ContinualTrainer

CONFIG_DIR = REPO_ROOT / "configs"
EXPERT = "expert"
FINAL_SUITES = ("val", "bench220")
CELL_FORMAT = "caps-rl-cell/1"
PHASES = ("collect", "stage1", "sampler_log", "stage2", "eval", "checkpoint")


@dataclass
class GridConfig:
    """What `scripts/benchmark.py` runs (configs/grid.yaml): cells = variants x seeds."""

    action: str = "run"  # run | report
    preset: str = "bench"
    samplers: list[str] = field(default_factory=lambda: ["uniform", "caps"])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    perception: str = (
        "privileged"  # privileged | noisy: what the learner sees, in training and evals
    )
    final_suites: list[str] = field(default_factory=lambda: ["bench220"])
    final_limit: int | None = None  # cut each final suite to n scenarios (smoke runs only)
    eval_workers: int = 2
    eval_batch: int = 8  # scenarios a worker drives in lock-step in the final evaluations
    results_dir: str = "results"
    runs_dir: str = "runs/benchmark"
    docs: str = "docs/results.md"
    overrides: list[str] = field(default_factory=list)  # extra continual_train overrides
    variants: dict[str, list[str]] = field(default_factory=dict)


def load_grid_config(argv: list[str]) -> GridConfig:
    """configs/grid.yaml with ``key=value`` overrides (lists as ``[a,b]``); a first argument
    ``run`` or ``report`` sets ``action``. ConfigError naming the key for anything bad.

    Not Hydra's command line: there, ``preset=...`` would select a config group of this file
    (configs/preset/ exists for continual_train), while here it is a plain key.
    """
    argv = list(argv)
    if argv and argv[0] in ("run", "report"):
        argv[0] = f"action={argv[0]}"
    for arg in argv:
        if "=" not in arg:
            raise ConfigError(arg, "expected key=value (or a first argument run / report)")
    try:
        cfg = OmegaConf.merge(
            OmegaConf.structured(GridConfig),
            OmegaConf.load(CONFIG_DIR / "grid.yaml"),
            OmegaConf.from_dotlist(argv),
        )
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None) or "grid"
        raise ConfigError(str(key), str(exc).splitlines()[0]) from None
    return to_grid_config(cfg)


def to_grid_config(cfg: Any) -> GridConfig:
    """A validated GridConfig from a DictConfig / dict; ConfigError naming the key."""
    if not isinstance(cfg, GridConfig):
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(GridConfig), cfg))
    if cfg.action not in ("run", "report"):
        raise ConfigError("action", f"unknown value {cfg.action!r}; valid: run, report")
    if not (CONFIG_DIR / "preset" / f"{cfg.preset}.yaml").is_file():
        known = sorted(p.stem for p in (CONFIG_DIR / "preset").glob("*.yaml"))
        raise ConfigError("preset", f"unknown preset {cfg.preset!r}; valid: {', '.join(known)}")
    for name in cfg.samplers:
        variant_overrides(cfg, name)  # raises for an unknown name
    if not cfg.seeds or any(not isinstance(s, int) or s < 0 for s in cfg.seeds):
        raise ConfigError("seeds", f"must be a non-empty list of ints >= 0, got {cfg.seeds!r}")
    if len(set(cfg.seeds)) != len(cfg.seeds):
        raise ConfigError("seeds", f"has repeats: {cfg.seeds!r}")
    if cfg.perception not in PERCEPTIONS:
        raise ConfigError(
            "perception", f"unknown {cfg.perception!r}; valid: {', '.join(PERCEPTIONS)}"
        )
    if cfg.perception != "privileged" and EXPERT in cfg.samplers:
        raise ConfigError(
            "samplers",
            f"{EXPERT!r} plans on the truth: it has no perception={cfg.perception} cell (its "
            "privileged cell is the reference); drop it from samplers",
        )
    for suite in cfg.final_suites:
        if suite not in FINAL_SUITES:
            raise ConfigError(
                "final_suites", f"unknown suite {suite!r}; valid: {', '.join(FINAL_SUITES)}"
            )
    if cfg.final_limit is not None and cfg.final_limit < 1:
        raise ConfigError("final_limit", f"must be null or >= 1, got {cfg.final_limit}")
    if cfg.eval_workers < 0:
        raise ConfigError("eval_workers", f"must be >= 0, got {cfg.eval_workers}")
    if cfg.eval_batch < 1:
        raise ConfigError("eval_batch", f"must be >= 1, got {cfg.eval_batch}")
    return cfg


def variant_overrides(grid: GridConfig, name: str) -> list[str]:
    """The continual_train overrides of a variant (ConfigError for an unknown name)."""
    if name in grid.variants:
        return list(grid.variants[name])
    if name in SAMPLERS:
        return [f"sampler.name={name}"]
    if name == EXPERT:
        return []
    valid = sorted({*grid.variants, *SAMPLERS, EXPERT})
    raise ConfigError("samplers", f"unknown variant {name!r}; valid: {', '.join(valid)}")


def compose_train_config(overrides: list[str]):
    """The validated `TrainConfig` of configs/continual_train.yaml with `overrides` (Hydra syntax)."""
    register_train()
    try:
        if GlobalHydra.instance().is_initialized():  # inside a @hydra.main app: same search path
            cfg = compose(config_name="continual_train", overrides=overrides)
        else:
            with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
                cfg = compose(config_name="continual_train", overrides=overrides)
    except (HydraException, OmegaConfBaseException) as exc:
        raise ConfigError(
            "overrides", f"{' '.join(overrides)}: {str(exc).splitlines()[0]}"
        ) from None
    train = to_config(cfg)
    validate(train)
    return train


# ----------------------------------------------------------------------------- one cell


def cell_name(variant: str, seed: int, perception: str = "privileged") -> str:
    tail = "" if perception == "privileged" else f"_{perception}"
    return f"{variant}_seed{seed}{tail}"


def cell_path(grid: GridConfig, variant: str, seed: int) -> Path:
    return (
        Path(grid.results_dir) / grid.preset / f"{cell_name(variant, seed, grid.perception)}.json"
    )


def cell_overrides(grid: GridConfig, variant: str, seed: int) -> list[str]:
    run_dir = Path(grid.runs_dir) / grid.preset / cell_name(variant, seed, grid.perception)
    return [
        f"preset={grid.preset}",
        *variant_overrides(grid, variant),
        *grid.overrides,
        f"seed={seed}",
        f"perception={grid.perception}",
        f"run_dir={run_dir}",
        "eval.final=false",  # the grid evaluates the final planner itself, on every final suite
    ]


def machine() -> dict:
    """The CPU a cell ran on: results are bit for bit on one machine, not across CPUs."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count()}


def git_commit() -> dict:
    """The commit the cell ran at, and whether the tree had uncommitted changes."""

    def git(*args: str) -> str:
        out = subprocess.run(
            ["git", *args], cwd=REPO_ROOT, capture_output=True, text=True, check=False
        )
        return out.stdout.strip() if out.returncode == 0 else ""

    return {"commit": git("rev-parse", "HEAD") or None, "dirty": bool(git("status", "--porcelain"))}


def final_eval(
    policy: str,
    suite: str,
    limit: int | None,
    workers: int,
    *,
    batch: int = 1,
    checkpoint=None,
    cache: Path | None = None,
    driver_kwargs: dict | None = None,
) -> dict:
    """`policy` over a final suite (cached in `cache`): overall, families and every scenario row.
    `driver_kwargs` go to the driver besides the checkpoint (a learned planner's perception)."""
    if cache is not None and cache.is_file():
        return json.loads(cache.read_text())
    specs = eval_specs(suite, limit)
    kwargs = {"checkpoint": str(checkpoint)} if checkpoint is not None else {}
    kwargs.update(driver_kwargs or {})
    result = evaluate_suite(
        specs, policy, workers=workers, batch=batch, progress=False, driver_kwargs=kwargs
    )
    result["suite"], result["limit"] = suite, limit
    if cache is not None:
        write_json_atomic(str(cache), result)
    return result


def cell_eval(
    grid: GridConfig,
    suite: str,
    planner: Path | None = None,
    perception: str = "privileged",
    noise: Any = None,
    cache: Path | None = None,
) -> dict:
    """One final suite of a cell: the expert (``planner`` None) or the cell's planner under the
    perception it was trained with, at the grid's limit, workers and lock-step batch."""
    if planner is None:
        return final_eval(EXPERT, suite, grid.final_limit, grid.eval_workers, cache=cache)
    return final_eval(
        "checkpoint",
        suite,
        grid.final_limit,
        grid.eval_workers,
        batch=grid.eval_batch,
        checkpoint=planner,
        cache=cache,
        driver_kwargs=perception_kwargs(perception, noise),
    )


def curve_evals(grid: GridConfig, cfg, snapshots: dict[int, Path], print_fn=print) -> dict:
    """The learning curve of an offline cell: each stage II snapshot (``offline.snapshots``) on
    val, as ``{"<steps>": final_eval result}``, cached in the run dir like the final suites."""
    out = {}
    for steps, planner in sorted(snapshots.items()):
        print_fn(f"[grid] learning curve: the planner after {steps} stage II steps on val")
        out[str(steps)] = cell_eval(
            grid,
            "val",
            planner,
            cfg.perception,
            cfg.noise,
            cache=Path(cfg.run_dir) / "eval" / f"curve_{steps}.json",
        )
    return out


def run_cell(grid: GridConfig, variant: str, seed: int, print_fn=print) -> dict:
    """Train (or resume) and evaluate one cell; write its JSON and planner; return the record."""
    path = cell_path(grid, variant, seed)
    if path.is_file():
        record = json.loads(path.read_text())
        missing = [s for s in grid.final_suites if s not in record.get("evals", {})]
        if not missing:
            print_fn(f"[grid] {path} exists: cell skipped")
            return record
        return add_suites(grid, record, path, missing, print_fn)
    t0 = time.perf_counter()
    record: dict[str, Any] = {
        "format": CELL_FORMAT,
        "cell": {
            "preset": grid.preset,
            "variant": variant,
            "seed": seed,
            "perception": grid.perception,
        },
        **git_commit(),
        "machine": machine(),
    }
    if variant == EXPERT:
        run_dir = Path(grid.runs_dir) / grid.preset / cell_name(variant, seed, grid.perception)
        run_dir.mkdir(parents=True, exist_ok=True)
        evals = {
            s: cell_eval(grid, s, cache=run_dir / f"final_{s}.json") for s in grid.final_suites
        }
        train_s, history, config, planner_file = 0.0, [], None, None
    else:
        cfg = compose_train_config(cell_overrides(grid, variant, seed))
        t_train = time.perf_counter()
        if cfg.offline.dataset is not None:  # an offline preset: stage I and II on a dataset
            print_fn(f"[grid] offline cell {variant} seed {seed} in {cfg.run_dir}")
            if cfg.offline.snapshots and "val" not in grid.final_suites:
                raise ConfigError(
                    "final_suites",
                    f"{list(grid.final_suites)} lacks val, the suite of the learning curve that "
                    "offline.snapshots asks for (its last point is the final planner on val)",
                )
            # the other offline cells of this runs folder: a finished stage I of the same fit is
            # copied, not refitted (caps_rl/experiments/offline_cell.py)
            others = sorted(p.parent for p in Path(grid.runs_dir).glob(f"*/*/{CELL_CONFIG}"))
            summary = train_offline_cell(cfg, print_fn=print_fn, stage1_from=others)
            planner = summary["planner"]
            record["dataset"] = summary["dataset"]
            if summary["snapshots"]:
                record["curve"] = curve_evals(grid, cfg, summary["snapshots"], print_fn)
        else:
            print_fn(f"[grid] cell {variant} seed {seed}: {cfg.rounds} rounds in {cfg.run_dir}")
            summary = ContinualTrainer(cfg, print_fn=print_fn).run()
            last = summary["rounds"] - 1
            planner = Path(cfg.run_dir) / "models" / f"round_{last:04d}" / "planner.pt"
        train_s = time.perf_counter() - t_train
        evals = {
            s: cell_eval(
                grid,
                s,
                planner,
                cfg.perception,
                cfg.noise,
                cache=Path(cfg.run_dir) / "eval" / f"grid_final_{s}.json",
            )
            for s in grid.final_suites
        }
        history, config = summary["history"], as_dict(cfg)
        config["run_dir"] = portable_path(cfg.run_dir)  # no absolute path in a committed cell
        planner_file = path.with_suffix(".planner.pt")
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(planner, planner_file)
    phases = {p: sum(float(h.get(f"{p}_s") or 0.0) for h in history) for p in PHASES}
    final_s = {s: float(e.get("wall_s", 0.0)) for s, e in evals.items()}
    if record.get("curve"):  # the learning curve's evaluations count as final evals of val
        final_s["curve"] = sum(float(e.get("wall_s", 0.0)) for e in record["curve"].values())
    total = time.perf_counter() - t0
    record.update(
        config=config,
        history=history,
        evals=evals,
        planner=None if planner_file is None else planner_file.name,
        wall_s={
            "phases": phases,
            "training": sum(phases.values()),
            "final_eval": final_s,
            "cell": total,
            # what the grid adds beyond the trainer and the final evals (compose, copies, JSON)
            "grid_overhead": max(total - train_s - sum(final_s.values()), 0.0),
        },
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(str(path), record)
    print_fn(f"[grid] wrote {path} ({total:.0f} s)")
    return record


def add_suites(
    grid: GridConfig, record: dict, path: Path, suites: list[str], print_fn=print
) -> dict:
    """A finished cell evaluated on more final suites: its committed planner (or the expert) on
    each of ``suites``, under the perception it was trained with; nothing retrains. The cell JSON
    is rewritten with the new evals beside the old ones."""
    variant = record["cell"]["variant"]
    for suite in suites:
        print_fn(f"[grid] {path}: adding final suite {suite} (no training)")
        if variant == EXPERT:
            result = cell_eval(grid, suite)
        else:
            planner = path.parent / record["planner"]
            if not planner.is_file():
                raise ConfigError(
                    "final_suites", f"{suite} needs the cell's planner {planner}, which is missing"
                )
            cfg = record["config"]
            result = cell_eval(
                grid, suite, planner, cfg.get("perception", "privileged"), cfg.get("noise")
            )
        record["evals"][suite] = result
        record["wall_s"]["final_eval"][suite] = float(result.get("wall_s", 0.0))
        record.setdefault("added_suites", {})[suite] = git_commit()
        write_json_atomic(str(path), record)
    return record


def run_grid(grid: GridConfig, print_fn=print) -> list[dict]:
    """Every cell of the grid, in (variant, seed) order; finished cells are skipped."""
    out = []
    for variant in grid.samplers:
        seeds = grid.seeds[:1] if variant == EXPERT else grid.seeds
        for seed in seeds:
            out.append(run_cell(grid, variant, seed, print_fn=print_fn))
    return out


__all__ = [
    "EXPERT",
    "GridConfig",
    "add_suites",
    "cell_eval",
    "cell_path",
    "compose_train_config",
    "curve_evals",
    "final_eval",
    "load_grid_config",
    "run_cell",
    "run_grid",
    "to_grid_config",
    "variant_overrides",
]
