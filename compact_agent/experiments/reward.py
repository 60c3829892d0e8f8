"""`compact-agent bench reward`: does the return rank policies as the behavioural metrics do?

For each scenario and reward version (the -v0 and -v1 ids), the reference policies and constant-action
policies run the same seeds; the table gives mean return (bootstrap 95% CI) beside success and Go SR, and
says whether ordering the policies by return agrees with ordering them by success (ties within 2 points of
success are not counted as disagreements).
"""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING, Any

import numpy as np
from memdrive import REFERENCE_POLICIES

if TYPE_CHECKING:
    import gymnasium as gym

CONSTANT_BINS = {"always +3 m/s2": 6, "always +1 m/s2": 4}


class ConstantPolicy:
    """Always the same acceleration bin (a floor: what doing nothing clever earns)."""

    def __init__(self, action: int) -> None:
        self.action = action

    def reset(self) -> None:
        """Nothing to forget."""

    def act(self, obs: dict[str, np.ndarray]) -> int:
        """The same bin every step."""
        return self.action


def constant(action: int) -> Any:
    """A picklable factory env -> ConstantPolicy(action) for `evaluate`."""
    import functools

    return functools.partial(_make_constant, action)


def _make_constant(action: int, env: gym.Env) -> ConstantPolicy:
    return ConstantPolicy(action)


def _mean_ci(values: list[float], seed: int = 0) -> tuple[float, float, float]:
    arr = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    boots = arr[rng.integers(0, len(arr), (2000, len(arr)))].mean(1)
    return float(arr.mean()), float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))


def rank_agreement(rows: dict[str, dict[str, float]], tie: float = 0.02) -> list[str]:
    """Pairs (a, b) where a has clearly more success than b (> tie) but no higher mean return."""
    bad = []
    for a, ra in rows.items():
        for b, rb in rows.items():
            if ra["success"] > rb["success"] + tie and ra["return"] <= rb["return"]:
                bad.append(f"{a} > {b} on success but not on return")
    return bad


def run_reward_bench(episodes: int, seed: int, versions: list[int], progress: bool = False) -> dict[str, Any]:
    """The table for every scenario and version; returns {env_id: {policy: figures}, ...}."""
    import memdrive

    from compact_agent.runners.evaluate import evaluate

    policies: dict[str, Any] = {p: p for p in REFERENCE_POLICIES}
    policies.update({name: constant(b) for name, b in CONSTANT_BINS.items()})
    out: dict[str, Any] = {}
    for version in versions:
        ids = memdrive.ENV_IDS if version == 0 else memdrive.ENV_IDS_V1
        for env_id in ids:
            rows = {}
            for label, pol in policies.items():
                res = evaluate(env_id, pol, episodes=episodes, seed=seed, expert=None, progress=progress)
                mean, lo, hi = _mean_ci([r["return"] for r in res["records"]])
                m = res["metrics"]
                rows[label] = {"return": mean, "return_ci95": [lo, hi], "success": m["success_rate"],
                               "go_sr": m["go_sr"], "violation": m["violation_rate"], "timeout": m["timeout_rate"]}
            out[env_id] = {"rows": rows, "disagreements": rank_agreement(rows)}
    return out


def format_reward(result: dict[str, Any], episodes: int, seed: int) -> str:
    """Markdown table per env id."""
    lines = [f"{episodes} episodes per policy, seeds {seed}..{seed + episodes - 1}; return: mean [bootstrap 95% CI]."]
    for env_id, block in result.items():
        lines += ["", f"### {env_id}", "", "| policy | return | success | Go SR | violation | timeout |",
                  "|---|---|---|---|---|---|"]
        for label, r in block["rows"].items():
            go = "-" if r["go_sr"] is None else f"{100 * r['go_sr']:.0f}%"
            lines.append(f"| {label} | {r['return']:+.3f} [{r['return_ci95'][0]:+.3f}, {r['return_ci95'][1]:+.3f}] | "
                         f"{100 * r['success']:.0f}% | {go} | {100 * r['violation']:.0f}% | {100 * r['timeout']:.0f}% |")
        bad = block["disagreements"]
        lines.append("")
        lines.append("Return ranks the policies as success does." if not bad else
                     "Return disagrees with success: " + "; ".join(bad) + ".")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI flags."""
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=900_000, help="first seed (default 900000: no test uses it)")
    p.add_argument("--versions", type=int, nargs="+", default=[0, 1], choices=[0, 1], help="reward versions")
    p.add_argument("--json", default=None, help="write the figures here")


def run(args: argparse.Namespace) -> int:
    """Print the tables."""
    from compact_agent.checks import require_int

    require_int("--episodes", args.episodes, 1)
    require_int("--seed", args.seed, 0)
    result = run_reward_bench(args.episodes, args.seed, args.versions)
    print(format_reward(result, args.episodes, args.seed))
    if args.json:
        from compact_agent.io import write_json

        write_json(args.json, result)
    return 0


if __name__ == "__main__":
    _p = argparse.ArgumentParser()
    add_arguments(_p)
    sys.exit(run(_p.parse_args()))
