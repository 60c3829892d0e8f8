"""highway-env's config idioms on memdrive: `config={...}`, `Env.default_config()`, `env.configure({...})`.

The issue: `gym.make(id, config={...})` raised "unexpected keyword argument 'config'", and neither
`configure` nor `default_config()` existed. Both spellings must give the same episodes and the same errors.
"""

from __future__ import annotations

import hashlib
import importlib
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest
from memdrive.config import UnknownConfigKeyError
from memdrive.scenario import MemDriveEnv

# A non-default value of one scenario key per env, and of a common key (episode length, decisions per s).
OVERRIDES = {
    "memdrive/AllWayStop-v0": {"n_vehicles_min": 3, "time_limit": 20.0},
    "memdrive/OccludedCrossing-v0": {"hidden_prob": 1.0, "policy_frequency": 2},
    "memdrive/UnprotectedLeft-v0": {"turner_prob": 1.0, "sensor_range": 60.0},
}
GYMNASIUM_SUFFIX = " was raised from the environment creator"  # gym.make appends this to a TypeError


def _cls(env_id: str) -> type[MemDriveEnv]:
    mod, name = memdrive._ENTRY_POINTS[env_id].split(":")
    return getattr(importlib.import_module(mod), name)


def _episode_digest(env: gym.Env, seed: int, max_steps: int = 400) -> str:
    """Hash of a whole expert episode: observations, rewards, flags, infos and the drawn scenario."""
    policy = memdrive.make_policy("expert", env)
    obs, info = env.reset(seed=seed)
    policy.reset()
    h = hashlib.sha256(repr(env.unwrapped.scenario_params()).encode())
    for _ in range(max_steps):
        for k in sorted(obs):
            h.update(np.ascontiguousarray(obs[k]).tobytes())
        h.update(repr(sorted(info.items())).encode())
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
        h.update(repr((reward, terminated, truncated)).encode())
        if terminated or truncated:
            break
    return h.hexdigest()


def _message(exc: BaseException) -> str:
    return str(exc).split(GYMNASIUM_SUFFIX)[0]


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_config_dict_and_kwargs_give_the_same_episode(env_id: str) -> None:
    over = OVERRIDES[env_id]
    by_kwargs = gym.make(env_id, **over)
    by_config = gym.make(env_id, config=over)
    assert by_config.unwrapped.config == by_kwargs.unwrapped.config
    a, b = _episode_digest(by_kwargs, 11), _episode_digest(by_config, 11)
    assert a == b
    assert a != _episode_digest(gym.make(env_id), 11)  # the override changes the episode
    # Mixed: some keys each way, and a key given both ways with the same value, are one config.
    (k1, v1), (k2, v2) = over.items()
    mixed = gym.make(env_id, config={k1: v1, k2: v2}, **{k2: v2})
    assert _episode_digest(mixed, 11) == a


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_default_config_round_trips(env_id: str) -> None:
    cls = _cls(env_id)
    default = cls.default_config()
    assert default["action_type"] == "discrete" and "render_mode" not in default
    # Every key the constructor accepts (bar render_mode), with what a default env uses.
    assert set(default) == set(gym.make(env_id).unwrapped.config)
    assert cls.default_config() is not default  # a fresh dict each call: editing one changes nothing
    default["time_limit"] = 2.0
    assert cls.default_config()["time_limit"] != 2.0
    env = gym.make(env_id, config=cls.default_config())
    assert _same_config(env.unwrapped.config, gym.make(env_id).unwrapped.config)
    assert _episode_digest(env, 5) == _episode_digest(gym.make(env_id), 5)
    # As kwargs too, and the class constructor directly (highway-env's Env(config)).
    assert _episode_digest(gym.make(env_id, **cls.default_config()), 5) == _episode_digest(cls(cls.default_config()), 5)


def _same_config(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) if isinstance(a[k], np.ndarray) else a[k] == b[k]
                                        for k in a)


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_configure_takes_effect_at_the_next_reset(env_id: str) -> None:
    over = OVERRIDES[env_id]
    env = gym.make(env_id)
    base = env.unwrapped.config
    env.reset(seed=11)
    env.unwrapped.configure(over)
    # The running episode keeps its config; env.config is the config in force until reset().
    assert env.unwrapped.config == base
    env.step(0)
    assert _episode_digest(env, 11) == _episode_digest(gym.make(env_id, **over), 11)
    assert all(env.unwrapped.config[k] == v for k, v in over.items())
    # Keys not given keep their value; successive calls accumulate; configure({}) / None change nothing.
    key = next(iter(over))
    env.unwrapped.configure({})
    env.unwrapped.configure(None)
    env.unwrapped.configure({"render_size": 128})
    env.reset(seed=0)
    assert env.unwrapped.config[key] == over[key] and env.unwrapped.config["render_size"] == 128


