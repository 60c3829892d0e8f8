"""Closed-loop evaluation of any policy on any memdrive env: `compact-agent eval`.

Episode i runs with seed `seed + i`, so two evaluations with the same `--seed` see the same scenarios and
can be compared pair by pair. The results JSON follows docs/contracts.md; `--trace` writes every step's
info dict as a JSON line so that anyone can recompute the metrics with `memdrive.metrics`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pickle
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from memdrive.metrics import (
    ALL_METRICS,
    DEFAULT_CONFIG,
    MEAN_METRICS,
    METRICS,
    MetricsConfig,
    aggregate,
    bootstrap_interval,
    episode_record,
    episode_values,
    paired_difference,
)
from tqdm import tqdm

from compact_agent.checks import require_int
from compact_agent.io import atomic_path, write_json
from compact_agent.runners.batched_eval import Result, run_policy_batched
from compact_agent.runners.ray_backend import add_backend_arguments, check_backend
from compact_agent.runners.rollout import (
    EXPERT,
    PolicySpec,
    make_env,
    resolve_policy,
    run_episode,
    set_intent_intervention,
)
from compact_agent.runners.rollout import policy_label as _policy_label
from compact_agent.runners.workers import torch_threads


class _Runner:
    """One env and the policies evaluated on it (one per worker process)."""

    def __init__(
        self,
        env_id: str,
        env_kwargs: Mapping[str, Any] | None,
        specs: Mapping[str, PolicySpec],
        config: MetricsConfig,
        keep_infos: bool,
        intent: str = "none",
        device: str = "cpu",
    ) -> None:
        self.env = make_env(env_id, env_kwargs)
        self.policies = {role: resolve_policy(spec, self.env, device) for role, spec in specs.items()}
        if intent != "none":
            set_intent_intervention(self.policies["policy"], intent)
        self.config = config
        self.keep_infos = keep_infos

    def run(self, task: tuple[str, int, int]) -> tuple[str, int, dict[str, Any], list[dict[str, Any]] | None]:
        role, index, seed = task
        infos, outcome = run_episode(self.env, self.policies[role], seed)
        record = {"episode": index, **episode_record(infos, self.config), **outcome}
        if record["seed"] != seed:
            raise ValueError(f"env reported info['seed']={record['seed']} after reset(seed={seed})")
        return role, index, record, infos if (self.keep_infos and role == "policy") else None

    def close(self) -> None:
        self.env.close()


# One runner per worker process, built by its first task. Built lazily rather than in a Pool initializer:
# an initializer that raises makes the Pool respawn workers forever instead of reporting the error.
# Keyed by the job's arguments: Ray reuses a worker process for the next evaluation (a ladder's next cell).
_WORKER: tuple[tuple[Any, ...], _Runner] | None = None


def _run_task(
    job: tuple[tuple[Any, ...], tuple[str, int, int]],
) -> tuple[str, int, dict[str, Any], list[dict[str, Any]] | None]:
    global _WORKER
    init_args, task = job
    if _WORKER is None or _WORKER[0] != init_args:
        if _WORKER is not None:
            _WORKER[1].close()
        _WORKER = (init_args, _Runner(*init_args))
    return _WORKER[1].run(task)


def _write_atomic(path: Path, write: Callable[[TextIO], None]) -> None:
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        write(f)


def _check_expert_records(records: Sequence[Mapping[str, Any]], expert: PolicySpec | None, episodes: int,
                          seed: int) -> None:
    """Refuse reused expert records that are not one per seed `seed .. seed + episodes - 1`, in order."""
    if expert is None:
        raise ValueError("expert_records were given with expert=None: there is no expert to pair with")
    seeds = [r.get("seed") for r in records]
    want = list(range(seed, seed + episodes))
    if seeds != want:
        shown = seeds if len(seeds) <= 4 else [*seeds[:2], "...", *seeds[-2:]]
        raise ValueError(f"expert_records cover seeds {shown} ({len(seeds)} records); this evaluation runs "
                         f"seeds {seed}..{seed + episodes - 1} ({episodes} episodes)")


def reference_records(result: Mapping[str, Any]) -> list[dict[str, Any]] | None:
    """The expert's records of an `evaluate` result, to pass as `expert_records` to the next evaluation on the
    same seeds: the policy's own records when it is the expert, None when no expert ran."""
    if result["expert_records"] is not None:
        return result["expert_records"]
    return result["records"] if result["expert"] is not None and result["expert"] == result["policy"] else None


