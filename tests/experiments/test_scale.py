"""The data-scale study (caps_rl/experiments/scale.py): the offline size presets' cells become
results/scale/summary.json, the curve's table and plot, and Tables I and II of the largest size."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from caps_rl.experiments.report import fmt_ci, write_report
from caps_rl.experiments.scale import (
    dagger_table,
    efficiency_table,
    scale_summary,
    scale_table,
    size_presets,
    write_scale,
)
from caps_rl.sim.scenarios import RARE_FAMILIES

FAMILIES = ("cruise", "stalled_vehicle")  # one common, one rare family


def _cell(preset: str, variant: str, seed: int, episodes: int, wins, suites=("val",)) -> dict:
    """An offline cell of ``episodes`` episodes: scenario i of each family succeeds iff wins[i]."""
    rows = [
        {
            "family": f,
            "seed": 100 + i,
            "status": "ok",
            "success": bool(w),
            "ds": float(w),
            "rc": 1.0,
        }
        for f in FAMILIES
        for i, w in enumerate(wins)
    ]
    return {
        "format": "caps-rl-cell/1",
        "cell": {"preset": preset, "variant": variant, "seed": seed, "perception": "privileged"},
        "dataset": {
            "name": "train_mix_6144_s0",
            "episodes": episodes,
            "samples": 62 * episodes,
            "rare_episodes": {f: episodes // 48 for f in RARE_FAMILIES},
        },
        "config": {"stage2": {"steps": 200, "batch_size": 64}},
        "history": [{"round": 0, "draw_rare_share": 0.1, "draw_critical_share": 0.05}],
        "evals": {s: {"scenarios": rows} for s in suites},
    }


def _write(results: Path, cell: dict) -> None:
    folder = results / cell["cell"]["preset"]
    folder.mkdir(parents=True, exist_ok=True)
    name = f"{cell['cell']['variant']}_seed{cell['cell']['seed']}.json"
    (folder / name).write_text(json.dumps(cell))


@pytest.fixture
def results(tmp_path) -> Path:
    """Two sizes, 3 seeds: at 96 episodes caps ties uniform; at 384 it wins 2 more of 10 scenarios
    per family in every seed (+20 points, paired CI above 0); only the larger one ran bench220."""
    rng = np.random.default_rng(0)
    out = tmp_path / "results"
    for seed in range(3):
        base = rng.random(10) < 0.5
        _write(out, _cell("offline_96", "uniform", seed, 96, base))
        _write(out, _cell("offline_96", "caps", seed, 96, base))
        better = base.copy()
        better[np.flatnonzero(~base)[:2]] = True
        suites = ("val", "bench220")
        _write(out, _cell("offline_384", "uniform", seed, 384, base, suites))
        caps = _cell("offline_384", "caps", seed, 384, better, suites)
        caps["history"][0]["clusters"] = {"codes_used": 8 + seed, "alpha_0.5/rare_lift": 2.0}
        _write(out, caps)
    _write(out, _cell("offline_384_curve", "caps", 0, 384, base))  # a curve preset: not a size
    return out


def _continual(variant: str, seed: int, rounds: int, per_round: int, wins, suites=("val",)) -> dict:
    """A continual cell of the `bench` preset: rounds x per_round episodes collected."""
    cell = _cell("bench", variant, seed, 0, wins, suites)
    del cell["dataset"]
    cell["config"] = {"rounds": rounds, "collect": {"episodes_per_round": per_round}}
    cell["history"] = [{"round": r, "buffer": 1000 * (r + 1) + seed} for r in range(rounds)]
    return cell


def test_dagger_rows_pair_a_continual_preset_with_the_offline_size_of_as_many_episodes(results):
    """bench's cells of 2 x 48 = 96 episodes sit beside offline_96 (seeds both have, paired);
    a continual cell of another episode count or a seed the offline size lacks is left out.
    Cells of 8 x 48 = 384 episodes sit beside offline_384 on each suite both sides ran (val and
    bench220 there; one DAgger seed without bench220 is left out of that suite's row)."""
    rng = np.random.default_rng(1)
    for seed in range(3):
        _write(results, _continual("uniform", seed, 2, 48, [True] * 10))  # 10 of 10 succeed
        suites = ("val", "bench220") if seed < 2 else ("val",)
        _write(results, _continual("caps", seed, 8, 48, [False] * 10, suites))  # 0 of 10
    _write(results, _continual("uniform", 7, 2, 48, [False] * 10))  # no BC cell of seed 7
    _write(results, _continual("caps", 5, 3, 48, rng.random(10) < 0.5))  # 144 episodes: no size
    (results / "sizing").mkdir()
    (results / "sizing" / "val_curve_seed0.json").write_text('{"runs": {}}')  # not a cell
    summary = scale_summary(results)
    dagger = summary["dagger"]
    assert list(dagger) == ["96", "384"] and dagger["96"]["continual"] == "bench"
    assert dagger["96"]["offline"] == "offline_96" and list(dagger["96"]["suites"]) == ["val"]
    assert set(dagger["96"]["suites"]["val"]) == {"uniform"}
    row = dagger["96"]["suites"]["val"]["uniform"]
    assert row["seeds"] == [0, 1, 2] and row["dagger_samples"] == 2001
    assert row["bc_samples"] == 62 * 96 and row["dagger_sr"][0] == 100.0
    bc = summary["sizes"]["96"]["samplers"]["uniform"]["sr"][0]
    assert row["dagger_vs_bc"][0] == pytest.approx(100.0 - bc)
    large = dagger["384"]["suites"]
    assert dagger["384"]["offline"] == "offline_384" and list(large) == ["val", "bench220"]
    assert large["val"]["caps"]["seeds"] == [0, 1, 2] and large["bench220"]["caps"]["seeds"] == [
        0,
        1,
    ]
    assert large["bench220"]["caps"]["dagger_sr"][0] == 0.0
    bc_bench = [
        np.mean(
            [
                r["success"]
                for r in json.loads((results / "offline_384" / f"caps_seed{s}.json").read_text())[
                    "evals"
                ]["bench220"]["scenarios"]
            ]
        )
        * 100
        for s in (0, 1)
    ]
    assert large["bench220"]["caps"]["dagger_vs_bc"][0] == pytest.approx(-np.mean(bc_bench))
    table = dagger_table(dagger)
    assert (
        "| 96 | val | Uniform (no clustering) | 3 | `bench`: 2,001 / 100.0 [100.0, 100.0] |"
        in table
    )
    assert "| 384 | bench220 | CAPS | 2 | `bench`: 8,000 / 0.0 [0.0, 0.0] |" in table


def test_efficiency_pairs_a_quarter_of_the_data_with_uniform_on_all_of_it(results):
    """96 is a quarter of 384: caps and uniform at 96 against uniform at 384, paired by seed, on
    each suite both sizes ran (val only: the 96 cells lack bench220); a cell of another
    perception or a seed the largest size lacks is left out; no quarter size, no rows."""
    for seed in range(3):  # uniform at 384 now fails every scenario
        _write(
            results, _cell("offline_384", "uniform", seed, 384, [False] * 10, ("val", "bench220"))
        )
    small = scale_summary(results)["sizes"]["96"]["samplers"]["caps"]  # seeds 0 to 2
    _write(results, _cell("offline_96", "caps", 9, 96, [True] * 10))  # no seed 9 at 384
    noisy = _cell("offline_96", "caps", 0, 96, [True] * 10)
    noisy["cell"]["perception"] = "noisy"
    (results / "offline_96" / "caps_noisy_seed0.json").write_text(json.dumps(noisy))
    e = scale_summary(results)["efficiency"]
    assert e["largest"] == 384 and e["quarter"] == 96 and list(e["suites"]) == ["val"]
    assert set(e["suites"]["val"]) == {"caps", "uniform"}
    caps = e["suites"]["val"]["caps"]
    assert caps["seeds"] == [0, 1, 2] and caps["uniform_sr"] == [0.0, 0.0, 0.0]
    assert caps["sr"] == small["sr"] and caps["rare_sr"] == small["rare_sr"]
    assert caps["vs_uniform"][0] == pytest.approx(small["sr"][0]) and caps["vs_uniform"][1] > 0
    assert e["suites"]["val"]["uniform"]["vs_uniform"][0] == pytest.approx(small["sr"][0])
    table = efficiency_table(e)
    assert "| suite | sampler at 96 episodes | seeds |" in table
    assert f"| val | CAPS | 3 | {fmt_ci(small['sr'])} / {fmt_ci(small['rare_sr'])} |" in table
    for p in (results / "offline_96").iterdir():
        p.unlink()
    (results / "offline_96").rmdir()
    assert scale_summary(results)["efficiency"] == {}


def test_sizes_are_the_offline_size_presets_smallest_first(results):
    assert size_presets(results) == {96: "offline_96", 384: "offline_384"}
    assert size_presets(results / "missing") == {}


def test_summary_has_each_size_its_dataset_and_paired_differences(results):
    s = scale_summary(results)
    assert s["suite"] == "val" and list(s["sizes"]) == ["96", "384"]
    big = s["sizes"]["384"]
    assert big["samples"] == 62 * 384 and big["draws"] == 200 * 64
    assert big["rare_episodes"] == {f: 8 for f in RARE_FAMILIES}
    assert set(big["samplers"]) == {"uniform", "caps"}
    caps = big["samplers"]["caps"]
    assert set(caps) == {"seeds", "sr", "rare_sr", "sr_vs_uniform"}
    assert caps["seeds"] == [0, 1, 2]
    assert caps["sr_vs_uniform"][0] == pytest.approx(20.0) and caps["sr_vs_uniform"][1] > 0
    assert caps["rare_sr"][0] - big["samplers"]["uniform"]["rare_sr"][0] == pytest.approx(20.0)
    assert s["sizes"]["96"]["samplers"]["caps"]["sr_vs_uniform"] == [0.0, 0.0, 0.0]
    assert big["samplers"]["uniform"]["sr_vs_uniform"] is None  # the baseline has none
    table = scale_table(s)
    assert "| CAPS | SR - uniform | 0.0 [0.0, 0.0] (3) | 20.0 [" in table
    assert (
        "| rare episodes: stalled vehicle / accident / hard brake / cut in / aggressive merge |  | 2 / 2 / 2 / 2 / 2 | 8 / 8 / 8 / 8 / 8 |"
        in table
    )


def test_a_size_of_two_datasets_or_budgets_is_refused(results):
    cell = _cell("offline_96", "per", 0, 96, [1, 0])
    cell["dataset"]["samples"] += 1
    _write(results, cell)
    with pytest.raises(ValueError, match="offline_96: cells of several datasets"):
        scale_summary(results)
    cell["dataset"]["samples"] -= 1
    cell["config"]["stage2"]["steps"] = 400
    _write(results, cell)
    with pytest.raises(ValueError, match="offline_96: cells of several draw budgets"):
        scale_summary(results)


def test_host_report_carries_the_curve_and_tables_at_the_largest_bench_size(results, tmp_path):
    # the expert's cell at the largest size: Table I's reference row, trained on no dataset; and
    # an oracle cell, which Table I in the paper's regime carries below the paper's rows
    expert = _cell("offline_384", "expert", 0, 384, [True] * 10, ("val", "bench220"))
    del expert["dataset"], expert["config"]
    _write(results, expert)
    _write(results, _cell("offline_384", "caps_oracle", 0, 384, [False] * 10, ("val", "bench220")))
    docs = tmp_path / "docs" / "results.md"
    appendix = write_scale(results, docs)
    write_report(results, "bench", docs, appendix)
    text = docs.read_text()
    assert set(scale_summary(results)["sizes"]["384"]["samplers"]) == {
        "uniform",
        "caps",
        "caps_oracle",
    }
    table = text[text.index("### Table I in the paper's regime") :]
    table = table[: table.index("Per-family")]
    assert "| Expert (privileged rule-based) | 1 | 100.0 [100.0, 100.0] |" in table
    assert "| CAPS, oracle clusters (family x critical) | 1 | 0.0 [0.0, 0.0] |" in table
    assert "| CAPS, deferred (uniform first half) | – |" in table
    assert "| CAPS, stage I on the expert's plan | – |" in table
    assert "## The paper's regime: fixed datasets of growing size" in text
    assert "### Table I in the paper's regime: `offline_384` on bench220" in text
    assert "### Table II in the paper's regime: `offline_384` on bench220" in text
    assert "What stage II drew at 384 episodes (`offline_384`)" in text
    assert "### Data efficiency: a quarter of the data against all of it" in text
    assert "| CAPS | 0.1 | 0.05 | 9 | – | 2 | – |" in text  # clusters: mean over seeds
    assert (docs.parent / "scale_val_sr.png").stat().st_size > 0
    on_disk = json.loads((results / "scale" / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(scale_summary(results)))
    # the same cells give the same files, byte for byte
    before = {
        p: p.read_bytes() for p in [*docs.parent.iterdir(), results / "scale" / "summary.json"]
    }
    write_report(results, "bench", docs, write_scale(results, docs))
    assert {p: p.read_bytes() for p in before} == before
    assert write_scale(tmp_path / "none", docs) == []  # no offline size: no section
