"""Training throughput, today's code against this tree: stage II, stage I and relabelling.

Entry point: scripts/bench_train.py. Two model sizes: `run` = the model of
configs/continual_train.yaml (what `make run` trains), `full` = the `ModelConfig` defaults
(d_model 128, 3 + 3 layers). Real scenes: the expert's `train_mix` episodes, collected once by
`caps_rl.train.offline.collect_dataset` into `data` (a buffer directory; reused when present).

Old against new, in one run of the script: "old" is the base commit (`base_commit`, default the
commit this work branched from) exported with `git archive` into a temp directory (or `base`, an
existing checkout); "new" is this tree. Every measurement is a fresh process (`train_worker.py`,
with PYTHONPATH and cwd = the tree) running that tree's own `run_stage2` / `run_stage1` / `relabel`
at the same settings (batch, lr, steps, seed, threads, device) on the same buffer copy, so the
draws and the initial weights are the same (the workers report a checksum of the initial
weights). The processes alternate old / new, `repeats` times, the order rotating per repeat, and
the figures are medians of samples per second on process CPU time (robust to a shared machine)
and on wall time. The loss after the same number of samples is the trained model's loss on the
same held-out `eval_samples` buffer samples, old and new. `new_batch_size` / `new_lr` give the
new tree other settings (larger batches, the same number of samples): whether they train as well
per sample is that loss.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import OmegaConf

from caps_rl.bench.report import machine_info, markdown_table
from caps_rl.bench.timing import ratio
from caps_rl.bench.train_worker import RESULT_PREFIX
from caps_rl.cli import parse_key_values
from caps_rl.data.buffer import is_buffer_dir, save_buffer
from caps_rl.data.dataset import load_dataset
from caps_rl.train.offline import collect_dataset

ROOT = Path(__file__).resolve().parents[2]
WORKER = Path(__file__).with_name("train_worker.py")
RUN_CONFIG = ROOT / "configs" / "continual_train.yaml"
BASE_COMMIT = "5fb5807"  # main when this benchmark was written: "today's code" of the speed goal
TREES = ("old", "new")
MODELS = ("run", "full")
STAGES = ("stage2", "stage1")
GOAL_SPEEDUP = 3.0  # stage I and stage II samples/s, new / old
GOAL_RELABEL_SAMPLES_PER_S = 3000.0
WORKER_TIMEOUT_S = 1800
DEFAULTS = {
    "data": "bench_data/train_mix_24",
    "episodes": 24,  # collected once when `data` holds no buffer
    "models": "run,full",
    "stages": "stage2,stage1",
    "steps": 30,
    "batch_size": 32,  # the default run's stage I and stage II batch
    "relabel_batch_size": 256,
    "lr": 0.001,
    "repeats": 3,
    "threads": 1,
    "device": "cpu",
    "seed": 0,
    "eval_samples": 512,
    "new_batch_size": 0,  # new tree only (0: batch_size): larger batches, the same samples
    "new_lr": 0.0,  # new tree only (0: lr)
    "base": "",  # an existing checkout of today's code; empty: export base_commit
    "base_commit": BASE_COMMIT,
    "output": "",
}


def parse_args(argv: list[str]) -> dict:
    cfg = parse_key_values(
        argv, DEFAULTS, minimum={"steps": 1, "batch_size": 1, "repeats": 1, "episodes": 1}
    )
    for key, valid in (("models", MODELS), ("stages", STAGES)):
        names = [n for n in str(cfg[key]).split(",") if n]
        bad = [n for n in names if n not in valid]
        if bad or not names:
            raise SystemExit(f"{key}={cfg[key]!r}; valid: a comma list of {', '.join(valid)}")
        cfg[key] = names
    new_batch = int(cfg["new_batch_size"]) or int(cfg["batch_size"])
    samples = int(cfg["steps"]) * int(cfg["batch_size"])
    if new_batch < 1 or samples % new_batch:
        raise SystemExit(
            f"new_batch_size={new_batch} must divide steps x batch_size = {samples} samples"
        )
    return cfg


def tree_settings(cfg: dict, tree: str) -> dict:
    """steps, batch_size and lr of a tree: the new tree may train larger batches on as many samples."""
    batch, lr = int(cfg["batch_size"]), float(cfg["lr"])
    if tree == "new":
        new_batch = int(cfg["new_batch_size"]) or batch
        samples = int(cfg["steps"]) * batch
        return {
            "steps": samples // new_batch,
            "batch_size": new_batch,
            "lr": float(cfg["new_lr"]) or lr,
        }
    return {"steps": int(cfg["steps"]), "batch_size": batch, "lr": lr}


def model_spec(name: str) -> dict:
    """The `model:` mapping of a size (see the module docstring), as `to_config` reads it."""
    if name == "full":
        return {}

    run_cfg = OmegaConf.load(RUN_CONFIG)
    return OmegaConf.to_container(run_cfg, resolve=True)["model"]


def ensure_data(path: str, episodes: int) -> Path:
    """The scene buffer at `path` (one buffer directory, which the base commit's `load_buffer` also
    reads), made from a dataset of expert-driven train_mix episodes collected next to it if absent."""
    out = Path(path)
    if not is_buffer_dir(out):
        source = out.with_name(out.name + ".dataset")
        print(f"bench_train: collecting {episodes} episodes into {source}", file=sys.stderr)
        collect_dataset(
            {"output": str(source), "episodes": episodes, "workers": 1, "progress": False}
        )
        rb, _ = load_dataset(source)
        save_buffer(rb, out, {"source": source.name})
    return out


def base_tree(cfg: dict) -> Path:
    """A source tree of today's code: `base`, or `base_commit` exported once to a temp dir."""
    if cfg["base"]:
        return Path(cfg["base"])
    commit = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--verify", f"{cfg['base_commit']}^{{commit}}"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    tree = Path(tempfile.gettempdir()) / f"caps-rl-base-{commit[:12]}"
    if not (tree / "caps_rl" / "__init__.py").exists():
        tmp = Path(tempfile.mkdtemp(prefix="caps-rl-base-"))
        archive = subprocess.run(
            ["git", "-C", str(ROOT), "archive", "--format=tar", commit],
            capture_output=True,
            check=True,
        ).stdout
        subprocess.run(["tar", "-x", "-C", str(tmp)], input=archive, check=True)
        os.replace(tmp, tree) if not tree.exists() else None
    return tree


