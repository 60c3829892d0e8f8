"""memdrive long-horizon tier: registration, checkers, determinism, config, the memory event and the gap."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import warnings
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest
from memdrive.experts import RuleHistoryPolicy
from memdrive.long_tier import DECISION_AFTER_RELEASE_S

OC, AWS, UL = "memdrive/OccludedCrossingLong-v0", "memdrive/AllWayStopLong-v0", "memdrive/UnprotectedLeftLong-v0"


def _run(env: gym.Env, policy: Any, seed: int) -> dict[str, Any]:
    """One episode; returns the final info and, at the decision step, the memory facts the tests check."""
    u = env.unwrapped
    obs, info = env.reset(seed=seed)
    policy.reset()
    decision: dict[str, Any] | None = None
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(policy.act(obs))
        done = term or trunc
        # The decision: OccludedCrossingLong at the ego's stop at its line, AllWayStopLong when the box clears,
        # UnprotectedLeftLong as the ego nears its hold line after the held car's release.
        at_decision = {"OccludedCrossingLong": u.ego_t_stop is not None, "AllWayStopLong": u.t >= u.hold_until,
                       "UnprotectedLeftLong": u.t >= getattr(u, "hold_until", 0.0) + DECISION_AFTER_RELEASE_S
                       }[u.SCENARIO]
        if decision is None and at_decision:
            hidden = u.decisive is not None and not bool(u._last_visible[u.decisive]) if u.SCENARIO != \
                "AllWayStopLong" else None
            decision = {"t": info["time"], "event": info["memory_event_time"], "hidden": hidden}
    success = info["arrived"] and not info["crashed"] and not info["violation"]
    return {"info": info, "success": bool(success), "case": u.case, "decision": decision}


def _rate(env_id: str, policy: str, seeds: range, **kwargs: Any) -> tuple[float, list[dict[str, Any]]]:
    env = gym.make(env_id, **kwargs)
    pol = memdrive.make_policy(policy, env)
    runs = [_run(env, pol, s) for s in seeds]
    return float(np.mean([r["success"] for r in runs])), runs


def test_long_ids_are_registered_and_exported() -> None:
    memdrive.register_envs()
    assert memdrive.ENV_IDS_LONG == (AWS, OC, UL)
    for env_id in memdrive.ENV_IDS_LONG:
        assert env_id in gym.registry and env_id in memdrive.ALL_ENV_IDS
    assert not set(memdrive.ENV_IDS_LONG) & set(memdrive.ENV_IDS)  # the short tier's lists are unchanged


@pytest.mark.parametrize("env_id", [OC, AWS, UL])
def test_spaces_info_and_gymnasium_checker(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id)
    assert env.observation_space["objects"].shape == (8, 7) and env.action_space == gym.spaces.Discrete(7)
    obs, info = env.reset(seed=4)
    assert set(info) == set(memdrive.INFO_KEYS) | {"memory_event_time"}
    assert info["scenario"] == env_id.split("/")[1].removesuffix("-v0")
    for _ in range(8):
        obs, r, *_, info = env.step(3)
        assert env.observation_space.contains(obs) and isinstance(info["memory_event_time"], float)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        check_env(gym.make(env_id, render_mode="rgb_array").unwrapped)


def _digest(env_id: str, seed: int, steps: int = 120) -> str:
    env = gym.make(env_id)
    pol = memdrive.make_policy("rule-history", env)
    obs, info = env.reset(seed=seed)
    pol.reset()
    h = hashlib.sha256(json.dumps(env.unwrapped.scenario_params(), sort_keys=True).encode())
    for _ in range(steps):
        for k in sorted(obs):
            h.update(np.ascontiguousarray(obs[k]).tobytes())
        h.update(json.dumps(info, sort_keys=True).encode())
        obs, _, term, trunc, info = env.step(pol.act(obs))
        if term or trunc:
            break
    return h.hexdigest()


def test_same_seed_same_episode_within_and_across_processes() -> None:
    for env_id in (OC, AWS, UL):
        a = _digest(env_id, 21)
        assert a == _digest(env_id, 21) and a != _digest(env_id, 22)
    # Another scenario built first adds its own route first: the episode (and scenario_params) must not change.
    code = ("import sys; sys.path.insert(0, 'tests'); import gymnasium as gym; from test_memdrive_long import _digest, "
            "OC, AWS, UL; gym.make('memdrive/UnprotectedLeft-v0'); gym.make(OC); "
            "print(_digest(UL, 21), _digest(OC, 21), _digest(AWS, 21))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == [_digest(UL, 21), _digest(OC, 21), _digest(AWS, 21)]


@pytest.mark.parametrize("env_id,kwargs,match", [
    (OC, {"hold_min": 40.0, "hold_max": 30.0}, "hold_min=40.0 must be <= hold_max=30.0"),
    (OC, {"hidden_speed_max": 0.5}, r"hidden_speed_max=0.5 out of range.*\[1.0, 15.0\]"),
    (OC, {"hold_max": float("nan")}, "hold_max=nan out of range"),
    (OC, {"holdmax": 30.0}, "unexpected keyword argument 'holdmax'.*allowed keys"),
    (AWS, {"hold_min": -1.0}, r"hold_min=-1.0 out of range.*\[0.0, 120.0\]"),
    (AWS, {"hidden_prob": 0.5}, "unexpected keyword argument 'hidden_prob'"),
    (UL, {"hold_min": 50.0, "hold_max": 45.0}, "hold_min=50.0 must be <= hold_max=45.0"),
    (UL, {"oncoming_speed_min": 0.0}, r"oncoming_speed_min=0.0 out of range.*\[1.0, 15.0\]"),
    (UL, {"yield_prob": 1.5}, r"yield_prob=1.5 out of range.*\[0.0, 1.0\]"),
    (UL, {"turner_prob": 0.5}, "unexpected keyword argument 'turner_prob'"),  # the short tier's key: not here
])
def test_invalid_config_raises(env_id: str, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        gym.make(env_id, **kwargs)


def test_long_defaults_and_validated_range_warning() -> None:
    from memdrive.config import ConfigRangeWarning

    cfg = gym.make(OC).unwrapped.config
    assert cfg["time_limit"] == 80.0 and cfg["sensor_range"] == 200.0 and (cfg["hold_min"], cfg["hold_max"]) == (30, 36)
    assert gym.make(AWS).unwrapped.config["time_limit"] == 100.0
    ul = gym.make(UL).unwrapped.config
    assert (ul["time_limit"], ul["sensor_range"], ul["hold_min"], ul["hold_max"]) == (90.0, 250.0, 40.0, 46.0)
    with pytest.warns(ConfigRangeWarning, match="policy_frequency=2"):
        gym.make(UL, policy_frequency=2, simulation_frequency=12)
    with pytest.warns(ConfigRangeWarning, match="policy_frequency=1"):
        gym.make(OC, policy_frequency=1, simulation_frequency=12)


@pytest.mark.parametrize("memory", [0.0, -5.0, float("inf"), "60", True])
def test_rule_history_track_memory_is_validated(memory: Any) -> None:
    with pytest.raises(ValueError, match="track_memory_s=.*expected a finite number of seconds > 0"):
        RuleHistoryPolicy(gym.make(OC), track_memory_s=memory)


def test_rule_history_memory_defaults() -> None:
    assert RuleHistoryPolicy(gym.make(OC)).track_memory_s == 90.0
    assert RuleHistoryPolicy(gym.make(UL)).track_memory_s == 90.0
    assert RuleHistoryPolicy(gym.make("memdrive/OccludedCrossing-v0")).track_memory_s == 10.0  # short tier: as before


def test_occluded_crossing_long_memory_gap() -> None:
    """Hidden episodes: the expert and rule-history succeed, rule-memoryless fails by >= 30 points, and in
    every one the slow vehicle is hidden at the decision and was last seen >= 30 s before it."""
    seeds = range(8)
    rates = {}
    for policy in ("expert", "rule-history", "rule-memoryless"):
        rates[policy], runs = _rate(OC, policy, seeds, hidden_prob=1.0)
        for r in runs:
            assert r["case"] == "hidden"
            d = r["decision"]
            assert d is not None and d["hidden"], r
            assert d["event"] >= 0.0 and d["t"] - d["event"] >= 30.0, r
    assert rates["expert"] == 1.0 and rates["rule-history"] == 1.0
    assert rates["rule-history"] - rates["rule-memoryless"] >= 0.3, rates


def test_occluded_crossing_long_needs_more_than_ten_seconds_of_track_memory() -> None:
    env = gym.make(OC, hidden_prob=1.0)
    short = RuleHistoryPolicy(env, track_memory_s=10.0)
    assert np.mean([_run(env, short, s)["success"] for s in range(8)]) <= 0.5


def test_occluded_crossing_long_nominal_stays_easy() -> None:
    """Without the hidden vehicle (control or no slow vehicle) even the memoryless policy succeeds."""
    rate, runs = _rate(OC, "rule-memoryless", range(8), hidden_prob=0.0)
    assert rate == 1.0 and {r["case"] for r in runs} <= {"control", "none"}
    for r in runs:
        assert r["info"]["time"] >= 35.0  # still a long episode: the held car keeps the ego for 30-36 s


def test_all_way_stop_long_memory_gap() -> None:
    """Where another vehicle stopped before the ego, the order was set >= 20 s before the box clears; the
    expert and rule-history go in turn, rule-memoryless goes out of turn; where the ego was first it succeeds."""
    env = gym.make(AWS)
    later = [s for s in range(40) if (env.reset(seed=s), env.unwrapped.case)[1] == "ego_later"][:8]
    first = [s for s in range(40) if (env.reset(seed=s), env.unwrapped.case)[1] == "ego_first"][:4]
    assert len(later) == 8 and len(first) == 4
    rates = {}
    for policy in ("expert", "rule-history", "rule-memoryless"):
        rates[policy], runs = _rate(AWS, policy, later)
        for r in runs:
            d = r["decision"]
            assert d is not None and d["event"] >= 0.0 and d["t"] - d["event"] >= 20.0, r
    assert rates["expert"] == 1.0 and rates["rule-history"] == 1.0
    assert rates["rule-history"] - rates["rule-memoryless"] >= 0.3, rates
    assert _rate(AWS, "rule-memoryless", first)[0] == 1.0  # nominal: the ego's turn comes first


def test_all_way_stop_long_stalled_vehicle_holds_the_box() -> None:
    env = gym.make(AWS)
    u = env.unwrapped
    pol = memdrive.make_policy("expert", env)
    obs, info = env.reset(seed=3)
    pol.reset()
    stalled = next(k for k, v in enumerate(u.vehicles) if v.kind == "stalled")
    assert u.in_box(stalled) and u.scenario_params()["hold_until"] == pytest.approx(u.hold_until, abs=1e-3)
    while u.t < u.hold_until - 0.5:
        obs, *_, info = env.step(pol.act(obs))
        assert u.in_box(stalled) and not info["right_of_way"]  # nobody may go while the box is blocked
        assert all(not v.departed for v in u.vehicles[1:] if v.kind != "stalled")
    for _ in range(40):  # then it drives out of the box
        obs, _, term, trunc, info = env.step(pol.act(obs))
        if term or trunc or not u.in_box(stalled):
            break
    assert not u.in_box(stalled) and u.vehicles[stalled].v > 0.5


def test_unprotected_left_long_memory_gap() -> None:
    """`keep` episodes: the expert and rule-history wait for the slow oncoming car, rule-memoryless turns in
    front of it; in every one the car is hidden at the decision and was last seen >= 30 s before it."""
    rates = {}
    for policy in ("expert", "rule-history", "rule-memoryless"):
        rates[policy], runs = _rate(UL, policy, range(8), yield_prob=0.0)
        for r in runs:
            assert r["case"] == "keep"
            d = r["decision"]
            assert d is not None and d["hidden"], r
            assert d["event"] >= 0.0 and d["t"] - d["event"] >= 30.0, r
    assert rates["expert"] == 1.0 and rates["rule-history"] == 1.0
    assert rates["rule-history"] - rates["rule-memoryless"] >= 0.3, rates
    short = RuleHistoryPolicy(gym.make(UL, yield_prob=0.0), track_memory_s=10.0)
    assert np.mean([_run(short.env, short, s)["success"] for s in range(8)]) <= 0.5


def test_unprotected_left_long_nominal_stays_easy() -> None:
    """`yield` episodes (the car was seen braking to a stop up the road): even rule-memoryless succeeds, and
    the yielder stands where it stopped until the ego has turned."""
    rate, runs = _rate(UL, "rule-memoryless", range(8), yield_prob=1.0)
    assert rate == 1.0 and {r["case"] for r in runs} == {"yield"}
    for r in runs:
        assert r["info"]["time"] >= 40.0  # still a long episode: the held car keeps the ego for 40-46 s


def test_unprotected_left_long_turner_hides_the_oncoming_lane_until_the_turn() -> None:
    env = gym.make(UL, yield_prob=0.0)
    u = env.unwrapped
    pol = memdrive.make_policy("expert", env)
    obs, info = env.reset(seed=2)
    pol.reset()
    turner = next(k for k, v in enumerate(u.vehicles) if v.kind == "turner")
    assert u.scenario_params()["vehicles"][turner]["route"] == "N-left-turner-long"
    assert u._last_visible[u.decisive] and u.xy[turner][1] > u.xy[u.decisive][1] > 100.0  # both far up the road
    while not u.ego_entered:
        obs, *_, info = env.step(pol.act(obs))
    # The ego turns after the slow car has passed; the turner still waits in the box, beside the through lane.
    assert not info["violation"] and u.vehicles[u.decisive].rear > u.map.conflict(u.oncoming_route, u.ego_route_index)[1]
    assert u.vehicles[turner].v < 0.5 and u.in_box(turner)
