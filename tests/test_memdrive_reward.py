"""Reward versions: each term fires when and only when its event happens, the `reward` config is validated,
-v0 keeps its published reward bit for bit, -v1 prices violations above any time they save."""

from __future__ import annotations

import itertools

import gymnasium as gym
import memdrive
import pytest
from memdrive.config import LATE_AFTER_S, REWARD_TERMS, REWARDS, step_reward
from memdrive.scenario import STOP_ZONE, V_STOP

EVENTS = ("new_violation", "new_roll_through", "crashed", "arrived", "waiting", "timed_out", "new_late")
TERM_OF = {"new_violation": "violation", "new_roll_through": "roll_through", "crashed": "collision",
           "arrived": "arrive", "waiting": "wait", "timed_out": "timeout", "new_late": "late"}


@pytest.mark.parametrize("version", [0, 1])
def test_each_term_is_added_exactly_when_its_event_happens(version: int) -> None:
    terms = {t: float(2 ** i) for i, t in enumerate(REWARD_TERMS)}  # distinct powers: sums identify terms
    for flags in itertools.product([False, True], repeat=len(EVENTS)):
        events = dict(zip(EVENTS, flags, strict=True))
        expected = terms["time"] + sum(terms[TERM_OF[e]] for e, on in events.items() if on)
        assert step_reward(terms, **events) == expected, events
    assert set(REWARDS[version]) == set(REWARD_TERMS)


def _episode(env_id: str, action: int, seed: int, **kwargs: object) -> list[tuple[float, dict, bool]]:
    env = gym.make(env_id, **kwargs)
    env.reset(seed=seed)
    out, done = [], False
    while not done:
        was_roll = env.unwrapped.roll_through
        _, r, term, trunc, info = env.step(action)
        out.append((r, info, env.unwrapped.roll_through and not was_roll, trunc))
        done = term or trunc
    return out


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS_V1)
@pytest.mark.parametrize("action", [6, 3, 0])  # floor it / hold speed / brake to a standstill (times out)
def test_v1_rewards_equal_the_terms_of_the_events_in_the_infos(env_id: str, action: int) -> None:
    terms = {**REWARDS[1], "late": -0.7}
    steps = _episode(env_id, action, seed=31, time_limit=20.0, reward={"late": -0.7})
    prev_violation, run, late = False, 0, False
    for r, info, new_roll, trunc in steps:
        waiting = info["right_of_way"] and info["ego_speed"] < V_STOP and info["line_offset"] < STOP_ZONE[1]
        run = run + 1 if waiting else 0
        new_late = not late and run * 0.25 > LATE_AFTER_S  # 4 Hz decisions
        late = late or new_late
        expected = step_reward(terms, new_violation=info["violation"] and not prev_violation,
                               new_roll_through=new_roll, crashed=info["crashed"], arrived=info["arrived"],
                               waiting=waiting, timed_out=trunc, new_late=new_late)
        assert r == pytest.approx(expected), info
        prev_violation = info["violation"]


def _waits_then_goes(env_id: str, seed: int, extra_wait_steps: int) -> tuple[list[float], list[bool]]:
    """Expert until it has the right of way standing at the line, then stand `extra_wait_steps` more, then expert."""
    from memdrive.experts import ExpertPolicy

    env = gym.make(env_id, reward={k: 0.0 for k in REWARD_TERMS} | {"late": -1.0})
    expert = ExpertPolicy(env)
    obs, _ = env.reset(seed=seed)
    expert.reset()
    rewards, waiting_flags, held, done = [], [], 0, False
    while not done:
        u = env.unwrapped
        stood = u.right_of_way and u.ego.v < V_STOP and u.ego_line_offset() < STOP_ZONE[1]
        action = expert.act(obs)
        if stood and held < extra_wait_steps:
            action, held = 0, held + 1  # full brake: keep standing
        obs, r, term, trunc, _ = env.step(action)
        rewards.append(r)
        waiting_flags.append(stood)
        done = term or trunc
    return rewards, waiting_flags


