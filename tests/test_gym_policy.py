"""`compact_agent.load_policy`: a gym loop, SB3's predict/evaluate_policy, torch threads, and the refusal of a
policy trained for another scenario or observation layout (in one line, also through `compact-agent eval`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive  # noqa: F401  (registers the ids)
import numpy as np
import pytest
import torch

import compact_agent as ca
from compact_agent.cli import main as cli_main
from compact_agent.runners.rollout import resolve_policy

OC = "pretrained:oc-compact-s0"  # trained on memdrive/OccludedCrossing-v0


@pytest.fixture()
def restore_threads() -> Any:
    n = torch.get_num_threads()
    yield
    torch.set_num_threads(n)


def _episode(env: gym.Env, policy: Any, seed: int, steps: int) -> list[int]:
    obs, _ = env.reset(seed=seed)
    policy.reset()
    actions = []
    for _ in range(steps):
        a = policy.act(obs)
        actions.append(int(a))
        obs, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            break
    return actions


def test_load_policy_drives_a_gym_loop_on_one_torch_thread(restore_threads: Any) -> None:
    torch.set_num_threads(2)
    env = gym.make("memdrive/OccludedCrossing-v0")
    policy = ca.load_policy(OC, env)
    assert torch.get_num_threads() == 1  # the fast path is the default
    actions = _episode(env, policy, seed=7, steps=12)
    assert all(env.action_space.contains(a) for a in actions)
    # The same decisions as the Stepper that `load_stepper` now builds from the name.
    assert _episode(env, ca.load_stepper(OC, env), seed=7, steps=12) == actions
    torch.set_num_threads(2)
    ca.load_policy(OC, env, threads=None)
    assert torch.get_num_threads() == 2
    with pytest.raises(ValueError, match="threads=0"):
        ca.load_policy(OC, env, threads=0)


@pytest.mark.parametrize("load", [lambda **kw: ca.load_stepper(OC, **kw),
                                  lambda **kw: ca.load_pretrained(OC.removeprefix("pretrained:"), **kw)],
                         ids=["load_stepper", "load_pretrained"])
def test_the_other_loaders_take_the_one_thread_fast_path_too(restore_threads: Any, load: Any) -> None:
    torch.set_num_threads(2)
    load()
    assert torch.get_num_threads() == 1
    torch.set_num_threads(2)
    load(threads=None)
    assert torch.get_num_threads() == 2
    with pytest.raises(ValueError, match="threads=True"):
        load(threads=True)


def test_predict_on_a_dummy_vec_env_matches_independent_episodes() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    env_id, seed = "memdrive/OccludedCrossing-v1", 11
    venv = DummyVecEnv([lambda: Monitor(gym.make(env_id))] * 2)
    venv.seed(seed)  # sub-env i resets with seed + i
    policy = ca.load_policy(OC, venv)
    rewards, lengths = evaluate_policy(policy, venv, n_eval_episodes=2, return_episode_rewards=True)
    ref = []
    for i in range(2):
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed + i)
        one = ca.load_policy(OC, env)
        one.reset()
        total, n, done = 0.0, 0, False
        while not done:
            obs, r, terminated, truncated, _ = env.step(one.act(obs))
            total, n, done = total + float(r), n + 1, terminated or truncated
        ref.append((round(total, 6), n))
    assert sorted((round(r, 6), n) for r, n in zip(rewards, lengths, strict=True)) == sorted(ref)
    # A single observation gives a single action; `state` counts each row's steps.
    single = gym.make(env_id)
    obs, _ = single.reset(seed=0)
    action, state = ca.load_policy(OC, single).predict(obs)
    assert np.shape(action) == () and state[0].tolist() == [1]


def test_privileged_policies_take_one_env_per_row() -> None:
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: gym.make("memdrive/AllWayStop-v0")] * 2)
    mean, _ = evaluate_policy(ca.load_policy("expert", venv), venv, n_eval_episodes=2)
    assert mean > 0  # the expert arrives
    obs = venv.reset()
    with pytest.raises(ValueError, match="pass the DummyVecEnv"):
        ca.load_policy("expert", venv.envs[0]).predict(obs)


def test_another_scenario_or_layout_is_refused_in_one_line() -> None:
    cases = [("memdrive/AllWayStop-v0", "was trained on OccludedCrossing .*the env memdrive/AllWayStop-v0 is AllWayStop"),
             ("memdrive/OccludedCrossing-v2", "objects rows have 9 features in the env, the policy was trained on 7")]
    for env_id, match in cases:
        with pytest.raises(ValueError, match=match) as err:
            ca.load_policy(OC, gym.make(env_id))
        assert "\n" not in str(err.value)
    ca.load_policy(OC, gym.make("memdrive/OccludedCrossing-v1"))  # -v1 changes only the reward
    ca.load_policy(OC, gym.make("memdrive/AllWayStop-v0"), check_scenario=False)  # same layout: allowed on request
    with pytest.raises(ValueError, match="objects rows have 9"):
        ca.load_stepper(OC, gym.make("memdrive/OccludedCrossing-v2"))


def test_eval_of_a_policy_on_another_scenario_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["eval", "--env", "memdrive/AllWayStop-v0", "--policy", OC, "--episodes", "1",
                     "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "trained on OccludedCrossing" in err and "AllWayStop" in err


def test_a_run_checkpoint_records_its_scenario(tmp_path: Path, tiny_config: Any) -> None:
    """A training checkpoint's metadata.json names its envs: name resolution checks them."""
    env = gym.make("memdrive/AllWayStop-v0")
    ck = ca.save(ca.make_actor(env, config=tiny_config()), tmp_path / "ck")
    (ck / "metadata.json").write_text(json.dumps({"env": ["memdrive/AllWayStop-v1"]}))
    resolve_policy(f"checkpoint:{ck}", gym.make("memdrive/AllWayStop-v0"))  # -v0 and -v1: one scenario
    with pytest.raises(ValueError, match=r"trained on AllWayStop \(memdrive/AllWayStop-v1\)"):
        resolve_policy(f"checkpoint:{ck}", gym.make("memdrive/UnprotectedLeft-v0"))
    (ck / "metadata.json").unlink()  # a hand-saved checkpoint records no scenario: only its layout is checked
    resolve_policy(f"checkpoint:{ck}", gym.make("memdrive/UnprotectedLeft-v0"))


def test_training_checkpoints_always_carry_checksums(tmp_path: Path, tiny_config: Any) -> None:
    from compact_agent.train.checkpoint import save_checkpoint

    actor = ca.make_actor(gym.make("memdrive/AllWayStop-v0"), config=tiny_config())
    ck = save_checkpoint(tmp_path / "run", "bc", actor, {"phase": "bc", "env": ["memdrive/AllWayStop-v0"]},
                         np_rng=np.random.default_rng(0))
    assert set(json.loads((ck / "checksums.json").read_text())) == {"config.json", "model.safetensors"}
    ca.load_policy(f"checkpoint:{tmp_path / 'run'}", gym.make("memdrive/AllWayStop-v0"))  # a run dir: its latest


def test_running_a_checkpoint_inside_the_package_leaves_torch_threads_alone(restore_threads: Any) -> None:
    """Only the public loaders choose threads: evaluation, training init and the ladder keep the recipe's."""
    from compact_agent.runners.rollout import resolve_policy

    torch.set_num_threads(2)
    resolve_policy(OC, gym.make("memdrive/OccludedCrossing-v0"))
    assert torch.get_num_threads() == 2
