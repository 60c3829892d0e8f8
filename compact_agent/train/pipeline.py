"""The training pipeline a recipe runs: dataset (collected if missing) -> BC -> DAgger -> PPO -> evaluation."""

from __future__ import annotations

import contextlib
import json
import os
import random
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from compact_agent.io import atomic_write_text, sha256_file, write_json
from compact_agent.train.run import Run

if TYPE_CHECKING:
    from compact_agent.model.backbone import CompactVA
    from compact_agent.train.logging import RunLogger
    from compact_agent.train.recipe import Recipe

# How the held-out evaluation is spread over envs and processes, not what it computes (the per-seed records
# are equal, tested): a resumed run or ladder may change them.
RESULT_NEUTRAL_KEYS = ("eval.batch", "eval.workers")


def recipe_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted paths where two settings trees differ, leaving out `RESULT_NEUTRAL_KEYS`."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = sorted(set(a) | set(b))
        return [d for k in keys for d in recipe_diff(a.get(k), b.get(k), f"{prefix}{k}.")]
    path = prefix.rstrip(".")
    return [path] if a != b and not path.endswith(RESULT_NEUTRAL_KEYS) else []


def dataset_root(recipe: Recipe, out: Path) -> Path:
    """The Minari datasets root of a run: `dataset.root`, or `<out>/data`."""
    return Path(recipe.dataset.root) if recipe.dataset.root is not None else out / "data"


def dataset_path(recipe: Recipe, out: Path, env_id: str) -> Path:
    """Where the dataset of `env_id` lives: `<dataset root>/<env namespace>/<scenario>/<policy>-v0`."""
    from compact_agent.data.ids import default_dataset_id

    return dataset_root(recipe, out) / default_dataset_id(env_id, recipe.dataset.policy)


def collect_datasets(recipe: Recipe, out: Path, progress: bool = True, backend: str = "local",
                     address: str | None = None) -> tuple[dict[str, str], dict[str, float]]:
    """Collect each env's expert dataset unless it already exists (resuming an interrupted collection);
    return every env's dataset path and the wall seconds of those collected now."""
    from compact_agent.data.collect import collect, staging_dir

    d = recipe.dataset
    root = dataset_root(recipe, out)
    paths, walls = {}, {}
    for env_id in recipe.env:
        path = dataset_path(recipe, out, env_id)
        if not path.exists():
            # The id is the path under the root: nested (memdrive/occluded-crossing/expert-v0) or flat.
            dataset_id = path.relative_to(root).as_posix()
            t0 = time.perf_counter()
            collect(env_id, d.policy, d.episodes, d.seed, root, workers=d.workers,
                    resume=staging_dir(root, dataset_id).exists(), dataset_id=dataset_id, progress=progress,
                    backend=backend, address=address)
            walls[env_id] = time.perf_counter() - t0
        paths[env_id] = str(path)
    return paths, walls


def ensure_datasets(run: Run) -> dict[str, str]:
    """Collect each env's expert dataset unless it already exists (resuming an interrupted collection)."""
    paths, walls = collect_datasets(run.recipe, run.out, run.progress)
    for env_id, wall in walls.items():
        run.logger.log("collect", 0, {"env": env_id, "episodes": run.recipe.dataset.episodes, "wall_s": wall})
    return paths


def build_actor(recipe: Recipe) -> Any:
    """A fresh actor for the recipe's first env, variant and model overrides (seeded by the caller)."""
    from compact_agent.runners.rollout import make_env
    from compact_agent.train.bc import make_model

    env = make_env(recipe.env[0])
    try:
        return make_model(env, recipe)
    finally:
        env.close()


