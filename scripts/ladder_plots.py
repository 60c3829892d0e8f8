"""Figures of an ablation ladder: rates per variant with their 95% intervals, and BC/DAgger learning curves.

    python scripts/ladder_plots.py LADDER_DIR --out docs/img --name oc

Writes `<name>_rates.png` (success, Go SR, violation and timeout per trained variant and reference policy,
Wilson 95% intervals drawn) and `<name>_curves.png` (L_traj and action accuracy per variant against
update steps, DAgger rounds after the BC steps) from the ladder's `summary.json` and `runs/*/metrics.jsonl`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

RATES = (("success_rate", "success"), ("go_sr", "Go SR"), ("violation_rate", "violation"),
         ("timeout_rate", "timeout"))


def curve_records(recs: list[dict]) -> list[dict]:
    """The BC and DAgger loss records of one run, without those a resumed run re-did: within a phase (or a
    DAgger round, which starts at its header record) a step at or below one already logged means a later
    process took over from a checkpoint there, so the earlier process's records from that step on are dropped."""
    out: list[dict] = []
    for r in recs:
        if r.get("phase") not in ("bc", "dagger"):
            continue
        if "loss" in r:
            while out and out[-1]["phase"] == r["phase"] and "loss" in out[-1] and out[-1]["step"] >= r["step"]:
                out.pop()
        out.append(r)
    return [r for r in out if "loss" in r]


def main(argv: list[str] | None = None) -> int:
    """Draw both figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from compact_agent.train.logging import read_metrics

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("ladder", type=Path)
    p.add_argument("--out", type=Path, default=Path("docs/img"))
    p.add_argument("--name", default="ladder")
    args = p.parse_args(argv)
    summary = json.loads((args.ladder / "summary.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)

    rows = {f"{v} s{s}": agg for v, per in summary["per_seed"].items() for s, agg in per.items()}
    rows.update(summary["baselines"])
    fig, ax = plt.subplots(figsize=(max(6, 1.3 * len(rows)), 3.6))
    width = 0.8 / len(RATES)
    for i, (key, label) in enumerate(RATES):
        xs, ys, lo, hi = [], [], [], []
        for j, agg in enumerate(rows.values()):
            value, ci = agg["metrics"][key], agg["ci95"][key]
            if value is None or ci is None:
                continue
            xs.append(j + (i - (len(RATES) - 1) / 2) * width)
            ys.append(100 * value)
            lo.append(100 * (value - ci[0]))
            hi.append(100 * (ci[1] - value))
        ax.bar(xs, ys, width, yerr=[lo, hi], capsize=2, label=label)
    ax.set_xticks(range(len(rows)), list(rows), rotation=20, ha="right")
    ax.set_ylabel("% of episodes (95% CI)")
    ax.set_ylim(0, 105)
    ax.set_title(f"{summary['env'].split('/')[-1]}: {summary['episodes']} held-out episodes per bar", fontsize=10)
    ax.legend(ncol=len(RATES), fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.28))
    fig.tight_layout()
    fig.savefig(args.out / f"{args.name}_rates.png", dpi=110)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.4))
    for run in sorted((args.ladder / "runs").iterdir()):
        recs = curve_records(read_metrics(run))
        if not recs:
            continue
        bc_steps = max((r["step"] for r in recs if r["phase"] == "bc"), default=0)
        xs, offset, last_phase = [], 0, "bc"
        for r in recs:  # DAgger steps restart per round: lay them after the BC steps
            if r["phase"] == "dagger" and last_phase == "bc":
                offset = bc_steps
            if r["phase"] == "dagger" and xs and r["step"] + offset < xs[-1]:
                offset = xs[-1]
            last_phase = r["phase"]
            xs.append(r["step"] + offset)
        a1.plot(xs, [r["traj"] for r in recs], label=run.name, lw=1)
        a2.plot(xs, [r["accel_acc"] for r in recs], label=run.name, lw=1)
        a1.axvline(bc_steps, color="grey", lw=0.5, ls=":")
    # L_traj, the term every variant shares (compact adds KL, commitment and reconstruction terms).
    a1.set(xlabel="update step (BC, then DAgger rounds)", ylabel="L_traj (training batch)", yscale="log")
    a2.set(xlabel="update step (BC, then DAgger rounds)", ylabel="action-token accuracy (training batch)")
    a2.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out / f"{args.name}_curves.png", dpi=110)
    print(f"wrote {args.out / f'{args.name}_rates.png'} and {args.out / f'{args.name}_curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
