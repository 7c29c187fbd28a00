"""DAgger collection: complete hindsight-filled episodes from worker processes, failures contained."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from caps_rl.data.collect import (
    CollectorConfig,
    CollectStats,
    EpisodeAssembler,
    EpisodeCollector,
    collect_episodes,
    expert_drives,
)
from caps_rl.data.synthetic import tiny_planner_config
from caps_rl.models.planner import PLANNER_IN_KEYS, Planner
from caps_rl.sim.contract import SCENE_KEYS
from caps_rl.sim.scenarios import Scenario, ScenarioSpec, suite
from caps_rl.sim.scene import empty_scene

SHORT_S = 1.6  # [s] episodes cut to 8 samples (the time limit truncates)


def check_episode(ep: TensorDict, episode_id: int) -> None:
    n = ep.batch_size[0]
    assert 1 <= n <= round(SHORT_S / 0.2)
    assert set(SCENE_KEYS) <= set(ep.keys())
    assert ep["meta", "episode"].eq(episode_id).all()
    assert torch.equal(ep["meta", "step"], torch.arange(n))
    # hindsight: sample k sees min(15, n - k) future steps (the final observation gives the last one)
    assert ep["ego_future_mask"].sum(-1).tolist() == [min(15, n - k) for k in range(n)]
    for k in range(n - 1):  # step 1 of sample k is where sample k + 1 stands, at its speed
        nxt = ep["ego_past"][k + 1]
        assert float(ep["ego_future"][k, 0, 3]) == pytest.approx(float(nxt[-1, 4]), abs=1e-4)
        assert float(ep["ego_future"][k, 0, :2].norm()) == pytest.approx(
            float(nxt[-2, :2].norm()), abs=1e-3
        )
    assert bool(ep["expert_plan"].abs().sum(-1).sum(-1).gt(0).all())  # every state labelled


def test_two_workers_collect_two_short_hindsight_filled_episodes():
    specs = suite("train_mix", n_episodes=2, seed=0)
    cfg = CollectorConfig(workers=2, progress=False, max_episode_s=SHORT_S)
    episodes, stats = collect_episodes(specs, cfg=cfg, episode_ids=[5, 9])
    assert [int(e["meta", "episode"][0]) for e in episodes] == [5, 9]
    for ep, spec, eid in zip(episodes, specs, (5, 9), strict=True):
        check_episode(ep, eid)
        assert int(ep["meta", "seed"][0]) == spec.seed
        assert ep["expert_driven"].all()
    assert stats.episodes == 2 and stats.dropped == 0 and stats.expert_episodes == 2
    assert stats.samples == sum(e.batch_size[0] for e in episodes)
    # the same jobs in this process give the same samples (workers do not change the data)
    local, _ = collect_episodes(
        specs,
        cfg=CollectorConfig(workers=0, progress=False, max_episode_s=SHORT_S),
        episode_ids=[5, 9],
    )
    for a, b in zip(episodes, local, strict=True):
        assert torch.allclose(a["ego_past"], b["ego_past"], atol=1e-2)
        assert torch.allclose(a["expert_plan"], b["expert_plan"], atol=1e-2)


class FlakyScenario(Scenario):
    """Raises when built for seed 1 and in its 3rd step for seed 2 (a simulator bug, say)."""

    def __init__(self, spec: ScenarioSpec) -> None:
        if spec.seed == 1:
            raise RuntimeError("broken reset")
        self._steps = 0
        super().__init__(spec)

    def step(self, accel: float, steer: float) -> None:
        self._steps += 1
        if self.spec.seed == 2 and self._steps == 3:
            raise FloatingPointError("broken step")
        super().step(accel, steer)


def test_env_errors_drop_the_episode_and_collection_goes_on(capfd):
    specs = [ScenarioSpec("cruise", s) for s in (0, 1, 2, 3)]
    cfg = CollectorConfig(workers=0, progress=False, max_episode_s=SHORT_S)
    stats = CollectStats()
    with EpisodeCollector(cfg, env_kwargs={"scenario_factory": FlakyScenario}) as collector:
        results = {r.episode: r for r in collector.collect(specs, stats=stats)}
    assert sorted(results) == [0, 1, 2, 3]
    assert results[1].samples is None and results[2].samples is None
    for e in (0, 3):
        check_episode(results[e].samples, e)
    assert stats.dropped == 2 and stats.episodes == 2 and len(stats.errors) == 2
    err = capfd.readouterr().err
    assert "broken reset" in err and "broken step" in err


def test_learner_drives_when_beta_is_zero_and_states_keep_expert_labels():
    torch.manual_seed(0)
    planner = Planner(tiny_planner_config())
    specs = [ScenarioSpec("cruise", 4)]
    cfg = CollectorConfig(workers=0, progress=False, max_episode_s=1.0)
    with EpisodeCollector(cfg, planner_cfg=planner.cfg) as collector:
        stats = CollectStats()
        (res,) = list(collector.collect(specs, beta=0.0, planner=planner, stats=stats))
        assert res.samples is not None and not res.expert_driven
        assert not bool(res.samples["expert_driven"].any())
        assert bool(res.samples["expert_plan"].abs().sum().gt(0))
        assert stats.learner_episodes == 1 and stats.as_dict()["expert_share"] == 0.0
        # new weights: a second call publishes version 2 and the policy loads it
        for p in planner.parameters():
            p.data.add_(0.01)
        (res2,) = list(collector.collect(specs, episode_ids=[1], beta=0.0, planner=planner))
        assert collector.version == 2 and res2.samples is not None
    with pytest.raises(ValueError, match="needs a learned planner"):
        next(EpisodeCollector(cfg).collect(specs, beta=0.5))


def test_dagger_draw_is_deterministic_with_probability_beta():
    draws = np.array([expert_drives(e, 0.3, seed=7) for e in range(2000)])
    assert abs(draws.mean() - 0.3) < 0.04
    assert (draws == np.array([expert_drives(e, 0.3, seed=7) for e in range(2000)])).all()
    assert all(expert_drives(e, 1.0) for e in range(50)) and not any(
        expert_drives(e, 0.0) for e in range(50)
    )


def fake_frames(episode: int, steps: list[int], last: int, worker: int = 0) -> TensorDict:
    """Collector-like frames of one episode (root scene + next) from `worker`, done on step `last`."""
    n = len(steps)
    td = empty_scene().expand(n).clone()
    td["collect_worker"] = torch.full((n,), worker)
    td["meta", "episode"] = torch.full((n,), episode)
    td["meta", "step"] = torch.tensor(steps)
    td["ego_past"][..., 2] = 1.0
    td["ego_past"][..., 4] = torch.tensor(steps).float()[:, None]
    td["expert_driven"] = torch.ones(n, dtype=torch.bool)
    td["info"] = TensorDict({"error": torch.zeros(n, dtype=torch.bool)}, [n])
    nxt = td.select(*SCENE_KEYS).clone()
    nxt["meta", "step"] = td["meta", "step"] + 1
    nxt["ego_past"][..., 4] = nxt["meta", "step"].float()[:, None]
    nxt["done"] = (td["meta", "step"] == last)[:, None]
    nxt["info"] = TensorDict(
        {
            "error": torch.zeros(n, dtype=torch.bool),
            "completed": nxt["done"][:, 0],
            "collided": torch.zeros(n, dtype=torch.bool),
            "offroad": torch.zeros(n, dtype=torch.bool),
        },
        [n],
    )
    td["next"] = nxt
    return td


def test_assembler_rebuilds_interleaved_episodes():
    drain = fake_frames(-1, [0, 0], last=0, worker=2)
    a1, a2 = fake_frames(5, [0, 1, 2], last=4), fake_frames(5, [3, 4], last=4)
    b1 = fake_frames(9, [1, 0], last=1, worker=1)  # out of order inside a batch
    asm = EpisodeAssembler()
    finished = asm.add(torch.cat([a1, drain, b1]))
    assert [r.episode for r in finished] == [9] and finished[0].samples[
        "meta", "step"
    ].tolist() == [0, 1]
    assert asm.in_flight == [5]
    finished = asm.add(torch.cat([drain, a2]))
    assert [r.episode for r in finished] == [5] and asm.in_flight == []
    ep = finished[0].samples
    assert ep["meta", "step"].tolist() == [0, 1, 2, 3, 4]
    assert ep["ego_future"][:, 0, 3].tolist() == [
        1.0,
        2.0,
        3.0,
        4.0,
        5.0,
    ]  # from the final observation
    assert ep["ego_future_mask"].sum(-1).tolist() == [5, 4, 3, 2, 1]


def test_assembler_drops_an_episode_whose_frames_were_lost():
    asm = EpisodeAssembler()
    assert asm.add(fake_frames(5, [0, 1, 2], last=9)) == []
    # the batch with steps 3..9 (and the done frame) never arrives; the worker is on episode 7 now
    (lost,) = asm.add(fake_frames(7, [0, 1], last=5))
    assert lost.episode == 5 and lost.samples is None and "frames lost" in lost.error
    assert asm.in_flight == [7]
    asm.add(fake_frames(-1, [0, 0], last=0, worker=3))
    asm.add(fake_frames(-1, [0, 0], last=0, worker=3))
    assert asm.idle_batches[3] == 2 and asm.idle_batches[0] == 0


def test_collect_device_is_checked():
    assert CollectorConfig(device="cuda:1").device == "cuda:1"  # checked here, used in the workers
    with pytest.raises(ValueError, match="collect.device='tpu'"):
        CollectorConfig(device="tpu")
    with pytest.raises(ValueError, match="needs collect.backend=process"):
        CollectorConfig(backend="ray", workers=1, device="cuda")


def test_the_policy_plans_on_its_device_from_cpu_frames():
    """MixedPolicy builds the planner on its device and hands the plan back on the frames' device
    and dtype (the env reads a CPU float32 action)."""
    from caps_rl.data.collect import EXPERT_KEY, VERSION_KEY, MixedPolicy

    torch.manual_seed(0)
    planner = Planner(tiny_planner_config()).eval()
    policy = MixedPolicy(planner.cfg, {1: planner.state_dict()}, device="cpu")
    frame = empty_scene()
    td = TensorDict(
        {
            **{k: frame[k] for k in PLANNER_IN_KEYS},
            "expert_plan": torch.zeros(15, 4),
            EXPERT_KEY: torch.tensor(False),
            VERSION_KEY: torch.tensor(1),
            "meta": {"episode": torch.tensor(0)},
            "info": {"error": torch.tensor(False)},
        },
        batch_size=[],
    ).unsqueeze(0)
    out = policy(td)
    assert policy.device == torch.device("cpu") and out["action"].dtype == torch.float32
    assert torch.equal(out["action"][0], planner.plan(td.select(*PLANNER_IN_KEYS))[0])


@pytest.mark.slow
def test_ray_backend_keeps_its_collectors_across_calls_and_equals_the_process_backend():
    """Two collect calls (two rounds, the learner driving in the second) on one local Ray instance
    run on the same remote collectors, fed through the Ray job queue, and give exactly the samples
    the process backend gives for the same jobs. The instance is the caller's (started before, as
    a user's own Ray would be): the collector uses it and leaves it running. (A collector that
    starts a local instance itself: tests/e2e/test_continual_train.py's Ray run.)"""
    import ray  # (the [ray] extra: `make test` installs it; missing ray fails here)

    specs = suite("train_mix", n_episodes=4, seed=0)
    planner = Planner(tiny_planner_config()).eval()
    rounds = [([0, 1], 1.0), ([1_000_000, 1_000_001], 0.0)]  # (episode ids, beta)

    def collect(backend: str) -> list:
        cfg = CollectorConfig(workers=2, backend=backend, progress=False, max_episode_s=SHORT_S)
        out, collectors = [], []
        with EpisodeCollector(cfg, planner_cfg=planner.cfg) as collector:
            for r, (ids, beta) in enumerate(rounds):
                results = collector.collect(
                    specs[2 * r : 2 * r + 2], episode_ids=ids, beta=beta, planner=planner
                )
                out += sorted((res for res in results), key=lambda res: res.episode)
                collectors.append(collector._collector)
        assert collectors[0] is collectors[1], f"{backend}: the collector was rebuilt"
        return out

    ray.init(num_cpus=2, include_dashboard=False)
    try:
        on_ray = collect("ray")
        assert ray.is_initialized(), "the collector shut down the caller's Ray"
    finally:
        ray.shutdown()
    on_processes = collect("process")
    assert [r.episode for r in on_ray] == [0, 1, 1_000_000, 1_000_001]
    for a, b in zip(on_ray, on_processes, strict=True):
        assert a.samples is not None and b.samples is not None, (a.error, b.error)
        check_episode(a.samples, a.episode)
        assert set(a.samples.keys(True, True)) == set(b.samples.keys(True, True))
        for key in a.samples.keys(True, True):
            assert torch.equal(a.samples[key], b.samples[key]), (a.episode, key)
    assert not bool(on_ray[2].samples["expert_driven"].any())  # the learner drove round 2