def train(recipe: Recipe, out: str | Path, resume: bool = False, progress: bool = True,
          device: str = "cpu") -> dict[str, Any]:
    """Run a validated recipe in `out` (or continue it with resume=True); return the summary.

    `device` (cpu, cuda, auto) holds the model and its updates; not part of the recipe, so a run may resume
    on another device (bit-exact resumption is checked on the CPU only)."""
    from compact_agent.checks import resolve_device

    dev = resolve_device(device)  # before any work: a missing CUDA is a one-line error
    from compact_agent.train import bc
    from compact_agent.train.checkpoint import RunState, read_metadata
    from compact_agent.train.logging import RunLogger

    out = Path(out)
    recipe_file = out / "recipe.json"
    latest = _checked_out_dir(recipe, out, resume)
    np_rng = _seed_and_threads(recipe)
    # The model is built right after seeding, as before datasets existed in the run, so inits are unchanged.
    from compact_agent.policy.actor import get_model
    from compact_agent.train.checkpoint import load_actor_weights

    actor = build_actor(recipe)
    if latest is None and recipe.init:  # a wrong init is refused before the run directory is written
        load_init_weights(get_model(actor), recipe.init)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(recipe_file, json.dumps(recipe.to_dict(), indent=1))  # a torn one would break --resume
    meta = read_metadata(latest) if latest is not None else {}
    state = RunState.from_dict(meta["counters"]) if meta else RunState()

    with RunLogger(out, progress=progress) as logger:
        run_ = Run(recipe=recipe, out=out, logger=logger, np_rng=np_rng, state=state, progress=progress,
                   resume_from=latest, resume_meta=meta, metrics=dict(meta.get("metrics", {})))
        if latest is not None:
            logger.log("resume", 0, {"checkpoint": str(latest), **state.to_dict()})
        run_.actor = actor
        if latest is not None:
            load_actor_weights(get_model(run_.actor), latest)
        get_model(run_.actor).to(dev)
        phases = run_.metrics.setdefault("phases", {})
        if recipe.bc.steps or recipe.dagger.rounds:  # PPO from `init` alone needs no dataset
            with _phase(phases, "collect", logger):
                run_.data = ensure_datasets(run_)
        if "bc" not in state.phases_done:
            if recipe.bc.steps:
                with _phase(phases, "bc", logger):
                    bc.train_bc(run_)
            state.phases_done.append("bc")
        if recipe.dagger.rounds and "dagger" not in state.phases_done:
            with _phase(phases, "dagger", logger):
                bc.train_dagger(run_)
            state.phases_done.append("dagger")
        if "bc_done" not in state.phases_done:
            state.phases_done.append("bc_done")
            run_.save("bc", "bc_done")  # the checkpoint PPO starts from, and "BC alone" in the comparison
        if recipe.ppo.frames and "ppo" not in state.phases_done:
            from compact_agent.train import ppo

            with _phase(phases, "ppo", logger):
                ppo.train_ppo(run_)
            state.phases_done.append("ppo")
        if "final" not in state.phases_done:
            state.phases_done.append("final")
            run_.save("final", "final")
        if "eval" not in state.phases_done:
            with _phase(phases, "eval", logger):
                run_.metrics["eval"] = evaluate_run(run_)
            state.phases_done.append("eval")
            run_.save("final", "done")
        summary = {"out": str(out), "recipe": recipe.to_dict(), "counters": state.to_dict(), "phases": phases,
                   "checkpoint": str(out / "checkpoints" / "final"), "metrics": run_.metrics}
        atomic_write_text(out / "summary.json", json.dumps(summary, indent=1))
    return summary


def _checked_out_dir(recipe: Recipe, out: Path, resume: bool) -> Path | None:
    """The latest checkpoint of the run in `out` (None if new); refuses a resume with another recipe and a new
    run over an existing one."""
    from compact_agent.policy.saving import latest_checkpoint

    recipe_file = out / "recipe.json"
    latest = latest_checkpoint(out) if out.exists() else None
    if resume:
        if recipe_file.is_file():
            from compact_agent.train.recipe import with_defaults

            stored = with_defaults(json.loads(recipe_file.read_text()))
            diff = recipe_diff(stored, recipe.to_dict())
            if diff:
                raise ValueError(f"--resume: the recipe differs from the one {out} was started with at {diff}; "
                                 "resume with the same recipe and --set values, or use another --out")
    elif latest is not None or recipe_file.is_file():
        raise ValueError(f"--out {str(out)!r} already holds a run; pass --resume to continue it or choose another --out")
    return latest


def _seed_and_threads(recipe: Recipe) -> Any:
    """Seed python, numpy and torch from the recipe, set its torch threads; return the run's numpy Generator."""
    import numpy as np
    import torch

    if recipe.threads:
        torch.set_num_threads(recipe.threads)
        # Inherited by the collection/evaluation worker processes spawned later (they start their own torch).
        os.environ["OMP_NUM_THREADS"] = str(recipe.threads)
    random.seed(recipe.seed)
    np.random.seed(recipe.seed)
    torch.manual_seed(recipe.seed)
    return np.random.default_rng(recipe.seed)


