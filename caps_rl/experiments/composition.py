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


def composition_table(rows: list[dict]) -> str:
    """A markdown table of `run_composition` rows."""
    head = (
        "| run | sampler | selective | samples / capacity | rare share | cluster entropy [nats] "
        "| perplexity | clusters used | max rare share of a cluster | rare draws at alpha 0 / 0.5 / 1 |"
    )
    lines = [head, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        ent = r["cluster_entropy"]
        draws = " / ".join(_pct(d["rare_share"]) for d in r["draws"].values()) or "-"
        lines.append(
            f"| {os.path.basename(r['run_dir'])} | {r['sampler']} | {r['selective']} "
            f"| {r['samples']} / {r['capacity']} | {100 * (r['rare_share'] or 0):.1f} % "
            f"| {'-' if ent is None else f'{ent:.2f}'} "
            f"| {'-' if ent is None else f'{math.exp(ent):.1f}'} | {r['clusters_used']} "
            f"| {_pct(r['max_cluster_rare_share'])} | {draws} |"
        )
    return "\n".join(lines)


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f} %"


__all__ = ["cluster_alignment", "composition_table", "run_composition"]
