"""ContinualTrainer pieces without the simulator: config errors, schedules, checkpoint / resume.

The crash-safety tests drive the trainer's own insert / stage / checkpoint methods on synthetic
scenes (no rollouts), so they are fast; tests/e2e/test_continual_train.py does the same with real
collection and a SIGKILL.
"""

from __future__ import annotations

import copy
import importlib.util
import os
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from caps_rl.checkpoint import latest_checkpoint
from caps_rl.config import ConfigError, TrainConfig, beta_at, to_config
from caps_rl.eval.closed_loop import eval_specs
from caps_rl.run.seeding import round_specs
from caps_rl.sim.contract import FUTURE_STEPS, N_POINTS, PAST_STEPS
from caps_rl.sim.scenarios import FAMILIES, RARE_FAMILIES
from caps_rl.sim.scene import empty_scene
from caps_rl.train.trainer import ContinualTrainer

ROOT = Path(__file__).resolve().parents[2]
TINY_MODEL = {
    "encoder": {
        "d_model": 16,
        "n_heads": 2,
        "n_layers": 1,
        "subgraph_layers": 1,
        "dim_feedforward": 32,
    },
    "decoder": {"hidden": 16, "target_hidden": 16, "n_top_targets": 4, "map_point_stride": 4},
    "vq": {"n_codes": 8, "dead_after": 5, "restart_buffer": 256},
}


def _merge(base: dict, over: dict) -> dict:
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v
    return base


def tiny_cfg(run_dir, **over) -> dict:
    cfg = {
        "rounds": 3,
        "run_dir": str(run_dir),
        "progress": False,
        "collect": {"workers": 0, "episodes_per_round": 1},
        "buffer": {"capacity": 50},
        "sampler": {"name": "caps", "num_clusters": 8},
        "model": copy.deepcopy(TINY_MODEL),
        "stage1": {"steps": 2, "batch_size": 8, "relabel_batch_size": 32},
        "stage2": {"steps": 2, "batch_size": 8},
        "eval": {"every": 0, "final": False},
        "logger": {"mode": "disabled"},
    }
    return _merge(cfg, copy.deepcopy(over))


def synthetic(n: int, episode: int, seed: int = 0):
    """n scene samples of one episode on a straight 3-lane road (contract keys, finite)."""
    g = torch.Generator().manual_seed(seed + episode)
    td = empty_scene().expand(n).clone()
    v = 5.0 + 20.0 * torch.rand(n, generator=g)
    t = 0.2 * torch.arange(1, FUTURE_STEPS + 1)
    plan = torch.zeros(n, FUTURE_STEPS, 4)
    plan[..., 0] = v[:, None] * t
    plan[..., 3] = v[:, None]
    td["expert_plan"], td["ego_future"] = plan, plan.clone()
    td["ego_future_mask"][:] = True
    td["ego_past"][..., 0] = v[:, None] * 0.2 * (torch.arange(PAST_STEPS) - PAST_STEPS + 1)
    td["ego_past"][..., 2] = 1.0
    td["ego_past"][..., 4] = v[:, None]
    for i, y in enumerate((-4.0, 0.0, 4.0)):
        td["map"][:, i, :, 0] = -10.0 + 5.0 * torch.arange(N_POINTS).float()
        td["map"][:, i, :, 1] = y
        td["map"][:, i, :, 2] = 5.0
        td["map"][:, i, :, 4] = float(y == 0.0)
        td["map"][:, i, :, 5] = 30.0
        td["map_mask"][:, i] = True
    td["route"][..., 0] = 5.0 * torch.arange(20).float()
    td["route_mask"][:] = True
    td["meta", "episode"] = torch.full((n,), episode)
    td["meta", "step"] = torch.arange(n)
    td["meta", "family"] = torch.full((n,), episode % len(FAMILIES))
    td["expert_driven"] = torch.ones(n, dtype=torch.bool)
    return td


def fake_round(tr: ContinualTrainer, r: int, n: int = 20) -> None:
    """What run_round does, with synthetic samples in place of collection."""
    tr._round_slots, tr._round_w0 = [], tr.samples_written
    tr.insert(synthetic(n, episode=r * 1000))
    tr.stage1(r)
    tr.stage2(r)
    tr.history.append({"round": r})
    tr.round = r + 1
    tr.save_checkpoint()


