"""`docs/results.md` and `results/<preset>/summary.json` from the committed cell JSONs.

Everything here is a pure function of the cell files: the same files give the same document, byte
for byte (fixed bootstrap seed, fixed number formats, sorted keys, PNGs without timestamps).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np

from caps_rl.experiments.stats import BOOT_SEED, CI_LEVEL, N_BOOT, hierarchical_bootstrap
from caps_rl.sim.scenarios import FAMILIES, RARE_FAMILIES

SUMMARY_FILE = "summary.json"
TABLE1 = ("expert", "uniform", "endpoint", "anchor", "per", "caps")
TABLE2 = ("caps", "caps_no_agents", "caps_no_agents_map")
PERCEPTION_ROWS = ("uniform", "caps")  # trained and evaluated under `perception=noisy`
QUANTIZER_ROWS = {"caps": "vq", "caps_fsq": "fsq"}  # the same CAPS, VQ or FSQ stage I
# selective capture: (sampler, capture) at one buffer size; each selective row is paired with its plain row
CAPTURE_ROWS = {
    "uniform_cap3k": ("uniform", "plain", None),
    "caps_cap3k": ("caps", "plain", None),
    "uniform_cap3k_selective": ("uniform", "selective", "uniform_cap3k"),
    "caps_cap3k_selective": ("caps", "selective", "caps_cap3k"),
}
# variants with a table of their own, kept out of the val settings table
OWN_TABLE_ROWS = (set(QUANTIZER_ROWS) - {"caps"}) | set(CAPTURE_ROWS)
COMPOSITION_DIR = (
    "composition"  # results/<preset>/composition/*.json: scripts/buffer_composition.py
)
# the paper's own figures (privileged input, Bench2Drive's 220 short scenarios in CARLA): theirs,
# printed beside ours for reference, never mixed into our statistics
PAPER_TABLE1 = {  # (DS, SR %): the paper's Tables I and III
    "expert": (82.37, 84.29),
    "uniform": (62.26, 54.16),
    "endpoint": (59.63, 48.23),
    "anchor": (62.60, 51.83),
    "per": (61.18, 50.26),
    "caps": (68.91, 56.97),
}
PAPER_TABLE2 = {  # (completion time s, RC %, SR %, DS): the paper's Table II
    "uniform": (71.4, 92.3, 48.2, 59.5),
    "caps_no_agents": (69.3, 90.1, 51.8, 66.6),
    "caps_no_agents_map": (74.4, 89.8, 49.7, 63.8),
    "caps": (50.0, 97.3, 52.9, 66.7),
}
LABELS = {
    "expert": "Expert (privileged rule-based)",
    "uniform": "Uniform (no clustering)",
    "endpoint": "End-point k-means",
    "anchor": "Anchor k-means",
    "per": "PER (imitation loss)",
    "caps": "CAPS",
    "caps_no_agents": "CAPS, no agent context",
    "caps_no_agents_map": "CAPS, no agent / map context",
    # the data-scale study's two more rows (caps_rl/experiments/scale.py)
    "caps_oracle": "CAPS, oracle clusters (family x critical)",
    "caps_deferred": "CAPS, deferred (uniform first half)",
    "caps_expert": "CAPS, stage I on the expert's plan",  # the stage I design the clusters chose
}
METRICS = ("sr", "ds", "rc", "collision", "timeout", "completion_time_s", "min_ttc_s")
EXPERT_ROW = "expert"  # rule-based: no paired comparison with a learned baseline


# ----------------------------------------------------------------------------- cells


def load_cells(results_dir: str | Path, preset: str) -> list[dict]:
    """Every cell JSON of a preset, in file-name order (the summary file aside)."""
    folder = Path(results_dir) / preset
    if not folder.is_dir():
        return []
    files = sorted(p for p in folder.glob("*.json") if p.name != SUMMARY_FILE)
    return [json.loads(p.read_text()) for p in files]


def row_value(row: Mapping, metric: str) -> float:
    """One scenario's value of a metric (percent for rates; NaN where it has none). A scenario
    that errored counts as a failure with no route completed."""
    ok = row.get("status", "ok") == "ok"
    if metric == "sr":
        return 100.0 * bool(ok and row.get("success"))
    if metric == "ds":
        return 100.0 * float(row.get("ds") or 0.0) if ok else 0.0
    if metric == "rc":
        return 100.0 * float(row.get("rc") or 0.0) if ok else 0.0
    if metric == "collision":
        hits = int(row.get("vehicle_collisions") or 0) + int(row.get("static_collisions") or 0)
        return 100.0 * (ok and hits > 0)
    if metric == "timeout":
        return 100.0 * bool(ok and row.get("timeout"))
    if metric in ("completion_time_s", "min_ttc_s"):
        v = row.get(metric)
        return float(v) if ok and v is not None else float("nan")
    raise ValueError(f"unknown metric {metric!r}; valid: {', '.join(METRICS)}")


def variant_label(cell: Mapping) -> str:
    """A cell's row: its variant, with its perception appended unless privileged (``caps_noisy``),
    so cells of another perception never pool with the privileged rows of the same variant."""
    variant = cell["cell"]["variant"]
    perception = cell["cell"].get("perception", "privileged")
    return variant if perception == "privileged" else f"{variant}_{perception}"


def _by_variant(cells: Iterable[Mapping], suite: str) -> dict[str, list[Mapping]]:
    out: dict[str, list[Mapping]] = {}
    for c in cells:
        if suite in c.get("evals", {}):
            out.setdefault(variant_label(c), []).append(c)
    for v in out.values():
        v.sort(key=lambda c: c["cell"]["seed"])
    return out


def cells_ci(
    cells: Sequence[Mapping], suite: str, metric: str, keep=lambda row: True
) -> list[float]:
    per_seed = [
        np.array([row_value(r, metric) for r in c["evals"][suite]["scenarios"] if keep(r)])
        for c in cells
    ]
    ci = hierarchical_bootstrap(per_seed)
    return None if any(np.isnan(x) for x in ci) else [round(x, 4) for x in ci]


def paired_ci(
    cells: Sequence[Mapping], base: Sequence[Mapping], suite: str, metric: str
) -> list[float] | None:
    """``metric`` of ``cells`` minus that of ``base`` (mean, lo, hi), paired: per training seed
    both have, per scenario both ran (matched by family and scenario seed); the two-level bootstrap
    then resamples seeds and scenarios of the differences. Pairing removes the scenario-difficulty
    variance two independent intervals both carry, so a smaller gap is resolved. None without a
    common seed."""

    def by_scenario(cell: Mapping) -> dict:
        return {
            (r["family"], r["seed"]): row_value(r, metric)
            for r in cell["evals"][suite]["scenarios"]
        }

    base_by_seed = {c["cell"]["seed"]: by_scenario(c) for c in base}
    diffs = []
    for c in cells:
        b = base_by_seed.get(c["cell"]["seed"])
        if b is None:
            continue
        a = by_scenario(c)
        diffs.append(np.array([a[k] - b[k] for k in sorted(set(a) & set(b))]))
    if not diffs:
        return None
    ci = hierarchical_bootstrap(diffs)
    return None if any(np.isnan(x) for x in ci) else [round(x, 4) for x in ci]


def baseline_of(perception: str = "privileged") -> str:
    """The row a variant is compared with: uniform, under the same perception."""
    return "uniform" if perception == "privileged" else f"uniform_{perception}"


def summarize(cells: Iterable[Mapping], suite: str = "bench220") -> dict:
    """``{"samplers": {variant: {"seeds", "sr", "ds", "rc", "rare_sr", "families", ...}}}``: each
    figure ``[mean, lo, hi]`` in percent (times in s), lo/hi the 95 % CI over seeds and scenarios;
    ``sr_vs_uniform`` / ``ds_vs_uniform``: the paired difference to uniform (same perception)."""
    out: dict[str, dict] = {}
    cells = list(cells)
    groups = _by_variant(cells, suite)
    for variant, group in sorted(groups.items()):
        entry: dict = {"seeds": [c["cell"]["seed"] for c in group]}
        entry["scenarios"] = len(group[0]["evals"][suite]["scenarios"])
        for m in METRICS:
            entry[m] = cells_ci(group, suite, m)
        entry["rare_sr"] = cells_ci(group, suite, "sr", lambda r: r["family"] in RARE_FAMILIES)
        present = {r["family"] for r in group[0]["evals"][suite]["scenarios"]}
        entry["families"] = {
            f: {"sr": cells_ci(group, suite, "sr", lambda r, f=f: r["family"] == f)}
            for f in FAMILIES
            if f in present
        }
        out[variant] = entry
    for variant, group in groups.items():
        base = baseline_of(group[0]["cell"].get("perception", "privileged"))
        if variant != base and base in groups and variant != EXPERT_ROW:
            for m in ("sr", "ds"):
                out[variant][f"{m}_vs_{base}"] = paired_ci(group, groups[base], suite, m)
    out_summary = {
        "suite": suite,
        "ci": {"level": CI_LEVEL, "resamples": N_BOOT, "seed": BOOT_SEED},
        "samplers": out,
    }
    datasets = {
        (c["dataset"]["episodes"], c["dataset"]["samples"]) for c in cells if c.get("dataset")
    }
    if len(datasets) == 1:  # an offline preset: every cell trained on the same fixed dataset
        ((episodes, samples),) = datasets
        out_summary["dataset"] = {"episodes": episodes, "samples": samples}
    return out_summary


# ----------------------------------------------------------------------------- formatting


def fmt_ci(ci: Sequence[float] | None, digits: int = 1) -> str:
    if ci is None or any(np.isnan(x) for x in ci):
        return "–"
    m, lo, hi = ci
    return f"{m:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _seeds(entry: Mapping | None) -> str:
    return "–" if entry is None else str(len(entry["seeds"]))


def _metric_rows(s: Mapping, variants, keys, paper: Mapping, paper_fmt) -> list[list[str]]:
    """One row per variant: label, seeds, each metric's CI, the paper's figures (or a dash)."""
    return [
        [
            LABELS.get(v, v),
            _seeds(s.get(v)),
            *(fmt_ci(s.get(v) and s[v].get(k)) for k in keys),
            paper_fmt(paper[v]) if v in paper else "–",
        ]
        for v in variants
    ]


def table1(summary: Mapping, variants: Sequence[str] = TABLE1) -> str:
    """The paper's Table I (``variants``: its rows, the paper's by default) and per-family SR."""
    s = summary["samplers"]
    head = [
        "sampler",
        "seeds",
        "DS",
        "SR %",
        "RC %",
        "rare SR %",
        "SR - uniform (paired)",
        "paper DS / SR",
    ]
    rows = _metric_rows(
        s,
        variants,
        ("ds", "sr", "rc", "rare_sr", "sr_vs_uniform"),
        PAPER_TABLE1,
        lambda p: f"{p[0]:.2f} / {p[1]:.2f}",
    )
    fam_head = ["sampler", *FAMILIES]
    fam_rows = [
        [
            LABELS.get(v, v),
            *(
                fmt_ci(s[v]["families"].get(f, {}).get("sr"), 0) if v in s else "–"
                for f in FAMILIES
            ),
        ]
        for v in variants
    ]
    return (
        md_table(head, rows) + "\n\nPer-family success rate (%):\n\n" + md_table(fam_head, fam_rows)
    )


def table2(summary: Mapping) -> str:
    head = [
        "model",
        "seeds",
        "completion time s",
        "RC %",
        "SR %",
        "DS",
        "paper time / RC / SR / DS",
    ]
    rows = _metric_rows(
        summary["samplers"],
        TABLE2,
        ("completion_time_s", "rc", "sr", "ds"),
        PAPER_TABLE2,
        lambda p: " / ".join(f"{x:.1f}" for x in p),
    )
    return md_table(head, rows)


def table3(summary: Mapping) -> str:
    s = summary["samplers"]
    head = ["sampler", "completion time s", "collisions %", "timeouts %", "min TTC s"]
    order = [v for v in (*TABLE1, *TABLE2) if v in s]
    order = list(dict.fromkeys(order)) + sorted(v for v in s if v not in order)
    rows = [
        [
            LABELS.get(v, v),
            *(fmt_ci(s[v][k]) for k in ("completion_time_s", "collision", "timeout", "min_ttc_s")),
        ]
        for v in order
    ]
    return md_table(head, rows)


def settings_table(val_summary: Mapping) -> str:
    s = val_summary["samplers"]
    rows = [
        [
            v,
            _seeds(s[v]),
            fmt_ci(s[v]["sr"]),
            fmt_ci(s[v]["ds"]),
            fmt_ci(s[v]["rare_sr"]),
            fmt_ci(s[v]["timeout"]),
            fmt_ci(s[v].get("sr_vs_uniform")),
        ]
        for v in sorted(s)
        if (v.startswith("caps") or v.startswith("uniform")) and v not in OWN_TABLE_ROWS
    ]
    head = [
        "variant (val)",
        "seeds",
        "SR %",
        "DS",
        "rare SR %",
        "timeouts %",
        "SR - uniform (paired)",
    ]
    return md_table(head, rows)


def perception_table(summary: Mapping) -> str:
    """The paper's bracketed rows: each learned sampler under privileged and noisy perception."""
    s = summary["samplers"]
    rows = []
    for v in PERCEPTION_ROWS:
        noisy = f"{v}_noisy"
        rows.append(
            [
                LABELS.get(v, v),
                f"{_seeds(s.get(v))} / {_seeds(s.get(noisy))}",
                *(
                    fmt_ci(s.get(name) and s[name].get(k))
                    for k in ("ds", "sr")
                    for name in (v, noisy)
                ),
                fmt_ci(s.get(noisy) and s[noisy].get("rare_sr")),
                fmt_ci(s.get(noisy) and s[noisy].get("sr_vs_uniform_noisy")),
            ]
        )
    head = [
        "sampler",
        "seeds (privileged / noisy)",
        "DS privileged",
        "DS noisy",
        "SR % privileged",
        "SR % noisy",
        "rare SR % noisy",
        "SR - uniform, noisy (paired)",
    ]
    return md_table(head, rows)


