"""`compact-agent bench ladder`: train every variant of the ablation ladder with one recipe, then evaluate.

One cell = one training run of the recipe with only `variant` and `seed` changed (same dataset under
`OUT/data`, same steps, same model width), followed by its held-out evaluation on seeds SEED..SEED+N-1.
Baselines (rule policies, the expert) are evaluated once on the same seeds. Cells are written atomically to
`OUT/cells/<variant>-s<seed>.json`; a killed sweep loses at most the cell in progress, whose training resumes
from its own checkpoints (`OUT/runs/<variant>-s<seed>`). `OUT/ladder.json` fixes the settings: `--resume`
with other settings is refused, so cells trained differently are never mixed in one table.

The summary (`OUT/summary.json`, `OUT/summary.md`) follows the paper's Table I: per training seed and pooled
(mean +- std over training seeds), each rate with its Wilson interval and counts, and paired differences by
episode seed `REF - X` for every other variant X (per training seed, bootstrap intervals).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import resource
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from memdrive import RULE_BASELINES
from memdrive.metrics import aggregate, paired_difference, seed_level_difference

from compact_agent.checks import require_int
from compact_agent.experiments.suite import PAIRED_METRICS, diff_cell, load_cell, pct, slug
from compact_agent.io import atomic_path, write_json
from compact_agent.runners.evaluate import evaluate
from compact_agent.runners.rollout import EXPERT

if TYPE_CHECKING:  # typing only: this module imports torch lazily
    from compact_agent.model.backbone import CompactVA

LADDER_VERSION = 1
# Table I columns: metric key, header (rates in %, errors in m / s).
COLUMNS: tuple[tuple[str, str], ...] = (
    ("go_sr", "Go SR"), ("stop_sr", "Stop SR"), ("roll_through_rate", "roll-through"),
    ("stop_pos_err_m", "stop pos err (m)"), ("stop_dur_err_s", "stop dur err (s)"),
    ("success_rate", "success"), ("collision_rate", "collision"), ("violation_rate", "violation"),
    ("timeout_rate", "timeout"),
)
MEANS = ("stop_pos_err_m", "stop_dur_err_s")
# Compared over training seeds (the bootstrap resamples training seeds too): the two headline rates.
SEED_LEVEL_METRICS: tuple[str, ...] = ("success_rate", "go_sr")


def cell_name(variant: str, train_seed: int) -> str:
    """The name of a training cell (its run directory and cell file)."""
    return f"{variant}-s{train_seed}"


def baseline_cell_path(out: Path, name: str) -> Path:
    """The cell file of a baseline policy: `baseline-<name>.json` for plain names (rule policies), a slug plus
    a hash of the exact spec for specs with paths (`sb3:runs/sb3/x.zip`), so each stays one file in `cells/`."""
    if re.fullmatch(r"[A-Za-z0-9._-]+", name):
        return out / "cells" / f"baseline-{name}.json"
    return out / "cells" / f"baseline-{slug(name)}__{hashlib.sha1(name.encode()).hexdigest()[:8]}.json"


def cell_recipe(recipe_data: Mapping[str, Any], variant: str, train_seed: int, out: Path) -> Any:
    """The recipe of one cell: the ladder's recipe with only variant, seed, the shared dataset root and no
    in-run evaluation (the ladder evaluates every cell on the same seeds itself)."""
    from compact_agent.train.recipe import parse_recipe

    data = json.loads(json.dumps(recipe_data))
    data["variant"], data["seed"] = variant, train_seed
    data.setdefault("dataset", {})["root"] = str(out / "data")
    data.setdefault("eval", {})["episodes"] = 0
    return parse_recipe(data)


def _settings(recipe_data: Mapping[str, Any], episodes: int, seed: int) -> dict[str, Any]:
    base = {k: v for k, v in recipe_data.items() if k not in ("variant", "seed")}
    return {"version": LADDER_VERSION, "recipe": base, "episodes": episodes, "seed": seed}


def check_settings(out: Path, settings: Mapping[str, Any], resume: bool) -> None:
    """Write `OUT/ladder.json`, or refuse a run whose settings differ from the ones already there."""
    from compact_agent.train.pipeline import recipe_diff

    path = out / "ladder.json"
    if path.is_file():
        if not resume:
            raise ValueError(f"--out {str(out)!r} already holds a ladder; pass --resume to continue it")
        from compact_agent.train.recipe import with_defaults

        stored = json.loads(path.read_text())
        # Recipe keys added since the ladder started count at their defaults (`with_defaults`).
        stored["recipe"] = {k: v for k, v in with_defaults(stored.get("recipe", {})).items()
                            if k not in ("variant", "seed")}
        diff = recipe_diff(stored, json.loads(json.dumps(settings)))
        if diff:
            raise ValueError(f"--resume: the ladder in {out} was run with other settings at {diff}; "
                             "cells trained differently cannot share a table (use another --out)")
        return
    write_json(path, dict(settings))


def decision_latency_ms(model: CompactVA, reps: int = 30) -> float:
    """Median wall time of one streaming decision (batch 1, full memory) of `model`, in ms."""
    import torch

    from compact_agent.model.backbone import decision_cost_inputs

    _, inputs = decision_cost_inputs(model.cfg)
    model.eval()
    times = []
    with torch.no_grad():
        for i in range(reps + 3):
            t0 = time.perf_counter()
            model.steps(inputs["obs"], inputs["state"], inputs["is_init"])
            if i >= 3:
                times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _cost(run_dir: Path, wall: float, cpu: float) -> dict[str, Any]:
    from compact_agent.policy.saving import load_model
    from compact_agent.train.bc import codebook_stats

    model = load_model(run_dir / "checkpoints" / "final")
    cfg = model.cfg
    cost = {"train_wall_s": wall, "train_cpu_s": cpu, "memory_tokens": model.memory.n_tokens,
            "parameters": sum(p.numel() for p in model.parameters()),
            "history_frames": cfg.span, "history_s": cfg.span * cfg.dt,
            "decision_latency_ms": decision_latency_ms(model)}
    cost.update(codebook_stats(model))
    return cost


def _cpu_s() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _check_arguments(variants: Sequence[str], train_seeds: Sequence[int], episodes: int, seed: int, workers: int,
                     reference: str | None, interventions: Sequence[str], backend: str, address: str | None) -> str:
    """run_ladder's argument checks, each a one-line error before anything runs; return the reference variant."""
    from compact_agent.model.latent import INTERVENTIONS
    from compact_agent.runners.ray_backend import check_backend

    check_backend(backend, address)

    for mode in interventions:
        if mode not in INTERVENTIONS or mode == "none":
            raise ValueError(f"--interventions: {mode!r} is not one of {[m for m in INTERVENTIONS if m != 'none']}")
    from compact_agent.model.config import VARIANTS

    require_int("episodes", episodes, 1)
    require_int("seed", seed, 0)
    require_int("workers", workers, 1)
    if not variants:
        raise ValueError("--variants: expected at least one variant")
    for v in variants:
        if v not in VARIANTS:
            raise ValueError(f"--variants: unknown variant {v!r}; expected some of {list(VARIANTS)}")
    for s in train_seeds:
        require_int("train seed", s, 0)
    if len(set(variants)) != len(variants) or len(set(train_seeds)) != len(train_seeds):
        raise ValueError("--variants / --train-seeds: a value is given more than once")
    ref = reference or ("compact" if "compact" in variants else variants[0])
    if ref not in variants:
        raise ValueError(f"--reference {ref!r}: expected one of the --variants {list(variants)}")
    return ref


