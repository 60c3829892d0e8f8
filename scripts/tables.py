"""Regenerate the results tables of README.md and docs/*.md from the result files they cite.

    python scripts/tables.py            # rewrite every marked block in place
    python scripts/tables.py --check    # exit 1 (naming the blocks) when a published block differs from its files

A table lives between `<!-- table:NAME -->` and `<!-- /table -->` in a Markdown file; NAME is a key of TABLES
below, each a function that reads result files (docs/results, or the shipped policies' records in
compact_agent/pretrained/index.json) and returns the Markdown. Every number in such a block comes from a file;
the file is named in the table or beside it. tests/test_published_numbers.py runs the check.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable, Iterable, Mapping
from functools import cache
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results"
INDEX = ROOT / "compact_agent" / "pretrained" / "index.json"
V1 = "docs/results/v1"  # the v1 recipes' cells (scripts/v1_cells.sh), per recipe and training seed
V1_UL_FIRST = "docs/results/v1-ul-first"  # the first unprotected_left recipe's cells (16-step PPO), since replaced
V1_UL_SECOND = "docs/results/v1-ul-second"  # unprotected_left on -v1 (no object velocities), since replaced
V1_AWS_FIRST = "docs/results/v1-aws-first"  # the first all_way_stop recipe's cells (the ladder's layout), since replaced
# Each v1 recipe's shipped dense twin (an older recipe's policy) on the same report seeds.
V1_DENSE = "docs/results/v1-dense-twins"
DENSE_TWIN = {"occluded_crossing": "oc-dense-s0", "all_way_stop": "aws-dense-s0", "unprotected_left": "ul-dense-s0"}
BLOCK = re.compile(r"(<!-- table:(?P<name>[a-z0-9-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)


def _read(rel: str) -> Any:
    """A result file by its path from the repository root (`X.json` is read from `X.json.gz` where gzipped)."""
    sys.path.insert(0, str(ROOT))
    from compact_agent.io import read_json

    return read_json(ROOT / rel)


@cache
def _index() -> dict[str, Any]:
    return json.loads(INDEX.read_text())


def pct(x: float | None) -> str:
    """A rate as a percentage with one decimal; '-' where the metric does not apply."""
    return "-" if x is None else f"{100 * x:.1f}"


def pct_ci(m: Mapping[str, Any], ci: Mapping[str, Any], key: str) -> str:
    """`12.3 [10.1, 14.9]`: a rate and its Wilson 95% interval, in %."""
    if m.get(key) is None:
        return "-"
    lo, hi = ci[key]
    return f"{pct(m[key])} [{pct(lo)}, {pct(hi)}]"


def rate_count_ci(value: float, counts: Iterable[int], ci: Iterable[float]) -> str:
    """`99.4% (497/500) [98.3, 99.8]`: a rate, its count and its Wilson 95% interval, in %."""
    (k, n), (lo, hi) = counts, ci
    return f"{100 * value:.1f}% ({k}/{n}) [{100 * lo:.1f}, {100 * hi:.1f}]"


def diff_ci(row: Mapping[str, Any]) -> str:
    """`+12.3 [+8.0, +16.4]`: a paired difference of rates and its 95% interval, in points."""
    if row.get("diff") is None:
        return "-"
    lo, hi = row["ci95"]
    return f"{100 * row['diff']:+.1f} [{100 * lo:+.1f}, {100 * hi:+.1f}]"


def _table(header: Iterable[str], rows: Iterable[Iterable[str]]) -> str:
    head = list(header)
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _cell(ladder: str, name: str) -> tuple[dict[str, Any], str]:
    rel = f"docs/results/{ladder}/cells/{name}.json"
    return _read(rel), f"`{rel}.gz`"


def _pretrained(name: str) -> dict[str, Any]:
    return _index()[name]["results"]


# ---- README ---------------------------------------------------------------------------------------------

HEADLINE = [  # (policy label, source): the best shipped policy of each scenario and the rule references
    ("pretrained:occluded-crossing", ("pretrained", "occluded-crossing")),
    ("rule-history", ("file", f"{V1}/occluded_crossing/s1/rule-history.json")),
    ("rule-memoryless", ("file", f"{V1}/occluded_crossing/s1/rule-memoryless.json")),
    ("pretrained:all-way-stop", ("pretrained", "all-way-stop")),
    ("rule-history", ("file", f"{V1}/all_way_stop/s0/rule-history.json")),
    ("rule-memoryless", ("file", f"{V1}/all_way_stop/s0/rule-memoryless.json")),
    ("pretrained:unprotected-left-v2", ("pretrained", "unprotected-left-v2")),
    ("pretrained:unprotected-left", ("pretrained", "unprotected-left")),
    ("rule-history", ("file", f"{V1_UL_SECOND}/unprotected_left/s0/rule-history.json")),
    ("rule-memoryless", ("file", f"{V1_UL_SECOND}/unprotected_left/s0/rule-memoryless.json")),
]


def headline() -> str:
    """README: success, Go SR and collisions of the shipped headline policies and the rule references."""
    rows = []
    for label, src in HEADLINE:
        if src[0] == "pretrained":
            rec, env = _pretrained(src[1]), _index()[src[1]]["env"]
            where = "`compact-agent pretrained " + src[1] + "`"
        elif src[0] == "file":
            rec, where = _read(src[1]), f"`{src[1]}.gz`"
            env = rec["env"]
        else:
            rec, where = _cell(src[1], src[2])
            env = rec["env"]
        m, ci = rec["metrics"], rec["ci95"]
        seeds = f"{rec['seed']}-{rec['seed'] + rec['episodes'] - 1}"
        rows.append([f"`{env}`", f"`{label}`", seeds, pct_ci(m, ci, "success_rate"), pct(m.get("go_sr")),
                     pct(m.get("collision_rate")), where])
    return _table(["env", "policy", "episode seeds", "success % [95% CI]", "Go SR %", "collision %", "source"], rows)


# ---- the ablation ladders (docs/ladder.md) ---------------------------------------------------------------

def _ladder(ladder: str, baselines: Iterable[str] = ("rule-history", "rule-memoryless")) -> str:
    """One ladder: each trained cell's success and Go SR, and the paired compact - variant difference."""
    summary = _read(f"docs/results/{ladder}/summary.json")
    rows = []
    for v in summary["variants"]:
        for s, agg in summary["per_seed"][v].items():
            m, ci = agg["metrics"], agg["ci95"]
            pair = summary["paired"].get(v, {}).get(s, {}).get("success_rate", {})
            rows.append([f"`{v}`", s, pct_ci(m, ci, "success_rate"), pct(m.get("go_sr")),
                         diff_ci(pair) if pair else "-"])
    for b in baselines:
        agg = summary["baselines"].get(b)
        if agg is not None:
            rows.append([f"`{b}`", "-", pct_ci(agg["metrics"], agg["ci95"], "success_rate"),
                         pct(agg["metrics"].get("go_sr")), "-"])
    note = (f"\n{summary['env']}, {summary['episodes']} episodes per cell, seeds {summary['seeds'][0]}-"
            f"{summary['seeds'][1]}; source `docs/results/{ladder}/summary.json` (from `cells/*.json.gz`).\n")
    return _table(["variant", "training seed", "success % [95% CI]", "Go SR %", "compact - variant, success (points)"],
                  rows) + note


