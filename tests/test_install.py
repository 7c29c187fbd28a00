"""The pins that keep TorchRL's C++ extension loadable: a drifting torch breaks PrioritizedSampler."""

import importlib.metadata as md

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, PrioritizedSampler, TensorDictReplayBuffer


def test_pinned_versions():
    assert md.version("torch").startswith("2.14.1")
    assert md.version("torchrl") == "0.15.0"
    assert md.version("tensordict").startswith("0.15.")
    assert md.version("highway-env") == "1.12.1"
    assert md.version("gymnasium") == "1.4.0"


def test_prioritized_sampler_segment_trees_load():
    """Builds TorchRL's PrioritizedSampler, whose segment trees live in the C++ extension."""
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(32),
        sampler=PrioritizedSampler(32, alpha=0.6, beta=0.4),
        batch_size=8,
        priority_key="td_error",
    )
    rb.extend(TensorDict({"x": torch.arange(32.0), "td_error": torch.ones(32)}, batch_size=[32]))
    idx = torch.arange(32)
    priority = torch.zeros(32)
    priority[5] = 1.0
    rb.update_priority(idx, priority)
    sample = rb.sample()
    # all mass on item 5 (others get only the sampler's eps floor)
    assert (sample["index"] == 5).float().mean() > 0.9
    assert "priority_weight" in sample.keys()
