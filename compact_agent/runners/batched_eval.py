"""Batched closed-loop evaluation of a `checkpoint:` policy: `batch` envs in lockstep, one forward per step.

`compact_agent.runners.evaluate.evaluate(..., batch=N)` runs the policy's episodes here; every per-seed record equals
the one-env path's.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from memdrive.metrics import MetricsConfig, episode_record

from compact_agent.runners.rollout import (
    jsonable,
    make_env,
    resolve_policy,
    set_intent_intervention,
    to_env_action,
)

Result = tuple[str, int, dict[str, Any], Any]  # (role, episode index, record, infos or None)


def _run_batched_chunk(job: tuple[tuple[Any, ...], list[tuple[str, int, int]]]) -> list[tuple[str, int, dict[str, Any], Any]]:
    (env_id, env_kwargs, checkpoint, batch, config, keep_infos, intent, device), tasks = job
    return run_batched(env_id, env_kwargs, checkpoint, tasks, batch, config, keep_infos, intent=intent, device=device)


# These interventions draw codes from one generator per batched run: their episodes must stay in one group.
_SEQUENTIAL_INTENTS = ("shuffle", "randomize")


def run_batched(env_id: str, env_kwargs: Mapping[str, Any] | None, checkpoint: str, tasks: Sequence[tuple[str, int, int]],
                batch: int, config: MetricsConfig, keep_infos: bool,
                on_done: Callable[[], None] | None = None,
                intent: str = "none", device: str = "cpu") -> list[tuple[str, int, dict[str, Any], Any]]:
    """Episodes of a `checkpoint:` policy on `batch` envs in lockstep, one batched forward per step.

    Each env runs its episodes exactly as `run_episode` does (reset with the episode's seed, the action
    space seeded, the memory emptied), so every per-seed record equals the one-env path's.
    """
    from compact_agent.policy.stepper import BatchStepper

    envs = [make_env(env_id, env_kwargs) for _ in range(min(batch, len(tasks)))]
    try:
        # The one-env resolution (names, run directories, checksums, layout checks, device), loaded once.
        stepper = BatchStepper(resolve_policy(checkpoint, envs[0], device).model, len(envs))  # type: ignore[attr-defined]
        if intent != "none":
            set_intent_intervention(stepper, intent)
        queue = list(tasks)
        live: dict[int, dict[str, Any]] = {}  # slot -> episode in progress
        results = []

        def start(slot: int) -> None:
            role, index, seed = queue.pop(0)
            obs, _ = envs[slot].reset(seed=seed)
            envs[slot].action_space.seed(seed)
            stepper.reset(slot)
            live[slot] = {"task": (role, index, seed), "obs": obs, "infos": [], "return": 0.0}

        for slot in range(len(envs)):
            start(slot)
        while live:
            slots = sorted(live)
            actions = stepper.act(slots, [live[s]["obs"] for s in slots])
            for slot, action in zip(slots, actions, strict=True):
                ep = live[slot]
                env = envs[slot]
                obs, reward, terminated, truncated, info = env.step(to_env_action(action, env.action_space))
                ep["obs"], ep["return"] = obs, ep["return"] + float(reward)
                ep["infos"].append({k: jsonable(v, k) for k, v in info.items()})
                if terminated or truncated:
                    role, index, seed = ep["task"]
                    outcome = {"return": ep["return"], "terminated": bool(terminated), "truncated": bool(truncated)}
                    record = {"episode": index, **episode_record(ep["infos"], config), **outcome}
                    if record["seed"] != seed:
                        raise ValueError(f"env reported info['seed']={record['seed']} after reset(seed={seed})")
                    results.append((role, index, record, ep["infos"] if keep_infos else None))
                    del live[slot]
                    if on_done is not None:
                        on_done()
                    if queue:
                        start(slot)
        return results
    finally:
        for env in envs:
            env.close()


def run_policy_batched(env_id: str, env_kwargs: Mapping[str, Any] | None, checkpoint: str,
                       policy_tasks: list[tuple[str, int, int]], batch: int, config: MetricsConfig, keep_infos: bool,
                       intent: str, device: str, workers: int, backend: str, address: str | None,
                       on_done: Callable[[int], None]) -> list[Result]:
    """The policy's episodes by `run_batched`: in this process, or as Ray tasks of one batched run each."""
    if backend != "ray":
        return run_batched(env_id, env_kwargs, checkpoint, policy_tasks, batch, config, keep_infos,
                           on_done=lambda: on_done(1), intent=intent, device=device)
    # Groups of episodes, each a batched run in one Ray task; per-seed records do not depend on grouping.
    groups = 1 if intent in _SEQUENTIAL_INTENTS else min(workers, len(policy_tasks))
    args = (env_id, dict(env_kwargs or {}), checkpoint, batch, config, keep_infos, intent, device)
    chunks = [(args, policy_tasks[g::groups]) for g in range(groups)]
    from compact_agent.runners.workers import run_tasks

    results: list[Result] = []
    for _, res in run_tasks(_run_batched_chunk, chunks, workers, what="evaluation worker", backend=backend,
                            address=address):
        results += res
        on_done(len(res))
    return results
