"""BC's and DAgger's numbers are pinned: a tiny run (2 expert episodes, BC, one DAgger round) reproduces
recorded per-step losses and final weights.

The golden file was written by `python tests/test_bc_golden.py`; a change that alters what BC or DAgger
computes (data rows, slicing, loss terms, optimiser) must say so and re-record it rather than pass unnoticed."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from golden import assert_same_weights, rerecord, weight_fingerprint  # noqa: E402
from test_train_e2e import tiny_recipe  # noqa: E402

GOLDEN = Path(__file__).parent / "data" / "bc_golden.json"
SKIP = {"step", "phase", "time", "wall_s", "steps_per_s", "t", "lr"}


def _run(tmp: Path) -> dict:
    from compact_agent.train.logging import read_metrics
    from compact_agent.train.pipeline import train
    from compact_agent.train.recipe import parse_recipe

    # The shipped recipes' BC terms: action CE, key-frame weighting, episode-start slices; a DAgger round
    # driven by the student alone.
    rec = tiny_recipe(tmp / "data", bc={"steps": 6, "action_weight": 1.0, "change_weight": 3.0, "start_frac": 0.5},
                      dagger={"rounds": 1, "episodes": 1, "steps": 2, "beta": 0.0, "seed": 50_000},
                      ppo={"frames": 0}, eval={"episodes": 0})
    train(parse_recipe(rec), tmp / "run", progress=False)
    rows = [r for r in read_metrics(tmp / "run") if r.get("phase") in ("bc", "dagger") and "loss" in r]
    return {"steps": [{k: v for k, v in r.items() if k not in SKIP and isinstance(v, float)} for r in rows],
            **weight_fingerprint(tmp / "run")}


def test_tiny_bc_and_dagger_run_reproduces_the_recorded_losses(tmp_path: Path) -> None:
    got, want = _run(tmp_path), json.loads(GOLDEN.read_text())
    assert len(got["steps"]) == len(want["steps"]) >= 8
    for g, w in zip(got["steps"], want["steps"], strict=True):
        assert set(g) == set(w)
        for k in w:
            assert g[k] == pytest.approx(w[k], rel=1e-4, abs=1e-5), k  # another CPU's float order: ~1e-6
    assert_same_weights(got, want, rel=1e-4)


if __name__ == "__main__":  # re-record the golden numbers (only when BC is meant to compute something else)
    rerecord(GOLDEN, _run)
