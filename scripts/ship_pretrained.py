"""Copy trained ladder cells into the package as pretrained policies (weights + config only).

    python scripts/ship_pretrained.py --ladder runs/ladder-oc --prefix oc [--cells compact-s0 short-s0 ...]
    python scripts/ship_pretrained.py --run runs/oc-ppo --checkpoint ppo-best --name oc-compact-ppo-s0
    python scripts/ship_pretrained.py --run RESULTS_DIR/occluded_crossing/s1 --checkpoint ppo-best --name occluded-crossing-s1

The second form ships one checkpoint of a `compact-agent train` run (e.g. the PPO iterate chosen on
validation seeds) with the held-out results of its final evaluation (`eval/<env>/<label>.json`), from the run
directory or from the results folder `scripts/v1_cells.sh` writes for a cell (`weights/<tag>`, `<label>.json.gz`).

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
    from compact_agent.io import write_json

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ladder", type=Path, help="a `bench ladder` output directory")
    p.add_argument("--prefix", help="name prefix, e.g. oc for OccludedCrossing")
    p.add_argument("--cells", nargs="*", default=None, help="cell names (default: every trained cell)")
    p.add_argument("--run", type=Path, help="a `compact-agent train` run directory (instead of --ladder)")
    p.add_argument("--checkpoint", default="final", help="--run: checkpoint tag (final, ppo-best, bc)")
    p.add_argument("--name", help="--run: the pretrained name")
    args = p.parse_args(argv)
    if args.run is not None:
        if not args.name:
            p.error("--run needs --name")
        return ship_run(args.run, args.checkpoint, args.name)
    if args.ladder is None or not args.prefix:
        p.error("give --ladder and --prefix, or --run, --checkpoint and --name")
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
        size = _copy_weights(src, name)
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


def _copy_weights(src: Path, name: str) -> int:
    """Copy config + weights of checkpoint `src` to DEST/name (via a temporary dir); return the bytes."""
    from compact_agent.io import write_checksums

    out, tmp = DEST / name, DEST / f".{name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for f in ("config.json", "model.safetensors"):
        shutil.copy2(src / f, tmp / f)
    write_checksums(tmp, ["config.json", "model.safetensors"])
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return sum(f.stat().st_size for f in out.iterdir())


def ship_run(run: Path, tag: str, name: str) -> int:
    """Ship checkpoint `tag` of a train run with the results its final evaluation recorded for it."""
    from compact_agent.io import read_json, write_json

    recipe = json.loads((run / "recipe.json").read_text())
    label = {"ppo-best": "ppo_best"}.get(tag, tag)
    env_id = recipe["env"][0]
    if (run / "weights").is_dir():  # a v1 cell's results folder (scripts/v1_cells.sh): weights/<tag>, <label>.json.gz
        src, rec = run / "weights" / tag, read_json(run / f"{label}.json")
    else:  # a run directory
        src, rec = run / "checkpoints" / tag, read_json(run / "eval" / env_id.replace("/", "_") / f"{label}.json")
    meta = json.loads((src / "metadata.json").read_text())
    size = _copy_weights(src, name)
    index_file = DEST / "index.json"
    index = json.loads(index_file.read_text()) if index_file.is_file() else {}
    index[name] = {
        "env": env_id, "variant": recipe["variant"], "train_seed": recipe["seed"], "recipe": recipe,
        "commit": meta.get("git_commit") or "unknown", "checkpoint": tag,
        "results": {k: rec[k] for k in ("episodes", "seed", "metrics", "ci95", "counts")},
        "outcomes": {"seeds": [rec["records"][0]["seed"], rec["records"][-1]["seed"]],
                     "success": "".join("1" if r["success"] else "0" for r in rec["records"])},
    }
    write_json(index_file, dict(sorted(index.items())))
    print(f"{name}: {size / 1e6:.2f} MB, success {100 * rec['metrics']['success_rate']:.1f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
