"""Resumable SB3 baseline training: segments equal one learn() call, resume extends, bad checkpoints refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from compact_agent.experiments.sb3_baselines import _load_checkpoint, checkpoint_path, main, train_baseline

pytest.importorskip("stable_baselines3")
pytest.importorskip("sb3_contrib")

ENV = "memdrive/OccludedCrossing-v0"


def _weights(path: Path, algo: str) -> dict[str, torch.Tensor]:
    # Test-only: these zips were written by the test itself, so SB3's own loader is fine here.
    if algo == "ppo":
        from stable_baselines3 import PPO as cls
    else:
        from sb3_contrib import RecurrentPPO as cls
    return cls.load(str(path), device="cpu").policy.state_dict()


def _same(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("algo, steps, every", [("ppo", 256, 100), ("recurrent-ppo", 128, 64)])
def test_segments_train_exactly_as_one_learn_call(tmp_path: Path, algo: str, steps: int, every: int) -> None:
    whole, parts = tmp_path / "whole.zip", tmp_path / "parts.zip"
    train_baseline(ENV, algo, steps, seed=3, out=whole, n_envs=1, verbose=0)
    meta = train_baseline(ENV, algo, steps, seed=3, out=parts, n_envs=1, verbose=0, checkpoint_every=every)
    assert _same(_weights(whole, algo), _weights(parts, algo))
    assert meta["timesteps"] == steps and meta["checkpoint_every"] == every and meta["resumed_at"] == []
    state, tensors = _load_checkpoint(checkpoint_path(parts))
    assert state["num_timesteps"] == steps and state["n_updates"] > 0
    saved = {k[len("policy."):]: v for k, v in tensors.items() if k.startswith("policy.")}
    assert _same(saved, _weights(parts, algo))
    assert not checkpoint_path(whole).exists()  # no checkpoint unless asked for


def test_resume_continues_from_the_checkpoint_and_extends(tmp_path: Path) -> None:
    out = tmp_path / "ppo.zip"
    train_baseline(ENV, "ppo", 128, seed=0, out=out, n_envs=1, verbose=0, checkpoint_every=128)
    first = _weights(out, "ppo")
    out.unlink()  # as if killed after the checkpoint, before the model was saved
    meta = train_baseline(ENV, "ppo", 128, seed=0, out=out, n_envs=1, verbose=0, checkpoint_every=128, resume=True)
    assert meta["timesteps"] == 128 and meta["resumed_at"] == [128] and meta["steps_per_s"] is None
    assert _same(_weights(out, "ppo"), first)  # nothing left to train: the checkpoint's weights, unchanged

    meta = train_baseline(ENV, "ppo", 256, seed=0, out=out, n_envs=1, verbose=0, checkpoint_every=128, resume=True)
    assert meta["timesteps"] == 256 and meta["resumed_at"] == [128]  # the no-op resume above saved nothing
    assert not _same(_weights(out, "ppo"), first)
    state, _ = _load_checkpoint(checkpoint_path(out))
    assert state["num_timesteps"] == 256 and len(state["ep_info"]) == meta["last_episodes"]


def test_checkpoint_refusals(tmp_path: Path) -> None:
    out = tmp_path / "ppo.zip"
    train_baseline(ENV, "ppo", 128, seed=0, out=out, n_envs=1, verbose=0, checkpoint_every=128)
    with pytest.raises(ValueError, match="pass --resume"):
        train_baseline(ENV, "ppo", 256, seed=0, out=out, n_envs=1, verbose=0, checkpoint_every=128)
    with pytest.raises(ValueError, match="trained with seed=0, this run asks for 1"):
        train_baseline(ENV, "ppo", 256, seed=1, out=out, n_envs=1, verbose=0, resume=True)
    with pytest.raises(ValueError, match="trained with hyperparams="):
        train_baseline(ENV, "ppo", 256, seed=0, out=out, n_envs=1, verbose=0, gamma=0.9, resume=True)
    with pytest.raises(ValueError, match="DQN's replay buffer"):
        train_baseline(ENV, "dqn", 256, seed=0, out=tmp_path / "dqn.zip", checkpoint_every=128)
    with pytest.raises(ValueError, match="checkpoint_every=0"):
        train_baseline(ENV, "ppo", 256, seed=0, out=tmp_path / "x.zip", checkpoint_every=0)
    checkpoint_path(out).write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="cannot be read"):
        train_baseline(ENV, "ppo", 256, seed=0, out=out, n_envs=1, verbose=0, resume=True)


def test_cli_resume_error_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "dqn.zip"
    assert main(["--env", ENV, "--algo", "dqn", "--timesteps", "10", "--out", str(out), "--resume"]) == 2
    assert "DQN's replay buffer" in capsys.readouterr().err
    assert not out.exists()