def _cpu_seconds() -> float:
    """User + system CPU of this process and of its finished children (collection and evaluation workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@contextlib.contextmanager
def _phase(phases: dict[str, Any], name: str, logger: RunLogger) -> Iterator[None]:
    """Time one pipeline phase into `phases[name]` (wall and CPU seconds, added up over resumed parts).

    A progress line at its start and end, so that a long run says where it is without a progress bar."""
    wall0, cpu0 = time.perf_counter(), _cpu_seconds()
    print(f"[train] {name}: started", flush=True)
    yield
    wall, cpu = time.perf_counter() - wall0, _cpu_seconds() - cpu0
    prev = phases.get(name, {"wall_s": 0.0, "cpu_s": 0.0})
    phases[name] = {"wall_s": round(prev["wall_s"] + wall, 1), "cpu_s": round(prev["cpu_s"] + cpu, 1)}
    logger.log("timing", 0, {"of": name, "wall_s": wall, "cpu_s": cpu})
    print(f"[train] {name}: done in {wall / 60:.1f} min wall, {cpu / 60:.1f} CPU-min", flush=True)


def load_init_weights(model: CompactVA, init: str) -> None:
    """Load the weights of `init` ("pretrained:NAME" or "checkpoint:PATH") into `model`, whose config must match."""
    from compact_agent.policy.actor import get_model
    from compact_agent.policy.saving import load_model, load_pretrained

    kind, ref = init.split(":", 1)
    # The package's loaders: checksums verified, safetensors only; pretrained_dir names the valid names.
    source = get_model(load_pretrained(ref, threads=None)) if kind == "pretrained" else load_model(ref)
    theirs, ours = source.cfg.to_dict(), model.cfg.to_dict()
    diff = sorted(k for k in set(ours) | set(theirs) if ours.get(k) != theirs.get(k))
    if diff:
        detail = ", ".join(f"{k}: recipe {ours.get(k)!r} vs init {theirs.get(k)!r}" for k in diff)
        raise ValueError(f"init={init!r}: its model differs from the recipe's ({detail}); set the recipe's "
                         "variant and model: to those of the init checkpoint")
    model.load_state_dict(source.state_dict())


def evaluate_run(run_: Run) -> dict[str, Any]:
    """Closed-loop evaluation of BC, BC+PPO and the recipe's baselines on held-out seeds, per env."""
    from compact_agent.runners.evaluate import compare, evaluate, reference_records

    r = run_.recipe
    if r.eval.episodes == 0:
        return {}
    policies = {"final": f"checkpoint:{run_.out / 'checkpoints' / 'final'}"}
    if r.ppo.frames:
        policies["bc"] = f"checkpoint:{run_.out / 'checkpoints' / 'bc'}"
    if (run_.out / "checkpoints" / "ppo-best").is_dir():  # selected on validation seeds, reported beside last
        policies["ppo_best"] = f"checkpoint:{run_.out / 'checkpoints' / 'ppo-best'}"
    for name in r.eval.baselines:
        policies[name] = name
    # Paired by seed: BC+PPO against BC alone, and each trained policy against each baseline.
    trained = [p for p in ("final", "ppo_best", "bc") if p in policies]
    pairs = [("final", "bc")] if "bc" in policies else []
    pairs += [("ppo_best", "bc")] if "ppo_best" in policies else []
    pairs += [(a, b) for a in trained for b in r.eval.baselines]
    results: dict[str, Any] = {}
    for env_id in r.env:
        results[env_id] = {}
        full = {}
        expert_records = None  # the expert's reference episodes, run once per env and reused by every policy
        by_weights: dict[str, dict[str, Any]] = {}  # weights sha256 -> results: ppo-best is often bc or final
        for label, policy in policies.items():
            # The full results (every episode's record) are kept so that any pair can be compared later.
            path = run_.out / "eval" / env_id.replace("/", "_") / f"{label}.json"
            path.parent.mkdir(parents=True, exist_ok=True)
            batch = r.eval.batch if policy.startswith("checkpoint:") else 1
            digest = (sha256_file(Path(policy.split(":", 1)[1]) / "model.safetensors")
                      if policy.startswith("checkpoint:") else None)
            if digest in by_weights:  # the same weights on the same seeds give the same episodes (deterministic)
                res = {**by_weights[digest], "policy": policy}
                write_json(path, res)
            else:
                res = evaluate(env_id, policy, episodes=r.eval.episodes, seed=r.eval.seed, workers=r.eval.workers,
                               json_path=path, progress=run_.progress, batch=batch, expert_records=expert_records)
            if digest is not None:
                by_weights.setdefault(digest, res)
            expert_records = expert_records or reference_records(res)
            full[label] = res
            results[env_id][label] = {"metrics": res["metrics"], "ci95": res.get("ci95", {})}
            run_.logger.log("eval", 0, {"env": env_id, "policy": label, **res["metrics"]})
        results[env_id]["paired"] = {f"{a} - {b}": compare(full[a], full[b])["rows"] for a, b in pairs}
    atomic_write_text(run_.out / "eval.json", json.dumps(results, indent=1))
    return results


def format_summary(summary: Mapping[str, Any], keys: Sequence[str] = ("success_rate", "go_sr", "stop_sr",
                                                                      "collision_rate", "violation_rate")) -> str:
    """A plain-text table of the evaluation in a run summary."""
    lines = [f"run: {summary['out']}  checkpoint: {summary['checkpoint']}"]
    ev = summary.get("metrics", {}).get("eval", {})
    for env_id, per_policy in ev.items():
        lines.append(f"\n{env_id}")
        lines.append(f"  {'policy':<18}" + "".join(f"{k:>16}" for k in keys))
        for label, res in per_policy.items():
            if label == "paired":
                continue
            vals = "".join(f"{_fmt(res['metrics'].get(k)):>16}" for k in keys)
            lines.append(f"  {label:<18}{vals}")
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    return "-" if value is None else f"{value:.3f}" if isinstance(value, float) else str(value)
