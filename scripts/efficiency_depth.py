"""Where compression pays per decision: compact vs dense on the fast streaming path as the backbone deepens.

    python scripts/efficiency_depth.py --json docs/results/efficiency-depth/depth.json

The shipped policies have a one-layer backbone, and the fast path runs that layer only at the decision position
over cached keys and values, so dense's 1,280 memory tokens cost one attention row and compact's three Q-former
levels cost more than they save. With more layers every memory token goes through every layer but the last at
each decision, which is where the paper's long-context cost lives. This script takes the shipped
OccludedCrossing configurations (`pretrained:occluded-crossing`, compact, 112 memory tokens, and
`pretrained:oc-dense-s0`, 1,280 tokens), changes only `n_layers` (and, with `--d-models`, `d_model`), builds
untrained models (latency does not depend on the weights' values), and times batch-1 and batch-32 decisions on
the same recorded observations, the configurations alternated in rounds in one process at one torch thread.
The 1-minute load average at the start and end is recorded; `--json` is refused on a loaded machine unless
`--allow-loaded`.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path
from typing import Any

COMPACT, DENSE = "occluded-crossing", "oc-dense-s0"


def main(argv: list[str] | None = None) -> int:
    """Time every (d_model, depth, method, batch) configuration; print the table; write --json."""
    import torch

    from compact_agent.bench.measure import load_average, machine_loaded
    from compact_agent.bench.policy_latency import Feed, record_observations
    from compact_agent.io import write_json
    from compact_agent.model.backbone import CompactVA
    from compact_agent.model.config import CompactVAConfig
    from compact_agent.pretrained import index, pretrained_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--depths", type=int, nargs="+", default=[1, 2, 4, 8], help="backbone layers")
    ap.add_argument("--d-models", type=int, nargs="+", default=[32], help="model widths (heads of 16)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--decisions", type=int, default=10, help="timed decisions per round")
    ap.add_argument("--max-load", type=float, default=0.5, help="1-min load per core above which a run is loaded")
    ap.add_argument("--allow-loaded", action="store_true")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    for name, vals in (("--depths", args.depths), ("--d-models", args.d_models), ("--batches", args.batches)):
        if any(v < 1 for v in vals):
            ap.error(f"{name} {vals}: expected positive integers")
    if any(d % 16 for d in args.d_models):
        ap.error(f"--d-models {args.d_models}: expected multiples of 16 (heads of 16, as shipped)")
    torch.set_num_threads(1)
    load_start = load_average()
    base = {m: CompactVAConfig.from_dict(_config(pretrained_dir(m))) for m in (COMPACT, DENSE)}
    env_id = index()[COMPACT]["env"]
    obs = record_observations(env_id, 120)
    feeds: dict[tuple[int, int, str, int], Any] = {}
    params: dict[tuple[int, int, str], int] = {}
    for d in args.d_models:
        for depth in args.depths:
            for cfg in base.values():
                torch.manual_seed(0)
                model = CompactVA(cfg.replace(n_layers=depth, d_model=d, n_heads=d // 16)).eval()
                params[(d, depth, cfg.variant)] = sum(p.numel() for p in model.parameters())
                for b in args.batches:
                    feeds[(d, depth, cfg.variant, b)] = Feed(model, "fast", b, obs)
    times: dict[tuple[int, int, str, int], list[float]] = {k: [] for k in feeds}
    for _ in range(args.rounds):
        for key, feed in feeds.items():  # alternated: every configuration once per round
            t0 = time.perf_counter()
            for _ in range(args.decisions):
                feed.decide()
            times[key].append((time.perf_counter() - t0) / args.decisions)
    load_end = load_average()
    cores = load_end["cores"]
    loaded = machine_loaded(load_start, load_end, args.max_load)
    rows = []
    for (d, depth, variant, b), ts in times.items():
        rows.append({"d_model": d, "n_layers": depth, "variant": variant, "batch": b,
                     "decision_ms": 1e3 * statistics.median(ts), "min_ms": 1e3 * min(ts), "max_ms": 1e3 * max(ts),
                     "params": params[(d, depth, variant)],
                     "memory_tokens": base[COMPACT if variant == "compact" else DENSE].memory_tokens()})
    print(f"{'d_model':>7} {'layers':>6} {'batch':>5} {'dense ms':>9} {'compact ms':>10} {'dense/compact':>13}")
    for d in args.d_models:
        for depth in args.depths:
            for b in args.batches:
                dm = 1e3 * statistics.median(times[(d, depth, "dense", b)])
                cm = 1e3 * statistics.median(times[(d, depth, "compact", b)])
                print(f"{d:>7} {depth:>6} {b:>5} {dm:>9.2f} {cm:>10.2f} {dm / cm:>12.2f}x")
    print(f"load average (1 min) at start {load_start['load1']:.2f}, at end {load_end['load1']:.2f} on {cores} cores"
          + (" -- LOADED: timings are not fair" if loaded else ""))
    if args.json:
        if loaded and not args.allow_loaded:
            print("refusing to write --json from a loaded machine (--allow-loaded writes it, marked loaded)")
            return 1
        write_json(args.json, {"policies": {"compact": COMPACT, "dense": DENSE}, "env": env_id,
                               "torch": torch.__version__, "threads": 1, "rounds": args.rounds,
                               "decisions_per_round": args.decisions, "path": "fast", "rows": rows,
                               "load": {"start": load_start, "end": load_end, "loaded": loaded}})
    return 0


def _config(directory: Any) -> dict[str, Any]:
    """The config.json of a pretrained directory (a Path or an importlib Traversable)."""
    import json

    return json.loads((directory / "config.json").read_text())


if __name__ == "__main__":
    sys.exit(main())