# ---- PPO fine-tuning (docs/training.md) ------------------------------------------------------------------

PPO = ["oc-compact-ppo-s0", "oc-compact-ppo-s1", "oc-l1x8-compact-ppo-s1", "oc-l1x8-compact-ppo-s2",
       "ul-rh-compact-ppo-s0", "ul-rh-compact-ppo-s1"]


def ppo() -> str:
    """The shipped PPO policies against the BC + DAgger policy each started from, on the same 500 seeds."""
    rows = []
    for name in PPO:
        rec = _index()[name]
        init = rec["recipe"]["init"].removeprefix("pretrained:")
        a, b = _pretrained(init), rec["results"]
        rows.append([f"`{name}`", f"`{rec['env']}`", f"`{init}`", pct(a["metrics"]["success_rate"]),
                     pct(a["metrics"].get("go_sr")), pct_ci(b["metrics"], b["ci95"], "success_rate"),
                     pct(b["metrics"].get("go_sr")), str(rec["recipe"]["ppo"]["slice_len"])])
    return _table(["PPO policy", "env", "started from", "BC success %", "BC Go SR %", "PPO success % [95% CI]",
                   "PPO Go SR %", "update slice"], rows) + (
        "\nSource: each policy's record in `compact_agent/pretrained/index.json` (`compact-agent pretrained NAME`); "
        "500 episodes, seeds 100000-100499, for both columns.\n")


# ---- SB3 (docs/sb3.md) -----------------------------------------------------------------------------------

def _suite_cells(folder: str) -> list[tuple[str, dict[str, Any]]]:
    out = []
    for p in sorted((RESULTS / folder / "cells").glob("*.json.gz")):
        rel = str(p.relative_to(ROOT)).removesuffix(".gz")
        out.append((rel, _read(rel)))
    return out


def sb3() -> str:
    """The SB3 policies against the references, per scenario, from the suite and ladder cells."""
    rows = []
    for ladder in ("ladder-oc", "ladder-aws"):
        for rel, rec in _suite_cells(ladder):
            pol = rec["policy"]
            if not pol.startswith("sb3:") and pol not in ("rule-history", "rule-memoryless"):
                continue
            m, ci = rec["metrics"], rec["ci95"]
            rows.append([f"`{rec['env']}`", f"`{pol}`", f"{rec['episodes']} from {rec['seed']}",
                         pct_ci(m, ci, "success_rate"), pct(m.get("timeout_rate")), f"`{rel}.gz`"])
    for folder in ("sb3-v1/suite-OccludedCrossing", "sb3-v1/suite-UnprotectedLeft"):
        for rel, rec in _suite_cells(folder):
            if rec["policy"] == "expert":
                continue
            m, ci = rec["metrics"], rec["ci95"]
            rows.append([f"`{rec['env']}`", f"`{rec['policy']}`", f"{rec['episodes']} from {rec['seed']}",
                         pct_ci(m, ci, "success_rate"), pct(m.get("timeout_rate")), f"`{rel}.gz`"])
    return _table(["env", "policy", "episodes, seeds", "success % [95% CI]", "timeout %", "source"], rows)


# ---- efficiency (docs/benchmarks.md) ---------------------------------------------------------------------

def efficiency() -> str:
    """Decision latency and allocator peak, dense vs compressed memory: median over three idle runs per thread count."""
    rows = []
    runs = {t: [_read(f"docs/results/efficiency-idle-s12/threads{t}_run{r}.json")["rows"] for r in (1, 2, 3)]
            for t in (1, 2)}
    cases = [r["case"] for r in runs[1][0]]
    for i, case in enumerate(cases):
        med = {t: sorted(run[i]["median_ms"] for run in runs[t])[1] for t in (1, 2)}
        first = runs[1][0][i]
        rows.append([f"`{case}`", f"{first['memory_tokens']:,}", f"{med[2]:,.1f}", f"{med[1]:,.1f}",
                     f"{first['alloc_peak_mb']:.1f}"])
    return _table(["case", "memory tokens", "ms per decision, 2 threads", "ms per decision, 1 thread",
                   "allocator peak MB"], rows) + (
        "\nThe median of three runs' medians; source `docs/results/efficiency-idle-s12/threads{1,2}_run{1,2,3}.json`.\n")


def env_speed() -> str:
    """memdrive envs against highway-env's intersection-v0, same process, same physics and decision rates."""
    rel = "docs/results/bench-env/bench_env.json"
    d = _read(rel)
    rows = [[f"`{d['baseline']['env']}` (highway-env)", f"{d['baseline']['steps_per_s']:,.1f}",
             f"{d['baseline']['cpu_ms_per_step']:.2f}", "1.0", "1.0"]]
    for env, r in d["envs"].items():
        rows.append([f"`{env}`", f"{r['steps_per_s']:,.1f}", f"{r['cpu_ms_per_step']:.2f}", f"{r['ratio']:.1f}",
                     f"{r['cpu_ratio']:.1f}"])
    return _table(["env", "steps/s (wall)", "CPU ms per step", "x intersection-v0 (wall)", "x intersection-v0 (CPU)"],
                  rows) + f"\nSource: `{rel}`.\n"


def train_speed() -> str:
    """One BC update of the occluded_crossing recipe's model: time, FLOP rate, share of a large matmul's rate."""
    rows = []
    for run in (1, 2, 3, 4):
        d = _read(f"docs/results/train-speed-s13/run{run}.json")
        for r in d["rows"]:
            rows.append([str(run), str(r["threads"]), f"{1000 * r['step_s']:.1f}", f"{r['gflop']:.2f}",
                         f"{r['gflops']:.1f}", f"{r['matmul_gflops']:.1f}", pct(r["fraction_of_matmul"])])
    return _table(["run", "threads", "BC step ms", "GFLOP per step", "GFLOP/s", "matmul 2048x2048 GFLOP/s",
                   "share of matmul %"], rows) + (
        "\nSource: `docs/results/train-speed-s13/run{1,2,3,4}.json`.\n")