def _last(cells: Sequence[Mapping], key: str) -> str:
    """Mean over seeds of a last-round history figure (a dash where no cell has it)."""
    vals = [c["history"][-1].get(key) for c in cells if c.get("history")]
    vals = [x for x in vals if x is not None]
    return "–" if not vals else f"{float(np.mean(vals)):.3g}"


def quantizer_table(val_summary: Mapping, cells: Iterable[Mapping]) -> str:
    """VQ against FSQ on val: the same CAPS setting, codes used and perplexity of the last round."""
    s, groups = val_summary["samplers"], _by_variant(cells, "val")
    rows = [
        [
            v,
            q,
            _seeds(s.get(v)),
            *(fmt_ci(s.get(v) and s[v].get(k)) for k in ("sr", "ds", "rare_sr", "sr_vs_uniform")),
            _last(groups.get(v, []), "clusters_used"),
            _last(groups.get(v, []), "stage1_perplexity"),
            _last(groups.get(v, []), "buffer_cluster_entropy"),
        ]
        for v, q in QUANTIZER_ROWS.items()
    ]
    head = [
        "variant (val)",
        "quantizer",
        "seeds",
        "SR %",
        "DS",
        "rare SR %",
        "SR - uniform (paired)",
        "codes used",
        "perplexity (stage I)",
        "buffer cluster entropy [nats]",
    ]
    return md_table(head, rows)


