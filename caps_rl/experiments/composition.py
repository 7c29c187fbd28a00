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
        "families": {f: float(fam_counts[i]) / max(buf.n, 1) for i, f in enumerate(FAMILIES)},
    }


def composition_table(rows: list[dict]) -> str:
    """A markdown table of `run_composition` rows."""
    head = (
        "| run | sampler | selective | samples / capacity | rare share | cluster entropy [nats] "
        "| perplexity | clusters used |"
    )
    lines = [head, "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: |"]
    for r in rows:
        ent = r["cluster_entropy"]
        lines.append(
            f"| {os.path.basename(r['run_dir'])} | {r['sampler']} | {r['selective']} "
            f"| {r['samples']} / {r['capacity']} | {100 * (r['rare_share'] or 0):.1f} % "
            f"| {'-' if ent is None else f'{ent:.2f}'} "
            f"| {'-' if ent is None else f'{math.exp(ent):.1f}'} | {r['clusters_used']} |"
        )
    return "\n".join(lines)


__all__ = ["composition_table", "run_composition"]
