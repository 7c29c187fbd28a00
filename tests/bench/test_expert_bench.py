"""scripts/bench_expert.py runs end to end on one short episode and writes its JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_expert_command_line(tmp_path):
    out = tmp_path / "expert.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "scripts" / "bench_expert.py"),
            "families=cruise",
            "seeds=1",
            "max_steps=6",
            f"output={out}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    rows = json.loads(out.read_text())["results"]
    assert set(rows) == {"cruise", "overall"}
    assert rows["overall"]["plans"] == 3 and rows["overall"]["steps"] == 6
    assert "plan / step" in proc.stdout
