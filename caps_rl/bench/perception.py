"""Per-frame cost of the scene tensors under perception=noisy against privileged, in one run.

The expert drives every scenario closed loop (a replan every 0.2 s through the Tracker); at every
replan both builders process the same state, in alternating order: privileged = `SceneRecorder.record`
+ `build_scene`; noisy = `PerceptionRecorder.record` (truth, detector, tracker) + `build_scene` +
`hindsight_view` (the truth a noisy scene carries for its hindsight futures), i.e. all that
`DrivingEnv` does for the learner's scene under each perception. CPU time of the thread
(thread_time: robust on a shared machine) and wall time; medians per family and overall.

Entry point (plain key=value overrides):
    python scripts/bench_perception.py [families=all|cruise,dense,...] [seeds=3] [seed0=1000000]
                                       [max_steps=200] [output=bench_perception.json]
"""

from __future__ import annotations

import time

import numpy as np

from caps_rl.bench.expert import parse_args
from caps_rl.bench.report import markdown_table
from caps_rl.bench.timing import Stopwatch
from caps_rl.sim.contract import CONTROL_STEPS_PER_REPLAN
from caps_rl.sim.control import Tracker, plan_to_world
from caps_rl.sim.expert import Expert
from caps_rl.sim.perception import NoiseParams, PerceptionRecorder, hindsight_view
from caps_rl.sim.scenarios import Scenario, ScenarioSpec
from caps_rl.sim.scene import SceneRecorder, build_scene

__all__ = ["bench_episode", "format_lines", "parse_args", "run"]


def _privileged(rec: SceneRecorder, sc) -> None:
    rec.record(sc)
    build_scene(rec, sc)


def _noisy(rec: PerceptionRecorder, sc) -> None:
    rec.record(sc)
    hindsight_view(rec, build_scene(rec, sc))


def bench_episode(spec: ScenarioSpec, max_steps: int) -> dict[str, list[float]]:
    """Closed-loop expert episode; per-frame wall / CPU seconds of each builder, and the number of
    road objects and of selected agents per frame."""
    sc = Scenario(spec)
    expert, tracker = Expert(), Tracker(accel_range=sc.ACCEL_RANGE, steer_range=sc.STEER_RANGE)
    recs = {"privileged": SceneRecorder(), "noisy": PerceptionRecorder(NoiseParams())}
    build = {"privileged": _privileged, "noisy": _noisy}
    out = {f"{n}_{c}": [] for n in recs for c in ("wall", "cpu")}
    out["objects"] = []
    plan_world = None
    for k in range(max_steps):
        if sc.status()["done"]:
            break
        e = sc.ego
        if k % CONTROL_STEPS_PER_REPLAN == 0:
            order = list(recs) if (k // CONTROL_STEPS_PER_REPLAN) % 2 == 0 else list(recs)[::-1]
            for name in order:
                with Stopwatch(time.thread_time) as sw:
                    build[name](recs[name], sc)
                out[f"{name}_cpu"].append(sw.cpu)
                out[f"{name}_wall"].append(sw.wall)
            out["objects"].append(len(sc.others))
            plan_world = plan_to_world(expert.plan(sc), e.position[0], e.position[1], e.heading)
        accel, steer = tracker.act(plan_world, e.position[0], e.position[1], e.heading, e.speed)
        sc.step(accel, steer)
    return out


def summary(times: dict[str, list[float]]) -> dict[str, float]:
    med = {k: float(np.median(v)) for k, v in times.items() if v}
    ms = 1e3
    return {
        "privileged_ms_wall": ms * med["privileged_wall"],
        "noisy_ms_wall": ms * med["noisy_wall"],
        "ratio_wall": med["noisy_wall"] / med["privileged_wall"],
        "privileged_ms_cpu": ms * med["privileged_cpu"],
        "noisy_ms_cpu": ms * med["noisy_cpu"],
        "ratio_cpu": med["noisy_cpu"] / med["privileged_cpu"],
        "objects": med["objects"],
        "frames": len(times["noisy_cpu"]),
    }


def run(cfg: dict) -> dict[str, dict[str, float]]:
    """Per family and overall: median per-frame cost of each builder (`summary`)."""
    bench_episode(ScenarioSpec(cfg["families"][0], cfg["seed0"]), 4)  # warm imports and caches
    rows, total = {}, {}
    for fam in cfg["families"]:
        fam_times: dict[str, list[float]] = {}
        for i in range(cfg["seeds"]):
            for key, v in bench_episode(
                ScenarioSpec(fam, cfg["seed0"] + i), cfg["max_steps"]
            ).items():
                fam_times.setdefault(key, []).extend(v)
                total.setdefault(key, []).extend(v)
        rows[fam] = summary(fam_times)
    rows["overall"] = summary(total)
    return rows


def format_lines(rows: dict[str, dict[str, float]]) -> str:
    """A markdown table per family and overall, then the overall sentence."""
    table = markdown_table(
        ["family", "priv ms", "noisy ms", "ratio", "priv CPU ms", "noisy CPU ms", "ratio CPU"]
        + ["objects", "frames"],
        [
            [name]
            + [f"{r[k]:.3f}" for k in ("privileged_ms_wall", "noisy_ms_wall")]
            + [f"{r['ratio_wall']:.2f}"]
            + [f"{r[k]:.3f}" for k in ("privileged_ms_cpu", "noisy_ms_cpu")]
            + [f"{r['ratio_cpu']:.2f}", f"{r['objects']:.0f}", r["frames"]]
            for name, r in rows.items()
        ],
    )
    o = rows["overall"]
    return (
        f"{table}\n\nmedian per frame: privileged {o['privileged_ms_cpu']:.3f} ms CPU, noisy "
        f"{o['noisy_ms_cpu']:.3f} ms CPU: noisy / privileged = {o['ratio_cpu']:.2f} CPU, "
        f"{o['ratio_wall']:.2f} wall"
    )
