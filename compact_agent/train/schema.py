"""A typed schema from dataclasses: YAML values coerced to the field types, range checks declared with each field.

Every error is a one-line ValueError that names the dotted key, the value and what was expected.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import field
from typing import Any


# Range checks, declared with each field: `pos` (> 0), `nonneg` (>= 0), `unit` (in [0, 1]).
def pos(default: Any) -> Any:
    """A field whose value must be > 0."""
    return field(default=default, metadata={"check": "pos"})


def nonneg(default: Any) -> Any:
    """A field whose value must be >= 0."""
    return field(default=default, metadata={"check": "nonneg"})


def unit(default: Any) -> Any:
    """A field whose value must lie in [0, 1]."""
    return field(default=default, metadata={"check": "unit"})


def one_of(default: str, choices: Sequence[str]) -> Any:
    """A string field whose value must be one of `choices`."""
    return field(default=default, metadata={"choices": tuple(choices)})


def check_bounds(spec: Any, prefix: str = "") -> None:
    """Check every field declared with `pos`, `nonneg`, `unit` or `one_of` (recursing into sections); ValueError
    naming the key."""
    for f in dataclasses.fields(spec):
        value, key = getattr(spec, f.name), f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            check_bounds(value, f"{key}.")
        choices = f.metadata.get("choices")
        if choices is not None and value not in choices:
            raise ValueError(f"{key}: expected one of {list(choices)}, got {value!r}")
        check = f.metadata.get("check")
        if check == "unit" and not 0.0 <= value <= 1.0:
            raise ValueError(f"{key}: expected a value in [0, 1], got {value!r}")
        if (check == "pos" and not value > 0) or (check == "nonneg" and not value >= 0):  # NaN fails both
            raise ValueError(f"{key}: expected {'> 0' if check == 'pos' else '>= 0'}, got {value!r}")



def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def coerce(key: str, value: Any, tp: Any) -> Any:
    """Convert `value` to type `tp` (YAML or --set input), or raise ValueError naming `key`."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(key, value, arg)
            except ValueError as exc:
                errors.append(str(exc))
        raise ValueError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if isinstance(value, str):  # a single item where a list is expected (`env: memdrive/...`)
            value = [value]
        if not isinstance(value, Sequence) or isinstance(value, str):
            raise ValueError(f"{key}: expected a list of {_type_name(item_tp)}, got {value!r}")
        return [coerce(f"{key}[{i}]", v, item_tp) for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ValueError(f"{key}: expected a mapping, got {value!r}")
        return dict(value)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no"):
            return value.lower() in ("true", "yes")
        raise ValueError(f"{key}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ValueError(f"{key}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, (float, str)):
            try:
                f = float(value)
            except ValueError:
                raise ValueError(f"{key}: expected an integer, got {value!r}") from None
            if f.is_integer():  # `1e5` in YAML is a string; accept integral floats
                return int(f)
        raise ValueError(f"{key}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ValueError(f"{key}: expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)  # PyYAML reads `1e-3` (no dot) as a string
            except ValueError:
                pass
        raise ValueError(f"{key}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ValueError(f"{key}: expected a string, got {value!r}")
    raise TypeError(f"{key}: unsupported field type {tp!r}")  # a bug in this file, not bad input


def field_types(cls: type) -> dict[str, Any]:
    """The resolved type of each field of dataclass `cls`."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def build(cls: type, data: Any, prefix: str) -> Any:
    """Build dataclass `cls` from a mapping, recursing into dataclass fields; unknown keys are refused."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{prefix or 'recipe'}: expected a mapping, got {data!r}")
    types_ = field_types(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        full = f"{prefix}{key}"
        if key not in types_:
            raise ValueError(f"unknown recipe key {full!r}; expected one of {sorted(types_)}")
        tp = types_[key]
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):
            kwargs[key] = build(tp, value if value is not None else {}, f"{full}.")
        else:
            kwargs[key] = coerce(full, value, tp)
    return cls(**kwargs)
