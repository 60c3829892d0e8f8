"""compact - X over training seeds for every committed ladder: intervals that carry training-seed variance.

    python scripts/seed_level.py [--out docs/results/seed-level/ladders.json]

Reads each ladder's cells (`docs/results/ladder-*/cells/<variant>-s<seed>.json.gz`, all on the same episode
seeds) and, for every variant with a cell, compares `compact` against it with
`memdrive.metrics.seed_level_difference`: the difference of the means over training seeds, with a 95% interval
from a bootstrap that resamples training seeds and episodes (docs/metrics.md). `scripts/tables.py` renders the
file in docs/findings.md.
"""

from __future__ import annotations

import argparse
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

from memdrive.metrics import seed_level_difference

from compact_agent.io import read_json, write_json

ROOT = Path(__file__).resolve().parents[1]
LADDERS = ("ladder-oc", "ladder-oc-l1x8", "ladder-aws", "ladder-ul")
METRICS = ("success_rate", "go_sr")
CELL = re.compile(r"^(?P<variant>[a-z-]+)-s(?P<seed>\d+)\.json\.gz$")


def ladder_cells(folder: Path) -> dict[str, dict[int, list[dict[str, Any]]]]:
    """variant -> training seed -> episode records, for the plain cells of one ladder (no interventions)."""
    cells: dict[str, dict[int, list[dict[str, Any]]]] = defaultdict(dict)
    for path in sorted((folder / "cells").glob("*-s*.json.gz")):
        m = CELL.match(path.name)
        if m and not m["variant"].startswith("baseline"):
            cells[m["variant"]][int(m["seed"])] = read_json(path)["records"]
    return dict(cells)


def compare_ladder(folder: Path, reference: str = "compact") -> dict[str, Any]:
    """reference - variant over training seeds, for every other variant of one ladder."""
    cells = ladder_cells(folder)
    ref = cells[reference]
    out: dict[str, Any] = {"reference": reference, "train_seeds": {v: sorted(row) for v, row in cells.items()},
                           "comparisons": {}}
    for variant, row in cells.items():
        if variant != reference:
            out["comparisons"][variant] = {m: seed_level_difference(list(ref.values()), list(row.values()), m)
                                           for m in METRICS}
    return out


def main() -> None:
    """Write the comparisons of every ladder to one JSON file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs/results/seed-level/ladders.json"))
    args = ap.parse_args()
    result = {}
    for name in LADDERS:
        settings = read_json(ROOT / "docs/results" / name / "ladder.json")
        result[name] = {"env": settings["recipe"]["env"], "episodes": settings.get("episodes"),
                        "seed": settings.get("seed"), **compare_ladder(ROOT / "docs/results" / name)}
        print(name, {v: round(100 * c["success_rate"]["diff"], 1) for v, c in result[name]["comparisons"].items()})
    write_json(args.out, result)


if __name__ == "__main__":
    main()