def _load_ladder_recipe(recipe_path: str | Path, overrides: Sequence[str]) -> tuple[str, dict[str, Any]]:
    """The recipe (a path or a shipped name, with overrides) as (its one env id, its dict)."""
    from compact_agent.train.recipe import load_recipe
    from compact_agent.train.shipped import resolve_recipe

    recipe = load_recipe(resolve_recipe(recipe_path), overrides)
    if len(recipe.env) != 1:
        raise ValueError(f"recipe env: the ladder evaluates one scenario per recipe, got {recipe.env}")
    return recipe.env[0], recipe.to_dict()


def _train_on_ray(recipe_data: Mapping[str, Any], variants: Sequence[str], train_seeds: Sequence[int], out: Path,
                  device: str, workers: int, address: str | None, progress: bool) -> dict[str, tuple[float, float]]:
    """Train the cells without a cell file as parallel Ray tasks; {cell name: (wall s, CPU s)}."""
    trained: dict[str, tuple[float, float]] = {}
    todo = [(v, s) for v in variants for s in train_seeds
            if not (out / "cells" / f"{cell_name(v, s)}.json").is_file()]
    if todo:
        # Once, before the cells train in parallel: they would race to collect the shared OUT/data.
        from compact_agent.train.pipeline import collect_datasets

        collect_datasets(cell_recipe(recipe_data, *todo[0], out), out, progress=False, backend="ray",
                         address=address)
        from compact_agent.runners.workers import run_tasks

        jobs = [(recipe_data, v, s, str(out), device, False) for v, s in todo]
        for _, (name, wall, cpu) in run_tasks(_train_cell, jobs, workers, what="ladder cell", backend="ray",
                                              address=address):
            _log(progress, f"cell {name}: trained on Ray in {wall:.0f} s")
            trained[name] = (wall, cpu)
    return trained


