"""`compact-agent recipes [NAME]`: list the shipped training recipes, or print one of them."""

from __future__ import annotations

import argparse
import sys

# Only the light recipe module: listing recipes must not import torch.


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `compact-agent recipes`."""
    parser.add_argument("name", nargs="?", default=None,
                        help="print this shipped recipe's YAML (save it to a file to edit it); "
                             "without NAME list them all")


def describe(text: str) -> str:
    """The first comment line of a recipe's YAML (its one-line description), or '' if it has none."""
    for line in text.splitlines():
        if line.lstrip().startswith("#"):
            return line.lstrip().lstrip("#").strip()
    return ""


def run(args: argparse.Namespace) -> int:
    """Entry point of `compact-agent recipes`."""
    from compact_agent.train.shipped import shipped_recipe, shipped_recipes

    if args.name is not None:
        sys.stdout.write(shipped_recipe(args.name).read_text())
        return 0
    names = shipped_recipes()
    width = max((len(n) for n in names), default=0)
    for name in names:
        print(f"{name:<{width}}  {describe(shipped_recipe(name).read_text())}")
    print("\n`compact-agent train NAME` runs one; `compact-agent recipes NAME > my.yaml` copies it to edit.")
    return 0