def buffer_view(tr: ContinualTrainer) -> dict:
    st = tr.rb.storage.get(torch.arange(len(tr.rb)))
    return {
        "pairs": list(
            zip(
                st.get(("meta", "episode")).tolist(), st.get(("meta", "step")).tolist(), strict=True
            )
        ),
        "cluster_id": st.get("cluster_id").tolist(),
        "plan": st.get("expert_plan").clone(),
    }


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("over", "key"),
    [
        ({"rounds": -1}, "rounds"),
        ({"rounds": "many"}, "rounds"),
        ({"no_such_key": 1}, "no_such_key"),
        ({"sampler": {"alpha": -0.5}}, "sampler.alpha"),
        ({"sampler": {"name": "best"}}, "sampler.name"),
        ({"collect": {"backend": "mpi"}}, "collect.backend"),
        ({"collect": {"backend": "ray", "workers": 0}}, "collect.workers"),
        ({"collect": {"beta": {"schedule": "cosine"}}}, "collect.beta.schedule"),
        ({"collect": {"beta": {"min": 1.5}}}, "collect.beta.min"),
        ({"stage2": {"lr": 0.0}}, "stage2.lr"),
        ({"eval": {"suite": "train_mix"}}, "eval.suite"),
        ({"eval": {"keyframes": {"z_threshold": -1.0}}}, "eval.keyframes.z_threshold"),
        ({"eval": {"keyframes": {"signal": "raw"}}}, "eval.keyframes.signal"),
        ({"eval": {"final_suite": "quick2"}}, "eval.final_suite"),
        ({"stage2": {"ema_decay": 1.0}}, "stage2.ema_decay"),
        ({"stage2": {"ema_decay": -0.1}}, "stage2.ema_decay"),
        ({"model": {"encoder": {"d_model": 0}}}, "model.encoder.d_model"),
        ({"model": {"decoder": {"bogus": 1}}}, "model.decoder.bogus"),
        ({"model": {"vq": {"n_codes": 16}}}, "model.vq.n_codes"),
        ({"model": {"quantizer": "pq"}}, "model.quantizer"),
        ({"model": {"quantizer": "rvq", "rvq": {"outer": 4, "inner": 4}}}, "model.rvq"),
        ({"model": {"rvq": {"outer": 1}}}, "model.rvq.outer"),
        ({"model": {"stage1_future": "learner"}}, "model.stage1_future"),
        ({"model": {"vq": {"restart": "oldest"}}}, "model.vq.restart"),
        ({"model": {"vq": {"dead_after_samples": -5}}}, "model.vq.dead_after_samples"),
        ({"sampler": {"weighting": "nested", "nested_inner": 3}}, "sampler.nested_inner"),
        ({"offline": {"uniform_first": 2.0}}, "offline.uniform_first"),
        ({"offline": {"dataset": "train_mix_96"}}, "offline.dataset"),
        ({"model": {"quantizer": "fsq", "fsq": {"levels": [4, 4]}}}, "model.fsq.levels"),
        ({"model": {"fsq": {"levels": [4, 1]}}}, "model.fsq.levels"),
        ({"model": {"fsq": {"live_window": 0}}}, "model.fsq.live_window"),
        ({"collect": {"selective": {"target_share": 0.0}}}, "collect.selective.target_share"),
        ({"collect": {"selective": {"min_keep": 1.5}}}, "collect.selective.min_keep"),
        ({"collect": {"selective": {"labeler": "oracle"}}}, "collect.selective.labeler"),
        (
            {
                "sampler": {"name": "uniform"},
                "collect": {"selective": {"enabled": True, "labeler": "sampler"}},
            },
            "collect.selective.labeler",
        ),
        (
            {
                "sampler": {"name": "per"},
                "collect": {"selective": {"enabled": True}},
                "model": {"quantizer": "fsq", "fsq": {"levels": [4, 4]}},
            },
            "model.fsq.levels",
        ),
        ({"logger": {"mode": "cloud"}}, "logger.mode"),
        ({"resume": True}, "resume"),
        ({"perception": "lidar"}, "perception"),
        ({"noise": {"latency_frames": -1}}, "noise.latency_frames"),
        ({"noise": {"p_detect_far": 1.5}}, "noise.p_detect_far"),
        ({"noise": {"latency_s": 0.2}}, "noise.latency_s"),
    ],
)
def test_bad_config_names_the_key_and_writes_nothing(tmp_path, over, key):
    run_dir = tmp_path / "run"
    with pytest.raises(ConfigError) as err:
        ContinualTrainer(tiny_cfg(run_dir, **over))
    assert err.value.key == key, str(err.value)
    assert str(err.value).startswith(key)
    assert not run_dir.exists()


