"""Checkpoints: save -> load gives identical outputs for every variant; atomic writes; no pickles."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_policy_torchrl import FakeMemdriveEnv, tiny_config
from torchrl.envs import ExplorationType, GymWrapper, set_exploration_type

import compact_agent as ca
from compact_agent.model.config import VARIANTS
from compact_agent.policy.actor import get_model

torch.set_num_threads(1)


def _env() -> GymWrapper:
    return GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True)


def _perturb(model: torch.nn.Module) -> None:
    # Fresh inits share structure (e.g. zero biases); random weights make "identical" a real check.
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.05)


@pytest.mark.parametrize("variant", VARIANTS)
def test_save_load_identical_outputs(variant: str, tmp_path) -> None:
    torch.manual_seed(0)
    base = _env()
    actor = ca.make_actor(base, variant, tiny_config(variant))
    _perturb(get_model(actor))
    if get_model(actor).latent is not None and get_model(actor).latent.vq is not None:
        get_model(actor).latent.vq.track(torch.tensor([1, 1, 2]))  # a non-default buffer must round-trip
    env = ca.wrap_env(base, actor)
    env.set_seed(0)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        roll = env.rollout(12, actor, break_when_any_done=False)
    path = ca.save(actor, tmp_path / "ckpt")
    assert sorted(p.name for p in path.iterdir()) == ["checksums.json", "config.json", "model.safetensors"]
    loaded = ca.load(path)
    assert get_model(loaded).cfg == get_model(actor).cfg
    sd_a, sd_b = get_model(actor).state_dict(), get_model(loaded).state_dict()
    assert sd_a.keys() == sd_b.keys() and all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    td = roll.exclude("logits", "action", "action_log_prob")
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for t in range(td.shape[0]):  # sequential mode, from the stored states
            out = loaded(td[t].clone())
            assert torch.equal(out["logits"], roll["logits"][t])
            assert torch.equal(ca.make_critic(loaded)(td[t].clone())["state_value"],
                               ca.make_critic(actor)(td[t].clone())["state_value"])
    stepper = ca.load_stepper(path, FakeMemdriveEnv())
    acts = []
    for t in range(12):
        if roll["is_init"][t]:
            stepper.reset()
        acts.append(stepper.act({k: roll[k][t].numpy() for k in ("ego", "objects", "grid")}))
    assert acts == roll["logits"].argmax(-1).tolist()


def test_save_overwrites_atomically(tmp_path) -> None:
    a = ca.make_actor(_env(), "dense", tiny_config("dense"))
    b = ca.make_actor(_env(), "compact", tiny_config("compact"))
    ca.save(a, tmp_path / "ck")
    ca.save(b, tmp_path / "ck")
    assert get_model(ca.load(tmp_path / "ck")).cfg.variant == "compact"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]  # no tmp or old dirs left behind


def test_load_refuses_anything_but_safetensors_and_json(tmp_path) -> None:
    actor = ca.make_actor(_env(), "naive", tiny_config("naive"))
    path = ca.save(actor, tmp_path / "ck")
    (path / "model.pt").write_bytes(b"\x80\x04not really a pickle")
    with pytest.raises(ValueError, match="model.pt"):
        ca.load(path)
    (path / "model.pt").unlink()
    (path / "model.safetensors").unlink()
    with pytest.raises(ValueError, match="missing"):
        ca.load(path)
    with pytest.raises(FileNotFoundError):
        ca.load(tmp_path / "nope")


def test_load_stepper_checks_the_env_layout(tmp_path) -> None:
    path = ca.save(ca.make_actor(_env(), "compact", tiny_config()), tmp_path / "ck")

    class Wider(FakeMemdriveEnv):
        def __init__(self) -> None:
            super().__init__()
            self.observation_space = gym.spaces.Dict({**self.observation_space.spaces,
                                                      "objects": gym.spaces.Box(-1, 1, (6, 7), np.float32)})

    with pytest.raises(ValueError, match="the env has 6 object rows, the policy was trained on 8"):
        ca.load_stepper(path, Wider())
    stepper = ca.load_stepper(path, FakeMemdriveEnv())
    obs, _ = FakeMemdriveEnv().reset(seed=0)
    assert 0 <= stepper.act(obs) < 7


@pytest.mark.parametrize("corruption", ["json", "list", "field", "weights", "mismatch"])
def test_corrupt_checkpoints_are_value_errors_naming_the_file(corruption: str, tmp_path) -> None:
    path = ca.save(ca.make_actor(_env(), "compact", tiny_config()), tmp_path / "ck")
    cfg = path / "config.json"
    if corruption == "json":
        cfg.write_text("{not json")
    elif corruption == "list":
        cfg.write_text("[1, 2]")
    elif corruption == "field":
        cfg.write_text(cfg.read_text().replace('"d_latent": 32', '"d_latent": "big"'))
    elif corruption == "weights":
        w = path / "model.safetensors"
        w.write_bytes(w.read_bytes()[:100])
    else:
        cfg.write_text(cfg.read_text().replace('"d_latent": 32', '"d_latent": 16'))
    with pytest.raises(ValueError, match=str(path)) as err:
        ca.load(path)
    assert "\n" not in str(err.value)


def test_overwrite_is_one_atomic_exchange(tmp_path, monkeypatch) -> None:
    from compact_agent.policy import saving as cp

    ca.save(ca.make_actor(_env(), "dense", tiny_config("dense")), tmp_path / "ck")
    calls = []

    def no_replace(a, b):
        calls.append((a, b))
        raise AssertionError("overwriting must not move the old checkpoint aside")

    monkeypatch.setattr(cp.os, "replace", no_replace)
    ca.save(ca.make_actor(_env(), "compact", tiny_config()), tmp_path / "ck")
    assert calls == []
    assert get_model(ca.load(tmp_path / "ck")).cfg.variant == "compact"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