# ---- findings (docs/findings.md) -------------------------------------------------------------------------

def _paired(spec: Iterable[tuple[str, str, str, str]]) -> str:
    """Rows of (label, ladder, variant, seed): compact - variant on success and Go SR, from that ladder's summary."""
    rows = []
    for label, ladder, variant, seed in spec:
        s = _read(f"docs/results/{ladder}/summary.json")
        p = s["paired"][variant][seed]
        rows.append([label, seed, pct(p["success_rate"]["a"]), pct(p["success_rate"]["b"]), diff_ci(p["success_rate"]),
                     diff_ci(p["go_sr"]) if p["go_sr"].get("diff") is not None else "-",
                     f"`docs/results/{ladder}/summary.json`"])
    return _table(["comparison", "training seed", "compact success %", "other success %", "difference (points)",
                   "Go SR difference", "source"], rows)


def finding_memory() -> str:
    """compact - short on each scenario."""
    return _paired([("OccludedCrossing: compact - short", "ladder-oc", "short", "0"),
                    ("OccludedCrossing: compact - short", "ladder-oc", "short", "1"),
                    ("AllWayStop: compact - short", "ladder-aws", "short", "0"),
                    ("AllWayStop: compact - short", "ladder-aws", "short", "1"),
                    ("UnprotectedLeft: compact - short", "ladder-ul", "short", "0")])


def finding_compression() -> str:
    """compact - dense on each scenario (the ladder's layout)."""
    return _paired([("OccludedCrossing: compact - dense", "ladder-oc", "dense", "0"),
                    ("OccludedCrossing: compact - dense", "ladder-oc", "dense", "1"),
                    ("AllWayStop: compact - dense", "ladder-aws", "dense", "0"),
                    ("AllWayStop: compact - dense", "ladder-aws", "dense", "1"),
                    ("UnprotectedLeft: compact - dense", "ladder-ul", "dense", "0")])


def finding_intent() -> str:
    """compact against noplan, naive and compact-cont with the 8-frame layout."""
    return _paired([(f"8-frame layout: compact - {v}", "ladder-oc-l1x8", v, s)
                    for v in ("noplan", "naive", "compact-cont") for s in ("0", "1", "2")
                    if s in _read("docs/results/ladder-oc-l1x8/summary.json")["paired"][v]])


def finding_layout() -> str:
    """The ladder's compact layout against the 8-frame layout, same recipe and seeds."""
    rows = []
    for seed in ("0", "1", "2"):
        old = _pretrained(f"oc-compact-s{seed}") if f"oc-compact-s{seed}" in _index() else None
        new = _pretrained(f"oc-l1x8-compact-s{seed}")
        rows.append([seed, pct(old["metrics"]["success_rate"]) if old else "-", pct(old["metrics"]["go_sr"]) if old else "-",
                     pct(new["metrics"]["success_rate"]), pct(new["metrics"]["go_sr"])])
    return _table(["training seed", "ladder layout: success %", "Go SR %", "8-frame layout: success %", "Go SR %"],
                  rows) + ("\nSource: the records of `pretrained:oc-compact-s*` and `pretrained:oc-l1x8-compact-s*` in "
                           "`compact_agent/pretrained/index.json` (= `docs/results/ladder-oc/cells/compact-s*.json.gz`, "
                           "`docs/results/ladder-oc-l1x8/cells/compact-s*.json.gz`).\n")


def finding_ul_teacher() -> str:
    """UnprotectedLeft taught by the expert vs by rule-history."""
    rows = []
    for label, rel in (("taught by the expert, seed 0", "docs/results/ladder-ul/cells/compact-s0.json"),
                       ("taught by rule-history, seed 0", "docs/results/ladder-ul-rh/cells/compact-s0.json"),
                       ("taught by rule-history, seed 1", "docs/results/ladder-ul-rh/cells/compact-s1.json"),
                       ("rule-history itself", "docs/results/ladder-ul/cells/baseline-rule-history.json")):
        rec = _read(rel)
        rows.append([label, pct_ci(rec["metrics"], rec["ci95"], "success_rate"), pct(rec["metrics"]["collision_rate"]),
                     f"`{rel}.gz`"])
    return _table(["UnprotectedLeft-v0, compact", "success % [95% CI]", "collision %", "source"], rows)


def _runs(spec: Iterable[tuple[str, str, str]]) -> str:
    """Rows of (label, result file, BC result file): success and Go SR, and the paired differences to BC by seed."""
    sys.path.insert(0, str(ROOT / "envs"))
    from memdrive.metrics import paired_difference

    rows = []
    for label, rel, bc_rel in spec:
        a, b = _read(rel), _read(bc_rel)
        d = {k: paired_difference(a["records"], b["records"], k) for k in ("success_rate", "go_sr", "collision_rate")}
        m = a["metrics"]
        rows.append([label, pct(m["success_rate"]), pct(m.get("go_sr")), diff_ci(d["success_rate"]),
                     diff_ci(d["go_sr"]), diff_ci(d["collision_rate"]), f"`{rel}.gz`"])
    return _table(["run", "success %", "Go SR %", "success - BC", "Go SR - BC", "collision - BC", "source"], rows)


L8 = "docs/results/ladder-oc-l1x8/cells"
PPO_RUNS = "docs/results/ppo"


def finding_ppo_oc() -> str:
    """PPO on OccludedCrossing-v1 from a BC memory that loses the hidden car: update slices decide."""
    return _runs([
        ("16-step slices, lr 3e-5", f"{PPO_RUNS}/oc-l1x8-s2-latep/eval/ppo-best.json", f"{L8}/compact-s2.json"),
        ("16-step slices, lr 1e-4", f"{PPO_RUNS}/oc-l1x8-s2-latep-lr/eval/ppo-best.json", f"{L8}/compact-s2.json"),
        ("128-step slices, lr 3e-5", f"{PPO_RUNS}/oc-l1x8-s2-lateps128/eval/ppo-best.json", f"{L8}/compact-s2.json"),
        ("128-step slices, lr 1e-4", f"{PPO_RUNS}/oc-l1x8-s2-lateps128lr/eval/ppo-best.json", f"{L8}/compact-s2.json"),
        ("128-step slices, lr 1e-4, 48 iterations (shipped)", f"{PPO_RUNS}/oc-l1x8-s2-lateps128lr48/eval/ppo-best.json",
         f"{L8}/compact-s2.json"),
        ("the same, PPO seed 12", f"{PPO_RUNS}/oc-l1x8-s2-lateps128lr48-r2/eval/ppo-best.json", f"{L8}/compact-s2.json"),
        ("the same, from a BC memory that keeps the car (seed 0; last iterate, selection kept BC)",
         f"{PPO_RUNS}/oc-l1x8-s0-lateps128lr/eval/final.json", f"{L8}/compact-s0.json"),
    ])


