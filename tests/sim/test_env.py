"""DrivingEnv: TorchRL specs, collectors with plan policies, termination and determinism."""

from __future__ import annotations

import time

import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs

from caps_rl.sim.contract import FUTURE_STEPS, SCENE_KEYS, SCENE_SHAPES
from caps_rl.sim.env import (
    INFO_KEYS,
    DrivingEnv,
    constant_velocity_policy,
    expert_policy,
)
from caps_rl.sim.scenarios import ScenarioSpec
from caps_rl.sim.scene import fill_hindsight

SPECS = [ScenarioSpec("cruise", 0), ScenarioSpec("stalled_vehicle", 1)]


@pytest.fixture(scope="module")
def env():
    e = DrivingEnv(SPECS, seed=0)
    yield e
    e.close()


def test_check_env_specs_passes(env):
    check_env_specs(env, check_dtype=True)


def test_reset_gives_the_scene_with_the_expert_plan(env):
    env.set_seed(0)
    td = env.reset()
    for key in SCENE_KEYS:
        assert key in td.keys(), key
    for key, (shape, dtype) in SCENE_SHAPES.items():
        assert td[key].shape == shape and td[key].dtype == dtype, key
    assert td["expert_plan"][:, 0].abs().sum() > 0, "the expert plan is filled in"
    assert td["meta", "step"].item() == 0
    assert td["meta", "family"].item() == 0 and td["meta", "seed"].item() == 0
    assert set(td["info"].keys()) == set(INFO_KEYS)
    assert not td["done"].item()


def test_reset_sequence_is_deterministic_given_the_spec_list():
    a, b = DrivingEnv(SPECS, seed=0), DrivingEnv(SPECS, seed=0)
    for _ in range(3):  # cruise, stalled_vehicle, cruise again
        ta, tb = a.reset(), b.reset()
        assert (ta["ego_past"] == tb["ego_past"]).all()
        assert (ta["agents_past"] == tb["agents_past"]).all()
        assert ta["meta", "family"].item() == tb["meta", "family"].item()
    assert [a.episode, b.episode] == [2, 2]


def test_spec_sampler_is_deterministic_given_the_seed():
    def sampler(rng):
        return ScenarioSpec("cruise", int(rng.integers(1000)))

    seeds = []
    for _ in range(2):
        e = DrivingEnv(sampler, seed=0)
        e.set_seed(5)
        got = []
        for _ in range(2):
            e.reset()
            got.append(e.scenario.spec.seed)
        seeds.append(got)
    assert seeds[0] == seeds[1]


def test_collector_with_expert_policy_produces_scene_and_expert_plan(env):
    env.set_seed(0)
    collector = Collector(
        env,
        expert_policy(),
        frames_per_batch=10,
        total_frames=20,
        auto_register_policy_transforms=False,
    )
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    for b in batches:
        assert b.batch_size == torch.Size([10])
        for key in SCENE_KEYS:
            assert key in b.keys() and ("next", key) in b.keys(True), key
        assert b["action"].shape == (10, FUTURE_STEPS, 4)
        assert torch.equal(b["action"], b["expert_plan"]), "the policy replays the expert plan"
        assert (b["next", "reward"] > 0).all(), "driving the expert's plan makes progress"
    steps = torch.cat([b["meta", "step"] for b in batches])
    assert steps.tolist() == list(range(20))


def test_constant_velocity_policy_rollout_keeps_lane_and_speed(env):
    env.set_seed(0)
    td = env.rollout(10, constant_velocity_policy())
    assert td.batch_size[0] == 10
    v = td["ego_past"][:, -1, 4]
    assert (v - v[0]).abs().max() < 1.0
    assert (td["next", "ego_past"][:, -1, 1] - td["ego_past"][:, -1, 1]).abs().max() < 0.5
    assert (td["action"][:, :, 1] == 0).all()


def _swerve_right(plan: torch.Tensor) -> torch.Tensor:
    out = plan.clone()
    out[..., 1] = out[..., 0] * 0.5  # head 27 deg to the right of the lane: leaves the road
    return out


def test_driving_off_the_road_terminates_with_offroad_after_the_grace_time():
    policy = TensorDictModule(_swerve_right, in_keys=["expert_plan"], out_keys=["action"])
    lengths = {}
    for grace in (0.0, 1.0):
        env = DrivingEnv([ScenarioSpec("cruise", 3)], offroad_grace_s=grace)
        td = env.rollout(60, policy)
        last = td[-1]["next"]
        assert last["done"].item() and last["terminated"].item() and not last["truncated"].item()
        assert last["info", "offroad"].item() and not last["info", "collided"].item()
        assert not last["info", "completed"].item()
        offroad = td["next", "info", "offroad"]
        assert not offroad[: -1 - int(grace / 0.2)].any(), "only the last steps are off-road"
        lengths[grace] = len(td)
    assert lengths[1.0] >= lengths[0.0] + 4, "1 s of off-road = 5 replans before termination"


def test_reward_is_the_progress_made(env):
    env.set_seed(0)
    td = env.rollout(5, expert_policy())
    dp = td["next", "info", "progress"] - td["info", "progress"]
    assert torch.allclose(td["next", "reward"].squeeze(-1), dp, atol=1e-3)


def test_env_step_speed(env, capsys):
    env.set_seed(0)
    env.reset()
    policy = expert_policy()
    n = 20
    t0 = time.perf_counter()
    env.rollout(n, policy, break_when_any_done=False)
    ms = (time.perf_counter() - t0) / n * 1e3
    with capsys.disabled():
        print(f"\nDrivingEnv step (2 sim steps + expert plan + scene): {ms:.1f} ms")


def test_hindsight_on_a_rollout_uses_the_terminal_observation(env):
    env.set_seed(0)
    td = env.rollout(12, expert_policy())
    fill_hindsight(td, final=td[-1]["next"])
    assert td["ego_future_mask"][:, 0].all(), "the final observation gives the last sample a future"
    assert td["ego_future_mask"].sum(-1).tolist() == [min(15, 12 - k) for k in range(12)]
    # next obs of step k holds sample k's pose in frame k+1: invert it to get ego_future[k, 0]
    prev = td["next", "ego_past"][:, -2].double()
    h = torch.atan2(prev[:, 3], prev[:, 2])
    c, s = torch.cos(h), torch.sin(h)
    x = -(c * prev[:, 0] + s * prev[:, 1])
    y = -(-s * prev[:, 0] + c * prev[:, 1])
    assert torch.allclose(td["ego_future"][:, 0, 0].double(), x, atol=1e-3)
    assert torch.allclose(td["ego_future"][:, 0, 1].double(), y, atol=1e-3)
    assert torch.allclose(td["ego_future"][:, 0, 2].double(), -h, atol=1e-4)
