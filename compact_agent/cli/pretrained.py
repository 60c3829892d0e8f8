"""`compact-agent pretrained [NAME]`: list the shipped pretrained policies, or show one's model card."""

from __future__ import annotations

import argparse
import json
import struct
from pathlib import Path
from typing import Any

# Metrics on the card, in order: key, label. The rest of the record is in `--json`.
CARD_METRICS: tuple[tuple[str, str], ...] = (
    ("success_rate", "success"), ("go_sr", "Go SR"), ("stop_sr", "Stop SR"), ("collision_rate", "collision"),
    ("violation_rate", "violation"), ("timeout_rate", "timeout"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """`pretrained [NAME] [--json | --recipe]`."""
    parser.add_argument("name", nargs="?", help="show this policy's model card")
    out = parser.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="with NAME: print its whole record as JSON")
    out.add_argument("--recipe", action="store_true",
                     help="with NAME: print the recipe it was trained with (a file for `compact-agent train`)")


def parameter_count(weights: Path) -> int:
    """Number of values in a safetensors file (parameters and buffers), from its header; torch-free."""
    with open(weights, "rb") as f:
        (n,) = struct.unpack("<Q", f.read(8))
        header = json.loads(f.read(n))
    total = 0
    for key, info in header.items():
        if key != "__metadata__":
            count = 1
            for s in info["shape"]:
                count *= int(s)
            total += count
    return total


def _size(directory: Path) -> int:
    return sum(p.stat().st_size for p in directory.iterdir() if p.is_file())


def model_card(name: str) -> str:
    """A short model card: scenario, variant, recipe, commit, recorded results with counts, size, how to reproduce."""
    from compact_agent.policy.scenarios import scenario_of_id
    from compact_agent.pretrained import index, pretrained_dir

    directory = Path(str(pretrained_dir(name)))  # the one-line error for an unknown name
    e = index()[name]
    res = e["results"]
    recipe = e["recipe"]
    lines = [
        f"{name}: COMPACT-VA variant {e['variant']} for {scenario_of_id(e['env'])} ({e['env']})",
        f"  recipe     {recipe.get('name')} (training seed {e['train_seed']}), "
        f"checkpoint {e.get('checkpoint', 'final')} of the run",
        f"  commit     {e['commit']}",
    ]
    if e.get("note"):
        lines.append(f"  note       {e['note']}")
    lines.append(f"  results    {res['episodes']} held-out episodes, seeds {res['seed']}..{res['seed'] + res['episodes'] - 1}"
                 " (rate [Wilson 95%] count/episodes):")
    for key, label in CARD_METRICS:
        value, ci, count = res["metrics"].get(key), res.get("ci95", {}).get(key), res.get("counts", {}).get(key)
        if value is None:
            continue
        interval = f" [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else ""
        counted = f"  {count[0]}/{count[1]}" if count else ""
        lines.append(f"    {label:<11}{100 * value:5.1f}%{interval}{counted}")
    cost = e.get("cost") or {}
    if cost.get("parameters") is not None:  # measured at training: trainable parameters
        count = f"{int(cost['parameters']):,} parameters"
    else:  # older records: every value in the weights file, the few buffers included
        count = f"{parameter_count(directory / 'model.safetensors'):,} weights (parameters and buffers)"
    lines.append(f"  size       {_size(directory) / 1e6:.2f} MB on disk, {count}")
    if cost.get("train_wall_s") is not None:
        lines.append(f"  training   {cost['train_wall_s'] / 60:.0f} min wall")
    init = recipe.get("init")
    lines += [
        "  reproduce  (on the commit above)",
        f"    compact-agent pretrained {name} --recipe > {name}.yaml",
        f"    compact-agent train {name}.yaml --out runs/{name}"
        + (f"   # starts from {init}" if init else ""),
        f"    compact-agent eval --env {e['env']} --policy checkpoint:runs/{name}/checkpoints/"
        f"{e.get('checkpoint', 'final')} --episodes {res['episodes']} --seed {res['seed']}",
        f"  use        compact_agent.load_policy('pretrained:{name}', env)  |  --policy pretrained:{name}",
    ]
    return "\n".join(lines)


def _record(name: str) -> dict[str, Any]:
    from compact_agent.pretrained import index, pretrained_dir

    pretrained_dir(name)
    return index()[name]


def run(args: argparse.Namespace) -> int:
    """Print one line per shipped policy, or one policy's card, record (`--json`) or recipe (`--recipe`)."""
    from compact_agent.pretrained import WHEEL, index, installed

    if (args.json or args.recipe) and not args.name:
        raise ValueError(f"--{'json' if args.json else 'recipe'}: expected a policy NAME (`compact-agent pretrained` lists them)")
    if args.name:
        if args.json:
            print(json.dumps(_record(args.name), indent=1))
        elif args.recipe:
            from compact_agent.train.recipe import upgrade_recipe

            # JSON is YAML: `compact-agent train` reads it (in today's schema, whatever version trained it).
            print(json.dumps(upgrade_recipe(_record(args.name)["recipe"]), indent=1))
        else:
            print(model_card(args.name))
        return 0
    entries = index()
    print(f"{'name':<28}{'env':<30}{'variant':<14}{'seed':>5}  {'success':>8} {'Go SR':>7}  {'commit':<10}  where")
    for name, e in sorted(entries.items()):
        m = e["results"]["metrics"]
        go = "-" if m.get("go_sr") is None else f"{100 * m['go_sr']:.1f}%"  # no stop sign: no Go SR
        where = "wheel" if name in WHEEL else "checkout" if installed(name) else "repository only"
        print(f"{name:<28}{e['env']:<30}{e['variant']:<14}{e['train_seed']:>5}  {100 * m['success_rate']:>7.1f}% "
              f"{go:>7}  {e['commit'][:10]}  {where}")
    print(f"({len(entries)} policies, {sum(map(installed, entries))} in this install; one's model card: compact-agent "
          "pretrained NAME; evaluate one: compact-agent eval --env ENV --policy pretrained:NAME --episodes 500 "
          "--seed 100000 --batch 16)")
    return 0
