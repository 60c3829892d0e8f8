"""memdrive API: registration, spaces, info keys, env checkers, determinism, config validation."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import warnings

import gymnasium as gym
import memdrive
import numpy as np
import pytest

EXPECTED_INFO = {"time", "ego_speed", "line_offset", "stop_required", "right_of_way", "crashed", "violation",
                 "arrived", "background_crash", "seed", "ego_x", "ego_y", "ego_heading", "scenario"}


def test_registration_is_idempotent_and_exports() -> None:
    memdrive.register_envs()
    memdrive.register_envs()
    for env_id in memdrive.ENV_IDS:
        assert env_id in gym.registry
    assert memdrive.ENV_IDS == ("memdrive/AllWayStop-v0", "memdrive/OccludedCrossing-v0",
                                "memdrive/UnprotectedLeft-v0")
    assert memdrive.ACCEL_BINS == (-6.0, -3.0, -1.5, 0.0, 1.0, 2.0, 3.0)


def test_memdrive_does_not_import_torch() -> None:
    code = "import sys, memdrive, gymnasium as g; e = g.make(memdrive.ENV_IDS[0]); e.reset(seed=0); " \
           "print('torch' in sys.modules, 'compact_agent' in sys.modules, 'pandas' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[:2] == ["False", "False"]


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_spaces_and_info_keys(env_id: str) -> None:
    env = gym.make(env_id)
    space = env.observation_space
    assert space["ego"].shape == (6,)
    assert space["objects"].shape == (8, 7)
    assert space["grid"].shape == (2, 32, 32)
    assert env.action_space == gym.spaces.Discrete(7)
    obs, info = env.reset(seed=3)
    assert set(info) == EXPECTED_INFO
    assert info["seed"] == 3 and info["scenario"] == env_id.split("/")[1].removesuffix("-v0")
    for _ in range(5):
        obs, r, term, trunc, info = env.step(3)
        assert space.contains(obs)
        assert set(info) == EXPECTED_INFO
        assert isinstance(r, float)
    assert info["time"] == pytest.approx(5 * 0.25)


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS_V2)
def test_v2_objects_add_their_velocity_and_keep_the_v0_columns(env_id: str) -> None:
    """-v2: the same episode as -v0 (same seed, same actions), each object row adding [vx, vy] in the ego frame:
    along the object's heading (the cos/sin columns), with the speed of a vehicle of the scene."""
    v0, v2 = gym.make(env_id.replace("-v2", "-v0")), gym.make(env_id)
    assert v2.observation_space["objects"].shape == (8, 9)
    assert v2.unwrapped.config["observation_version"] == 1 and v2.unwrapped.config["reward_version"] == 1
    moving = 0
    for seed in (5, 6, 7, 8):  # some episodes show no moving vehicle before they end
        a, _ = v0.reset(seed=seed)
        b, _ = v2.reset(seed=seed)
        for t in range(200):
            assert v2.observation_space.contains(b)
            np.testing.assert_array_equal(a["objects"], b["objects"][:, :7])
            np.testing.assert_array_equal(a["grid"], b["grid"])
            rows = b["objects"][b["objects"][:, 0] > 0]
            speeds = {round(float(v.v), 3) for v in v2.unwrapped.vehicles[1:]}
            for row in rows:
                vx, vy = row[7:9]
                assert abs(vx * row[4] - vy * row[3]) < 1e-4  # parallel to the heading
                assert vx * row[3] + vy * row[4] >= -1e-4  # not backwards
                assert round(float(np.hypot(vx, vy)), 3) in {round(s, 3) for s in speeds} or np.hypot(vx, vy) < 1e-3
                moving += bool(np.hypot(vx, vy) > 0.5)
            a, _, term_a, trunc_a, _ = v0.step(t % 3 + 2)
            b, _, term_b, trunc_b, _ = v2.step(t % 3 + 2)
            assert (term_a, trunc_a) == (term_b, trunc_b)
            if term_a or trunc_a:
                break
    assert moving > 0


def test_make_policy_names() -> None:
    env = gym.make(memdrive.ENV_IDS[0])
    for name in memdrive.POLICY_NAMES:
        pol = memdrive.make_policy(name, env)
        obs, _ = env.reset(seed=0)
        pol.reset()
        assert env.action_space.contains(pol.act(obs))
    with pytest.raises(ValueError, match="expert.*rule-history.*rule-memoryless.*random"):
        memdrive.make_policy("greedy", env)


