"""PPO learning curves of `compact-agent train` runs: validation success per iteration and the success of the
episodes that ended in each training batch (sampled actions), one line per run.

    python scripts/ppo_plots.py RUN_DIR [RUN_DIR ...] --out docs/img/ppo_curves.png
"""

from __future__ import annotations

import argparse
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    """Draw the figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from compact_agent.train.logging import read_metrics

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    fig, (ax_val, ax_batch) = plt.subplots(1, 2, figsize=(10, 3.6), sharey=True)
    for run in args.runs:
        val = read_metrics(run, "ppo_val")
        ax_val.plot([r["iter"] for r in val], [100 * r["val_success"] for r in val], marker="o", label=run.name)
        batches = [r for r in read_metrics(run, "ppo") if "success_rate" in r and r.get("episodes")]
        ax_batch.plot([r["step"] for r in batches], [100 * r["success_rate"] for r in batches], label=run.name)
    ax_val.set(title="validation success (greedy, 100 seeds)", xlabel="PPO iteration (1,024 frames)",
               ylabel="success %")
    ax_batch.set(title="training batches (sampled actions)", xlabel="PPO iteration (1,024 frames)")
    for ax in (ax_val, ax_batch):
        ax.grid(alpha=0.3)
    ax_val.legend(fontsize=8)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
