"""`compact-agent bench {env,efficiency,suite,ladder,reward,train-speed}`: each benchmark lives in its own module."""

from __future__ import annotations

import argparse
import importlib

_BENCHES = {
    "env": ("compact_agent.bench.env_speed", "steps/s of memdrive envs vs highway-env intersection-v0"),
    "efficiency": ("compact_agent.bench.efficiency", "latency and peak memory: dense vs compact memory (paper configuration, or --policies)"),
    "suite": ("compact_agent.experiments.suite", "behavioural benchmark of policies across the scenario suite"),
    "ladder": ("compact_agent.experiments.ladder", "train and evaluate the ablation ladder with one recipe (Table I)"),
    "reward": ("compact_agent.experiments.reward", "does the return rank policies as success does (per reward version)"),
    "train-speed": ("compact_agent.bench.train_speed", "BC step time and GFLOP/s against the same core's matmul"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add one sub-subcommand per benchmark."""
    sub = parser.add_subparsers(dest="bench", required=True, metavar="BENCH")
    for name, (module, help_text) in _BENCHES.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise
            p.set_defaults(_bench_run=None, _bench_missing=module)
            continue
        mod.add_arguments(p)
        p.set_defaults(_bench_run=mod.run)


def run(args: argparse.Namespace) -> int:
    """Run the chosen benchmark."""
    if args._bench_run is None:
        raise ValueError(f"benchmark {args.bench!r} is not available in this build ({args._bench_missing})")
    return int(args._bench_run(args) or 0)
