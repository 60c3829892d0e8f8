"""Pretrained policies that ship with the package (weights + config only), as rl-zoo ships trained agents.

`index.json` lists each one: the env, variant, recipe, training seed, the commit it was trained at and its
held-out results (the row of docs/ladder.md it comes from, with every episode's outcome by seed). Load one by
name: `compact_agent.load_pretrained(NAME)`, `--policy pretrained:NAME`; list them: `compact-agent pretrained`.
"""

from __future__ import annotations

import json
from importlib import resources
from importlib.resources.abc import Traversable
from typing import Any

INDEX = "index.json"


def _root() -> Traversable:
    return resources.files(__name__)


def index() -> dict[str, dict[str, Any]]:
    """name -> what the shipped policy is and the held-out results it came with."""
    f = _root() / INDEX
    return json.loads(f.read_text()) if f.is_file() else {}


def pretrained_dir(name: str) -> Traversable:
    """The checkpoint directory of a shipped policy; ValueError listing the names if unknown."""
    names = sorted(index())
    if name not in names:
        raise ValueError(f"unknown pretrained policy {name!r}; expected one of {names} (`compact-agent pretrained`)")
    return _root() / name