def run_worker(tree: Path, spec: dict) -> dict:
    """One `train_worker.py` process against the `caps_rl` of `tree`; its JSON result."""
    boot = f"import runpy; runpy.run_path({str(WORKER)!r}, run_name='__main__')"
    env = {**os.environ, "PYTHONPATH": str(tree)}
    proc = subprocess.run(
        [sys.executable, "-c", boot, json.dumps(spec)],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=WORKER_TIMEOUT_S,
    )
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(RESULT_PREFIX)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"bench_train worker ({tree}) failed:\n{proc.stderr[-3000:]}")
    return json.loads(lines[-1][len(RESULT_PREFIX) :])


def _rates(runs: list[dict], samples_key: str, prefix: str) -> dict[str, Any]:
    """Median samples/s on both clocks over the repeats of one (model, stage, tree)."""
    cpu = [r[samples_key] / r[f"{prefix}_cpu_s"] for r in runs]
    wall = [r[samples_key] / r[f"{prefix}_wall_s"] for r in runs]
    return {
        "process": float(np.median(cpu)),
        "wall": float(np.median(wall)),
        "repeats_process": cpu,
        "repeats_wall": wall,
    }


def run(cfg: dict) -> dict:
    """Every (model, tree) worker, interleaved; figures, ratios and goal checks (JSON-ready)."""
    data = ensure_data(cfg["data"], int(cfg["episodes"]))
    trees = {"old": base_tree(cfg), "new": ROOT}
    keys = ("relabel_batch_size", "threads", "device", "seed")
    common = {k: cfg[k] for k in keys} | {"eval_samples": cfg["eval_samples"], "data": str(data)}
    raw: dict[str, dict[str, list[dict]]] = {m: {t: [] for t in TREES} for m in cfg["models"]}
    for rep in range(int(cfg["repeats"])):
        order = TREES if rep % 2 == 0 else TREES[::-1]
        for model in cfg["models"]:
            spec = {**common, "model": model_spec(model), "stages": cfg["stages"]}
            for tree in order:
                res = run_worker(trees[tree], {**spec, **tree_settings(cfg, tree)})
                raw[model][tree].append(res)
                print(f"  rep {rep} {model} {tree}: done", file=sys.stderr, flush=True)
    figures: dict[str, Any] = {}
    for model, by_tree in raw.items():
        for stage in cfg["stages"]:
            figs = {}
            for tree, runs in by_tree.items():
                stage_runs = [r[stage] for r in runs]
                first = stage_runs[0]
                figs[tree] = {
                    "samples_per_s": _rates(stage_runs, "samples", "train"),
                    "eval_loss": first["eval_loss"],
                    "loss_last": first["loss_last"],
                    "loss_mean": first["loss_mean"],
                    "params": first["params"],
                    "param_checksum_start": first["param_checksum_start"],
                    "deterministic": len({r["eval_loss"] for r in stage_runs}) == 1,
                }
                if stage == "stage1":
                    figs[tree]["relabel_samples_per_s"] = _rates(
                        stage_runs, "relabel_samples", "relabel"
                    )
            old, new = figs["old"], figs["new"]
            figs["speedup"] = {
                c: ratio(new["samples_per_s"][c], old["samples_per_s"][c])
                for c in ("process", "wall")
            }
            figs["same_initial_weights"] = bool(
                np.isclose(old["param_checksum_start"], new["param_checksum_start"], rtol=1e-9)
            )
            if stage == "stage1":
                figs["relabel_speedup"] = {
                    c: ratio(new["relabel_samples_per_s"][c], old["relabel_samples_per_s"][c])
                    for c in ("process", "wall")
                }
            figures[f"{model}/{stage}"] = figs
    return {
        "config": {**cfg, "base_tree": str(trees["old"])},
        "machine": machine_info(  # torch_threads: this process's; the workers' own below
            worker_torch_threads=sorted(
                {
                    r["torch_threads"]
                    for by_tree in raw.values()
                    for rs in by_tree.values()
                    for r in rs
                }
            )
        ),
        "figures": figures,
        "goals": _goals(figures),
    }


