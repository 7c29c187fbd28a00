"""The report's tables: paired comparisons with uniform, perception, quantiser, capture, sizing curves."""

from __future__ import annotations

import numpy as np
import pytest

from caps_rl.experiments.report import summarize


def _cell(variant: str, seed: int, successes, perception: str = "privileged") -> dict:
    rows = [
        {
            "family": "cruise" if i % 2 else "merge",
            "seed": 1000 + i,
            "status": "ok",
            "success": bool(s),
            "ds": float(s),
            "rc": 1.0,
        }
        for i, s in enumerate(successes)
    ]
    return {
        "cell": {"variant": variant, "seed": seed, "perception": perception},
        "evals": {"val": {"scenarios": rows}},
    }


def test_paired_difference_is_exact_and_tighter_than_two_intervals():
    rng = np.random.default_rng(0)
    cells = []
    for seed in range(3):
        hard = rng.random(60) < 0.5  # scenario difficulty, shared by both samplers of a seed
        base = ~hard
        better = base.copy()
        better[np.flatnonzero(hard)[:6]] = True  # 6 more successes out of 60 = +10 points
        cells += [_cell("uniform", seed, base), _cell("caps", seed, better)]
    s = summarize(cells, "val")["samplers"]
    mean, lo, hi = s["caps"]["sr_vs_uniform"]
    assert mean == pytest.approx(10.0)
    assert 0.0 < lo < mean < hi  # every seed gains: the paired interval excludes 0
    unpaired = (s["caps"]["sr"][2] - s["caps"]["sr"][1]) + (
        s["uniform"]["sr"][2] - s["uniform"]["sr"][1]
    )
    assert hi - lo < unpaired / 2
    assert "sr_vs_uniform" not in s["uniform"]


def test_paired_difference_needs_a_common_seed_and_matches_perception():
    cells = [
        _cell("uniform", 0, [1, 0, 1, 0]),
        _cell("caps", 1, [1, 1, 1, 1]),  # no seed in common with uniform
        _cell("uniform", 0, [0, 0, 0, 0], perception="noisy"),
        _cell("caps", 0, [1, 1, 0, 0], perception="noisy"),
    ]
    s = summarize(cells, "val")["samplers"]
    assert s["caps"]["sr_vs_uniform"] is None
    assert s["caps_noisy"]["sr_vs_uniform_noisy"][0] == pytest.approx(50.0)
    assert "sr_vs_uniform" not in s["caps_noisy"]


def _with_eval(cell: dict, suite: str, history: dict | None = None) -> dict:
    cell["evals"] = {suite: cell["evals"]["val"]}
    if history is not None:
        cell["history"] = [history]
    return cell


def test_perception_table_puts_the_noisy_row_beside_the_privileged_one():
    from caps_rl.experiments.report import perception_table

    cells = [
        _with_eval(_cell("uniform", 0, [1, 1, 1, 1]), "bench220"),
        _with_eval(_cell("uniform", 0, [1, 0, 1, 0], perception="noisy"), "bench220"),
        _with_eval(_cell("caps", 0, [1, 1, 0, 0], perception="noisy"), "bench220"),
    ]
    table = perception_table(summarize(cells, "bench220"))
    uniform, caps = table.splitlines()[2:]
    cols = [c.strip() for c in uniform.split("|")[1:-1]]
    assert cols[1] == "1 / 1"
    assert cols[4].startswith("100.0") and cols[5].startswith("50.0")  # SR privileged, noisy
    cols = [c.strip() for c in caps.split("|")[1:-1]]
    assert cols[1] == "– / 1" and cols[4] == "–" and cols[5].startswith("50.0")
    assert cols[7].startswith("0.0")  # paired with uniform under the same noise: 50 - 50


def test_capture_table_pairs_selective_with_plain_and_reads_the_common_labeller(tmp_path):
    import json

    from caps_rl.experiments.report import capture_table, load_composition, quantizer_table

    hist = {"clusters_used": 10, "stage1_perplexity": 7.5, "buffer_cluster_entropy": 2.0}
    cells = [
        _cell("uniform_cap3k", 0, [1, 0, 0, 0]),
        _cell("uniform_cap3k_selective", 0, [1, 1, 1, 0]),
        _with_eval(_cell("caps_fsq", 0, [1, 1, 0, 0]), "val", hist),
    ]
    folder = tmp_path / "bench" / "composition"
    folder.mkdir(parents=True)
    rows = [
        {
            "run_dir": "/x/uniform_cap3k_seed0",
            "samples": 3000,
            "capacity": 3000,
            "rare_share": 0.1,
            "critical_share": 0.2,
            "cluster_entropy": 3.0,
        },
        {
            "run_dir": "/x/uniform_cap3k_selective_seed0",
            "samples": 3000,
            "capacity": 3000,
            "rare_share": 0.3,
            "critical_share": 0.25,
            "cluster_entropy": 3.5,
        },
    ]
    (folder / "cap3k.json").write_text(json.dumps(rows))
    comp = load_composition(tmp_path, "bench")
    assert set(comp) == {"uniform_cap3k_seed0", "uniform_cap3k_selective_seed0"}
    val = summarize(cells, "val")
    lines = capture_table(val, cells, comp).splitlines()[2:]
    plain = [c.strip() for c in lines[0].split("|")[1:-1]]
    selective = [c.strip() for c in lines[2].split("|")[1:-1]]
    assert plain[3:7] == ["3000 / 3000", "0.1", "0.2", "3"]
    assert plain[-1] == "–"  # a plain row has nothing to pair with
    assert selective[4] == "0.3" and selective[6] == "3.5"
    assert selective[-1].startswith("50.0")  # 3 of 4 against 1 of 4, same scenarios
    assert [c.strip() for c in lines[1].split("|")[1:-1]][2] == "–"  # caps_cap3k: no cell
    fsq = [c.strip() for c in quantizer_table(val, cells).splitlines()[3].split("|")[1:-1]]
    assert fsq[:3] == ["caps_fsq", "fsq", "1"] and fsq[-3:] == ["10", "7.5", "2"]


