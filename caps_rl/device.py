"""The torch device names a config accepts (the collectors', the trainer's, the evaluations')."""

from __future__ import annotations

DEVICES = "cpu, cuda[:n], mps"  # the device names a config accepts


def is_device(name) -> bool:
    """A device name of DEVICES (the index of cuda:n is checked where the device is used)."""
    return isinstance(name, str) and (name == "cpu" or name.startswith(("cuda", "mps")))
