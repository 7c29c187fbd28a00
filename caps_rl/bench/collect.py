"""Collection throughput against raw env stepping: same scenarios, same machine, one run.

Entry point: scripts/bench_collect.py.

    python scripts/bench_collect.py [episodes=24] [model=run|full] [output=bench_collect.json]

raw:     the simulator alone: Scenario.step x 2 per sample (one replan), driven by the Tracker on a
         fixed plan (straight ahead at the start speed), as many samples per scenario as the
         learner's collection gave; no expert, no scene tensors, no TorchRL.
collect: `caps_rl.data.collect.EpisodeCollector` (DrivingEnv in TorchRL collector workers): scene
         tensors, the expert's label at every state, hindsight, episode assembly in this process;
         driver = the learned planner (beta 0) or the expert (beta 1); 1 and 2 worker processes,
         started and warmed up before timing.
model:   run = the planner of `configs/continual_train.yaml` (what the README's main command
         trains); full = the `caps_rl.config.ModelConfig` defaults (d_model 128, 3 layers). Its
         weights are untrained: only the cost matters here.

The scenarios are the default run's rounds: `round_specs(0, r, collect.episodes_per_round)` for
r = 0, 1, ... Use enough episodes that the two workers finish together: with 6, one worker idles
while the other runs the longest episode, which measures the round's imbalance, not throughput.
Samples/s = samples / wall time. Goals (issue 5): collect >= 0.6 x raw, 2 workers >= 1.7 x 1.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from caps_rl.bench.timing import Stopwatch
from caps_rl.cli import parse_key_values

ROOT = Path(__file__).resolve().parents[2]
DEFAULTS = {"episodes": 24, "model": "run", "output": ""}
MODELS = ("run", "full")
RUN_CONFIG = ROOT / "configs" / "continual_train.yaml"  # the default run: its planner, its rounds


def parse_args(argv: list[str]) -> dict:
    cfg = parse_key_values(argv, DEFAULTS, minimum={"episodes": 2})  # one episode per worker
    if cfg["model"] not in MODELS:
        raise SystemExit(f"model={cfg['model']!r}; valid: {', '.join(MODELS)}")
    return cfg


def planner_config(model: str, run_cfg):
    """The PlannerConfig of `model` (see the module docstring); run_cfg: the default run's yaml."""
    from omegaconf import OmegaConf

    from caps_rl.config import to_config
    from caps_rl.models.planner import PlannerConfig

    if model == "run":
        model_cfg = OmegaConf.to_container(run_cfg.model, resolve=False) | {"vq": {}}
        m = to_config({"model": model_cfg}).model
    else:
        m = to_config({}).model
    return PlannerConfig(encoder=replace(m.encoder, use_future=False), decoder=m.decoder)


def raw_rate(specs, lengths) -> tuple[int, float]:
    """(samples, seconds) of the simulator alone, each episode as many replans as collected.

    It steps on through a collision or off-road (the fixed plan does not turn): the same scenarios
    for the same number of samples, not only their cheaper beginnings.
    """
    from caps_rl.sim.control import Tracker, plan_to_world
    from caps_rl.sim.scenarios import Scenario
    from caps_rl.sim.scene import CONTROL_STEPS_PER_REPLAN, FUTURE_STEPS, REPLAN_DT

    n = 0
    with Stopwatch() as sw:
        for spec, length in zip(specs, lengths, strict=True):
            sc = Scenario(spec)
            tracker = Tracker()
            v0 = float(sc.ego.speed)
            t = REPLAN_DT * np.arange(1, FUTURE_STEPS + 1)
            plan = np.stack([v0 * t, 0 * t, 0 * t, v0 + 0 * t], -1)
            for _ in range(length):
                ego = sc.ego
                plan_world = plan_to_world(plan, ego.position[0], ego.position[1], ego.heading)
                for _ in range(CONTROL_STEPS_PER_REPLAN):
                    ego = sc.ego
                    sc.step(
                        *tracker.act(
                            plan_world, ego.position[0], ego.position[1], ego.heading, ego.speed
                        )
                    )
                    sc.status()
                n += 1
    return n, sw.wall


def collect_rate(collector, specs, planner, beta: float, ids) -> tuple[int, float, dict[int, int]]:
    """(samples, seconds, length per episode id) of one collection call."""
    from caps_rl.data.collect import CollectStats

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


def run(cfg: dict) -> dict:
    from omegaconf import OmegaConf

    from caps_rl.data.collect import CollectConfig, EpisodeCollector
    from caps_rl.models.planner import Planner
    from caps_rl.train.trainer import round_specs

    n = cfg["episodes"]
    run_cfg = OmegaConf.load(RUN_CONFIG)
    per_round = int(run_cfg.collect.episodes_per_round)  # the trainer's rounds of the mix
    specs = [s for r in range(-(-n // per_round)) for s in round_specs(0, r, per_round)][:n]
    torch.manual_seed(0)
    planner = Planner(planner_config(cfg["model"], run_cfg)).eval()
    ids = list(range(n))
    out: dict[str, tuple[int, float]] = {}
    learner_lengths: dict[int, int] = {}
    for workers in (1, 2):
        with EpisodeCollector(
            CollectConfig(workers=workers, progress=False), planner_cfg=planner.cfg
        ) as col:
            warm = list(
                range(10_000, 10_000 + workers)
            )  # start the workers and build their planners
            collect_rate(col, specs[:workers], planner, 0.0, warm)
            samples, wall, learner_lengths = collect_rate(col, specs, planner, 0.0, ids)
            out[f"collect_learner_{workers}w"] = (samples, wall)
            samples, wall, _ = collect_rate(col, specs, planner, 1.0, [i + n for i in ids])
            out[f"collect_expert_{workers}w"] = (samples, wall)
        if workers == 1:  # on the learner's episode lengths, between the two collector runs
            out["raw_fixed_plan"] = raw_rate(specs, [learner_lengths[i] for i in ids])
    rate = {k: s / w for k, (s, w) in out.items()}
    ratios = {
        "learner_1w_over_raw": rate["collect_learner_1w"] / rate["raw_fixed_plan"],
        "expert_1w_over_raw": rate["collect_expert_1w"] / rate["raw_fixed_plan"],
        "learner_2w_over_1w": rate["collect_learner_2w"] / rate["collect_learner_1w"],
        "expert_2w_over_1w": rate["collect_expert_2w"] / rate["collect_expert_1w"],
    }
    params = sum(p.numel() for p in planner.parameters())
    return {
        "episodes": n,
        "model": cfg["model"],
        "planner_params": params,
        "runs": out,
        "samples_per_s": rate,
        "ratios": ratios,
    }


def format_lines(res: dict) -> str:
    """The text report: one line per collection run, then the ratios."""
    lines = [
        f"{res['episodes']} episodes, planner model={res['model']} "
        f"({res['planner_params']:,} parameters)"
    ]
    for key, (samples, wall) in res["runs"].items():
        lines.append(
            f"{key:22s} {samples:6d} samples {wall:7.1f} s {samples / wall:7.1f} samples/s"
        )
    lines += [f"{key:22s} {value:.2f}" for key, value in res["ratios"].items()]
    return "\n".join(lines)