CLUSTERS_SUMMARY = Path("clusters") / "summary.json"  # results/clusters/summary.json


def load_designs(results_dir: str | Path) -> dict:
    """The offline scores of the stage I designs (`scripts/buffer_composition.py summary=`), {}."""
    path = Path(results_dir) / CLUSTERS_SUMMARY
    return json.loads(path.read_text()) if path.is_file() else {}


def _source_words(designs: Mapping) -> str:
    src = designs.get("source", {})
    if not src:
        return "finished buffers"
    return (
        f"{src['buffers']} disjoint buffers of {src['episodes_per_buffer']} episodes of the "
        f"`{src['dataset']}` dataset (buffer b fitted with seed b; preset `{src['preset']}`)"
    )


def designs_table(designs: Mapping, val_summary: Mapping, cells: Iterable[Mapping]) -> str:
    """Each stage I design: what its clusters give CAPS to act on (offline, means over the
    buffers) and, where it has val cells, its SR with the paired differences to today's caps and
    to uniform (the same training seeds and scenarios)."""
    s = val_summary["samplers"]
    groups = _by_variant(cells, "val")
    rows = []
    for name, d in designs.get("designs", {}).items():
        mark = " (chosen)" if name == designs.get("chosen") else ""
        vs_caps = (
            paired_ci(groups[name], groups["caps"], "val", "sr")
            if name in groups and "caps" in groups and name != "caps"
            else None
        )
        rows.append(
            [
                f"{name}{mark}",
                "yes" if d["privileged"] else "no",
                f"{d['codes_used']:.1f}",
                f"{d['buffer_perplexity']:.1f}",
                f"{d['critical_lift_alpha1']:.2f}x",
                f"{d['rare_lift_alpha1']:.2f}x",
                f"{100 * d['rare_in_rare_majority']:.1f}",
                f"{d['nmi_oracle']:.3f}",
                _seeds(s.get(name)),
                fmt_ci(s.get(name) and s[name]["sr"]),
                fmt_ci(vs_caps),
                fmt_ci(s.get(name) and s[name].get("sr_vs_uniform")),
            ]
        )
    head = [
        "design",
        "privileged",
        "codes used",
        "perplexity",
        "critical lift, alpha 1",
        "rare lift, alpha 1",
        "rare in rare-majority %",
        "NMI oracle",
        "val seeds",
        "val SR %",
        "SR - caps (paired)",
        "SR - uniform (paired)",
    ]
    return md_table(head, rows)


