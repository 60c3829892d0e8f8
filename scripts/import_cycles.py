"""The import graph's house rules: no cycles, and no arrow up: model < policy < runners < data < train/bench/CLI.

Every import counts, at any level (lazy and TYPE_CHECKING imports too).

    python scripts/import_cycles.py      # exit 1 if there is a cycle or an arrow up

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


def cycles() -> list[list[str]]:
    """The strongly connected components of more than one module (each holds at least one import cycle)."""
    edges = module_imports()
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    out: list[list[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm; the graph is a few dozen modules deep at most
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


# Floors, bottom to top: a module may import its own floor and the floors below, never one above.
FLOORS = ("compact_agent.model", "compact_agent.policy", "compact_agent.runners", "compact_agent.data")
TOP = ("compact_agent.train", "compact_agent.bench", "compact_agent.experiments", "compact_agent.cli",
       "compact_agent.__main__", "compact_agent.quickstart")


def floor(module: str) -> int:
    """0: plumbing (io, seeds, checks, pretrained, memdrive); 1-4: model, policy, runners, data; 5: the top floor."""
    def within(prefixes: tuple[str, ...]) -> bool:
        return any(module == p or module.startswith(p + ".") for p in prefixes)

    if within(TOP):
        return len(FLOORS) + 1
    for i, prefix in enumerate(FLOORS):
        if within((prefix,)):
            return i + 1
    return 0


def arrows_up() -> list[tuple[str, str]]:
    """(a, b): a module importing one on a higher floor (e.g. the model importing a policy face, or a runner
    importing the training pipeline)."""
    edges = module_imports()
    return sorted((a, b) for a in edges for b in edges[a] if floor(a) < floor(b))


def main() -> int:
    """Print cycles and arrows up; exit 1 if there are any."""
    found = [" -> ".join(c) for c in cycles()] + [f"{a} -> {b} (up)" for a, b in arrows_up()]
    for line in found:
        print(line)
    print(f"{len(cycles())} import cycles, {len(arrows_up())} arrows up")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