def finding_probe() -> str:
    """A linear probe of each policy's memory at its first stop: is a car hidden behind the wall now?"""
    rows = []
    for f in ("probe", "probe2", "probe3"):
        rel = f"docs/results/probe/{f}.json"
        for pol, rec in _read(rel)["probes"].items():
            probes = rec["probes"]
            oldest = next((k for k in probes if k.startswith("level 3")), None)
            allm = probes["all memory"]
            lo, hi = allm["ci95"]
            name = pol.replace("checkpoint:runs/", "").replace("/checkpoints/final", "").replace("/runs/", " ")
            rows.append([f"`{name}`", f"{pct(allm['test_accuracy'])} [{pct(lo)}, {pct(hi)}]",
                         pct(probes[oldest]["test_accuracy"]) if oldest else "-", pct(allm["majority_baseline"]),
                         f"`{rel}`"])
    return _table(["policy", "all memory tokens, accuracy %", "oldest level alone %", "always 'not hidden' %",
                   "source"], rows)


def finding_interventions() -> str:
    """The intent token changed at inference only, paired against the untouched policy."""
    rows = []
    for ladder in ("ladder-oc", "ladder-aws"):
        s = _read(f"docs/results/{ladder}/summary.json")
        for mode, per in s["interventions"].items():
            for seed, agg in per.items():
                p = agg["paired"]
                rows.append([f"`{s['env']}`", mode, seed, diff_ci(p["success_rate"]), diff_ci(p["go_sr"]),
                             f"`docs/results/{ladder}/summary.json`"])
    return _table(["env", "intervention", "training seed", "success (points)", "Go SR (points)", "source"], rows)


def finding_ppo_ul() -> str:
    """PPO on UnprotectedLeft-v1 from the rule-history-taught policies, on training envs with more keep-speed cars."""
    ul = "docs/results/ladder-ul-rh/cells"
    return _runs([
        ("seed 0, T = 1", f"{PPO_RUNS}/ul-rh-s0-k/eval/memdrive_UnprotectedLeft-v1/ppo_best.json",
         f"{ul}/compact-s0.json"),
        ("seed 1, T = 1", f"{PPO_RUNS}/ul-rh-s1-k/eval/memdrive_UnprotectedLeft-v1/ppo_best.json",
         f"{ul}/compact-s1.json"),
        ("seed 0, T = 0.5 (shipped: ul-rh-compact-ppo-s0)", f"{PPO_RUNS}/ul-rh-s0-t1k/eval/memdrive_UnprotectedLeft-v1/ppo_best.json",
         f"{ul}/compact-s0.json"),
        ("seed 1, T = 0.5 (shipped: ul-rh-compact-ppo-s1)", f"{PPO_RUNS}/ul-rh-s1-t1k/eval/memdrive_UnprotectedLeft-v1/ppo_best.json",
         f"{ul}/compact-s1.json"),
    ])


def general() -> str:
    """Nominal episodes (the memory event switched off): the shipped compact and short policies and rule-history."""
    rows = []
    for sc in ("oc", "aws", "ul"):
        for p in sorted((RESULTS / "general" / sc).glob("*.json.gz")):
            rel = str(p.relative_to(ROOT)).removesuffix(".gz")
            rec = _read(rel)
            m = rec["metrics"]
            rows.append([f"`{rec['env']}`", f"`{rec['policy']}`", f"{rec['episodes']}", pct(m["success_rate"]),
                         pct(m["collision_rate"]), pct(m["timeout_rate"]), f"`{rel}.gz`"])
    return _table(["env", "policy", "episodes", "success %", "collision %", "timeout %", "source"], rows)


def finding_layouts() -> str:
    """`compact` on OccludedCrossing, training seed 0, with only the model changed: layout, width, history."""
    rows = []
    for ladder in ("ladder-oc", "ladder-oc-l1x8", "ladder-oc-r1full", "ladder-oc-old2", "ladder-oc-wide",
                   "ladder-oc-hist20"):
        model = _read(f"docs/results/{ladder}/ladder.json")["recipe"]["model"]
        cell, where = _cell(ladder, "compact-s0")
        m, ci = cell["metrics"], cell["ci95"]
        rows.append([f"`{json.dumps(model['levels'], separators=(',', ':'))}`", str(model["d_model"]),
                     f"{model['history'] / 4:g} s", str(cell["cost"]["memory_tokens"]), pct_ci(m, ci, "success_rate"),
                     pct(m.get("go_sr")), where])
    return _table(["levels [frames, tokens per camera]", "d_model", "history", "memory tokens", "success % [95% CI]",
                   "Go SR %", "source"], rows)


# ---- v1 recipes --------------------------------------------------------------------------------------------

PHASES = ("collect", "bc", "dagger", "ppo", "eval")


def v1(root: str = V1) -> str:
    """Each v1 recipe on its report seeds, per training seed: the selected policy, BC + DAgger alone, the rule
    references on the same episodes, and the CPU minutes of each phase (the cells of `scripts/v1_cells.sh`)."""
    import statistics

    rows = []
    for recipe_dir in sorted((ROOT / root).iterdir()) if (ROOT / root).is_dir() else []:
        if not recipe_dir.is_dir():
            continue
        succ = []
        for cell in sorted(p for p in recipe_dir.iterdir() if p.is_dir()):
            rel = cell.relative_to(ROOT).as_posix()
            ev = next(iter(_read(f"{rel}/eval.json").values()))
            phases = _read(f"{rel}/summary.json").get("phases", {})
            label = "ppo_best" if "ppo_best" in ev else "final"
            m, ci = ev[label]["metrics"], ev[label]["ci95"]
            succ.append(m["success_rate"])
            cpu = [f"{phases[k]['cpu_s'] / 60:.1f}" if k in phases else "-" for k in PHASES]
            cpu.append(f"{sum(p['cpu_s'] for p in phases.values()) / 60:.1f}" if phases else "-")
            bc = pct(ev.get("bc", ev["final"])["metrics"]["success_rate"])  # without PPO, final is BC + DAgger
            refs = [pct(ev[b]["metrics"]["success_rate"]) if b in ev else "-" for b in ("rule-history", "rule-memoryless")]
            rows.append([f"`{recipe_dir.name}`", cell.name, pct_ci(m, ci, "success_rate"), pct(m.get("go_sr")),
                         pct(m["collision_rate"]), bc, *refs, _dense_twin(recipe_dir.name, _read(f"{rel}/recipe.json")["eval"]), *cpu,
                         f"`{rel}/eval.json`"])
        if len(succ) > 1:
            rows.append([f"`{recipe_dir.name}`", f"mean +- sd ({len(succ)} seeds; worst {pct(min(succ))})",
                         f"{pct(statistics.mean(succ))} +- {pct(statistics.stdev(succ))}", *["-"] * 12, "-"])
    head = ["recipe", "training seed", "success % [95% CI]", "Go SR %", "collision %", "BC + DAgger success %",
            "rule-history %", "rule-memoryless %", "shipped dense twin %", *(f"{k} CPU-min" for k in PHASES),
            "total CPU-min", "source"]
    return _table(head, rows)