def test_defaults_are_valid_and_typed():
    cfg = to_config({})
    assert isinstance(cfg, TrainConfig) and cfg.rounds >= 1 and cfg.sampler.name == "caps"
    assert cfg.model.vq.n_codes == cfg.sampler.num_clusters


def _script():
    spec = importlib.util.spec_from_file_location(
        "continual_train_script", ROOT / "scripts" / "continual_train.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize(
    ("args", "code", "key"),
    [
        (["no_such_key=1"], 1, "no_such_key"),
        (["rounds=abc"], 1, "rounds"),
        (["rounds=-2"], 2, "rounds"),
        (["sampler.alpha=-1"], 2, "sampler.alpha"),
        (["resume=true"], 2, "resume"),
        (["perception=lidar"], 2, "perception"),
        (["noise.id_switch_prob=2"], 2, "noise.id_switch_prob"),
    ],
)
def test_script_exits_nonzero_naming_the_key(tmp_path, monkeypatch, capsys, args, code, key):
    run_dir = tmp_path / "run"
    monkeypatch.setattr(sys, "argv", ["continual_train.py", f"run_dir={run_dir}", *args])
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as err:
        _script().main()
    assert err.value.code == code
    assert key in capsys.readouterr().err
    assert not run_dir.exists() and os.listdir(tmp_path) == []


# ----------------------------------------------------------------------------- schedules, specs


def test_cluster_stats_refuse_an_id_outside_the_clusters():
    from caps_rl.train.clusters import cluster_stats

    stats = cluster_stats(torch.tensor([0, 2, 2, -1]), 3)
    assert stats["counts"].tolist() == [1, 0, 2] and stats["weights"].tolist() == [1.0, 0.0, 1.0]
    with pytest.raises(ValueError, match="cluster id 3 is outside sampler.num_clusters=3"):
        cluster_stats(torch.tensor([0, 3]), 3)


def test_beta_schedules_start_with_the_expert():
    from caps_rl.config import BetaConfig

    for schedule in ("constant", "linear", "exponential"):
        assert beta_at(BetaConfig(schedule=schedule), 0) == 1.0
    assert beta_at(BetaConfig("constant", value=0.3), 5) == 0.3
    assert [beta_at(BetaConfig("linear", decay_rounds=4), r) for r in (1, 2, 4, 9)] == [
        0.75,
        0.5,
        0.0,
        0.0,
    ]
    assert beta_at(BetaConfig("exponential", decay=0.5), 3) == 0.125
    assert beta_at(BetaConfig("exponential", decay=0.5, min=0.2), 3) == 0.2


def test_round_specs_are_deterministic_and_keep_the_rare_share():
    assert round_specs(0, 3, 6) == round_specs(0, 3, 6)
    assert round_specs(0, 3, 6) != round_specs(1, 3, 6)
    run = [s for r in range(50) for s in round_specs(0, r, 6)]  # 300 episodes, rounds of 6
    assert len({(s.family, s.seed) for s in run}) == len(run)
    rare = sum(s.family in RARE_FAMILIES for s in run) / len(run)
    assert 0.05 <= rare <= 0.11  # the natural ~8 %, also with tiny rounds


def test_eval_limit_spreads_over_families():
    specs = eval_specs("quick", 11)
    assert len(specs) == 11 and {s.family for s in specs} == set(FAMILIES)
    assert len(eval_specs("quick", None)) == 44


# ----------------------------------------------------------------------------- insertion, checkpoints


