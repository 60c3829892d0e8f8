"""SB3 adapters: our policies behind `predict`, and saved SB3 models evaluated through `sb3:PATH`."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from test_evaluate import FAKE_ID, fake_expert, fake_roller

from compact_agent.runners import evaluate as ev
from compact_agent.runners.sb3 import PolicyPredictor, SB3Policy, load_sb3_policy, sb3_algorithm

sb3 = pytest.importorskip("stable_baselines3")
sb3_contrib = pytest.importorskip("sb3_contrib")


def _venv(n: int = 1):
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    return DummyVecEnv([lambda: Monitor(gym.make(FAKE_ID)) for _ in range(n)])


@pytest.fixture(scope="module")
def saved_models(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Tiny PPO, RecurrentPPO, DQN and A2C models trained for a few steps on the fake env, saved to zips."""
    from sb3_contrib import RecurrentPPO
    from stable_baselines3 import A2C, DQN, PPO

    root = tmp_path_factory.mktemp("sb3")
    env = gym.make(FAKE_ID)
    small = {"net_arch": [16]}
    models = {
        "PPO": PPO("MultiInputPolicy", env, n_steps=32, batch_size=32, n_epochs=1, policy_kwargs=small, seed=0),
        "RecurrentPPO": RecurrentPPO(
            "MultiInputLstmPolicy",
            env,
            n_steps=32,
            batch_size=32,
            n_epochs=1,
            policy_kwargs={**small, "lstm_hidden_size": 8},
            seed=0,
        ),
        "DQN": DQN("MultiInputPolicy", env, learning_starts=0, buffer_size=64, batch_size=8, policy_kwargs=small, seed=0),
        "A2C": A2C("MultiInputPolicy", env, n_steps=8, policy_kwargs=small, seed=0),
    }
    paths = {}
    for name, model in models.items():
        model.learn(32)
        paths[name] = root / f"{name}.zip"
        model.save(paths[name])
    return paths


def test_algorithm_detected_from_metadata(saved_models: dict[str, Path], tmp_path: Path) -> None:
    for name in ("PPO", "RecurrentPPO", "DQN"):
        assert sb3_algorithm(saved_models[name]) == name
    with pytest.raises(ValueError, match="not one of"):
        sb3_algorithm(saved_models["A2C"])
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="not a stable-baselines3 zip"):
        sb3_algorithm(bad)
    with pytest.raises(FileNotFoundError):
        sb3_algorithm(tmp_path / "missing.zip")


def test_eval_sb3_ppo_matches_its_own_predict(saved_models: dict[str, Path]) -> None:
    from stable_baselines3 import PPO

    res = ev.evaluate(FAKE_ID, f"sb3:{saved_models['PPO']}", episodes=2, seed=5, expert=fake_expert, progress=False)
    assert res["policy"].startswith("sb3:") and len(res["records"]) == 2
    assert res["counts"]["success_rate"][1] == 2
    # Re-run episode 0 by hand with the model's own predict: same number of steps, same outcome.
    model = PPO.load(saved_models["PPO"], device="cpu")
    env = gym.make(FAKE_ID)
    obs, _ = env.reset(seed=5)
    steps, done = 0, False
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, term, trunc, info = env.step(int(action))
        steps, done = steps + 1, term or trunc
    assert res["records"][0]["steps"] == steps
    assert res["records"][0]["arrived"] == bool(info["arrived"])


def test_recurrent_ppo_carries_state(saved_models: dict[str, Path]) -> None:
    env = gym.make(FAKE_ID)
    policy = load_sb3_policy(saved_models["RecurrentPPO"], env)
    assert isinstance(policy, SB3Policy) and policy.algorithm == "RecurrentPPO"
    obs, _ = env.reset(seed=0)
    policy.reset()
    policy.act(obs)
    h, c = policy.state
    assert h.shape == (1, 1, 8) and c.shape == (1, 1, 8)
    assert not policy.episode_start
    first_h = h.copy()
    policy.act(obs)
    assert not np.allclose(policy.state[0], first_h)  # the LSTM state advances with every step
    policy.reset()
    assert policy.state is None and policy.episode_start
    res = ev.evaluate(FAKE_ID, f"sb3:{saved_models['RecurrentPPO']}", episodes=2, seed=0, expert=None, progress=False)
    assert len(res["records"]) == 2


def test_dqn_loads_and_runs(saved_models: dict[str, Path]) -> None:
    res = ev.evaluate(FAKE_ID, f"sb3:{saved_models['DQN']}", episodes=1, seed=0, expert=None, progress=False)
    assert res["records"][0]["steps"] >= 1


def test_space_mismatch_rejected(saved_models: dict[str, Path]) -> None:
    env = gym.make("CartPole-v1")
    with pytest.raises(ValueError):
        load_sb3_policy(saved_models["PPO"], env)


def test_predictor_works_with_evaluate_policy() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy

    venv = _venv(2)
    expert_mean, _ = evaluate_policy(PolicyPredictor.for_vec_env(venv, fake_expert), venv, n_eval_episodes=4)
    roller_mean, _ = evaluate_policy(PolicyPredictor.for_vec_env(venv, fake_roller), venv, n_eval_episodes=4)
    # The fake env pays +1 on arrival, -1 on a crash, -0.01 per step otherwise.
    assert expert_mean > 0.5
    assert roller_mean < -0.9