def _check_arguments(policy_name: PolicySpec, episodes: int, seed: int, workers: int, batch: int, device: str,
                     backend: str, address: str | None) -> bool:
    """evaluate's argument checks, each a one-line error before any episode; True if the policy runs batched."""
    check_backend(backend, address)
    require_int("episodes", episodes, 1)
    require_int("workers", workers, 1)
    require_int("seed", seed, 0)
    require_int("batch", batch, 1)
    from compact_agent.checks import resolve_device

    resolve_device(device)  # a missing CUDA fails here, in one line, before any episode
    batched = batch > 1 and isinstance(policy_name, str) and policy_name.startswith(("checkpoint:", "pretrained:"))
    if batch > 1 and not batched:
        raise ValueError(f"batch={batch}: batched evaluation is for 'checkpoint:PATH' and 'pretrained:NAME' "
                         f"policies, got {policy_name!r}")
    return batched


def _run_unbatched(runner: _Runner, tasks: list[tuple[str, int, int]], init_args: tuple[Any, ...], workers: int,
                   backend: str, address: str | None, on_done: Callable[[], None]) -> list[Result]:
    """The tasks one episode at a time: on `runner` in this process, or on the worker pool (or Ray)."""
    results: list[Result] = []
    if workers == 1 and backend == "local":
        # One decision of batch 1 is too small to split: a second torch thread only spin-waits
        # (measured: the same wall time, twice the CPU time).
        with torch_threads(1):
            for task in tasks:
                results.append(runner.run(task))
                on_done()
        return results
    for role, spec in init_args[2].items():
        try:
            pickle.dumps(spec)
        except (pickle.PicklingError, AttributeError, TypeError) as exc:
            raise ValueError(f"{role} policy {spec!r} cannot be sent to worker processes: {exc}") from None
    from compact_agent.runners.workers import run_tasks

    for _, res in run_tasks(_run_task, [(init_args, task) for task in tasks], workers,
                            what="evaluation worker", backend=backend, address=address):
        results.append(res)
        on_done()
    return results


def _write_trace(path: Path, results: Sequence[Result]) -> None:
    """The policy's per-step infos as JSON lines {"episode", "step", **info} (the `--trace` file)."""

    def write(f: TextIO) -> None:
        for _, index, _, infos in results:
            for step, info in enumerate(infos or []):
                if "episode" in info or "step" in info:
                    raise ValueError(f"info keys {sorted(info)}: 'episode' and 'step' are reserved by --trace")
                f.write(json.dumps({"episode": index, "step": step, **info}, allow_nan=False) + "\n")

    _write_atomic(path, write)


def _roles(policy_name: PolicySpec, expert: PolicySpec | None, expert_records: Sequence[Mapping[str, Any]] | None,
           episodes: int, seed: int) -> tuple[dict[str, PolicySpec], bool]:
    """The roles to run ({"policy"}, plus "expert" unless it is the policy or its records are reused) and whether
    the expert is the policy; reused expert records are checked against the seeds here."""
    specs: dict[str, PolicySpec] = {"policy": policy_name}
    expert_is_policy = expert is not None and policy_name == expert
    if expert_records is not None:
        _check_expert_records(expert_records, expert, episodes, seed)
    if expert is not None and not expert_is_policy and expert_records is None:
        specs["expert"] = expert
    return specs, expert_is_policy