def test_configure_rebuilds_what_the_config_defines() -> None:
    env = gym.make("memdrive/OccludedCrossing-v0")
    env.reset(seed=3)
    env.unwrapped.configure({"action_type": "continuous", "sensor_range": 50.0, "policy_frequency": 2,
                             "occluders": [(-40, -10, -9, -5)]})
    assert env.action_space == gym.spaces.Discrete(7)  # not before reset
    _, info = env.reset(seed=3)
    assert isinstance(env.action_space, gym.spaces.Box) and env.unwrapped.action_type == "continuous"
    assert env.observation_space["objects"].high[0, 1] == pytest.approx(70.0)
    assert np.allclose(env.unwrapped.occluder_rects, [[-40, -10, -9, -5]])
    _, _, _, _, info = env.step(np.array([0.0], np.float32))
    assert info["time"] == pytest.approx(0.5)  # 2 decisions per second
    # highway-env's other spelling: reset(options={"config": {...}}).
    env.reset(seed=3, options={"config": {"action_type": "discrete"}})
    assert env.action_space == gym.spaces.Discrete(7) and env.unwrapped.config["policy_frequency"] == 2


# Each bad config as kwargs; the same message must come through config= and configure().
BAD = [
    ("memdrive/AllWayStop-v0", {"n_vehicle": 2}, "unexpected keyword argument 'n_vehicle': unknown config key"),
    ("memdrive/AllWayStop-v0", {"n_vehicles_max": -1}, r"n_vehicles_max=-1 out of range.*\[0, 4\]"),
    ("memdrive/AllWayStop-v0", {"n_vehicles_min": 3, "n_vehicles_max": 2}, "n_vehicles_min=3 must be <="),
    ("memdrive/UnprotectedLeft-v0", {"yield_prob": 1.5}, r"yield_prob=1.5 out of range"),
    ("memdrive/UnprotectedLeft-v0", {"n_oncoming_min": 1.5}, "n_oncoming_min=1.5.*integer"),
    ("memdrive/UnprotectedLeft-v0", {"time_limit": float("nan")}, "time_limit=nan"),
    ("memdrive/OccludedCrossing-v0", {"occluders": [(-20, -3, -10, 0)]}, r"occluders\[0\].*overlaps the road"),
    ("memdrive/OccludedCrossing-v0", {"simulation_frequency": 10}, "multiple of policy_frequency"),
    ("memdrive/OccludedCrossing-v0", {"action_type": "steer"}, "action_type='steer'"),
    ("memdrive/OccludedCrossing-v0", {"hidden_prob": "0.5"}, "hidden_prob='0.5'"),
    ("memdrive/OccludedCrossing-v0", {"render_size": True}, "render_size=True"),
]


@pytest.mark.parametrize(("env_id", "bad", "match"), BAD, ids=[f"{e.split('/')[1]}-{next(iter(b))}" for e, b, _ in BAD])
def test_bad_config_gives_the_same_error_by_every_spelling(env_id: str, bad: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match) as by_kwargs:
        gym.make(env_id, **bad)
    with pytest.raises(ValueError, match=match) as by_config:
        gym.make(env_id, config=bad)
    env = gym.make(env_id)  # the defaults: configure() validates over the config already set
    before = env.unwrapped.config
    digest = _episode_digest(env, 4)
    with pytest.raises(ValueError, match=match) as by_configure:
        env.unwrapped.configure(bad)
    with pytest.raises(ValueError, match=match) as by_options:
        env.reset(seed=4, options={"config": bad})
    messages = {_message(e.value) for e in (by_kwargs, by_config, by_configure, by_options)}
    assert len(messages) == 1, messages
    assert type(by_kwargs.value) is type(by_config.value) is type(by_configure.value)
    # A refused update changes nothing, neither now nor at the next reset.
    assert env.unwrapped.config is before
    assert _episode_digest(env, 4) == digest


