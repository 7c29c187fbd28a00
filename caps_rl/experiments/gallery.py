"""The cluster gallery of a continual run: one self-contained HTML page (the paper's Fig. 2).

``cluster_gallery(run_dir)`` reads a run's newest complete checkpoint (or ``round=``), writing
nothing but the page (``output=``; default ``<run_dir>/clusters_round_XXXX.html``): the trainer state (``state.pt``, cluster id of every stored sample), the round
data logs the buffer was built from (read-only memmaps), the sampler's saved state (its per-cluster
draw probability) and the round's planner. Every live cluster gets a section, largest first: its
count, share of the buffer, sampling probability, per-sample weight, family mix (a bar and the
numbers) and a row of bird's-eye examples (``caps_rl.sim.render.render_scene``: the expert's plan
orange, the learner's dashed), images embedded as base64 PNG so the file stands alone.

``gallery_html(cards, title, facts)`` is the page itself, from plain ``ClusterCard`` values.
"""

from __future__ import annotations

import base64
import html
import io
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from caps_rl.checkpoint import reading
from caps_rl.models.files import load_planner
from caps_rl.run.buffer import open_run_buffer
from caps_rl.run.state import portable_path
from caps_rl.sim.render import render_scene
from caps_rl.sim.scenarios import FAMILIES
from caps_rl.train.clusters import cluster_stats, make_strategy, pick_examples, plans_of

EXAMPLES = 6  # bird's-eye examples per cluster
FAMILY_COLOURS = {  # common: greys/blues, medium: greens, rare: warm colours
    "cruise": "#9ecae1",
    "dense": "#4292c6",
    "merge": "#a1d99b",
    "exit": "#74c476",
    "roundabout": "#41ab5d",
    "intersection": "#238b45",
    "stalled_vehicle": "#fd8d3c",
    "accident": "#e6550d",
    "hard_brake": "#de2d26",
    "cut_in": "#a50f15",
    "aggressive_merge": "#756bb1",
}


@dataclass
class Example:
    """One example scene of a cluster, rendered."""

    png: bytes
    caption: str


@dataclass
class ClusterCard:
    """What the gallery shows of one cluster."""

    cluster: int
    count: int
    share: float  # of the labelled samples in the buffer
    probability: float  # that a stage II draw comes from this cluster
    weight: float  # per-sample draw weight relative to the most favoured cluster's
    families: dict[str, int]  # samples per family
    critical: int = 0  # samples whose expert plan is critical
    examples: list[Example] = field(default_factory=list)


