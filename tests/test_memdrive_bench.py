"""`compact-agent bench env` (compact_agent/bench/env_speed.py) on a tiny budget."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from compact_agent.bench import env_speed


def test_bench_env_writes_ratios(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    env_speed.add_arguments(parser)
    out = tmp_path / "bench.json"
    args = parser.parse_args(["--steps", "30", "--baseline-steps", "5", "--json", str(out)])
    assert env_speed.run(args) == 0
    res = json.loads(out.read_text())
    assert res["simulation_frequency"] == 12 and res["policy_frequency"] == 4
    assert res["baseline"]["env"] == "intersection-v0" and res["baseline"]["steps"] == 5
    assert set(res["envs"]) == {"memdrive/AllWayStop-v0", "memdrive/OccludedCrossing-v0",
                                "memdrive/UnprotectedLeft-v0"}
    for m in res["envs"].values():
        assert m["steps"] == 30
        assert m["ratio"] == pytest.approx(m["steps_per_s"] / res["baseline"]["steps_per_s"])
    assert res["min_ratio"] == pytest.approx(min(m["ratio"] for m in res["envs"].values()))
    assert "min ratio" in capsys.readouterr().out


def test_bench_env_rejects_bad_steps() -> None:
    parser = argparse.ArgumentParser()
    env_speed.add_arguments(parser)
    with pytest.raises(ValueError, match="--steps 0"):
        env_speed.run(parser.parse_args(["--steps", "0"]))
