"""Soak test: a long closed-loop evaluation across the memdrive scenarios with the process RSS sampled.

    python scripts/soak.py --episodes 10000 --every 100 --json soak.json

Each episode goes through `compact_agent.runners.rollout.run_episode` (the `eval` code path) and
`memdrive.metrics.episode_record`; the envs and the policy live for the whole run, one per scenario, so a
leak in reset/step, the policy or the metrics shows as growing RSS. Only counters are kept between episodes
(keeping every record would itself grow memory). The JSON holds the (episode, rss_mb) samples, the growth
after warm-up and the outcome counts.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path
from typing import Any


def rss_mb() -> float:
    """Resident set size of this process in MiB (psutil when installed, else /proc/self/status VmRSS)."""
    try:
        import psutil
    except ModuleNotFoundError:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
        raise RuntimeError("no psutil and no VmRSS in /proc/self/status: cannot measure RSS") from None
    return psutil.Process().memory_info().rss / 2**20


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """Command-line options of the soak script."""
    import memdrive

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10_000, help="total episodes, round-robin over --envs")
    p.add_argument("--every", type=int, default=100, help="sample RSS every K episodes")
    p.add_argument("--policy", default="rule-history", help="any `eval --policy` value (default rule-history)")
    p.add_argument("--envs", nargs="+", default=list(memdrive.ENV_IDS), help="scenario ids")
    p.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i")
    p.add_argument("--warmup", type=float, default=0.1,
                   help="fraction of the run excluded from the growth figure (allocator and caches settle)")
    p.add_argument("--json", type=Path, default=Path("soak.json"), help="output JSON")
    args = p.parse_args(argv)
    if args.episodes < 1:
        raise SystemExit(f"soak: --episodes={args.episodes}: expected >= 1")
    if args.every < 1:
        raise SystemExit(f"soak: --every={args.every}: expected >= 1")
    if not 0.0 <= args.warmup < 1.0:
        raise SystemExit(f"soak: --warmup={args.warmup}: expected in [0, 1)")
    return args


def growth(samples: list[tuple[int, float]], warmup_episode: int) -> dict[str, Any]:
    """RSS growth after warm-up: last minus first sample, and a least-squares slope in MiB per 1000 episodes."""
    import numpy as np

    post = [(e, r) for e, r in samples if e >= warmup_episode] or samples
    e = np.array([s[0] for s in post], dtype=float)
    r = np.array([s[1] for s in post], dtype=float)
    slope = float(np.polyfit(e, r, 1)[0] * 1000.0) if len(post) >= 2 and np.ptp(e) > 0 else 0.0
    return {"from_episode": int(e[0]), "to_episode": int(e[-1]), "rss_first_mb": float(r[0]),
            "rss_last_mb": float(r[-1]), "growth_mb": float(r[-1] - r[0]), "slope_mb_per_1000_episodes": slope,
            "rss_max_mb": float(max(s[1] for s in samples))}


def main(argv: list[str] | None = None) -> int:
    """Run the soak and write the JSON."""
    args = parse_args(argv)
    from memdrive.metrics import episode_record

    from compact_agent.runners.rollout import make_env, resolve_policy, run_episode

    envs = {e: make_env(e) for e in args.envs}
    policies = {e: resolve_policy(args.policy, env) for e, env in envs.items()}
    counts = {e: {"episodes": 0, "steps": 0, "success": 0, "collision": 0, "violation": 0, "timeout": 0}
              for e in envs}
    samples: list[tuple[int, float]] = [(0, rss_mb())]
    t0 = time.perf_counter()
    ids = list(envs)
    for i in range(args.episodes):
        env_id = ids[i % len(ids)]
        infos, _ = run_episode(envs[env_id], policies[env_id], args.seed + i)
        rec = episode_record(infos)
        c = counts[env_id]
        c["episodes"] += 1
        c["steps"] += len(infos)
        for k in ("success", "collision", "violation", "timeout"):
            c[k] += bool(rec[k])
        del infos, rec
        if (i + 1) % args.every == 0 or i + 1 == args.episodes:
            gc.collect()  # measure live memory, not garbage awaiting a cycle collection
            samples.append((i + 1, rss_mb()))
            dt = time.perf_counter() - t0
            print(f"episode {i + 1}/{args.episodes}  rss {samples[-1][1]:.1f} MiB  "
                  f"{(i + 1) / dt:.1f} ep/s  elapsed {dt:.0f} s", flush=True)
    for env in envs.values():
        env.close()
    result = {
        "policy": args.policy, "envs": ids, "episodes": args.episodes, "every": args.every, "seed": args.seed,
        "elapsed_s": time.perf_counter() - t0, "pid": os.getpid(), "python": sys.version.split()[0],
        "growth": growth(samples, int(args.warmup * args.episodes)), "counts": counts,
        "samples": [{"episode": e, "rss_mb": r} for e, r in samples],
    }
    from compact_agent.io import atomic_write_text

    atomic_write_text(args.json, json.dumps(result, indent=1))
    g = result["growth"]
    print(f"RSS {g['rss_first_mb']:.1f} -> {g['rss_last_mb']:.1f} MiB over episodes {g['from_episode']}.."
          f"{g['to_episode']} (growth {g['growth_mb']:+.1f} MiB, slope {g['slope_mb_per_1000_episodes']:+.2f} "
          f"MiB/1000 episodes); wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
