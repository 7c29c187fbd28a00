"""Offline grid cells (caps_rl/experiments/offline_cell.py) on the smoke scale: stage I and II once
on a fixed dataset, evaluated and cached like the continual cells; a cell killed after stage I
resumes to the same planner; a missing dataset is a one-line error with the command that builds it."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest
import torch
from test_grid import _bench as grid_bench

from caps_rl.config import ConfigError
from caps_rl.experiments.grid import compose_train_config
from caps_rl.train.offline import CollectRunConfig, collect_dataset

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _bench(
    scripts,
    tmp_path: Path,
    data: Path,
    *args: str,
    overrides: tuple[str, ...] = (),
    suites: str = "val",
) -> subprocess.CompletedProcess:
    """scripts/benchmark.py on the offline smoke preset (test_grid's runner), on ``data``."""
    return grid_bench(
        scripts,
        tmp_path,
        "preset=offline_smoke",
        "overrides=[" + ",".join(f"'{o}'" for o in [f"offline.dataset={data}", *overrides]) + "]",
        f"final_suites=[{suites}]",
        "final_limit=2",
        "eval_workers=0",
        *args,
    )


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("data") / "offline_smoke"
    collect_dataset(
        CollectRunConfig(
            output=str(out), episodes=4, seed=0, workers=0, max_episode_s=3.0, progress=False
        )
    )
    return out


def _cell(
    root: Path,
    data: Path,
    name: str,
    *overrides: str,
    print_fn=lambda *_: None,
    stage1_from=(),
) -> dict:
    """An offline smoke cell trained in this process into ``root / name`` (caps unless an override
    names another sampler); `train_offline_cell` is looked up at each call, so a test's monkeypatch
    of offline_cell's module names takes effect."""
    from caps_rl.experiments import offline_cell

    cfg = compose_train_config(
        [
            "preset=offline_smoke",
            f"offline.dataset={data}",
            "sampler.name=caps",
            f"run_dir={root / name}",
            *overrides,
        ]
    )
    return offline_cell.train_offline_cell(cfg, print_fn=print_fn, stage1_from=stage1_from)


def _weights(path: Path) -> dict:
    return torch.load(path, weights_only=True)["planner"]


def test_offline_cells_run_cache_and_resume(scripts, tmp_path, dataset):
    res = _bench(scripts, tmp_path, dataset, "samplers=[uniform,caps,caps_deferred]", "seeds=[0]")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    results = tmp_path / "results" / "offline_smoke"
    cells = sorted(p.name for p in results.glob("*_seed*.json"))
    assert cells == ["caps_deferred_seed0.json", "caps_seed0.json", "uniform_seed0.json"]
    caps = json.loads((results / "caps_seed0.json").read_text())
    samples = caps["dataset"]["samples"]
    assert caps["dataset"]["episodes"] == 4 and samples > 0
    assert caps["config"]["offline"]["dataset"] == str(dataset)
    assert caps["machine"]["cpu"] and caps["machine"]["cores"] >= 1  # floats hold on one CPU
    (rec,) = caps["history"]
    assert rec["buffer"] == samples and rec["stage2_draws"] == 4 * 8
    assert rec["clusters"]["codes_used"] >= 1 and 0 <= rec["draw_rare_share"] <= 1
    assert "clusters" not in json.loads((results / "uniform_seed0.json").read_text())["history"][0]
    assert len(caps["evals"]["val"]["scenarios"]) == 2 and (results / caps["planner"]).is_file()
    summary = json.loads((results / "summary.json").read_text())
    assert summary["dataset"] == {"episodes": 4, "samples": samples}

    # cached: nothing trains again
    again = _bench(scripts, tmp_path, dataset, "samplers=[uniform,caps,caps_deferred]", "seeds=[0]")
    assert again.returncode == 0 and again.stdout.count("cell skipped") == 3

    # killed after stage I: the cell JSON and the planner are gone, stage I's files stay
    run_dir = tmp_path / "runs" / "offline_smoke" / "caps_seed0"
    first = _weights(results / "caps_seed0.planner.pt")
    (results / "caps_seed0.json").unlink()
    (run_dir / "planner.pt").unlink()
    (run_dir / "stage2.json").unlink()
    res = _bench(scripts, tmp_path, dataset, "samplers=[caps]", "seeds=[0]")
    assert res.returncode == 0, res.stderr[-3000:]
    assert "stage I done before" in res.stdout
    for key, value in _weights(results / "caps_seed0.planner.pt").items():
        assert torch.equal(value, first[key]), key


def test_offline_cell_errors_name_the_key(tmp_path, dataset):
    from caps_rl.experiments.offline_cell import check_dataset

    cfg = compose_train_config(["preset=offline_smoke", f"offline.dataset={tmp_path / 'none'}"])
    with pytest.raises(ConfigError, match=r"offline.dataset: .*build it: scripts/collect.py"):
        check_dataset(cfg)
    cfg = compose_train_config(
        ["preset=offline_smoke", f"offline.dataset={dataset}", "offline.episodes=9"]
    )
    with pytest.raises(ConfigError, match="offline.episodes: .*holds episodes 0..3"):
        check_dataset(cfg)
    with pytest.raises(ConfigError, match="offline.uniform_first"):
        compose_train_config(["preset=offline_smoke", "offline.uniform_first=1.5"])
    from caps_rl.train.trainer import ContinualTrainer

    with pytest.raises(ConfigError, match="offline.dataset: .*scripts/benchmark.py"):
        ContinualTrainer(compose_train_config(["preset=offline_smoke", f"run_dir={tmp_path}/r"]))


def test_snapshot_after_n_steps_is_the_n_step_cell(tmp_path, dataset):
    """The learning curve's premise: the planner saved after n of N stage II steps is, bit for bit,
    the planner of the same cell trained n steps (constant learning rate, the same draws)."""
    from caps_rl.experiments.offline_cell import snapshot_name

    def cell(name: str, *overrides: str) -> dict:
        return _cell(tmp_path, dataset, name, *overrides)

    long = cell("long", "stage2.steps=5", "offline.snapshots=[2,3]")
    short = cell("short", "stage2.steps=2")
    assert sorted(long["snapshots"]) == [2, 3]
    assert long["snapshots"][2] == tmp_path / "long" / snapshot_name(2)
    assert long["history"][0]["snapshots"] == {"2": snapshot_name(2), "3": snapshot_name(3)}
    assert short["snapshots"] == {}
    snap, done = _weights(long["snapshots"][2]), _weights(short["planner"])
    assert snap.keys() == done.keys()
    for key in snap:
        assert torch.equal(snap[key], done[key]), key
    later = _weights(long["snapshots"][3])
    assert any(not torch.equal(later[k], snap[k]) for k in snap)  # the steps after it still train


def test_a_cell_copies_the_same_stage1_fit_from_another_and_equals_its_own(tmp_path, dataset):
    """caps_deferred and a longer caps cell of one seed fit the stage I the caps cell fitted: given
    that cell, each copies its fit instead of fitting again, and trains the planner its own fit
    gives, weight for weight. Another seed or stage I budget, or a cell without ids for this
    dataset, is not a donor."""
    from caps_rl.experiments.offline_cell import find_stage1, stage1_key

    def cell(name: str, *overrides: str, donors=()) -> dict:
        return _cell(tmp_path, dataset, name, *overrides, stage1_from=donors)

    base = cell("caps")
    donors = [tmp_path / "caps", tmp_path / "missing"]
    for name, overrides in {
        "deferred": ("offline.uniform_first=0.5",),
        "longer": ("stage2.steps=6", "offline.snapshots=[4]"),
    }.items():
        copied = cell(name, *overrides, donors=donors)
        own = cell(f"{name}_own", *overrides)
        assert copied["history"][0]["stage1_from"] == f"{tmp_path.name}/caps"
        assert "stage1_from" not in own["history"][0]
        for f in ("stage1.pt", "cluster_ids.pt"):
            a = torch.load(tmp_path / name / f, weights_only=True)
            b = torch.load(tmp_path / f"{name}_own" / f, weights_only=True)
            assert torch.equal(a, b) if f == "cluster_ids.pt" else _same(a, b), (name, f)
        mine, theirs = _weights(copied["planner"]), _weights(own["planner"])
        assert all(torch.equal(mine[k], theirs[k]) for k in mine), name
    assert "stage1_from" not in base["history"][0]
    # not donors: another seed, another stage I budget, a cell whose ids count differs
    cfg = json.loads((tmp_path / "caps" / "offline_cell.json").read_text())
    samples = base["dataset"]["samples"]
    assert find_stage1(cfg, donors, samples) == tmp_path / "caps"
    assert find_stage1({**cfg, "seed": 1}, donors, samples) is None
    assert find_stage1({**cfg, "stage1": {**cfg["stage1"], "steps": 4}}, donors, samples) is None
    assert find_stage1(cfg, donors, samples=1) is None
    assert "steps" not in stage1_key(cfg)["stage2"] and "steps" in stage1_key(cfg)["stage1"]


def test_a_cell_stopped_mid_stage1_continues_from_its_progress_checkpoint(
    tmp_path, dataset, monkeypatch
):
    """A cell stopped inside stage I (right after its progress checkpoint at step 4 of 6) is
    re-run: the fit continues from step 4 and ends as the uninterrupted cell's, fit, ids and
    planner; the checkpoint is gone afterwards, and its interval may differ on the re-run (it
    changes no result)."""
    from caps_rl.experiments import offline_cell

    def cell(name: str, *overrides: str) -> tuple[dict, list[str]]:
        said: list[str] = []
        return _cell(
            tmp_path, dataset, name, "stage1.steps=6", *overrides, print_fn=said.append
        ), said

    whole, _ = cell("whole", "offline.stage1_save_every=0")
    write = offline_cell._write_atomic

    def write_then_stop(path: Path, obj) -> None:
        write(path, obj)
        if path.name == offline_cell.STAGE1_PROGRESS_FILE and obj["step"] == 4:
            raise KeyboardInterrupt

    monkeypatch.setattr(offline_cell, "_write_atomic", write_then_stop)
    with pytest.raises(KeyboardInterrupt):
        cell("stopped", "offline.stage1_save_every=2")
    progress = tmp_path / "stopped" / offline_cell.STAGE1_PROGRESS_FILE
    assert torch.load(progress, weights_only=True)["step"] == 4
    assert not (tmp_path / "stopped" / "stage1.pt").exists()
    monkeypatch.setattr(offline_cell, "_write_atomic", write)
    fit, resumed_from = offline_cell.run_stage1, []

    def spy(*args, **kwargs):
        resumed_from.append(kwargs["resume"]["step"])
        return fit(*args, **kwargs)

    monkeypatch.setattr(offline_cell, "run_stage1", spy)
    resumed, said = cell("stopped", "offline.stage1_save_every=3")
    assert resumed_from == [4] and "[offline] stage I resumed after step 4" in said
    assert resumed["history"][0]["stage1_resumed_at"] == 4 and not progress.exists()
    assert resumed["history"][0]["stage1_loss"] == whole["history"][0]["stage1_loss"]
    for f in ("stage1.pt", "cluster_ids.pt"):
        a = torch.load(tmp_path / "whole" / f, weights_only=True)
        b = torch.load(tmp_path / "stopped" / f, weights_only=True)
        assert torch.equal(a, b) if f == "cluster_ids.pt" else _same(a, b), f
    mine, theirs = _weights(resumed["planner"]), _weights(whole["planner"])
    assert all(torch.equal(mine[k], theirs[k]) for k in mine)
    with pytest.raises(ConfigError, match="offline.stage1_save_every: .*-1"):
        compose_train_config(["preset=offline_smoke", "offline.stage1_save_every=-1"])


def test_sigterm_inside_stage1_exits_143_removes_the_scratch_and_the_rerun_continues(
    scripts, tmp_path, dataset
):
    """benchmark.py stopped by SIGTERM inside a cell's stage I: exit 128 + 15 with one line, the
    cell's scratch copy of the dataset gone (it is as large as the dataset), the progress
    checkpoint kept; the same command continues the fit from it, and a scratch left by a SIGKILLed
    try is removed when the cell starts again."""
    import os
    import signal
    import time

    from runs import start_script

    from caps_rl.experiments.offline_cell import STAGE1_PROGRESS_FILE

    budget = ("stage1.steps=400", "offline.stage1_save_every=20")
    args = [
        "preset=offline_smoke",
        "overrides=['" + "','".join([f"offline.dataset={dataset}", *budget]) + "']",
        "final_suites=[val]",
        "final_limit=2",
        "eval_workers=0",
        "samplers=[caps]",
        "seeds=[0]",
        f"results_dir={tmp_path / 'results'}",
        f"runs_dir={tmp_path / 'runs'}",
        f"docs={tmp_path / 'docs' / 'results.md'}",
    ]
    run_dir = tmp_path / "runs" / "offline_smoke" / "caps_seed0"
    progress = run_dir / STAGE1_PROGRESS_FILE
    proc = start_script(
        [str(ROOT / "scripts" / "benchmark.py"), *args], tmp_path, merge_stderr=False
    )
    try:
        deadline = time.monotonic() + 300
        while not progress.is_file():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 128 + signal.SIGTERM, out[-2000:] + err[-2000:]
    assert "benchmark.py: stopped by SIGTERM; the same command resumes the grid" in err
    assert progress.is_file() and not (run_dir / "stage1.pt").exists()
    assert not list(run_dir.glob(".buffer.scratch-*"))
    stale = run_dir / ".buffer.scratch-killed"  # what a SIGKILL of the cell would leave
    (stale / "rb").mkdir(parents=True)
    again = grid_bench(scripts, tmp_path, *args[:-3])
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "[offline] stage I resumed after step" in again.stdout
    assert not stale.exists() and not progress.exists()
    assert (tmp_path / "results" / "offline_smoke" / "caps_seed0.json").is_file()


@pytest.mark.parametrize("sampler", ["caps", "per"])
def test_a_cell_on_the_dataset_view_trains_as_on_its_own_copy(
    tmp_path, dataset, monkeypatch, sampler
):
    """An offline cell reads the dataset through the shared flat copy (`load_dataset_view`);
    trained instead on a copy of its own (`load_dataset` into a scratch buffer, how cells read
    before), it ends with the same stage I, cluster ids and planner, tensor for tensor (caps labels
    its samples in the view; PER updates priorities from the loss)."""
    from caps_rl.data.buffer import scratch_for
    from caps_rl.data.dataset import load_dataset
    from caps_rl.experiments import offline_cell

    def cell(name: str) -> dict:
        return _cell(tmp_path, dataset, name, f"sampler.name={sampler}")

    viewed = cell("view")

    def own_copy(path, *, episodes, sampler, batch_size, log):
        scratch = scratch_for(tmp_path / "copy" / "buffer")
        return load_dataset(
            path, episodes=episodes, sampler=sampler, batch_size=batch_size, scratch_dir=scratch
        )

    monkeypatch.setattr(offline_cell, "load_dataset_view", own_copy)
    copied = cell("copy")
    for f in ("stage1.pt", "cluster_ids.pt") if sampler == "caps" else ():
        a = torch.load(tmp_path / "view" / f, weights_only=True)
        b = torch.load(tmp_path / "copy" / f, weights_only=True)
        assert torch.equal(a, b) if f == "cluster_ids.pt" else _same(a, b), f
    mine, theirs = _weights(viewed["planner"]), _weights(copied["planner"])
    assert all(torch.equal(mine[k], theirs[k]) for k in mine)
    assert viewed["history"][0]["stage2_loss"] == copied["history"][0]["stage2_loss"]


def _same(a, b) -> bool:
    """Two nested checkpoints (dicts of tensors and plain values) equal, tensor for tensor."""
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return a == b


def test_offline_learning_curve_cell(scripts, tmp_path, dataset):
    """A cell with snapshots evaluates each on val into its JSON's ``curve``; the report tabulates
    the curve with CIs beside the final planner's point; without val among the final suites the
    grid refuses, naming the key."""
    res = _bench(
        scripts,
        tmp_path,
        dataset,
        "samplers=[uniform]",
        "seeds=[0]",
        overrides=("offline.snapshots=[2]",),
    )
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    cell = json.loads((tmp_path / "results" / "offline_smoke" / "uniform_seed0.json").read_text())
    assert list(cell["curve"]) == ["2"] and len(cell["curve"]["2"]["scenarios"]) == 2
    assert cell["wall_s"]["final_eval"]["curve"] >= 0
    summary = json.loads((tmp_path / "results" / "offline_smoke" / "summary.json").read_text())
    points = summary["curve"]["samplers"]["uniform"]
    assert [p["draws"] for p in points] == [2 * 8, 4 * 8]
    assert all(len(p["sr"]) == 3 and p["seeds"] == [0] for p in points)
    (tmp_path / "b").mkdir()
    bad = _bench(
        scripts,
        tmp_path / "b",
        dataset,
        "samplers=[uniform]",
        "seeds=[0]",
        overrides=("offline.snapshots=[2]",),
        suites="bench220",
    )
    assert bad.returncode != 0
    assert "final_suites: ['bench220'] lacks val" in bad.stderr + bad.stdout


def test_snapshot_errors_name_the_key():
    with pytest.raises(ConfigError, match=r"offline.snapshots\[1\]: 2 does not follow 3"):
        compose_train_config(["preset=offline_smoke", "offline.snapshots=[3,2]"])
    with pytest.raises(ConfigError, match=r"offline.snapshots\[0\]: 4 is not below stage2.steps"):
        compose_train_config(["preset=offline_smoke", "offline.snapshots=[4]"])
    with pytest.raises(ConfigError, match=r"offline.snapshots\[0\]: must be >= 1"):
        compose_train_config(["preset=offline_smoke", "offline.snapshots=[0]"])