def test_non_finite_samples_are_refused_and_counted(tmp_path):
    tr = ContinualTrainer(tiny_cfg(tmp_path / "run"))
    tr._open_run_dir()
    td = synthetic(10, episode=1)
    td["ego_past"][3, 0, 0] = float("nan")
    td["map"][7, 0, 0, 1] = float("inf")
    added, refused = tr.insert(td)
    assert (added, refused) == (8, 2)
    assert tr.refused == 2 and tr.samples_written == 8 and len(tr.rb) == 8
    steps = tr.rb.storage.get(torch.arange(8)).get(("meta", "step")).tolist()
    assert 3 not in steps and 7 not in steps


@pytest.mark.parametrize("sampler", ["caps", "endpoint", "caps_oracle", "per", "uniform"])
def test_resume_rebuilds_buffer_sampler_and_models(tmp_path, sampler):
    over = {"sampler": {"name": sampler, "num_clusters": 22 if sampler == "caps_oracle" else 8}}
    tr = ContinualTrainer(tiny_cfg(tmp_path / "run", **over))
    tr._open_run_dir()
    for r in range(5):  # 100 samples into a capacity of 50: overwrite across rounds
        fake_round(tr, r)
    before = buffer_view(tr)
    assert tr.samples_written == 100 and len(tr.rb) == 50
    assert sorted(os.listdir(tmp_path / "run" / "checkpoints")) == ["round_0003", "round_0004"]
    # round 0's log is overwritten in both kept checkpoints (written 80 and 100): pruned; round 1's
    # samples 30..39 are still in the buffer of checkpoint round_0003: kept
    assert sorted(os.listdir(tmp_path / "run" / "data")) == [f"round_000{r}" for r in range(1, 5)]
    planner = {k: v.clone() for k, v in tr.planner.state_dict().items()}
    g = torch.Generator().manual_seed(5)
    tr.rb.set_rng(g)
    draw = tr.rb.sample(16).get("index").tolist()

    tr2 = ContinualTrainer(tiny_cfg(tmp_path / "run", **over))  # same run_dir: resumes
    tr2._open_run_dir()
    assert tr2.round == 5 and tr2.resumed_at == 5 and tr2.samples_written == 100
    after = buffer_view(tr2)
    assert after["pairs"] == before["pairs"] and after["cluster_id"] == before["cluster_id"]
    assert torch.equal(after["plan"], before["plan"])
    assert all(torch.equal(planner[k], v) for k, v in tr2.planner.state_dict().items())
    tr2.rb.set_rng(torch.Generator().manual_seed(5))
    assert tr2.rb.sample(16).get("index").tolist() == draw  # sampler state restored exactly
    assert tr2.label(synthetic(4, episode=9)).tolist() == tr.label(synthetic(4, episode=9)).tolist()
    if sampler == "caps_oracle":  # the ids are the (family, critical) pairs of the samples
        family = tr2.rb.storage.get(torch.arange(50)).get(("meta", "family"))
        assert after["cluster_id"] == (2 * family).tolist()


def test_a_crash_mid_round_leaves_the_last_complete_round(tmp_path):
    cfg = tiny_cfg(tmp_path / "run")
    tr = ContinualTrainer(cfg)
    tr._open_run_dir()
    for r in range(2):
        fake_round(tr, r, n=20)
    before = buffer_view(tr)
    # round 2 starts, writes 30 samples (overwriting 10 of round 0), re-clusters, then "dies"
    tr._round_slots, tr._round_w0 = [], tr.samples_written
    tr.insert(synthetic(30, episode=2000))
    tr.stage1(2)
    del tr
    assert latest_checkpoint(str(tmp_path / "run")).endswith("round_0001")

    tr2 = ContinualTrainer(cfg)
    tr2._open_run_dir()
    assert tr2.round == 2 and len(tr2.rb) == 40
    assert buffer_view(tr2)["pairs"] == before["pairs"]  # nothing of round 2, nothing of 0/1 lost
    assert buffer_view(tr2)["cluster_id"] == before["cluster_id"]
    fake_round(tr2, 2, n=30)  # the redo: same episode ids, written once
    pairs = buffer_view(tr2)["pairs"]
    assert len(pairs) == len(set(pairs)) == 50


