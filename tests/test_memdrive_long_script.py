"""scripts/long_tier_gap.py: the long tier's memory-gap measurement writes a small JSON with intervals."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gap_script_writes_rates_intervals_and_ages(tmp_path: Path) -> None:
    out = tmp_path / "gap.json"
    subprocess.run([sys.executable, str(ROOT / "scripts" / "long_tier_gap.py"), "--episodes", "3", "--seed", "5",
                    "--envs", "memdrive/OccludedCrossingLong-v0", "--policies", "rule-history", "rule-memoryless",
                    "rule-history-10s", "--json", str(out)], check=True, capture_output=True, text=True, timeout=300)
    res = json.loads(out.read_text())
    assert res["episodes"] == 3 and res["seed"] == 5
    cell = res["envs"]["memdrive/OccludedCrossingLong-v0"]
    assert set(cell["policies"]) == {"rule-history", "rule-memoryless", "rule-history-10s"}
    for c in cell["policies"].values():
        rate = c["rates"]["success_rate"]
        k, n = rate["counts"]
        assert n == 3 and rate["value"] == k / n and rate["ci95"][0] <= rate["value"] <= rate["ci95"][1]
        assert sum(c["cases"].values()) == 3 and c["wall_s_per_episode"] > 0
        assert c["memory_success"]["counts"][1] + c["nominal_success"]["counts"][1] == 3
    assert cell["history_minus_memoryless_success"]["all"]["n_pairs"] == 3
    assert "_records" not in json.dumps(res)  # summaries only: no per-episode or per-step data
    assert out.stat().st_size < 20_000


def test_gap_script_refuses_a_short_tier_id(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "long_tier_gap.py"), "--envs",
                           "memdrive/OccludedCrossing-v0", "--json", str(tmp_path / "x.json")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "expected ids among" in proc.stderr


def test_gap_script_merges_one_env_into_an_existing_file(tmp_path: Path) -> None:
    out = tmp_path / "gap.json"
    out.write_text(json.dumps({"episodes": 2, "seed": 7, "envs": {"memdrive/AllWayStopLong-v0": {"kept": True}}}))
    ul = "memdrive/UnprotectedLeftLong-v0"
    cmd = [sys.executable, str(ROOT / "scripts" / "long_tier_gap.py"), "--episodes", "2", "--seed", "7", "--envs", ul,
           "--policies", "rule-history", "rule-memoryless", "--json", str(out), "--merge"]
    subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=300)
    res = json.loads(out.read_text())
    assert res["envs"]["memdrive/AllWayStopLong-v0"] == {"kept": True}
    cell = res["envs"][ul]["policies"]["rule-history"]
    assert cell["memory_case"] == "keep" and cell["hidden_at_decision"][1] == cell["memory_success"]["counts"][1]
    proc = subprocess.run([*cmd[:5], "8", *cmd[6:]], capture_output=True, text=True, timeout=120)  # another seed
    assert proc.returncode != 0 and "--merge" in proc.stderr and "seed=7" in proc.stderr
