"""`compact-agent bench env`: steps/s of each memdrive env vs highway-env intersection-v0, same run.

Both sides run at simulation_frequency=12 and policy_frequency=4 with random actions, resetting on episode
end (reset time included). The ratio is memdrive steps/s over intersection-v0 steps/s.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

SIM_HZ = 12
POLICY_HZ = 4


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `bench env`."""
    parser.add_argument("--steps", type=int, default=2000, help="env steps per memdrive env (default 2000)")
    parser.add_argument("--baseline-steps", type=int, default=None,
                        help="steps of intersection-v0 (default: steps/10, at least 50; it is slow)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode and of the actions")
    parser.add_argument("--json", metavar="PATH", default=None, help="write the figures here")


def measure(env: gym.Env, steps: int, seed: int) -> dict[str, float]:
    """Steps per second of `env` over `steps` random-action steps (resets included)."""
    if steps < 1:
        raise ValueError(f"steps={steps}: expected a positive integer")
    env.action_space.seed(seed)
    env.reset(seed=seed)
    episodes = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        if term or trunc:
            episodes += 1
            env.reset()
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    # CPU time as well as wall time: on a shared machine the wall clock also counts other people's work.
    return {"steps": steps, "seconds": dt, "cpu_seconds": cpu, "steps_per_s": steps / dt,
            "cpu_steps_per_s": steps / max(cpu, 1e-9), "ms_per_step": 1000.0 * dt / steps,
            "cpu_ms_per_step": 1000.0 * cpu / steps, "episodes": episodes}


def run(args: argparse.Namespace) -> int:
    """Measure, print a table with the ratios, optionally write JSON."""
    import highway_env  # noqa: F401  (registers intersection-v0)
    import memdrive

    if args.steps < 1:
        raise ValueError(f"--steps {args.steps}: expected a positive integer")
    base_steps = args.baseline_steps if args.baseline_steps is not None else max(50, args.steps // 10)
    if base_steps < 1:
        raise ValueError(f"--baseline-steps {base_steps}: expected a positive integer")
    base_env = gym.make("intersection-v0", config={"simulation_frequency": SIM_HZ, "policy_frequency": POLICY_HZ})
    baseline = measure(base_env, base_steps, args.seed)
    base_env.close()
    results: dict[str, Any] = {
        "simulation_frequency": SIM_HZ,
        "policy_frequency": POLICY_HZ,
        "machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
        "baseline": {"env": "intersection-v0", **baseline},
        "envs": {},
    }
    print(f"{'env':34s} {'steps/s':>9s} {'ms/step':>8s} {'cpu ms/step':>12s} {'x (wall)':>9s} {'x (cpu)':>8s}")
    print(f"{'intersection-v0 (highway-env)':34s} {baseline['steps_per_s']:9.1f} {baseline['ms_per_step']:8.2f} "
          f"{baseline['cpu_ms_per_step']:12.2f} {1.0:9.1f} {1.0:8.1f}")
    ratios = []
    for env_id in memdrive.ENV_IDS:
        env = gym.make(env_id)
        m = measure(env, args.steps, args.seed)
        env.close()
        m["ratio"] = m["steps_per_s"] / baseline["steps_per_s"]
        m["cpu_ratio"] = m["cpu_steps_per_s"] / baseline["cpu_steps_per_s"]
        ratios.append((m["ratio"], m["cpu_ratio"]))
        results["envs"][env_id] = m
        print(f"{env_id:34s} {m['steps_per_s']:9.1f} {m['ms_per_step']:8.2f} {m['cpu_ms_per_step']:12.2f} "
              f"{m['ratio']:9.1f} {m['cpu_ratio']:8.1f}")
    results["min_ratio"] = float(np.min([r[0] for r in ratios]))
    results["min_cpu_ratio"] = float(np.min([r[1] for r in ratios]))
    print(f"min ratio: {results['min_ratio']:.1f}x wall, {results['min_cpu_ratio']:.1f}x cpu "
          f"(same process, same run, sim {SIM_HZ} Hz / policy {POLICY_HZ} Hz)")
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        from compact_agent.io import atomic_write_text

        atomic_write_text(path, json.dumps(results, indent=2))
    return 0
