"""Behavioural metrics on hand-made info traces (memdrive.metrics, docs/metrics.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from memdrive.metrics import (
    ALL_METRICS,
    METRICS,
    MetricsConfig,
    aggregate,
    bootstrap_interval,
    episode_record,
    paired_difference,
    wilson_interval,
)

DT = 0.25


def make_trace(
    speeds: list[float],
    stop_at: float = -1.0,
    row_time: float | None = 0.0,
    crash_step: int | None = None,
    arrive: bool = True,
    stop_required: bool = True,
    seed: int = 0,
) -> list[dict]:
    """Infos of an ego moving at `speeds` (one per 0.25 s step), shifted so its slowest point is `stop_at`."""
    v = np.asarray(speeds, dtype=float)
    x = np.concatenate([[0.0], np.cumsum(v[:-1] * DT)])
    x = x - x[int(np.argmin(v))] + stop_at
    infos = []
    for k in range(len(v)):
        t = (k + 1) * DT
        crashed = crash_step is not None and k >= crash_step
        infos.append(
            {
                "time": t,
                "ego_speed": float(v[k]),
                "line_offset": float(x[k]),
                "stop_required": stop_required,
                "right_of_way": row_time is not None and t >= row_time,
                "crashed": crashed,
                "violation": False,
                "arrived": arrive and k == len(v) - 1 and not crashed,
                "background_crash": False,
                "seed": seed,
            }
        )
        if crashed:
            break
    return infos


APPROACH = [8.0, 7.0, 6.0, 5.0, 4.0, 3.0, 2.0, 1.0]
DEPART = [0.5 * k for k in range(1, 17)]


def stop_trace(wait_steps: int = 12, row_after_stop: float = 1.0, **kw) -> list[dict]:
    """Approach, full stop for `wait_steps` samples, right of way `row_after_stop` s after the first stop."""
    first_zero_time = (len(APPROACH) + 1) * DT
    return make_trace(APPROACH + [0.0] * wait_steps + DEPART, row_time=first_zero_time + row_after_stop, **kw)


def test_full_stop_in_zone_then_prompt_go() -> None:
    r = episode_record(stop_trace())
    assert r["stop_required"] and r["crossed"] and r["arrived"]
    assert r["stopped_in_zone"] and r["stopped_in_zone_v01"]
    assert not r["rolled_through"]
    assert r["stop_position_m"] == pytest.approx(-1.0)
    assert r["stop_duration_s"] == pytest.approx(12 * DT)
    assert r["departure_delay_s"] == pytest.approx(11 * DT - 1.0)
    assert r["go_success"] and r["success"]
    assert not r["timeout"] and not r["collision"]


def test_rolling_stop_at_1_mps() -> None:
    r = episode_record(make_trace(APPROACH + [1.0, 1.0] + DEPART))
    assert r["crossed"]
    assert r["rolled_through"] and r["rolled_through_v01"]
    assert not r["stopped_in_zone"]
    assert not r["go_success"]
    assert r["stop_position_m"] is None  # never below v_stop
    assert r["success"]  # arrived without crash or violation: rolling is caught by its own metric


def test_stop_then_departure_3s_after_right_of_way_fails_go() -> None:
    # Right of way at the first stopped sample; the ego waits 13 samples (last stopped 3.0 s later).
    r = episode_record(stop_trace(wait_steps=13, row_after_stop=0.0))
    assert r["stopped_in_zone"]
    assert r["departure_delay_s"] == pytest.approx(3.0)
    assert not r["go_success"]
    assert r["success"]
    # The same trace with a 1.5 s wait passes.
    assert episode_record(stop_trace(wait_steps=7, row_after_stop=0.0))["go_success"]


def test_crossing_before_right_of_way_fails_go() -> None:
    # Leaves 0.75 s after stopping, right of way only 3 s after stopping: it crosses before having it.
    r = episode_record(stop_trace(wait_steps=4, row_after_stop=3.0))
    assert r["departure_delay_s"] == pytest.approx(-2.25)
    assert r["cross_time_s"] < r["right_of_way_time_s"]
    assert not r["go_success"]


def test_anticipating_right_of_way_by_one_sample_passes_go() -> None:
    # Starts to move one sample before right of way is reported, which then holds before crossing.
    r = episode_record(stop_trace(wait_steps=4, row_after_stop=1.0))
    assert r["departure_delay_s"] == pytest.approx(-0.25)
    assert r["right_of_way_time_s"] <= r["cross_time_s"]
    assert r["go_success"]


def _with_row(infos: list[dict], row: list[bool]) -> list[dict]:
    for info, flag in zip(infos, row, strict=False):
        info["right_of_way"] = flag
    return infos


def test_briefly_withdrawn_right_of_way_is_not_charged() -> None:
    # Stopped from sample 8 to 23; right of way for one sample at 8, withdrawn, then again from 22.
    n_stop = 16
    infos = make_trace(APPROACH + [0.0] * n_stop + DEPART)
    row = [False] * 8 + [True] + [False] * 13 + [True] * 100
    r = episode_record(_with_row(infos, row))
    assert r["right_of_way_first_s"] == pytest.approx(9 * DT)
    assert r["right_of_way_time_s"] == pytest.approx(23 * DT)
    assert r["departure_delay_s"] == pytest.approx(1 * DT)
    assert r["go_success"]


def test_long_right_of_way_missed_fails_go() -> None:
    # Right of way for 2.5 s (> t_tol) right after the stop, not taken; withdrawn; the ego goes on a later one.
    infos = make_trace(APPROACH + [0.0] * 24 + DEPART)
    row = [False] * 8 + [True] * 10 + [False] * 12 + [True] * 100
    r = episode_record(_with_row(infos, row))
    assert r["right_of_way_time_s"] == pytest.approx(9 * DT)
    assert r["departure_delay_s"] == pytest.approx(23 * DT)
    assert not r["go_success"]


def test_short_right_of_way_taken_counts() -> None:
    # The ego departs inside a short window: that window is the reference.
    infos = make_trace(APPROACH + [0.0] * 4 + DEPART)
    row = [False] * 9 + [True] * 4 + [False] * 100
    r = episode_record(_with_row(infos, row))
    assert r["right_of_way_time_s"] == pytest.approx(10 * DT)
    assert r["go_success"]


def test_stop_outside_zone() -> None:
    r = episode_record(stop_trace(stop_at=-6.0))
    assert not r["stopped_in_zone"]
    assert r["rolled_through"]
    assert r["stop_position_m"] == pytest.approx(-6.0)
    assert not r["go_success"]
    agg = aggregate([r])
    assert agg["metrics"]["stop_pos_err_m"] == pytest.approx(6.0)
    assert agg["metrics"]["stop_sr"] == 0.0 and agg["metrics"]["roll_through_rate"] == 1.0


def test_stop_just_past_line_counts() -> None:
    r = episode_record(stop_trace(stop_at=0.3))
    assert r["stopped_in_zone"] and r["go_success"]


def test_slow_stop_counts_at_05_but_not_at_01() -> None:
    r = episode_record(make_trace(APPROACH + [0.3] * 4 + DEPART, row_time=0.0))
    assert r["stopped_in_zone"] and not r["stopped_in_zone_v01"]
    assert not r["rolled_through"] and r["rolled_through_v01"]


def test_episode_ending_before_line() -> None:
    infos = make_trace(APPROACH + [0.0] * 4, stop_at=-8.0, arrive=False)
    r = episode_record(infos)
    assert not r["crossed"] and not r["rolled_through"] and not r["stopped_in_zone"]
    assert r["timeout"] and not r["success"] and not r["go_success"]
    assert r["stop_position_m"] == pytest.approx(-8.0)


def test_waiting_at_line_until_time_limit_is_timeout_not_go() -> None:
    r = episode_record(make_trace(APPROACH + [0.0] * 30, arrive=False))
    assert r["stopped_in_zone"] and not r["crossed"]
    assert r["timeout"] and not r["go_success"]


def test_collision_after_stopping() -> None:
    infos = stop_trace(crash_step=len(APPROACH) + 12 + 8)
    assert infos[-1]["line_offset"] > 0.5
    r = episode_record(infos)
    assert r["stopped_in_zone"] and r["collision"]
    assert not r["go_success"] and not r["success"] and not r["timeout"]


def test_not_stop_required_is_outside_stop_populations() -> None:
    r = episode_record(make_trace(APPROACH + DEPART, stop_required=False))
    agg = aggregate([r])
    assert agg["counts"]["go_sr"] == [0, 0] and agg["metrics"]["go_sr"] is None
    assert agg["ci95"]["go_sr"] is None
    assert agg["counts"]["success_rate"] == [1, 1]


def test_stop_duration_error_pairs_by_seed() -> None:
    ego = [episode_record(stop_trace(wait_steps=w, seed=s)) for s, w in ((0, 8), (1, 12), (2, 4))]
    expert = [episode_record(stop_trace(wait_steps=w, seed=s)) for s, w in ((2, 8), (1, 12), (0, 4))]
    agg = aggregate(ego, expert)
    # seed 0: |8-4|, seed 1: 0, seed 2: |4-8| samples of 0.25 s.
    assert agg["metrics"]["stop_dur_err_s"] == pytest.approx((1.0 + 0.0 + 1.0) / 3)
    assert agg["counts"]["stop_dur_err_s"] == [3, 3]
    lo, hi = agg["ci95"]["stop_dur_err_s"]
    assert 0.0 <= lo <= agg["metrics"]["stop_dur_err_s"] <= hi <= 1.0
    assert aggregate(ego)["metrics"]["stop_dur_err_s"] is None


def test_duplicate_seeds_rejected() -> None:
    r = episode_record(stop_trace())
    with pytest.raises(ValueError, match="seed 0 appears twice"):
        aggregate([r, r])


def test_missing_key_and_bad_time_rejected() -> None:
    infos = stop_trace()
    del infos[3]["right_of_way"]
    with pytest.raises(ValueError, match="'right_of_way'"):
        episode_record(infos)
    infos = stop_trace()
    infos[5]["time"] = infos[4]["time"]
    with pytest.raises(ValueError, match="'time' must increase"):
        episode_record(infos)
    with pytest.raises(ValueError, match="at least one"):
        episode_record([])


@pytest.mark.parametrize(
    "kwargs",
    [{"v_stop": -1.0}, {"v_stop_strict": 0.9}, {"zone_min": 1.0}, {"t_tol": float("nan")}, {"n_bootstrap": 5}],
)
def test_config_validated(kwargs: dict) -> None:
    with pytest.raises(ValueError, match="MetricsConfig"):
        MetricsConfig(**kwargs)


def test_config_is_frozen_with_design_defaults() -> None:
    c = MetricsConfig()
    assert (c.v_stop, c.v_stop_strict, c.zone_min, c.zone_max, c.t_tol) == (0.5, 0.1, -3.0, 0.5, 2.0)
    with pytest.raises(AttributeError):
        c.v_stop = 1.0  # type: ignore[misc]


def test_wilson_known_values() -> None:
    # Reference values: statsmodels proportion_confint(method="wilson").
    assert wilson_interval(5, 10) == pytest.approx((0.2365931, 0.7634069), abs=1e-6)
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775328), abs=1e-6)
    assert wilson_interval(10, 10) == pytest.approx((0.7224672, 1.0), abs=1e-6)
    assert wilson_interval(65, 100) == pytest.approx((0.5525, 0.7364), abs=1e-3)
    assert wilson_interval(0, 0) is None
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_bootstrap_is_seeded() -> None:
    vals = [0.1, 0.5, 0.9, 1.3, 0.2]
    assert bootstrap_interval(vals) == bootstrap_interval(vals)
    lo, hi = bootstrap_interval(vals)
    assert lo < np.mean(vals) < hi
    assert bootstrap_interval([]) is None


def test_paired_difference() -> None:
    good = [episode_record(stop_trace(seed=s)) for s in range(6)]
    mixed = [episode_record(stop_trace(seed=s, wait_steps=12 if s % 2 else 20)) for s in range(8)]
    d = paired_difference(good, mixed, "go_sr")
    assert d["n_pairs"] == 6
    assert d["diff"] == pytest.approx(0.5)
    lo, hi = d["ci95"]
    assert lo <= 0.5 <= hi
    assert paired_difference(good, good, "go_sr")["ci95"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="unknown metric"):
        paired_difference(good, mixed, "speed")


@st.composite
def random_trace(draw: st.DrawFn, seed: int) -> list[dict]:
    n = draw(st.integers(1, 40))
    speeds = draw(st.lists(st.floats(0.0, 12.0), min_size=n, max_size=n))
    x0 = draw(st.floats(-30.0, 5.0))
    flags = {
        key: draw(st.lists(st.booleans(), min_size=n, max_size=n))
        for key in ("right_of_way", "crashed", "violation", "arrived", "background_crash")
    }
    stop_required = draw(st.booleans())
    x = x0 + np.concatenate([[0.0], np.cumsum(np.asarray(speeds[:-1]) * DT)])
    return [
        {
            "time": (k + 1) * DT,
            "ego_speed": speeds[k],
            "line_offset": float(x[k]),
            "stop_required": stop_required,
            "seed": seed,
            **{key: flags[key][k] for key in flags},
        }
        for k in range(n)
    ]


@settings(max_examples=60, deadline=None)
@given(st.data())
def test_aggregate_properties(data: st.DataObject) -> None:
    n_eps = data.draw(st.integers(1, 8))
    records = [episode_record(data.draw(random_trace(seed))) for seed in range(n_eps)]
    agg = aggregate(records, expert_records=records)
    n_req = sum(r["stop_required"] for r in records)
    assert set(agg["metrics"]) == set(ALL_METRICS) and set(METRICS) <= set(agg["counts"])
    for m in ALL_METRICS:
        num, den = agg["counts"][m]
        assert 0 <= num <= den
        value = agg["metrics"][m]
        if m.endswith("_m") or m.endswith("_s"):
            assert den == n_req
            assert value is None or value >= 0
        else:
            assert den == (n_req if m in ("go_sr", "stop_sr", "roll_through_rate", "stop_sr_v01", "roll_through_rate_v01") else n_eps)
            assert value is None if den == 0 else 0.0 <= value <= 1.0 and math.isclose(value, num / den)
            if den:
                lo, hi = agg["ci95"][m]
                assert 0.0 <= lo <= value <= hi <= 1.0
    c = agg["counts"]
    assert c["go_sr"][0] <= c["stop_sr"][0]
    assert c["stop_sr"][0] + c["roll_through_rate"][0] <= c["stop_sr"][1]
    assert c["stop_sr_v01"][0] <= c["stop_sr"][0]
    assert c["success_rate"][0] + c["timeout_rate"][0] + c["collision_rate"][0] <= n_eps
    assert agg["metrics"]["stop_dur_err_s"] in (None, 0.0)


def _cell(outcomes: str, start: int = 0) -> list[dict]:
    """Records with only success set, one per episode seed start, start+1, ..."""
    base = {"stop_required": False, "collision": False, "violation": False, "timeout": False,
            "background_crash": False}
    return [base | {"seed": start + i, "success": c == "1"} for i, c in enumerate(outcomes)]


def test_seed_level_difference_against_a_hand_computed_case() -> None:
    from memdrive.metrics import seed_level_difference

    # A: one training seed always succeeds, the other never; B: every seed succeeds on half the episodes.
    # Resampling A's two seeds gives a mean of 0, 0.5 or 1 (probabilities 1/4, 1/2, 1/4) whatever episodes are
    # drawn, and B's mean is about 0.5: a quarter of the replicates fall near -0.5 and a quarter near +0.5, so
    # the 95% interval reaches both, where an episode-only interval would be far narrower.
    a = [_cell("1111"), _cell("0000")]
    b = [_cell("1010"), _cell("1010")]
    res = seed_level_difference(a, b, "success_rate")
    assert res["diff"] == 0.0 and res["a_per_seed"] == [1.0, 0.0] and res["b_per_seed"] == [0.5, 0.5]
    assert res["a_sd"] == pytest.approx(0.7071, abs=1e-4) and res["b_sd"] == 0.0
    assert res["ci95"][0] <= -0.5 and res["ci95"][1] >= 0.5 and res["train_seeds"] == [2, 2]


def test_seed_level_difference_with_identical_seeds_is_the_paired_episode_interval() -> None:
    from memdrive.metrics import paired_difference, seed_level_difference

    a1, b1 = _cell("1101101111" * 5), _cell("1001001011" * 5)
    res = seed_level_difference([a1, a1, a1], [b1, b1], "success_rate")
    paired = paired_difference(a1, b1, "success_rate")
    assert res["diff"] == pytest.approx(paired["diff"]) and res["n_pairs"] == 50
    # Training-seed resampling is a no-op here, so the interval is an episode bootstrap of the same pairs.
    assert res["ci95"] == pytest.approx(paired["ci95"], abs=0.05) and res["ci95"][0] > 0


def test_seed_level_difference_uses_shared_episodes_only_and_refuses_empty_methods() -> None:
    from memdrive.metrics import seed_level_difference

    res = seed_level_difference([_cell("11", start=0)], [_cell("00", start=1)], "success_rate")
    assert res["n_pairs"] == 1 and res["diff"] == 1.0  # only seed 1 is in both
    with pytest.raises(ValueError, match="expected >= 1 training seed per method, got 0 and 1"):
        seed_level_difference([], [_cell("1")], "success_rate")
