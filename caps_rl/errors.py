"""The one error type of a bad setting, shared by every layer that checks one."""

from __future__ import annotations

import math


class ConfigError(ValueError):
    """A bad config value; the message starts with the dotted key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


def check_number(
    key: str,
    value,
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    integer: bool = False,
) -> None:
    """``value`` a finite number (an integer if ``integer``; never a bool) within the bounds
    (closed unless ``lo_open`` / ``hi_open``), else a ConfigError naming ``key`` and the value."""
    kind = "an integer" if integer else "a number"
    ok_type = isinstance(value, int) if integer else isinstance(value, (int, float))
    if isinstance(value, bool) or not ok_type:
        raise ConfigError(key, f"must be {kind}, got {value!r}")
    if not integer and not math.isfinite(value):
        raise ConfigError(key, f"must be finite, got {value!r}")
    if lo is not None and (value <= lo if lo_open else value < lo):
        raise ConfigError(key, f"must be {'>' if lo_open else '>='} {lo}, got {value!r}")
    if hi is not None and (value >= hi if hi_open else value > hi):
        raise ConfigError(key, f"must be {'<' if hi_open else '<='} {hi}, got {value!r}")


def check_int(key: str, value, lo: int) -> None:
    """``value`` an integer (not a bool) >= ``lo``, else a ConfigError naming ``key``."""
    check_number(key, value, lo, integer=True)
