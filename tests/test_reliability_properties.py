"""Property tests (hypothesis, small budgets) where the owners' tests have none.

Already covered elsewhere: metrics aggregates on random synthetic traces (tests/test_metrics.py) and the
continuous pose -> control -> pose round trip (tests/test_trajectory.py). Here: metrics on traces of the real
envs under random seeds and policies, the quantised tokenizer round trip and its JSON form, model config
parsing with random level tuples, env config parsing with random values, and `--set` overrides.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest
import torch
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

FAST = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ------------------------------------------------------------------------------------ metrics on real traces


def _real_trace(env_id: str, policy: str, seed: int, time_limit: float) -> list[dict[str, Any]]:
    env = gym.make(env_id, time_limit=time_limit)
    pol = memdrive.make_policy(policy, env)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    pol.reset()
    infos = []
    while True:
        obs, _, term, trunc, info = env.step(pol.act(obs))
        infos.append(info)
        if term or trunc:
            return infos


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(env_id=st.sampled_from(memdrive.ENV_IDS), policy=st.sampled_from(["random", "rule-memoryless", "expert"]),
       seeds=st.lists(st.integers(0, 2**31 - 2), min_size=1, max_size=3, unique=True),
       time_limit=st.sampled_from([3.0, 8.0, 40.0]))
def test_metrics_on_real_env_traces(env_id: str, policy: str, seeds: list[int], time_limit: float) -> None:
    from memdrive.metrics import ALL_METRICS, aggregate, episode_record

    records = [episode_record(_real_trace(env_id, policy, s, time_limit)) for s in seeds]
    for r in records:
        assert not (r["success"] and (r["collision"] or r["violation"] or not r["arrived"]))
        assert not (r["timeout"] and (r["arrived"] or r["collision"]))
        assert not (r["rolled_through"] and r["stopped_in_zone"])
        assert not r["go_success"] or (r["stop_required"] and r["stopped_in_zone"] and r["crossed"])
        assert r["seed"] in seeds and r["end_time_s"] <= time_limit + 1e-6
    agg = aggregate(records)
    n = len(records)
    for m in ALL_METRICS:
        num, den = agg["counts"][m]
        assert 0 <= num <= den <= n
        v = agg["metrics"][m]
        if den == 0:
            assert v is None
        elif not (m.endswith("_m") or m.endswith("_s")):
            assert 0.0 <= v <= 1.0 and math.isclose(v, num / den)
    c = agg["counts"]
    assert c["success_rate"][0] + c["collision_rate"][0] + c["timeout_rate"][0] <= n
    assert c["go_sr"][0] <= c["stop_sr"][0] <= c["stop_sr"][1]


# ------------------------------------------------------------------------------------ tokenizer


@st.composite
def tokenizers(draw: st.DrawFn) -> Any:
    from compact_agent.model.trajectory import TrajectoryTokenizer

    lo = draw(st.floats(-1.0, 0.5))
    hi = lo + draw(st.floats(0.01, 1.0))
    return TrajectoryTokenizer(horizon=draw(st.integers(1, 16)), n_curv_bins=draw(st.integers(2, 300)),
                               curv_range=(lo, hi))


@FAST
@given(tok=tokenizers(), data=st.data())
def test_quantised_round_trip_error_is_bounded_by_half_a_bin(tok: Any, data: st.DataObject) -> None:
    b = data.draw(st.integers(1, 4))
    abins = np.asarray(tok.accel_bins)
    lo, hi = tok.curv_range
    a = data.draw(st.lists(st.floats(abins[0], abins[-1]), min_size=b * tok.horizon, max_size=b * tok.horizon))
    k = data.draw(st.lists(st.floats(lo, hi), min_size=b * tok.horizon, max_size=b * tok.horizon))
    controls = torch.tensor(np.stack([a, k], -1).reshape(b, tok.horizon, 2), dtype=torch.float64)
    tokens = tok.quantize(controls)
    assert tokens.shape == (b, 2 * tok.horizon) and tokens.dtype == torch.int64
    na, nk = tok.vocab_sizes
    assert int(tokens[:, 0::2].min()) >= 0 and int(tokens[:, 0::2].max()) < na
    assert int(tokens[:, 1::2].min()) >= 0 and int(tokens[:, 1::2].max()) < nk
    back = tok.dequantize(tokens).double()
    step = (hi - lo) / (tok.n_curv_bins - 1)
    assert float((back[..., 1] - controls[..., 1]).abs().max()) <= step / 2 + 1e-5 * max(1.0, abs(hi))
    assert float((back[..., 0] - controls[..., 0]).abs().max()) <= float(np.diff(abins).max()) / 2 + 1e-6
    assert torch.equal(tok.quantize(back), tokens)  # bin values are fixed points


@FAST
@given(tok=tokenizers())
def test_tokenizer_json_round_trip(tok: Any, tmp_path_factory: pytest.TempPathFactory) -> None:
    from compact_agent.model.trajectory import TrajectoryTokenizer

    path = tmp_path_factory.mktemp("tok") / "tokenizer.json"
    tok.save(path)
    back = TrajectoryTokenizer.load(path)
    assert back.to_dict() == tok.to_dict()
    assert torch.equal(back.curv_bins, tok.curv_bins)


# ------------------------------------------------------------------------------------ model config parsing

LEVEL = st.tuples(st.integers(-2, 25), st.sampled_from([-1, 0, 1, 2, 3, 4, 5, 8, 16, 32]))


@settings(max_examples=150, deadline=None)
@given(levels=st.lists(LEVEL, min_size=0, max_size=5), history=st.integers(1, 30))
def test_model_config_levels_parse_or_raise_value_error(levels: list[tuple[int, int]], history: int) -> None:
    from compact_agent.model.config import CompactVAConfig

    short = min(4, history)
    try:
        cfg = CompactVAConfig.small(levels=tuple(levels), history=history, short_frames=short,
                                    sparse_stride=min(5, history))
    except ValueError as exc:
        assert "level" in str(exc) or "history" in str(exc), str(exc)
        return
    # Accepted: exactly the documented invariants hold.
    assert sum(n for n, _ in cfg.levels) == history and all(n > 0 for n, _ in cfg.levels)
    ms = [m for _, m in cfg.levels]
    assert all(0 < m <= cfg.n_img and cfg.n_img % m == 0 for m in ms) and ms == sorted(ms, reverse=True)
    assert cfg.memory_tokens() == sum(n * cfg.n_cam * m for n, m in cfg.levels)
    assert [a for ages, _, _ in cfg.memory_layout() for a in ages] == list(range(history))
    assert CompactVAConfig.from_json(cfg.to_json()) == cfg


# ------------------------------------------------------------------------------------ env config parsing


def _specs() -> list[tuple[str, str, tuple]]:
    import importlib

    from memdrive import _ENTRY_POINTS
    from memdrive.config import COMMON_SPEC

    out = []
    for env_id, entry in _ENTRY_POINTS.items():
        mod, name = entry.split(":")
        cls = getattr(importlib.import_module(mod), name)
        out += [(env_id, k, v) for k, v in {**COMMON_SPEC, **cls.SPEC}.items()]
    return out


SPECS = _specs()


@settings(max_examples=120, deadline=None)
@given(case=st.sampled_from(SPECS), value=st.one_of(st.integers(-1000, 1000), st.floats(-1e3, 1e3),
                                                    st.sampled_from([float("nan"), float("inf"), -float("inf")]),
                                                    st.text(max_size=3), st.none(), st.booleans()))
def test_env_config_value_is_accepted_in_range_or_refused_by_name(case: tuple, value: Any) -> None:
    env_id, key, (typ, lo, hi, _) = case
    try:
        env = gym.make(env_id, **{key: value}).unwrapped
    except ValueError as exc:
        assert key in str(exc), str(exc)
        return
    got = env.config[key]
    assert not isinstance(value, (str, bool)) and value is not None
    assert lo <= got <= hi and got == typ(value) and type(got) is typ


# ------------------------------------------------------------------------------------ --set overrides

RECIPE = Path(__file__).resolve().parent.parent / "recipes" / "quickstart.yaml"
KEYS = st.sampled_from(["bc.lr", "bc.steps", "bc.batch", "ppo.frames", "seed", "model.d_model", "model.levels",
                        "dataset.episodes", "dataset.policy", "nosuch", "bc.nosuch", "bc", "model.x.y", ".",
                        "bc..lr", "env", "variant", "threads"])
# Malformed YAML values ("'[") have their own test below.
VALUES = st.sampled_from(["1", "0", "-1", "1e-3", "abc", "[1, 2]", "{a: 1}", "", "null", "true", "1.5", "[[8, 1]]",
                          "expert", "compact"])


@settings(max_examples=80, deadline=None)
@given(pairs=st.lists(st.tuples(KEYS, VALUES), min_size=1, max_size=3), sep=st.sampled_from(["=", " = ", ":"]))
def test_set_overrides_parse_or_raise_value_error(pairs: list[tuple[str, str]], sep: str) -> None:
    from compact_agent.train.recipe import parse_recipe

    data = yaml.safe_load(RECIPE.read_text())
    try:
        recipe = parse_recipe(data, [f"{k}{sep}{v}" for k, v in pairs])
    except ValueError as exc:
        assert str(exc).strip() and "\n" not in str(exc).strip(), str(exc)  # one line for the CLI
        return
    assert sep != ":"  # `key:value` is not an assignment
    assert recipe.to_dict()["name"] == "quickstart"


@pytest.mark.parametrize("value", ["'[", "[1, 2", "{a: "])
def test_set_override_with_malformed_yaml_is_a_value_error(value: str) -> None:
    from compact_agent.train.recipe import parse_recipe

    with pytest.raises(ValueError, match="bc.lr"):
        parse_recipe(yaml.safe_load(RECIPE.read_text()), [f"bc.lr={value}"])
