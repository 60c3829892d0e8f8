"""Conformance of every memdrive env and option with gymnasium, SB3 and torchrl checkers and wrappers.

tests/test_memdrive_api.py already runs the three checkers on the default (discrete) option; this file adds
the continuous action option, gymnasium's passive checker (the wrapper `gym.make` installs) with warnings as
errors, and the common gymnasium wrappers.
"""

from __future__ import annotations

import warnings

import gymnasium as gym
import memdrive
import numpy as np
import pytest
from gymnasium.wrappers import FrameStackObservation, RecordEpisodeStatistics, TimeLimit

OPTIONS = [{}, {"action_type": "continuous"}]
CASES = [(e, o) for e in memdrive.ENV_IDS for o in OPTIONS]
IDS = [f"{e.split('/')[1]}-{o.get('action_type', 'discrete')}" for e, o in CASES]


@pytest.mark.parametrize(("env_id", "opts"), CASES, ids=IDS)
def test_passive_checker_raises_no_warning(env_id: str, opts: dict) -> None:
    from gymnasium.wrappers import PassiveEnvChecker

    base = gym.make(env_id, disable_env_checker=True, **opts).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any passive-checker complaint fails the test
        env = PassiveEnvChecker(base)
        obs, info = env.reset(seed=0)
        assert env.observation_space.contains(obs)
        for _ in range(5):
            obs, r, term, trunc, info = env.step(env.action_space.sample())
            assert env.observation_space.contains(obs)
            assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
            if term or trunc:
                break


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_gymnasium_and_sb3_check_env_continuous(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    gym_check_env(gym.make(env_id, action_type="continuous").unwrapped, skip_render_check=True)
    # warn=False: SB3's advisory warnings (float32 grid "image", asymmetric Box) follow docs/contracts.md.
    sb3_check_env(gym.make(env_id, action_type="continuous"), warn=False)


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_torchrl_check_env_specs_continuous(env_id: str) -> None:
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    env = GymEnv(env_id, action_type="continuous")
    assert tuple(env.action_spec.shape) == (1,)
    check_env_specs(env, seed=0)


def test_render_check_rgb_array() -> None:
    from gymnasium.utils.env_checker import check_env as gym_check_env

    env = gym.make(memdrive.ENV_IDS[1], render_mode="rgb_array").unwrapped
    gym_check_env(env)  # includes the render checks skipped elsewhere
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3


@pytest.mark.parametrize(("env_id", "opts"), CASES, ids=IDS)
def test_common_wrappers(env_id: str, opts: dict) -> None:
    env = RecordEpisodeStatistics(FrameStackObservation(TimeLimit(gym.make(env_id, **opts), max_episode_steps=6),
                                                        stack_size=3))
    obs, _ = env.reset(seed=2)
    base = gym.make(env_id, **opts).observation_space
    for k, space in base.spaces.items():
        assert obs[k].shape == (3, *space.shape) and obs[k].dtype == space.dtype
    steps, ret = 0, 0.0
    while True:
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        ret += float(r)
        assert env.observation_space.contains(obs)
        if term or trunc:
            break
    assert steps <= 6 and (trunc or term)
    assert info["episode"]["l"] == steps
    assert float(info["episode"]["r"]) == pytest.approx(ret, abs=1e-5)
    # The newest stacked frame is what an unwrapped env gives on the same seed and actions.
    env.reset(seed=4)
    plain = gym.make(env_id, **opts)
    p_obs, _ = plain.reset(seed=4)
    a = plain.action_space.sample()
    s_obs, *_ = env.step(a)
    p_obs, *_ = plain.step(a)
    for k in p_obs:
        np.testing.assert_array_equal(s_obs[k][-1], p_obs[k])


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_make_max_episode_steps_truncates(env_id: str) -> None:
    env = gym.make(env_id, max_episode_steps=3)
    env.reset(seed=0)
    flags = [env.step(3)[2:4] for _ in range(3)]
    assert flags[:2] == [(False, False)] * 2 and flags[2] == (False, True)


def test_vector_env_sync() -> None:
    envs = gym.vector.SyncVectorEnv([lambda e=e: gym.make(e) for e in memdrive.ENV_IDS])
    obs, infos = envs.reset(seed=[0, 1, 2])
    assert obs["grid"].shape == (3, 2, 32, 32)
    for _ in range(3):
        obs, r, term, trunc, infos = envs.step(envs.action_space.sample())
        assert r.shape == (3,) and np.isfinite(r).all()
    envs.close()
