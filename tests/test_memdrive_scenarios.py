"""memdrive scenarios: occlusion in observations, reference policies, queue rules, rendering."""

from __future__ import annotations

import gymnasium as gym
import memdrive
import numpy as np
import pytest
from memdrive import perception as P


def _episode(env_id: str, policy: str, seed: int, **kwargs: object) -> tuple[dict, gym.Env]:
    env = gym.make(env_id, **kwargs)
    pol = memdrive.make_policy(policy, env)
    obs, info = env.reset(seed=seed)
    pol.reset()
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(pol.act(obs))
        done = term or trunc
    return info, env


def _success(info: dict) -> bool:
    return info["arrived"] and not info["crashed"] and not info["violation"]


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_expert_succeeds(env_id: str, seed: int) -> None:
    info, _ = _episode(env_id, "expert", seed)
    assert _success(info), info


# Hand-picked seeds (outside the evaluation range 10000+) where the current frame is not enough.
@pytest.mark.parametrize("env_id,seed,failure", [
    ("memdrive/AllWayStop-v0", 2, "violation"),  # goes while a vehicle that stopped earlier still waits
    ("memdrive/OccludedCrossing-v0", 3, "violation"),  # the vehicle seen on the approach is hidden at the line
    ("memdrive/UnprotectedLeft-v0", 1, "timeout"),  # cannot tell a stopped yielder from a moving car
])
def test_memoryless_fails_where_history_succeeds(env_id: str, seed: int, failure: str) -> None:
    info_m, env = _episode(env_id, "rule-memoryless", seed)
    if failure == "timeout":
        assert not info_m["arrived"] and not info_m["crashed"]
    else:
        assert info_m[failure]
    info_h, _ = _episode(env_id, "rule-history", seed)
    assert _success(info_h)
    if env_id.startswith("memdrive/Occluded"):
        assert env.unwrapped.hidden_episode


def _ego_frame(env: gym.Env, k: int) -> np.ndarray:
    u = env.unwrapped
    d = u.xy[k] - u.xy[0]
    h = u.heading[0]
    return np.array([np.cos(h) * d[0] + np.sin(h) * d[1], -np.sin(h) * d[0] + np.cos(h) * d[1]])


def test_occluded_vehicles_absent_from_objects_and_grid() -> None:
    env = gym.make("memdrive/OccludedCrossing-v0", hidden_prob=1.0, n_background_max=0)
    u = env.unwrapped
    pol = memdrive.make_policy("expert", env)
    obs, _ = env.reset(seed=3)
    pol.reset()
    seen_hidden = seen_visible = 0
    for _ in range(60):
        vis = u.visible_mask()
        n_present = int(obs["objects"][:, 0].sum())
        assert n_present == int(vis[1:].sum())
        for k in range(1, len(u.vehicles)):
            if not u.vehicles[k].active:
                continue
            pos = _ego_frame(env, k)
            rows = obs["objects"][obs["objects"][:, 0] > 0, 1:3]
            matched = len(rows) and np.min(np.linalg.norm(rows - pos, axis=1)) < 1e-3
            if vis[k]:
                seen_visible += 1
                assert matched
            else:
                seen_hidden += 1
                assert not matched
                r, c = P.world_to_cell(u.xy[0], u.heading[0], u.xy[k][None])
                if r[0] >= 0:
                    assert obs["grid"][0, r[0], c[0]] == 0.0
        obs, _, term, trunc, _ = env.step(pol.act(obs))
        if term or trunc:
            break
    assert seen_hidden > 0 and seen_visible > 0
    # The walls make part of the grid invisible at the line.
    assert obs["grid"][1].min() == 0.0 and obs["grid"][1].max() == 1.0