def load_composition(results_dir: str | Path, preset: str) -> dict[str, dict]:
    """`scripts/buffer_composition.py` rows under results/<preset>/composition/, by run name."""
    folder = Path(results_dir) / preset / COMPOSITION_DIR
    rows: dict[str, dict] = {}
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        for r in json.loads(path.read_text()):
            rows[Path(r["run_dir"]).name] = r
    return rows


def capture_table(val_summary: Mapping, cells: Iterable[Mapping], composition: Mapping) -> str:
    """Plain against selective capture at one buffer size, uniform or CAPS draws, on val: the
    buffer's rare-family share and cluster entropy (one common labeller, mean over seeds) and SR."""
    s, groups = val_summary["samplers"], _by_variant(cells, "val")
    rows = []
    for v, (sampler, capture, plain) in CAPTURE_ROWS.items():
        runs = (f"{v}_seed{c['cell']['seed']}" for c in groups.get(v, []))
        comp = [composition[r] for r in runs if r in composition]

        def mean(key: str, comp=comp, fmt: str = ".3g") -> str:
            vals = [r[key] for r in comp if r.get(key) is not None]
            return "–" if not vals else format(float(np.mean(vals)), fmt)

        paired = (
            paired_ci(groups[v], groups[plain], "val", "sr")
            if plain and v in groups and plain in groups
            else None
        )
        rows.append(
            [
                sampler,
                capture,
                _seeds(s.get(v)),
                f"{mean('samples', fmt='.0f')} / {mean('capacity', fmt='.0f')}",
                mean("rare_share"),
                mean("critical_share"),
                mean("cluster_entropy"),
                *(fmt_ci(s.get(v) and s[v].get(k)) for k in ("sr", "ds", "rare_sr")),
                fmt_ci(paired),
            ]
        )
    head = [
        "stage II draws",
        "capture",
        "seeds",
        "buffer samples / capacity",
        "rare-family share of the buffer",
        "critical share of the buffer",
        "buffer cluster entropy [nats], common labeller",
        "SR % (val)",
        "DS (val)",
        "rare SR % (val)",
        "SR - plain capture (paired)",
    ]
    return md_table(head, rows)