def test_sizing_curves_become_draws_against_mean_sr(tmp_path):
    import json

    from caps_rl.experiments.report import load_sizing_curves

    ev = lambda sr: {"overall": {"sr": sr}}  # noqa: E731
    doc = {
        "draws_per_round": 100,
        "runs": {"caps_s0": {"0": ev(50.0), "2": ev(70.0)}, "caps_s1": {"0": ev(60.0)}},
    }
    (tmp_path / "sizing").mkdir()
    (tmp_path / "sizing" / "val_curve_seed0.json").write_text(json.dumps(doc))
    curves = load_sizing_curves(tmp_path)
    assert curves == {"caps": {100: [50.0, 60.0], 300: [70.0]}}
    assert load_sizing_curves(tmp_path / "missing") == {}


def test_offline_learning_curve_plateau_is_the_first_point_no_later_point_beats():
    """Val SR after 100, 200, 400 steps (snapshots) and 800 (the final planner): a clear rise
    from 100 to 200, then flat within noise; the plateau is 200 steps, at batch 4 800 draws."""
    from caps_rl.experiments.report import curve_table, summarize_curve

    rng = np.random.default_rng(1)
    cells = []
    for seed in range(3):
        base = rng.random(80) < 0.4
        rises = base | (rng.random(80) < 0.6)  # about +35 points
        flat = [rises.copy() for _ in range(3)]
        for f in flat:  # two scenarios flip either way: noise, no trend
            i, j = rng.choice(80, 2, replace=False)
            f[i], f[j] = not f[i], not f[j]
        snaps = {100: base, 200: rises, 400: flat[0]}
        cell = _cell("uniform", seed, flat[1])
        cell["config"] = {"stage2": {"steps": 800, "batch_size": 4}}
        cell["curve"] = {
            str(n): _cell("uniform", seed, s)["evals"]["val"] for n, s in snaps.items()
        }
        cells.append(cell)
    cells.append(_cell("caps", 0, [1, 0]))  # no curve: not in it
    curve = summarize_curve(cells)
    points = curve["samplers"]["uniform"]
    assert [p["steps"] for p in points] == [100, 200, 400, 800]
    assert [p["draws"] for p in points] == [400, 800, 1600, 3200]
    assert points[1]["sr"][0] > points[0]["sr"][2]  # the rise is beyond the first CI
    assert curve["plateau"] == {"uniform": 800} and curve["plateau_reached"] == {"uniform": True}
    assert curve["budget_draws"] == 800 and set(curve["samplers"]) == {"uniform"}
    assert curve_table(curve).splitlines()[-1] == (
        "| Uniform (no clustering) | 3 | 38.8 [30.0, 47.5] | 78.3 [72.9, 83.8] "
        "| 79.2 [72.1, 85.4] | 77.5 [72.1, 82.9] | 800 |"
    )
    # a curve still rising at its last point: the plateau is that point, marked as not reached
    for c in cells[:3]:
        c["evals"]["val"] = _cell("uniform", 0, [True] * 80)["evals"]["val"]
    rising = summarize_curve(cells)
    assert rising["plateau"] == {"uniform": 3200} and not rising["plateau_reached"]["uniform"]
    assert summarize_curve(cells[3:]) is None


def test_offline_learning_curve_pairs_each_point_with_uniform():
    """caps succeeds in 8 more of 80 scenarios than uniform at every point of every seed: its
    paired difference is +10 points there, with a CI above 0; uniform has none."""
    from caps_rl.experiments.report import curve_table, summarize_curve

    rng = np.random.default_rng(2)
    cells = []
    for seed in range(2):
        uniform = {n: rng.random(80) < 0.5 for n in (100, 200, 400)}
        caps = {n: u.copy() for n, u in uniform.items()}
        for u in caps.values():
            u[np.flatnonzero(~u)[:8]] = True
        for variant, pts in (("uniform", uniform), ("caps", caps)):
            cell = _cell(variant, seed, pts[400])
            cell["config"] = {"stage2": {"steps": 400, "batch_size": 4}}
            cell["curve"] = {
                str(n): _cell(variant, seed, pts[n])["evals"]["val"] for n in (100, 200)
            }
            cells.append(cell)
    curve = summarize_curve(cells)
    for p in curve["samplers"]["caps"]:
        mean, lo, hi = p["sr_vs_uniform"]
        assert mean == pytest.approx(10.0) and 0.0 < lo <= mean <= hi
    assert all("sr_vs_uniform" not in p for p in curve["samplers"]["uniform"])
    rows = curve_table(curve).splitlines()
    assert rows[3].startswith("| CAPS - uniform, paired | 2 | 10.0 [")
