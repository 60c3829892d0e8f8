"""Shared by the golden tests (tests/test_*_golden.py): a run's final-weight fingerprint and re-recording."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file


def weight_fingerprint(run_dir: Path) -> dict[str, float]:
    """The sum and the absolute sum of the run's final weights (float64)."""
    weights = load_file(str(run_dir / "checkpoints" / "final" / "model.safetensors"))
    return {"weight_sum": float(sum(v.double().sum() for v in weights.values())),
            "weight_abs": float(sum(v.double().abs().sum() for v in weights.values()))}


def assert_same_weights(got: dict, want: dict, rel: float) -> None:
    """Both fingerprints equal within `rel`."""
    assert got["weight_sum"] == pytest.approx(want["weight_sum"], rel=rel)
    assert got["weight_abs"] == pytest.approx(want["weight_abs"], rel=rel)


def rerecord(golden: Path, run: Callable[[Path], dict]) -> None:
    """Write `run`'s numbers to `golden` (only when the code is meant to compute something else)."""
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as d:
        golden.write_text(json.dumps(run(Path(d)), indent=1) + "\n")
    print(f"wrote {golden}")
