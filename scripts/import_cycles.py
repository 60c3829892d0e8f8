"""List pairs of package modules that import each other (at any level: lazy and TYPE_CHECKING imports count).

    python scripts/import_cycles.py      # exit 1 if any pair exists

Also run by tests/test_layout.py.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"compact_agent": ROOT / "compact_agent", "memdrive": ROOT / "envs" / "memdrive"}


def module_imports() -> dict[str, set[str]]:
    """module -> the package modules it imports."""
    mods: dict[str, Path] = {}
    for pkg, root in PACKAGES.items():
        for f in root.rglob("*.py"):
            rel = f.relative_to(root).with_suffix("")
            mods[".".join([pkg, *rel.parts]).removesuffix(".__init__")] = f
    edges: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module in mods and node.module != m:
                edges[m].add(node.module)
            elif isinstance(node, ast.Import):
                edges[m].update(a.name for a in node.names if a.name in mods and a.name != m)
    return edges


def mutual_pairs() -> list[tuple[str, str]]:
    """Pairs (a, b) with a importing b and b importing a."""
    edges = module_imports()
    return sorted({tuple(sorted((a, b))) for a in edges for b in edges[a] if a in edges.get(b, ())})


def main() -> int:
    """Print the pairs; exit 1 if there are any."""
    pairs = mutual_pairs()
    for a, b in pairs:
        print(f"{a} <-> {b}")
    print(f"{len(pairs)} mutual imports")
    return 1 if pairs else 0


if __name__ == "__main__":
    sys.exit(main())
