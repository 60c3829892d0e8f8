"""`ppo.privileged_critic` (asymmetric actor-critic): the training rows carry the env's right-of-way flag of their
own state, only the critic reads it, and its weights are saved and restored with the optimizers, never with the
policy."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import pytest
import torch
from safetensors.torch import load_file
from test_policy_torchrl import _memdrive_setup
from test_train_e2e import data_root, tiny_recipe  # noqa: F401  (data_root is a fixture)
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

import compact_agent
from compact_agent.policy.actor import make_critic
from compact_agent.train.checkpoint import load_training_state
from compact_agent.train.logging import read_metrics
from compact_agent.train.pipeline import train
from compact_agent.train.ppo_envs import PRIVILEGED_KEYS, make_train_env
from compact_agent.train.ppo_loss import PrivilegedValue
from compact_agent.train.recipe import parse_recipe

ENV = "memdrive/OccludedCrossing-v0"


def _rollout(privileged: bool, steps: int = 40) -> tuple:
    _, actor = _memdrive_setup(ENV)
    env = make_train_env([ENV], actor, seed=5, max_steps=30, privileged=privileged)
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            data = env.rollout(steps, actor, break_when_any_done=False)
    finally:
        env.close()
    return data, actor


def test_rows_hold_the_right_of_way_of_their_own_state() -> None:
    """Each row's root flag is the one its state was reached with (the previous row's "next" flag); without the
    option it is absent and the actions are the same."""
    data, _ = _rollout(True)
    base, _ = _rollout(False)
    assert "right_of_way" in data.keys() and "right_of_way" not in base.keys()
    assert torch.equal(data["action"], base["action"])
    done = data["next", "done"].reshape(-1).tolist()
    flags = data["right_of_way"].reshape(-1).tolist()
    # The root flag of row t + 1 is the "next" flag of row t (the state that step reached), within an episode.
    nxt = data["next", "right_of_way"].reshape(-1).tolist()
    for t in range(len(flags) - 1):
        if not done[t]:
            assert flags[t + 1] == nxt[t], t


def test_the_flag_is_the_envs_right_of_way() -> None:
    """What the reader stores is memdrive's `info["right_of_way"]`, at reset and after every step of an expert
    episode (which stops at the line, so the flag is withheld and then granted)."""
    from memdrive.experts import ExpertPolicy

    from compact_agent.train.ppo_envs import gym_train_env

    env = gym_train_env(ENV, privileged=True)
    plain = gym.make(ENV)
    expert = ExpertPolicy(plain)
    td = env.reset(seed=7)
    obs, info = plain.reset(seed=7)
    expert.reset()
    stored, truth = [bool(td["right_of_way"])], [info["right_of_way"]]
    for _ in range(200):
        a = int(expert.act(obs))
        td = env.step(td.set("action", torch.tensor(a)))
        obs, _, term, trunc, info = plain.step(a)
        stored.append(bool(td["next", "right_of_way"]))
        truth.append(info["right_of_way"])
        td = td["next"]
        if term or trunc:
            break
    assert stored == truth and set(truth) == {False, True}
    env.close()


def test_privileged_value_starts_as_the_shared_critic_and_reads_only_the_flag() -> None:
    data, actor = _rollout(True, steps=16)
    data = data.unsqueeze(0)
    shared, priv = make_critic(actor), PrivilegedValue(actor)
    with torch.no_grad(), set_recurrent_mode(True):
        v0 = shared(data.clone())["state_value"]
        v1 = priv(data.clone())["state_value"]
        assert torch.allclose(v0, v1)  # zero-initialised embedding
        torch.nn.init.normal_(priv.embed.weight)
        flipped = data.clone()
        flipped["right_of_way"] = 1.0 - flipped["right_of_way"].float()
        va, vb = priv(data.clone())["state_value"], priv(flipped)["state_value"]
        assert not torch.allclose(va, vb)  # the critic reads the flag ...
        la = actor(data.clone())["logits"]
        lb = actor(flipped.clone())["logits"]
    assert torch.equal(la, lb)  # ... and the actor does not
    mixed = data.clone()
    mixed["right_of_way"] = (torch.arange(mixed.shape[-1]) % 2).float().reshape(mixed["right_of_way"].shape)
    with set_recurrent_mode(True):
        priv(mixed)["state_value"].sum().backward()
    assert bool(priv.embed.weight.grad.abs().sum() > 0)  # where the flag varies its weight gets a gradient
    assert set(PRIVILEGED_KEYS) <= set(priv.in_keys) and not set(PRIVILEGED_KEYS) & set(actor.in_keys)
    with pytest.raises(ValueError, match="privileged critic: \\['right_of_way'\\] missing"):
        with torch.no_grad(), set_recurrent_mode(True):
            priv(data.exclude("right_of_way"))


def test_ppo_with_a_privileged_critic_trains_saves_and_resumes(tmp_path: Path, data_root: Path,  # noqa: F811
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """Three PPO iterations with the privileged critic: its embedding learns, is saved with the optimizers of each
    PPO checkpoint (the policy checkpoint holds none of it) and is loaded again when a run resumes there."""
    import os

    import compact_agent.train.checkpoint as ckpt_mod

    rec = tiny_recipe(data_root, bc={"steps": 2},
                      ppo={"frames": 48, "frames_per_batch": 16, "critic_warmup_iters": 1, "privileged_critic": True},
                      eval={"episodes": 0})
    out = tmp_path / "run"
    train(parse_recipe(rec), out, progress=False)
    assert len([r for r in read_metrics(out, "ppo") if "frames" in r]) == 3
    ckpt = out / "checkpoints" / "ppo-000002"
    saved = load_file(str(ckpt / "optimizer.safetensors"))
    weight, bias = saved["module.privileged_value.weight"], saved["module.privileged_value.bias"]
    # The untrained tiny actor never stops at the line, so the flag stays 0 and only the bias can learn.
    assert weight.shape == (32, len(PRIVILEGED_KEYS)) and bool(bias.abs().sum() > 0)
    policy = compact_agent.load(ckpt)  # the policy checkpoint holds no critic-only weights
    assert set(policy.state_dict()) == set(compact_agent.load(out / "checkpoints" / "bc").state_dict())
    fresh = PrivilegedValue(policy)
    load_training_state(ckpt, modules={"privileged_value": fresh.embed}, restore_rng=False)
    assert torch.equal(fresh.embed.weight, weight) and torch.equal(fresh.embed.bias, bias)
    with pytest.raises(ValueError, match="has no module 'other'; it has \\['privileged_value'\\]"):
        load_training_state(ckpt, modules={"other": torch.nn.Linear(1, 32)}, restore_rng=False)

    # Resume from iteration 2 (as after a kill there): the embedding it loads is the one saved at iteration 2.
    loaded = {}
    real = ckpt_mod.load_training_state

    def spy(path, **kw):  # noqa: ANN001, ANN202
        meta = real(path, **kw)
        loaded.update({k: m.bias.detach().clone() for k, m in (kw.get("modules") or {}).items()})
        return meta

    monkeypatch.setattr(ckpt_mod, "load_training_state", spy)
    os.replace(out / "latest", out / "latest.done")
    os.symlink(os.path.relpath(ckpt, out), out / "latest")
    train(parse_recipe(rec), out, progress=False, resume=True)
    assert torch.equal(loaded["privileged_value"], bias)
    with pytest.raises(ValueError, match="ppo.privileged_critic"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "privileged_critic": "maybe"}})
