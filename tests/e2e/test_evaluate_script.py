"""scripts/evaluate.py end to end (its own process): results JSON, worker determinism, bad input."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from runs import run_tool

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "evaluate.py"


@pytest.mark.slow
def test_evaluate_two_scenarios_json_and_worker_determinism(tmp_path):
    from caps_rl.eval.closed_loop import run_suite
    from caps_rl.eval.report import select_specs

    out = tmp_path / "results.json"
    proc = run_tool(
        "evaluate.py",
        "policy=expert",
        "suite=quick",
        "limit=2",
        "workers=2",
        f"output={out}",
        "progress=false",
    )
    assert proc.returncode == 0, proc.stderr
    assert "overall" in proc.stdout and "DS" in proc.stdout
    res = json.loads(out.read_text())
    assert set(res) >= {"overall", "families", "scenarios", "config", "wall_s"}
    rows = res["scenarios"]
    assert len(rows) == 2 and all(r["status"] == "ok" for r in rows), rows
    assert res["overall"]["n"] == 2
    fields = set(res["overall"])
    assert fields >= {
        "ds",
        "sr",
        "rc",
        "collisions",
        "offroad",
        "timeouts",
        "completion_time_s",
        "min_ttc_s",
        "comfort",
    }
    for fam, summary in res["families"].items():
        assert set(summary) == fields
        assert summary["n"] == sum(r["family"] == fam for r in rows)
    # the same scenarios in this process (other worker assignment) give the same rows
    specs = select_specs("quick", limit=2)
    assert [(s.family, s.seed) for s in specs] == [(r["family"], r["seed"]) for r in rows]
    local = run_suite(specs[::-1], "expert", workers=1, progress=False)[::-1]
    for a, b in zip(rows, local, strict=True):
        for key in ("ds", "rc", "success", "steps", "vehicle_collisions", "static_collisions"):
            assert a[key] == b[key], (key, a, b)
        assert a["duration_s"] == pytest.approx(b["duration_s"])


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["policy=nope"], "unknown policy 'nope'; valid policies: expert, idm, constant_velocity"),
        (["families=[cruise,nope]"], "unknown family 'nope'; valid families:"),
        (["seed=-3"], "seed must be >= 0, got -3"),
        (["foo=1"], "unknown key 'foo'; valid keys: policy"),
        (["families=[cruise"], "no viable alternative"),
        (["perception=lidar"], "unknown perception 'lidar'; valid perceptions: privileged, noisy"),
        (["perception=noisy"], "perception=noisy only applies to policy=checkpoint"),
        (["noise.latency_frames=-2"], "NoiseParams.latency_frames must be an integer >= 0, got -2"),
    ],
)
def test_bad_input_exits_nonzero_and_writes_nothing(tmp_path, scripts, args, message):
    """Each bad value is the real script file run as ``__main__`` in a process of its own, forked
    from a warm interpreter (`WarmScripts`): the imports are paid once for the table."""
    work = tmp_path / "work"
    work.mkdir()
    out = work / "results.json"
    proc = scripts.run(
        "evaluate.py",
        *args,
        f"output={out}",
        "limit=1",
        cwd=ROOT,
        logs=tmp_path / "logs",
        timeout=120,
    )
    assert proc.returncode != 0
    assert message in proc.stderr, proc.stderr
    assert not out.exists()
    assert os.listdir(work) == []
