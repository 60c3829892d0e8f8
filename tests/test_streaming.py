"""The fast streaming path (compact_agent.policy.streaming) equals the reference path (`CompactVA.steps`, the
steppers with fast=False) at every step of whole episodes, for every scenario and variant; batch rows equal
batch-1 decisions."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import memdrive  # noqa: F401  (registers the env ids)
import numpy as np
import pytest
import torch

from compact_agent.model.backbone import CompactVA
from compact_agent.model.config import VARIANTS
from compact_agent.policy.actor import config_for_env, get_model
from compact_agent.policy.stepper import BatchStepper, Stepper
from compact_agent.policy.streaming import StreamingDecider

ENVS = ("memdrive/AllWayStop-v0", "memdrive/OccludedCrossing-v0", "memdrive/UnprotectedLeft-v0")
ATOL = 1e-5
MAX_STEPS = 12  # the tiny memory (8 frames) fills after 8: both phases of an episode are covered


def _model(env: Any, variant: str, tiny_config: Any, seed: int = 0, **overrides: Any) -> CompactVA:
    torch.manual_seed(seed)
    return CompactVA(config_for_env(env, config=tiny_config(variant, **overrides))).eval()


def _compare_episode(env: Any, model: CompactVA, seed: int, trace: bool = False, steps: int = MAX_STEPS,
                     compile: bool = False) -> int:
    """Run one episode with the reference and the fast stepper side by side (the reference's actions)."""
    ref, fast = Stepper(model, fast=False), Stepper(model, trace=trace, compile=compile)
    obs, _ = env.reset(seed=seed)
    for t in range(steps):
        a, b = ref.logits(obs), fast.logits(obs)
        torch.testing.assert_close(b, a, atol=ATOL, rtol=0, msg=lambda m, t=t: f"step {t}: {m}")
        obs, _, term, trunc, _ = env.step(int(a.argmax()))
        if term or trunc:
            break
    rs, fs = ref.state, fast.state
    for k in rs:
        torch.testing.assert_close(fs[k].float(), rs[k].reshape(fs[k].shape).float(), atol=ATOL, rtol=0)
    return t + 1


@pytest.mark.parametrize("env_id", ENVS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_fast_stepper_equals_reference_every_step(env_id: str, variant: str, tiny_config: Any) -> None:
    env = gym.make(env_id)
    try:
        steps = _compare_episode(env, _model(env, variant, tiny_config), seed=3)
    finally:
        env.close()
    assert steps > 8  # the memory filled during the episode


@pytest.mark.parametrize("variant", ["dense", "compact", "compact-cont"])
def test_traced_fast_path_equals_reference(variant: str, tiny_config: Any) -> None:
    env = gym.make(ENVS[1])
    try:
        _compare_episode(env, _model(env, variant, tiny_config), seed=5, trace=True)
    finally:
        env.close()


def test_two_layer_backbone_and_no_ego_conditioning(tiny_config: Any) -> None:
    # Blocks before the last run as they are; `naive` has no ego token in its Q-formers.
    env = gym.make(ENVS[0])
    try:
        for variant in ("naive", "compact"):
            _compare_episode(env, _model(env, variant, tiny_config, n_layers=2), seed=1)
    finally:
        env.close()


@pytest.mark.parametrize("name", ["oc-l1x8-compact-s0", "oc-dense-s0"])
def test_shipped_policies_fast_equals_reference(name: str) -> None:
    import compact_agent
    from compact_agent.pretrained import index

    env = gym.make(index()[name]["env"])
    try:
        model = get_model(compact_agent.load_pretrained(name))
        assert _compare_episode(env, model, seed=0, steps=model.cfg.span + 4) > model.cfg.span
    finally:
        env.close()


def test_intent_intervention_uses_the_reference_latent(tiny_config: Any) -> None:
    env = gym.make(ENVS[1])
    try:
        model = _model(env, "compact", tiny_config)
        assert model.latent is not None
        model.latent.set_intervention("mean")
        _compare_episode(env, model, seed=2)
    finally:
        env.close()


def _rollout_obs(env_id: str, seeds: list[int], steps: int) -> list[list[dict[str, np.ndarray]]]:
    env = gym.make(env_id)
    out = []
    try:
        for s in seeds:
            obs, _ = env.reset(seed=s)
            ep = [obs]
            for _ in range(steps - 1):
                obs, _, term, trunc, _ = env.step(3)
                if term or trunc:
                    break
                ep.append(obs)
            out.append(ep)
    finally:
        env.close()
    return out


@pytest.mark.parametrize("variant", ["dense", "compact"])
@pytest.mark.parametrize("trace", [False, True])
def test_batch_rows_equal_batch_one(variant: str, trace: bool, tiny_config: Any) -> None:
    # Three slots; slot 1 starts 3 steps late, slot 2 acts only every other step, then slot 0 is reset.
    env = gym.make(ENVS[1])
    model = _model(env, variant, tiny_config)
    env.close()
    eps = _rollout_obs(ENVS[1], [0, 1, 2], 14)
    batch = BatchStepper(model, 3, trace=trace)
    singles = [Stepper(model, fast=False) for _ in range(3)]
    pos = [0, 0, 0]
    for t in range(14):
        slots = [s for s in range(3) if (s != 1 or t >= 3) and (s != 2 or t % 2 == 0) and pos[s] < len(eps[s])]
        if t == 9:
            batch.reset(0)
            singles[0].reset()
            pos[0] = 0
        got = batch.logits(slots, [eps[s][pos[s]] for s in slots])
        for row, s in enumerate(slots):
            torch.testing.assert_close(got[row], singles[s].logits(eps[s][pos[s]]), atol=ATOL, rtol=0)
            pos[s] += 1
    for s in range(3):
        for k, v in singles[s].state.items():
            torch.testing.assert_close(batch.state[k][s].float(), v.reshape(batch.state[k][s].shape).float(),
                                       atol=ATOL, rtol=0)


def test_fast_path_runs_fewer_aten_ops(tiny_config: Any) -> None:
    from torch.utils._python_dispatch import TorchDispatchMode

    class Count(TorchDispatchMode):
        def __init__(self) -> None:
            super().__init__()
            self.n = 0

        def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
            self.n += 1
            return func(*args, **(kwargs or {}))

    env = gym.make(ENVS[1])
    obs, _ = env.reset(seed=0)
    model = _model(env, "compact", tiny_config)
    env.close()
    counts = {}
    for fast in (False, True):
        st = Stepper(model, fast=fast)
        for _ in range(10):  # a full memory
            st.act(obs)
        with Count() as c:
            st.act(obs)
        counts[fast] = c.n
    assert counts[True] * 2 < counts[False], counts


def test_bad_slots_are_refused(tiny_config: Any) -> None:
    env = gym.make(ENVS[0])
    obs, _ = env.reset(seed=0)
    model = _model(env, "compact", tiny_config)
    env.close()
    with pytest.raises(ValueError, match="n=0"):
        StreamingDecider(model, 0)
    dec = StreamingDecider(model, 2)
    with pytest.raises(ValueError, match="slot=2"):
        dec.reset(2)
    batch = BatchStepper(model, 2)
    with pytest.raises(ValueError, match="distinct slots"):
        batch.act([0, 0], [obs, obs])
    with pytest.raises(ValueError, match="distinct slots"):
        batch.act([5], [obs])
    with pytest.raises(ValueError, match="needs fast=True"):
        Stepper(model, fast=False, trace=True)


@pytest.mark.slow
def test_compiled_fast_path_equals_reference(tiny_config: Any) -> None:
    # torch.compile of the full-memory decision: slow to compile (tens of seconds), hence marked slow.
    env = gym.make(ENVS[1])
    try:
        _compare_episode(env, _model(env, "compact", tiny_config), seed=5, compile=True)
    finally:
        env.close()


def test_state_layout_is_the_reference_one(tiny_config: Any) -> None:
    # Code that reads `stepper.state` (e.g. memory probes) sees the same shapes and dtypes on either path.
    env = gym.make(ENVS[0])
    model = _model(env, "compact", tiny_config)
    env.close()

    def layout(st: Any) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        return {k: (tuple(v.shape), v.dtype) for k, v in st.state.items()}

    assert layout(Stepper(model)) == layout(Stepper(model, fast=False))
    assert layout(BatchStepper(model, 3)) == layout(BatchStepper(model, 3, fast=False))
