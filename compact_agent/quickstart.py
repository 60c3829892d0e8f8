"""`python -m compact_agent.quickstart` (what `make quickstart` runs): a small version of the whole pipeline.

1. collect an expert dataset (the shipped `quickstart` recipe, `recipes/quickstart.yaml` in the repository),
2. train COMPACT-VA on it (BC, one DAgger round) and, at the same time in a second process, the `short`
   variant (the same model with 1 s of history) the same way on the same data,
3. evaluate both, and rule-memoryless, on 100 report seeds; print the table, one line with compact's paired
   margin over each, and the wall time of each phase,
4. write a GIF of one episode of the trained policy.

`--reference` instead evaluates the reference policies (expert, rule-history, rule-memoryless) on every
scenario with a few episodes and writes one GIF per scenario: no training, about a minute.
Re-running continues an interrupted quickstart (`--resume` of each run) and reuses finished ones.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from memdrive import REFERENCE_POLICIES

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

VARIANTS = ("compact", "short")  # what the quickstart trains: the method, and the same model with 1 s of memory

# A shipped recipe's name (resolved from the package data, so it works from a wheel) or a file.
DEFAULT_RECIPE = "quickstart"
COLUMNS = ("success_rate", "go_sr", "stop_sr", "collision_rate", "violation_rate", "timeout_rate")


def _rate(res: dict[str, Any], key: str) -> str:
    value = res["metrics"].get(key)
    if value is None:
        return "-"
    ci = res.get("ci95", {}).get(key)
    if ci and ci[0] is not None and ci[1] is not None:
        return f"{100 * value:5.1f} [{100 * ci[0]:4.0f},{100 * ci[1]:4.0f}]"
    return f"{100 * value:5.1f}"


def format_table(rows: dict[str, dict[str, Any]], title: str) -> str:
    """Rows of results (label -> evaluate() output) as a text table of rates in % with 95% intervals."""
    width = 18
    lines = [title, f"{'policy':<24}" + "".join(f"{c:>{width}}" for c in COLUMNS)]
    for label, res in rows.items():
        lines.append(f"{label:<24}" + "".join(f"{_rate(res, c):>{width}}" for c in COLUMNS))
    return "\n".join(lines)


def _phase_times(out: Path) -> dict[str, float]:
    """Wall (and main-process CPU) seconds per phase of a run, summed over resumes, from metrics.jsonl."""
    from compact_agent.train.logging import read_metrics

    times: dict[str, float] = {}
    for rec in read_metrics(out):
        if "phase_wall_s" in rec:
            times[rec["phase"]] = times.get(rec["phase"], 0.0) + rec["phase_wall_s"]
            if "phase_cpu_s" in rec:
                key = f"{rec['phase']}_cpu"
                times[key] = times.get(key, 0.0) + rec["phase_cpu_s"]
        if rec["phase"] == "collect" and "wall_s" in rec:
            times["collect"] = times.get("collect", 0.0) + rec["wall_s"]
    return times


def _gif(env_id: str, policy: str, seed: int, path: Path) -> Path:
    from compact_agent.runners.render import render_episodes, write_gif

    frames, fps = render_episodes(env_id, policy, seed=seed, episodes=1)
    return write_gif(path, frames, fps)


def reference(out: Path, episodes: int, seed: int, gif: bool, workers: int) -> int:
    """Evaluate the reference policies on every scenario and write one GIF per scenario."""
    import memdrive

    from compact_agent.runners.evaluate import evaluate

    out.mkdir(parents=True, exist_ok=True)
    for env_id in memdrive.ENV_IDS:
        rows = {p: evaluate(env_id, p, episodes=episodes, seed=seed, workers=workers, progress=False)
                for p in REFERENCE_POLICIES}
        print(format_table(rows, f"\n{env_id}  ({episodes} episodes, seeds {seed}..{seed + episodes - 1})"))
        if gif:
            name = env_id.split("/")[-1].split("-")[0].lower()
            print(f"wrote {_gif(env_id, 'expert', seed, out / f'{name}_expert.gif')}")
    return 0


def quickstart(recipe_name: str | Path, out: Path, overrides: list[str], gif: bool, progress: bool,
               pretrained_episodes: int = 100) -> dict[str, Any]:
    """Train compact and short with the recipe (file or shipped name) on shared data, evaluate; return results.

    The dataset is collected once; the two variants then train at once, one process each (one torch thread
    apiece: the machine's two cores), each logging to `OUT/<variant>.log`."""
    from compact_agent.runners.evaluate import evaluate
    from compact_agent.train.pipeline import collect_datasets, dataset_root
    from compact_agent.train.recipe import load_recipe
    from compact_agent.train.shipped import resolve_recipe

    recipe_path = resolve_recipe(recipe_name)
    t_start = time.perf_counter()
    base_overrides = [f"dataset.root={out / 'data'}", *overrides]
    recipe = load_recipe(recipe_path, base_overrides)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{recipe.dataset.episodes} {recipe.dataset.policy} episodes per env in {dataset_root(recipe, out)} "
          "(collected if missing)", flush=True)
    collect_datasets(recipe, out, progress=progress)
    collect_s = time.perf_counter() - t_start
    runs = {v: out / v for v in VARIANTS}
    _train_variants(recipe_path, runs, base_overrides)
    train_s = time.perf_counter() - t_start - collect_s
    if recipe.threads:  # as train() does: also for the evaluation workers spawned below
        import torch

        torch.set_num_threads(recipe.threads)
        os.environ["OMP_NUM_THREADS"] = str(recipe.threads)
    ev = recipe.eval
    trained = "BC+DAgger+PPO" if recipe.ppo.frames else "BC+DAgger" if recipe.dagger.rounds else "BC"
    policies = {f"{v} {trained}": f"checkpoint:{runs[v] / 'checkpoints' / 'final'}" for v in VARIANTS}
    policies.update({name: name for name in ev.baselines})
    t_eval = time.perf_counter()
    tables, margins = {}, {}
    for env_id in recipe.env:
        rows = {label: evaluate(env_id, pol, episodes=ev.episodes, seed=ev.seed, workers=ev.workers, expert=None,
                                batch=ev.batch if pol.startswith("checkpoint:") else 1, progress=progress)
                for label, pol in policies.items()}
        tables[env_id] = rows
        print(format_table(rows, f"\n{env_id}  ({ev.episodes} held-out episodes, seeds {ev.seed}.."
                                 f"{ev.seed + ev.episodes - 1}; rates in % [95% CI])"))
        margins[env_id] = paired_margins(rows, f"compact {trained}", [f"short {trained}", *ev.baselines])
        print(margin_line(f"compact {trained}", margins[env_id]))
    eval_s = time.perf_counter() - t_eval
    pretrained_rows = _pretrained_tables(recipe.env, pretrained_episodes, ev.seed, progress)
    times = {"collect": collect_s, "train (both variants at once)": train_s, "evaluation": eval_s}
    print("\nwall time (s): " + ", ".join(f"{k} {v:.0f}" for k, v in times.items())
          + f"; total {time.perf_counter() - t_start:.0f}")
    if gif:
        env_id = recipe.env[0]
        name = env_id.split("/")[-1].split("-")[0].lower()
        print(f"wrote {_gif(env_id, policies[f'compact {trained}'], ev.seed, out / f'{name}_compact.gif')}")
    result = {"tables": {e: {k: {"metrics": r["metrics"], "ci95": r.get("ci95")} for k, r in rows.items()}
                         for e, rows in tables.items()},
              "pretrained": {e: {k: {"metrics": r["metrics"], "ci95": r.get("ci95")} for k, r in rows.items()}
                             for e, rows in pretrained_rows.items()},
              "margins": margins, "phase_wall_s": {v: _phase_times(p) for v, p in runs.items()}, "wall_s": times,
              "total_wall_s": time.perf_counter() - t_start}
    from compact_agent.io import atomic_write_text

    atomic_write_text(out / "quickstart.json", json.dumps(result, indent=1))
    return result


