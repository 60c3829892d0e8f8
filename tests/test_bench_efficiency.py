"""The efficiency benchmark's code paths: from-scratch recompute equals streaming, configs, a tiny run."""

from __future__ import annotations

import argparse
import json

import pytest
import torch

from compact_agent.backbone import CompactVA
from compact_agent.bench import efficiency
from compact_agent.config import CompactVAConfig


@pytest.mark.parametrize("variant", ["compact", "naive", "dense"])
def test_scratch_recompute_equals_streaming(variant: str) -> None:
    torch.manual_seed(0)
    cfg = CompactVAConfig.small(variant=variant)
    model = CompactVA(cfg).eval()
    length = cfg.span + 3  # longer than the memory: old frames must fall out identically
    obs = efficiency._random_obs(cfg, length, seed=1)
    state = {k: v.unsqueeze(1) for k, v in model.initial_state(1).items()}
    no_init = torch.zeros(1, 1, dtype=torch.bool)
    with torch.no_grad():
        for t in range(length):
            out = model.steps({k: v[:, t:t + 1] for k, v in obs.items()}, state, no_init)
            state = {k: out[f"next_{k}"] for k in state}
        scratch = model.steps({k: v[:, -1:] for k, v in obs.items()}, efficiency.scratch_state(model, obs), no_init)
    torch.testing.assert_close(scratch["accel_logits"], out["accel_logits"], rtol=0, atol=1e-5)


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
    assert res["summary"]["latency_ratio_dense_vs_compact-stream"] > 0
    assert "latency_growth_compact-stream_20_to_40" in res["summary"]