def test_predictor_resets_on_episode_start() -> None:
    class Counting:
        def __init__(self) -> None:
            self.resets = 0

        def reset(self) -> None:
            self.resets += 1

        def act(self, obs: dict) -> int:
            return 3

    p = [Counting(), Counting()]
    pred = PolicyPredictor(p)
    obs = {"ego": np.zeros((2, 6), np.float32)}
    actions, state = pred.predict(obs, episode_start=np.array([True, False]))
    assert actions.tolist() == [3, 3] and state is None
    assert [q.resets for q in p] == [1, 0]
    with pytest.raises(ValueError, match="3 observations for 2 policies"):
        pred.predict({"ego": np.zeros((3, 6), np.float32)})
    with pytest.raises(ValueError, match="reset"):
        PolicyPredictor([object()])


def test_memdrive_ppo_trains_saves_and_evaluates(tmp_path: Path) -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.evaluation import evaluate_policy

    env_id = "memdrive/AllWayStop-v0"
    env = ev.make_env(env_id)
    model = PPO("MultiInputPolicy", env, n_steps=32, batch_size=32, n_epochs=1, policy_kwargs={"net_arch": [16]}, seed=0)
    model.learn(32)
    model.save(tmp_path / "ppo_aws.zip")
    res = ev.evaluate(env_id, f"sb3:{tmp_path / 'ppo_aws.zip'}", episodes=2, seed=0, expert=None, progress=False)
    assert len(res["records"]) == 2 and res["counts"]["success_rate"][1] == 2
    # And the other way round: the memdrive expert through SB3's evaluate_policy.
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: Monitor(ev.make_env(env_id))])
    pred = PolicyPredictor.for_vec_env(venv, "expert")
    rewards, lengths = evaluate_policy(pred, venv, n_eval_episodes=2, return_episode_rewards=True)
    assert len(rewards) == 2 and all(n > 0 for n in lengths)


def test_memdrive_extractor_shapes_and_row_order() -> None:
    import torch

    from compact_agent.runners.sb3 import MemDriveExtractor

    space = gym.make(FAKE_ID).observation_space
    ext = MemDriveExtractor(space, features_dim=24)
    torch.manual_seed(0)
    obs = {k: torch.rand(3, *v.shape) for k, v in space.spaces.items()}
    obs["objects"][..., 0] = torch.tensor([1.0, 1.0, 1.0, 0, 0, 0, 0, 0])
    out = ext(obs)
    assert out.shape == (3, 24)
    shuffled = dict(obs, objects=obs["objects"][:, [2, 0, 1, 3, 4, 5, 6, 7]])
    assert torch.allclose(ext(shuffled), out, atol=1e-6)  # object rows are a set
    junk = obs["objects"].clone()
    junk[:, 3:, 1:] = 99.0  # absent rows carry no information
    assert torch.allclose(ext(dict(obs, objects=junk)), out, atol=1e-6)
    with pytest.raises(ValueError, match="MemDriveExtractor"):
        MemDriveExtractor(gym.spaces.Dict({"ego": gym.spaces.Box(0, 1, (6,))}))


def test_memdrive_extractor_trains_with_ppo(tmp_path: Path) -> None:
    from stable_baselines3 import PPO

    from compact_agent.runners.sb3 import MemDriveExtractor

    kwargs = {"features_extractor_class": MemDriveExtractor, "features_extractor_kwargs": {"features_dim": 32}}
    model = PPO("MultiInputPolicy", gym.make(FAKE_ID), n_steps=32, batch_size=32, n_epochs=1, policy_kwargs=kwargs)
    model.learn(32)
    model.save(tmp_path / "ext.zip")
    res = ev.evaluate(FAKE_ID, f"sb3:{tmp_path / 'ext.zip'}", episodes=1, seed=0, expert=None, progress=False)
    assert res["records"][0]["steps"] > 0


def test_sb3_path_without_zip_suffix_as_sb3_load_accepts(saved_models: dict[str, Path]) -> None:
    bare = str(saved_models["DQN"])[: -len(".zip")]
    res = ev.evaluate(FAKE_ID, f"sb3:{bare}", episodes=1, seed=0, expert=None, progress=False)
    assert res["records"][0]["steps"] >= 1


def test_sb3_policy_without_sb3_installed_names_the_extra(saved_models: dict[str, Path],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    import sys

    for mod in [m for m in sys.modules if m.split(".")[0] == "stable_baselines3"]:
        monkeypatch.setitem(sys.modules, mod, None)  # what a missing package looks like to import
    monkeypatch.delitem(sys.modules, "compact_agent.runners.sb3")
    with pytest.raises(ValueError, match=r"compact-agent\[sb3\]") as info:
        ev.resolve_policy(f"sb3:{saved_models['PPO']}", gym.make(FAKE_ID))
    assert "\n" not in str(info.value)
