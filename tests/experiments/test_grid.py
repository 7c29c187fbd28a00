"""scripts/benchmark.py end to end on the smoke preset: cells run, are cached, resume, and the
report regenerates byte for byte from the cell JSONs alone."""

from __future__ import annotations

import itertools
import json
import subprocess
from pathlib import Path

import pytest
from runs import WarmScripts

from caps_rl.config import ConfigError
from caps_rl.experiments.grid import GridConfig, compose_train_config, to_grid_config

pytestmark = pytest.mark.slow


_RUNS = itertools.count()  # each run's stdout and stderr files


def _bench(scripts: WarmScripts, tmp_path: Path, *args: str) -> subprocess.CompletedProcess:
    """``python scripts/benchmark.py args`` in ``tmp_path``, its outputs there too."""
    return scripts.run(
        "benchmark.py",
        *args,
        f"results_dir={tmp_path / 'results'}",
        f"runs_dir={tmp_path / 'runs'}",
        f"docs={tmp_path / 'docs' / 'results.md'}",
        cwd=tmp_path,
        logs=tmp_path / "logs" / f"run{next(_RUNS)}",
        timeout=1200,
    )


def test_preset_is_a_config_group_under_the_command_line():
    smoke = compose_train_config(["preset=smoke"])
    assert smoke.rounds == 2 and smoke.model.encoder.d_model == 16 and smoke.eval.suite == "val"
    assert compose_train_config(["preset=smoke", "rounds=3"]).rounds == 3  # the command line wins
    assert compose_train_config([]).rounds == 3  # no preset: the default run


@pytest.mark.parametrize(
    "key, value",
    [
        ("preset", "nope"),
        ("samplers", ["caps", "bogus"]),
        ("seeds", []),
        ("seeds", [1, 1]),
        ("final_suites", ["quick"]),
        ("action", "jump"),
    ],
)
def test_bad_grid_values_name_the_key(key, value):
    with pytest.raises(ConfigError, match=key):
        to_grid_config({**GridConfig().__dict__, key: value})


def test_a_noisy_grid_cell_trains_and_evaluates_under_noise(monkeypatch, tmp_path):
    from caps_rl.experiments import grid as grid_mod
    from caps_rl.experiments.report import variant_label

    grid = to_grid_config(
        {**GridConfig().__dict__, "samplers": ["caps"], "perception": "noisy", "preset": "smoke"}
    )
    overrides = grid_mod.cell_overrides(grid, "caps", 1)
    assert "perception=noisy" in overrides and overrides[-2].endswith("caps_seed1_noisy")
    cfg = compose_train_config(overrides)
    assert cfg.perception == "noisy" and cfg.noise.latency_frames == 1
    assert grid_mod.cell_path(grid, "caps", 1).name == "caps_seed1_noisy.json"
    seen = {}

    def fake_run_suite(specs, policy, driver_kwargs=None, **kw):
        seen.update(driver_kwargs)
        return []

    monkeypatch.setattr("caps_rl.eval.closed_loop.run_suite", fake_run_suite)
    kwargs = grid_mod.perception_kwargs(cfg.perception, cfg.noise)
    grid_mod.final_eval("checkpoint", "val", 1, 0, checkpoint="p.pt", driver_kwargs=kwargs)
    assert seen["perception"] == "noisy" and seen["checkpoint"] == "p.pt"
    assert seen["noise"]["range_m"] == cfg.noise.range_m
    with pytest.raises(ConfigError, match="^samplers: 'expert' plans on the truth"):
        to_grid_config(
            {**GridConfig().__dict__, "samplers": ["expert", "caps"], "perception": "noisy"}
        )
    with pytest.raises(ConfigError, match="^perception"):
        to_grid_config({**GridConfig().__dict__, "perception": "lidar"})
    cell = {"cell": {"variant": "caps", "perception": "noisy"}}
    assert variant_label(cell) == "caps_noisy"
    assert variant_label({"cell": {"variant": "caps", "perception": "privileged"}}) == "caps"


def test_smoke_grid_runs_caches_and_reports_byte_for_byte(scripts, tmp_path):
    args = [
        "preset=smoke",
        "samplers=[expert,uniform,caps]",
        "seeds=[0,1]",
        "final_suites=[val,bench220]",
        "final_limit=3",
        "eval_workers=0",
    ]
    # first on val only; a second run with bench220 added evaluates the cells' committed planners
    # on it and retrains nothing, leaving the val evals as they were
    first = _bench(
        scripts,
        tmp_path,
        *[a for a in args if not a.startswith("final_suites")],
        "final_suites=[val]",
    )
    assert first.returncode == 0, first.stdout[-3000:] + first.stderr[-3000:]
    results = tmp_path / "results" / "smoke"
    val_only = json.loads((results / "caps_seed1.json").read_text())
    assert set(val_only["evals"]) == {"val"}
    res = _bench(scripts, tmp_path, *args)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert res.stdout.count("adding final suite bench220") == 5 and "rounds in" not in res.stdout
    cells = sorted(p.name for p in results.glob("*_seed*.json"))
    assert cells == [
        "caps_seed0.json",
        "caps_seed1.json",
        "expert_seed0.json",
        "uniform_seed0.json",
        "uniform_seed1.json",
    ]
    cell = json.loads((results / "caps_seed1.json").read_text())
    assert cell["cell"] == {
        "preset": "smoke",
        "variant": "caps",
        "seed": 1,
        "perception": "privileged",
    }
    assert cell["config"]["sampler"]["name"] == "caps" and cell["config"]["seed"] == 1
    assert cell["commit"] and len(cell["history"]) == 2
    assert set(cell["evals"]) == {"val", "bench220"}
    assert (
        cell["evals"]["val"] == val_only["evals"]["val"] and cell["history"] == val_only["history"]
    )
    assert len(cell["evals"]["bench220"]["scenarios"]) == 3
    assert (results / cell["planner"]).is_file()
    assert cell["wall_s"]["grid_overhead"] >= 0 and cell["wall_s"]["training"] > 0

    summary = json.loads((results / "summary.json").read_text())
    for name in ("expert", "uniform", "caps"):
        entry = summary["samplers"][name]
        for key in ("sr", "ds", "rc"):
            mean, lo, hi = entry[key]
            assert lo <= mean <= hi
        # final_limit=3 is one scenario of each of the first three families (none of them rare)
        assert entry["rare_sr"] is None
        assert list(entry["families"]) == ["cruise", "dense", "merge"]
    assert summary["samplers"]["expert"]["sr"][0] > summary["samplers"]["uniform"]["sr"][0]
    assert summary["samplers"]["caps"]["seeds"] == [0, 1]
    doc = (tmp_path / "docs" / "results.md").read_text()
    for title in ("Table I", "Table II", "Table III", "CAPS settings on val", "What stage II drew"):
        assert title in doc
    assert (tmp_path / "docs" / "smoke_family_sr.png").stat().st_size > 1000

    # re-run: every cell is cached (nothing trains), and the report is the same, byte for byte
    before = {p: p.read_bytes() for p in (tmp_path / "docs").iterdir()}
    before[results / "summary.json"] = (results / "summary.json").read_bytes()
    again = _bench(scripts, tmp_path, *args)
    assert again.returncode == 0, again.stderr[-3000:]
    assert again.stdout.count("cell skipped") == 5 and "rounds in" not in again.stdout
    report = _bench(scripts, tmp_path, "report", "preset=smoke")
    assert report.returncode == 0, report.stderr[-3000:]
    assert {p: p.read_bytes() for p in before} == before
