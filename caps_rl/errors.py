"""The one error type of a bad setting, shared by every layer that checks one."""

from __future__ import annotations


class ConfigError(ValueError):
    """A bad config value; the message starts with the dotted key."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key


def check_int(key: str, value, lo: int) -> None:
    """``value`` an integer (not a bool) >= ``lo``, else a ConfigError naming ``key``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(key, f"must be an integer, got {value!r}")
    if value < lo:
        raise ConfigError(key, f"must be >= {lo}, got {value!r}")
