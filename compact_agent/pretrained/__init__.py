"""Pretrained policies (weights + config only), as rl-zoo ships trained agents.

`index.json` lists each one: the env, variant, recipe, training seed, the commit it was trained at and its
held-out results (with every episode's outcome by seed). Load one by name: `compact_agent.load_pretrained(NAME)`,
`--policy pretrained:NAME`; list them: `compact-agent pretrained`.

Only the policies in `WHEEL` (each scenario's headline policy and its dense twin) ship in the wheel, which
stays under 10 MB; the rest (the ablation ladder's cells) stay in the repository, loadable by the same names
from a checkout (`pip install -e .`) or by path (`checkpoint:compact_agent/pretrained/NAME`).
"""

from __future__ import annotations

import json
from importlib import resources
from importlib.resources.abc import Traversable
from typing import Any

INDEX = "index.json"

# The names the wheel ships (pyproject.toml's package-data lists the same directories; a test checks both).
WHEEL: tuple[str, ...] = (
    "occluded-crossing", "oc-dense-s0",
    "all-way-stop", "aws-compact-s0", "aws-dense-s0",
    "unprotected-left", "unprotected-left-v2", "ul-rh-compact-ppo-s0", "ul-rh-compact-s0", "ul-dense-s0",
)


def package_root() -> Traversable:
    """The folder of the shipped policies inside the installed package."""
    return resources.files(__name__)


def index() -> dict[str, dict[str, Any]]:
    """name -> what the policy is and the held-out results it came with (every indexed policy)."""
    f = package_root() / INDEX
    return json.loads(f.read_text()) if f.is_file() else {}


def installed(name: str) -> bool:
    """Whether this install holds the policy's weights (a wheel holds only `WHEEL`; a checkout holds all)."""
    return (package_root() / name / "model.safetensors").is_file()


def pretrained_dir(name: str) -> Traversable:
    """The checkpoint directory of a pretrained policy; ValueError if unknown or not in this install."""
    names = sorted(index())
    if name not in names:
        raise ValueError(f"unknown pretrained policy {name!r}; expected one of {names} (`compact-agent pretrained`)")
    if not installed(name):
        raise ValueError(f"pretrained policy {name!r} is an ablation cell kept in the repository, not in the wheel "
                         f"(the wheel ships {list(WHEEL)}); clone the repository and `pip install -e .`, or load "
                         f"checkpoint:compact_agent/pretrained/{name} from the checkout")
    return package_root() / name