def test_a_worker_killed_with_sigkill_is_replaced_and_its_episode_dropped():
    """kill -9 of a collection worker from outside, mid-round: the collection ends with every job
    accounted for once, the dead worker's episode dropped and counted, the collector restarted,
    and every other episode complete."""
    import os
    import signal

    specs = [ScenarioSpec("cruise", s) for s in range(6)]
    cfg = CollectorConfig(workers=2, progress=False, max_episode_s=SHORT_S)
    stats = CollectStats()
    results = {}
    killed = None
    with EpisodeCollector(cfg) as collector:
        for result in collector.collect(specs, stats=stats):
            assert result.episode not in results
            results[result.episode] = result
            if killed is None:
                victim = collector._collector.procs[0]  # a live TorchRL worker process
                killed = victim.pid
                os.kill(killed, signal.SIGKILL)
    assert sorted(results) == list(range(6))
    assert stats.restarts >= 1 and stats.dropped >= 1
    dropped = [e for e, r in results.items() if r.samples is None]
    assert len(dropped) == stats.dropped
    for e, r in results.items():
        if r.samples is not None:
            check_episode(r.samples, e)


def test_several_envs_per_worker_collect_the_same_episodes_as_one():
    """Two envs stepped together in one worker (a SerialEnv, the learner planning both in one
    batch): every job is collected once, complete; expert-driven episodes are bit for bit those of
    one env per worker, and learner-driven ones run through the batched planner."""
    specs = [ScenarioSpec("cruise", s) for s in range(3)] + [ScenarioSpec("merge", 7)]
    planner = Planner(tiny_planner_config()).eval()

    def collect(envs: int, beta: float) -> dict:
        cfg = CollectorConfig(
            workers=1, envs_per_worker=envs, progress=False, max_episode_s=SHORT_S
        )
        with EpisodeCollector(cfg, planner_cfg=planner.cfg) as collector:
            out = {r.episode: r for r in collector.collect(specs, beta=beta, planner=planner)}
        assert sorted(out) == [0, 1, 2, 3] and all(r.samples is not None for r in out.values())
        for e, r in out.items():
            check_episode(r.samples, e)
        return out

    one, two = collect(1, beta=1.0), collect(2, beta=1.0)
    for e in one:
        for key in one[e].samples.keys(True, True):
            assert torch.equal(one[e].samples[key], two[e].samples[key]), (e, key)
    learner = collect(2, beta=0.0)
    assert not any(bool(r.samples["expert_driven"].any()) for r in learner.values())


