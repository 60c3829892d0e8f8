"""Intent interventions at inference (the paper's intent ablation): each changes z_skill as named, `none`
is the plain policy bit for bit, and only the VQ intent of `compact` accepts them."""

from __future__ import annotations

import pytest
import torch
from test_model_latent import TINY

from compact_agent.model.backbone import CompactVA
from compact_agent.model.config import CompactVAConfig
from compact_agent.model.latent import INTERVENTIONS


def _model() -> CompactVA:
    torch.manual_seed(0)
    return CompactVA(CompactVAConfig.small("compact", **TINY)).eval()


def _memory(model: CompactVA, n: int = 64) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    return torch.randn(n, model.memory.n_tokens, model.cfg.d_model, generator=g)


def test_none_is_the_plain_prior_bit_for_bit() -> None:
    model = _model()
    mem = _memory(model)
    plain = model.latent.prior_token(mem)["token"]
    model.latent.set_intervention("randomize")
    model.latent.set_intervention("none")
    assert torch.equal(model.latent.prior_token(mem)["token"], plain)


def test_each_intervention_changes_the_intent_as_named() -> None:
    model = _model()
    lat, mem = model.latent, _memory(model)
    book = lat.vq.codebook.detach()
    plain = lat.prior_token(mem)
    lat.vq.usage.copy_(torch.tensor([0.5, 0.5] + [0.0] * (book.shape[0] - 2)))

    lat.set_intervention("mean")
    z = lat.prior_token(mem)["z_p"]
    assert torch.allclose(z, (0.5 * book[0] + 0.5 * book[1]).expand_as(z))

    lat.set_intervention("shuffle")  # drawn from the prior's code frequencies: here only codes 0 and 1
    z = lat.prior_token(mem)["z_p"]
    picked = torch.cdist(z, book).argmin(-1)
    assert set(picked.tolist()) == {0, 1}

    lat.set_intervention("randomize")  # uniform over the K codes, whatever the situation
    z = lat.prior_token(mem)["z_p"]
    d = torch.cdist(z, book)  # cdist is approximate (~5e-4) for exact matches
    assert d.min(-1).values.max() < 1e-3 and len(set(d.argmin(-1).tolist())) > 5

    lat.set_intervention("remove")
    out = lat.prior_token(mem)
    assert torch.equal(out["token"], torch.zeros_like(plain["token"]))
    assert torch.equal(out["code_p"], plain["code_p"])  # the prior itself is untouched


def test_interventions_reach_the_action_and_are_refused_without_vq() -> None:
    model = _model()
    b = 4
    obs = {"ego": torch.randn(b, 1, 6), "objects": torch.rand(b, 1, 8, 7), "grid": torch.rand(b, 1, 2, 32, 32)}
    state = {k: v.unsqueeze(1) for k, v in model.initial_state(b).items()}
    init = torch.zeros(b, 1, dtype=torch.bool)
    with torch.no_grad():
        base = model.steps(obs, state, init)["accel_logits"]
        model.latent.set_intervention("remove")
        removed = model.steps(obs, state, init)["accel_logits"]
    assert not torch.allclose(base, removed)  # the intent token reaches the action
    assert set(INTERVENTIONS) == {"none", "mean", "shuffle", "randomize", "remove"}
    cont = CompactVA(CompactVAConfig.small("compact-cont", **TINY))
    with pytest.raises(ValueError, match="VQ intent"):
        cont.latent.set_intervention("mean")
    with pytest.raises(ValueError, match="expected one of"):
        model.latent.set_intervention("bogus")