def _write_summary(out: Path, summary: Mapping[str, Any]) -> None:
    """OUT/summary.json and its table OUT/summary.md, each written atomically."""
    write_json(out / "summary.json", summary)
    with atomic_path(out / "summary.md") as tmp:
        tmp.write_text(format_summary(summary) + "\n")


def run_ladder(recipe_path: str | Path, variants: Sequence[str], train_seeds: Sequence[int], episodes: int,
               seed: int, out: str | Path, workers: int = 1, resume: bool = False,
               baselines: Sequence[str] = RULE_BASELINES, reference: str | None = None,
               overrides: Sequence[str] = (), progress: bool = True, batch: int = 1,
               interventions: Sequence[str] = (), device: str = "cpu", backend: str = "local",
               address: str | None = None, train_missing: bool = True) -> dict[str, Any]:
    """Train and evaluate every (variant, training seed) cell; return the summary.

    `batch` > 1 evaluates trained cells with that many envs in lockstep (same per-seed results).
    `interventions` (mean, shuffle, randomize, remove) are also evaluated on every trained `compact` cell, on
    the same seeds, as cells `compact-s<seed>-intent-<mode>`. `backend="ray"` trains the missing cells as
    parallel Ray tasks (`workers` at a time; OUT must be a directory every Ray node sees) after collecting
    the dataset once, and evaluates episodes as Ray tasks. `train_missing=False` trains nothing: the summary
    covers the complete cells only (a variant without any is left out)."""
    ref = _check_arguments(variants, train_seeds, episodes, seed, workers, reference, interventions, backend, address)
    env_id, recipe_data = _load_ladder_recipe(recipe_path, overrides)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    settings = _settings(recipe_data, episodes, seed)
    check_settings(out, settings, resume)
    eval_settings = {"version": 1, "env": env_id, "episodes": episodes, "seed": seed}

    def cell_eval(path: Path, label: str, policy: str, extra: Mapping[str, Any], intent: str = "none") -> dict[str, Any]:
        # Settings name the cell, not its absolute path: a moved OUT directory keeps its cells.
        cell = load_cell(path, {**eval_settings, "policy": label}) if path.is_file() else None
        if cell is not None:
            return cell
        res = evaluate(env_id, policy, episodes=episodes, seed=seed, workers=workers, expert=None,
                       progress=progress, batch=batch if policy.startswith("checkpoint:") else 1, intent=intent,
                       backend=backend, address=address)
        cell = {"suite": {**eval_settings, "policy": label}, **res, **extra}
        write_json(path, cell)
        return cell

    base_cells = {}
    for name in dict.fromkeys([EXPERT, *baselines]):
        _log(progress, f"baseline {name}")
        base_cells[name] = cell_eval(baseline_cell_path(out, name), name, name, {})
    cells: dict[str, dict[int, dict[str, Any]]] = {v: {} for v in variants}
    intervened: dict[str, dict[int, dict[str, Any]]] = {}
    trained = (_train_on_ray(recipe_data, variants, train_seeds, out, device, workers, address, progress)
               if backend == "ray" and train_missing else {})
    for v in variants:
        for s in train_seeds:
            name = cell_name(v, s)
            path = out / "cells" / f"{name}.json"
            run_dir = out / "runs" / name
            policy = f"checkpoint:{run_dir / 'checkpoints' / 'final'}"
            cell = load_cell(path, {**eval_settings, "policy": f"cell:{name}"}) if path.is_file() else None
            if cell is None and not train_missing:
                _log(progress, f"cell {name}: not trained (--no-train), left out")
                continue
            if cell is None:
                if name not in trained:
                    _log(progress, f"cell {name}: training in {run_dir}")
                    trained[name] = _train_cell((recipe_data, v, s, str(out), device, progress))[1:]
                wall, cpu = trained[name]
                cost = _cost(run_dir, wall, cpu)
                cost["resumed"] = (run_dir / "metrics.jsonl").is_file() and _was_resumed(run_dir)
                cell = cell_eval(path, f"cell:{name}", policy, {"variant": v, "train_seed": s, "cost": cost})
            _log(progress, f"cell {name}: success {pct(cell['metrics']['success_rate'])}%")
            cells[v][s] = cell
            if v == "compact":
                for mode in interventions:
                    iname = f"{name}-intent-{mode}"
                    icell = cell_eval(out / "cells" / f"{iname}.json", f"cell:{iname}", policy,
                                      {"variant": v, "train_seed": s, "intent": mode}, intent=mode)
                    intervened.setdefault(mode, {})[s] = icell
    cells = {v: row for v, row in cells.items() if row}
    if ref not in cells:
        raise ValueError(f"--no-train: the reference variant {ref!r} has no complete cell in {out}")
    summary = summarise(cells, base_cells, ref, env_id, episodes, seed)
    summary["interventions"] = summarise_interventions(cells.get("compact", {}), intervened, base_cells)
    summary["settings"] = settings
    _write_summary(out, summary)
    return summary


