"""Median cost of one expert plan vs one env step (Scenario.step), on the same scenes, in one run.

The expert drives every scenario closed loop (plan every 2 steps through the Tracker), so plan and
step are timed on exactly the states the expert visits. Wall time (perf_counter) and CPU time of
the thread (thread_time, robust to a shared machine) are both reported; the goal is a plan that
costs <= 10 ms and no more than the 2 simulation steps between replans (ratio <= 2).

Entry point (plain key=value overrides):
    python scripts/bench_expert.py [families=all|cruise,dense,...] [seeds=3] [seed0=1000000]
                                   [max_steps=200] [output=bench_expert.json]
"""

from __future__ import annotations

import time

import numpy as np

from caps_rl.bench.timing import Stopwatch
from caps_rl.cli import parse_families, parse_key_values
from caps_rl.sim.control import Tracker, plan_to_world
from caps_rl.sim.expert import Expert
from caps_rl.sim.scenarios import Scenario, ScenarioSpec

DEFAULTS = {"families": "all", "seeds": 3, "seed0": 1_000_000, "max_steps": 200, "output": ""}
REPLAN_EVERY = 2  # [steps] 0.2 s between plans


def parse_args(argv: list[str]) -> dict:
    cfg = parse_key_values(argv, DEFAULTS, minimum={"seeds": 1, "max_steps": 1, "seed0": 0})
    cfg["families"] = parse_families(cfg["families"])
    return cfg


def bench_episode(spec: ScenarioSpec, max_steps: int) -> dict[str, list[float]]:
    """Closed-loop expert episode; per-call wall / CPU seconds of plan and of step."""
    sc = Scenario(spec)
    expert = Expert()
    tracker = Tracker(accel_range=sc.ACCEL_RANGE, steer_range=sc.STEER_RANGE)
    out = {"plan_wall": [], "plan_cpu": [], "step_wall": [], "step_cpu": []}
    plan_world = None
    for k in range(max_steps):
        if sc.status()["done"]:
            break
        e = sc.ego
        if k % REPLAN_EVERY == 0:
            with Stopwatch(time.thread_time) as sw:
                plan = expert.plan(sc)
            out["plan_cpu"].append(sw.cpu)
            out["plan_wall"].append(sw.wall)
            plan_world = plan_to_world(plan, e.position[0], e.position[1], e.heading)
        accel, steer = tracker.act(plan_world, e.position[0], e.position[1], e.heading, e.speed)
        with Stopwatch(time.thread_time) as sw:
            sc.step(accel, steer)
        out["step_cpu"].append(sw.cpu)
        out["step_wall"].append(sw.wall)
    return out


def summary(times: dict[str, list[float]]) -> dict[str, float]:
    med = {k: 1e3 * float(np.median(v)) for k, v in times.items() if v}
    return {
        "plan_ms_wall": med["plan_wall"],
        "step_ms_wall": med["step_wall"],
        "ratio_wall": med["plan_wall"] / med["step_wall"],
        "plan_ms_cpu": med["plan_cpu"],
        "step_ms_cpu": med["step_cpu"],
        "ratio_cpu": med["plan_cpu"] / med["step_cpu"],
        "plan_ms_cpu_p90": 1e3 * float(np.percentile(times["plan_cpu"], 90)),
        "plans": len(times["plan_cpu"]),
        "steps": len(times["step_cpu"]),
    }


def run(cfg: dict) -> dict[str, dict[str, float]]:
    """Per family and overall: median plan / step costs (`summary`) over the closed-loop episodes."""
    Expert().plan(Scenario(ScenarioSpec(cfg["families"][0], cfg["seed0"])))  # warm imports / caches
    rows, total = {}, {"plan_wall": [], "plan_cpu": [], "step_wall": [], "step_cpu": []}
    for fam in cfg["families"]:
        fam_times = {k: [] for k in total}
        for i in range(cfg["seeds"]):
            t = bench_episode(ScenarioSpec(fam, cfg["seed0"] + i), cfg["max_steps"])
            for k in total:
                fam_times[k] += t[k]
                total[k] += t[k]
        rows[fam] = summary(fam_times)
    rows["overall"] = summary(total)
    return rows


def format_lines(rows: dict[str, dict[str, float]]) -> str:
    """The text report: a fixed-width row per family, then the overall sentence."""
    head = (
        f"{'family':18s} {'plan ms':>8s} {'step ms':>8s} {'ratio':>6s} | {'plan cpu':>8s} "
        f"{'step cpu':>8s} {'ratio':>6s} {'p90 cpu':>8s} {'plans':>6s}"
    )
    lines = [head, "-" * len(head)]
    for name, r in rows.items():
        lines.append(
            f"{name:18s} {r['plan_ms_wall']:8.2f} {r['step_ms_wall']:8.2f} {r['ratio_wall']:6.2f} | "
            f"{r['plan_ms_cpu']:8.2f} {r['step_ms_cpu']:8.2f} {r['ratio_cpu']:6.2f} "
            f"{r['plan_ms_cpu_p90']:8.2f} {r['plans']:6d}"
        )
    o = rows["overall"]
    lines.append(
        f"\nmedian per plan {o['plan_ms_wall']:.2f} ms wall ({o['plan_ms_cpu']:.2f} ms CPU), per step "
        f"{o['step_ms_wall']:.2f} ms wall ({o['step_ms_cpu']:.2f} ms CPU): plan / step = "
        f"{o['ratio_wall']:.2f} wall, {o['ratio_cpu']:.2f} CPU (goal: plan <= 10 ms and <= 2 steps)"
    )
    return "\n".join(lines)
