"""Collection throughput against raw env stepping and the fair baseline: same scenarios, one run.

Entry point: scripts/bench_collect.py.

    python scripts/bench_collect.py [episodes=24] [model=run|full] [envs=4] [ray=true]
                                    [repeats=3] [output=bench_collect.json]

raw:       the simulator alone: Scenario.step x 2 per sample (one replan), driven by the Tracker on
           a fixed plan (straight ahead at the start speed), as many samples per scenario as the
           learner's collection gave; no expert, no scene tensors, no TorchRL.
raw_label: the same loop plus the expert's plan at every replanned state (the fixed plan's states).
same states (the fair baseline: what a labelled DAgger sample cannot skip): raw
           stepping plus the expert's label at the very states the collection labels, bit for bit:
           expert states, the expert's label drives; learner states, the planner drives, its call
           and the scene tensors it reads not timed (`raw_rate`, tested against the collection).
collect:   `caps_rl.data.collect.EpisodeCollector` (DrivingEnv in TorchRL collector workers): scene
           tensors, the expert's label at every state, hindsight, episode assembly in this process;
           driver = the learned planner (beta 0) or the expert (beta 1); 1 and 2 worker processes,
           one env per worker and `envs` per worker (one batched planner call for all of them),
           the process backend and (ray=true) the Ray backend on a local instance; every
           collector started and warmed up before timing.
model:     run = the planner of `configs/continual_train.yaml` (what the README's main command
           trains); full = the `caps_rl.config.ModelConfig` defaults (d_model 128, 3 layers). Its
           weights are untrained: only the cost matters here.

The scenarios are the default run's rounds: `round_specs(0, r, collect.episodes_per_round)` for
r = 0, 1, ... Use enough episodes that the two workers finish together: with 6, one worker idles
while the other runs the longest episode, which measures the round's imbalance, not throughput.
Every case runs `repeats` times, interleaved, the order rotating each repeat. The process
backend's collectors are started and warmed up first and stay up (an idle one holds its workers
blocked, not spinning); a Ray collector is started, warmed up and closed for each of its turns
(closing one ends its local Ray instance, and one instance runs at a time). Samples/s =
samples / wall time, the median over the repeats; a ratio is the median of the per-repeat ratios
of two cases timed in the same repeat, with their range. Goals: expert-driven >= 0.85 x
its same states, learner-driven >= 0.75 x its same states (1 worker), 2 workers >= 1.7 x 1, Ray >=
0.9 x process.
"""

from __future__ import annotations

import functools
import itertools
import time
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf

from caps_rl.bench.timing import Stopwatch, rotation
from caps_rl.cli import parse_key_values
from caps_rl.config import to_config
from caps_rl.data.collect import CollectorConfig, CollectStats, EpisodeCollector
from caps_rl.models.planner import PLANNER_IN_KEYS, Planner, PlannerConfig
from caps_rl.run.seeding import round_specs
from caps_rl.sim.contract import CONTROL_STEPS_PER_REPLAN, FUTURE_STEPS, REPLAN_DT
from caps_rl.sim.control import Tracker, plan_to_world
from caps_rl.sim.env import OFFROAD_GRACE_S, offroad_timer
from caps_rl.sim.expert import Expert
from caps_rl.sim.perception import make_recorder
from caps_rl.sim.scenarios import Scenario
from caps_rl.sim.scene import build_scene

ROOT = Path(__file__).resolve().parents[2]
DEFAULTS = {"episodes": 24, "model": "run", "envs": 4, "ray": True, "repeats": 3, "output": ""}
MODELS = ("run", "full")
RUN_CONFIG = ROOT / "configs" / "continual_train.yaml"  # the default run: its planner, its rounds


def parse_args(argv: list[str]) -> dict:
    # at least one episode per worker, and one env per worker at least
    cfg = parse_key_values(argv, DEFAULTS, minimum={"episodes": 2, "envs": 1, "repeats": 1})
    if cfg["model"] not in MODELS:
        raise SystemExit(f"model={cfg['model']!r}; valid: {', '.join(MODELS)}")
    return cfg


