"""scripts/ladder_plots.py: the learning curves drop the records a resumed run re-did."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from ladder_plots import curve_records  # noqa: E402


def _loss(phase: str, step: int, tag: str = "") -> dict:
    return {"phase": phase, "step": step, "loss": 1.0, "tag": tag}


def test_resumed_records_supersede_the_killed_runs_and_rounds_restart() -> None:
    recs = [_loss("bc", 10), _loss("bc", 20), _loss("bc", 30, "killed"), _loss("bc", 40, "killed"),
            {"phase": "eval", "step": 40},
            _loss("bc", 30, "resumed"), _loss("bc", 40, "resumed"),
            {"phase": "dagger", "step": 0, "round": 0}, _loss("dagger", 10), _loss("dagger", 20),
            {"phase": "dagger", "step": 0, "round": 1}, _loss("dagger", 10, "r1"), _loss("dagger", 20, "r1"),
            _loss("dagger", 10, "r1 resumed")]
    got = [(r["phase"], r["step"], r["tag"]) for r in curve_records(recs)]
    assert got == [("bc", 10, ""), ("bc", 20, ""), ("bc", 30, "resumed"), ("bc", 40, "resumed"),
                   ("dagger", 10, ""), ("dagger", 20, ""), ("dagger", 10, "r1 resumed")]
