"""`compact-agent bench train-speed` on a tiny recipe: every figure is produced and written."""

from __future__ import annotations

import json
from pathlib import Path

import yaml
from test_train_e2e import tiny_recipe

from compact_agent.cli import main as cli_main


def test_train_speed_writes_bc_ppo_and_eval_figures(tmp_path: Path) -> None:
    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(yaml.safe_dump(tiny_recipe(tmp_path / "data", ppo={"slice_len": 8})))
    out = tmp_path / "speed.json"
    assert cli_main(["bench", "train-speed", "--recipe", str(recipe), "--steps", "1", "--threads", "1",
                     "--ppo-frames", "16", "--ppo-envs", "1", "2", "--eval-episodes", "4", "--eval-batch", "2", "--eval-workers", "2", "--json",
                     str(out)]) == 0
    res = json.loads(out.read_text())
    row = res["rows"][0]
    assert row["threads"] == 1 and row["gflop"] > 0 and 0 < row["fraction_of_matmul"] < 1
    # <=: since the grid's patches are one matrix product, every FLOP of the tiny model's step can be a GEMM.
    assert 0 < row["gemm_gflop"] <= row["gflop"] and row["gemm_alone_s"] > 0 and row["gemm_ceiling_fraction"] > 0
    assert [f["envs"] for f in res["ppo"]] == [1, 2]
    for fig in res["ppo"]:
        assert set(fig) == {"envs", "collect_frames_per_s", "update_frames_per_s", "iteration_frames_per_s"}
        assert 0 < fig["iteration_frames_per_s"] < fig["collect_frames_per_s"]
    assert set(res["eval"]) == {"episodes_per_s_batch1", "episodes_per_s_batch2", "batched_speedup",
                                "episodes_per_s_batch2_workers2", "batched_workers_speedup"}
    assert cli_main(["bench", "train-speed", "--recipe", str(recipe), "--steps", "0"]) == 2
    assert cli_main(["bench", "train-speed", "--recipe", str(recipe), "--ppo-envs", "0"]) == 2


def test_attention_flops_are_counted_forward_and_backward() -> None:
    import torch
    import torch.nn.functional as F
    from torch.utils.flop_counter import FlopCounterMode

    from compact_agent.bench.train_speed import _attention_flops

    b, h, lq, lk, d = 2, 3, 5, 7, 16
    q = torch.randn(b, h, lq, d, requires_grad=True)
    k, v = (torch.randn(b, h, lk, d, requires_grad=True) for _ in range(2))
    mask = torch.ones(lq, lk, dtype=torch.bool).tril()
    with FlopCounterMode(display=False, custom_mapping=_attention_flops()) as fc:
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    forward = 4 * b * h * lq * lk * d  # two products of 2*lq*lk*d each, per batch and head
    assert fc.get_total_flops() == forward
    with FlopCounterMode(display=False, custom_mapping=_attention_flops()) as fc:
        out.sum().backward()
    # backward: five products of the same size (the recomputed scores, dP, dV, dQ, dK)
    assert fc.get_total_flops() == 5 * forward // 2
