"""Closed-loop evaluation of a learned planner: today's path against lock-step batches and the
frozen neighbour search, in one run, with the per-scenario outcomes compared and the time split.

Entry point: scripts/bench_eval.py. A planner checkpoint (default: uniform seed 0 of the `bench`
grid, committed under results/bench) drives `per_family` scenarios of every family of `suite`,
in one process on one thread, once per case. `today`: one scenario after another (`run_episode`)
with highway-env's own neighbour search, what evaluation was before the frozen neighbour search; `batch_K`: K
scenarios side by side with one batched planner call per replan (`run_lockstep`; batch 1 = one by
one), with the frozen neighbour search (caps_rl.sim.neighbours). The cases are timed interleaved,
`repeats` times, the order rotating (caps_rl.bench.timing); figures are medians of seconds per
scenario on process CPU time and on wall time.

Outcomes: every case's rows are compared with today's, scenario by scenario, on the discrete
outcome (success, completed, timeout, collisions, off-road, steps); the largest driving-score
difference is reported beside them (a batched float32 matrix product rounds differently from a
batch of one, so a plan can differ in its last bits; the outcomes must not).

The split: one more pass per case with the simulation step (`Scenario.step`), the scene
(`PlannerDriver.scene`: recorder + `build_scene`), the planner call (`PlannerDriver.plan_scenes`)
and the episode record (`EpisodeRun._record`: the metrics' per-step log) timed on the thread's CPU
clock; the rest is tracking and the loop. It bounds what batching can give: batch K removes at most
the planner's share, never the simulation's.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from pathlib import Path

import torch

from caps_rl.bench.report import machine_info, markdown_table
from caps_rl.bench.timing import interleaved, ratio, summary
from caps_rl.cli import parse_families, parse_key_values
from caps_rl.eval.closed_loop import run_suite
from caps_rl.eval.metrics import OUTCOME_KEYS
from caps_rl.eval.policies import PlannerDriver
from caps_rl.eval.report import select_specs
from caps_rl.eval.rollout import EpisodeRun
from caps_rl.sim.neighbours import highway_env_search
from caps_rl.sim.scenarios import Scenario

ROOT = Path(__file__).resolve().parents[2]
DEFAULTS = {
    "checkpoint": "results/bench/uniform_seed0.planner.pt",
    "suite": "bench220",
    "families": "all",
    "per_family": 2,
    "batches": "1,8",
    "repeats": 2,
    "output": "",
}
GOAL_SPEEDUP = 3.0  # bench220 with the planner, new / today's
COMPONENTS = ("simulation", "scene", "planner", "record")
TODAY = "today"  # batch 1 with highway-env's neighbour search


def parse_args(argv: list[str]) -> dict:
    cfg = parse_key_values(argv, DEFAULTS, minimum={"per_family": 1, "repeats": 1})
    try:
        batches = [int(b) for b in str(cfg["batches"]).split(",") if b]
    except ValueError:
        raise SystemExit(f"batches={cfg['batches']!r}: a comma list of ints >= 1") from None
    if not batches or min(batches) < 1:
        raise SystemExit(f"batches={cfg['batches']!r}: a comma list of ints >= 1")
    cfg["batches"] = sorted(set(batches))
    cfg["families"] = parse_families(cfg["families"])
    path = Path(cfg["checkpoint"])
    cfg["checkpoint"] = str(path if path.is_absolute() else ROOT / path)
    if not Path(cfg["checkpoint"]).is_file():
        raise SystemExit(f"checkpoint={cfg['checkpoint']!r}: no such file")
    return cfg


def bench_specs(suite_name: str, per_family: int, families=None) -> list:
    """The first `per_family` scenarios of each of `families` (default all) in the suite, in the
    suite's order."""
    try:
        specs = select_specs(suite_name, families)
    except ValueError as exc:
        raise SystemExit(f"suite={suite_name!r}: {exc}") from None
    seen: dict[str, int] = {}
    out = []
    for spec in specs:
        seen[spec.family] = seen.get(spec.family, 0) + 1
        if seen[spec.family] <= per_family:
            out.append(spec)
    return out


def run_case(specs: list, checkpoint: str, batch: int, today: bool = False) -> list[dict]:
    """The rows of one pass over `specs`, in this process (`today`: highway-env's search)."""
    with highway_env_search() if today else nullcontext():
        return run_suite(
            specs,
            "checkpoint",
            workers=1,
            progress=False,
            driver_kwargs={"checkpoint": checkpoint},
            batch=batch,
        )


def outcome_changes(base: list[dict], rows: list[dict]) -> list[dict]:
    """Scenarios whose discrete outcome differs from the baseline's rows (with both DS)."""
    changes = []
    for a, b in zip(base, rows, strict=True):
        keys = [k for k in OUTCOME_KEYS if a.get(k) != b.get(k)]
        if keys:
            keys.append("ds")
            changes.append(
                {
                    "family": a["family"],
                    "seed": a["seed"],
                    **{k: [a.get(k), b.get(k)] for k in keys},
                }
            )
    return changes


@contextmanager
def component_clock() -> Iterator[dict[str, float]]:
    """Thread-CPU seconds spent in each of COMPONENTS while the block runs (patched methods,
    restored on exit). Only for the in-process, one-thread passes of this benchmark."""
    targets = {
        "simulation": (Scenario, "step"),
        "scene": (PlannerDriver, "scene"),
        "planner": (PlannerDriver, "plan_scenes"),
        "record": (EpisodeRun, "_record"),
    }
    spent = dict.fromkeys(COMPONENTS, 0.0)
    originals = {name: getattr(cls, attr) for name, (cls, attr) in targets.items()}

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            t0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                spent[name] += time.thread_time() - t0

        return wrapper

    for name, (cls, attr) in targets.items():
        setattr(cls, attr, timed(name, originals[name]))
    try:
        yield spent
    finally:
        for name, (cls, attr) in targets.items():
            setattr(cls, attr, originals[name])