def _train_variants(recipe_path: Path | Traversable, runs: dict[str, Path], overrides: list[str]) -> None:
    """Train every variant at once, one `compact-agent train` process each (resumed where one was started,
    skipped where one finished); a failed run stops the quickstart with its log's last lines."""
    import subprocess

    procs = {}
    for variant, run_dir in runs.items():
        if (run_dir / "summary.json").is_file():
            print(f"{variant}: reusing the finished run in {run_dir}")
            continue
        # Evaluation is done afterwards, once, on the same seeds for every policy.
        sets = [*overrides, f"variant={variant}", f"name=quickstart-{variant}", "eval.episodes=0"]
        cmd = [sys.executable, "-m", "compact_agent.cli", "train", str(recipe_path), "--out", str(run_dir),
               "--no-progress", *(a for kv in sets for a in ("--set", kv))]
        if (run_dir / "recipe.json").is_file():
            cmd.append("--resume")
        log = run_dir.with_suffix(".log")
        print(f"{variant}: training in {run_dir} (log: {log})", flush=True)
        with open(log, "a") as f:
            procs[variant] = (subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT), log)
    failed = []
    for variant, (proc, log) in procs.items():
        if proc.wait() != 0:
            failed.append(f"{variant} (exit {proc.returncode}): " + " | ".join(log.read_text().splitlines()[-3:]))
    if failed:
        raise ValueError("training failed: " + "; ".join(failed))


