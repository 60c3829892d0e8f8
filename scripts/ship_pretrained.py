"""Copy trained ladder cells into the package as pretrained policies (weights + config only).

    python scripts/ship_pretrained.py --ladder runs/ladder-oc --prefix oc [--cells compact-s0 short-s0 ...]

For each cell, `<ladder>/runs/<cell>/checkpoints/final/{config.json, model.safetensors}` goes to
`compact_agent/pretrained/<prefix>-<cell>/` with its sha256 manifest, and `index.json` gets the cell's
record: env, variant, training seed, recipe, the commit it was trained at, and its held-out results. The
record includes every episode's success by seed, so a re-evaluation can be checked episode by episode.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEST = ROOT / "compact_agent" / "pretrained"


def main(argv: list[str] | None = None) -> int:
    """Ship the cells; print what was written and the total size."""
    from compact_agent.io import write_checksums, write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ladder", required=True, type=Path, help="a `bench ladder` output directory")
    p.add_argument("--prefix", required=True, help="name prefix, e.g. oc for OccludedCrossing")
    p.add_argument("--cells", nargs="*", default=None, help="cell names (default: every trained cell)")
    args = p.parse_args(argv)
    settings = json.loads((args.ladder / "ladder.json").read_text())
    cells = args.cells or sorted(f.stem for f in (args.ladder / "cells").glob("*-s*.json") if "-intent-" not in f.stem)
    index_file = DEST / "index.json"
    index = json.loads(index_file.read_text()) if index_file.is_file() else {}
    total = 0
    for cell in cells:
        rec = json.loads((args.ladder / "cells" / f"{cell}.json").read_text())
        src = args.ladder / "runs" / cell / "checkpoints" / "final"
        meta = json.loads((src / "metadata.json").read_text())
        name = f"{args.prefix}-{cell}"
        out = DEST / name
        tmp = DEST / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        for f in ("config.json", "model.safetensors"):
            shutil.copy2(src / f, tmp / f)
        write_checksums(tmp, ["config.json", "model.safetensors"])
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
        size = sum(f.stat().st_size for f in out.iterdir())
        total += size
        index[name] = {
            "env": rec["env"], "variant": rec["variant"], "train_seed": rec["train_seed"],
            "recipe": {**settings["recipe"], "variant": rec["variant"], "seed": rec["train_seed"]},
            "commit": meta.get("git_commit") or "unknown", "cost": rec.get("cost", {}),
            "results": {k: rec[k] for k in ("episodes", "seed", "metrics", "ci95", "counts")},
            "outcomes": {"seeds": [rec["records"][0]["seed"], rec["records"][-1]["seed"]],
                         "success": "".join("1" if r["success"] else "0" for r in rec["records"])},
        }
        print(f"{name}: {size / 1e6:.2f} MB, success {100 * rec['metrics']['success_rate']:.1f}%")
    write_json(index_file, dict(sorted(index.items())))
    print(f"{len(cells)} policies, {total / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