def test_unknown_key_is_also_a_type_error_by_every_spelling() -> None:
    # torchrl's GymEnv probes keyword support by catching TypeError: keep that for config= and configure().
    env = gym.make("memdrive/AllWayStop-v0")
    for call in (lambda: gym.make("memdrive/AllWayStop-v0", config={"frameskip": 2}),
                 lambda: env.unwrapped.configure({"frameskip": 2})):
        with pytest.raises(UnknownConfigKeyError) as err:
            call()
        assert isinstance(err.value, TypeError) and isinstance(err.value, ValueError)


def test_configure_validates_against_the_config_already_set() -> None:
    env = gym.make("memdrive/AllWayStop-v0", n_vehicles_min=0)
    env.unwrapped.configure({"n_vehicles_max": 0})  # fine with min 0 ...
    with pytest.raises(ValueError, match="n_vehicles_min=1 must be <= n_vehicles_max=0"):
        env.unwrapped.configure({"n_vehicles_min": 1})  # ... not with the pending max 0
    env.reset(seed=0)
    assert (env.unwrapped.config["n_vehicles_min"], env.unwrapped.config["n_vehicles_max"]) == (0, 0)
    assert len(env.unwrapped.vehicles) == 1  # the ego alone


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"config": {"time_limit": 20.0}, "time_limit": 25.0},
     r"config key 'time_limit' given twice with different values: config\['time_limit'\]=20.0 and keyword "
     r"argument time_limit=25.0"),
    ({"config": {"action_type": "continuous"}, "action_type": "discrete"}, "'action_type' given twice"),
    ({"config": {"occluders": [(-40, -10, -9, -5)]}, "occluders": [(-40, -10, -9, -6)]}, "'occluders' given twice"),
    ({"config": {"render_size": True}, "render_size": 1}, "'render_size' given twice"),
    ({"config": [("time_limit", 20.0)]}, r"config=\[\('time_limit', 20.0\)\]: expected a dict"),
    ({"config": {"render_mode": "rgb_array"}}, r"config\['render_mode'\]='rgb_array': render_mode is not a config key.*gym.make"),
])
def test_config_spelling_errors(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make("memdrive/OccludedCrossing-v0", **kwargs)


def test_same_value_both_ways_is_accepted() -> None:
    env = gym.make("memdrive/OccludedCrossing-v0", config={"time_limit": 20, "occluders": [(-40, -10, -9, -5)]},
                   time_limit=20.0, occluders=[[-40, -10, -9, -5]])
    assert env.unwrapped.config["time_limit"] == 20.0
    with pytest.raises(ValueError, match="expected a dict"):
        env.unwrapped.configure([("time_limit", 20.0)])


def test_values_outside_the_validated_ranges_warn_and_still_run() -> None:
    import warnings

    from memdrive.config import ConfigRangeWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", ConfigRangeWarning)  # defaults and validated values: no warning
        gym.make("memdrive/OccludedCrossing-v0")
        gym.make("memdrive/OccludedCrossing-v0", wall_length_max=50.0, time_limit=60.0)
    with pytest.warns(ConfigRangeWarning, match=r"wall_length_min=80.0 is outside \[10.0, 35.0\]"):
        env = gym.make("memdrive/OccludedCrossing-v0", wall_length_min=80.0, wall_length_max=90.0)
    env.reset(seed=0)  # accepted: only the reference policies' guarantee ends there
    with pytest.warns(ConfigRangeWarning, match="time_limit=10.0"):
        gym.make("memdrive/AllWayStop-v0", config={"time_limit": 10.0})
    with pytest.warns(ConfigRangeWarning, match="tie_window"):
        gym.make("memdrive/AllWayStop-v0").unwrapped.configure({"tie_window": 1.5})


def test_a_range_warning_points_at_the_users_call() -> None:
    """However deep memdrive and gymnasium call it, the warning names the user's line."""
    import warnings

    from memdrive.config import ConfigRangeWarning
    from memdrive.occluded_crossing import OccludedCrossingEnv

    bad = {"wall_length_min": 80.0, "wall_length_max": 90.0}
    for make in (lambda: gym.make("memdrive/OccludedCrossing-v0", **bad), lambda: OccludedCrossingEnv(**bad),
                 lambda: OccludedCrossingEnv.validate_config(bad)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            make()
        ours = [w for w in caught if issubclass(w.category, ConfigRangeWarning)]
        assert ours and all(w.filename == __file__ for w in ours), [(w.filename, w.lineno) for w in ours]
