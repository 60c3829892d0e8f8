"""Checkpoints: atomic directories, weights-only optimizer state, RNG round trip, latest pointer, pruning."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from compact_agent.policy.saving import latest_checkpoint
from compact_agent.train.checkpoint import (
    RunState,
    list_checkpoints,
    load_actor_weights,
    load_training_state,
    read_metadata,
    save_checkpoint,
)
from compact_agent.train.logging import RunLogger, read_metrics


def _save_plain(actor: torch.nn.Module, path: Path) -> None:
    save_file(dict(actor.state_dict()), str(path / "model.safetensors"))
    (path / "config.json").write_text("{}")


def _setup() -> tuple[torch.nn.Module, torch.nn.Module, torch.optim.Optimizer]:
    torch.manual_seed(0)
    actor, critic = torch.nn.Linear(3, 2), torch.nn.Linear(3, 1)
    opt = torch.optim.AdamW(list(actor.parameters()) + list(critic.parameters()), lr=1e-3)
    loss = actor(torch.randn(4, 3)).sum() + critic(torch.randn(4, 3)).sum()
    loss.backward()
    opt.step()
    return actor, critic, opt


def test_round_trip_restores_weights_optimizer_rng(tmp_path: Path) -> None:
    actor, critic, opt = _setup()
    gen = np.random.default_rng(5)
    gen.random(3)
    state = RunState(bc_step=7)
    path = save_checkpoint(tmp_path, "bc-0000007", actor, {"counters": state.to_dict(), "phase": "bc"},
                           optimizers={"main": opt}, np_rng=gen, save_actor=_save_plain)
    expect = (torch.rand(3), np.random.rand(2), random.random(), gen.random(2))
    # exactly the files compact_agent.policy.saving.load accepts
    assert {p.name for p in path.iterdir()} == {"model.safetensors", "config.json", "optimizer.safetensors",
                                               "metadata.json"}
    actor2, critic2, opt2 = _setup()
    with torch.no_grad():
        for p in list(actor2.parameters()) + list(critic2.parameters()):
            p.add_(1.0)
    gen2 = np.random.default_rng(99)
    load_actor_weights(actor2, path)
    meta = load_training_state(path, optimizers={"main": opt2}, np_rng=gen2)
    for a, b in zip(actor.parameters(), actor2.parameters(), strict=True):
        assert torch.equal(a, b)
    s1, s2 = opt.state_dict(), opt2.state_dict()
    assert s1["param_groups"] == s2["param_groups"]
    for pid in s1["state"]:
        for key, value in s1["state"][pid].items():
            assert torch.equal(value, s2["state"][pid][key])
    # the restored optimizer takes the same next step as the original
    for o, a in ((opt, actor), (opt2, actor2)):
        o.zero_grad()
        a(torch.ones(1, 3)).sum().backward()
        o.step()
    assert torch.equal(actor.weight, actor2.weight)
    got = (torch.rand(3), np.random.rand(2), random.random(), gen2.random(2))
    assert torch.equal(expect[0], got[0]) and np.array_equal(expect[1], got[1])
    assert expect[2] == got[2] and np.array_equal(expect[3], got[3])
    assert RunState.from_dict(meta["counters"])["bc_step"] == 7
    assert "git_commit" in meta and "rng" in meta


def test_latest_pointer_and_pruning(tmp_path: Path) -> None:
    actor, _, opt = _setup()
    assert latest_checkpoint(tmp_path) is None
    save_checkpoint(tmp_path, "bc", actor, {"step": -1}, keep=2, save_actor=_save_plain)
    for step in range(5):
        save_checkpoint(tmp_path, f"bc-{step:07d}", actor, {"step": step}, optimizers={"main": opt}, keep=2,
                        save_actor=_save_plain)
    save_checkpoint(tmp_path, "ppo-0000001", actor, {"step": 6}, keep=2, save_actor=_save_plain)
    names = [p.name for p in list_checkpoints(tmp_path)]
    assert "bc" in names  # named phase checkpoints are never pruned, even when oldest
    assert names == ["bc", "bc-0000004", "ppo-0000001"]
    assert latest_checkpoint(tmp_path).name == "ppo-0000001"
    assert read_metadata(latest_checkpoint(tmp_path))["step"] == 6
    # re-saving an existing tag replaces it whole
    save_checkpoint(tmp_path, "bc", actor, {"step": 8}, keep=2, save_actor=_save_plain)
    assert read_metadata(tmp_path / "checkpoints" / "bc")["step"] == 8
    assert latest_checkpoint(tmp_path).name == "bc"
    assert not [p for p in (tmp_path / "checkpoints").iterdir() if p.name.startswith(".")]


def test_bad_tag_and_missing_files(tmp_path: Path) -> None:
    actor, _, _ = _setup()
    with pytest.raises(ValueError, match="tag"):
        save_checkpoint(tmp_path, "../x", actor, {}, save_actor=_save_plain)
    with pytest.raises(FileNotFoundError, match="metadata.json"):
        read_metadata(tmp_path)
    path = save_checkpoint(tmp_path, "a", actor, {}, save_actor=_save_plain)
    with pytest.raises(ValueError, match="optimizer"):
        load_training_state(path, optimizers={"main": torch.optim.SGD(actor.parameters(), lr=0.1)})


def test_unknown_counter_refused() -> None:
    with pytest.raises(ValueError, match="bogus"):
        RunState(bogus=1)


def test_metrics_jsonl_survives_torn_line(tmp_path: Path) -> None:
    with RunLogger(tmp_path, tensorboard=False, progress=False) as log:
        log.log("bc", 1, {"loss": torch.tensor(0.5), "nan": float("nan")})
        log.log("ppo", 2, {"reward": 1})
    with open(tmp_path / "metrics.jsonl", "a") as fh:
        fh.write('{"phase": "bc", "st')  # what SIGKILL mid-write leaves
    recs = read_metrics(tmp_path)
    assert [r["phase"] for r in recs] == ["bc", "ppo"]
    assert recs[0]["loss"] == 0.5 and recs[0]["nan"] is None
    assert len(read_metrics(tmp_path, "ppo")) == 1