def drawn_table(cells: Iterable[Mapping]) -> str:
    """Per variant: what stage II drew (rare-family and critical-frame share of the draws, mean
    over rounds and seeds) and, for clustering samplers, the clusters of the last round."""
    groups: dict[str, list[Mapping]] = {}
    for c in cells:
        if c.get("history"):
            groups.setdefault(variant_label(c), []).append(c)

    def mean(key: str, group, last: bool = False) -> str:
        vals = []
        for c in group:
            hist = c["history"][-1:] if last else c["history"]
            vals += [h[key] for h in hist if h.get(key) is not None]
        return "–" if not vals else f"{float(np.mean(vals)):.3g}"

    rows = [
        [
            v,
            mean("draw_rare_share", g),
            mean("draw_critical_share", g),
            mean("clusters_used", g, last=True),
            mean("largest_cluster_share", g, last=True),
            mean("stage1_perplexity", g, last=True),
        ]
        for v, g in sorted(groups.items())
    ]
    head = [
        "variant",
        "rare-family share of draws",
        "critical share of draws",
        "clusters used (last round)",
        "largest cluster share",
        "codebook perplexity",
    ]
    return md_table(head, rows)


# ----------------------------------------------------------------------------- plots


def save_figure(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Software": None})  # no version or date: reproducible


def plot_family_sr(summary: Mapping, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = summary["samplers"]
    names = [v for v in (*TABLE1, *TABLE2, "caps_oracle", "caps_deferred") if v in s]
    names = list(dict.fromkeys(names))
    fig, ax = plt.subplots(figsize=(12, 4))
    width = 0.8 / max(len(names), 1)
    x = np.arange(len(FAMILIES))
    for i, v in enumerate(names):
        ci = np.array([s[v]["families"].get(f, {}).get("sr", [np.nan] * 3) for f in FAMILIES])
        ax.bar(
            x + i * width,
            ci[:, 0],
            width,
            label=LABELS.get(v, v),
            yerr=[ci[:, 0] - ci[:, 1], ci[:, 2] - ci[:, 0]],
            capsize=2,
        )
    ax.set_xticks(x + 0.4 - width / 2, FAMILIES, rotation=30, ha="right")
    ax.set_ylabel("success rate % (95 % CI)")
    ax.set_ylim(0, 105)
    if ax.get_legend_handles_labels()[0]:  # no cells of the suite: an empty plot, no legend
        ax.legend(fontsize=7, ncol=3)
    ax.set_title(f"{summary['suite']}: success rate per family")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


SIZING_DIR = "sizing"  # results/sizing/val_curve_*.json: the learning curves that sized a preset


def load_sizing_curves(results_dir: str | Path) -> dict[str, dict[int, list[float]]]:
    """``{variant: {stage II draws: [val SR per seed]}}`` from results/sizing/val_curve_*.json
    (runs named ``<variant>_s<seed>``, rounds evaluated on all of val after training)."""
    curves: dict[str, dict[int, list[float]]] = {}
    folder = Path(results_dir) / SIZING_DIR
    for path in sorted(folder.glob("val_curve_*.json")) if folder.is_dir() else []:
        doc = json.loads(path.read_text())
        for run, rounds in sorted(doc["runs"].items()):
            variant = re.sub(r"_s\d+$", "", run)
            for r, ev in rounds.items():
                draws = (int(r) + 1) * int(doc["draws_per_round"])
                curves.setdefault(variant, {}).setdefault(draws, []).append(ev["overall"]["sr"])
    return curves


def _curve_table(curves: Mapping) -> str:
    """The sizing curves as a table: SR % (mean over seeds) per variant at each number of draws."""
    draws = sorted({d for pts in curves.values() for d in pts})
    rows = [
        [v, str(max(len(x) for x in pts.values()))]
        + [f"{np.mean(pts[d]):.1f}" if d in pts else "–" for d in draws]
        for v, pts in sorted(curves.items())
    ]
    return md_table(["variant", "seeds", *(f"{d:,} draws" for d in draws)], rows) if rows else ""


def plot_learning_curve(
    cells: Iterable[Mapping],
    path: Path,
    sizing: Mapping | None = None,
    curve: Mapping | None = None,
) -> None:
    """Val SR against stage II draws, mean over seeds: the periodic evals of the cells, the
    sizing runs' curves (``load_sizing_curves``) and the offline cells' curves with their CIs
    (``summarize_curve``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves: dict[str, dict[int, list[float]]] = {
        v: {d: list(srs) for d, srs in pts.items()} for v, pts in (sizing or {}).items()
    }
    for c in cells:
        if not c.get("history") or not c.get("config"):
            continue
        per_round = c["config"]["stage2"]["steps"] * c["config"]["stage2"]["batch_size"]
        for h in c["history"]:
            if h.get("eval_sr") is not None:
                draws = (h["round"] + 1) * per_round
                curves.setdefault(variant_label(c), {}).setdefault(draws, []).append(h["eval_sr"])
    fig, ax = plt.subplots(figsize=(6, 4))
    for v, pts in sorted(curves.items()):
        xs = sorted(pts)
        ax.plot(xs, [float(np.mean(pts[x])) for x in xs], marker="o", label=LABELS.get(v, v))
    for v, pts in sorted((curve or {}).get("samplers", {}).items()):
        pts = [p for p in pts if p["sr"] is not None]
        xs = [p["draws"] for p in pts]
        (line,) = ax.plot(xs, [p["sr"][0] for p in pts], marker="o", label=LABELS.get(v, v))
        lo, hi = [p["sr"][1] for p in pts], [p["sr"][2] for p in pts]
        ax.fill_between(xs, lo, hi, color=line.get_color(), alpha=0.15)
    if curve:
        ax.set_xscale("log")
        ticks = sorted({p["draws"] for pts in curve["samplers"].values() for p in pts})
        ax.set_xticks(ticks, [f"{t / 1000:g}k" for t in ticks])
        ax.minorticks_off()
    ax.set_xlabel("stage II draws (samples)")
    ax.set_ylabel("SR % on val")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


# ----------------------------------------------------------------------------- the document


def _curve_points(cell: Mapping) -> dict[int, Mapping]:
    """An offline cell's learning curve, ``{stage II steps: its val eval}``: the snapshots
    (``curve``) and the final planner's val eval at the cell's ``stage2.steps``."""
    points = {int(k): v for k, v in (cell.get("curve") or {}).items()}
    if points and "val" in cell.get("evals", {}):
        points[int(cell["config"]["stage2"]["steps"])] = cell["evals"]["val"]
    return points


def summarize_curve(cells: Iterable[Mapping]) -> dict | None:
    """The learning curves of the offline cells that have one (None if none does):
    ``{"suite": "val", "samplers": {variant: [{"steps", "draws", "seeds", "sr", "rare_sr",
    "sr_vs_uniform"}]},
    "plateau": {variant: draws}, "budget_draws": n}``. A variant's plateau is its first point
    that no later point beats: every later point's paired SR difference to it (same seeds, same
    scenarios) has a CI reaching 0 or below. The budget is the largest plateau of the variants, so
    every variant of the size gets the same draws. ``sr_vs_uniform``: each other variant's paired
    SR difference to uniform at the same number of steps (None without a common seed)."""
    groups: dict[str, list[Mapping]] = {}
    for c in cells:
        if _curve_points(c):
            groups.setdefault(variant_label(c), []).append(c)
    if not groups:
        return None
    out: dict[str, list] = {}
    plateau: dict[str, int] = {}
    points: dict[str, dict] = {}  # variant -> steps -> its cells' evals there
    for variant, group in sorted(groups.items()):
        group = sorted(group, key=lambda c: c["cell"]["seed"])
        batch = int(group[0]["config"]["stage2"]["batch_size"])
        common = sorted(set.intersection(*(set(_curve_points(c)) for c in group)))
        at = {
            n: [{"cell": c["cell"], "evals": {"val": _curve_points(c)[n]}} for c in group]
            for n in common
        }
        out[variant] = [
            {
                "steps": n,
                "draws": n * batch,
                "seeds": [c["cell"]["seed"] for c in group],
                "sr": cells_ci(at[n], "val", "sr"),
                "rare_sr": cells_ci(at[n], "val", "sr", lambda r: r["family"] in RARE_FAMILIES),
            }
            for n in common
        ]
        for i, n in enumerate(common):
            later = [paired_ci(at[m], at[n], "val", "sr") for m in common[i + 1 :]]
            if all(d is None or d[1] <= 0 for d in later):
                plateau[variant] = n * batch
                break
        points[variant] = at
    base = baseline_of()
    for variant, pts in out.items():  # paired with uniform at the same number of steps
        if variant != base and base in points:
            for p in pts:
                b = points[base].get(p["steps"])
                p["sr_vs_uniform"] = (
                    None if b is None else paired_ci(points[variant][p["steps"]], b, "val", "sr")
                )
    return {
        "suite": "val",
        "samplers": out,
        "plateau": plateau,
        # False: the plateau is the last point, so the curve may still be rising beyond it
        "plateau_reached": {v: plateau[v] < out[v][-1]["draws"] for v in plateau},
        "budget_draws": max(plateau.values()),
    }


def curve_table(curve: Mapping) -> str:
    """The offline learning curves: val SR [CI] per variant at each number of draws, the plateau."""
    draws = sorted({p["draws"] for pts in curve["samplers"].values() for p in pts})
    rows = []
    for v, pts in sorted(curve["samplers"].items()):
        by = {p["draws"]: p for p in pts}
        rows.append(
            [LABELS.get(v, v), _seeds(pts[0])]
            + [fmt_ci(by[d]["sr"]) if d in by else "–" for d in draws]
            + [f"{curve['plateau'][v]:,}" + ("" if curve["plateau_reached"][v] else " (last)")]
        )
        if any("sr_vs_uniform" in p for p in pts):
            rows.append(
                [f"{LABELS.get(v, v)} - uniform, paired", _seeds(pts[0])]
                + [fmt_ci(by[d].get("sr_vs_uniform")) if d in by else "–" for d in draws]
                + [""]
            )
    return md_table(["variant", "seeds", *(f"{d:,} draws" for d in draws), "plateau"], rows)


def json_text(obj) -> str:
    return json.dumps(obj, indent=1, sort_keys=True, allow_nan=False, default=str) + "\n"


def write_report(
    results_dir: str | Path, preset: str, docs: str | Path, appendix: Sequence[str] = ()
) -> dict:
    """Write docs (markdown + PNGs beside it, ``appendix``'s lines at the end) and
    results/<preset>/summary.json; return the bench220 summary."""
    cells = load_cells(results_dir, preset)
    bench = summarize(cells, "bench220")
    val = summarize(cells, "val")
    docs = Path(docs)
    fam_png = docs.with_name(f"{preset}_family_sr.png")
    curve_png = docs.with_name(f"{preset}_val_curve.png")
    # per family on bench220, or on val for a preset whose cells have no bench220 yet
    plot_family_sr(bench if bench["samplers"] else val, fam_png)
    curve = summarize_curve(cells)
    # the continual sizing runs belong to the continual presets; an offline curve has its own
    sizing = {} if curve else load_sizing_curves(results_dir)
    plot_learning_curve(cells, curve_png, sizing, curve)
    designs = load_designs(results_dir)
    commits = sorted({c.get("commit") or "unknown" for c in cells})
    budget = next((c["config"] for c in cells if c.get("config")), None)
    lines = [
        f"# caps-bench results: preset `{preset}`",
        "",
        "Generated by `python scripts/benchmark.py report preset=" + preset + "` from the cell "
        f"JSONs in `{Path(results_dir) / preset}` ({len(cells)} cells; commits: "
        + ", ".join(f"`{c[:10]}`" for c in commits)
        + "). Do not edit by hand.",
        "",
        "Every figure is a mean with its 95 % confidence interval `[lo, hi]`: a two-level "
        f"bootstrap ({N_BOOT} resamples, seed {BOOT_SEED}) that resamples the training seeds with "
        "replacement and then, inside each drawn seed, its scenarios with replacement "
        "(`caps_rl/experiments/stats.py`). Rates are percent of scenarios; a scenario that errored "
        "counts as a failure. The paper's figures (CARLA, Bench2Drive) are theirs, for reference.",
        "",
    ]
    if budget is not None and budget.get("offline", {}).get("dataset"):
        off = budget["offline"]
        lines += [
            f"Every cell: the first {off['episodes']} episodes of dataset `{off['dataset']}`, "
            f"stage I {budget['stage1']['steps']} x {budget['stage1']['batch_size']}, "
            f"stage II {budget['stage2']['steps']} x {budget['stage2']['batch_size']}, "
            f"encoder d_model {budget['model']['encoder']['d_model']}.",
            "",
        ]
    elif budget is not None:
        lines += [
            "Budget of every cell: "
            f"{budget['rounds']} rounds x {budget['collect']['episodes_per_round']} episodes, "
            f"stage I {budget['stage1']['steps']} x {budget['stage1']['batch_size']}, "
            f"stage II {budget['stage2']['steps']} x {budget['stage2']['batch_size']} per round, "
            f"encoder d_model {budget['model']['encoder']['d_model']}.",
            "",
        ]
    lines += [
        "## Table I: samplers on bench220",
        "",
        table1(bench),
        "",
        f"![per-family SR]({fam_png.name})",
        "",
        "## Table II: context ablations on bench220",
        "",
        table2(bench),
        "",
        "## Table III: how the episodes ended (bench220)",
        "",
        table3(bench),
        "",
        "## CAPS settings on val, and the attempts to make CAPS win (Table I's choice is made here)",
        "",
        settings_table(val),
        "",
        *(
            [
                "## Stage I designs: what the clusters give CAPS, offline and on val",
                "",
                "Offline: a fresh stage I of each design fitted as its grid cell would fit it, on "
                + _source_words(designs)
                + " (`results/clusters/summary.json`, written by `scripts/buffer_composition.py "
                "data=... summary=...`): the critical-frame and rare-family share of CAPS's draws "
                "at alpha 1 over the buffer's own share, the share of rare-family samples in "
                "clusters where rare families are the majority, the NMI of the cluster id with the "
                "oracle id. On val: the design's cells at this preset, paired with today's caps "
                "and with uniform.",
                "",
                designs_table(designs, val, cells),
                "",
            ]
            if designs
            else []
        ),
        "## Perception: privileged against noisy detections (bench220)",
        "",
        "Each row trained and evaluated under the same perception (`perception=noisy`: "
        "`caps_rl/sim/perception.py`; the expert and its labels stay privileged). The paired "
        "difference is to uniform under the same noise.",
        "",
        perception_table(bench),
        "",
        "## Stage I's quantiser: VQ against FSQ (val)",
        "",
        quantizer_table(val, cells),
        "",
        "## Selective capture at equal buffer size (val)",
        "",
        "A 3,000-sample buffer (a cell collects about 6,000 samples), filled by plain or selective "
        "collection (`collect.selective`). Buffer figures are those of the last round, every "
        "buffer re-labelled by one common stage I (`results/"
        + preset
        + "/"
        + COMPOSITION_DIR
        + "/`, written by `scripts/buffer_composition.py`).",
        "",
        capture_table(val, cells, load_composition(results_dir, preset)),
        "",
        "## What stage II drew",
        "",
        drawn_table(cells),
        "",
        "## Learning curve on val",
        "",
        *(
            [
                "Val SR (all 110 scenarios) against stage II draws: the runs that sized this "
                f"preset (`{Path(results_dir) / SIZING_DIR}/`, their command inside) and any "
                "periodic evaluations of the cells.",
                "",
                _curve_table(sizing),
                "",
            ]
            if not curve
            else []
        ),
        *(
            [
                "Offline cells: each planner saved after the listed stage II draws "
                "(`offline.snapshots`) and the final one, on all of val; SR with its CI over seeds "
                "and scenarios. Plateau: the first point that no later point beats (every later "
                "point's paired SR difference to it has a CI reaching 0); `(last)`: the curve may "
                f"still rise past it. The budget of this size: {curve['budget_draws']:,} draws.",
                "",
                curve_table(curve),
                "",
            ]
            if curve
            else []
        ),
        f"![SR on val against stage II draws]({curve_png.name})",
        "",
        *appendix,
    ]
    docs.parent.mkdir(parents=True, exist_ok=True)
    docs.write_text("\n".join(lines))
    summary = {
        "samplers": bench["samplers"],
        "suite": "bench220",
        "ci": bench["ci"],
        "val": val["samplers"],
    }
    if "dataset" in bench:  # an offline preset: the fixed dataset its cells trained on
        summary["dataset"] = bench["dataset"]
    if curve:
        summary["curve"] = curve
    out = Path(results_dir) / preset / SUMMARY_FILE
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json_text(summary))
    return bench


__all__ = [
    "curve_table",
    "load_cells",
    "load_composition",
    "row_value",
    "summarize",
    "summarize_curve",
    "write_report",
]
