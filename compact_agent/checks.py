"""Argument checks shared by the public entry points (one message format for every bad count or seed)."""

from __future__ import annotations

from typing import Any


def require_int(name: str, value: Any, minimum: int) -> int:
    """Return `value` if it is an int (not a bool) >= `minimum`; else raise ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}={value!r}: expected an int >= {minimum}")
    return value