def test_changed_frozen_key_on_resume_is_an_error(tmp_path):
    tr = ContinualTrainer(tiny_cfg(tmp_path / "run"))
    tr._open_run_dir()
    fake_round(tr, 0)
    with pytest.raises(ConfigError, match="buffer.capacity"):
        ContinualTrainer(tiny_cfg(tmp_path / "run", buffer={"capacity": 60}))
    with pytest.raises(ConfigError, match="resume"):
        ContinualTrainer(tiny_cfg(tmp_path / "run", resume=False))
    ContinualTrainer(tiny_cfg(tmp_path / "run", rounds=5, resume=True))  # more rounds is fine
    with pytest.raises(ConfigError, match="^perception"):
        ContinualTrainer(tiny_cfg(tmp_path / "run", perception="noisy"))
    # the noise parameters of a privileged run are not used, so they are not frozen
    ContinualTrainer(tiny_cfg(tmp_path / "run", noise={"latency_frames": 2}))


FSQ = {"model": {"quantizer": "fsq", "fsq": {"levels": [2, 4]}}}  # 8 codes = sampler.num_clusters


def test_an_fsq_run_clusters_checkpoints_and_resumes(tmp_path):
    from caps_rl.models import FiniteScalarQuantizer

    tr = ContinualTrainer(tiny_cfg(tmp_path / "run", **FSQ))
    assert isinstance(tr.stage1_model.vq, FiniteScalarQuantizer)
    tr._open_run_dir()
    for r in range(2):
        fake_round(tr, r)
    view = buffer_view(tr)
    assert all(0 <= c < 8 for c in view["cluster_id"])  # every sample labelled by the FSQ grid
    stats = tr.sampler_stats()["scalars"]
    assert stats["sampler/unlabelled"] == 0 and stats["sampler/live_clusters"] >= 1
    stage1 = {k: v.clone() for k, v in tr.stage1_model.state_dict().items()}
    new = synthetic(6, episode=9)

    tr2 = ContinualTrainer(tiny_cfg(tmp_path / "run", **FSQ))  # resumes
    tr2._open_run_dir()
    assert isinstance(tr2.stage1_model.vq, FiniteScalarQuantizer) and tr2.round == 2
    assert buffer_view(tr2)["cluster_id"] == view["cluster_id"]
    assert all(torch.equal(stage1[k], v) for k, v in tr2.stage1_model.state_dict().items())
    assert tr2.label(new).tolist() == tr.label(new).tolist()
    with pytest.raises(ConfigError, match="^model.quantizer"):  # the quantiser is frozen
        ContinualTrainer(tiny_cfg(tmp_path / "run"))
    with pytest.raises(ConfigError, match="^model.fsq.levels"):
        ContinualTrainer(
            tiny_cfg(
                tmp_path / "run",
                sampler={"num_clusters": 8},
                model={"quantizer": "fsq", "fsq": {"levels": [4, 2]}},
            )
        )


def test_a_run_saved_before_fsq_resumes_as_vq(tmp_path):
    from caps_rl.run.state import STATE_FILE

    tr = ContinualTrainer(tiny_cfg(tmp_path / "run"))
    tr._open_run_dir()
    fake_round(tr, 0)
    state_file = Path(latest_checkpoint(str(tmp_path / "run"))) / STATE_FILE
    st = torch.load(state_file, weights_only=True)
    del st["config"]["model"]["quantizer"], st["config"]["model"]["fsq"]  # the old layout
    torch.save(st, state_file)
    tr2 = ContinualTrainer(tiny_cfg(tmp_path / "run"))
    tr2._open_run_dir()
    assert tr2.round == 1 and tr2.stage1_model.cfg.quantizer == "vq"
    # the FSQ settings of a VQ run are not used, so they are not frozen
    ContinualTrainer(tiny_cfg(tmp_path / "run", model={"fsq": {"levels": [8]}}))


SELECTIVE = {"collect": {"selective": {"enabled": True, "target_share": 0.05, "min_keep": 0.1}}}


def capture_round(tr: ContinualTrainer, r: int, n: int = 40):
    """fake_round with selective capture's per-round stats (what collect() sets up)."""
    from caps_rl.data.selective import CaptureStats

    tr._capture_stats = CaptureStats()
    fake_round(tr, r, n=n)
    return tr._capture_stats


