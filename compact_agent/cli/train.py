"""`compact-agent train RECIPE` (a file or a shipped name): runs `compact_agent.train.pipeline.train`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from compact_agent.io import atomic_write_text

# Only light imports at module level: `compact-agent --help` builds every subcommand's parser.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `compact-agent train`."""
    parser.add_argument("recipe", help="YAML recipe file, or the name of a shipped recipe (`compact-agent recipes` "
                                       "lists them; docs/training.md)")
    parser.add_argument("--out", default=None, help="run directory (default: runs/<recipe name>)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a recipe value, e.g. --set bc.lr=1e-3 (repeatable)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its latest checkpoint")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", default=None, metavar="PATH", help="also write the run summary here")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"],
                        help="where the model trains (default cpu; environments always step on the CPU)")


def run(args: argparse.Namespace) -> int:
    """Entry point of `compact-agent train`."""
    from compact_agent.train.recipe import load_recipe
    from compact_agent.train.shipped import resolve_recipe

    recipe = load_recipe(resolve_recipe(args.recipe), args.overrides)  # every key and value checked before any work
    out = Path(args.out) if args.out else Path("runs") / recipe.name
    from compact_agent.train.pipeline import format_summary, train

    summary = train(recipe, out, resume=args.resume, progress=not args.no_progress, device=args.device)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(args.json, json.dumps(summary, indent=1))
    print(format_summary(summary))
    return 0