def _dense_twin(recipe: str, ev: Mapping[str, Any]) -> str:
    """The recipe's shipped dense twin on the same report seeds (checked: the same episode seeds)."""
    name = DENSE_TWIN.get(recipe)
    if name is None or not any((RESULTS / "v1-dense-twins" / f"{name}{ext}").is_file() for ext in (".json", ".json.gz")):
        return "-"
    twin = _read(f"{V1_DENSE}/{name}.json")
    if (twin["seed"], twin["episodes"]) != (ev["seed"], ev["episodes"]):
        raise ValueError(f"{V1_DENSE}/{name}: seeds {twin['seed']}+{twin['episodes']} differ from the cell's")
    return f"{pct(twin['metrics']['success_rate'])} (`{name}`)"


def config_ranges_headline(name: str = "occluded-crossing") -> str:
    """A headline policy with each config key at the ends of its range, beside the expert on the same seeds."""
    from memdrive.metrics import wilson_interval

    rel = f"docs/results/config-ranges-v1/{name}.json"
    rows = []
    for r in _read(rel):
        policy = next(k for k in r if k.startswith("pretrained:"))
        e, q = r["expert"], r[policy]
        lo, hi = wilson_interval(q[0], q[1]) or (0.0, 0.0)
        rows.append([f"`{r['key']}`", f"{r['value']}", f"{e[0]}/{e[1]}", f"{q[0]}/{q[1]} [{pct(lo)}, {pct(hi)}]",
                     f"{100 * (e[0] / e[1] - q[0] / q[1]):+.0f}", "yes" if r["holds"] else "**no**"])
    return _table(["key", "value", "expert success", f"`{name}` success [95% CI]",
                   "expert - policy (points)", "within 10 points"], rows) + f"\nSource: `{rel}`.\n"


def long_tier_gap() -> str:
    """docs/scenarios.md: the reference policies on the long tier, overall, on the memory and nominal cases."""
    rel = "docs/results/long-tier/gap.json"
    names = {"rule-history-10s": "rule-history, 10 s track memory"}

    def rate(r: Mapping[str, Any]) -> str:
        return rate_count_ci(r["value"], r["counts"], r["ci95"])

    def share(r: Mapping[str, Any]) -> str:
        return f"{100 * r['value']:.1f}% ({r['counts'][0]}/{r['counts'][1]})"

    order = ("OccludedCrossingLong", "AllWayStopLong", "UnprotectedLeftLong")
    envs = _read(rel)["envs"]
    rows = []
    for env_id in sorted(envs, key=lambda e: order.index(e.split("/")[1].removesuffix("-v0"))):
        for policy, r in envs[env_id]["policies"].items():
            rt = r["rates"]
            rows.append([env_id.split("/")[1].removesuffix("-v0"), names.get(policy, policy), rate(rt["success_rate"]),
                         rate(r["memory_success"]), rate(r["nominal_success"]), share(rt["violation_rate"]),
                         share(rt["collision_rate"]), share(rt["timeout_rate"])])
    return _table(["scenario", "policy", "success", "memory cases", "nominal cases", "violations", "collisions",
                   "timeouts"], rows)


REFERENCE_GAP = "docs/results/reference-gap"  # each scenario's expert and rule policies, 500 test seeds (-v0)
SCENARIOS = ("AllWayStop", "OccludedCrossing", "UnprotectedLeft")
REFERENCES = ("expert", "rule-history", "rule-memoryless")


def _count_ci(res: Mapping[str, Any], key: str) -> str:
    """One metric of an evaluation result as `rate_count_ci`; n/a where the metric has no population."""
    if res["metrics"].get(key) is None:
        return "n/a (no stop-required episodes)"
    return rate_count_ci(res["metrics"][key], res["counts"][key], res["ci95"][key])


def reference_gap() -> str:
    """docs/scenarios.md: the expert and the rule policies on each scenario, 500 test seeds each."""
    keys = ("success_rate", "go_sr", "collision_rate", "violation_rate", "timeout_rate", "background_crash_rate")
    rows = [[s, p, *(_count_ci(_read(f"{REFERENCE_GAP}/{s}-{p}.json"), k) for k in keys)]
            for s in SCENARIOS for p in REFERENCES]
    return _table(["scenario", "policy", "success", "Go SR", "collisions", "violations", "timeouts",
                   "background crashes"], rows)


def reference_bar() -> str:
    """docs/scenarios.md: each scenario against its three design checks, from the same files as reference_gap."""
    modes = {"violation_rate": "violations", "timeout_rate": "timeouts", "collision_rate": "collisions"}
    rows = []
    for s in SCENARIOS:
        m = {p: _read(f"{REFERENCE_GAP}/{s}-{p}.json")["metrics"] for p in REFERENCES}
        ex, rh, rm = (100 * m[p]["success_rate"] for p in REFERENCES)
        worst = max(modes, key=lambda k: m["rule-memoryless"][k])
        rows.append([s, f"{ex:.1f}% ({'met' if ex >= 95 else 'not met'})",
                     f"{rh - ex:+.1f} ({'met' if rh - ex >= -5 else 'not met'})",
                     f"{rh - rm:+.1f} ({'met' if rh - rm >= 20 else 'not met'})",
                     f"{modes[worst]} ({100 * m['rule-memoryless'][worst]:.1f}%)"])
    return _table(["scenario", "expert success (>= 95%)", "rule-history - expert, points (within 5)",
                   "rule-history - rule-memoryless, points (>= 20)", "rule-memoryless's main failure"], rows)