def planner_config(model: str, run_cfg):
    """The PlannerConfig of `model` (see the module docstring); run_cfg: the default run's yaml."""
    if model == "run":
        model_cfg = OmegaConf.to_container(run_cfg.model, resolve=False) | {"vq": {}}
        m = to_config({"model": model_cfg}).model
    else:
        m = to_config({}).model
    return PlannerConfig(encoder=replace(m.encoder, use_future=False), decoder=m.decoder)


DRIVERS = ("fixed", "expert", "learner")


def raw_rate(
    specs, lengths, label: bool = False, driver: str = "fixed", planner=None
) -> tuple[int, float]:
    """(samples, seconds) of the simulator alone, each episode as many replans as collected; with
    ``label``, plus the expert's plan at every replanned state.

    driver: whose plan the tracker follows between replans.
      fixed:   straight ahead at the start speed (the label is computed, not driven); it steps on
               through a collision or off-road, so every scenario runs its full length.
      expert:  the expert's label itself, rounded to float32 as in a sample: the very states of
               an expert-driven collection of the same specs (needs ``label``).
      learner: ``planner``'s plan on the scene of each state, as the collection's worker makes it:
               the states of a learner-driven collection. The recording, the scene tensors and the
               planner's call are not timed (they are the collection's own costs, not the
               baseline's); only the episode's set-up, the stepping and the labels are.
    With the expert or the learner driving, an episode's control steps stop where the env's do
    (done, or off-road for the grace time).
    """
    if driver not in DRIVERS:
        raise ValueError(f"driver={driver!r}; valid: {', '.join(DRIVERS)}")
    if driver == "expert" and not label:
        raise ValueError("driver='expert' drives on the label: it needs label=True")
    if driver == "learner" and planner is None:
        raise ValueError("driver='learner' needs a planner")
    n, untimed = 0, 0.0
    expert = Expert() if label else None
    recorder = make_recorder("privileged", None) if driver == "learner" else None
    with Stopwatch() as sw:
        for spec, length in zip(specs, lengths, strict=True):
            sc = Scenario(spec)
            tracker = Tracker()
            if expert is not None:
                expert.reset()
            v0 = float(sc.ego.speed)
            t = REPLAN_DT * np.arange(1, FUTURE_STEPS + 1)
            plan = np.stack([v0 * t, 0 * t, 0 * t, v0 + 0 * t], -1)
            offroad_s = 0.0
            if recorder is not None:
                recorder.reset()
            for _ in range(length):
                if expert is not None:
                    label_plan = expert.plan(sc)
                    if driver == "expert":
                        plan = np.asarray(label_plan, dtype=np.float32).astype(np.float64)
                if recorder is not None:
                    t0 = time.perf_counter()
                    recorder.record(sc)
                    with torch.inference_mode():
                        scene = build_scene(recorder, sc).select(*PLANNER_IN_KEYS).unsqueeze(0)
                        plan = planner.plan(scene)[0].to(torch.float64).numpy()
                    untimed += time.perf_counter() - t0
                ego = sc.ego
                plan_world = plan_to_world(plan, ego.position[0], ego.position[1], ego.heading)
                for _ in range(CONTROL_STEPS_PER_REPLAN):
                    ego = sc.ego
                    sc.step(
                        *tracker.act(
                            plan_world, ego.position[0], ego.position[1], ego.heading, ego.speed
                        )
                    )
                    status = sc.status()
                    if driver == "fixed":
                        continue
                    offroad_s, offroad_out = offroad_timer(offroad_s, status, OFFROAD_GRACE_S)
                    if status["done"] or offroad_out:
                        break
                n += 1
    return n, sw.wall - untimed


def collect_rate(collector, specs, planner, beta: float, ids) -> tuple[int, float, dict[int, int]]:
    """(samples, seconds, length per episode id) of one collection call."""
    stats = CollectStats()
    lengths = {}
    with Stopwatch() as sw:
        for result in collector.collect(
            specs, episode_ids=ids, beta=beta, planner=planner, stats=stats
        ):
            if result.samples is not None:
                lengths[result.episode] = result.steps
    if stats.dropped:
        raise RuntimeError(f"benchmark collection dropped episodes: {stats.errors}")
    return stats.samples, sw.wall, lengths