@pytest.mark.parametrize("env_id", ["memdrive/AllWayStop-v1", "memdrive/OccludedCrossing-v1"])
def test_late_fires_once_when_and_only_when_the_wait_outlasts_the_go_tolerance(env_id: str) -> None:
    steps_tol = int(LATE_AFTER_S * 4)  # 8 decisions at 4 Hz
    for seed in range(40, 80):  # an episode where the expert stops at the line and then has the right of way
        on_time, _ = _waits_then_goes(env_id, seed, 0)
        if sum(on_time) == 0.0:
            slow, flags = _waits_then_goes(env_id, seed, steps_tol + 4)
            if sum(slow) != 0.0:
                break
    else:
        pytest.fail(f"{env_id}: no seed in 40-79 where standing {steps_tol + 4} steps at the line fires late")
    assert slow.count(-1.0) == 1 and sum(slow) == -1.0  # once, however long the wait lasts after that
    assert all(r == 0.0 for r in on_time)
    edge, _ = _waits_then_goes(env_id, seed, steps_tol - 2)  # leaves within the tolerance: never charged
    assert sum(edge) == 0.0


def test_v0_is_unchanged() -> None:
    """Returns of the -v0 ids recorded before reward versions existed (expert and rule-memoryless, seeds 4242+)."""
    from compact_agent.runners.evaluate import evaluate

    published = {
        "memdrive/AllWayStop-v0": ([0.48, 0.55, 0.57], [0.46, 0.55, 0.57]),
        "memdrive/OccludedCrossing-v0": ([0.3, 0.52, 0.53], [-0.0, 0.52, 0.53]),
        "memdrive/UnprotectedLeft-v0": ([0.7, 0.71, 0.46], [-1.2, -1.2, 0.46]),
    }
    for env_id, (expert, memoryless) in published.items():
        for policy, want in (("expert", expert), ("rule-memoryless", memoryless)):
            res = evaluate(env_id, policy, episodes=3, seed=4242, expert=None, progress=False)
            assert [round(r["return"], 10) for r in res["records"]] == want, (env_id, policy)
    assert gym.make("memdrive/OccludedCrossing-v0").unwrapped.reward_terms == REWARDS[0]


def test_reward_config_overrides_and_validation() -> None:
    env = gym.make("memdrive/OccludedCrossing-v1", reward={"violation": -5})
    assert env.unwrapped.reward_terms == {**REWARDS[1], "violation": -5.0}
    assert gym.make("memdrive/OccludedCrossing-v0", reward_version=1).unwrapped.reward_terms == REWARDS[1]
    assert REWARDS[0]["late"] == REWARDS[1]["late"] == 0.0  # off unless asked for: -v0 and -v1 stay as published
    for bad, match in (({"speed": 1.0}, "unknown reward term"), ({"time": float("nan")}, "finite number"),
                       ({"time": True}, "finite number"), ([("time", 1.0)], "expected a dict")):
        with pytest.raises(ValueError, match=match):
            gym.make("memdrive/OccludedCrossing-v1", reward=bad)


def test_v1_margins_violation_costs_more_than_the_time_it_can_save() -> None:
    t = REWARDS[1]
    for env_id in memdrive.ENV_IDS_V1:
        cfg = gym.make(env_id).unwrapped.config
        whole_episode_time_cost = -t["time"] * cfg["time_limit"] * cfg["policy_frequency"]
        assert -t["violation"] > whole_episode_time_cost, env_id
    assert t["collision"] < t["violation"] < 0 < t["arrive"] and t["timeout"] < 0 and t["wait"] < 0


def test_bench_reward_table_and_ranking(capsys: pytest.CaptureFixture) -> None:
    from compact_agent.cli import main as cli_main
    from compact_agent.experiments.reward import rank_agreement, run_reward_bench

    rows = {"a": {"success": 0.9, "return": 0.1}, "b": {"success": 0.5, "return": 0.4},
            "c": {"success": 0.5, "return": -1.0}}
    assert rank_agreement(rows) == ["a > b on success but not on return"]
    res = run_reward_bench(2, 900_000, [1])
    assert set(res) == set(memdrive.ENV_IDS_V1)
    assert {"expert", "always +3 m/s2"} <= set(res["memdrive/OccludedCrossing-v1"]["rows"])
    assert cli_main(["bench", "reward", "--episodes", "1", "--versions", "1"]) == 0
    assert "memdrive/UnprotectedLeft-v1" in capsys.readouterr().out
