"""Hierarchical memory: scaled RoPE positions, FIFO replay == streaming, memory as a function of T frames."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY  # the shared test-sized model

from compact_agent.model.backbone import CompactVA
from compact_agent.model.config import CompactVAConfig
from compact_agent.model.memory import (
    apply_rope,
    compressed_positions,
    push,
    replay,
    rope_rotation,
    segment_starts,
)

# Tiny models on a shared 2-core machine: extra intra-op threads only add contention.
torch.set_num_threads(1)



def test_compressed_positions_equal_the_positions_they_summarise() -> None:
    cfg = CompactVAConfig.paper()
    raw = compressed_positions(cfg.n_cam, cfg.n_img, cfg.n_img, 1, frame_index=3)
    for (_, m), r in zip(cfg.levels, cfg.ratios, strict=True):
        pos = compressed_positions(cfg.n_cam, cfg.n_img, m, r, frame_index=3)
        assert pos.numel() == cfg.n_cam * m
        for c in range(cfg.n_cam):
            for j in range(m):
                # Compressed token j of camera c summarises raw tokens j*r .. (j+1)*r - 1 of that camera.
                summarised = raw[c * cfg.n_img + j * r: c * cfg.n_img + (j + 1) * r]
                assert pos[c * m + j] == summarised[0]
                assert summarised[-1] - summarised[0] == r - 1


def test_memory_positions_lie_on_the_dense_axis() -> None:
    compact = CompactVA(CompactVAConfig.paper()).memory
    dense = CompactVA(CompactVAConfig.paper("dense")).memory
    assert compact.n_tokens == 1424 and dense.n_tokens == 6400
    assert torch.equal(dense.positions, torch.arange(6400, dtype=torch.float32))
    assert set(compact.positions.tolist()) <= set(dense.positions.tolist())
    assert torch.all(compact.positions[1:] > compact.positions[:-1])  # chronological order


def test_rope_scores_depend_on_relative_position_only() -> None:
    torch.manual_seed(0)
    q, k = torch.randn(1, 1, 1, 16), torch.randn(1, 1, 1, 16)

    def score(pq: float, pk: float) -> torch.Tensor:
        return (apply_rope(q, rope_rotation(torch.tensor([pq]), 16))
                * apply_rope(k, rope_rotation(torch.tensor([pk]), 16))).sum()

    assert torch.allclose(score(3.0, 80.0), score(1603.0, 1680.0), atol=1e-4)
    assert not torch.allclose(score(3.0, 80.0), score(3.0, 16.0), atol=1e-3)


def test_replay_equals_streaming_push() -> None:
    torch.manual_seed(0)
    b, length, c = 3, 11, 4
    new = torch.randn(b, length, 2)
    is_init = torch.rand(b, length) < 0.25
    stored = torch.zeros(b, length, c, 2)
    state = torch.randn(b, c, 2)  # memory carried in from before the slice
    for t in range(length):
        state = torch.where(is_init[:, t, None, None] & (t > 0), torch.randn(b, c, 2), state)
        stored[:, t] = state
        state = push(state, new[:, t])
        if t == length - 1:
            last = state
    start, offset = segment_starts(is_init)
    out = replay(stored, new, start, offset)
    # Recompute the expected per-step FIFOs by streaming from the stored state at every segment start.
    for bi in range(b):
        s = stored[bi, 0]
        for t in range(length):
            if t == 0 or is_init[bi, t]:
                s = stored[bi, t]
            s = push(s[None], new[bi, t][None])[0]
            assert torch.equal(out[bi, t], s)
    assert torch.equal(out[:, -1], last)


def _obs(b: int, length: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"ego": torch.randn(b, length, 6, generator=g), "objects": torch.rand(b, length, 8, 7, generator=g),
            "grid": (torch.rand(b, length, 2, 32, 32, generator=g) > 0.6).float()}


@pytest.mark.parametrize("variant", ["naive", "compact"])
def test_memory_is_a_function_of_the_last_frames_only(variant: str) -> None:
    torch.manual_seed(0)
    model = CompactVA(CompactVAConfig.small(variant, **TINY)).eval()
    length = 3 * model.cfg.span
    a, b = _obs(1, length, 1), _obs(1, length, 2)
    # The last `span` frames are identical (plus, where the Q-former reads the ego-history token, the ego
    # states that token summarises for the oldest frame); everything older differs.
    keep = model.cfg.span + (model.cfg.ego_history - 1 if model.cfg.qformer_ego else 0)
    for k in a:
        b[k][:, -keep:] = a[k][:, -keep:]
    init = torch.zeros(1, length, dtype=torch.bool)
    state = {k: v[:, None].expand(1, length, *v.shape[1:]) for k, v in model.initial_state(1).items()}
    with torch.no_grad():
        oa, ob = model.steps(a, state, init), model.steps(b, state, init)
    assert torch.allclose(oa["memory_tokens"][-1], ob["memory_tokens"][-1], atol=1e-6)
    assert torch.allclose(oa["accel_logits"][:, -1], ob["accel_logits"][:, -1], atol=1e-6)
    assert not torch.allclose(oa["accel_logits"][:, -keep - 1], ob["accel_logits"][:, -keep - 1], atol=1e-4)


def test_streaming_state_is_bounded() -> None:
    model = CompactVA(CompactVAConfig.small(**TINY)).eval()
    state = {k: v[:, None] for k, v in model.initial_state(2).items()}
    shapes = {k: v.shape for k, v in state.items()}
    obs = _obs(2, 2 * model.cfg.span + 2, 0)
    with torch.no_grad():
        for t in range(obs["ego"].shape[1]):
            out = model.steps({k: v[:, t:t + 1] for k, v in obs.items()}, state, torch.zeros(2, 1, dtype=torch.bool))
            state = {k: out[f"next_{k}"] for k in state}
            assert out["memory_tokens"].shape[1] == model.memory.n_tokens
    assert {k: v.shape for k, v in state.items()} == shapes
    assert int(state["mem_step"][0, 0, 0]) == obs["ego"].shape[1]


def test_empty_slots_before_episode_start() -> None:
    model = CompactVA(CompactVAConfig.small(**TINY)).eval()
    state = {k: v[:, None] for k, v in model.initial_state(1).items()}
    with torch.no_grad():
        out = model.steps({k: v[:, :1] for k, v in _obs(1, 1, 0).items()}, state, torch.ones(1, 1, dtype=torch.bool))
    mem = out["memory_tokens"][0]
    # Only the newest frame (the last 2 cameras x 16 tokens of level 0) is real; the rest are empty tokens.
    n_new = model.cfg.n_cam * model.cfg.levels[0][1]
    lvl2 = mem[: 4 * 2]  # the oldest level: 4 frames x 2 cameras x 1 token, all before the episode
    assert torch.allclose(lvl2 - lvl2[0], torch.zeros_like(lvl2))
    assert not torch.allclose(mem[-n_new:], mem[-n_new - 1].expand(n_new, -1))


def test_last_only_recompute_equals_streaming_decision() -> None:
    torch.manual_seed(0)
    model = CompactVA(CompactVAConfig.small(**TINY)).eval()
    length = model.cfg.span + 3
    obs = _obs(2, length, 5)
    state = {k: v[:, None].expand(2, length, *v.shape[1:]) for k, v in model.initial_state(2).items()}
    init = torch.zeros(2, length, dtype=torch.bool)
    with torch.no_grad():
        full = model.steps(obs, state, init)
        last = model.steps(obs, state, init, last_only=True)
    assert last["accel_logits"].shape == (2, 1, 7)
    assert torch.allclose(last["accel_logits"][:, 0], full["accel_logits"][:, -1], atol=1e-5)
    for k in model.state_spec():
        assert torch.equal(last[f"next_{k}"][:, 0], full[f"next_{k}"][:, -1])