def paired_margins(rows: dict[str, dict[str, Any]], label: str, others: list[str]) -> dict[str, dict[str, Any]]:
    """The trained compact policy's success minus each other row's, paired by episode seed (with a 95% interval)."""
    from memdrive.metrics import paired_difference

    return {other: paired_difference(rows[label]["records"], rows[other]["records"], "success_rate")
            for other in others}


def margin_line(label: str, margins: dict[str, dict[str, Any]], target: float = 0.15) -> str:
    """One line under the table: compact's margin over each other policy and whether it meets the target."""
    def cell(d: dict[str, Any]) -> str:
        if d["diff"] is None:
            return "- (no pairs)"
        ci = "" if d["ci95"] is None else f" [{100 * d['ci95'][0]:+.1f}, {100 * d['ci95'][1]:+.1f}]"
        return f"{100 * d['diff']:+.1f} points{ci}"

    parts = [f"{other} by {cell(d)}" for other, d in margins.items()]
    met = all(d["diff"] is not None and d["diff"] >= target for d in margins.values())
    return (f"{label} beats " + ", ".join(parts) + f" (success, paired by episode; target >= {100 * target:.0f} "
            f"points each: {'met' if met else 'not met'})")


def _pretrained_tables(envs: list[str], episodes: int, seed: int, progress: bool) -> dict[str, dict[str, Any]]:
    """The shipped pretrained policies of each env (trained with the full recipes) on held-out seeds."""
    from compact_agent.pretrained import index
    from compact_agent.runners.evaluate import evaluate, reference_records

    tables: dict[str, dict[str, Any]] = {}
    if not episodes:
        return tables
    for env_id in envs:
        # Training seed 0 of each variant: one row per variant keeps the quickstart to a minute or two.
        names = [n for n, rec in sorted(index().items()) if rec["env"] == env_id and rec["train_seed"] == 0]
        if not names:
            continue
        rows, ref = {}, None  # the expert's reference episodes run once per env, reused by every row
        for n in names:
            rows[f"pretrained:{n}"] = res = evaluate(env_id, f"pretrained:{n}", episodes=episodes, seed=seed,
                                                     batch=32, progress=progress, expert_records=ref)
            ref = reference_records(res)
        rows["rule-memoryless"] = evaluate(env_id, "rule-memoryless", episodes=episodes, seed=seed, progress=progress,
                                           expert_records=ref)
        tables[env_id] = rows
        print(format_table(rows, f"\n{env_id}: the shipped pretrained policies, trained with the full recipe "
                                 f"(docs/ladder.md), on {episodes} held-out episodes (seeds {seed}.."
                                 f"{seed + episodes - 1}); the smoke run above trains for minutes, these for "
                                 "10-70 minutes each on 2 CPU cores. Rates in % [95% CI]"))
    return tables


def main(argv: list[str] | None = None) -> int:
    """Entry point of `python -m compact_agent.quickstart`."""
    parser = argparse.ArgumentParser(prog="python -m compact_agent.quickstart", description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default=DEFAULT_RECIPE,
                        help="recipe file or shipped recipe name (default: the shipped quickstart)")
    parser.add_argument("--out", default="runs/quickstart", help="output directory (default runs/quickstart)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a recipe value (repeatable)")
    parser.add_argument("--reference", action="store_true",
                        help="only evaluate the reference policies on every scenario (no training)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per policy with --reference")
    parser.add_argument("--seed", type=int, default=100_000, help="first seed with --reference")
    parser.add_argument("--pretrained-episodes", type=int, default=100,
                        help="held-out episodes for the shipped pretrained policies (0: skip; default 100)")
    parser.add_argument("--no-gif", action="store_true", help="do not render GIFs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    args = parser.parse_args(argv)
    try:
        if args.reference:
            return reference(Path(args.out), args.episodes, args.seed, not args.no_gif, workers=1)
        quickstart(args.recipe, Path(args.out), args.overrides, not args.no_gif, not args.no_progress,
                   pretrained_episodes=args.pretrained_episodes)
    except (ValueError, FileNotFoundError) as exc:
        print(f"quickstart: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
