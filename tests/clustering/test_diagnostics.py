"""cluster_diagnostics against a case computed by hand, NMI against scikit-learn."""

from __future__ import annotations

import math

import pytest
import torch
from sklearn.metrics import normalized_mutual_info_score

from caps_rl.clustering.diagnostics import (
    cluster_diagnostics,
    gini,
    headline,
    normalized_mutual_info,
)

CRUISE, STALLED = 0, 6  # FAMILIES.index: a common and a rare family


def h(*p: float) -> float:
    return -sum(x * math.log(x) for x in p)


def test_hand_computed_case():
    # cluster 0: six cruise samples; cluster 1: two critical stalled-vehicle samples; cluster 2:
    # one critical stalled-vehicle and one cruise sample; one unlabelled sample (left out)
    ids = torch.tensor([0, 0, 0, 0, 0, 0, 1, 1, 2, 2, -1])
    family = torch.tensor([CRUISE] * 6 + [STALLED] * 3 + [CRUISE, STALLED])
    critical = torch.tensor([0] * 6 + [1, 1, 1, 0, 1])
    d = cluster_diagnostics(ids, family, critical, n_codes=64)
    assert d["samples"] == 11 and d["labelled"] == 10 and d["codes_used"] == 3
    assert d["buffer_perplexity"] == pytest.approx(math.exp(h(0.6, 0.2, 0.2)))
    assert d["gini"] == pytest.approx(8 / 30)  # sizes 2, 2, 6
    assert d["largest_share"] == pytest.approx(0.6) and d["smallest_share"] == pytest.approx(0.2)
    assert d["buffer_rare_share"] == pytest.approx(0.3)
    assert d["buffer_critical_share"] == pytest.approx(0.3)
    # per-cluster rare (and critical) shares 0, 1, 0.5; draw probability ~ n ** (1 - alpha)
    a0, a5, a1 = d["draws"]["alpha_0.0"], d["draws"]["alpha_0.5"], d["draws"]["alpha_1.0"]
    assert a0["rare_share"] == pytest.approx(0.3) and a0["rare_lift"] == pytest.approx(1.0)
    s = math.sqrt(6) + 2 * math.sqrt(2)
    assert a5["rare_share"] == pytest.approx(1.5 * math.sqrt(2) / s)
    assert a1["rare_share"] == pytest.approx(0.5) and a1["critical_share"] == pytest.approx(0.5)
    assert a1["critical_lift"] == pytest.approx(0.5 / 0.3)
    assert d["max_cluster_rare_share"] == pytest.approx(1.0)
    assert d["rare_in_rare_majority"] == pytest.approx(2 / 3)  # cluster 2 (0.5) is no majority
    # family: cruise 7, stalled 3; joint: (0, cruise) 6, (1, stalled) 2, (2, each) 1
    mi = h(0.6, 0.2, 0.2) + h(0.7, 0.3) - h(0.6, 0.2, 0.1, 0.1)
    assert d["nmi_family"] == pytest.approx(2 * mi / (h(0.6, 0.2, 0.2) + h(0.7, 0.3)))
    # critical flag: the same partition as the family here; oracle id = 2 family + critical:
    # (cruise, 0) 7, (stalled, 1) 3, the same partition again
    assert d["nmi_critical"] == pytest.approx(d["nmi_family"])
    assert d["nmi_oracle"] == pytest.approx(d["nmi_family"])
    flat = headline(d)
    assert flat["alpha_1.0/critical_lift"] == pytest.approx(0.5 / 0.3)
    assert flat["codes_used"] == 3.0


def test_oracle_ids_have_nmi_one_and_unlabelled_is_empty():
    family = torch.tensor([CRUISE, CRUISE, STALLED, STALLED, 1])
    critical = torch.tensor([0, 1, 0, 1, 0])
    d = cluster_diagnostics(2 * family + critical, family, critical, n_codes=22)
    assert d["nmi_oracle"] == pytest.approx(1.0) and d["gini"] == pytest.approx(0.0)
    empty = cluster_diagnostics(torch.full((3,), -1), family[:3], critical[:3], n_codes=8)
    assert empty["codes_used"] == 0 and empty["buffer_perplexity"] is None
    with pytest.raises(ValueError, match="one entry per sample"):
        cluster_diagnostics(torch.zeros(2), family, critical, n_codes=8)


def test_nmi_matches_scikit_learn_and_gini_bounds():
    g = torch.Generator().manual_seed(0)
    a = torch.randint(0, 7, (400,), generator=g)
    b = (a + torch.randint(0, 3, (400,), generator=g)) % 5
    assert normalized_mutual_info(a, b) == pytest.approx(
        normalized_mutual_info_score(a.numpy(), b.numpy())
    )
    assert gini(torch.tensor([0.0, 0.0, 0.0, 10.0])) == pytest.approx(0.75)
    assert gini(torch.ones(5)) == pytest.approx(0.0)
