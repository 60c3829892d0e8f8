"""The PPO-vs-BC tables of docs/training.md from the `eval.json` of PPO runs (`compact-agent train` run dirs).

    python scripts/ppo_table.py RUN_DIR [RUN_DIR ...]

Per run and env: BC, last PPO iterate (`final`) and the validation-selected iterate (`ppo_best`) with Wilson
intervals and counts, then `final - bc` and `ppo_best - bc` paired by seed with bootstrap 95% intervals.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

RATES = ("success_rate", "go_sr", "stop_sr", "collision_rate", "violation_rate", "timeout_rate")


def _rate(res: dict[str, Any], key: str) -> str:
    v = res["metrics"].get(key)
    if v is None:
        return "-"
    ci = res.get("ci95", {}).get(key)
    return f"{100 * v:.1f} [{100 * ci[0]:.1f}, {100 * ci[1]:.1f}]" if ci else f"{100 * v:.1f}"


def _diff(row: dict[str, Any]) -> str:
    if row.get("diff") is None:
        return "-"
    lo, hi = row["ci95"]
    return f"{100 * row['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def table(run: Path) -> str:
    """Markdown tables of one PPO run's evaluation."""
    ev = json.loads((run / "eval.json").read_text())
    best = json.loads((run / "summary.json").read_text())["metrics"].get("ppo_best", {})
    out = []
    for env_id, per in ev.items():
        out.append(f"{run.name}, {env_id} (ppo-best: iteration {best.get('iter')}, validation success "
                   f"{best.get('val_success')})\n")
        out.append("| policy | " + " | ".join(k.replace("_rate", "").replace("_", " ") for k in RATES) + " |")
        out.append("|---" * (len(RATES) + 1) + "|")
        for label in ("bc", "final", "ppo_best"):
            if label in per:
                out.append(f"| {label} | " + " | ".join(_rate(per[label], k) for k in RATES) + " |")
        out.append("")
        out.append("| paired | " + " | ".join(k.replace("_rate", "").replace("_", " ") for k in RATES) + " | pairs |")
        out.append("|---" * (len(RATES) + 2) + "|")
        for pair, rows in per.get("paired", {}).items():
            n = rows["success_rate"]["n_pairs"]
            out.append(f"| {pair} | " + " | ".join(_diff(rows[k]) for k in RATES) + f" | {n} |")
        out.append("")
    return "\n".join(out)


if __name__ == "__main__":
    print("\n".join(table(Path(p)) for p in sys.argv[1:]))