def token_roundtrip() -> str:
    """docs/data.md: expert trajectories through the unicycle solver and the tokenizer, ADE / FDE in cm."""
    rel = "docs/results/data/token-roundtrip.json"
    res = _read(rel)
    label = {"OccludedCrossing": "OccludedCrossing (straight)"}

    def cm(pair: list[float], digits: int = 1) -> str:
        return f"{pair[0]:.{digits}f} / {pair[1]:.{digits}f}"

    rows = []
    for s, r in res["scenarios"].items():
        rows.append([label.get(s, s), str(r["windows"]), f"{cm(r['continuous_cm'], 2)} cm",
                     f"**{cm(r['bins_32_cm'])} cm**", *(cm(r[f"bins_{b}_cm"]) for b in (16, 64, 256))])
    return _table(["scenario", "windows", "continuous ADE / FDE", "32 bins ADE / FDE", "16 bins", "64 bins",
                   "256 bins"], rows) + f"\nSource: `{rel}`.\n"


def reward_versions() -> str:
    """docs/scenarios.md: mean return under each reward version beside success, per scenario and policy."""
    rel = f"{REFERENCE_GAP}/reward.json"
    res = _read(rel)
    rows = []
    for s in SCENARIOS:
        v0, v1 = res[f"memdrive/{s}-v0"]["rows"], res[f"memdrive/{s}-v1"]["rows"]
        for policy, r in v0.items():
            rows.append([s, policy, f"{r['return']:+.3f}", f"{v1[policy]['return']:+.3f}",
                         *(f"{100 * r[k]:.0f}%" for k in ("success", "violation", "timeout"))])
    return _table(["scenario", "policy", "v0 return", "v1 return", "success", "violation", "timeout"], rows) + (
        f"\nSource: `{rel}`.\n")


SOAK = "docs/results/soak"
SOAK_RUNS = ("soak_2000", "soak_10000", "soak_pretrained_300")


def soak() -> str:
    """docs/reliability.md: process RSS over long closed-loop evaluations (scripts/soak.py)."""
    rows = []
    for name in SOAK_RUNS:
        r = _read(f"{SOAK}/{name}.json")
        g, counts = r["growth"], r["counts"].values()
        steps = sum(c["steps"] for c in counts)
        rows.append([f"`{name}.json`", f"`{r['policy']}`", f"{r['episodes']:,} ({steps:,})",
                     f"{r['samples'][0]['rss_mb']:.1f} / {g['rss_first_mb']:.1f} / {g['rss_last_mb']:.1f} MiB",
                     f"{g['growth_mb']:+.2f} MiB", f"{g['slope_mb_per_1000_episodes']:+.3f} MiB per 1000 episodes",
                     f"{r['elapsed_s']:.0f} s ({r['episodes'] / r['elapsed_s']:.1f} ep/s)"])
    return _table(["run", "policy", "episodes (steps)", "RSS at start / after warm-up / end",
                   "growth after warm-up", "slope", "wall time"], rows) + f"\nSource: `{SOAK}`.\n"


def soak_outcomes() -> str:
    """docs/reliability.md: what the rule-history soak's episodes ended in, per scenario."""
    r = _read(f"{SOAK}/soak_10000.json")
    lines = [f"- {env.split('/')[1].removesuffix('-v0')}: {c['success']}/{c['episodes']} successes; violations "
             f"{c['violation']}, collisions {c['collision']}, timeouts {c['timeout']}."
             for env, c in r["counts"].items()]
    return "\n".join(lines) + "\n"


AWS_TRIALS = "docs/results/v1-aws-trials"


def aws_trials() -> str:
    """Attempts at the AllWayStop imitation gap on 200 test seeds: each trial's success, violations and timeouts,
    and its paired difference to the unchanged recipe (`base`) on the same seeds."""
    from memdrive.metrics import paired_difference

    trials = _read(f"{AWS_TRIALS}/trials.json")
    base = _read(f"{AWS_TRIALS}/base/final.json")["records"]
    rows = []
    for name, change in trials.items():
        rel = f"{AWS_TRIALS}/{name}"
        res = _read(f"{rel}/{'ppo_best' if name == 'D' else 'final'}.json")
        m, ci = res["metrics"], res["ci95"]
        d = "-" if name == "base" else diff_ci(paired_difference(res["records"], base, "success_rate"))
        cpu = sum(p["cpu_s"] for p in _read(f"{rel}/summary.json").get("phases", {}).values()) / 60
        rows.append([f"`{name}`", change, pct_ci(m, ci, "success_rate"), pct(m.get("go_sr")), pct(m["violation_rate"]),
                     pct(m["timeout_rate"]), d, f"{cpu:.1f}", f"`{rel}`"])
    rh = _read(f"{AWS_TRIALS}/base/rule-history.json")
    rows.append(["`rule-history`", "the reference on the same seeds", pct_ci(rh["metrics"], rh["ci95"], "success_rate"),
                 pct(rh["metrics"].get("go_sr")), pct(rh["metrics"]["violation_rate"]), pct(rh["metrics"]["timeout_rate"]),
                 "-", "-", f"`{AWS_TRIALS}/base`"])
    head = ["trial", "change from the first `all_way_stop`", "success % [95% CI]", "Go SR %", "violation %", "timeout %",
            "success - base, points [95% CI]", "CPU-min", "source"]
    return _table(head, rows)


UL_TRIALS = "docs/results/v1-ul-trials"


def ul_trials() -> str:
    """UnprotectedLeft seed 1 repaired by the OccludedCrossing PPO settings: its BC + DAgger start and the PPO
    iterate chosen on validation seeds, per evaluation range, with the paired difference."""
    from memdrive.metrics import paired_difference

    rows = []
    for name, where in (("P", "200 test seeds"), ("P-report", "500 report seeds")):
        rel = f"{UL_TRIALS}/{name}"
        if not (RESULTS / "v1-ul-trials" / name / "summary.json").is_file():
            continue
        start, best = _read(f"{rel}/bc.json"), _read(f"{rel}/ppo_best.json")
        seeds = f"{best['seed']}-{best['seed'] + best['episodes'] - 1}"
        cpu = sum(p["cpu_s"] for p in _read(f"{rel}/summary.json").get("phases", {}).values()) / 60
        for label, res in (("BC + DAgger (start)", start), ("PPO, chosen on validation", best)):
            m, ci = res["metrics"], res["ci95"]
            d = "-" if res is start else diff_ci(paired_difference(res["records"], start["records"], "success_rate"))
            rows.append([f"`{name}`", where, seeds, label, pct_ci(m, ci, "success_rate"), pct(m["violation_rate"]),
                         pct(m["collision_rate"]), d, f"{cpu:.1f}" if res is best else "-", f"`{rel}`"])
    head = ["trial", "evaluated on", "episode seeds", "policy", "success % [95% CI]", "violation %", "collision %",
            "PPO - start, points [95% CI]", "CPU-min (PPO + evaluation)", "source"]
    return _table(head, rows)


