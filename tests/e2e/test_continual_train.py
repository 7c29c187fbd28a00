"""scripts/continual_train.py end to end on a tiny budget: real rollouts, stages, W&B offline, SIGKILL.

Every run here is a few episodes and a handful of optimiser steps (the machine has 2 shared cores).
"""

from __future__ import annotations

import functools
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from runs import SCRIPT, TINY, read_until, run_script, run_tool, start_script

from caps_rl.checkpoint import load_checkpoint, load_tensordict
from caps_rl.run.seeding import EPISODE_STRIDE, round_specs
from caps_rl.train.trainer import ContinualTrainer

WANDB = str(Path(sys.executable).with_name("wandb"))
pytestmark = pytest.mark.slow


def read_run(path) -> dict:
    out = subprocess.run(
        [WANDB, "leet", "inspect", "--summary", "--json", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(out.stdout)


def offline_runs(run_dir: Path) -> list[Path]:
    return sorted((run_dir / "wandb").glob("offline-run-*"))


def buffer_pairs(folder: Path) -> set[tuple[int, int]]:
    """(episode, step) of every sample saved in a memmap TensorDict folder (a data log or the live buffer)."""
    td = load_tensordict(folder, what="samples")
    return set(
        zip(td.get(("meta", "episode")).tolist(), td.get(("meta", "step")).tolist(), strict=True)
    )


def final_pairs(run_dir: Path) -> list[tuple[int, int]]:
    """(episode, step) of the samples in the last checkpoint's buffer, rebuilt as a resume would."""
    from caps_rl.run.state import STATE_FILE

    ck = sorted((run_dir / "checkpoints").glob("round_*"))[-1]
    st = load_checkpoint(ck / STATE_FILE, what="trainer state")
    pairs: dict[int, tuple[int, int]] = {}
    for r in sorted(st["data_rounds"]):
        folder = run_dir / "data" / f"round_{r:04d}"
        slots = load_checkpoint(folder / "slots.pt", what="slots", kind=torch.Tensor)
        td = load_tensordict(folder / "samples", what="round data")
        for s, e, k in zip(
            slots.tolist(),
            td.get(("meta", "episode")).tolist(),
            td.get(("meta", "step")).tolist(),
            strict=True,
        ):
            pairs[s] = (e, k)
    assert len(pairs) == st["buffer_len"]
    return [pairs[s] for s in sorted(pairs)]


def test_tiny_run_prints_summary_and_logs_wandb_offline(tmp_path):
    run_dir = tmp_path / "run"
    res = run_script(
        run_dir,
        "rounds=2",
        "collect.workers=0",
        "eval.limit=1",
        "eval.workers=0",
        "eval.videos=1",
        "eval.final=true",
        "eval.final_suite=bench220",
        "eval.final_limit=1",
    )
    assert res.returncode == 0, res.stderr[-3000:]
    out = res.stdout
    assert "caps-rl continual run" in out and "clusters used" in out and "W&B run (offline)" in out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds"] == 2 and summary["samples_written"] > 0
    assert "clusters of the final buffer: perplexity" in out
    assert summary["history"][-1]["clusters"]["codes_used"] >= 1
    assert [h["round"] for h in summary["history"]] == [0, 1]
    assert all(h.get("eval_ds") is not None for h in summary["history"])
    assert summary["wandb_mode"] == "offline" and summary["wandb_run_path"] in out
    assert summary["final_eval"]["n"] == 1 and "bench220: DS" in out

    runs = offline_runs(run_dir)
    assert len(runs) == 1
    run = read_run(runs[0])
    assert run["state"] == "finished" and run["run_id"] == summary["wandb_run_id"]
    assert run["config"]["rounds"] == 2 and run["config"]["sampler"]["name"] == "caps"
    s = run["summary"]
    assert s["round"] == 1
    expected = [
        "collect/episodes",
        "collect/samples",
        "collect/samples_per_s",
        "collect/steps_per_s",
        "collect/beta",
        "collect/expert_share",
        "collect/collisions",
        "collect/offroad",
        "collect/dropped",
        "collect/refused",
        "stage1/loss",
        "stage1/perplexity",
        "stage1/live_codes",
        "stage1/restarts",
        "stage2/loss",
        "stage2/samples_per_s",
        "stage2/draw/rare_share",
        "sampler/cluster_histogram",
        "sampler/cluster_probability_table",
        "sampler/clusters",
        "sampler/effective_sample_size",
        "sampler/live_clusters",
        "clusters/buffer_perplexity",  # the whole buffer's, after the round's re-clustering
        "clusters/codes_used",
        "clusters/alpha_1.0/critical_lift",
        "clusters/nmi_oracle",
        "eval/ds",
        "eval/sr",
        "eval/rc",
        "eval/families",
        "eval/final/ds",
        "eval/final/families",
    ]
    missing = [k for k in expected if k not in s]
    assert not missing, missing
    assert any(k.startswith("eval/ds/") for k in s)  # per family
    assert (run_dir / "models" / "round_0001" / "planner.pt").is_file()
    # every failure video comes with its key-frame probe, logged beside it
    ev = json.loads((run_dir / "eval" / "eval_round_0001.json").read_text())
    assert len(ev["probes"]) == len(ev["videos"])
    if ev["videos"]:
        assert "eval/failure_video_0" in s and "eval/failure_probe_0" in s
        assert all(Path(p).is_file() for p in ev["probes"])

    # the cluster gallery of the run: one section per live cluster, largest first
    from caps_rl.run.state import load_state

    html_file = run_dir.parent / "clusters.html"
    res = run_tool(
        "clusters.py", f"run_dir={run_dir}", f"output={html_file}", "examples=2", timeout=300
    )
    assert res.returncode == 0, res.stderr[-3000:]
    st = load_state(str(run_dir / "checkpoints" / "round_0001"))
    ids = st["cluster_ids"].long()
    counts = torch.bincount(ids[ids >= 0], minlength=8)
    page = html_file.read_text()
    found = [
        (int(c), int(n)) for c, n in re.findall(r'data-cluster="(\d+)" data-count="(\d+)"', page)
    ]
    assert sorted(found, key=lambda cn: (-cn[1], cn[0])) == found
    assert sorted(found) == [(c, int(counts[c])) for c in range(len(counts)) if counts[c] > 0]
    assert page.count("<img ") >= len(found)


def test_sigkill_mid_round_then_resume(tmp_path):
    """kill -9 in round 1 (after its samples are in the live buffer); the rerun ends with the same rounds,
    round 0's (episode, step) set intact and round 1 collected exactly once (same episode ids)."""
    run_dir = tmp_path / "run"
    args = [
        sys.executable,
        str(SCRIPT),
        f"run_dir={run_dir}",
        *TINY,
        "rounds=2",
        "collect.workers=0",
        "eval.every=0",
    ]
    proc = start_script(args[1:], tmp_path)
    try:
        seen = read_until(proc, "[round 1] stage2")
        # the trainer and wandb-core (the collection runs in the trainer: killing workers with it is
        # test_exact_resume.py's)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL, "".join(seen[-30:])
    assert (run_dir / "checkpoints" / "round_0000" / "COMPLETE").is_file()
    assert not (run_dir / "checkpoints" / "round_0001").exists()
    round0 = buffer_pairs(run_dir / "data" / "round_0000" / "samples")
    live = buffer_pairs(run_dir / "buffer")  # what the killed process had collected in round 1
    killed_round1 = {p for p in live if p[0] >= EPISODE_STRIDE}
    assert round0 and killed_round1 and round0 <= live

    res = run_script(run_dir, "rounds=2", "collect.workers=0", "eval.every=0")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "resuming" in res.stdout
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds"] == 2 and summary["resumed_at"] == 1
    assert [h["round"] for h in summary["history"]] == [0, 1]

    pairs = final_pairs(run_dir)
    assert (
        len(pairs) == len(set(pairs)) == summary["buffer_size"] == summary["samples_written"]
    )  # no duplicates
    final = set(pairs)
    assert round0 <= final  # nothing of the completed round lost
    # round 1 redone once, exactly as the killed try collected it (tests/e2e/test_exact_resume.py
    # compares whole runs), each episode a contiguous 0..T-1 run of steps
    redo = {p for p in final if p[0] >= EPISODE_STRIDE}
    assert redo == killed_round1
    for ep in {e for e, _ in final}:
        steps = sorted(k for e, k in final if e == ep)
        assert steps == list(range(len(steps))), ep
    assert {e for e, _ in final} <= {r * EPISODE_STRIDE + i for r in range(2) for i in range(2)}

    # the W&B run resumed: two offline segments of one run id
    runs = offline_runs(run_dir)
    assert len(runs) == 2
    assert read_run(runs[-1])["run_id"] == summary["wandb_run_id"] == runs[0].name.rsplit("-", 1)[1]


# ----------------------------------------------------------------------------- failing workers


class _FailingScenario:
    """A Scenario whose step raises after a few steps (a simulator bug in one episode)."""

    def __init__(self, spec, fail_after: int):
        from caps_rl.sim.scenarios import Scenario

        self._inner = Scenario(spec)
        self._left = fail_after

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def step(self, accel, steer):
        self._left -= 1
        if self._left < 0:
            raise RuntimeError("injected simulator failure")
        return self._inner.step(accel, steer)


def flaky_factory(spec, bad_seed: int, mode: str):
    """Scenario factory of the collection workers: `bad_seed` raises (mode=raise) or kills the worker (exit)."""
    from caps_rl.sim.scenarios import Scenario

    if spec.seed != bad_seed:
        return Scenario(spec)
    if mode == "exit":
        os._exit(3)  # the worker process dies
    return _FailingScenario(spec, fail_after=6)


def _tiny_trainer_cfg(run_dir: Path, **over) -> dict:
    from omegaconf import OmegaConf

    cfg = OmegaConf.from_dotlist(
        [
            *TINY,
            f"run_dir={run_dir}",
            "rounds=1",
            "eval.every=0",
            "logger.mode=disabled",
            "collect.episodes_per_round=3",
        ]
    )
    return OmegaConf.merge(cfg, OmegaConf.create(over))


@pytest.mark.parametrize("mode", ["raise", "exit"])
def test_worker_failure_drops_and_counts_the_episode(tmp_path, mode):
    bad = round_specs(0, 0, 3)[1]
    cfg = _tiny_trainer_cfg(tmp_path / "run", collect={"workers": 1, "max_worker_restarts": 2})
    lines: list[str] = []
    tr = ContinualTrainer(
        cfg,
        env_kwargs={
            "scenario_factory": functools.partial(flaky_factory, bad_seed=bad.seed, mode=mode)
        },
        print_fn=lines.append,
    )
    summary = tr.run()
    assert summary["rounds"] == 1
    assert summary["dropped_episodes"] >= 1
    assert (
        summary["history"][0]["episodes"] == 3 - summary["dropped_episodes"] >= 1
    )  # the run went on
    episodes = set(tr.rb.storage.get(torch.arange(len(tr.rb))).get(("meta", "episode")).tolist())
    assert 1 not in episodes  # the failed episode left nothing behind
    assert 0 in episodes or 2 in episodes
    assert any("dropped" in ln for ln in lines)


def test_ray_backend_on_a_local_instance(tmp_path):
    import ray  # noqa: F401  (the [ray] extra: `make test` installs it; missing ray fails here)

    run_dir = tmp_path / "run"
    res = run_script(
        run_dir,
        "rounds=1",
        "collect.backend=ray",
        "collect.workers=1",
        "collect.episodes_per_round=1",
        "eval.every=0",
        "logger.mode=disabled",
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["history"][0]["episodes"] == 1 and summary["samples_written"] > 0
