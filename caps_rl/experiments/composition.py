"""What a run's buffer holds: rare-family share, family mix and cluster entropy under one labeller.

Selective capture is judged by the buffer it leaves at equal size: how much of it is
rare-family data and how evenly it covers the contexts. Family shares need no model. Cluster
entropy does, and each run's own ids come from its own stage I (a uniform run without capture has
none), so entropies of different runs are comparable only under one common labeller: pass a
``stage1.pt`` and every buffer is re-labelled by that model (the default: each run's own ids).
Reads the runs' checkpoints and data logs; writes nothing there.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import replace
from typing import Any

import torch

from caps_rl.clustering.caps import VQClusterer
from caps_rl.clustering.diagnostics import cluster_diagnostics
from caps_rl.clustering.oracle import OracleClusterer
from caps_rl.clustering.registry import STRATEGIES
from caps_rl.config import stage1_config
from caps_rl.data.buffer import make_buffer
from caps_rl.data.selective import buffer_composition
from caps_rl.experiments.grid import compose_train_config, load_grid_config, variant_overrides
from caps_rl.models.planner import Stage1Model
from caps_rl.run.buffer import open_run_buffer
from caps_rl.run.state import portable_path
from caps_rl.sim.scenarios import FAMILIES
from caps_rl.train.stage1 import run_stage1


def run_composition(
    run_dir: str, labeller: Any = None, round_idx: int | None = None, batch_size: int = 1024
) -> dict:
    """Buffer figures of ``run_dir``'s newest checkpoint (or round ``round_idx``'s).

    labeller: None (the run's own cluster ids) or a ``Stage1Model`` that re-labels every sample.
    """
    buf = open_run_buffer(run_dir, round_idx)
    family = buf.column(("meta", "family")).long()
    if labeller is None:
        ids, k = buf.cluster_ids, buf.config.sampler.num_clusters
    else:
        ids = VQClusterer(labeller, batch_size=batch_size).assign(buf.samples()).long()
        k = labeller.vq.n_codes
    comp = buffer_composition(ids, family)
    labelled = ids[ids >= 0]
    counts = torch.bincount(labelled, minlength=k) if labelled.numel() else torch.zeros(k)
    fam_counts = torch.bincount(family[family >= 0], minlength=len(FAMILIES))
    critical = buf.column(("meta", "critical"), fill=0).bool()
    cfg = buf.config
    return {
        "run_dir": portable_path(buf.run_dir),
        "round": buf.round,
        "sampler": cfg.sampler.name,
        "selective": bool(cfg.collect.selective.enabled),
        "capacity": int(cfg.buffer.capacity),
        "samples": buf.n,
        "written": int(buf.state["counters"]["samples_written"]),
        "labeller": "own" if labeller is None else "common",
        "labelled": int(labelled.numel()),
        "clusters_used": int((counts > 0).sum()),
        "cluster_entropy": comp["cluster_entropy"],
        "cluster_perplexity": comp["cluster_perplexity"],
        "rare_share": comp["rare_share"],
        "critical_share": float(critical.double().mean()) if buf.n else None,
        **cluster_diagnostics(ids, family, critical, k),
        "families": {f: float(fam_counts[i]) / max(buf.n, 1) for i, f in enumerate(FAMILIES)},
    }


FSQ_LEVELS = {64: (4, 4, 4), 16: (4, 4), 8: (2, 4)}  # an FSQ grid for each supported code count


def parse_fit(spec: str) -> dict:
    """``STEPSxBATCH:QUANTIZER:CODES`` (e.g. ``600x32:vq:64``) -> the fit's settings; ValueError
    naming the spec otherwise."""
    try:
        size, quantizer, codes = spec.split(":")
        steps, batch = (int(x) for x in size.split("x"))
        codes = int(codes)
    except ValueError:
        raise ValueError(
            f"fit={spec!r}: expected STEPSxBATCH:vq|fsq:CODES, e.g. 600x32:vq:64"
        ) from None
    if steps < 1 or batch < 1 or quantizer not in ("vq", "fsq"):
        raise ValueError(f"fit={spec!r}: steps and batch >= 1, quantizer vq or fsq")
    if codes < 2 or (quantizer == "fsq" and codes not in FSQ_LEVELS):
        raise ValueError(f"fit={spec!r}: codes >= 2 (fsq: one of {sorted(FSQ_LEVELS)})")
    return {
        "spec": spec,
        "steps": steps,
        "batch_size": batch,
        "quantizer": quantizer,
        "codes": codes,
    }


def fit_alignment(run_dir: str, spec: str, seed: int = 0, round_idx: int | None = None) -> dict:
    """Fit a fresh stage I (the run's model sizes; ``spec``'s steps, batch, quantiser and code
    count) on uniform draws from the run's buffer, label it, and report `cluster_diagnostics`: would
    a stage I of these settings separate the rare situations of this buffer?"""
    fit = parse_fit(spec)
    buf = open_run_buffer(run_dir, round_idx)
    samples = buf.samples()
    m, k = buf.config.model, fit["codes"]
    fsq = replace(m.fsq, levels=FSQ_LEVELS[k]) if fit["quantizer"] == "fsq" else m.fsq
    torch.manual_seed(seed)
    model = Stage1Model(
        stage1_config(replace(m, quantizer=fit["quantizer"], fsq=fsq), "caps", n_codes=k)
    )
    rb = make_buffer(buf.n, batch_size=fit["batch_size"])
    rb.extend(samples)
    t0 = time.perf_counter()
    stats = run_stage1(
        model,
        rb,
        {
            "steps": fit["steps"],
            "batch_size": fit["batch_size"],
            "seed": seed,
            "relabel": False,
            "progress": False,
        },
    )
    model.eval()
    ids = VQClusterer(model, batch_size=512).assign(samples).long()
    family = buf.column(("meta", "family")).long()
    critical = buf.column(("meta", "critical"), fill=0).bool()
    return {
        "run_dir": portable_path(buf.run_dir),
        "fit": fit,
        "seed": seed,
        "samples": buf.n,
        "loss_last": stats.get("loss_last"),
        "perplexity": float(stats["perplexity"]),
        "codes_used": int(torch.unique(ids[ids >= 0]).numel()),
        "fit_s": time.perf_counter() - t0,
        **cluster_diagnostics(ids, family, critical, k),
    }


def design_config(variant: str, preset: str = "bench"):
    """The `TrainConfig` a grid cell of ``variant`` (a name of configs/grid.yaml's ``variants`` or
    a sampler) trains with at ``preset``: the stage I design it would fit."""
    grid = load_grid_config([f"preset={preset}"])
    return compose_train_config([f"preset={preset}", *variant_overrides(grid, variant)])


def fit_design(
    samples,
    variant: str,
    seed: int,
    steps: int | None = None,
    batch_size: int | None = None,
    preset: str = "bench",
) -> dict:
    """The clusters grid variant ``variant`` would give ``samples`` (a scene TensorDict [N]): a
    fresh stage I of its design (seeded by ``seed``) fitted on uniform draws, ``steps`` x
    ``batch_size`` (default: the preset's whole run, rounds x stage1.steps at stage1.batch_size),
    then every sample labelled; `caps_oracle*` variants label with the privileged ids, k-means
    variants are not stage I designs. Returns `cluster_diagnostics` and the fit's figures."""
    cfg = design_config(variant, preset)
    name, k = cfg.sampler.name, cfg.sampler.num_clusters
    labels, stage1_variant = STRATEGIES[name][0], STRATEGIES[name][1]
    steps = cfg.rounds * cfg.stage1.steps if steps is None else steps
    batch_size = cfg.stage1.batch_size if batch_size is None else batch_size
    family = samples.get(("meta", "family")).long()
    critical = samples.get(("meta", "critical")).long()
    t0 = time.perf_counter()
    fit: dict = {"variant": variant, "sampler": name, "seed": seed, "privileged": False}
    if labels == "oracle":
        ids = OracleClusterer(k).assign(samples).long()
        fit["privileged"] = True
    elif labels == "vq":
        torch.manual_seed(seed)
        m = cfg.model
        model = Stage1Model(stage1_config(m, stage1_variant, n_codes=k))
        rb = make_buffer(samples.batch_size[0], batch_size=batch_size)
        rb.extend(samples)
        stats = run_stage1(
            model,
            rb,
            {
                "steps": steps,
                "batch_size": batch_size,
                "seed": seed,
                "relabel": False,
                "progress": False,
            },
        )
        model.eval()
        ids = VQClusterer(model, batch_size=512).assign(samples).long()
        fit.update(
            steps=steps,
            batch_size=batch_size,
            loss_last=stats.get("loss_last"),
            restarts=stats.get("restarts"),
        )
    else:
        raise ValueError(f"variant={variant!r}: sampler {name} has no stage I design to score")
    fit["fit_s"] = time.perf_counter() - t0
    nested = cfg.sampler.nested_inner if cfg.sampler.weighting == "nested" else None
    return {**fit, **cluster_diagnostics(ids, family, critical, k, nested_inner=nested)}


# the figures of results/clusters/summary.json, means over the seeds (buffers) of each design
SUMMARY_KEYS = {
    "critical_share_alpha1": lambda d: d["draws"]["alpha_1.0"]["critical_share"],
    "buffer_critical_share": lambda d: d["buffer_critical_share"],
    "rare_share_alpha1": lambda d: d["draws"]["alpha_1.0"]["rare_share"],
    "buffer_rare_share": lambda d: d["buffer_rare_share"],
    "critical_lift_alpha1": lambda d: d["draws"]["alpha_1.0"]["critical_lift"],
    "rare_lift_alpha1": lambda d: d["draws"]["alpha_1.0"]["rare_lift"],
    "rare_in_rare_majority": lambda d: d["rare_in_rare_majority"] or 0.0,
    "nmi_oracle": lambda d: d["nmi_oracle"],
    "nmi_family": lambda d: d["nmi_family"],
    "codes_used": lambda d: d["codes_used"],
    "buffer_perplexity": lambda d: d["buffer_perplexity"],
    "gini": lambda d: d["gini"],
    "largest_share": lambda d: d["largest_share"],
}


def design_summary(rows: list[dict], chosen: str | None = None, source: dict | None = None) -> dict:
    """``{"designs": {variant: {privileged, seeds, <SUMMARY_KEYS means>}}, "chosen": ...}``."""
    designs: dict[str, dict] = {}
    for variant in dict.fromkeys(r["variant"] for r in rows):
        mine = [r for r in rows if r["variant"] == variant]
        entry = {"privileged": mine[0]["privileged"], "seeds": [r["seed"] for r in mine]}
        for key, get in SUMMARY_KEYS.items():
            values = [get(r) for r in mine]
            entry[key] = sum(values) / len(values) if None not in values else None
        entry["codes_used"] = round(entry["codes_used"], 2)
        designs[variant] = entry
    out = {"designs": designs, "chosen": chosen}
    if source:
        out["source"] = source
    return out


def design_table(summary: dict) -> str:
    """A markdown table of `design_summary`: what each design would give CAPS to act on."""
    head = (
        "| design | privileged | codes used | perplexity | Gini | largest | critical draws at "
        "alpha 1 (lift) | rare draws at alpha 1 (lift) | rare in rare-majority | NMI oracle |"
    )
    lines = [head, "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for name, d in summary["designs"].items():
        lines.append(
            f"| {name} | {'yes' if d['privileged'] else 'no'} | {d['codes_used']:.1f} "
            f"| {d['buffer_perplexity']:.1f} | {d['gini']:.2f} | {_pct(d['largest_share'])} "
            f"| {_pct(d['critical_share_alpha1'])} ({d['critical_lift_alpha1']:.2f}x) "
            f"| {_pct(d['rare_share_alpha1'])} ({d['rare_lift_alpha1']:.2f}x) "
            f"| {_pct(d['rare_in_rare_majority'])} | {d['nmi_oracle']:.3f} |"
        )
    return "\n".join(lines)


def alignment_table(rows: list[dict]) -> str:
    """A markdown table of `fit_alignment` rows."""
    head = (
        "| run | stage I | codes used | max rare share of a cluster | rare draws at alpha 0 / 0.5 "
        "/ 1 | critical draws at alpha 0 / 0.5 / 1 |"
    )
    lines = [head, "| --- | --- | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(
            f"| {os.path.basename(r['run_dir'])} | {r['fit']['spec']} | {r['codes_used']} "
            f"| {_pct(r['max_cluster_rare_share'])} | {_draw_shares(r, 'rare_share')} "
            f"| {_draw_shares(r, 'critical_share')} |"
        )
    return "\n".join(lines)


def composition_table(rows: list[dict]) -> str:
    """A markdown table of `run_composition` rows."""
    head = (
        "| run | sampler | selective | samples / capacity | rare share | cluster entropy [nats] "
        "| perplexity | clusters used | max rare share of a cluster | rare draws at alpha 0 / 0.5 / 1 |"
    )
    lines = [head, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        ent = r["cluster_entropy"]
        lines.append(
            f"| {os.path.basename(r['run_dir'])} | {r['sampler']} | {r['selective']} "
            f"| {r['samples']} / {r['capacity']} | {100 * (r['rare_share'] or 0):.1f} % "
            f"| {'-' if ent is None else f'{ent:.2f}'} "
            f"| {'-' if ent is None else f'{math.exp(ent):.1f}'} | {r['clusters_used']} "
            f"| {_pct(r['max_cluster_rare_share'])} | {_draw_shares(r, 'rare_share')} |"
        )
    return "\n".join(lines)


def _draw_shares(row: dict, key: str) -> str:
    """``key``'s share of the draws at alpha 0 / 0.5 / 1, as percentages."""
    return " / ".join(_pct(d[key]) for d in row["draws"].values()) or "-"


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


__all__ = [
    "SUMMARY_KEYS",
    "alignment_table",
    "design_config",
    "design_summary",
    "design_table",
    "fit_design",
    "composition_table",
    "fit_alignment",
    "parse_fit",
    "run_composition",
]
