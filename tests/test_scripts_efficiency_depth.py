"""scripts/efficiency_depth.py: every (depth, method, batch) is timed; a loaded run's --json needs --allow-loaded."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import efficiency_depth  # noqa: E402


def test_rows_cover_every_configuration_with_the_shipped_token_counts(tmp_path: Path) -> None:
    out = tmp_path / "depth.json"
    assert efficiency_depth.main(["--depths", "1", "2", "--batches", "1", "--rounds", "1", "--decisions", "1",
                                  "--json", str(out), "--allow-loaded"]) == 0
    res = json.loads(out.read_text())
    got = {(r["n_layers"], r["variant"], r["batch"]): r for r in res["rows"]}
    assert set(got) == {(d, v, 1) for d in (1, 2) for v in ("compact", "dense")}
    assert {r["memory_tokens"] for r in res["rows"] if r["variant"] == "compact"} == {112}
    assert {r["memory_tokens"] for r in res["rows"] if r["variant"] == "dense"} == {1280}
    assert all(r["decision_ms"] > 0 for r in res["rows"])
    # A deeper backbone has more parameters, for either method.
    assert got[(2, "dense", 1)]["params"] > got[(1, "dense", 1)]["params"]
    assert set(res["load"]) == {"start", "end", "loaded"}


def test_loaded_machine_refuses_json_and_bad_arguments_are_refused(tmp_path: Path) -> None:
    out = tmp_path / "depth.json"
    assert efficiency_depth.main(["--depths", "1", "--batches", "1", "--rounds", "1", "--decisions", "1",
                                  "--max-load", "-1", "--json", str(out)]) == 1
    assert not out.exists()
    for bad in (["--depths", "0"], ["--d-models", "40"]):
        with pytest.raises(SystemExit):
            efficiency_depth.main(bad)
