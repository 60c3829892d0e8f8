"""PPO's numbers are pinned: a tiny PPO run with every term a shipped recipe uses reproduces recorded losses.

The golden file was written by `python tests/test_ppo_golden.py` before PPO's loop was restructured; a change
that alters what PPO computes must say so (and re-record it) rather than pass unnoticed."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from golden import assert_same_weights, rerecord, weight_fingerprint  # noqa: E402
from test_train_e2e import TINY_MODEL, tiny_recipe  # noqa: E402

GOLDEN = Path(__file__).parent / "data" / "ppo_golden.json"
KEYS = ("loss_objective", "loss_critic", "loss_entropy", "kl_to_bc", "grad_norm", "value_mean", "advantage_std")


def _run(tmp: Path) -> dict:
    from compact_agent.policy.saving import save
    from compact_agent.train.logging import read_metrics
    from compact_agent.train.pipeline import build_actor, train
    from compact_agent.train.recipe import parse_recipe

    # KL to BC, the `late` reward term, the privileged critic, temperature 0.5, a critic warm-up iteration and
    # two env copies: the terms of the shipped PPO recipes.
    ppo = {"frames": 48, "frames_per_batch": 16, "epochs": 2, "minibatch": 8, "slice_len": 8, "envs": 2,
           "critic_warmup_iters": 1, "kl_to_bc": 0.1, "temperature": 0.5, "reward": {"late": -1.0},
           "privileged_critic": True, "entropy": 0.005}
    base = parse_recipe(tiny_recipe(tmp / "no-data", eval={"episodes": 0}))
    torch.manual_seed(7)
    src = save(build_actor(base), tmp / "init")
    rec = tiny_recipe(tmp / "no-data", init=f"checkpoint:{src}", bc={"steps": 0}, eval={"episodes": 0},
                      env="memdrive/OccludedCrossing-v1", ppo=ppo, model=TINY_MODEL)
    train(parse_recipe(rec), tmp / "run", progress=False)
    rows = read_metrics(tmp / "run", "ppo")
    rows = [r for r in rows if "frames" in r]
    return {"iters": [{k: r.get(k) for k in KEYS} for r in rows],
            **weight_fingerprint(tmp / "run")}


def test_tiny_ppo_run_reproduces_the_recorded_losses(tmp_path: Path) -> None:
    got, want = _run(tmp_path), json.loads(GOLDEN.read_text())
    assert len(got["iters"]) == len(want["iters"]) == 3
    for g, w in zip(got["iters"], want["iters"], strict=True):
        for k in KEYS:
            if w[k] is None:
                assert g[k] is None, k
            else:
                assert g[k] == pytest.approx(w[k], rel=1e-5, abs=1e-6), k
    assert_same_weights(got, want, rel=1e-6)


if __name__ == "__main__":  # re-record the golden numbers (only when PPO is meant to compute something else)
    rerecord(GOLDEN, _run)
