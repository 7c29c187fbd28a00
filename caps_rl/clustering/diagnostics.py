"""Does a clustering give CAPS leverage? One set of figures for every place clusters are made.

CAPS re-weights clusters by their frequency, so it can only lift the rare situations if (a) the
clusters are unequal in size where the data is (a flat size distribution makes inverse frequency
flat) and (b) the small clusters hold the rare, critical moments. ``cluster_diagnostics`` measures
both on a whole buffer, from the cluster ids and the samples' privileged ``meta`` (family and the
expert-critical flag), which are used only to judge, never to cluster:

- size: codes used, whole-buffer perplexity (exp of the code entropy: not a training batch's,
  which cannot exceed the batch size), Gini of the used clusters' sizes, largest / smallest share;
- what CAPS's draws would hold: the rare-family and critical-frame share of draws at alpha 0
  (uniform), 0.5 and 1, with a cluster drawn with probability ~ n_c ** (1 - alpha) (inverse
  weighting, uniform within a cluster), and their lift over the buffer's own shares;
- alignment: the share of rare-family samples in rare-majority clusters, and the normalised mutual
  information (arithmetic mean normalisation, as scikit-learn's default) of the cluster id with
  the family, with the critical flag and with the oracle id (family x critical).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from caps_rl.sim.scenarios import FAMILIES, RARE_FAMILIES

ALPHAS = (0.0, 0.5, 1.0)


def _entropy(counts: Tensor) -> float:
    p = counts[counts > 0].double()
    p = p / p.sum()
    return max(0.0, float(-(p * p.log()).sum()))


def normalized_mutual_info(a: Tensor, b: Tensor) -> float:
    """NMI of two labelings (2 I / (H(a) + H(b))); 1.0 when both are constant (as scikit-learn)."""
    a, b = a.long().reshape(-1), b.long().reshape(-1)
    if a.numel() == 0:
        return 0.0
    _, ai = torch.unique(a, return_inverse=True)
    _, bi = torch.unique(b, return_inverse=True)
    na, nb = int(ai.max()) + 1, int(bi.max()) + 1
    joint = torch.bincount(ai * nb + bi, minlength=na * nb).double().reshape(na, nb)
    ha, hb = _entropy(joint.sum(1)), _entropy(joint.sum(0))
    if ha == 0.0 and hb == 0.0:
        return 1.0
    p = joint / joint.sum()
    pa, pb = p.sum(1, keepdim=True), p.sum(0, keepdim=True)
    nz = p > 0
    mi = float((p[nz] * (p[nz] / (pa * pb).expand_as(p)[nz]).log()).sum())
    return max(0.0, min(1.0, 2.0 * mi / (ha + hb))) if ha + hb > 0 else 0.0


def gini(sizes: Tensor) -> float:
    """Gini coefficient of non-negative sizes (0: all equal, -> 1: one holds everything)."""
    x = torch.sort(sizes.double().reshape(-1)).values
    n = x.numel()
    if n == 0 or float(x.sum()) == 0.0:
        return 0.0
    i = torch.arange(1, n + 1, dtype=torch.float64)
    return float(((2 * i - n - 1) * x).sum() / (n * x.sum()))


def cluster_diagnostics(
    ids: Tensor,
    family: Tensor,
    critical: Tensor,
    n_codes: int,
    alphas: tuple[float, ...] = ALPHAS,
    nested_inner: int | None = None,
) -> dict:
    """The figures above for cluster ids ``[N]`` (-1: unlabelled, left out), ``meta.family`` ``[N]``
    and ``meta.critical`` ``[N]``; fractions in [0, 1]; None where nothing is labelled.

    nested_inner: the draws of the sampler's ``weighting="nested"`` (ids ``o * nested_inner + i``:
    an outer cluster drawn ~ n_o ** (1 - alpha), an inner one within it ~ n_oi ** (1 - alpha))."""
    ids = torch.as_tensor(ids).long().reshape(-1)
    family = torch.as_tensor(family).long().reshape(-1)
    critical = torch.as_tensor(critical).long().reshape(-1).clamp(0, 1)
    if not ids.numel() == family.numel() == critical.numel():
        raise ValueError(
            f"ids, family and critical must have one entry per sample, got {ids.numel()}, "
            f"{family.numel()}, {critical.numel()}"
        )
    ok = ids >= 0
    out: dict = {"samples": int(ids.numel()), "labelled": int(ok.sum()), "n_codes": int(n_codes)}
    if not bool(ok.any()):
        return {**out, "codes_used": 0, "buffer_perplexity": None, "draws": {}}
    ids, family, critical = ids[ok], family[ok], critical[ok]
    rare_ids = torch.tensor([FAMILIES.index(f) for f in RARE_FAMILIES])
    rare = torch.isin(family, rare_ids).double()
    k = max(int(n_codes), int(ids.max()) + 1)
    n = torch.bincount(ids, minlength=k).double()
    live = n > 0
    sizes = n[live]
    share = sizes / sizes.sum()
    rare_c = torch.bincount(ids, weights=rare, minlength=k)[live] / sizes
    crit_c = torch.bincount(ids, weights=critical.double(), minlength=k)[live] / sizes
    buffer_rare, buffer_crit = float(rare.mean()), float(critical.double().mean())
    draws = {}
    for alpha in alphas:
        p = _draw_probabilities(n, alpha, nested_inner)[live]
        r, c = float((p * rare_c).sum()), float((p * crit_c).sum())
        draws[f"alpha_{alpha}"] = {
            "rare_share": r,
            "critical_share": c,
            "rare_lift": r / buffer_rare if buffer_rare > 0 else None,
            "critical_lift": c / buffer_crit if buffer_crit > 0 else None,
        }
    rare_n = rare_c * sizes
    majority = rare_c > 0.5
    oracle = 2 * family + critical
    return {
        **out,
        "codes_used": int(live.sum()),
        "buffer_perplexity": math.exp(_entropy(sizes)),
        "gini": gini(sizes),
        "largest_share": float(share.max()),
        "smallest_share": float(share.min()),
        "buffer_rare_share": buffer_rare,
        "buffer_critical_share": buffer_crit,
        "draws": draws,
        "max_cluster_rare_share": float(rare_c.max()),
        "rare_in_rare_majority": float(rare_n[majority].sum() / rare_n.sum())
        if float(rare_n.sum()) > 0
        else None,
        "nmi_family": normalized_mutual_info(ids, family),
        "nmi_critical": normalized_mutual_info(ids, critical),
        "nmi_oracle": normalized_mutual_info(ids, oracle),
    }


def _draw_probabilities(n: Tensor, alpha: float, nested_inner: int | None) -> Tensor:
    """Probability of drawing each cluster [k] from its size ``n`` (0 for an empty one)."""
    w = torch.where(n > 0, n.clamp_min(1.0) ** (1.0 - alpha), torch.zeros_like(n))
    if not nested_inner:
        return w / w.sum()
    pad = (-n.numel()) % nested_inner
    inner = torch.cat([n, n.new_zeros(pad)]).reshape(-1, nested_inner)
    outer = inner.sum(1)
    p_outer = torch.where(outer > 0, outer.clamp_min(1.0) ** (1.0 - alpha), torch.zeros_like(outer))
    p_outer = p_outer / p_outer.sum()
    wi = torch.cat([w, w.new_zeros(pad)]).reshape(-1, nested_inner)
    p = p_outer[:, None] * wi / wi.sum(1, keepdim=True).clamp_min(1e-300)
    return p.reshape(-1)[: n.numel()]


def headline(diag: dict) -> dict[str, float]:
    """The scalars of a diagnostics dict that go to the history and W&B (``clusters/...``)."""
    out = {}
    for key in (
        "codes_used",
        "buffer_perplexity",
        "gini",
        "largest_share",
        "smallest_share",
        "buffer_rare_share",
        "buffer_critical_share",
        "rare_in_rare_majority",
        "nmi_family",
        "nmi_critical",
        "nmi_oracle",
    ):
        if diag.get(key) is not None:
            out[key] = float(diag[key])
    for name, d in diag.get("draws", {}).items():
        for key, value in d.items():
            if value is not None:
                out[f"{name}/{key}"] = float(value)
    return out


__all__ = ["ALPHAS", "cluster_diagnostics", "gini", "headline", "normalized_mutual_info"]