def settings(envs: int, ray: bool) -> list[tuple[str, int, int]]:
    """(backend, workers, envs per worker) of every collector the benchmark times."""
    out = [("process", 1, 1), ("process", 2, 1)]
    if envs > 1:
        out += [("process", 1, envs), ("process", 2, envs)]
    if ray:
        out += [("ray", 1, 1), ("ray", 2, 1)]
    return out


def setting_name(backend: str, workers: int, envs: int) -> str:
    """``1w``, ``2w_e4``, ``2w_ray``: the suffix of the setting's cases."""
    return (
        f"{workers}w"
        + ("" if envs == 1 else f"_e{envs}")
        + ("" if backend == "process" else f"_{backend}")
    )


def timed_runs(units: dict, repeats: int) -> dict[str, list[tuple[int, float]]]:
    """(samples, seconds) of every case in every repeat. A unit times one or more cases and returns
    them by name; the units run interleaved, their order rotating each repeat, so that a neighbour's
    load or a slow stretch of the machine hits all of them alike."""
    names = list(units)
    out: dict[str, list[tuple[int, float]]] = {}
    for rep in range(repeats):
        for name in rotation(names, rep):
            for case, result in units[name]().items():
                out.setdefault(case, []).append(result)
    return out


def _rates(runs: dict[str, list[tuple[int, float]]]) -> dict[str, list[float]]:
    return {k: [s / w for s, w in v] for k, v in runs.items()}


def paired_ratio(rates: dict[str, list[float]], a: str, b: str) -> dict[str, float]:
    """a / b within each repeat (both timed in it): median, min and max over the repeats."""
    per = [x / y for x, y in zip(rates[a], rates[b], strict=True)]
    return {"median": float(np.median(per)), "min": float(min(per)), "max": float(max(per))}


