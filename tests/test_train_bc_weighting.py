"""BC departures from the uniform loss: decoding only the counted steps, per-step weights, the action term,
key-frame weights and episode-start slices (compact_agent.model.backbone.compute_bc_loss, train.bc.BCData)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from test_model_latent import TINY, _batch  # the latent tests' tiny model and random batch

from compact_agent.data.loading import BCData
from compact_agent.model.backbone import CompactVA, compute_bc_loss
from compact_agent.model.config import CompactVAConfig
from compact_agent.train.recipe import parse_recipe

torch.set_num_threads(1)


@pytest.mark.parametrize("variant", ["compact", "dense", "noplan"])
def test_decoding_only_selected_steps_matches_the_full_pass(variant: str) -> None:
    torch.manual_seed(0)
    model = CompactVA(CompactVAConfig.small(variant, **TINY)).eval()
    batch = _batch(model.cfg, length=6)
    obs = {k: batch[k] for k in ("ego", "objects", "grid")}
    state = {k: v[:, None].expand(2, 6, *v.shape[1:]) for k, v in model.initial_state(2).items()}
    init = torch.zeros(2, 6, dtype=torch.bool)
    sel = torch.tensor([[False, True, False, True, True, False], [True, False, False, False, False, True]])
    with torch.no_grad():
        full = model.steps(obs, state, init, traj=batch["traj_tokens"])
        part = model.steps(obs, state, init, traj=batch["traj_tokens"], decode=sel)
    assert part["accel_logits"].shape == (int(sel.sum()), 7)
    assert torch.allclose(part["accel_logits"], full["accel_logits"][sel], atol=1e-5)
    assert torch.allclose(part["value"], full["value"][sel], atol=1e-5)
    assert torch.allclose(part["traj_curv_logits"], full["traj_curv_logits"][sel.reshape(-1)], atol=1e-5)
    for k in model.state_spec():  # the next state is still produced for every step
        assert torch.equal(part[f"next_{k}"], full[f"next_{k}"])
    with pytest.raises(ValueError, match="exclusive"):
        model.steps(obs, state, init, last_only=True, decode=sel)


def test_loss_with_mask_equals_the_mean_over_counted_steps() -> None:
    torch.manual_seed(0)
    cfg = CompactVAConfig.small("dense", **TINY)
    model = CompactVA(cfg).eval()
    batch = _batch(cfg, b=1, length=4)
    mask = torch.tensor([[False, True, True, False]])
    batch["loss_mask"] = mask
    masked = compute_bc_loss(model, batch)
    # Each counted step alone (its memory still reads the earlier frames of the slice).
    singles = []
    for t in (1, 2):
        one = batch.clone()
        one["loss_mask"] = torch.zeros_like(mask)
        one["loss_mask"][0, t] = True
        singles.append(compute_bc_loss(model, one)["traj"])
    assert torch.isclose(masked["traj"], torch.stack(singles).mean(), atol=1e-6)


def test_loss_weight_and_action_weight() -> None:
    torch.manual_seed(0)
    cfg = CompactVAConfig.small("compact", **TINY)
    model = CompactVA(cfg).eval()
    batch = _batch(cfg, length=6)
    base = compute_bc_loss(model, batch)
    batch["loss_weight"] = torch.full((2, 6), 3.0)
    uniform = compute_bc_loss(model, batch)
    assert torch.isclose(base["loss"], uniform["loss"], atol=1e-6)  # weights are normalised
    w = torch.ones(2, 6)
    w[0, 2] = 10.0
    batch["loss_weight"] = w
    assert not torch.isclose(compute_bc_loss(model, batch)["traj"], base["traj"])
    del batch["loss_weight"]
    with_a1 = compute_bc_loss(model, batch, action_weight=2.0)
    assert with_a1["traj"] > base["traj"]  # a non-negative cross-entropy term is added
    for bad in (torch.full((2, 6), -1.0), torch.full((2, 6), float("nan")), torch.full((2, 6), float("inf"))):
        batch["loss_weight"] = bad
        with pytest.raises(ValueError, match="loss_weight"):
            compute_bc_loss(model, batch)
    del batch["loss_weight"]
    with pytest.raises(ValueError, match="action_weight"):
        compute_bc_loss(model, batch, action_weight=-1.0)


def test_loss_with_no_counted_step_is_zero_and_backpropagates() -> None:
    cfg = CompactVAConfig.small("compact", **TINY)
    model = CompactVA(cfg).train()
    batch = _batch(cfg, length=6)
    batch["loss_mask"] = torch.zeros(2, 6, dtype=torch.bool)
    out = compute_bc_loss(model, batch)
    assert float(out["loss"].detach()) == 0.0
    out["loss"].backward()


def _rows(actions: list[list[int]]) -> TensorDict:
    """Dataset rows of episodes with the given action tokens (other features random)."""
    ep = torch.cat([torch.full((len(a),), i) for i, a in enumerate(actions)])
    step = torch.cat([torch.arange(len(a)) for a in actions])
    a = torch.tensor([x for ep_a in actions for x in ep_a])
    n = a.shape[0]
    tokens = torch.zeros(n, 16, dtype=torch.int64)
    tokens[:, 0] = a
    return TensorDict({"ego": torch.randn(n, 6), "objects": torch.rand(n, 8, 7), "grid": torch.rand(n, 2, 32, 32),
                       "episode": ep, "step": step, "is_init": step == 0, "future_tokens": tokens}, [n])


def test_key_frames_and_episode_start_slices() -> None:
    data = BCData(_rows([[3, 3, 5, 5, 0], [5, 5, 5], [1, 2, 2, 2]]))
    # A key frame: the action differs from the previous step's in the same episode (never an episode start).
    assert data.changed.tolist() == [False, False, True, False, True, False, False, False, False, True, False, False]
    g = torch.Generator().manual_seed(0)
    s = data.sample(64, 3, span=8, generator=g, start_frac=1.0, change_weight=2.0)
    assert bool(s["loss_mask"][:, 0].all())  # every slice starts at an episode start: step 0 counts
    first_tokens = s["traj_tokens"][:, 0, 0]
    assert set(first_tokens.tolist()) <= {3, 5, 1}
    assert set(s["loss_weight"].unique().tolist()) <= {1.0, 3.0}
    key = data.changed[torch.nonzero(data.rows["step"] == 0).squeeze(1)]
    assert not bool(key.any())
    # Without the options nothing is added and the RNG stream is the old one.
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    a = data.sample(8, 3, 8, generator=g1)
    b = data.sample(8, 3, 8, generator=g2, start_frac=0.0, change_weight=0.0)
    assert "loss_weight" not in a.keys() and torch.equal(a["traj_tokens"], b["traj_tokens"])


@pytest.mark.parametrize(("key", "value"), [("bc.start_frac", "1.5"), ("bc.action_weight", "-1"),
                                            ("bc.change_weight", "-0.5")])
def test_recipe_refuses_bad_weighting(key: str, value: str) -> None:
    with pytest.raises(ValueError, match=key.replace(".", r"\.")):
        parse_recipe({"name": "x", "env": "memdrive/OccludedCrossing-v0"}, [f"{key}={value}"])