def _train_cell(job: tuple[Mapping[str, Any], str, int, str, str, bool]) -> tuple[str, float, float]:
    """One cell's training (in the driver, or as a Ray task): returns its name, wall and CPU seconds."""
    from compact_agent.train.pipeline import train

    recipe_data, variant, seed, out, device, progress = job
    name = cell_name(variant, seed)
    t0, c0 = time.perf_counter(), _cpu_s()
    train(cell_recipe(recipe_data, variant, seed, Path(out)), Path(out) / "runs" / name, resume=True,
          progress=progress, device=device)
    return name, time.perf_counter() - t0, _cpu_s() - c0


def _was_resumed(run_dir: Path) -> bool:
    from compact_agent.train.logging import read_metrics

    return bool(read_metrics(run_dir, "resume"))


def _log(enabled: bool, msg: str) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


def summarise(cells: Mapping[str, Mapping[int, Mapping[str, Any]]], base_cells: Mapping[str, Mapping[str, Any]],
              reference: str, env_id: str, episodes: int, seed: int) -> dict[str, Any]:
    """Per cell metrics (counts, intervals), pooled mean/std over training seeds, paired REF - X by seed."""
    expert = base_cells[EXPERT]["records"] if EXPERT in base_cells else None
    per_seed = {v: {str(s): {**aggregate(c["records"], expert), "cost": c.get("cost", {})}
                    for s, c in row.items()} for v, row in cells.items()}
    baselines = {n: aggregate(c["records"], expert) for n, c in base_cells.items()}
    pooled: dict[str, dict[str, Any]] = {}
    for v, row in per_seed.items():
        pooled[v] = {"n_seeds": len(row)}  # training seeds; a metric's own n_seeds counts those where it is defined
        for m, _ in COLUMNS:
            vals = [a["metrics"][m] for a in row.values() if a["metrics"][m] is not None]
            pooled[v][m] = {"mean": statistics.fmean(vals) if vals else None,
                            "std": statistics.stdev(vals) if len(vals) > 1 else None, "n_seeds": len(vals)}
        costs = [a["cost"] for a in row.values() if a["cost"]]
        pooled[v]["cost"] = {k: costs[0][k] for k in ("memory_tokens", "parameters", "history_frames", "history_s")
                             if costs and k in costs[0]}
        if costs:
            pooled[v]["cost"]["decision_latency_ms"] = statistics.median(c["decision_latency_ms"] for c in costs)
            pooled[v]["cost"]["train_wall_s"] = statistics.fmean(c["train_wall_s"] for c in costs)
    paired: dict[str, dict[str, Any]] = {}
    for v, cell_row in cells.items():
        if v == reference:
            continue
        paired[v] = {}
        for s, c in cell_row.items():
            if s in cells[reference]:
                ref_recs = cells[reference][s]["records"]
                paired[v][str(s)] = {m: paired_difference(ref_recs, c["records"], m, expert) for m in PAIRED_METRICS}
    # Over training seeds: each variant's cells as one sample of training seeds (see docs/metrics.md).
    seed_level = {v: {m: seed_level_difference([c["records"] for c in cells[reference].values()],
                                               [c["records"] for c in row.values()], m, expert)
                      for m in SEED_LEVEL_METRICS}
                  for v, row in cells.items() if v != reference and row and cells.get(reference)}
    return {"env": env_id, "episodes": episodes, "seed": seed, "seeds": [seed, seed + episodes - 1],
            "reference": reference, "variants": list(cells), "per_seed": per_seed, "pooled": pooled,
            "baselines": baselines, "paired": paired, "paired_direction": f"{reference} - variant, by episode seed",
            "seed_level": seed_level}


