"""General driving (the paper's closed-loop check): shipped `compact` vs `short` policies on nominal episodes.

Nominal means the memory-dependent event is switched off: OccludedCrossing without a hidden car, AllWayStop
without contenders, UnprotectedLeft without oncoming traffic or an opposing turner. Every policy runs on the
same seeds; `compact - short` is paired by seed, per training seed. Compression must not cost general skill.

    python scripts/general_driving.py --episodes 500 --seed 100000 --batch 16 --out docs/results/general
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from compact_agent.io import atomic_write_text, read_json
from compact_agent.pretrained import index
from compact_agent.runners.evaluate import compare, evaluate

# scenario prefix of the pretrained names -> (env id, the env options that switch the memory event off)
NOMINAL: dict[str, tuple[str, dict[str, Any]]] = {
    "oc": ("memdrive/OccludedCrossing-v0", {"hidden_prob": 0.0}),
    "aws": ("memdrive/AllWayStop-v0", {"n_vehicles_min": 0, "n_vehicles_max": 0}),
    "ul": ("memdrive/UnprotectedLeft-v0", {"n_oncoming_min": 0, "n_oncoming_max": 0, "turner_prob": 0.0}),
}
METRICS = ("success_rate", "collision_rate", "violation_rate", "timeout_rate")


def pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}"


def main(argv: list[str] | None = None) -> int:
    """Evaluate every shipped compact/short policy on nominal episodes and print the paired tables."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="+", default=list(NOMINAL), choices=list(NOMINAL))
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=100_000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    names = sorted(index())
    lines = ["| scenario | policy | success | collision | violation | timeout |", "|---|---|---|---|---|---|"]
    paired = ["| scenario | training seed | compact - short: success | collision | pairs |", "|---|---|---|---|---|"]
    for sc in args.scenarios:
        env_id, kwargs = NOMINAL[sc]
        policies = [n for n in names if n.startswith((f"{sc}-compact-s", f"{sc}-short-s"))]
        if not policies:
            print(f"{sc}: no shipped compact/short policy; skipped")
            continue
        results: dict[str, Any] = {}
        for name in [*policies, "rule-history"]:
            path = args.out / sc / f"{name}.json"
            if path.is_file() or path.with_name(path.name + ".gz").is_file():  # resumable: a finished evaluation is kept
                results[name] = read_json(path)
            else:
                spec = name if name == "rule-history" else f"pretrained:{name}"
                results[name] = evaluate(env_id, spec, episodes=args.episodes, seed=args.seed, env_kwargs=kwargs,
                                         expert=None, progress=False, json_path=path,
                                         batch=1 if name == "rule-history" else args.batch)
            m = results[name]["metrics"]
            lines.append(f"| {env_id.split('/')[1]} | {name} | " + " | ".join(pct(m.get(k)) for k in METRICS) + " |")
        for comp in (n for n in policies if "-compact-s" in n):
            short = comp.replace("-compact-", "-short-")
            if short not in results:
                continue
            rows = compare(results[comp], results[short])["rows"]
            cells = []
            for k in ("success_rate", "collision_rate"):
                r = rows[k]
                cells.append(f"{100 * r['diff']:+.1f} [{100 * r['ci95'][0]:+.1f}, {100 * r['ci95'][1]:+.1f}]")
            paired.append(f"| {env_id.split('/')[1]} | {comp.rsplit('-s', 1)[1]} | {cells[0]} | {cells[1]} | "
                          f"{rows['success_rate']['n_pairs']} |")
    text = "\n".join(lines + [""] + paired) + "\n"
    args.out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out / "summary.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
