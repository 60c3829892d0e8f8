"""Planning-aligned latent: VQ straight-through into the prior, codebook utilisation, Gaussian KL."""

from __future__ import annotations

import pytest
import torch
from conftest import TINY  # the shared test-sized model
from tensordict import TensorDict

from compact_agent.model.backbone import CompactVA, compute_bc_loss, update_codebook
from compact_agent.model.config import CompactVAConfig
from compact_agent.model.latent import VectorQuantizer, gaussian_kl

# Tiny models on a shared 2-core machine: extra intra-op threads only add contention.
torch.set_num_threads(1)



def _batch(cfg: CompactVAConfig, b: int = 2, length: int = 5, seed: int = 0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    traj = torch.stack([torch.randint(0, cfg.n_accel_bins, (b, length, cfg.horizon), generator=g),
                        torch.randint(0, cfg.n_curv_bins, (b, length, cfg.horizon), generator=g)], -1)
    return TensorDict({"ego": torch.randn(b, length, 6, generator=g),
                       "objects": torch.rand(b, length, 8, 7, generator=g),
                       "grid": torch.rand(b, length, 2, 32, 32, generator=g),
                       "traj_tokens": traj.flatten(-2)}, [b, length])


def test_vq_picks_nearest_code_and_passes_gradients_straight_through() -> None:
    torch.manual_seed(0)
    vq = VectorQuantizer(20, 32)
    z = torch.randn(7, 32, requires_grad=True)
    zq, idx, loss = vq(z)
    assert torch.equal(idx, torch.cdist(z, vq.codebook).argmin(-1))
    assert torch.allclose(zq, vq.codebook[idx], atol=1e-6)
    w = torch.randn(7, 32)
    (zq * w).sum().backward()
    assert torch.allclose(z.grad, w)  # identity gradient through the quantiser
    z.grad = None
    loss.sum().backward()
    assert vq.codebook.grad is not None and vq.codebook.grad.abs().sum() > 0  # codebook term
    assert z.grad.abs().sum() > 0  # commitment term


@pytest.mark.parametrize("variant", ["compact", "compact-cont"])
def test_trajectory_loss_reaches_the_prior(variant: str) -> None:
    torch.manual_seed(0)
    cfg = CompactVAConfig.small(variant, lambda_kl=0.0, lambda_commit=0.0, lambda_post_rec=0.0, **TINY)
    model = CompactVA(cfg).train()
    out = compute_bc_loss(model, _batch(cfg))
    assert torch.equal(out["loss"], out["traj"])
    out["loss"].backward()
    prior_grads = [p.grad for p in model.latent.prior.parameters()]
    assert all(g is not None for g in prior_grads)
    assert sum(float(g.abs().sum()) for g in prior_grads) > 0
    # The posterior is not on the policy's path: only the KL / auxiliary terms (weighted 0 here) reach it.
    assert all(p.grad is None or not p.grad.any() for p in model.latent.posterior.parameters())


def test_kl_and_commit_reach_posterior_and_codebook() -> None:
    torch.manual_seed(0)
    cfg = CompactVAConfig.small(**TINY)
    model = CompactVA(cfg).train()
    out = compute_bc_loss(model, _batch(cfg))
    assert out["kl"] > 0 and out["commit"] > 0 and out["post_rec"] > 0
    out["loss"].backward()
    assert model.latent.vq.codebook.grad.abs().sum() > 0
    assert all(p.grad is not None for p in model.latent.posterior.head.parameters())


def test_codebook_utilisation_is_tracked() -> None:
    vq = VectorQuantizer(4, 2, alpha=0.9)
    assert vq.utilisation()["active_codes"] == 0  # uniform start: nothing above 1/K
    for _ in range(30):
        vq.track(torch.tensor([0, 0, 0, 1]))
    u = vq.utilisation()
    assert u["active_codes"] == 1 and u["active_fraction"] == 0.25
    assert torch.allclose(vq.usage, torch.tensor([0.75, 0.25, 0.0, 0.0]), atol=0.05)
    assert 1.0 < u["perplexity"] < 2.0

    torch.manual_seed(0)
    cfg = CompactVAConfig.small(**TINY)
    model = CompactVA(cfg)
    before = model.latent.vq.usage.clone()
    with torch.no_grad():
        out = compute_bc_loss(model.train(), _batch(cfg))
    assert torch.equal(model.latent.vq.usage, before)  # the loss is pure: it never moves the tracker
    update_codebook(model, out["codebook"])  # the training loop's step after the optimiser
    assert not torch.equal(model.latent.vq.usage, before)
    assert torch.isclose(model.latent.vq.usage.sum(), torch.tensor(1.0))


def test_gaussian_kl_matches_torch() -> None:
    torch.manual_seed(0)
    mq, lq, mp, lp = (torch.randn(5, 32) for _ in range(4))
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mq, (0.5 * lq).exp()),
                                            torch.distributions.Normal(mp, (0.5 * lp).exp())).sum(-1)
    assert torch.allclose(gaussian_kl(mq, lq, mp, lp), ref, atol=1e-4)
    assert torch.allclose(gaussian_kl(mq, lq, mq, lq), torch.zeros(5), atol=1e-6)


@pytest.mark.parametrize("variant", ["short", "sparse", "dense", "naive", "noplan"])
def test_variants_without_intent_have_no_latent_terms(variant: str) -> None:
    cfg = CompactVAConfig.small(variant, **TINY)
    model = CompactVA(cfg)
    assert model.latent is None
    out = compute_bc_loss(model, _batch(cfg))
    assert float(out["kl"]) == 0.0 and float(out["commit"]) == 0.0 and torch.equal(out["loss"], out["traj"])


def test_dead_codes_restart_onto_encoder_outputs() -> None:
    torch.manual_seed(0)
    vq = VectorQuantizer(8, 4, alpha=0.5, restart=0.1)
    z = torch.randn(32, 4) * 0.01 + 5.0  # every row sits far from the initial codes, near one point
    for _ in range(8):
        _, idx, _ = vq(z)
        vq.track(idx)
        vq.track(idx, posterior=True)
    assert int((vq.usage > 1.0 / 8).sum()) == 1  # collapsed onto one code
    live = int(vq.usage.argmax())
    moved = vq.restart_dead(z)
    assert moved == 7
    dead = torch.arange(8) != live
    assert torch.cdist(vq.codebook.detach()[dead], z).min(dim=1).values.max() < 1e-6  # each is a row of z
    assert torch.allclose(vq.usage[dead], torch.tensor(1.0 / 8))
    assert vq.restart_dead(z) == 0  # usage was reset: nothing is dead right after
    off = VectorQuantizer(8, 4, alpha=0.5, restart=0.0)
    off.usage.zero_()
    assert off.restart_dead(z) == 0


def test_codebook_restart_is_validated() -> None:
    with pytest.raises(ValueError, match="codebook_restart"):
        CompactVAConfig.small(codebook_restart=1.0)