def _goals(figures: dict) -> dict[str, Any]:
    goals = {}
    for key, figs in figures.items():
        speed = figs["speedup"]["process"]
        loss_ok = figs["new"]["eval_loss"] <= figs["old"]["eval_loss"] * (1 + 1e-3)
        goals[key] = {
            "speedup_process": speed,
            "goal": GOAL_SPEEDUP,
            "loss_not_worse": loss_ok,
            "pass": speed is not None and speed >= GOAL_SPEEDUP and loss_ok,
        }
        if "relabel_samples_per_s" in figs["new"]:
            rate = figs["new"]["relabel_samples_per_s"]["process"]
            goals[key.replace("stage1", "relabel")] = {
                "samples_per_s_process": rate,
                "goal": GOAL_RELABEL_SAMPLES_PER_S,
                "pass": rate >= GOAL_RELABEL_SAMPLES_PER_S,
            }
    return goals


def format_table(result: dict) -> str:
    """Markdown: samples/s old and new (CPU / wall), ratios, held-out loss old and new, goals."""
    rows = []
    for key, figs in result["figures"].items():
        model, stage = key.split("/")
        old, new = figs["old"], figs["new"]
        sp = figs["speedup"]

        def rate(f):
            return f"{f['process']:.0f} / {f['wall']:.0f}"

        rows.append(
            [
                model,
                stage,
                rate(old["samples_per_s"]),
                rate(new["samples_per_s"]),
                f"{sp['process']:.2f}x / {sp['wall']:.2f}x",
                f"{old['eval_loss']:.4f}",
                f"{new['eval_loss']:.4f}",
            ]
        )
        if stage == "stage1":
            rs = figs["relabel_speedup"]
            rows.append(
                [
                    model,
                    "relabel",
                    rate(old["relabel_samples_per_s"]),
                    rate(new["relabel_samples_per_s"]),
                    f"{rs['process']:.2f}x / {rs['wall']:.2f}x",
                    "-",
                    "-",
                ]
            )
    header = [
        "model",
        "phase",
        "old samples/s (CPU / wall)",
        "new samples/s (CPU / wall)",
        "new / old",
        "old held-out loss",
        "new held-out loss",
    ]
    goals = [
        f"- {k}: {'PASS' if g['pass'] else 'FAIL'} "
        + (
            f"{g['speedup_process']:.2f}x (goal >= {g['goal']}x), loss not worse: {g['loss_not_worse']}"
            if "speedup_process" in g
            else f"{g['samples_per_s_process']:.0f} samples/s (goal >= {g['goal']:.0f})"
        )
        for k, g in result["goals"].items()
    ]
    cfg, machine = result["config"], result["machine"]
    new = tree_settings(cfg, "new")
    settings = f"{cfg['steps']} steps x batch {cfg['batch_size']} (lr {cfg['lr']})"
    if new != tree_settings(cfg, "old"):
        settings = (
            f"old {settings}, new {new['steps']} steps x batch {new['batch_size']} (lr {new['lr']})"
        )
    note = (
        f"\n{settings}, {cfg['repeats']} interleaved repeats "
        f"(median), worker threads {machine['worker_torch_threads']}, device {cfg['device']}, "
        f"cpus {machine['cpus']}, "
        f"load average {', '.join(f'{x:.1f}' for x in machine['load_average'])}"
    )
    return (
        markdown_table(header, rows, numeric=range(2, 7)) + note + "\n\nGoals:\n" + "\n".join(goals)
    )