def test_continuous_action_option() -> None:
    env = gym.make(memdrive.ENV_IDS[1], action_type="continuous")
    assert env.action_space.shape == (1,)
    assert float(env.action_space.low[0]) == -6.0 and float(env.action_space.high[0]) == 3.0
    obs, _ = env.reset(seed=1)
    pol = memdrive.make_policy("expert", env)
    pol.reset()
    v0 = obs["ego"][0]
    for _ in range(4):
        obs, *_ = env.step(np.array([-3.0], np.float32))
    assert obs["ego"][0] == pytest.approx(max(v0 - 3.0, 0.0), abs=0.05)
    assert env.action_space.contains(pol.act(obs))


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_gymnasium_check_env(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # the checker's complaints are warnings: make them fail
        check_env(gym.make(env_id, render_mode="rgb_array").unwrapped)


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_sb3_check_env(env_id: str) -> None:
    from stable_baselines3.common.env_checker import check_env

    check_env(gym.make(env_id), warn=False)


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_torchrl_check_env_specs(env_id: str) -> None:
    from torchrl.envs import GymEnv
    from torchrl.envs.utils import check_env_specs

    check_env_specs(GymEnv(env_id), seed=0)


def _rollout_digest(env_id: str, seed: int, steps: int = 40) -> str:
    env = gym.make(env_id)
    pol = memdrive.make_policy("rule-history", env)
    obs, info = env.reset(seed=seed)
    pol.reset()
    h = hashlib.sha256()
    for _ in range(steps):
        for k in sorted(obs):
            h.update(np.ascontiguousarray(obs[k]).tobytes())
        h.update(json.dumps(info, sort_keys=True).encode())
        obs, _, term, trunc, info = env.step(pol.act(obs))
        if term or trunc:
            break
    return h.hexdigest()


def test_same_seed_same_episode_within_and_across_processes() -> None:
    for env_id in memdrive.ENV_IDS:
        a = _rollout_digest(env_id, 17)
        assert a == _rollout_digest(env_id, 17)
        assert a != _rollout_digest(env_id, 18)
    code = ("import sys; sys.path.insert(0, 'tests'); from test_memdrive_api import _rollout_digest; "
            "import memdrive; print(' '.join(_rollout_digest(e, 17) for e in memdrive.ENV_IDS))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == [_rollout_digest(e, 17) for e in memdrive.ENV_IDS]


def test_reset_without_seed_reports_a_replayable_seed() -> None:
    env = gym.make(memdrive.ENV_IDS[2])
    env.reset(seed=5)
    obs, info = env.reset()
    obs2, info2 = gym.make(memdrive.ENV_IDS[2]).reset(seed=info["seed"])
    assert all(np.array_equal(obs[k], obs2[k]) for k in obs)


@pytest.mark.parametrize("env_id,kwargs,match", [
    ("memdrive/AllWayStop-v0", {"n_vehicle": 2}, "unexpected keyword argument 'n_vehicle': unknown config key.*allowed keys"),
    ("memdrive/AllWayStop-v0", {"n_vehicles_max": -1}, r"n_vehicles_max=-1 out of range.*\[0, 4\]"),
    ("memdrive/AllWayStop-v0", {"n_vehicles_min": 3, "n_vehicles_max": 2}, "n_vehicles_min=3 must be <="),
    ("memdrive/UnprotectedLeft-v0", {"yield_prob": 1.5}, r"yield_prob=1.5 out of range.*\[0.0, 1.0\]"),
    ("memdrive/UnprotectedLeft-v0", {"n_oncoming_min": 1.5}, "n_oncoming_min=1.5.*integer"),
    ("memdrive/OccludedCrossing-v0", {"occluders": [(-20, -3, -10, 0)]}, r"occluders\[0\].*overlaps the road"),
    ("memdrive/OccludedCrossing-v0", {"occluders": [(1, 2, 3)]}, r"occluders\[0\].*x0 < x1"),
    ("memdrive/OccludedCrossing-v0", {"simulation_frequency": 10}, "multiple of policy_frequency"),
    ("memdrive/OccludedCrossing-v0", {"action_type": "steer"}, "action_type='steer'"),
    ("memdrive/OccludedCrossing-v0", {"time_limit": 0}, r"time_limit=0 out of range"),
])
def test_invalid_config_raises(env_id: str, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make(env_id, **kwargs)


def test_custom_occluders_accepted() -> None:
    env = gym.make("memdrive/OccludedCrossing-v0", occluders=[(-40, -10, -9, -5)])
    env.reset(seed=0)
    assert np.allclose(env.unwrapped.occluder_rects, [[-40, -10, -9, -5]])


def test_bad_action_raises() -> None:
    env = gym.make(memdrive.ENV_IDS[0]).unwrapped
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action 7"):
        env.step(7)


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_scenario_params_describe_the_drawn_episode(env_id: str) -> None:
    env = gym.make(env_id)
    with pytest.raises(RuntimeError, match="before reset"):
        env.unwrapped.scenario_params()
    env.reset(seed=7)
    p = env.unwrapped.scenario_params()
    assert json.loads(json.dumps(p)) == p  # plain JSON
    assert p["episode_seed"] == 7 and len(p["vehicles"]) == len(env.unwrapped.vehicles)
    assert p["vehicles"][0]["kind"] == "ego"
    env.step(env.action_space.sample())
    assert env.unwrapped.scenario_params() == p  # the spawn, not the current state
    env.reset(seed=8)
    assert env.unwrapped.scenario_params() != p
    env.reset(seed=7)
    assert env.unwrapped.scenario_params() == p
    if env_id == "memdrive/OccludedCrossing-v0":
        assert p["hidden_episode"] == env.unwrapped.hidden_episode
        assert p["case"] in ("hidden", "control", "none") and (p["case"] != "hidden" or p["hidden_episode"])
        assert len(p["occluders"]) == 2
    if env_id == "memdrive/UnprotectedLeft-v0":
        assert {v["behaviour"] for v in p["vehicles"][1:]} & {"yield", "keep"}
