"""`compact-agent bench suite`: every policy on every scenario, on the same seeds, paired by seed.

Each (env, policy) cell is one `compact_agent.runners.evaluate.evaluate` call over seeds seed..seed+N-1, written
atomically to `OUT/cells/<env>__<policy>.json`. Cell files are the unit of resume: `--resume` keeps every cell
whose JSON is complete and was computed with the same settings, and recomputes the rest (a killed run leaves
at most a temporary file, never a half cell). The summary (`OUT/summary.json`, `OUT/summary.md`, `--json`)
has per env a table of rates with counts and Wilson 95% intervals, and paired differences against a reference
policy (`--reference`, default the first policy) with bootstrap 95% intervals.

Cells are evaluated without a side expert run. The stop duration error, which needs the expert's episode
of the same seed, is computed in the summary from the suite's own `expert` cell; without `expert` among the
policies it is reported as missing.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from memdrive.metrics import RATE_METRICS, aggregate, paired_difference

from compact_agent.checks import require_int
from compact_agent.io import atomic_path, write_json
from compact_agent.runners.evaluate import evaluate
from compact_agent.runners.rollout import EXPERT, make_env, resolve_policy

CELL_VERSION = 1
# Table columns, in order: metric key, header.
TABLE_METRICS: tuple[tuple[str, str], ...] = (
    ("success_rate", "success"),
    ("go_sr", "Go SR"),
    ("stop_sr", "Stop SR"),
    ("roll_through_rate", "roll-through"),
    ("collision_rate", "collision"),
    ("violation_rate", "violation"),
    ("timeout_rate", "timeout"),
)
# Paired differences also cover the two mean metrics.
PAIRED_METRICS: tuple[str, ...] = tuple(m for m, _ in TABLE_METRICS) + ("stop_pos_err_m", "stop_dur_err_s")


def slug(s: str) -> str:
    """A file-name-safe, readable form of a policy or env name (at most its last 60 characters)."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", s).strip("_")[-60:]


def cell_path(out: str | Path, env_id: str, policy: str) -> Path:
    """Where the cell (env_id, policy) lives under `out` (readable slug plus a hash of the exact names)."""
    digest = hashlib.sha1(f"{env_id}\0{policy}".encode()).hexdigest()[:8]
    return Path(out) / "cells" / f"{slug(env_id.split('/')[-1])}__{slug(policy)}__{digest}.json"


def _cell_settings(env_id: str, policy: str, episodes: int, seed: int) -> dict[str, Any]:
    return {"version": CELL_VERSION, "env": env_id, "policy": policy, "episodes": episodes, "seed": seed}


def load_cell(path: Path, settings: Mapping[str, Any]) -> dict[str, Any] | None:
    """The cell at `path` if it is complete for `settings`; None if absent or unreadable (to recompute).

    A readable cell computed with other settings raises ValueError: mixing them would silently break the
    pairing by seed.
    """
    try:
        with open(path) as f:
            cell = json.load(f)
    except FileNotFoundError:
        return None
    except json.JSONDecodeError:
        return None
    if not isinstance(cell, dict) or not isinstance(cell.get("suite"), dict) or "records" not in cell:
        return None
    if cell["suite"] != dict(settings):
        raise ValueError(
            f"cell {path} was computed with {cell['suite']}, expected {dict(settings)}; "
            "use another --out or drop --resume"
        )
    seeds = [r.get("seed") for r in cell["records"]]
    expected = list(range(settings["seed"], settings["seed"] + settings["episodes"]))
    if seeds != expected:
        return None
    return cell


def validate(envs: Sequence[str], policies: Sequence[str], reference: str | None) -> str:
    """Check env ids and policy names before any work (builds each policy once per env); return the reference."""
    import memdrive

    if not envs:
        raise ValueError("--envs: expected at least one env id")
    if not policies:
        raise ValueError("--policies: expected at least one policy name")
    for name, values in (("--envs", envs), ("--policies", policies)):
        dups = sorted({v for v in values if list(values).count(v) > 1})
        if dups:
            raise ValueError(f"{name}: {dups} given more than once")
    for env_id in envs:
        if env_id not in memdrive.ALL_ENV_IDS:
            raise ValueError(f"unknown env id {env_id!r}; expected one of {list(memdrive.ALL_ENV_IDS)}")
    for policy in policies:
        is_path = policy.startswith(("checkpoint:", "sb3:"))
        if not is_path and not policy.startswith("pretrained:") and policy not in memdrive.POLICY_NAMES:
            raise ValueError(
                f"unknown policy {policy!r}; expected one of {list(memdrive.POLICY_NAMES)}, "
                "'checkpoint:PATH', 'sb3:PATH' or 'pretrained:NAME'"
            )
        if is_path and not Path(policy.split(":", 1)[1]).exists():
            raise ValueError(f"policy {policy!r}: {policy.split(':', 1)[1]} does not exist")
    ref = policies[0] if reference is None else reference
    if ref not in policies:
        raise ValueError(f"--reference {ref!r}: expected one of the --policies {list(policies)}")
    # Loading each policy on each env catches mismatched spaces (an SB3 model for another obs space) now.
    for env_id in envs:
        env = make_env(env_id)
        try:
            for policy in policies:
                if policy.startswith(("checkpoint:", "sb3:", "pretrained:")):
                    resolve_policy(policy, env)
        finally:
            env.close()
    return ref


