"""Reward versions: each term fires when and only when its event happens, the `reward` config is validated,
-v0 keeps its published reward bit for bit, -v1 prices violations above any time they save."""

from __future__ import annotations

import itertools

import gymnasium as gym
import memdrive
import pytest
from memdrive.scenario import REWARD_TERMS, REWARDS, STOP_ZONE, V_STOP, step_reward

EVENTS = ("new_violation", "new_roll_through", "crashed", "arrived", "waiting", "timed_out")
TERM_OF = {"new_violation": "violation", "new_roll_through": "roll_through", "crashed": "collision",
           "arrived": "arrive", "waiting": "wait", "timed_out": "timeout"}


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
    terms = REWARDS[1]
    steps = _episode(env_id, action, seed=31, time_limit=20.0)
    prev_violation = False
    for r, info, new_roll, trunc in steps:
        waiting = info["right_of_way"] and info["ego_speed"] < V_STOP and info["line_offset"] < STOP_ZONE[1]
        expected = step_reward(terms, new_violation=info["violation"] and not prev_violation,
                               new_roll_through=new_roll, crashed=info["crashed"], arrived=info["arrived"],
                               waiting=waiting, timed_out=trunc)
        assert r == pytest.approx(expected), info
        prev_violation = info["violation"]


def test_v0_is_unchanged() -> None:
    """Returns of the -v0 ids recorded before reward versions existed (expert and rule-memoryless, seeds 4242+)."""
    from compact_agent.evaluate import evaluate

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
    from compact_agent.bench.reward import rank_agreement, run_reward_bench
    from compact_agent.cli import main as cli_main

    rows = {"a": {"success": 0.9, "return": 0.1}, "b": {"success": 0.5, "return": 0.4},
            "c": {"success": 0.5, "return": -1.0}}
    assert rank_agreement(rows) == ["a > b on success but not on return"]
    res = run_reward_bench(2, 900_000, [1])
    assert set(res) == set(memdrive.ENV_IDS_V1)
    assert {"expert", "always +3 m/s2"} <= set(res["memdrive/OccludedCrossing-v1"]["rows"])
    assert cli_main(["bench", "reward", "--episodes", "1", "--versions", "1"]) == 0
    assert "memdrive/UnprotectedLeft-v1" in capsys.readouterr().out
