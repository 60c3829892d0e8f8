"""Reference policies across each scenario's configuration ranges (not only the defaults).

    python scripts/config_ranges.py [--episodes 30] [--points 5] [--json out.json]
    python scripts/config_ranges.py --envs memdrive/OccludedCrossing-v1 --policies expert pretrained:occluded-crossing \
        --ends --episodes 100 --tolerance 0.10 --json out.json     # a trained policy at the ends of each range

For every config key of every scenario (its SPEC range), the key is set to `--points` values spread over
its range, the other keys staying at their defaults. A `_min`/`_max` pair moves together where it has to
stay ordered. The policies (default: the expert and rule-history; the first must be `expert`) then run the
same seeds (disjoint from every training, test and benchmark seed: 700000+). Prints one row per (scenario,
key, value): success of each policy with counts, and whether the expert reaches 98% and every other policy is
within `--tolerance` (default 5 points) of it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

SEED = 700_000
# Keys whose linear points would be meaningless: the frequencies must divide, and the time limit's interest
# is where it starts to cut episodes short.
VALUES: dict[str, list[Any]] = {
    "simulation_frequency": [4, 8, 12, 24, 60, 120],
    "policy_frequency": [1, 2, 3, 4, 6, 12],
    "time_limit": [10.0, 15.0, 20.0, 25.0, 30.0, 40.0, 60.0, 600.0],
}


def _values(typ: type, lo: float, hi: float, points: int) -> list[Any]:
    vals = np.linspace(lo, hi, points)
    out = sorted({int(round(v)) for v in vals}) if typ is int else [round(float(v), 3) for v in vals]
    return out


def _config_for(cls: Any, key: str, value: Any) -> dict[str, Any]:
    """{key: value} plus the partner of a _min/_max pair moved so that min <= max holds."""
    cfg = {key: value}
    defaults = cls.default_config()
    for a, b in (("_min", "_max"), ("_max", "_min")):
        other = key[: -len(a)] + b
        if key.endswith(a) and other in defaults:
            if (a == "_min" and value > defaults[other]) or (a == "_max" and value < defaults[other]):
                cfg[other] = value
    return cfg


def _success(env_id: str, policy: str, cfg: dict[str, Any], episodes: int) -> tuple[int, int]:
    from compact_agent.runners.evaluate import evaluate

    batch = 32 if policy.startswith(("pretrained:", "checkpoint:")) else 1  # the same results, faster
    res = evaluate(env_id, policy, episodes=episodes, seed=SEED, env_kwargs=cfg, expert=None, progress=False,
                   batch=batch)
    num, den = res["counts"]["success_rate"]
    return int(num), int(den)


def main(argv: list[str] | None = None) -> int:
    """Run the sweep, print the table, optionally write JSON."""
    import gymnasium as gym
    import memdrive

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--points", type=int, default=5)
    p.add_argument("--skip", nargs="*", default=["render_size", "sensor_range"],
                   help="keys not swept (rendering only; sensor range changes what is observable by design)")
    p.add_argument("--keys", nargs="*", default=None, help="only these keys (default: all)")
    p.add_argument("--envs", nargs="*", default=None, help="only these env ids (default: all)")
    p.add_argument("--policies", nargs="+", default=["expert", "rule-history"],
                   help="policies to run, the expert first (default: expert rule-history)")
    p.add_argument("--tolerance", type=float, default=0.05,
                   help="largest success gap to the expert that still holds (default 0.05)")
    p.add_argument("--ends", action="store_true",
                   help="each key at the two ends of its documented range only (the validated range where the "
                        "scenario has one, else its SPEC range)")
    p.add_argument("--json", default=None, help="write the rows here (rewritten after every row: resumable)")
    args = p.parse_args(argv)
    if args.policies[0] != "expert":
        p.error(f"--policies: expected 'expert' first (the others are compared with it), got {args.policies}")
    from compact_agent.io import read_json, write_json

    rows: list[dict[str, Any]] = read_json(args.json) if args.json and Path(args.json).is_file() else []
    done = {(r["env"], r["key"], r["value"]) for r in rows}
    print("| scenario | key | value | " + " | ".join(f"{q} success" for q in args.policies) + " | holds |")
    print("|---|---|---|" + "---|" * len(args.policies) + "---|")
    for env_id in args.envs or memdrive.ENV_IDS:
        env = gym.make(env_id)
        cls = type(env.unwrapped)
        env.close()
        from memdrive.config import COMMON_SPEC

        spec = {**COMMON_SPEC, **cls.SPEC}
        for key, (typ, lo, hi, _default) in spec.items():
            if key in args.skip or (args.keys is not None and key not in args.keys):
                continue
            if args.ends:
                lo, hi = getattr(cls, "VALIDATED", {}).get(key, (lo, hi))
                values = [typ(lo), typ(hi)]
            else:
                values = VALUES.get(key) or _values(typ, lo, hi, args.points)
            for value in values:
                if (env_id, key, value) in done:
                    continue
                cfg = _config_for(cls, key, value)
                try:
                    got = {q: _success(env_id, q, cfg, args.episodes) for q in args.policies}
                except ValueError as exc:  # a combination the env refuses
                    print(f"| {env_id.split('/')[1]} | {key} | {value} | refused: {exc} |" + " |" * len(args.policies),
                          flush=True)
                    continue
                e = got["expert"]
                holds = e[0] / e[1] >= 0.98 and all((e[0] - r[0]) / e[1] <= args.tolerance for r in got.values())
                rows.append({"env": env_id, "key": key, "value": value, "config": cfg,
                             **{q.replace("-", "_"): r for q, r in got.items()}, "holds": holds})
                print(f"| {env_id.split('/')[1]} | {key} | {value} | "
                      + " | ".join(f"{r[0]}/{r[1]}" for r in got.values()) + f" | {'yes' if holds else '**no**'} |",
                      flush=True)
                if args.json:
                    write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