def run(cfg: dict) -> dict:
    n = cfg["episodes"]
    run_cfg = OmegaConf.load(RUN_CONFIG)
    per_round = int(run_cfg.collect.episodes_per_round)  # the trainer's rounds of the mix
    specs = [s for r in range(-(-n // per_round)) for s in round_specs(0, r, per_round)][:n]
    torch.manual_seed(0)
    planner = Planner(planner_config(cfg["model"], run_cfg)).eval()
    envs = int(cfg["envs"])
    fresh = itertools.count(100_000, n)  # first episode id of each call: every call's ids are new

    def ids() -> list[int]:
        first = next(fresh)
        return list(range(first, first + n))

    def start(setting: tuple[str, int, int]) -> EpisodeCollector:
        backend, workers, k = setting
        ccfg = CollectorConfig(workers=workers, envs_per_worker=k, backend=backend, progress=False)
        col = EpisodeCollector(ccfg, planner_cfg=planner.cfg)
        collect_rate(col, specs[: workers * k], planner, 0.0, ids()[: workers * k])  # workers up
        return col

    with ExitStack() as stack:
        # process collectors stay up throughout (idle, their workers block on the full queue);
        # a Ray collector is started for each of its turns: one local Ray instance at a time
        process = {
            s: stack.enter_context(start(s)) for s in settings(envs, False) if s[0] == "process"
        }

        def unit(setting: tuple[str, int, int]) -> dict[str, tuple[int, float]]:
            name = setting_name(*setting)
            with ExitStack() as turn:
                col = process.get(setting) or turn.enter_context(start(setting))
                return {
                    f"collect_{who}_{name}": collect_rate(col, specs, planner, beta, ids())[:2]
                    for who, beta in (("learner", 0.0), ("expert", 1.0))
                }

        # the baselines step as many samples per scenario as the collection (deterministic)
        lengths = {}
        for who, beta in (("learner", 0.0), ("expert", 1.0)):
            got = collect_rate(process[("process", 1, 1)], specs, planner, beta, ids())[2]
            lengths[who] = [got[e] for e in sorted(got)]
        learner, expert = lengths["learner"], lengths["expert"]
        units = {
            "raw": lambda: {"raw_fixed_plan": raw_rate(specs, learner)},
            "raw_label": lambda: {"raw_plus_label": raw_rate(specs, learner, label=True)},
            "raw_label_expert": lambda: {
                "raw_plus_label_expert_states": raw_rate(specs, expert, True, "expert")
            },
            "raw_label_learner": lambda: {
                "raw_plus_label_learner_states": raw_rate(specs, learner, True, "learner", planner)
            },
        }
        for setting in settings(envs, cfg["ray"]):
            units[setting_name(*setting)] = functools.partial(unit, setting)
        runs = timed_runs(units, int(cfg["repeats"]))
    rates = _rates(runs)
    rate = {k: float(np.median(v)) for k, v in rates.items()}
    pairs = {
        # the goals' baselines: raw stepping + the label at the collection's own states
        "learner_1w_over_same_states": ("collect_learner_1w", "raw_plus_label_learner_states"),
        "expert_1w_over_same_states": ("collect_expert_1w", "raw_plus_label_expert_states"),
        # against the fixed plan's states (the baseline of the first measurements)
        "learner_1w_over_raw": ("collect_learner_1w", "raw_fixed_plan"),
        "expert_1w_over_raw": ("collect_expert_1w", "raw_fixed_plan"),
        "label_cost_raw_label_over_raw": ("raw_plus_label", "raw_fixed_plan"),
        "learner_1w_over_raw_label": ("collect_learner_1w", "raw_plus_label"),
        "expert_1w_over_raw_label": ("collect_expert_1w", "raw_plus_label"),
        "learner_2w_over_1w": ("collect_learner_2w", "collect_learner_1w"),
        "expert_2w_over_1w": ("collect_expert_2w", "collect_expert_1w"),
    }
    for who in ("learner", "expert"):
        if envs > 1:
            pairs[f"{who}_1w_e{envs}_over_same_states"] = (
                f"collect_{who}_1w_e{envs}",
                f"raw_plus_label_{who}_states",
            )
            for w in (1, 2):
                pairs[f"{who}_{w}w_e{envs}_over_{w}w"] = (
                    f"collect_{who}_{w}w_e{envs}",
                    f"collect_{who}_{w}w",
                )
        if cfg["ray"]:
            for w in (1, 2):
                pairs[f"{who}_{w}w_ray_over_process"] = (
                    f"collect_{who}_{w}w_ray",
                    f"collect_{who}_{w}w",
                )
    spread = {k: paired_ratio(rates, a, b) for k, (a, b) in pairs.items()}
    params = sum(p.numel() for p in planner.parameters())
    return {
        "episodes": n,
        "model": cfg["model"],
        "envs_per_worker": envs,
        "repeats": int(cfg["repeats"]),
        "planner_params": params,
        "runs": {k: [list(r) for r in v] for k, v in runs.items()},
        "samples_per_s": rate,
        "samples_per_s_repeats": rates,
        "ratios": {k: v["median"] for k, v in spread.items()},
        "ratio_spread": spread,
        "goals": {
            "expert_1w_over_same_states": 0.85,
            "learner_1w_over_same_states": 0.75,
            "learner_2w_over_1w": 1.7,
            "expert_2w_over_1w": 1.7,
            **(
                {f"{w}_2w_ray_over_process": 0.9 for w in ("learner", "expert")}
                if cfg["ray"]
                else {}
            ),
        },
    }


def format_lines(res: dict) -> str:
    """The text report: one line per case (median samples/s, every repeat's), then the ratios
    (the median of the per-repeat ratios, their range) against their goals."""
    lines = [
        f"{res['episodes']} episodes, planner model={res['model']} "
        f"({res['planner_params']:,} parameters), {res['repeats']} interleaved repeats"
    ]
    for key, repeats in res["samples_per_s_repeats"].items():
        samples = res["runs"][key][0][0]
        each = " ".join(f"{r:6.1f}" for r in repeats)
        lines.append(
            f"{key:28s} {samples:6d} samples {res['samples_per_s'][key]:7.1f} samples/s  ({each})"
        )
    goals = res.get("goals", {})
    spread = res.get("ratio_spread", {})
    for key, value in res["ratios"].items():
        goal = goals.get(key)
        verdict = (
            "" if goal is None else f"  (goal >= {goal}: {'met' if value >= goal else 'MISSED'})"
        )
        rng = f" [{spread[key]['min']:.2f}, {spread[key]['max']:.2f}]" if key in spread else ""
        lines.append(f"{key:34s} {value:.2f}{rng}{verdict}")
    return "\n".join(lines)
