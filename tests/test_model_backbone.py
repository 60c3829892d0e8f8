"""Backbone: causal teacher forcing, action = first acceleration token, BC loss contract and learning."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY  # the shared test-sized model
from tensordict import TensorDict

from compact_agent.model.backbone import CompactVA, compute_bc_loss, decision_cost_inputs, update_codebook
from compact_agent.model.config import CompactVAConfig

# Tiny models on a shared 2-core machine: extra intra-op threads only add contention.
torch.set_num_threads(1)



def _inputs(model: CompactVA, b: int = 2, length: int = 3) -> tuple[dict, dict, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    obs = {"ego": torch.randn(b, length, 6, generator=g), "objects": torch.rand(b, length, 8, 7, generator=g),
           "grid": torch.rand(b, length, 2, 32, 32, generator=g)}
    state = {k: v[:, None].expand(b, length, *v.shape[1:]) for k, v in model.initial_state(b).items()}
    return obs, state, torch.zeros(b, length, dtype=torch.bool)


def test_teacher_forcing_is_causal_and_action_is_first_accel_token() -> None:
    torch.manual_seed(0)
    model = CompactVA(CompactVAConfig.small(**TINY)).eval()
    obs, state, init = _inputs(model)
    h2 = 2 * model.cfg.horizon
    traj = torch.randint(0, 7, (2, 3, h2))
    traj2 = traj.clone()
    traj2[..., 5] = (traj2[..., 5] + 1) % 7  # token 5 = k3 (odd: curvature)
    with torch.no_grad():
        a = model.steps(obs, state, init, traj=traj)
        b = model.steps(obs, state, init, traj=traj2)
        plain = model.steps(obs, state, init)
    # Logits at prediction slots 0..5 only see tokens 0..4: unchanged; slot 6 (predicts a4) sees token 5.
    assert torch.allclose(a["traj_accel_logits"][:, :3], b["traj_accel_logits"][:, :3])
    assert torch.allclose(a["traj_curv_logits"][:, :3], b["traj_curv_logits"][:, :3])
    assert not torch.allclose(a["traj_accel_logits"][:, 3], b["traj_accel_logits"][:, 3])
    # The action head is the first accel prediction, with or without trajectory tokens appended.
    assert torch.allclose(plain["accel_logits"].reshape(-1, 7), a["traj_accel_logits"][:, 0], atol=1e-5)
    assert torch.allclose(plain["value"], a["value"], atol=1e-5)


def test_bc_loss_learns_a_tiny_batch() -> None:
    torch.manual_seed(0)
    cfg = CompactVAConfig.small(**TINY)
    model = CompactVA(cfg).train()
    obs, _, _ = _inputs(model, 2, 4)
    traj = torch.randint(0, 7, (2, 4, 2 * cfg.horizon))
    batch = TensorDict({**obs, "traj_tokens": traj, "is_init": torch.zeros(2, 4, 1, dtype=torch.bool)}, [2, 4])
    opt = torch.optim.Adam(model.parameters(), lr=5e-3)
    first = None
    for _ in range(15):
        out = compute_bc_loss(model, batch)
        first = first if first is not None else float(out["traj"].detach())
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        update_codebook(model, out["codebook"])
    assert float(out["traj"].detach()) < 0.7 * first
    assert set(out) == {"loss", "traj", "kl", "commit", "post_rec", "accel_acc", "codebook"}
    assert set(out["codebook"]) == {"code_p", "code_q", "z_cont_q"}


def test_bc_loss_mask_and_validation() -> None:
    cfg = CompactVAConfig.small("dense", **TINY)
    model = CompactVA(cfg).eval()
    obs, _, _ = _inputs(model, 1, 3)
    traj = torch.randint(0, 7, (1, 3, 2 * cfg.horizon))
    batch = TensorDict({**obs, "traj_tokens": traj}, [1, 3])
    full = compute_bc_loss(model, batch)["traj"]
    batch["loss_mask"] = torch.tensor([[False, False, True]])
    last = compute_bc_loss(model, batch)["traj"]
    assert not torch.isclose(full, last)
    with pytest.raises(ValueError, match="traj_tokens: shape"):
        compute_bc_loss(model, TensorDict({**obs, "traj_tokens": traj[..., :-1]}, [1, 3]))
    bad = traj.clone()
    bad[..., 1] = cfg.n_curv_bins
    with pytest.raises(ValueError, match="outside"):
        compute_bc_loss(model, TensorDict({**obs, "traj_tokens": bad}, [1, 3]))
    with pytest.raises(ValueError, match="missing key 'grid'"):
        compute_bc_loss(model, TensorDict({"ego": obs["ego"], "objects": obs["objects"], "traj_tokens": traj}, [1, 3]))


def test_decision_cost_inputs_runs_one_decision() -> None:
    cfg = CompactVAConfig.small("compact", **TINY)
    model, inp = decision_cost_inputs(cfg, batch=1)
    with torch.no_grad():
        out = model.steps(inp["obs"], inp["state"], inp["is_init"])
    assert out["accel_logits"].shape == (1, 1, 7)
    assert out["memory_tokens"].shape == (1, cfg.memory_tokens(), cfg.d_model)