def summarise_interventions(plain: Mapping[int, Mapping[str, Any]], intervened: Mapping[str, Mapping[int, Any]],
                            base_cells: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Per intervention and training seed: metrics and the paired difference `mode - none` by episode seed."""
    expert = base_cells[EXPERT]["records"] if EXPERT in base_cells else None
    out: dict[str, Any] = {}
    for mode, row in intervened.items():
        out[mode] = {}
        for s, cell in row.items():
            if s not in plain:
                continue
            out[mode][str(s)] = {**aggregate(cell["records"], expert),
                                 "paired": {m: paired_difference(cell["records"], plain[s]["records"], m, expert)
                                            for m in PAIRED_METRICS}}
    return out


def _value(agg: Mapping[str, Any], m: str) -> str:
    value, ci, (num, den) = agg["metrics"][m], agg["ci95"][m], agg["counts"][m]
    if value is None:
        return f"- (0/{den})"
    if m in MEANS:
        return f"{value:.2f} [{ci[0]:.2f}, {ci[1]:.2f}] (n={num})" if ci else f"{value:.2f} (n={num})"
    return f"{pct(value)} [{pct(ci[0])}, {pct(ci[1])}] ({num}/{den})"


def _pooled(p: Mapping[str, Any], m: str) -> str:
    if p["mean"] is None:
        return "-"
    scale, fmt = (1, "{:.2f}") if m in MEANS else (100, "{:.1f}")
    s = fmt.format(scale * p["mean"])
    return s + (f" +- {fmt.format(scale * p['std'])}" if p["std"] is not None else "")


def format_summary(summary: Mapping[str, Any]) -> str:
    """Markdown: Table I per training seed, pooled over seeds, baselines, and the paired differences."""
    heads = [h for _, h in COLUMNS]
    lines = [f"### {summary['env']}", "",
             f"Held-out seeds {summary['seeds'][0]}..{summary['seeds'][1]} ({summary['episodes']} episodes per cell, "
             "the same seeds for every cell). Rates in %, [Wilson 95% CI], (count/population); errors with "
             "bootstrap 95% CI.", "",
             "| variant | train seed | history (s / frames) | memory tokens | " + " | ".join(heads) + " |",
             "|---|---|---|---|" + "---|" * len(heads)]
    for v, row in summary["per_seed"].items():
        for s, agg in row.items():
            c = agg["cost"]
            hist = f"{c['history_s']:g} / {c['history_frames']}" if c else "-"
            lines.append(f"| {v} | {s} | {hist} | {c.get('memory_tokens', '-')} | "
                         + " | ".join(_value(agg, m) for m, _ in COLUMNS) + " |")
    for name, agg in summary["baselines"].items():
        lines.append(f"| {name} | - | - | - | " + " | ".join(_value(agg, m) for m, _ in COLUMNS) + " |")
    lines += ["", "Pooled over training seeds (mean +- std, as the paper reports):", "",
              "| variant | seeds | memory tokens | parameters | decision latency (ms) | " + " | ".join(heads) + " |",
              "|---|---|---|---|---|" + "---|" * len(heads)]
    for v, p in summary["pooled"].items():
        c = p["cost"]
        lat = f"{c['decision_latency_ms']:.1f}" if "decision_latency_ms" in c else "-"
        lines.append(f"| {v} | {p['n_seeds']} | {c.get('memory_tokens', '-')} | {c.get('parameters', '-')} | "
                     f"{lat} | " + " | ".join(_pooled(p[m], m) for m, _ in COLUMNS) + " |")
    if summary["paired"]:
        dheads = [m for m in PAIRED_METRICS]
        lines += ["", f"Paired by episode seed, {summary['paired_direction']} (rates in points, bootstrap 95% CI):",
                  "", "| variant | train seed | " + " | ".join(dheads) + " |", "|---|---|" + "---|" * len(dheads)]
        for v, row in summary["paired"].items():
            for s, rows in row.items():
                lines.append(f"| {v} | {s} | " + " | ".join(diff_cell(rows[m], m) for m in PAIRED_METRICS) + " |")
    if summary.get("seed_level"):
        lines += ["", f"Over training seeds, {summary['reference']} - variant: the difference of the means over "
                  "training seeds; the 95% interval resamples training seeds and episodes (points):", "",
                  "| variant | training seeds (ref, variant) | " + " | ".join(SEED_LEVEL_METRICS) + " |",
                  "|---|---|" + "---|" * len(SEED_LEVEL_METRICS)]
        for v, rows in summary["seed_level"].items():
            n = rows[SEED_LEVEL_METRICS[0]]["train_seeds"]
            lines.append(f"| {v} | {n[0]}, {n[1]} | " + " | ".join(diff_cell(rows[m], m) for m in SEED_LEVEL_METRICS)
                         + " |")
    if summary.get("interventions"):
        lines += ["", "Intent interventions on the trained `compact` cells (z_skill changed at inference only), "
                  "and paired by episode seed, intervention - none (points):", "",
                  "| intervention | train seed | " + " | ".join(heads) + " | paired success | paired Go SR |",
                  "|---|---|" + "---|" * (len(heads) + 2)]
        for mode, row in summary["interventions"].items():
            for s, agg in row.items():
                lines.append(f"| {mode} | {s} | " + " | ".join(_value(agg, m) for m, _ in COLUMNS) + " | "
                             + diff_cell(agg["paired"]["success_rate"], "success_rate") + " | "
                             + diff_cell(agg["paired"]["go_sr"], "go_sr") + " |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `compact-agent bench ladder`."""
    from compact_agent.model.config import VARIANTS

    parser.add_argument("recipe", help="training recipe (YAML file or shipped name); only variant and seed change "
                                       "between cells")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), metavar="V", help="variants to train")
    parser.add_argument("--train-seeds", nargs="+", type=int, default=[0], metavar="S", help="training seeds")
    parser.add_argument("--episodes", type=int, default=500, help="held-out episodes per cell (default 500)")
    parser.add_argument("--seed", type=int, default=100_000, help="first held-out episode seed (default 100000)")
    parser.add_argument("--workers", type=int, default=1, help="evaluation worker processes")
    parser.add_argument("--batch", type=int, default=32,
                        help="envs in lockstep when evaluating trained cells (default 32; the same results as 1)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"],
                        help="where the cells train (not a setting: cells may resume on another device)")
    parser.add_argument("--interventions", nargs="*", default=[], metavar="MODE",
                        help="intent interventions evaluated on every compact cell: mean shuffle randomize remove")
    parser.add_argument("--baselines", nargs="*", default=list(RULE_BASELINES),
                        help="reference policies evaluated once on the same seeds (the expert always is)")
    parser.add_argument("--reference", default=None, help="variant the others are paired against (default compact)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="recipe override for every cell (e.g. ppo.frames=0)")
    parser.add_argument("--out", required=True, metavar="DIR", help="runs, cells, summary.json and summary.md")
    parser.add_argument("--json", metavar="PATH", help="also write the summary JSON here")
    parser.add_argument("--resume", action="store_true", help="continue the ladder in DIR (same settings)")
    parser.add_argument("--no-progress", action="store_true", help="no progress output")
    parser.add_argument("--no-train", action="store_true",
                        help="train nothing: summarise the complete cells (with --resume), evaluating only "
                             "the interventions of complete compact cells")
    from compact_agent.runners.ray_backend import add_backend_arguments

    add_backend_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run `compact-agent bench ladder` and print the Markdown summary."""
    summary = run_ladder(args.recipe, args.variants, args.train_seeds, args.episodes, args.seed, args.out,
                         workers=args.workers, resume=args.resume, baselines=args.baselines,
                         reference=args.reference, overrides=args.set, progress=not args.no_progress,
                         batch=args.batch, interventions=args.interventions, device=args.device,
                         backend=args.backend, address=args.address, train_missing=not args.no_train)
    if args.json:
        write_json(args.json, summary)
    print(format_summary(summary))
    return 0
