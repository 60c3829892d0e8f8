"""One test per mechanism of the paper's method: each fails when that mechanism is removed from the model.

`scripts/mutants.py` applies each removal to a copy of the package and checks that these tests catch it.
"""

from __future__ import annotations

import torch
from test_model_latent import TINY, _batch

from compact_agent.model.backbone import CompactVA, compute_bc_loss
from compact_agent.model.config import CompactVAConfig
from compact_agent.model.memory import compressed_positions, rope_rotation

torch.set_num_threads(1)


def _model(variant: str = "compact", seed: int = 0) -> CompactVA:
    torch.manual_seed(seed)
    return CompactVA(CompactVAConfig.small(variant, **TINY))


def _steps(model: CompactVA, batch: object) -> dict[str, torch.Tensor]:
    obs = {k: batch[k] for k in ("ego", "objects", "grid")}  # type: ignore[index]
    b, length = obs["ego"].shape[:2]
    state = {k: v[:, None].expand(b, length, *v.shape[1:]) for k, v in model.initial_state(b).items()}
    with torch.no_grad():
        return model.steps(obs, state, torch.zeros(b, length, dtype=torch.bool))


def test_loss_is_traj_plus_weighted_kl_commit_and_posterior_reconstruction() -> None:
    model = _model().train()
    cfg = model.cfg
    torch.manual_seed(1)
    out = compute_bc_loss(model, _batch(cfg, length=cfg.span + 2))
    assert out["kl"] > 0 and out["commit"] > 0 and cfg.lambda_kl > 0 and cfg.lambda_commit > 0
    expected = out["traj"] + cfg.lambda_kl * out["kl"] + cfg.lambda_commit * out["commit"] \
        + cfg.lambda_post_rec * out["post_rec"]
    assert torch.allclose(out["loss"], expected, rtol=1e-6)


def test_qformer_is_conditioned_on_the_ego_history_only_where_the_variant_says() -> None:
    for variant, conditioned in (("noplan", True), ("compact", True), ("naive", False)):
        model = _model(variant).eval()
        a = _batch(model.cfg, b=1, length=model.cfg.span)
        b = a.clone()
        b["ego"] = b["ego"] + 1.0  # only the ego states differ: the frames (objects, grid) are the same
        ma, mb = _steps(model, a)["memory_tokens"], _steps(model, b)["memory_tokens"]
        assert (not torch.allclose(ma, mb)) == conditioned, variant


def test_compact_acts_on_the_quantised_prior() -> None:
    model = _model().eval()
    mem = torch.randn(16, model.memory.n_tokens, model.cfg.d_model)
    out = model.latent.prior_token(mem)
    code = out["code_p"]
    assert torch.allclose(out["z_p"], model.latent.vq.codebook[code], atol=1e-6)  # straight-through: mu + (c - mu)
    assert torch.allclose(out["token"], model.latent.to_token(model.latent.vq.codebook[code]))
    assert not torch.allclose(out["z_p"], out["mu_p"])  # the continuous mean is not what acts


def test_posterior_reads_the_future_trajectory() -> None:
    model = _model().eval()
    cfg = model.cfg
    mem = torch.randn(4, model.memory.n_tokens, cfg.d_model)
    g = torch.Generator().manual_seed(0)
    fut = torch.stack([torch.randint(0, cfg.n_accel_bins, (4, cfg.horizon), generator=g),
                       torch.randint(0, cfg.n_curv_bins, (4, cfg.horizon), generator=g)], -1).flatten(1)
    other = fut.clone()
    other[:, 0::2] = (other[:, 0::2] + 3) % cfg.n_accel_bins
    a = model.latent.posterior_terms(mem, fut, sample=False)["mu_q"]
    b = model.latent.posterior_terms(mem, other, sample=False)["mu_q"]
    assert not torch.allclose(a, b)


def test_backbone_positions_are_scaled_by_the_compression_ratio() -> None:
    model = _model()
    cfg = model.cfg
    pos = model.memory.positions
    assert not torch.equal(pos, torch.arange(len(pos), dtype=pos.dtype))  # compressed tokens skip positions
    oldest_level_tokens = cfg.memory_layout()[-1][1]
    assert torch.equal(model.memory.positions[:oldest_level_tokens * cfg.n_cam],
                       compressed_positions(cfg.n_cam, cfg.n_img, oldest_level_tokens, cfg.memory_layout()[-1][2]))
    assert torch.allclose(model.backbone.rot[: len(pos)], rope_rotation(pos, cfg.d_model // cfg.n_heads))


def test_qformer_uses_token_positions() -> None:
    """With RoPE a Q-former tells token order apart; attention alone is blind to a permutation of its keys."""
    model = _model().eval()
    comp = model.memory.compressors[0]
    x = torch.randn(2, model.cfg.n_cam * model.cfg.n_img, model.cfg.d_model)
    cond = torch.randn(2, 2, model.cfg.d_model)
    perm = torch.randperm(x.shape[1])
    with torch.no_grad():
        assert not torch.allclose(comp(x, cond), comp(x[:, perm], cond), atol=1e-5)
    assert torch.allclose(comp.rot_q, rope_rotation(compressed_positions(
        model.cfg.n_cam, model.cfg.n_img, model.cfg.levels[0][1], model.cfg.ratios[0]), comp.head_dim))


def test_mmdit_streams_have_separate_weights() -> None:
    model = _model()
    for comp in model.memory.compressors:
        for blk in comp.blocks:
            for mods in (blk.qkv, blk.out, blk.mlp, blk.ln1, blk.ln2):
                p0, p1 = list(mods[0].parameters()), list(mods[1].parameters())
                assert all(a.data_ptr() != b.data_ptr() for a, b in zip(p0, p1, strict=True))
                if mods is not blk.ln1 and mods is not blk.ln2:  # norms start equal (ones, zeros)
                    assert any(not torch.equal(a, b) for a, b in zip(p0, p1, strict=True) if a.dim() > 1)


def test_time_and_camera_embeddings_reach_the_memory() -> None:
    model = _model().eval()
    batch = _batch(model.cfg, b=1, length=model.cfg.span)
    base = _steps(model, batch)["memory_tokens"]
    for name in ("memory.age.weight", "memory.sensor", "memory.frame_time.proj.0.weight"):
        other = _model().eval()
        param = dict(other.named_parameters()).get(name)
        if param is None:  # the time embedding's first layer has another name: take its first matrix
            param = next(p for n, p in other.named_parameters() if n.startswith("memory.frame_time") and p.dim() > 1)
        with torch.no_grad():
            param.add_(0.5)
        assert not torch.allclose(_steps(other, batch)["memory_tokens"], base), name
