"""PER baseline: TorchRL's `PrioritizedSampler` with the per-sample imitation loss as priority.

New samples enter at the running maximum priority (TorchRL's default), so each is drawn soon; after
every stage II step the drawn samples' priorities become their current imitation loss.
"""

from __future__ import annotations

import torch
from torchrl.data import PrioritizedSampler

PER_ALPHA = 0.6  # priority exponent (Schaul et al. 2016, proportional variant)
PER_BETA = 0.4  # importance-weight exponent
PER_EPS = 1e-6  # added to every priority so that no sample becomes undrawable


def make_per_sampler(
    capacity: int, alpha: float = PER_ALPHA, beta: float = PER_BETA, eps: float = PER_EPS
):
    return PrioritizedSampler(capacity, alpha=alpha, beta=beta, eps=eps)


def update_loss_priority(rb, index: torch.Tensor, per_sample_loss: torch.Tensor) -> None:
    """Priorities of the drawn slots `index` := their per-sample imitation loss (>= 0, finite)."""
    loss = torch.nan_to_num(per_sample_loss.detach().float().cpu(), nan=0.0, posinf=0.0).clamp_min(
        0.0
    )
    rb.update_priority(torch.as_tensor(index).reshape(-1).cpu(), loss.reshape(-1))