@pytest.mark.parametrize("sampler", ["caps", "endpoint", "uniform", "per"])
def test_selective_capture_keeps_what_its_rule_says(tmp_path, sampler):
    from caps_rl.data.buffer import stored_column
    from caps_rl.data.selective import keep_draws, keep_probability

    over = {
        **SELECTIVE,
        "sampler": {"name": sampler, "num_clusters": 8},
        "buffer": {"capacity": 200},
    }
    tr = ContinualTrainer(tiny_cfg(tmp_path / "run", **over))
    assert tr.has_stage1 and (tr.stage1_model is not None) == (sampler != "endpoint")
    tr._open_run_dir()
    first = capture_round(tr, 0)
    assert first.offered == first.kept == 40  # round 0: no clusters yet, everything kept
    ids = stored_column(tr.rb, "cluster_id").long()
    assert int(ids.min()) >= 0  # stage I (or k-means) labelled the buffer, whatever the sampler
    counts = torch.bincount(ids, minlength=8)
    new = synthetic(40, episode=1000)
    labels = tr.label(new).long()
    assert int(labels.min()) >= 0
    p = keep_probability(labels, counts, 0.05, 0.1)
    expected = keep_draws(0, new.get(("meta", "episode")), new.get(("meta", "step"))) < p
    second = capture_round(tr, 1)
    steps = tr.rb.storage.get(torch.arange(40, len(tr.rb))).get(("meta", "step"))
    assert steps.tolist() == torch.nonzero(expected).reshape(-1).tolist()  # exactly the rule's
    assert second.offered == 40 and second.kept == int(expected.sum()) < 40
    share = counts[labels] / counts.sum()
    assert bool(expected[share < 0.05].all())  # clusters under the target keep every sample
    assert tr.samples_written == 40 + second.kept
    # an episode of a cluster the buffer is full of, at a tiny floor, can be thinned away entirely
    tr.capture = replace(tr.capture, target_share=1e-6, min_keep=0.0)
    assert (
        tr.insert(synthetic(5, episode=2000)) == (0, 0) and tr.samples_written == 40 + second.kept
    )
    scalars = tr.sampler_stats()["scalars"]
    assert scalars["sampler/cluster_entropy"] >= 0.0 and "sampler/rare_share" in scalars


def test_selective_capture_is_the_same_in_a_resumed_run(tmp_path):
    a = ContinualTrainer(tiny_cfg(tmp_path / "a", **SELECTIVE))
    a._open_run_dir()
    kept_a = [capture_round(a, r).kept for r in range(3)]
    b = ContinualTrainer(tiny_cfg(tmp_path / "b", **SELECTIVE))
    b._open_run_dir()
    kept_b = [capture_round(b, r).kept for r in range(2)]
    del b
    b2 = ContinualTrainer(tiny_cfg(tmp_path / "b", **SELECTIVE))  # resumes after round 1
    b2._open_run_dir()
    assert b2.round == 2
    kept_b.append(capture_round(b2, 2).kept)
    assert kept_a == kept_b and kept_a[0] == 40 and kept_a[2] < 40
    assert buffer_view(a)["pairs"] == buffer_view(b2)["pairs"]  # the same samples, same slots
    assert buffer_view(a)["cluster_id"] == buffer_view(b2)["cluster_id"]
    # the capture rule is frozen: switching it off, or changing its target, is refused by name
    with pytest.raises(ConfigError, match="^collect.selective.enabled"):
        ContinualTrainer(tiny_cfg(tmp_path / "b"))
    retarget = {
        "collect": {"selective": {**SELECTIVE["collect"]["selective"], "target_share": 0.2}}
    }
    with pytest.raises(ConfigError, match="^collect.selective.target_share"):
        ContinualTrainer(tiny_cfg(tmp_path / "b", **retarget))
    plain = ContinualTrainer(tiny_cfg(tmp_path / "plain"))
    plain._open_run_dir()
    fake_round(plain, 0)
    with pytest.raises(ConfigError, match="^collect.selective.enabled"):  # nor switched on
        ContinualTrainer(tiny_cfg(tmp_path / "plain", **SELECTIVE))


