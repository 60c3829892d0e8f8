"""Memory gap of the long-horizon tier: the reference policies on the memdrive/*Long-v0 ids.

    python scripts/long_tier_gap.py --episodes 100 --seed 100000 --json docs/results/long-tier/gap.json
    python scripts/long_tier_gap.py --envs memdrive/UnprotectedLeftLong-v0 --merge   # one env, the others kept

rule-history-10s is rule-history with the short tier's 10 s of track memory. For each env and policy: the docs/metrics.md rates (Wilson 95% intervals, memdrive.metrics) over all episodes
and over the episodes that need memory, rule-history minus rule-memoryless on the same seeds (bootstrap 95%),
how old the decisive evidence is at the decision, and what one episode costs in wall time. numpy only.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
from memdrive.experts import RuleHistoryPolicy
from memdrive.long_tier import DECISION_AFTER_RELEASE_S
from memdrive.metrics import aggregate, episode_record, paired_difference, wilson_interval

# The episodes whose decision needs the old evidence (scenario_params()["case"]).
MEMORY_CASES = {"OccludedCrossingLong": "hidden", "AllWayStopLong": "ego_later", "UnprotectedLeftLong": "keep"}
RATES = ("success_rate", "go_sr", "violation_rate", "collision_rate", "timeout_rate")


def run_episode(env: gym.Env, policy: Any, seed: int) -> dict[str, Any]:
    """One episode: its metrics record, case, and the age of the decisive evidence at the decision."""
    u: Any = env.unwrapped  # a memdrive env: its state says when the decision is
    obs, info = env.reset(seed=seed)
    policy.reset()
    infos, age, window, hidden = [], None, None, None
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(policy.act(obs))
        infos.append(info)
        done = term or trunc
        if age is not None:
            continue
        # The decision: the ego's stop at its line (crossing), the moment the box clears (all-way stop),
        # DECISION_AFTER_RELEASE_S after the held car's release (left turn: the ego nears its hold line).
        if u.SCENARIO == "OccludedCrossingLong" and u.ego_t_stop is not None:
            hidden = u.decisive is not None and not bool(u._last_visible[u.decisive])
        elif u.SCENARIO == "UnprotectedLeftLong" and u.t >= u.hold_until + DECISION_AFTER_RELEASE_S:
            hidden = not bool(u._last_visible[u.decisive])
        elif not (u.SCENARIO == "AllWayStopLong" and u.t >= u.hold_until):
            continue
        event = info["memory_event_time"]
        age = info["time"] - event if event >= 0 else float("nan")
        # How far back a window must reach: to the evidence, and for the stop order to the ego's own stop.
        since = event if u.SCENARIO != "AllWayStopLong" else min(u.ego_t_stop or info["time"], event)
        window = info["time"] - since if event >= 0 else float("nan")
    return {"record": episode_record(infos), "case": u.case, "age": age, "window": window, "hidden": hidden,
            "steps": len(infos)}


def _rate(k: int, n: int) -> dict[str, Any]:
    ci = wilson_interval(k, n)
    return {"value": k / n if n else None, "ci95": list(ci) if ci else None, "counts": [k, n]}


def _spread(xs: list[float]) -> dict[str, float] | None:
    a = np.asarray([x for x in xs if x is not None and np.isfinite(x)], dtype=float)
    if not a.size:
        return None
    return {"min": round(float(a.min()), 2), "median": round(float(np.median(a)), 2), "max": round(float(a.max()), 2)}


def make(policy_name: str, env: gym.Env) -> Any:
    """A reference policy by name; `rule-history-<S>s` is rule-history keeping hidden tracks for S seconds."""
    if policy_name.startswith("rule-history-") and policy_name.endswith("s"):
        return RuleHistoryPolicy(env, track_memory_s=float(policy_name[len("rule-history-"):-1]))
    return memdrive.make_policy(policy_name, env)


def measure(env_id: str, policy_name: str, seeds: range) -> dict[str, Any]:
    """All episodes of one (env, policy) cell, summarised (no per-step data)."""
    env = gym.make(env_id)
    policy = make(policy_name, env)
    t0 = time.perf_counter()
    runs = [run_episode(env, policy, s) for s in seeds]
    wall = time.perf_counter() - t0
    scenario = str(env.unwrapped.get_wrapper_attr("SCENARIO"))
    case = MEMORY_CASES[scenario]
    mem = [r for r in runs if r["case"] == case]
    agg = aggregate([r["record"] for r in runs])
    out: dict[str, Any] = {
        "episodes": len(runs),
        "rates": {m: {"value": agg["metrics"][m], "ci95": agg["ci95"][m], "counts": agg["counts"][m]} for m in RATES},
        "cases": {c: sum(r["case"] == c for r in runs) for c in sorted({r["case"] for r in runs})},
        "memory_case": case,
        "memory_success": _rate(sum(r["record"]["success"] for r in mem), len(mem)),
        "nominal_success": _rate(sum(r["record"]["success"] for r in runs if r["case"] != case),
                                 sum(r["case"] != case for r in runs)),
        "evidence_age_s": _spread([r["age"] for r in mem]),
        "window_needed_s": _spread([r["window"] for r in mem]),
        "episode_s": _spread([r["record"]["end_time_s"] for r in runs]),
        "wall_s_per_episode": round(wall / len(runs), 4),
        "ms_per_step": round(1000 * wall / sum(r["steps"] for r in runs), 3),
    }
    if scenario in ("OccludedCrossingLong", "UnprotectedLeftLong"):
        out["hidden_at_decision"] = [sum(bool(r["hidden"]) for r in mem), len(mem)]
    out["_records"] = [r["record"] for r in runs]
    out["_memory_seeds"] = [int(r["record"]["seed"]) for r in mem]
    return out


def main() -> None:
    """Measure every (env, policy) cell and write the JSON."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=list(memdrive.ENV_IDS_LONG))
    p.add_argument("--policies", nargs="+", default=["expert", "rule-history", "rule-memoryless", "rule-history-10s"],
                   help="reference policy names, or rule-history-<S>s: rule-history with S s of track memory")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=100000)
    p.add_argument("--json", type=Path, default=Path("docs/results/long-tier/gap.json"))
    p.add_argument("--merge", action="store_true",
                   help="replace only the --envs cells of an existing --json (same --episodes and --seed)")
    args = p.parse_args()
    if args.episodes < 1:
        raise SystemExit(f"--episodes {args.episodes}: expected >= 1")
    for e in args.envs:
        if e not in memdrive.ENV_IDS_LONG:
            raise SystemExit(f"--envs {e!r}: expected ids among {list(memdrive.ENV_IDS_LONG)}")
    seeds = range(args.seed, args.seed + args.episodes)
    result: dict[str, Any] = {"episodes": args.episodes, "seed": args.seed, "machine": platform.processor() or
                              platform.machine(), "envs": {}}
    if args.merge and args.json.exists():
        old = json.loads(args.json.read_text())
        if (old.get("episodes"), old.get("seed")) != (args.episodes, args.seed):
            raise SystemExit(f"--merge: {args.json} has episodes={old.get('episodes')} seed={old.get('seed')}; "
                             f"expected --episodes {args.episodes} --seed {args.seed} to match it")
        result["envs"] = dict(old["envs"])
    for env_id in args.envs:
        cells = {pol: measure(env_id, pol, seeds) for pol in args.policies}
        gap: dict[str, Any] = {}
        if {"rule-history", "rule-memoryless"} <= cells.keys():
            h, m = cells["rule-history"], cells["rule-memoryless"]
            mem_seeds = set(h["_memory_seeds"])
            for name, only in (("all", None), ("memory", mem_seeds)):
                d = paired_difference([r for r in h["_records"] if only is None or int(r["seed"]) in only],
                                      [r for r in m["_records"] if only is None or int(r["seed"]) in only],
                                      "success_rate")
                gap[name] = {"diff": d["diff"], "ci95": d["ci95"], "n_pairs": d["n_pairs"]}
        for c in cells.values():
            del c["_records"], c["_memory_seeds"]
        result["envs"][env_id] = {"policies": cells, "history_minus_memoryless_success": gap}
        for pol, c in cells.items():
            print(f"{env_id} {pol}: success {c['rates']['success_rate']['value']:.3f} memory "
                  f"{c['memory_success']['value']} nominal {c['nominal_success']['value']} age {c['evidence_age_s']} "
                  f"wall/ep {c['wall_s_per_episode']} s")
        print(f"{env_id} history - memoryless: {gap}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