def run_suite(
    envs: Sequence[str],
    policies: Sequence[str],
    episodes: int,
    seed: int,
    out: str | Path,
    workers: int = 1,
    resume: bool = False,
    reference: str | None = None,
    json_path: str | Path | None = None,
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
) -> dict[str, Any]:
    """Evaluate every (env, policy) cell on seeds seed..seed+episodes-1, then summarise; return the summary.

    `backend="ray"` runs each cell's episodes as Ray tasks (`address`: the cluster; default a local Ray)."""
    from compact_agent.runners.ray_backend import check_backend

    check_backend(backend, address)
    require_int("episodes", episodes, 1)
    require_int("seed", seed, 0)
    require_int("workers", workers, 1)
    envs, policies = list(envs), list(policies)
    ref = validate(envs, policies, reference)
    out = Path(out)
    start = time.perf_counter()
    cells: dict[str, dict[str, dict[str, Any]]] = {}
    computed: list[list[str]] = []
    reused: list[list[str]] = []
    total = len(envs) * len(policies)
    k = 0
    for env_id in envs:
        cells[env_id] = {}
        for policy in policies:
            k += 1
            path = cell_path(out, env_id, policy)
            settings = _cell_settings(env_id, policy, episodes, seed)
            cell = load_cell(path, settings) if resume else None
            if cell is not None:
                reused.append([env_id, policy])
                _log(progress, f"[{k}/{total}] {env_id} {policy}: complete cell kept ({path.name})")
            else:
                res = evaluate(env_id, policy, episodes=episodes, seed=seed, workers=workers, expert=None,
                               progress=progress, backend=backend, address=address)
                cell = {"suite": settings, **res}
                write_json(path, cell)
                computed.append([env_id, policy])
                _log(progress, f"[{k}/{total}] {env_id} {policy}: {res['elapsed_s']:.1f} s -> {path.name}")
            cells[env_id][policy] = cell
    summary = summarise(cells, ref, episodes, seed)
    summary["out"] = str(out)
    summary["cell_files"] = {e: {p: str(cell_path(out, e, p)) for p in policies} for e in envs}
    summary["timing"] = {
        "wall_s": time.perf_counter() - start,
        "cell_elapsed_s": {e: {p: c["elapsed_s"] for p, c in row.items()} for e, row in cells.items()},
        "computed": computed,
        "reused": reused,
    }
    write_json(out / "summary.json", summary)
    md = format_summary(summary)
    with atomic_path(out / "summary.md") as tmp:
        tmp.write_text(md + "\n")
    if json_path is not None:
        write_json(json_path, summary)
    return summary


def _log(enabled: bool, msg: str) -> None:
    if enabled:
        print(msg, file=sys.stderr, flush=True)


def summarise(
    cells: Mapping[str, Mapping[str, Mapping[str, Any]]], reference: str, episodes: int, seed: int
) -> dict[str, Any]:
    """Per-env metrics (counts, 95% intervals) and paired differences against `reference` from cell results."""
    tables: dict[str, dict[str, Any]] = {}
    paired: dict[str, dict[str, Any]] = {}
    for env_id, row in cells.items():
        expert_records = row[EXPERT]["records"] if EXPERT in row else None
        tables[env_id] = {}
        for policy, cell in row.items():
            agg = aggregate(cell["records"], expert_records)
            tables[env_id][policy] = agg
        paired[env_id] = {}
        ref_records = row[reference]["records"]
        for policy, cell in row.items():
            if policy == reference:
                continue
            paired[env_id][policy] = {
                m: paired_difference(cell["records"], ref_records, m, expert_records) for m in PAIRED_METRICS
            }
    return {
        "envs": list(cells),
        "policies": list(next(iter(cells.values()))) if cells else [],
        "reference": reference,
        "episodes": episodes,
        "seed": seed,
        "seeds": [seed, seed + episodes - 1],
        "tables": tables,
        "paired": paired,
        "paired_direction": "policy - reference, by seed",
    }


