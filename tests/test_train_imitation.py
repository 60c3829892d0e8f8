"""BC imitates the expert: a tiny model trained for a few seconds predicts the expert's action on held-out
episodes far better than the majority action, which an untrained model does not reach."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import memdrive  # noqa: F401  (registers the ids)
import torch
from test_train_e2e import tiny_recipe

import compact_agent as ca
from compact_agent.data.collect import collect
from compact_agent.data.loading import dataset_to_tensordict
from compact_agent.policy.actor import get_model
from compact_agent.train.pipeline import train
from compact_agent.train.recipe import parse_recipe

ENV = "memdrive/OccludedCrossing-v0"


def _action_accuracy(model: ca.CompactVA, rows: object) -> float:
    """Argmax action vs the expert's, every step of every held-out episode, streaming from an empty memory."""
    model.eval()
    ok = n = 0
    for ep in rows["episode"].unique():  # type: ignore[index]
        r = rows[rows["episode"] == ep]  # type: ignore[index]
        length = r.shape[0]
        obs = {k: r[k][None].float() for k in ("ego", "objects", "grid")}
        state = {k: v[:, None].expand(1, length, *v.shape[1:]) for k, v in model.initial_state(1).items()}
        with torch.no_grad():
            pred = model.steps(obs, state, torch.zeros(1, length, dtype=torch.bool))["accel_logits"][0].argmax(-1)
        ok += int((pred == r["action"].long()).sum())
        n += length
    return ok / n


def test_bc_predicts_the_experts_actions_on_held_out_episodes(tmp_path: Path) -> None:
    rec = tiny_recipe(tmp_path / "data", dataset={"episodes": 8, "seed": 0}, ppo={"frames": 0}, eval={"episodes": 0},
                      bc={"steps": 150, "batch": 8, "T": 8, "lr": 3e-3, "warmup": 10, "log_every": 50})
    train(parse_recipe(rec), tmp_path / "run", progress=False)
    held = dataset_to_tensordict(collect(ENV, "expert", 3, 5000, tmp_path / "held", dataset_id="held-v0",
                                         progress=False))  # seeds 5000+: not in the training data
    trained = get_model(ca.load(tmp_path / "run" / "checkpoints" / "final"))
    torch.manual_seed(0)
    untrained = get_model(ca.make_actor(gym.make(ENV), config=trained.cfg))
    actions = held["action"].long()
    majority = float((actions == actions.mode().values).float().mean())
    acc, acc0 = _action_accuracy(trained, held), _action_accuracy(untrained, held)
    # Measured: trained 0.78, majority 0.53, untrained 0.02 (3 episodes, 159 steps).
    assert acc >= majority + 0.1 and acc >= 0.6, (acc, majority)
    assert acc0 < majority, (acc0, majority)
