"""Outcomes of evaluated episodes split by what the seed drew (memdrive's scenario_params).

    python scripts/breakdown.py runs/oc/eval/memdrive_OccludedCrossing-v0/final.json [more results JSON ...]

OccludedCrossing episodes are split by `case` (hidden / control / none), UnprotectedLeft episodes by the
behaviour of the first oncoming vehicle (yield / keep), AllWayStop by the number of other vehicles. Each
cell is a rate in % with its Wilson 95% interval and the count; the seeds are replayed to read the case.
`late` counts safe arrivals that are not Go successes: a stop was required and the ego left more than
`t_tol` after its right of way (docs/metrics.md), the hesitation that success alone does not see.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from typing import Any

import gymnasium as gym
import memdrive  # noqa: F401  (registers the memdrive/* ids)
from memdrive.metrics import wilson_interval

from compact_agent.io import read_json

OUTCOMES = ("success", "late", "violation", "timeout", "collision")


def outcome(rec: dict[str, Any], name: str) -> bool:
    """Whether one episode record has `name` (an OUTCOMES entry)."""
    if name == "late":
        return bool(rec.get("success") and rec.get("stop_required") and not rec.get("go_success"))
    return bool(rec.get(name))


def case_of(params: dict[str, Any]) -> str:
    """The case label of one episode from its scenario_params."""
    if "case" in params:
        return str(params["case"])
    npcs = [v for v in params["vehicles"] if v["kind"] != "ego"]
    behaviours = [v["behaviour"] for v in npcs if v["behaviour"] in ("yield", "keep")]
    if behaviours:
        return f"first oncoming {behaviours[0]}"
    return f"{len(npcs)} other vehicles"


def breakdown(results: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """case -> {"n": episodes, outcome: (count, rate, interval)} for one results JSON (with records)."""
    env = gym.make(results["env"], **results.get("env_kwargs", {}))
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for rec in results["records"]:
        env.reset(seed=int(rec["seed"]))
        groups[case_of(env.unwrapped.scenario_params())].append(rec)
    env.close()
    out = {}
    for case, recs in sorted(groups.items()):
        row: dict[str, Any] = {"n": len(recs)}
        for k in OUTCOMES:
            c = sum(outcome(r, k) for r in recs)
            row[k] = (c, c / len(recs), wilson_interval(c, len(recs)))
        out[case] = row
    return out


def main() -> None:
    """Print one table per results file."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="+", help="results JSON written by `compact-agent eval --json`")
    args = ap.parse_args()
    for path in args.results:
        res = read_json(path)  # docs/results keeps these gzipped: X.json is read from X.json.gz
        print(f"{res['env']}  policy={res['policy']}  episodes={len(res['records'])}")
        print(f"  {'case':<22}{'n':>5}" + "".join(f"{k:>26}" for k in OUTCOMES))
        for case, row in breakdown(res).items():
            cells = "".join(f"{f'{100 * r:.1f} [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}] ({c})':>26}"
                            for c, r, ci in (row[k] for k in OUTCOMES))
            print(f"  {case:<22}{row['n']:>5}{cells}")


if __name__ == "__main__":
    main()
