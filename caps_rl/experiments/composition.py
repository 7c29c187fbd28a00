"""What a run's buffer holds: rare-family share, family mix and cluster entropy under one labeller.

Selective capture (issue 12) is judged by the buffer it leaves at equal size: how much of it is
rare-family data and how evenly it covers the contexts. Family shares need no model. Cluster
entropy does, and each run's own ids come from its own stage I (a uniform run without capture has
none), so entropies of different runs are comparable only under one common labeller: pass a
``stage1.pt`` and every buffer is re-labelled by that model (the default: each run's own ids).
Reads the runs' checkpoints and data logs; writes nothing there.
"""

from __future__ import annotations

import math
import os
from typing import Any

import torch

from caps_rl.data.run_buffer import open_run_buffer
from caps_rl.data.selective import buffer_composition


def run_composition(
    run_dir: str, labeller: Any = None, round_idx: int | None = None, batch_size: int = 1024
) -> dict:
    """Buffer figures of ``run_dir``'s newest checkpoint (or round ``round_idx``'s).

    labeller: None (the run's own cluster ids) or a ``Stage1Model`` that re-labels every sample.
    """
    from caps_rl.clustering.caps import VQClusterer
    from caps_rl.sim.scenarios import FAMILIES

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
        "run_dir": buf.run_dir,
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
        **cluster_alignment(ids, family, critical, k),
        "families": {f: float(fam_counts[i]) / max(buf.n, 1) for i, f in enumerate(FAMILIES)},
    }


def cluster_alignment(
    ids: torch.Tensor, family: torch.Tensor, critical: torch.Tensor, k: int
) -> dict:
    """Whether the clusters separate the rare situations, the precondition of CAPS: the largest
    rare-family share of any cluster, the share of rare samples in rare-majority clusters, and the
    rare-family and critical-frame share of stage II's draws under CAPS's inverse weighting at
    alpha 0 (uniform), 0.5 and 1 (a cluster drawn with probability ~ n_c ** (1 - alpha)). If the
    rare samples are spread thinly over large clusters, re-weighting clusters cannot raise them."""
    from caps_rl.train.losses import rare_family_ids

    ok = ids >= 0
    if not bool(ok.any()):
        return {"max_cluster_rare_share": None, "rare_in_rare_majority": None, "draws": {}}
    ids, rare, crit = ids[ok], torch.isin(family[ok], rare_family_ids()), critical[ok]
    n = torch.bincount(ids, minlength=k).double()
    live = n > 0
    rare_share = torch.bincount(ids[rare], minlength=k).double()[live] / n[live]
    crit_share = torch.bincount(ids[crit], minlength=k).double()[live] / n[live]
    majority = rare_share > 0.5
    rare_n = rare_share * n[live]
    draws = {}
    for alpha in (0.0, 0.5, 1.0):
        p = n[live] ** (1.0 - alpha)
        p = p / p.sum()
        draws[f"alpha_{alpha}"] = {
            "rare_share": float((p * rare_share).sum()),
            "critical_share": float((p * crit_share).sum()),
        }
    return {
        "max_cluster_rare_share": float(rare_share.max()),
        "rare_in_rare_majority": float(rare_n[majority].sum() / rare_n.sum())
        if rare_n.sum()
        else None,
        "draws": draws,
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
    count) on uniform draws from the run's buffer, label it, and report `cluster_alignment`: would
    a stage I of these settings separate the rare situations of this buffer?"""
    import time
    from dataclasses import replace

    from caps_rl.clustering.caps import VQClusterer
    from caps_rl.config import stage1_config
    from caps_rl.data.buffer import make_buffer
    from caps_rl.models.planner import Stage1Model
    from caps_rl.train.stage1 import run_stage1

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
        "run_dir": buf.run_dir,
        "fit": fit,
        "seed": seed,
        "samples": buf.n,
        "loss_last": stats.get("loss_last"),
        "perplexity": float(stats["perplexity"]),
        "codes_used": int(torch.unique(ids[ids >= 0]).numel()),
        "fit_s": time.perf_counter() - t0,
        **cluster_alignment(ids, family, critical, k),
    }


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
    "alignment_table",
    "cluster_alignment",
    "composition_table",
    "fit_alignment",
    "parse_fit",
    "run_composition",
]
