"""caps-rl: continual DAgger training of driving planners with CAPS (Context-Aware Priority Sampling).

The public entry points are imported lazily so that `import caps_rl.sim` does not pay for torchrl.
"""

from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {"CAPSPrioritizedSampler": "caps_rl.data.sampler"}

__all__ = ["CAPSPrioritizedSampler", "__version__"]


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'caps_rl' has no attribute {name!r}")