def test_a_noisy_run_collects_and_evaluates_under_its_noise(tmp_path, monkeypatch):
    import caps_rl.eval.closed_loop as closed_loop

    noise = {"latency_frames": 2, "fp_per_frame": 0.25}
    tr = ContinualTrainer(tiny_cfg(tmp_path / "run", perception="noisy", noise=noise))
    assert tr.env_kwargs["perception"] == "noisy"
    assert tr.env_kwargs["noise"]["latency_frames"] == 2
    assert tr.env_kwargs["noise"]["fp_per_frame"] == 0.25
    seen = {}

    def fake_run_suite(specs, policy, driver_kwargs=None, **kw):
        seen.update(driver_kwargs)
        from caps_rl.eval.metrics import error_row

        return [error_row(s.family, s.seed, policy, "not run") for s in specs]

    monkeypatch.setattr(closed_loop, "run_suite", fake_run_suite)
    tr._open_run_dir()
    tr.evaluate(0, "quick", 2, "eval")
    assert seen["perception"] == "noisy" and seen["noise"] == tr.env_kwargs["noise"]
    assert seen["checkpoint"].endswith("planner.pt")
    # and the checkpoint driver it names builds the noisy recorder
    from caps_rl.eval.policies import make_driver
    from caps_rl.sim.perception import PerceptionRecorder

    driver = make_driver("checkpoint", **seen)
    assert isinstance(driver.recorder, PerceptionRecorder)
    assert driver.recorder.perception.params.latency_frames == 2
    assert isinstance(driver.fork().recorder, PerceptionRecorder)
    # the planner file says what it was trained under, and evaluating it otherwise says so
    from caps_rl.eval.config import EvaluateConfig
    from caps_rl.eval.report import evaluate
    from caps_rl.models.files import trained_perception
    from caps_rl.sim.perception import NoiseParams

    trained = trained_perception(seen["checkpoint"])
    assert trained == {"perception": "noisy", "noise": tr.env_kwargs["noise"]}
    lines = []

    def eval_cfg(**kw):
        from omegaconf import OmegaConf

        return OmegaConf.structured(
            EvaluateConfig(
                policy="checkpoint", checkpoint=seen["checkpoint"], suite="quick", limit=1, **kw
            )
        )

    out = evaluate(eval_cfg(), print_fn=lines.append)
    assert out["trained_perception"] == trained
    assert any("trained under perception=noisy" in line for line in lines)
    lines.clear()
    evaluate(
        eval_cfg(perception="noisy", noise=NoiseParams(**trained["noise"])), print_fn=lines.append
    )
    assert not any("trained under" in line for line in lines)


# ----------------------------------------------------------------------------- weight averaging


def test_ema_is_what_collects_is_saved_and_resumes(tmp_path):
    """stage2.ema_decay > 0: the average (not the raw weights) is the deployed planner, it is what
    planner.pt holds, and a resume restores it and its step count exactly."""
    over = {"stage2": {"steps": 6, "ema_decay": 0.9}}
    tr = ContinualTrainer(tiny_cfg(tmp_path / "run", **over))
    tr._open_run_dir()
    for r in range(2):
        fake_round(tr, r)
    assert tr.deployed is tr.planner_ema.module and int(tr.planner_ema.n_averaged) == 12
    raw, avg = tr.planner.state_dict(), tr.deployed.state_dict()
    assert any(not torch.equal(raw[k], avg[k]) for k in raw)  # the average lags the raw weights
    saved = torch.load(tr._save_models(1) + "/planner.pt", weights_only=True)
    assert all(torch.equal(saved["planner"][k], avg[k]) for k in avg)

    tr2 = ContinualTrainer(tiny_cfg(tmp_path / "run", **over))
    tr2._open_run_dir()
    assert int(tr2.planner_ema.n_averaged) == 12
    assert all(torch.equal(v, avg[k]) for k, v in tr2.deployed.state_dict().items())
    assert all(torch.equal(v, raw[k]) for k, v in tr2.planner.state_dict().items())

    off = ContinualTrainer(tiny_cfg(tmp_path / "off"))
    assert off.planner_ema is None and off.deployed is off.planner
