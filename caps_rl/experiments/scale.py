"""The data-scale study: the offline presets of every dataset size side by side.

Each ``offline_<episodes>`` preset is a grid of offline cells on the first ``<episodes>`` episodes
of one fixed dataset (the ladder's rungs are its prefixes), every cell at its size's draw budget.
This module reads their committed cell JSONs and writes ``results/scale/summary.json``: per size,
the dataset's figures and each sampler's val SR, rare-family SR and paired SR difference to uniform,
each ``[mean, lo, hi]`` over seeds and scenarios. The continual report (docs/results.md) carries the
curve, and Tables I and II of the largest size that has bench220 cells (the paper's regime).
Everything is a pure function of the cell files, as in ``caps_rl.experiments.report``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path

from caps_rl.experiments.report import (
    EXPERT_ROW,
    LABELS,
    SUMMARY_FILE,
    TABLE1,
    cells_ci,
    fmt_ci,
    json_text,
    load_cells,
    md_table,
    paired_ci,
    save_figure,
    summarize,
    table1,
    table2,
)
from caps_rl.sim.scenarios import RARE_FAMILIES

SCALE_DIR = "scale"  # results/scale/summary.json
SCALE_PRESET = re.compile(r"offline_(\d+)")  # a size's grid preset: offline_<episodes>
HOST_PRESET = "bench"  # whose report (docs/results.md) carries the study
# plotted; others only tabulated. caps_expert: the stage I design results/clusters/ chose
CURVE_ROWS = ("uniform", "caps", "caps_expert", "caps_oracle", "caps_deferred")
# Table I at the largest size: the paper's rows, then the chosen stage I design's, the oracle's and
# the deferred re-weighting's
SCALE_TABLE1 = (*TABLE1, "caps_expert", "caps_oracle", "caps_deferred")
DAGGER_ROWS = ("uniform", "caps")  # DAgger against behaviour cloning: these samplers
# data efficiency: these samplers on a quarter of the largest size against uniform on all of it
EFFICIENCY_ROWS = ("caps", "caps_expert", "uniform")
PAIRED_SUITES = ("val", "bench220")  # the suites of the paired rows: data efficiency, DAgger - BC
SUITE = "val"  # the curve is measured on val; Tables I and II at scale on bench220


def size_presets(results_dir: str | Path) -> dict[int, str]:
    """``{episodes: preset}`` of the committed offline size presets, smallest first."""
    folder = Path(results_dir)
    found = {}
    for p in sorted(folder.iterdir()) if folder.is_dir() else []:
        m = SCALE_PRESET.fullmatch(p.name)
        if m and p.is_dir():
            found[int(m.group(1))] = p.name
    return dict(sorted(found.items()))


def _dataset(cells: Sequence[Mapping], preset: str) -> dict:
    """The one dataset every cell of a size trained on (ValueError if they differ)."""
    seen = {
        (c["dataset"]["name"], c["dataset"]["episodes"], c["dataset"]["samples"]) for c in cells
    }
    if len(seen) != 1:
        raise ValueError(f"results/{preset}: cells of several datasets: {sorted(seen)}")
    d = cells[0]["dataset"]
    return {
        "name": d["name"],
        "episodes": d["episodes"],
        "samples": d["samples"],
        "rare_episodes": dict(d["rare_episodes"]),
    }


def _draws(cells: Sequence[Mapping], preset: str) -> int:
    """The stage II draws of every cell of a size (the size's budget; ValueError if they differ)."""
    draws = {c["config"]["stage2"]["steps"] * c["config"]["stage2"]["batch_size"] for c in cells}
    if len(draws) != 1:
        raise ValueError(f"results/{preset}: cells of several draw budgets: {sorted(draws)}")
    return draws.pop()


def size_cells(results_dir: str | Path) -> dict[int, tuple[str, list[dict]]]:
    """``{episodes: (preset, its cells)}`` of every offline size, each read once."""
    return {e: (p, load_cells(results_dir, p)) for e, p in size_presets(results_dir).items()}


def scale_summary(results_dir: str | Path, loaded: Mapping | None = None) -> dict:
    """``{"suite", "ci", "sizes": {"<episodes>": {"preset", "samples", "rare_episodes", "draws",
    "samplers": {name: {"seeds", "sr", "rare_sr", "sr_vs_uniform"}}}}, "dagger": ...,
    "efficiency": ...}`` on val (the efficiency also on bench220);
    ``loaded``: ``size_cells(results_dir)`` if already read."""
    loaded = size_cells(results_dir) if loaded is None else loaded
    sizes: dict[str, dict] = {}
    ci = None
    for episodes, (preset, all_cells) in loaded.items():
        # the cells trained on the size's dataset: the expert's (Table I's reference row, which
        # plans on the truth) trained on none
        cells = [
            c
            for c in all_cells
            if SUITE in c.get("evals", {}) and c["cell"]["variant"] != EXPERT_ROW
        ]
        if not cells:
            continue
        s = summarize(cells, SUITE)
        ci = s["ci"]
        d = _dataset(cells, preset)
        sizes[str(episodes)] = {
            "preset": preset,
            "dataset": d["name"],
            "samples": d["samples"],
            "rare_episodes": d["rare_episodes"],
            "draws": _draws(cells, preset),
            "samplers": {
                name: {k: e.get(k) for k in ("seeds", "sr", "rare_sr", "sr_vs_uniform")}
                for name, e in s["samplers"].items()
            },
        }
    return {
        "suite": SUITE,
        "ci": ci,
        "sizes": sizes,
        "dagger": dagger_summary(results_dir, loaded),
        "efficiency": efficiency_summary(loaded),
    }


def _by_seed(cells: Sequence[Mapping], name: str, suite: str) -> dict[int, Mapping]:
    """seed -> the privileged-perception cell of sampler ``name`` evaluated on ``suite``: one
    side of a paired row (data efficiency, DAgger - BC)."""
    return {
        c["cell"]["seed"]: c
        for c in cells
        if c["cell"]["variant"] == name
        and c["cell"].get("perception", "privileged") == "privileged"
        and suite in c.get("evals", {})
    }


def efficiency_summary(loaded: Mapping) -> dict:
    """Data efficiency, the paper's title claim: each sampler of ``EFFICIENCY_ROWS`` trained on a
    quarter of the largest size's episodes against uniform trained on all of them, on each suite
    both were evaluated on, paired by seed and scenario (uniform's own row at the quarter says how
    much of a gap is the data's rather than the sampler's). ``{"largest", "quarter", "suites":
    {suite: {name: {"seeds", "sr", "rare_sr", "uniform_sr", "uniform_rare_sr", "vs_uniform"}}}}``;
    ``{}`` when the ladder has no size a quarter of the largest, or no pair of cells."""
    if not loaded:
        return {}
    largest = max(loaded)
    quarter = largest // 4
    if largest % 4 or quarter not in loaded:
        return {}

    def rare(row: Mapping) -> bool:
        return row["family"] in RARE_FAMILIES

    suites: dict[str, dict] = {}
    for suite in PAIRED_SUITES:
        base = _by_seed(loaded[largest][1], "uniform", suite)
        rows = {}
        for name in EFFICIENCY_ROWS:
            small = _by_seed(loaded[quarter][1], name, suite)
            seeds = sorted(set(small) & set(base))  # paired: the seeds both sizes have
            if not seeds:
                continue
            a, b = [small[k] for k in seeds], [base[k] for k in seeds]
            rows[name] = {
                "seeds": seeds,
                "sr": cells_ci(a, suite, "sr"),
                "rare_sr": cells_ci(a, suite, "sr", rare),
                "uniform_sr": cells_ci(b, suite, "sr"),
                "uniform_rare_sr": cells_ci(b, suite, "sr", rare),
                "vs_uniform": paired_ci(a, b, suite, "sr"),
            }
        if rows:
            suites[suite] = rows
    return {"largest": largest, "quarter": quarter, "suites": suites} if suites else {}


def efficiency_table(efficiency: Mapping) -> str:
    """One row per (suite, sampler): its SR on a quarter of the data against uniform's on all."""
    q, n = efficiency["quarter"], efficiency["largest"]
    head = [
        "suite",
        f"sampler at {q:,} episodes",
        "seeds",
        "SR % / rare SR %",
        f"uniform at {n:,} episodes: SR % / rare SR %",
        "difference, paired",
    ]
    rows = [
        [
            suite,
            LABELS.get(name, name),
            str(len(r["seeds"])),
            f"{fmt_ci(r['sr'])} / {fmt_ci(r['rare_sr'])}",
            f"{fmt_ci(r['uniform_sr'])} / {fmt_ci(r['uniform_rare_sr'])}",
            fmt_ci(r["vs_uniform"]),
        ]
        for suite, by_name in efficiency["suites"].items()
        for name, r in by_name.items()
    ]
    return md_table(head, rows)


def _episodes_collected(cell: Mapping) -> int | None:
    """The episodes a continual cell collected (rounds x episodes per round); None offline."""
    cfg = cell.get("config") or {}
    if cell.get("dataset") or "rounds" not in cfg:
        return None
    return int(cfg["rounds"]) * int(cfg["collect"]["episodes_per_round"])


def dagger_summary(results_dir: str | Path, loaded: Mapping | None = None) -> dict:
    """DAgger against behaviour cloning at equal labels: every continual preset whose cells
    collected as many episodes (every visited state expert-labelled) as an offline size holds,
    beside that size. ``{"<episodes>": {"continual": preset, "offline": preset, "suites":
    {suite: {name: {"seeds", "dagger_samples", "bc_samples", "dagger_sr", "bc_sr",
    "dagger_vs_bc"}}}}}`` on val and on bench220 (``PAIRED_SUITES``) where both sides ran it;
    ``dagger_vs_bc`` paired by seed and scenario."""
    loaded = size_cells(results_dir) if loaded is None else loaded
    out: dict[str, dict] = {}
    folder = Path(results_dir)
    for preset_dir in sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []:
        if SCALE_PRESET.fullmatch(preset_dir.name):
            continue
        cells = [
            c
            for c in load_cells(results_dir, preset_dir.name)
            if isinstance(c.get("cell"), dict)  # cell JSONs only (not composition or designs)
            and SUITE in c.get("evals", {})
            and c["cell"].get("perception", "privileged") == "privileged"
            and c["cell"]["variant"] in DAGGER_ROWS
        ]
        for episodes in sorted({e for c in cells if (e := _episodes_collected(c))}):
            if episodes not in loaded:
                continue
            offline_preset, offline = loaded[episodes]
            suites = {
                suite: rows
                for suite in PAIRED_SUITES
                if (rows := _dagger_rows(cells, offline, episodes, suite))
            }
            if suites:
                out[str(episodes)] = {
                    "continual": preset_dir.name,
                    "offline": offline_preset,
                    "suites": suites,
                }
    return out


def _dagger_rows(cells: list, offline: list, episodes: int, suite: str) -> dict:
    """DAGGER_ROWS' rows on one suite: the seeds whose continual and offline cells both ran it."""
    rows = {}
    collected = [c for c in cells if _episodes_collected(c) == episodes]
    for name in DAGGER_ROWS:
        bc, dagger = _by_seed(offline, name, suite), _by_seed(collected, name, suite)
        seeds = sorted(set(bc) & set(dagger))  # paired: the seeds both have
        if not seeds:
            continue
        dagger_cells, bc_cells = [dagger[k] for k in seeds], [bc[k] for k in seeds]
        rows[name] = {
            "seeds": seeds,
            "dagger_samples": round(
                sum(c["history"][-1]["buffer"] for c in dagger_cells) / len(seeds)
            ),
            "bc_samples": bc_cells[0]["dataset"]["samples"],
            "dagger_sr": cells_ci(dagger_cells, suite, "sr"),
            "bc_sr": cells_ci(bc_cells, suite, "sr"),
            "dagger_vs_bc": paired_ci(dagger_cells, bc_cells, suite, "sr"),
        }
    return rows


def dagger_table(dagger: Mapping) -> str:
    """One row per (size, suite, sampler): the continual and the offline cell's labels and SR."""
    head = [
        "episodes",
        "suite",
        "sampler",
        "seeds",
        "DAgger (continual): samples / SR %",
        "BC (offline): samples / SR %",
        "DAgger - BC, paired",
    ]
    rows = [
        [
            f"{int(e):,}",
            suite,
            LABELS.get(name, name),
            str(len(r["seeds"])),
            f"`{d['continual']}`: {r['dagger_samples']:,} / {fmt_ci(r['dagger_sr'])}",
            f"`{d['offline']}`: {r['bc_samples']:,} / {fmt_ci(r['bc_sr'])}",
            fmt_ci(r["dagger_vs_bc"]),
        ]
        for e, d in dagger.items()
        for suite, by_name in d["suites"].items()
        for name, r in by_name.items()
    ]
    return md_table(head, rows)


def _order(names: set[str]) -> list[str]:
    return [v for v in CURVE_ROWS if v in names] + sorted(names - set(CURVE_ROWS))


def scale_table(summary: Mapping) -> str:
    """One row per sampler and figure (SR, rare SR, SR - uniform), one column per size."""
    sizes = summary["sizes"]
    head = ["sampler", "figure"] + [
        f"{int(e):,} ep. / {s['samples']:,} samples / {s['draws']:,} draws"
        for e, s in sizes.items()
    ]
    rare = [
        "rare episodes: " + " / ".join(f.replace("_", " ") for f in RARE_FAMILIES),
        "",
        *(
            " / ".join(str(s["rare_episodes"].get(f, 0)) for f in RARE_FAMILIES)
            for s in sizes.values()
        ),
    ]
    rows = [rare]
    names = {n for s in sizes.values() for n in s["samplers"]}
    for name in _order(names):
        for key, words in (
            ("sr", "SR %"),
            ("rare_sr", "rare SR %"),
            ("sr_vs_uniform", "SR - uniform"),
        ):
            if key == "sr_vs_uniform" and name == "uniform":
                continue
            cols = []
            for s in sizes.values():
                e = s["samplers"].get(name)
                cols.append("–" if e is None else f"{fmt_ci(e.get(key))} ({len(e['seeds'])})")
            rows.append([LABELS.get(name, name), words, *cols])
    return md_table(head, rows)


def plot_scale(summary: Mapping, path: Path) -> None:
    """Val SR and rare-family SR against dataset samples (log axis), with their CIs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = summary["sizes"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    names = {n for s in sizes.values() for n in s["samplers"]}
    for ax, key, title in zip(
        axes, ("sr", "rare_sr"), ("all of val", "rare families"), strict=True
    ):
        for name in [n for n in _order(names) if n in CURVE_ROWS]:
            pts = [
                (s["samples"], s["samplers"][name][key])
                for s in sizes.values()
                if name in s["samplers"] and s["samplers"][name].get(key)
            ]
            if not pts:
                continue
            xs = [p[0] for p in pts]
            (line,) = ax.plot(xs, [p[1][0] for p in pts], marker="o", label=LABELS.get(name, name))
            ax.fill_between(
                xs,
                [p[1][1] for p in pts],
                [p[1][2] for p in pts],
                color=line.get_color(),
                alpha=0.15,
            )
        ax.set_xscale("log")
        ticks = [s["samples"] for s in sizes.values()]
        ax.set_xticks(ticks, [f"{t / 1000:.0f}k" for t in ticks])
        ax.minorticks_off()
        ax.set_xlabel("dataset samples")
        ax.set_title(f"SR % on val, {title}")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    axes[0].set_ylabel("SR %")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


DRAWN_COLUMNS = (  # (history[0] key or clusters key, header)
    ("draw_rare_share", "rare-family share of draws"),
    ("draw_critical_share", "critical share of draws"),
    ("clusters/codes_used", "clusters used"),
    ("clusters/buffer_perplexity", "cluster perplexity"),
    ("clusters/alpha_0.5/rare_lift", "rare lift at alpha 0.5"),
    ("clusters/alpha_0.5/critical_lift", "critical lift at alpha 0.5"),
)


def drawn_at_size(cells: Sequence[Mapping]) -> str:
    """Per sampler of one size (mean over seeds): what stage II drew, and what its clusters offer
    (the lift: the share of rare-family or critical samples CAPS at alpha 0.5 would draw over
    clusters, divided by the dataset's own share; 1 = no leverage)."""
    groups: dict[str, list[Mapping]] = {}
    for c in cells:
        if c.get("history"):
            groups.setdefault(c["cell"]["variant"], []).append(c["history"][0])

    def mean(key: str, recs) -> str:
        head, _, rest = key.partition("/")
        vals = [(r.get(head) or {}).get(rest) if rest else r.get(head) for r in recs]
        vals = [v for v in vals if v is not None]
        return "–" if not vals else f"{float(sum(vals) / len(vals)):.3g}"

    rows = [
        [LABELS.get(v, v), *(mean(k, recs) for k, _ in DRAWN_COLUMNS)]
        for v, recs in ((v, groups[v]) for v in _order(set(groups)))
    ]
    return md_table(["sampler", *(h for _, h in DRAWN_COLUMNS)], rows)


def _largest_bench(loaded: Mapping) -> tuple[str, list[dict]] | None:
    """The largest size whose cells were evaluated on bench220: its preset and cells."""
    for preset, all_cells in reversed(loaded.values()):
        cells = [c for c in all_cells if "bench220" in c.get("evals", {})]
        if cells:
            return preset, cells
    return None


def write_scale(results_dir: str | Path, docs: str | Path) -> list[str]:
    """Write results/scale/summary.json and the curve's PNG beside ``docs``; return the markdown
    section of the host report (empty without any offline size)."""
    loaded = size_cells(results_dir)
    summary = scale_summary(results_dir, loaded)
    if not summary["sizes"]:
        return []
    out = Path(results_dir) / SCALE_DIR / SUMMARY_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json_text(summary))
    png = Path(docs).with_name("scale_val_sr.png")
    plot_scale(summary, png)
    lines = [
        "## The paper's regime: fixed datasets of growing size (data-scale curve, val)",
        "",
        "Offline cells (`configs/preset/offline_<episodes>.yaml`): stage I once and stage II once "
        "on the first n episodes of one fixed expert-driven `train_mix` dataset, every sampler of "
        "a size at that size's stage II draws (sized by its val learning curve). Val SR, "
        "rare-family SR and the paired SR difference to uniform, each with its CI; `(n)`: n seeds."
        " Written to `results/scale/summary.json` with the rest of this report.",
        "",
        scale_table(summary),
        "",
        f"![val SR against dataset size]({png.name})",
        "",
    ]
    for episodes, (preset, all_cells) in loaded.items():
        cells = [c for c in all_cells if c.get("history")]
        if cells and str(episodes) in summary["sizes"]:
            lines += [
                f"What stage II drew at {episodes:,} episodes (`{preset}`):",
                "",
                drawn_at_size(cells),
                "",
            ]
    if summary["dagger"]:
        lines += [
            "### DAgger against behaviour cloning at equal labels",
            "",
            "A continual preset's cells (the learner drives, mixed with the expert, and every "
            "visited state is expert-labelled) beside the offline size that holds as many "
            "expert-driven episodes; each at its own sized stage II budget, the same seeds, "
            "paired by seed and scenario.",
            "",
            dagger_table(summary["dagger"]),
            "",
        ]
    if summary["efficiency"]:
        lines += [
            "### Data efficiency: a quarter of the data against all of it",
            "",
            "The paper's title claim: a sampler trained on a quarter of the largest dataset's "
            "episodes (a prefix of it) against uniform trained on all of them, paired by seed and "
            "scenario; uniform's own row at the quarter says how much of a gap the data alone "
            "makes.",
            "",
            efficiency_table(summary["efficiency"]),
            "",
        ]
    largest = _largest_bench(loaded)
    if largest is not None:
        preset, cells = largest
        bench = summarize(cells, "bench220")
        lines += [
            f"### Table I in the paper's regime: `{preset}` on bench220",
            "",
            table1(bench, SCALE_TABLE1),
            "",
            f"### Table II in the paper's regime: `{preset}` on bench220",
            "",
            table2(bench),
            "",
        ]
    return lines