def max_ds_difference(base: list[dict], rows: list[dict]) -> float:
    return max(
        abs(float(a.get("ds", 0.0)) - float(b.get("ds", 0.0)))
        for a, b in zip(base, rows, strict=True)
    )


def split(specs: list, checkpoint: str, batch: int, today: bool) -> dict[str, float]:
    """Thread-CPU seconds per scenario of each component, and of the rest, for one pass."""
    t0 = time.thread_time()
    with component_clock() as spent:
        run_case(specs, checkpoint, batch, today)
    total = time.thread_time() - t0
    per = {k: v / len(specs) for k, v in spent.items()}
    per["rest"] = total / len(specs) - sum(per.values())
    per["total"] = total / len(specs)
    return per


def run(cfg: dict) -> dict:
    torch.set_num_threads(1)  # what a spawn eval worker uses (caps_rl.threads)
    specs = bench_specs(cfg["suite"], cfg["per_family"], cfg["families"])
    plan = {TODAY: (1, True)} | {f"batch_{b}": (b, False) for b in cfg["batches"]}
    rows: dict[str, list[list[dict]]] = {n: [] for n in plan}

    def case(name: str):
        batch, today = plan[name]
        return lambda: rows[name].append(run_case(specs, cfg["checkpoint"], batch, today))

    times = interleaved({n: case(n) for n in plan}, repeats=cfg["repeats"], warmup=1)
    base = rows[TODAY][0]
    cases = {}
    for name, (batch, today) in plan.items():
        per_scn = [(w / len(specs), c / len(specs)) for w, c in times[name]]
        first = rows[name][0]
        cases[name] = {
            "batch": batch,
            "neighbour_search": "highway-env" if today else "frozen",
            "s_per_scenario": summary(per_scn, "s", "process"),
            "changes": outcome_changes(base, first),
            "max_ds_difference": max_ds_difference(base, first),
            "repeats_deterministic": all(not outcome_changes(first, r) for r in rows[name]),
            "success_rate": sum(bool(r.get("success")) for r in first) / len(specs),
            "split_cpu_s": split(specs, cfg["checkpoint"], batch, today),
        }
    one = cases[TODAY]["s_per_scenario"]
    speedups = {
        name: {
            "process": ratio(one["median_process"], c["s_per_scenario"]["median_process"]),
            "wall": ratio(one["median_wall"], c["s_per_scenario"]["median_wall"]),
        }
        for name, c in cases.items()
    }
    return {
        "config": cfg,
        "scenarios": len(specs),
        "families": sorted({s.family for s in specs}),
        "cases": cases,
        "speedup_over_today": speedups,
        "goal_speedup": GOAL_SPEEDUP,
        "machine": machine_info(),
    }


def bound(split_cpu: dict[str, float]) -> float | None:
    """The most any batching of the planner can give: total / (total - planner share)."""
    return ratio(split_cpu["total"], split_cpu["total"] - split_cpu["planner"])


def format_lines(res: dict) -> str:
    cfg = res["config"]
    lines = [
        f"{res['scenarios']} scenarios ({cfg['per_family']} per family of {cfg['suite']}: "
        f"{', '.join(res['families'])}), "
        f"checkpoint {cfg['checkpoint']}, 1 thread, {cfg['repeats']} interleaved repeats"
    ]
    header = ["case", "s / scenario (CPU)", "(wall)", "speed-up over today, CPU", "wall", "SR %"]
    table = []
    for name, c in res["cases"].items():
        s, up = c["s_per_scenario"], res["speedup_over_today"][name]
        table.append(
            [
                name,
                f"{s['median_process']:.3f}",
                f"{s['median_wall']:.3f}",
                f"{up['process']:.2f}x",
                f"{up['wall']:.2f}x",
                f"{100 * c['success_rate']:.1f}",
            ]
        )
    lines.append(markdown_table(header, table))
    header = ["case", *COMPONENTS, "rest", "total [ms / scenario, thread CPU]", "planner share"]
    table = []
    for name, c in res["cases"].items():
        sp = c["split_cpu_s"]
        share = sp["planner"] / sp["total"] if sp["total"] > 0 else 0.0
        table.append(
            [name, *(f"{1e3 * sp[k]:.0f}" for k in (*COMPONENTS, "rest", "total")), f"{share:.2f}"]
        )
    lines.append(markdown_table(header, table))
    for name in (TODAY, "batch_1"):
        lines.append(
            f"bound from batching the planner alone over {name} (its total / its total without "
            f"the planner): {bound(res['cases'][name]['split_cpu_s']):.2f}x"
        )
    best = max(res["speedup_over_today"].values(), key=lambda up: up["process"])
    verdict = "met" if best["process"] >= res["goal_speedup"] else "MISSED"
    lines.append(
        f"best speed-up over today: {best['process']:.2f}x CPU, {best['wall']:.2f}x wall "
        f"(goal >= {res['goal_speedup']:.1f}x: {verdict})"
    )
    for name, c in res["cases"].items():
        verdict = "equal to today's" if not c["changes"] else f"{len(c['changes'])} CHANGED"
        lines.append(
            f"{name}: outcomes {verdict} (largest DS difference {c['max_ds_difference']:.1e}); "
            f"repeats deterministic: {c['repeats_deterministic']}"
        )
        for ch in c["changes"][:10]:
            lines.append(f"  {ch}")
    return "\n".join(lines)
