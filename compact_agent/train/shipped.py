"""The recipes that ship with the package (`compact_agent.recipes`, the repository's `recipes/`), by name."""

from __future__ import annotations

import importlib.resources
import os
from importlib.resources.abc import Traversable
from pathlib import Path

RECIPES_PACKAGE = "compact_agent.recipes"


def _recipes_dir() -> Traversable:
    """The shipped recipes: package data of `compact_agent.recipes` (the repository's `recipes/`)."""
    try:
        return importlib.resources.files(RECIPES_PACKAGE)
    except ModuleNotFoundError:
        # A checkout imported without a current install (PYTHONPATH=., or an editable install made before the
        # recipes became package data) holds the same files at the top of the source tree.
        return Path(__file__).resolve().parents[2] / "recipes"


def shipped_recipes() -> list[str]:
    """Names of the shipped recipes (`quickstart`, `occluded_crossing`, ...), sorted."""
    return sorted(e.name.removesuffix(".yaml") for e in _recipes_dir().iterdir()
                  if e.name.endswith(".yaml") and e.is_file())


def shipped_recipe(name: str) -> Traversable:
    """The shipped recipe `name` (with or without `.yaml`); ValueError listing the shipped names if unknown."""
    names = shipped_recipes()
    stem = name.removesuffix(".yaml")
    if stem not in names:
        raise ValueError(f"unknown recipe {name!r}: expected one of the shipped recipes {', '.join(names)}")
    return _recipes_dir() / f"{stem}.yaml"


def resolve_recipe(name_or_path: str | os.PathLike[str]) -> Path | Traversable:
    """An existing recipe file as is, else the shipped recipe of that bare name (`quickstart[.yaml]`)."""
    path = Path(name_or_path)
    if path.is_file():
        return path  # a file wins, so a local `quickstart.yaml` is used over the shipped one
    text, names = os.fspath(name_or_path), shipped_recipes()
    if os.sep in text or (os.altsep is not None and os.altsep in text):
        # Meant as a path: a missing file is not silently replaced by a shipped recipe of the same name.
        raise FileNotFoundError(f"recipe {text!r} does not exist; the shipped recipes, by name: {', '.join(names)}")
    stem = text.removesuffix(".yaml")
    if stem not in names:
        raise ValueError(f"recipe {text!r} is neither a file nor a shipped recipe; expected a YAML file or one of "
                         f"{', '.join(names)}")
    return _recipes_dir() / f"{stem}.yaml"
