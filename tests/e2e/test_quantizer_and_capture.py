"""scripts/continual_train.py on the TINY budget with two options of stage I and collection: the
FSQ quantiser (`model.quantizer=fsq`) and selective capture (`collect.selective.enabled=true`)."""

from __future__ import annotations

import json

import pytest
import torch
from runs import run_script, run_tool

from caps_rl.run.state import load_state

pytestmark = pytest.mark.slow
QUIET = ["collect.workers=0", "eval.every=0", "logger.mode=disabled"]


def test_tiny_fsq_run_clusters_the_buffer(tmp_path):
    run_dir = tmp_path / "run"
    res = run_script(run_dir, "rounds=2", *QUIET, "model.quantizer=fsq", "model.fsq.levels=[2,4]")
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["rounds"] == 2 and [h["round"] for h in summary["history"]] == [0, 1]
    assert summary["clusters_used"] >= 1 and summary["num_clusters"] == 8
    st = load_state(str(run_dir / "checkpoints" / "round_0001"))
    assert st["config"]["model"]["quantizer"] == "fsq"
    ids = st["cluster_ids"].long()
    assert len(ids) == summary["buffer_size"] > 0
    assert int(ids.min()) >= 0 and int(ids.max()) < 8  # every stored sample has an FSQ code
    stage1 = torch.load(run_dir / "models" / "round_0001" / "stage1.pt", weights_only=True)
    assert stage1["stage1_cfg"]["quantizer"] == "fsq"
    assert not any(k.startswith("vq.codebook") for k in stage1["stage1"])
    h = summary["history"][-1]
    assert h["stage1_perplexity"] is not None and h["stage1_perplexity"] >= 1.0


def test_tiny_selective_capture_run_with_a_uniform_sampler(tmp_path):
    """uniform has no clusters of its own: a CAPS stage I is fitted for capture only."""
    run_dir = tmp_path / "run"
    res = run_script(
        run_dir,
        "rounds=2",
        *QUIET,
        "sampler.name=uniform",
        "collect.selective.enabled=true",
        "collect.selective.target_share=0.05",
        "collect.selective.min_keep=0.1",
    )
    assert res.returncode == 0, res.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    first, second = summary["history"]
    assert first["selective_offered"] == first["selective_kept"] == first["samples"] > 0
    assert second["selective_offered"] > 0 and second["selective_kept"] == second["samples"]
    assert second["selective_kept"] <= second["selective_offered"]
    assert 0.0 < second["selective_kept_fraction"] <= 1.0
    for h in (first, second):
        assert h["buffer_cluster_entropy"] is not None and h["buffer_cluster_entropy"] >= 0.0
        assert 0.0 <= h["buffer_rare_share"] <= 1.0
    sel = summary["selective"]
    assert sel["offered"] == first["selective_offered"] + second["selective_offered"]
    assert sel["kept"] == summary["samples_written"]
    assert "selective capture (target share 0.05" in res.stdout
    st = load_state(str(run_dir / "checkpoints" / "round_0001"))
    assert int(st["cluster_ids"].min()) >= 0  # the capture stage I labelled every sample
    assert (run_dir / "models" / "round_0001" / "stage1.pt").is_file()

    # the buffer-composition table of the run: re-labelled by its own last stage I, every sample
    # gets the id the trainer stored (the slot -> data log mapping is right), and the rare share is
    # the trainer's own figure
    out = run_dir.parent / "composition.json"
    res = run_tool(
        "buffer_composition.py",
        f"runs={run_dir}",
        f"labeller={run_dir / 'models' / 'round_0001' / 'stage1.pt'}",
        f"output={out}",
    )
    assert res.returncode == 0, res.stderr[-3000:]
    (row,) = json.loads(out.read_text())
    assert row["samples"] == summary["buffer_size"] and row["selective"] is True
    assert row["labelled"] == row["samples"]
    assert row["rare_share"] == pytest.approx(second["buffer_rare_share"])
    assert row["cluster_entropy"] == pytest.approx(second["buffer_cluster_entropy"])
    assert sum(row["families"].values()) == pytest.approx(1.0)
    # alpha 0 draws clusters in proportion to their size: the buffer's own shares
    assert row["draws"]["alpha_0.0"]["rare_share"] == pytest.approx(row["rare_share"])
    assert row["draws"]["alpha_0.0"]["critical_share"] == pytest.approx(row["critical_share"])
    assert 0.0 <= row["max_cluster_rare_share"] <= 1.0
    assert "| run | sampler | selective |" in res.stdout
    bad = run_tool("buffer_composition.py", f"runs={tmp_path / 'nothing'}")
    assert bad.returncode == 2 and "nothing" in bad.stderr

    # a fresh stage I of other settings fitted on the same buffer: its alignment, per spec
    out = run_dir.parent / "fits.json"
    res = run_tool(
        "buffer_composition.py", f"runs={run_dir}", "fit=3x8:vq:8,3x8:fsq:8", f"output={out}"
    )
    assert res.returncode == 0, res.stderr[-3000:]
    fits = json.loads(out.read_text())
    assert [r["fit"]["quantizer"] for r in fits] == ["vq", "fsq"]
    for r in fits:
        assert r["samples"] == summary["buffer_size"] and 1 <= r["codes_used"] <= 8
        assert r["draws"]["alpha_0.0"]["rare_share"] == pytest.approx(row["rare_share"])
    assert "| run | stage I |" in res.stdout and "3x8:fsq:8" in res.stdout
    bad = run_tool("buffer_composition.py", f"runs={run_dir}", "fit=3x8:fsq:7")
    assert bad.returncode == 2 and "fit='3x8:fsq:7'" in bad.stderr
