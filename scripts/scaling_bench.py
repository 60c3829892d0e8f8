"""Local processes vs Ray on this machine: evaluation episodes/s and the cost of one task (docs/scaling.md).

    python scripts/scaling_bench.py --episodes 200 --workers 2 --rounds 2 [--json PATH]

Both backends run the same evaluation (rule-history on OccludedCrossing, no expert reference) alternately
in one process, after one warm-up each (the Ray figure then excludes Ray's start-up, printed on its own).
The per-task overhead is the wall time per task of a pool that only returns its argument.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time


def _noop(x: int) -> int:
    return x


def main() -> None:
    """Print and optionally save the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--tasks", type=int, default=400, help="no-op tasks for the per-task overhead")
    ap.add_argument("--niceness", type=int, default=None,
                    help="RAY_worker_niceness for the Ray workers (Ray's default is 15; local workers run at 0)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.niceness is not None:
        os.environ["RAY_worker_niceness"] = str(args.niceness)  # read by the raylet that ray.init starts

    import ray

    from compact_agent.runners.evaluate import evaluate
    from compact_agent.runners.workers import run_tasks

    env = "memdrive/OccludedCrossing-v0"
    t0 = time.perf_counter()
    ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
    list(run_tasks(_noop, range(args.workers), args.workers, backend="ray"))
    startup = time.perf_counter() - t0
    times: dict[str, list[float]] = {"local": [], "ray": []}
    first = None
    for r in range(args.rounds + 1):
        for backend in ("local", "ray"):
            t = time.perf_counter()
            res = evaluate(env, "rule-history", args.episodes, 300_000, workers=args.workers, expert=None,
                           progress=False, backend=backend)
            dt = time.perf_counter() - t
            first = first or res["records"]
            assert res["records"] == first, "the backends disagree"
            if r:  # round 0 warms both up (Ray's workers import the package once)
                times[backend].append(dt)
    overhead = {}
    for backend in ("local", "ray"):
        t = time.perf_counter()
        list(run_tasks(_noop, range(args.tasks), args.workers, backend=backend))
        overhead[backend] = (time.perf_counter() - t) / args.tasks * 1e3
    ray.shutdown()
    eps = {b: args.episodes / statistics.median(v) for b, v in times.items()}
    out = {"episodes": args.episodes, "workers": args.workers, "rounds": args.rounds,
           "wall_s": times, "episodes_per_s": eps, "ratio_ray_vs_local": eps["ray"] / eps["local"],
           "ms_per_noop_task": overhead, "ray_startup_s": startup,
           "ray_worker_niceness": os.environ.get("RAY_worker_niceness", "15 (Ray's default)")}
    print(f"Ray worker niceness: {out['ray_worker_niceness']}")
    print(f"episodes/s with {args.workers} workers: local {eps['local']:.2f}, ray {eps['ray']:.2f} "
          f"(ray / local x{out['ratio_ray_vs_local']:.2f}; wall s per round {times})")
    print(f"ms per no-op task: local {overhead['local']:.2f}, ray {overhead['ray']:.2f}; "
          f"ray start-up (init + first tasks) {startup:.1f} s")
    if args.json:
        from compact_agent.io import write_json

        write_json(args.json, out)


if __name__ == "__main__":
    main()
