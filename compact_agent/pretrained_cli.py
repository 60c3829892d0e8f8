"""`compact-agent pretrained [NAME]`: list the shipped pretrained policies, or show one."""

from __future__ import annotations

import argparse
import json


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`pretrained [NAME]`."""
    parser.add_argument("name", nargs="?", help="show this policy's record (recipe, commit, held-out results)")


def run(args: argparse.Namespace) -> int:
    """Print one line per shipped policy, or one policy's whole record as JSON."""
    from compact_agent.pretrained import index, pretrained_dir

    entries = index()
    if args.name:
        pretrained_dir(args.name)  # the one-line error for an unknown name
        rec = {k: v for k, v in entries[args.name].items() if k != "outcomes"}
        print(json.dumps(rec, indent=1))
        return 0
    print(f"{'name':<28}{'env':<30}{'variant':<14}{'seed':>5}  {'success':>8} {'Go SR':>7}  commit")
    for name, e in sorted(entries.items()):
        m = e["results"]["metrics"]
        go = "-" if m.get("go_sr") is None else f"{100 * m['go_sr']:.1f}%"  # no stop sign: no Go SR
        print(f"{name:<28}{e['env']:<30}{e['variant']:<14}{e['train_seed']:>5}  {100 * m['success_rate']:>7.1f}% "
              f"{go:>7}  {e['commit'][:10]}")
    print(f"({len(entries)} policies; evaluate one: compact-agent eval --env ENV --policy pretrained:NAME "
          "--episodes 500 --seed 100000 --batch 16)")
    return 0
