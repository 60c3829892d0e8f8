"""The house rules of the layout: memdrive never imports torch or compact_agent; no two modules import each other."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

from import_cycles import arrows_up, cycles, floor, module_imports, mutual_pairs  # noqa: E402


def test_no_module_imports_one_that_imports_it_back() -> None:
    assert mutual_pairs() == [] and cycles() == []
    # The folders are floors: model < policy < runners < data < train/bench/experiments/CLI.
    assert arrows_up() == []
    assert floor("compact_agent.model.backbone") < floor("compact_agent.policy.actor") < floor(
        "compact_agent.runners.rollout") < floor("compact_agent.data.collect") < floor("compact_agent.train.bc")
    assert floor("compact_agent.io") == floor("memdrive.scenario") == 0
    assert module_imports()["compact_agent.runners.sb3"] >= {"compact_agent.runners.rollout"}  # the check sees lazy imports


def test_memdrive_never_imports_torch_or_compact_agent() -> None:
    for f in (ROOT / "envs" / "memdrive").rglob("*.py"):
        for node in ast.walk(ast.parse(f.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("torch", "compact_agent", "tensordict", "torchrl") for n in names), f


def test_no_private_name_is_imported_from_another_module() -> None:
    """A `_name` is its module's own; what another module needs is public (package, envs and scripts)."""
    found = []
    for top in ("compact_agent", "envs/memdrive", "scripts"):
        for f in (ROOT / top).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module != "__future__":
                    found += [f"{f.relative_to(ROOT)}: {node.module}.{a.name}" for a in node.names
                              if a.name.startswith("_") and not a.name.startswith("__")]
    assert found == []
