"""The efficiency benchmark's configurations and a tiny end-to-end run (last_only == streaming: test_model_*)."""

from __future__ import annotations

import argparse
import json
from typing import Any

import pytest
import torch

from compact_agent.bench import efficiency, measure, policy_latency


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
                              "--threads", "1", "--allow-loaded"])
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

    assert measure.alloc_peak_mb(two_live_then_one) == pytest.approx(2.0, rel=0.01)


# ---------------------------------------------------------------------------------------------- --policies
def _tiny_checkpoints(tmp_path: Any, tiny_config: Any) -> list[str]:
    import gymnasium as gym
    import memdrive  # noqa: F401  (registers the env ids)

    import compact_agent as cp
    from compact_agent.policy.actor import actor_from_model, config_for_env

    env = gym.make("memdrive/OccludedCrossing-v0")
    names = []
    for variant in ("dense", "compact"):
        torch.manual_seed(0)
        model = cp.CompactVA(config_for_env(env, config=tiny_config(variant)))
        names.append("checkpoint:" + str(cp.save(actor_from_model(model), tmp_path / variant)))
    env.close()
    return names


def _policy_args(extra: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    efficiency.add_arguments(parser)
    return parser.parse_args(extra)


def test_policies_run_times_every_path_and_batch_and_pairs_dense(tmp_path: Any, tiny_config: Any) -> None:
    names = _tiny_checkpoints(tmp_path, tiny_config)
    out = tmp_path / "pol.json"
    args = _policy_args(["--policies", *names, "--env", "memdrive/OccludedCrossing-v0", "--rounds", "1",
                         "--decisions", "1", "--policy-threads", "1", "--no-rss", "--json", str(out),
                         "--allow-loaded"])
    assert efficiency.run(args) == 0
    res = json.loads(out.read_text())
    got = {(r["variant"], r["path"], r["batch"]) for r in res["rows"]}
    assert got == {(v, p, b) for v in ("dense", "compact") for p in policy_latency.PATHS for b in (1, 32)}
    assert all(r["decision_ms"] > 0 and r["alloc_peak_mb"] > 0 for r in res["rows"])
    # The fast path dispatches fewer aten ops than the reference, for either method.
    ops = {(r["variant"], r["path"]): r["aten_ops"] for r in res["rows"] if r["batch"] == 1}
    assert ops[("compact", "fast")] < ops[("compact", "reference")]
    assert ops[("dense", "fast")] < ops[("dense", "reference")]
    (pair,) = res["summary"].values()
    assert pair["dense"] == names[0] and pair["other"] == names[1]
    assert "latency_fast_b32_t1" in pair and "alloc_peak_fast_b1" in pair
    assert set(res["load"]) == {"start", "end", "max_load_per_core", "loaded"}


def test_loaded_machine_refuses_json_unless_allowed(tmp_path: Any) -> None:
    out = tmp_path / "x.json"
    start = measure.load_average()
    # --max-load -1: any machine counts as loaded.
    assert efficiency._write_checked(_policy_args(["--json", str(out), "--max-load", "-1"]), {}, start) == 2
    assert not out.exists()
    assert efficiency._write_checked(_policy_args(["--json", str(out), "--max-load", "-1", "--allow-loaded"]),
                                     {}, start) == 0
    assert json.loads(out.read_text())["load"]["loaded"] is True
    assert efficiency._write_checked(_policy_args(["--json", str(out), "--max-load", "1e9"]), {}, start) == 0
    assert json.loads(out.read_text())["load"]["loaded"] is False


def test_bad_policy_names_are_refused() -> None:
    with pytest.raises(ValueError, match="expected 'pretrained:NAME' or 'checkpoint:PATH'"):
        policy_latency.resolve_named_model("expert")
    with pytest.raises(ValueError, match="needs --env"):
        policy_latency.resolve_named_model("checkpoint:/nowhere")


def test_peak_rss_rises_with_what_the_process_touches() -> None:
    import numpy as np

    before = measure.peak_rss_kb()
    block = np.ones((before + 64 * 1024) * 1024 // 8)  # touched: the live set alone passes the old peak
    assert measure.peak_rss_kb() >= before + 60 * 1024
    del block


@pytest.mark.slow
def test_policies_compile_path_is_timed_without_an_op_count(tmp_path: Any, tiny_config: Any) -> None:
    # dynamo refuses to run under the op counter's dispatch mode: the compiled rows carry time and memory only.
    names = _tiny_checkpoints(tmp_path, tiny_config)
    out = tmp_path / "pol.json"
    args = _policy_args(["--policies", *names, "--env", "memdrive/OccludedCrossing-v0", "--rounds", "1",
                         "--decisions", "1", "--policy-threads", "1", "--no-rss", "--compile", "--json", str(out),
                         "--allow-loaded"])
    assert efficiency.run(args) == 0
    rows = [r for r in json.loads(out.read_text())["rows"] if r["path"] == policy_latency.COMPILE_PATH]
    assert {(r["variant"], r["batch"]) for r in rows} == {(v, b) for v in ("dense", "compact") for b in (1, 32)}
    assert all(r["decision_ms"] > 0 and r["alloc_peak_mb"] > 0 and "aten_ops" not in r for r in rows)


def test_policies_pair_by_scenario_whatever_the_env_version() -> None:
    # A -v1 compact policy (the v1 recipes) and a -v0 dense one read the same observations: they pair.
    def row(policy: str, env: str, variant: str, ms: float) -> dict[str, Any]:
        return {"policy": policy, "env": env, "variant": variant, "path": "fast", "batch": 1, "threads": 1,
                "decision_ms": ms, "alloc_peak_mb": ms}

    rows = [row("pretrained:c", "memdrive/OccludedCrossing-v1", "compact", 2.0),
            row("pretrained:d", "memdrive/OccludedCrossing-v0", "dense", 1.0),
            row("pretrained:u", "memdrive/UnprotectedLeft-v1", "compact", 1.0)]
    (pair,) = policy_latency.summarise_policies(rows).values()
    assert (pair["dense"], pair["other"], pair["env"]) == ("pretrained:d", "pretrained:c", "memdrive/OccludedCrossing")
    assert pair["latency_fast_b1_t1"] == 0.5
