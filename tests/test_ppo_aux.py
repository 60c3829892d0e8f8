"""`ppo.privileged_aux` (a privileged auxiliary task): a linear probe on the shared decision features learns the
env's right-of-way flag at the stopped steps, its cross-entropy reaches the memory, and the probe is saved with the
optimizers, never with the policy."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from test_policy_torchrl import _memdrive_setup
from test_train_e2e import data_root, tiny_recipe  # noqa: F401  (data_root is a fixture)
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.modules import set_recurrent_mode

import compact_agent
from compact_agent.policy import get_model, make_critic
from compact_agent.train.cli import train
from compact_agent.train.logging import read_metrics
from compact_agent.train.ppo import PRIVILEGED_KEYS, make_train_env, privileged_aux_terms
from compact_agent.train.recipe import parse_recipe

ENV = "memdrive/OccludedCrossing-v0"


def test_aux_terms_count_only_stopped_steps_and_score_each_case() -> None:
    """Only steps below the full-stop speed count; accuracy is reported per flag value."""
    z = torch.tensor([[[2.0], [-1.0], [3.0]], [[0.5], [-2.0], [1.0]]], requires_grad=True)
    flags = torch.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    speed = torch.tensor([[0.0, 0.0, 5.0], [0.1, 0.2, 0.0]])  # (0, 2) is moving: its wrong sign is not counted
    t = privileged_aux_terms(z, flags, speed)
    stopped = speed < 0.5
    expected = torch.nn.functional.binary_cross_entropy_with_logits(z.reshape(2, 3)[stopped], flags[stopped])
    assert torch.allclose(t["bce"], expected)
    assert t["frac"].item() == pytest.approx(5 / 6)
    assert t["acc_clear"].item() == pytest.approx(2 / 3)  # (1, 1) is clear and predicted blocked
    assert t["acc_blocked"].item() == pytest.approx(1 / 2)  # (1, 2) is blocked and predicted clear
    t["bce"].backward()
    assert z.grad is not None and z.grad[0, 2].item() == 0.0 and bool(z.grad[1, 1].abs() > 0)

    # No stopped step: a zero loss that still backpropagates, no accuracy, no fraction.
    none = privileged_aux_terms(z, flags, torch.full((2, 3), 5.0))
    assert none["bce"].item() == 0.0 and none["bce"].requires_grad and none["frac"].item() == 0.0
    assert torch.isnan(none["acc_clear"]) and torch.isnan(none["acc_blocked"])
    with pytest.raises(ValueError, match="must be 0 or 1"):
        privileged_aux_terms(z, flags * 2, speed)
    with pytest.raises(ValueError, match="shape \\[..., 1\\]"):
        privileged_aux_terms(z.reshape(2, 3), flags, speed)


def test_aux_loss_reaches_the_memory_through_the_shared_features() -> None:
    """On a real rollout (flags set by hand, every step counted as stopped) the probe's loss has a gradient on the
    memory's compressors and the backbone: it trains what the actor reads, not only the probe."""
    _, actor = _memdrive_setup(ENV)
    env = make_train_env([ENV], actor, seed=5, max_steps=30, privileged=True)
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            data = env.rollout(20, actor, break_when_any_done=False)
    finally:
        env.close()
    model = get_model(actor)
    features = make_critic(actor, features=True)
    probe = torch.nn.Linear(model.cfg.d_model, len(PRIVILEGED_KEYS))
    seq = data.unsqueeze(0)
    flags = (torch.arange(seq.shape[-1]) % 2).float().reshape(1, -1)
    with set_recurrent_mode(True):
        feats = features(seq.select(*features.in_keys).clone())["critic_features"]
    t = privileged_aux_terms(probe(feats), flags, torch.zeros(flags.shape))
    assert t["frac"].item() == 1.0
    t["bce"].backward()
    memory_grads = [x.grad for n, x in model.named_parameters() if n.startswith("memory.") and x.grad is not None]
    assert memory_grads and any(bool(g.abs().sum() > 0) for g in memory_grads)
    assert bool(probe.weight.grad.abs().sum() > 0)


def test_ppo_with_the_aux_loss_trains_and_saves_the_probe_apart_from_the_policy(tmp_path: Path,
                                                                                 data_root: Path) -> None:  # noqa: F811
    """Three tiny PPO iterations with `privileged_aux`: the probe is saved with the optimizers of each PPO
    checkpoint (the policy checkpoint holds none of it) and its terms are logged; bad weights are refused."""
    rec = tiny_recipe(data_root, bc={"steps": 2},
                      ppo={"frames": 48, "frames_per_batch": 16, "critic_warmup_iters": 1, "privileged_aux": 0.5},
                      eval={"episodes": 0})
    out = tmp_path / "run"
    train(parse_recipe(rec), out, progress=False)
    rows = [r for r in read_metrics(out, "ppo") if "frames" in r]
    assert len(rows) == 3 and all("aux_stopped_frac" in r for r in rows)
    ckpt = out / "checkpoints" / "ppo-000002"
    saved = load_file(str(ckpt / "optimizer.safetensors"))
    assert saved["module.privileged_probe.weight"].shape == (len(PRIVILEGED_KEYS), 32)
    policy = compact_agent.load(ckpt)
    assert set(policy.state_dict()) == set(compact_agent.load(out / "checkpoints" / "bc").state_dict())
    for bad in (-0.1, float("nan"), "some"):
        with pytest.raises(ValueError, match="ppo.privileged_aux"):
            parse_recipe({**rec, "ppo": {**rec["ppo"], "privileged_aux": bad}})