def _progress_bar(policy_name: PolicySpec, episodes: int, roles: int, progress: bool) -> Any:
    """A bar counting the policy's episodes: the expert's reference episodes on the same seeds fill it too
    (each task is 1/roles of an episode), so `--episodes 20` shows 20, not 40."""
    desc = f"eval {_policy_label(policy_name)}" + (" (+ expert reference)" if roles > 1 else "")
    return tqdm(total=episodes, desc=desc, disable=not progress, file=sys.stderr,
                bar_format="{l_bar}{bar}| {n:.0f}/{total} [{elapsed}<{remaining}]")


def _paired_expert_records(results: Sequence[Result], records: list[dict[str, Any]], expert_is_policy: bool,
                           reused: Sequence[Mapping[str, Any]] | None) -> list[dict[str, Any]] | None:
    """The expert's records to pair the policy's with: its own when it is the expert, the reused ones (copied),
    or those the expert ran here (None if no expert ran)."""
    if expert_is_policy:
        return records
    if reused is not None:
        return [dict(r) for r in reused]
    return [r[2] for r in results if r[0] == "expert"] or None


def evaluate(
    env_id: str,
    policy_name: PolicySpec,
    episodes: int,
    seed: int,
    workers: int = 1,
    trace_path: str | os.PathLike | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
    json_path: str | os.PathLike | None = None,
    expert: PolicySpec | None = EXPERT,
    config: MetricsConfig = DEFAULT_CONFIG,
    progress: bool = True,
    batch: int = 1,
    intent: str = "none",
    device: str = "cpu",
    backend: str = "local",
    address: str | None = None,
    expert_records: Sequence[Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """Evaluate a policy for `episodes` episodes (episode i uses seed `seed + i`); return the results dict.

    The expert is also run on the same seeds (unless it is the policy itself, or `expert` is None) so that
    the stop duration error can be paired by seed. `batch` > 1 runs a `checkpoint:` policy on that many envs
    in lockstep with one batched forward per step (same per-seed results, several times faster); the other
    roles then use `workers` as usual. `intent` applies an intent intervention to a `compact` checkpoint
    policy (none | mean | shuffle | randomize | remove; docs/model.md). `device` runs a `checkpoint:` model
    on `cpu`, `cuda` or `auto`. `backend="ray"` runs the episodes as Ray tasks (on the cluster at `address`, or
    a local Ray with `workers` CPUs); the per-seed records are the same as with the local backend.
    `expert_records`: the expert's records on these env settings and seeds from an earlier evaluation (its
    `"expert_records"`), reused instead of running the expert again; they must cover exactly these seeds.
    """
    batched = _check_arguments(policy_name, episodes, seed, workers, batch, device, backend, address)
    specs, expert_is_policy = _roles(policy_name, expert, expert_records, episodes, seed)
    keep_infos = trace_path is not None
    tasks = [(role, i, seed + i) for role in specs for i in range(episodes)]
    start = time.perf_counter()
    # Built in this process first, so that a bad env id or policy name fails here with its own message.
    runner = _Runner(env_id, env_kwargs, specs, config, keep_infos, intent, device)
    results: list[Result] = []
    bar = _progress_bar(policy_name, episodes, len(specs), progress)
    step = 1 / len(specs)
    try:
        if batched:
            results += run_policy_batched(env_id, env_kwargs, str(policy_name), [t for t in tasks if t[0] == "policy"],
                                          batch, config, keep_infos, intent, device, workers, backend, address,
                                          lambda n: bar.update(step * n))
            tasks = [t for t in tasks if t[0] != "policy"]
        if tasks:
            init_args = (env_id, dict(env_kwargs or {}), specs, config, keep_infos, intent, device)
            results += _run_unbatched(runner, tasks, init_args, workers, backend, address, lambda: bar.update(step))
    finally:
        bar.close()
        runner.close()
    results.sort(key=lambda r: (r[0] != "policy", r[1]))
    records = [r[2] for r in results if r[0] == "policy"]
    expert_records = _paired_expert_records(results, records, expert_is_policy, expert_records)
    agg = aggregate(records, expert_records, config)
    out: dict[str, Any] = {
        "env": env_id,
        "policy": _policy_label(policy_name),
        "intent": intent,
        "episodes": episodes,
        "seed": seed,
        "env_kwargs": dict(env_kwargs or {}),
        "expert": None if expert is None else _policy_label(expert),
        "metrics_config": config.to_dict(),
        **agg,
        "records": records,
        "expert_records": None if expert_is_policy or expert_records is None else expert_records,
        "elapsed_s": time.perf_counter() - start,
    }
    if trace_path is not None:
        _write_trace(Path(trace_path), results)
    if json_path is not None:
        write_json(json_path, out)
    return out


def read_trace(path: str | os.PathLike) -> dict[int, list[dict[str, Any]]]:
    """Read a `--trace` file back into per-episode info lists (for recomputing metrics)."""
    episodes: dict[int, list[dict[str, Any]]] = {}
    with open(path) as f:
        for line_no, line in enumerate(f, 1):
            row = json.loads(line)
            if "episode" not in row:
                raise ValueError(f"{path}:{line_no}: expected an 'episode' key in every trace line")
            episodes.setdefault(int(row.pop("episode")), []).append(row)
    return episodes


def _fmt(value: float | None, metric: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.2f}" if metric in MEAN_METRICS else f"{100 * value:.1f}%"


def format_table(results: Mapping[str, Any], metrics: Sequence[str] = ALL_METRICS) -> str:
    """A plain-text table of one results dict: metric, value, 95% CI, counts."""
    lines = [
        f"{results['env']}  policy={results['policy']}  episodes={results['episodes']}  seed={results['seed']}",
        f"{'metric':<24}{'value':>9}  {'95% CI':<17}{'counts':>10}",
    ]
    for m in metrics:
        ci = results["ci95"].get(m)
        ci_s = "-" if ci is None else f"[{_fmt(ci[0], m)}, {_fmt(ci[1], m)}]"
        num, den = results["counts"][m]
        lines.append(f"{m:<24}{_fmt(results['metrics'][m], m):>9}  {ci_s:<17}{f'{num}/{den}':>10}")
    return "\n".join(lines)


def compare(results_a: Mapping[str, Any], results_b: Mapping[str, Any]) -> dict[str, Any]:
    """Paired comparison (a - b, by seed) of two results dicts of the same env, with bootstrap intervals."""
    if results_a["env"] != results_b["env"]:
        raise ValueError(f"compare: env {results_a['env']!r} != {results_b['env']!r}; expected the same env")
    if results_a.get("env_kwargs", {}) != results_b.get("env_kwargs", {}):
        raise ValueError("compare: the two results were run with different env_kwargs")
    seeds_a = {r["seed"] for r in results_a["records"]}
    if not seeds_a & {r["seed"] for r in results_b["records"]}:
        raise ValueError("compare: the two results share no seed; evaluate both with the same --seed")
    rows = {}
    for m in ALL_METRICS:
        if m == "stop_dur_err_s":
            # Each side's error against the expert's episode of the same seed, then paired.
            rows[m] = _paired_dur_err(results_a, results_b)
        else:
            rows[m] = paired_difference(results_a["records"], results_b["records"], m)
    return {"env": results_a["env"], "a": results_a["policy"], "b": results_b["policy"], "rows": rows}


def _expert_of(results: Mapping[str, Any]) -> list[dict[str, Any]] | None:
    if results.get("expert_records"):
        return results["expert_records"]
    return results["records"] if results["policy"] == EXPERT else None


def _paired_dur_err(results_a: Mapping[str, Any], results_b: Mapping[str, Any]) -> dict[str, Any]:
    ea, eb = _expert_of(results_a), _expert_of(results_b)
    va = episode_values(results_a["records"], "stop_dur_err_s", ea)
    vb = episode_values(results_b["records"], "stop_dur_err_s", eb)
    seeds = sorted(set(va) & set(vb))
    diffs = [va[s] - vb[s] for s in seeds]
    ci = bootstrap_interval(diffs)
    return {
        "metric": "stop_dur_err_s",
        "n_pairs": len(seeds),
        "a": float(np.mean([va[s] for s in seeds])) if seeds else None,
        "b": float(np.mean([vb[s] for s in seeds])) if seeds else None,
        "diff": float(np.mean(diffs)) if seeds else None,
        "ci95": None if ci is None else list(ci),
    }


def format_compare(comparison: Mapping[str, Any]) -> str:
    """A plain-text table of `compare`'s output."""
    lines = [
        f"{comparison['env']}  a={comparison['a']}  b={comparison['b']}  (a - b, paired by seed)",
        f"{'metric':<24}{'a':>9}{'b':>9}{'a - b':>9}  {'95% CI':<19}{'pairs':>6}",
    ]
    for m, row in comparison["rows"].items():
        ci = row["ci95"]
        ci_s = "-" if ci is None else f"[{_fmt(ci[0], m)}, {_fmt(ci[1], m)}]"
        lines.append(
            f"{m:<24}{_fmt(row['a'], m):>9}{_fmt(row['b'], m):>9}{_fmt(row['diff'], m):>9}  {ci_s:<19}{row['n_pairs']:>6}"
        )
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `compact-agent eval`."""
    parser.add_argument("--env", required=True, help="env id, e.g. memdrive/AllWayStop-v0")
    parser.add_argument(
        "--policy", required=True, help="expert | rule-history | rule-memoryless | random | checkpoint:PATH | pretrained:NAME | sb3:PATH | "
             "module:factory"
    )
    parser.add_argument("--episodes", type=int, default=100, help="number of episodes (default 100)")
    parser.add_argument("--seed", type=int, default=100_000,
                        help="episode i uses seed SEED+i (default 100000, the test range: docs/contracts.md)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument("--intent", default="none", choices=["none", "mean", "shuffle", "randomize", "remove"],
                        help="intent intervention on a compact checkpoint policy (default none)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"],
                        help="where a checkpoint: model runs (default cpu)")
    parser.add_argument("--batch", type=int, default=1,
                        help="checkpoint: policies only: envs stepped together with one batched forward (default 1)")
    parser.add_argument("--json", metavar="PATH", help="write the results JSON here")
    parser.add_argument("--trace", metavar="PATH", help="write every step's info dict as JSON lines here")
    parser.add_argument(
        "--expert",
        default=EXPERT,
        help="reference policy run on the same seeds for the stop duration error; 'none' to skip (default expert)",
    )
    parser.add_argument("--env-kwargs", metavar="JSON", default="{}", help="env options as a JSON object")
    parser.add_argument("--against", metavar="RESULTS", help="also print a paired comparison with this results JSON")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_backend_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run `compact-agent eval`."""
    try:
        env_kwargs = json.loads(args.env_kwargs)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--env-kwargs {args.env_kwargs!r}: expected a JSON object ({exc})") from None
    if not isinstance(env_kwargs, dict):
        raise ValueError(f"--env-kwargs {args.env_kwargs!r}: expected a JSON object")
    against = None
    if args.against:
        with open(args.against) as f:  # FileNotFoundError is reported by the CLI
            against = json.load(f)
    results = evaluate(
        args.env,
        args.policy,
        episodes=args.episodes,
        seed=args.seed,
        workers=args.workers,
        trace_path=args.trace,
        env_kwargs=env_kwargs,
        json_path=args.json,
        expert=None if args.expert.lower() == "none" else args.expert,
        progress=not args.no_progress,
        batch=args.batch,
        intent=args.intent,
        device=args.device,
        backend=args.backend,
        address=args.address,
    )
    print(format_table(results))
    print(f"({results['elapsed_s']:.1f} s; the {len(METRICS)} behavioural metrics of docs/metrics.md, then extras)")
    if against is not None:
        print()
        print(format_compare(compare(results, against)))
    return 0
