"""Collection throughput against raw env stepping, one process run, same scenarios.

    python scripts/bench_collect.py [N_EPISODES]

raw:   Scenario.step x 2 per sample (one replan) driven by the Tracker on a fixed plan (straight ahead at
       the start speed), no expert, no scene tensors: the simulator's own cost.
collect: caps_rl.data.collect.iter_episodes (DrivingEnv in TorchRL collector workers): scene tensors,
       the expert's label at every state, hindsight; driver = learned planner (beta 0) or expert (beta 1);
       workers = 1 and 2.
Samples/s = samples / wall time, workers started (and warmed up) before timing.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch


def raw_rate(specs, lengths):
    from caps_rl.sim.control import Tracker, plan_to_world
    from caps_rl.sim.scenarios import Scenario

    n = 0
    t0 = time.perf_counter()
    for spec, T in zip(specs, lengths, strict=True):
        sc = Scenario(spec)
        sc.reset()
        tr = Tracker()
        v0 = float(sc.ego.speed)
        t = 0.2 * np.arange(1, 16)
        plan = np.stack([v0 * t, 0 * t, 0 * t, v0 + 0 * t], -1)
        for _ in range(T):
            ego = sc.ego
            pw = plan_to_world(plan, ego.position[0], ego.position[1], ego.heading)
            for _ in range(2):
                ego = sc.ego
                a, s = tr.act(pw, ego.position[0], ego.position[1], ego.heading, ego.speed)
                sc.step(a, s)
                if sc.status()["done"]:
                    break
            n += 1
            if sc.status()["done"]:
                break
    return n, time.perf_counter() - t0


def collect_rate(col, specs, planner, beta, ids):
    from caps_rl.data.collect import CollectStats

    stats = CollectStats()
    lengths = {}
    t0 = time.perf_counter()
    for r in col.collect(specs, episode_ids=ids, beta=beta, planner=planner, stats=stats):
        if r.samples is not None:
            lengths[r.episode] = r.steps
    wall = time.perf_counter() - t0
    return stats.samples, wall, [lengths.get(i, 0) for i in ids]


def main():
    torch.set_num_threads(1)
    from dataclasses import replace

    from caps_rl.config import to_config
    from caps_rl.models.planner import Planner, PlannerConfig
    from caps_rl.train.trainer import round_specs

    n_eps = int(sys.argv[1]) if len(sys.argv) > 1 else 6
    specs = [s for r in range(4) for s in round_specs(0, r, 6)][:n_eps]
    m = to_config({}).model  # default trainer model sizes (untrained weights: cost is what matters)
    torch.manual_seed(0)
    planner = Planner(PlannerConfig(encoder=replace(m.encoder, use_future=False), decoder=m.decoder))
    out = {}
    from caps_rl.data.collect import CollectConfig, EpisodeCollector

    lengths = None
    for w in (1, 2):
        with EpisodeCollector(CollectConfig(workers=w, progress=False), planner_cfg=planner.cfg) as col:
            collect_rate(col, specs[:w], planner, 0.0, list(range(1000, 1000 + w)))  # warm-up: start workers
            ids = list(range(len(specs)))
            n, t, L = collect_rate(col, specs, planner, 0.0, ids)
            out[f"collect_learner_{w}w"] = (n, t)
            lengths = lengths or L
            n, t, _ = collect_rate(col, specs, planner, 1.0, [i + 100 for i in ids])
            out[f"collect_expert_{w}w"] = (n, t)
        if w == 1:
            n, t = raw_rate(specs, lengths)
            out["raw_fixed_plan"] = (n, t)
    rates = {k: n / w for k, (n, w) in out.items()}
    for k, (n, w) in out.items():
        print(f"{k:22s} {n:5d} samples {w:7.1f} s {n / w:7.1f} samples/s")
    print(f"learner 1w / raw = {rates['collect_learner_1w'] / rates['raw_fixed_plan']:.2f}")
    print(f"expert 1w / raw = {rates['collect_expert_1w'] / rates['raw_fixed_plan']:.2f}")
    print(f"learner 2w / 1w = {rates['collect_learner_2w'] / rates['collect_learner_1w']:.2f}")
    print(f"expert 2w / 1w = {rates['collect_expert_2w'] / rates['collect_expert_1w']:.2f}")
    print(json.dumps(rates))


if __name__ == "__main__":
    main()
