"""BC step of the recipe model with torch's default attention backend vs the math backend, 1 and 2 threads.

    python scripts/sdpa_backend_ab.py [--recipe occluded_crossing] [--rounds 3] [--steps 6]

Both backends compute the same attention; only the kernel differs. The four settings are alternated in rounds
within one process (so the VM's drift hits them alike) and the medians of all timed steps are printed with
their ratios. Prints one JSON line at the end.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from contextlib import nullcontext
from typing import Any

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from compact_agent.bench.train_speed import bc_update_step, synthetic_batch
from compact_agent.policy.actor import get_model
from compact_agent.train.pipeline import build_actor
from compact_agent.train.recipe import load_recipe, model_config
from compact_agent.train.shipped import resolve_recipe


def make_step(recipe: Any) -> Any:
    """One full BC update of the recipe model on the `bench train-speed` synthetic batch."""
    torch.manual_seed(0)
    model = get_model(build_actor(recipe))
    batch = synthetic_batch(model_config(recipe), recipe.bc.batch, 2 * recipe.bc.T, 0)
    return bc_update_step(model, batch, recipe.bc.action_weight)


def main() -> None:
    """Alternate default and math attention at 1 and 2 threads; print medians and ratios."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recipe", default="occluded_crossing")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=6, help="timed steps per setting and round (after 2 warm-up)")
    args = p.parse_args()
    step = make_step(load_recipe(resolve_recipe(args.recipe), []))
    times: dict[tuple[int, str], list[float]] = {}
    for _ in range(args.rounds):
        for threads in (1, 2):
            torch.set_num_threads(threads)
            for backend in ("default", "math"):
                with sdpa_kernel(SDPBackend.MATH) if backend == "math" else nullcontext():
                    for i in range(2 + args.steps):
                        t0 = time.perf_counter()
                        step()
                        if i >= 2:
                            times.setdefault((threads, backend), []).append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    for threads in (1, 2):
        d, m = med[(threads, "default")], med[(threads, "math")]
        print(f"threads {threads}: default {d * 1e3:.1f} ms, math {m * 1e3:.1f} ms, math is x{d / m:.3f} the speed")
    print(f"second thread: default x{med[(1, 'default')] / med[(2, 'default')]:.2f}, "
          f"math x{med[(1, 'math')] / med[(2, 'math')]:.2f}")
    print(json.dumps({f"{t}_{b}_ms": round(v * 1e3, 1) for (t, b), v in med.items()} | {"torch": torch.__version__}))


if __name__ == "__main__":
    main()