def ul_trial_v() -> str:
    """UnprotectedLeft seed 1 on the -v2 ids (object velocities): its BC + DAgger start and chosen PPO iterate,
    against the -v1 cell's seed-1 start (trial P's) and chosen policy on the same 200 test seeds."""
    from memdrive.metrics import paired_difference

    rel = f"{UL_TRIALS}/V"
    v1_start, v1_best = _read(f"{UL_TRIALS}/P/bc.json"), _read(f"{rel}/v1-cell-s1.json")
    rows = []
    for label, res, ref in (("-v1: BC + DAgger", v1_start, None), ("-v1: the shipped cell (`unprotected-left-s1`)", v1_best, None),
                            ("-v2: BC + DAgger", _read(f"{rel}/bc.json"), v1_start),
                            ("-v2: PPO, chosen on validation", _read(f"{rel}/ppo_best.json"), v1_best)):
        assert res["seed"] == v1_start["seed"] and res["episodes"] == v1_start["episodes"]
        m, ci = res["metrics"], res["ci95"]
        d = "-" if ref is None else diff_ci(paired_difference(res["records"], ref["records"], "success_rate"))
        rows.append([label, f"`{res['env']}`", pct_ci(m, ci, "success_rate"), pct(m["violation_rate"]),
                     pct(m["collision_rate"]), pct(m["timeout_rate"]), d])
    seeds = f"{v1_start['seed']}-{v1_start['seed'] + v1_start['episodes'] - 1}"
    return _table(["training seed 1", "env", "success % [95% CI]", "violation %", "collision %", "timeout %",
                   "-v2 - -v1 (same stage), points [95% CI]"], rows) + (
        f"\nEpisode seeds {seeds} (test range). Source: `{rel}`, `{UL_TRIALS}/P/bc.json.gz`.\n")


def seed_level() -> str:
    """compact - X over training seeds in every ladder: each method's per-seed success, and the difference with
    an interval that resamples training seeds and episodes (`scripts/seed_level.py`)."""
    rel = "docs/results/seed-level/ladders.json"
    rows = []
    for ladder, lad in _read(rel).items():
        seeds = lad["train_seeds"]
        for variant, comp in lad["comparisons"].items():
            sr, go = comp["success_rate"], comp["go_sr"]
            per = lambda xs: " / ".join(pct(x) for x in xs)  # noqa: E731
            rows.append([f"`{ladder}`", f"`{variant}`", f"{len(seeds['compact'])}, {len(seeds[variant])}",
                         per(sr["a_per_seed"]), per(sr["b_per_seed"]), diff_ci(sr), diff_ci(go),
                         "one training seed: no claim" if min(sr["train_seeds"]) < 2
                         else "excludes 0" if sr["ci95"][0] > 0 or sr["ci95"][1] < 0 else "includes 0"])
    head = ["ladder", "variant X", "training seeds (compact, X)", "compact success per seed %", "X success per seed %",
            "compact - X success, points [95% CI]", "compact - X Go SR", "success interval"]
    return _table(head, rows) + f"\nSource: `{rel}` (from the cells of each ladder's `docs/results/<ladder>/cells`).\n"


def efficiency_policies() -> str:
    """Shipped compact vs shipped dense per decision, one torch thread: ms at batch 1 and 32 per path, and the ratio."""
    rel = "docs/results/efficiency-v1/policies.json"
    d = _read(rel)
    ms = {(r["policy"], r["path"], r["batch"]): r["decision_ms"] for r in d["rows"] if r["threads"] == 1}
    rows = []
    for pair in d["summary"].values():
        dense, other = pair["dense"], pair["other"]
        paths = sorted({p for (pol, p, _b) in ms if pol == other}, key=["reference", "fast", "fast-trace"].index)
        for i, path in enumerate(paths):
            cells = []
            for b in (1, 32):
                dn, cp = ms[(dense, path, b)], ms[(other, path, b)]
                cells += [f"{dn:.2f}", f"{cp:.2f}", f"x{dn / cp:.2f}"]
            name = f"`{other.split(':', 1)[1]}` vs `{dense.split(':', 1)[1]}`" if i == 0 else ""
            rows.append([name, path, *cells])
    return _table(["compact vs dense", "path", "dense b1 ms", "compact b1 ms", "dense / compact b1", "dense b32 ms",
                   "compact b32 ms", "dense / compact b32"], rows) + f"\nSource: `{rel}`.\n"


def quickstart_run() -> str:
    """docs/training.md: the measured `make quickstart` run: each policy's success and compact's paired margins."""
    rel = "docs/results/quickstart/quickstart.json"
    d = _read(rel)
    rows = []
    for env_id, table in d["tables"].items():
        compact = next(k for k in table if k.startswith("compact"))
        for label, res in table.items():
            m = d["margins"][env_id].get(label)
            rows.append([f"`{env_id}`", label, pct_ci(res["metrics"], res["ci95"], "success_rate"),
                         pct(res["metrics"].get("go_sr")), "-" if label == compact else diff_ci(m)])
    w = d["wall_s"]
    note = (f"\nWall time: collect {w['collect'] / 60:.1f} min, both variants' training at once "
            f"{w['train (both variants at once)'] / 60:.1f} min, evaluation {w['evaluation'] / 60:.1f} min; all of `make quickstart` "
            f"with its venv made (the shipped policies' table and the GIF too) {d['total_wall_s'] / 60:.1f} min. "
            f"Source: `{rel}`.\n")
    return _table(["env", "policy", "success % [95% CI]", "Go SR %", "compact - policy, points [95% CI]"], rows) + note