def test_hidden_vehicle_was_seen_on_the_approach() -> None:
    env = gym.make("memdrive/OccludedCrossing-v0", hidden_prob=1.0, n_background_max=0)
    u = env.unwrapped
    pol = memdrive.make_policy("expert", env)
    ok = 0
    for seed in range(5):
        obs, _ = env.reset(seed=seed)
        pol.reset()
        seen_before, hidden_at_line = False, False
        while u.ego_t_stop is None and u.t < 20:
            seen_before |= bool(u.visible_mask()[1:].any())
            obs, *_ = env.step(pol.act(obs))
        hidden_at_line = not u.visible_mask()[1:].any()
        ok += seen_before and hidden_at_line
    assert ok >= 4


def test_all_way_stop_queue_order_and_right_hand_tie() -> None:
    env = gym.make("memdrive/AllWayStop-v0", n_vehicles_min=2, n_vehicles_max=2)
    u = env.unwrapped
    tied = 0
    for seed in range(40):  # find seeds where the two NPCs come from adjacent approaches: a real tie case
        env.reset(seed=seed)
        a, b = u.vehicles[1], u.vehicles[2]
        appr_a, appr_b = u._route(a).approach, u._route(b).approach
        for v in (a, b):
            v.s = u._route(v).s_line - 1.0 - v.length / 2
            v.v = 0.0
        u.ego_t_stop = None
        a.t_stop, b.t_stop = 1.0, 2.0  # outside the tie window: first stopped goes first
        assert u.queue_head() == 1
        if (appr_a - appr_b) % 4 not in (1, 3):
            continue
        # `right` has the other vehicle on its right (the approach one quarter turn counter-clockwise).
        right, left = (1, 2) if appr_b == (appr_a + 1) % 4 else (2, 1)
        u.vehicles[right].t_stop, u.vehicles[left].t_stop = 1.0, 1.0 + 0.5 * u.config["tie_window"]
        assert u.queue_head() == left, seed  # stopped first, but yields to the vehicle on its right
        u.vehicles[right].t_stop, u.vehicles[left].t_stop = 1.0, 1.0 + 2 * u.config["tie_window"]
        assert u.queue_head() == right, seed  # not a tie: first stopped goes first
        tied += 1
    assert tied >= 3, "no seed produced adjacent approaches: the tie branch was never exercised"


def test_entering_out_of_turn_is_a_violation_and_npcs_do_not_drive_through() -> None:
    env = gym.make("memdrive/AllWayStop-v0", n_vehicles_min=3, n_vehicles_max=3, arrival_spread=0.0,
                   min_arrival_gap=0.0)
    crashes = violations = 0
    for seed in range(6):
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            obs, r, term, trunc, info = env.step(6)  # full throttle: never stops
            done = term or trunc
        violations += info["violation"]
        crashes += info["crashed"]
        assert not info["background_crash"]
    assert violations == 6
    assert crashes <= 3  # NPCs brake for the ego rather than drive through it


def test_reward_terms() -> None:
    env = gym.make("memdrive/AllWayStop-v0", n_vehicles_min=0, n_vehicles_max=0)
    pol = memdrive.make_policy("expert", env)
    obs, _ = env.reset(seed=0)
    pol.reset()
    total, done = 0.0, False
    while not done:
        obs, r, term, trunc, info = env.step(pol.act(obs))
        total += r
        done = term or trunc
    assert term and info["arrived"]
    assert 0.0 < total < 1.0  # arrival bonus minus the time cost


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
def test_render_rgb_array(env_id: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make(env_id, render_mode="rgb_array", render_size=128)
    obs, _ = env.reset(seed=3)
    for _ in range(20):
        obs, *_ = env.step(3)
    img = env.render()
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 4


def test_render_marks_hidden_vehicles() -> None:
    from memdrive.render import HIDDEN

    env = gym.make("memdrive/OccludedCrossing-v0", render_mode="rgb_array", hidden_prob=1.0,
                   n_background_max=0)
    pol = memdrive.make_policy("expert", env)
    obs, _ = env.reset(seed=3)
    pol.reset()
    u = env.unwrapped
    while u.ego_t_stop is None:
        obs, *_ = env.step(pol.act(obs))
    assert not u.visible_mask()[1:].any()
    img = env.render()
    assert (img.reshape(-1, 3) == HIDDEN).all(axis=1).any()
