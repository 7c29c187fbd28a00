"""Plain ``key=value`` command lines of the benchmark scripts (no Hydra: nothing to compose)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from caps_rl.sim.scenarios import FAMILIES


def parse_key_values(
    argv: Sequence[str], defaults: Mapping, minimum: Mapping | None = None
) -> dict:
    """``defaults`` updated from ``key=value`` arguments; a value takes its default's type.

    minimum: lower bounds of int keys. Bad input exits with a message naming the key and the value.
    """
    cfg = dict(defaults)
    minimum = minimum or {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or key not in defaults:
            raise SystemExit(f"bad argument {arg!r}: use key=value with key in {sorted(defaults)}")
        if isinstance(defaults[key], bool):
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"{key} must be true or false, got {value!r}")
            cfg[key] = value.lower() in ("true", "1")
        elif isinstance(defaults[key], int):
            try:
                cfg[key] = int(value)
            except ValueError:
                raise SystemExit(f"{key} must be an int, got {value!r}") from None
            if key in minimum and cfg[key] < minimum[key]:
                raise SystemExit(f"{key} must be >= {minimum[key]}, got {value!r}")
        else:
            cfg[key] = value
    return cfg


def parse_families(value: str, key: str = "families") -> list[str]:
    """``all`` or a comma list of scenario family names -> the names; bad ones exit naming them."""
    names = list(FAMILIES) if value == "all" else str(value).split(",")
    bad = [f for f in names if f not in FAMILIES]
    if bad:
        raise SystemExit(
            f"{key}={value!r}: unknown families {bad}; valid: all or a comma list of "
            f"{list(FAMILIES)}"
        )
    return names


__all__ = ["parse_families", "parse_key_values"]