def test_an_idle_env_of_a_worker_never_sleeps_while_another_drives(monkeypatch):
    """The envs of one worker step in lock-step: the one whose queue ran dry must not sleep while
    its sibling still drives an episode (every step of that episode would wait for it); the batch
    sleeps once all of them are idle, once per frame."""
    import time

    from caps_rl.data.collect import Job, _JobList, make_worker_env

    env = make_worker_env(
        _JobList([Job(0, ScenarioSpec("cruise", 0))]), envs=2, max_episode_s=SHORT_S
    )
    sleeps: list[tuple[float, bool]] = []
    monkeypatch.setattr(
        time, "sleep", lambda s: sleeps.append((s, any(e.job is not None for e in env._envs)))
    )
    td = env.reset()
    assert td["meta", "episode"].tolist() == [0, -1]  # env 0 took the job, env 1 found none
    frames, driving = 0, 0
    for _ in range(12):
        driving += int(env._envs[0].job is not None)
        td["action"] = td["expert_plan"]
        td = env.step_and_maybe_reset(td)[1]
        frames += 1
    assert driving == round(SHORT_S / 0.2)  # the episode ran its 8 frames, then the queue was dry
    assert sleeps, "an idle batch sleeps instead of spinning"
    assert not any(busy for _, busy in sleeps), "a sleep while an env was still driving"
    assert all(s > 0 for s, _ in sleeps) and len(sleeps) <= frames - driving + 1
    env.close()


def test_a_job_queue_that_fails_to_start_reports_its_own_error(monkeypatch):
    """The start's error reaches the caller (not an AttributeError of close() on a manager that
    never started), and closing the collector afterwards is clean."""
    from multiprocessing.managers import SyncManager

    def refuse(self, *args, **kwargs):
        raise RuntimeError("manager start refused (test)")

    monkeypatch.setattr(SyncManager, "start", refuse)
    specs = [ScenarioSpec("cruise", 0)]
    with pytest.raises(RuntimeError, match="manager start refused"):
        with EpisodeCollector(CollectorConfig(workers=1, progress=False)) as collector:
            list(collector.collect(specs, beta=1.0))
    collector.close()  # again: nothing left to stop
