"""The efficiency benchmark's configurations and a tiny end-to-end run (last_only == streaming: test_model_*)."""

from __future__ import annotations

import argparse
import json

import pytest

from compact_agent.bench import efficiency


def test_case_configs_match_the_paper_token_counts() -> None:
    assert efficiency.case_config(efficiency.BenchCase("dense")).memory_tokens() == 6400
    assert efficiency.case_config(efficiency.BenchCase("compact-stream")).memory_tokens() == 1424
    assert efficiency.case_config(efficiency.BenchCase("short")).memory_tokens() == 9 * 2 * 160
    # Extra frames join the most compressed level: 2 sensors x 2 tokens per extra frame.
    assert efficiency.case_config(efficiency.BenchCase("compact-stream", 80)).memory_tokens() == 1424 + 60 * 4


def test_bad_cases_are_refused() -> None:
    with pytest.raises(ValueError, match="mode"):
        efficiency.BenchCase("sparse-ish")
    with pytest.raises(ValueError, match="history"):
        efficiency.BenchCase("dense", 10)


def test_tiny_run_writes_rows_and_ratios(tmp_path) -> None:
    parser = argparse.ArgumentParser()
    efficiency.add_arguments(parser)
    out = tmp_path / "eff.json"
    args = parser.parse_args(["--json", str(out), "--reps", "2", "--warmup", "0", "--long-reps", "1",
                              "--histories", "20", "40", "--d-model", "32", "--n-layers", "1", "--n-heads", "2",
                              "--threads", "1"])
    assert efficiency.run(args) == 0
    res = json.loads(out.read_text())
    cases = {r["case"] for r in res["rows"]}
    assert cases == {"dense@20", "short@20", "compact-scratch@20", "compact-stream@20", "dense@40",
                     "compact-stream@40"}
    assert all(r["median_ms"] > 0 and r["peak_rss_mb"] > 0 for r in res["rows"])
    assert "latency_ratio_dense_vs_compact-stream" in res["summary"]
    assert "latency_growth_compact-stream_20_to_40" in res["summary"]
    # The allocator-level peak: dense holds 6,400 tokens of activations, compact-stream 1,424.
    by = {r["case"]: r for r in res["rows"]}
    assert by["dense@20"]["alloc_peak_mb"] > by["compact-stream@20"]["alloc_peak_mb"] > 0
    assert res["summary"]["alloc_peak_ratio_dense_vs_compact-stream"] > 1
    assert res["setup"]["device"] == "cpu"


def test_alloc_peak_counts_only_what_a_call_keeps_live_at_once() -> None:
    import torch

    def two_live_then_one() -> None:
        a = torch.zeros(1024, 256)  # 1 MiB
        b = a + 1  # 1 MiB, both live
        del a
        c = b * 2  # 1 MiB, b and c live
        del b, c

    assert efficiency.alloc_peak_mb(two_live_then_one) == pytest.approx(2.0, rel=0.01)