def pct(x: float | None) -> str:
    """A rate in percent with one decimal; '-' for an undefined rate."""
    return "-" if x is None else f"{100 * x:.1f}"


def _rate_cell(agg: Mapping[str, Any], m: str) -> str:
    value, ci, (num, den) = agg["metrics"][m], agg["ci95"][m], agg["counts"][m]
    if value is None:
        return f"- (0/{den})"
    return f"{pct(value)} [{pct(ci[0])}, {pct(ci[1])}] ({num}/{den})"


def diff_cell(row: Mapping[str, Any], metric: str) -> str:
    """One paired difference as a table cell: points (or seconds) with its 95% interval and the pair count."""
    if row["diff"] is None:
        return "- (0 pairs)"
    if metric in RATE_METRICS:
        d, (lo, hi) = 100 * row["diff"], (100 * row["ci95"][0], 100 * row["ci95"][1])
        return f"{d:+.1f} [{lo:+.1f}, {hi:+.1f}] (n={row['n_pairs']})"
    d, (lo, hi) = row["diff"], row["ci95"]
    return f"{d:+.2f} [{lo:+.2f}, {hi:+.2f}] (n={row['n_pairs']})"


def format_summary(summary: Mapping[str, Any]) -> str:
    """Markdown: per env a metrics table (% with Wilson 95% CI and counts) and a paired-difference table."""
    lines = [
        f"Seeds {summary['seeds'][0]}..{summary['seeds'][1]} ({summary['episodes']} episodes per cell, the same "
        f"seeds for every policy). Rates in %, [Wilson 95% CI], (count/population).",
    ]
    for env_id in summary["envs"]:
        table = summary["tables"][env_id]
        lines += ["", f"### {env_id}", "", "| policy | " + " | ".join(h for _, h in TABLE_METRICS) + " |",
                  "|---|" + "---|" * len(TABLE_METRICS)]
        for policy, agg in table.items():
            lines.append(f"| {policy} | " + " | ".join(_rate_cell(agg, m) for m, _ in TABLE_METRICS) + " |")
        pairs = summary["paired"][env_id]
        if pairs:
            heads = [h for _, h in TABLE_METRICS] + ["stop pos err (m)", "stop dur err (s)"]
            lines += ["", f"Paired by seed, policy - {summary['reference']} (rates in points, bootstrap 95% CI):",
                      "", "| policy | " + " | ".join(heads) + " |", "|---|" + "---|" * len(heads)]
            for policy, rows in pairs.items():
                lines.append(f"| {policy} | " + " | ".join(diff_cell(rows[m], m) for m in PAIRED_METRICS) + " |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `compact-agent bench suite`."""
    parser.add_argument("--envs", nargs="+", required=True, metavar="ID", help="memdrive env ids")
    parser.add_argument("--policies", nargs="+", required=True, metavar="NAME",
                        help="expert | rule-history | rule-memoryless | random | checkpoint:PATH | sb3:PATH | "
                             "pretrained:NAME")
    parser.add_argument("--episodes", type=int, default=200, help="episodes per cell (default 200)")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i in every cell (default 0)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes per cell (default 1)")
    parser.add_argument("--out", required=True, metavar="DIR", help="cell files, summary.json and summary.md")
    parser.add_argument("--json", metavar="PATH", help="also write the summary JSON here")
    parser.add_argument("--resume", action="store_true", help="keep complete cells already in DIR")
    parser.add_argument("--reference", default=None, help="policy the others are paired against (default first)")
    parser.add_argument("--no-progress", action="store_true", help="no progress output")
    from compact_agent.runners.ray_backend import add_backend_arguments

    add_backend_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run `compact-agent bench suite` and print the Markdown summary."""
    summary = run_suite(
        args.envs, args.policies, episodes=args.episodes, seed=args.seed, out=args.out, workers=args.workers,
        resume=args.resume, reference=args.reference, json_path=args.json, progress=not args.no_progress,
        backend=args.backend, address=args.address,
    )
    print(format_summary(summary))
    t = summary["timing"]
    print(f"\n({t['wall_s']:.1f} s; {len(t['computed'])} cells computed, {len(t['reused'])} kept)")
    return 0
