"""scripts/breakdown.py: outcomes by scenario case, including safe-but-late arrivals."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def breakdown() -> Any:
    spec = importlib.util.spec_from_file_location("breakdown", ROOT / "scripts" / "breakdown.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def record(seed: int, **flags: bool) -> dict[str, Any]:
    base = {"success": False, "violation": False, "timeout": False, "collision": False,
            "stop_required": True, "go_success": False}
    return {"seed": seed, **base, **flags}


def test_late_is_a_safe_arrival_without_go_success(breakdown: Any) -> None:
    assert breakdown.outcome(record(0, success=True), "late")
    assert not breakdown.outcome(record(0, success=True, go_success=True), "late")
    assert not breakdown.outcome(record(0, success=True, stop_required=False), "late")  # no stop: no Go SR
    assert not breakdown.outcome(record(0, violation=True), "late")
    assert breakdown.outcome(record(0, violation=True), "violation")


def test_breakdown_counts_each_case(breakdown: Any) -> None:
    recs = [record(s, success=True, go_success=s % 2 == 0) for s in range(6)]
    table = breakdown.breakdown({"env": "memdrive/OccludedCrossing-v1", "records": recs})
    assert sum(row["n"] for row in table.values()) == 6
    assert sum(row["late"][0] for row in table.values()) == 3  # the odd seeds left late
    assert all(row["success"][0] == row["n"] for row in table.values())
    for row in table.values():
        c, rate, ci = row["late"]
        assert rate == c / row["n"] and ci[0] <= rate <= ci[1]
