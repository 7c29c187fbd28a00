"""scripts/bench_sampler.py runs end to end on a tiny buffer and writes its JSON (output=...)."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "bench_sampler.py"
TINY = {
    "items": 3000,
    "batch": 64,
    "clusters": 8,
    "zipf": 1.0,
    "write": 300,
    "update": 32,
    "repeats": 2,
    "inner": 2,
    "write_repeats": 3,
    "slow_repeats": 1,
    "per_alpha": 0.6,
    "per_beta": 0.4,
    "caps_alpha": 1.0,
    "caps_beta": 0.0,
    "seed": 0,
    "threads": 1,
    "clock": "process",
    "memory_probe": False,
}


def _load_script():
    spec = importlib.util.spec_from_file_location("bench_sampler", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_run_returns_every_figure_and_ratio():
    bench = _load_script()
    result = bench.run(TINY)
    json.dumps(result)  # JSON-ready
    for key in bench.FIGURES:
        assert key in result["ratios"]
    assert set(result["figures"]["rb_sample"]) == {"random", "per", "caps"}
    assert result["ratios"]["rb_sample"]["caps_vs_random"] > 0
    assert result["memory"]["caps"]["bytes_per_item_peak"] <= 4.0
    table = bench.format_table(result)
    assert "| rb.sample() [us] |" in table and "Must show:" in table


def test_bad_config_is_refused():
    bench = _load_script()
    with pytest.raises(ValueError, match="items=10 must be at least"):
        bench.run({**TINY, "items": 10})
    with pytest.raises(ValueError, match="clock must be one of"):
        bench.run({**TINY, "clock": "sundial"})


def test_command_line_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    args = [f"{k}={v}" for k, v in TINY.items()] + [f"output={out}"]
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *args],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    assert result["config"]["items"] == 3000 and "must_show" in result
    assert "CAPS / PER" in proc.stdout
    assert not (tmp_path / "outputs").exists()  # hydra writes nothing it was not asked to