def png_bytes(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


_CSS = """
body{font-family:system-ui,-apple-system,"Segoe UI",Roboto,sans-serif;margin:24px;color:#222;
background:#fafafa}
h1{font-size:22px;margin:0 0 4px}
.facts{color:#555;margin:0 0 18px;font-size:14px}
.cluster{background:#fff;border:1px solid #ddd;border-radius:6px;padding:12px 14px;margin:0 0 14px}
.cluster h2{font-size:17px;margin:0 0 6px}
.stats{font-size:14px;margin:0 0 6px}
.stats b{font-variant-numeric:tabular-nums}
.mix{display:flex;height:14px;border-radius:3px;overflow:hidden;margin:4px 0 4px;max-width:720px}
.mix span{display:block;height:100%}
.mixtext{font-size:12px;color:#444;margin:0 0 8px}
.examples{display:flex;gap:8px;overflow-x:auto}
figure{margin:0;text-align:center}
figure img{height:150px;border:1px solid #ccc;display:block}
figcaption{font-size:11px;color:#555;margin-top:2px}
.legend{font-size:12px;color:#555;margin:0 0 16px}
"""


def gallery_html(cards: Sequence[ClusterCard], title: str, facts: Sequence[str] = ()) -> str:
    """The page: one ``<section class="cluster">`` per card, largest count first."""
    esc = html.escape
    order = sorted(cards, key=lambda c: (-c.count, c.cluster))
    parts = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{esc(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{esc(title)}</h1>",
        f'<p class="facts">{" &middot; ".join(esc(f) for f in facts)}</p>',
        '<p class="legend">Examples: ego green at the origin heading right, vehicles blue, static '
        "objects red, lanes grey (route lanes darker), route dotted purple, the expert's plan "
        "orange, the learner's plan dashed black. Family colours: "
        + ", ".join(
            f'<span style="color:{c}">&#9632;</span>&nbsp;{esc(f)}'
            for f, c in FAMILY_COLOURS.items()
        )
        + "</p>",
    ]
    for card in order:
        total = max(sum(card.families.values()), 1)
        mix = sorted(card.families.items(), key=lambda kv: -kv[1])
        bar = "".join(
            f'<span title="{esc(f)} {n}" style="width:{100 * n / total:.2f}%;'
            f'background:{FAMILY_COLOURS.get(f, "#999")}"></span>'
            for f, n in mix
            if n > 0
        )
        text = ", ".join(f"{esc(f)} {100 * n / total:.0f}%" for f, n in mix if n > 0)
        figs = "".join(
            "<figure>"
            f'<img alt="cluster {card.cluster} example {i}" '
            f'src="data:image/png;base64,{base64.b64encode(ex.png).decode("ascii")}">'
            f"<figcaption>{esc(ex.caption)}</figcaption></figure>"
            for i, ex in enumerate(card.examples)
        )
        parts.append(
            f'<section class="cluster" id="cluster-{card.cluster}" '
            f'data-cluster="{card.cluster}" data-count="{card.count}">'
            f"<h2>cluster {card.cluster}</h2>"
            f'<p class="stats">count <b>{card.count}</b> &middot; share <b>{card.share:.1%}</b> '
            f"&middot; sampling probability <b>{card.probability:.1%}</b> &middot; per-sample "
            f"weight <b>{card.weight:.3g}</b> &middot; critical frames <b>{card.critical}</b></p>"
            f'<div class="mix">{bar}</div><p class="mixtext">{text}</p>'
            f'<div class="examples">{figs}</div></section>'
        )
    parts.append("</body></html>")
    return "\n".join(parts)


# ----------------------------------------------------------------------------- from a run


def _sampler_of(cfg, ck: str, buffer_len: int):
    """The run's sampler with its saved state (None where it has no per-cluster stats)."""
    sampler = make_strategy(cfg).sampler
    if not hasattr(sampler, "stats") or not buffer_len:
        return None
    with reading(os.path.join(ck, "sampler"), "buffer sampler state"):
        sampler.loads(os.path.join(ck, "sampler"))
    return sampler


def cluster_gallery(
    run_dir: str,
    output: str | None = None,
    round_idx: int | None = None,
    examples: int = EXAMPLES,
    plans: bool = True,
) -> dict:
    """Write the gallery of ``run_dir`` (default ``<run_dir>/clusters_round_XXXX.html``); returns
    ``{"html": path, "round": r, "clusters": [(id, count), ...]}``."""
    buf = open_run_buffer(run_dir, round_idx)
    run_dir, cfg, ids, r = buf.run_dir, buf.config, buf.cluster_ids, buf.round
    family = buf.column(("meta", "family")).numpy()
    critical = buf.column(("meta", "critical"), fill=0).numpy().astype(bool)
    stats = cluster_stats(ids, cfg.sampler.num_clusters, _sampler_of(cfg, buf.checkpoint, buf.n))
    counts = stats["counts"]
    live = [int(c) for c in np.argsort(-counts, kind="stable") if counts[c] > 0]
    picks = pick_examples(ids, live, examples)
    scenes = {c: [buf.sample(int(s)) for s in picks[c]] for c in picks}
    learner = {}
    planner_file = os.path.join(run_dir, "models", f"round_{r:04d}", "planner.pt")
    if plans and os.path.isfile(planner_file):
        learner = plans_of(load_planner(planner_file), scenes)
    labelled = max(int(counts.sum()), 1)
    cards = []
    for c in live:
        fams: dict[str, int] = {}
        for f in family[(ids == c).numpy()]:
            name = FAMILIES[f] if 0 <= f < len(FAMILIES) else "unknown"
            fams[name] = fams.get(name, 0) + 1
        exs = []
        for j, (slot, sc) in enumerate(zip(picks[c].tolist(), scenes[c], strict=True)):
            fam = FAMILIES[int(family[slot])] if 0 <= family[slot] < len(FAMILIES) else "?"
            step = int(sc.get(("meta", "step")))
            caption = f"{fam} seed {int(sc.get(('meta', 'seed')))} t={0.2 * step:.1f}s"
            if bool(critical[slot]):
                caption += " critical"
            plan = learner[c][j] if c in learner else None
            exs.append(Example(png_bytes(render_scene(sc, plan)), caption))
        cards.append(
            ClusterCard(
                cluster=c,
                count=int(counts[c]),
                share=float(counts[c]) / labelled,
                probability=float(stats["probs"][c]),
                weight=float(stats["weights"][c]),
                families=fams,
                critical=int(critical[(ids == c).numpy()].sum()),
                examples=exs,
            )
        )
    p = counts[counts > 0] / labelled
    perplexity = float(np.exp(-(p * np.log(p)).sum())) if len(p) else 0.0
    facts = [
        f"run {portable_path(run_dir)}",
        f"round {r}",
        f"sampler {cfg.sampler.name}",
        f"buffer {buf.n} samples ({int((ids < 0).sum())} unlabelled)",
        f"{len(live)} live clusters of {cfg.sampler.num_clusters}",
        f"perplexity {perplexity:.1f}",
    ]
    if stats["stats"] is None:
        facts.append("this sampler has no per-cluster probability: the count share is shown")
    page = gallery_html(cards, f"caps-rl clusters: {os.path.basename(run_dir)}", facts)
    output = output or os.path.join(run_dir, f"clusters_round_{r:04d}.html")
    os.makedirs(os.path.dirname(os.path.abspath(output)), exist_ok=True)
    tmp = f"{output}.tmp-{os.getpid()}"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(page)
    os.replace(tmp, output)
    return {"html": output, "round": r, "clusters": [(c, int(counts[c])) for c in live]}


__all__ = ["ClusterCard", "Example", "cluster_gallery", "gallery_html", "png_bytes"]