def efficiency_ops() -> str:
    """Aten ops per decision (batch 1) and the allocator peak of one decision, per shipped policy and path."""
    rel = "docs/results/efficiency-v1/policies.json"
    rows_in = [r for r in _read(rel)["rows"] if r["threads"] == 1]
    by = {(r["policy"], r["path"], r["batch"]): r for r in rows_in}
    rows = []
    for policy in dict.fromkeys(r["policy"] for r in rows_in):
        first = next(r for r in rows_in if r["policy"] == policy)
        ops = [f"{by[(policy, p, 1)]['aten_ops']:.0f}" for p in ("reference", "fast", "fast-trace")]
        alloc = [" / ".join(f"{by[(policy, p, b)]['alloc_peak_mb']:.2f}" for p in ("reference", "fast")) for b in (1, 32)]
        rows.append([f"`{policy.split(':', 1)[1]}`", first["variant"], str(first["memory_tokens"]), *ops, *alloc])
    return _table(["policy", "variant", "memory tokens", "ops reference", "ops fast", "ops fast-trace",
                   "alloc MB b1 reference / fast", "alloc MB b32 reference / fast"], rows) + f"\nSource: `{rel}`.\n"


def efficiency_compile() -> str:
    """The OccludedCrossing headline pair per decision on every path, the torch.compile'd one included."""
    rel = "docs/results/efficiency-v1/compile-oc.json"
    d = _read(rel)
    ms = {(r["variant"], r["path"], r["batch"]): r["decision_ms"] for r in d["rows"] if r["threads"] == 1}
    rows = []
    for path in ("reference", "fast", "fast-trace", "fast-compile"):
        cells = []
        for b in (1, 32):
            dn, cp = ms[("dense", path, b)], ms[("compact", path, b)]
            cells += [f"{dn:.2f}", f"{cp:.2f}", f"x{dn / cp:.2f}"]
        rows.append([path, *cells])
    return _table(["path", "dense b1 ms", "compact b1 ms", "dense / compact b1", "dense b32 ms", "compact b32 ms",
                   "dense / compact b32"], rows) + f"\nSource: `{rel}`.\n"


def efficiency_depth() -> str:
    """Compact vs dense per decision on the fast path as the backbone deepens (untrained, shipped width)."""
    rel = "docs/results/efficiency-depth/depth.json"
    d = _read(rel)
    by = {(r["d_model"], r["n_layers"], r["variant"], r["batch"]): r for r in d["rows"]}
    rows = []
    for dm, depth, b in sorted({(k[0], k[1], k[3]) for k in by}):
        dn, cp = by[(dm, depth, "dense", b)], by[(dm, depth, "compact", b)]
        rows.append([str(dm), str(depth), str(b), f"{dn['decision_ms']:.2f}", f"{cp['decision_ms']:.2f}",
                     f"x{dn['decision_ms'] / cp['decision_ms']:.2f}", f"{dn['params']:,}", f"{cp['params']:,}"])
    return _table(["d_model", "backbone layers", "batch", "dense ms", "compact ms", "dense / compact",
                   "dense params", "compact params"], rows) + f"\nSource: `{rel}`.\n"


TABLES: dict[str, Callable[[], str]] = {
    "headline": headline,
    "v1": v1,
    "v1-ul-first": lambda: v1(V1_UL_FIRST),
    "v1-aws-first": lambda: v1(V1_AWS_FIRST),
    "v1-ul-second": lambda: v1(V1_UL_SECOND),
    "efficiency-ops": efficiency_ops,
    "quickstart": quickstart_run,
    "ladder-oc": lambda: _ladder("ladder-oc"),
    "ladder-oc-l1x8": lambda: _ladder("ladder-oc-l1x8"),
    "ladder-aws": lambda: _ladder("ladder-aws"),
    "ladder-ul": lambda: _ladder("ladder-ul"),
    "ladder-ul-rh": lambda: _ladder("ladder-ul-rh"),
    "ladder-v1-oc": lambda: _ladder("ladder-v1-oc"),
    "ppo": ppo,
    "general": general,
    "sb3": sb3,
    "efficiency": efficiency,
    "efficiency-policies": efficiency_policies,
    "efficiency-compile": efficiency_compile,
    "efficiency-depth": efficiency_depth,
    "seed-level": seed_level,
    "aws-trials": aws_trials,
    "ul-trials": ul_trials,
    "ul-trial-v": ul_trial_v,
    "long-tier-gap": long_tier_gap,
    "reference-gap": reference_gap,
    "reference-bar": reference_bar,
    "token-roundtrip": token_roundtrip,
    "reward-versions": reward_versions,
    "soak": soak,
    "soak-outcomes": soak_outcomes,
    "config-ranges-headline": config_ranges_headline,
    "config-ranges-ul": lambda: config_ranges_headline("unprotected-left"),
    "env-speed": env_speed,
    "train-speed": train_speed,
    "finding-memory": finding_memory,
    "finding-compression": finding_compression,
    "finding-intent": finding_intent,
    "finding-layout": finding_layout,
    "finding-layouts": finding_layouts,
    "finding-ul-teacher": finding_ul_teacher,
    "finding-ppo-oc": finding_ppo_oc,
    "finding-ppo-ul": finding_ppo_ul,
    "finding-probe": finding_probe,
    "finding-interventions": finding_interventions,
}


def default_files() -> list[Path]:
    """README.md and every docs page."""
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def regenerate(text: str, where: str = "text") -> str:
    """`text` with every marked block replaced by its table; an unknown table name is a ValueError."""
    def one(m: re.Match[str]) -> str:
        name = m["name"]
        if name not in TABLES:
            raise ValueError(f"{where}: table {name!r} is not one of {sorted(TABLES)}")
        return m[1] + TABLES[name]() + m[4]
    return BLOCK.sub(one, text)


def stale_blocks(path: Path) -> list[str]:
    """Names of the blocks of `path` whose published text differs from what their files give."""
    text = path.read_text()
    new = regenerate(text, str(path))
    old_blocks = {m["name"]: m["body"] for m in BLOCK.finditer(text)}
    return [m["name"] for m in BLOCK.finditer(new) if old_blocks.get(m["name"]) != m["body"]]


def main(argv: list[str] | None = None) -> int:
    """Rewrite the marked blocks in place, or with --check report the stale ones and exit 1."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("files", nargs="*", type=Path, help="Markdown files (default: README.md and docs/*.md)")
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when a block differs from its files")
    args = ap.parse_args(argv)
    bad = []
    for path in args.files or default_files():
        stale = stale_blocks(path)
        if args.check:
            bad += [f"{path}: table {n}" for n in stale]
        elif stale:
            path.write_text(regenerate(path.read_text(), str(path)))
            print(f"{path}: regenerated {', '.join(stale)}")
    for line in bad:
        print(f"stale: {line} (run python scripts/tables.py)")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
