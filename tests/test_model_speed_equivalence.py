"""The training-speed changes compute what the straightforward model computed: losses and every gradient.

The reference below is the model's arithmetic before those changes, kept here (not in the package): RoPE as
two strided rotations and a stack, every Q-former block computing both streams in full (the context
stream's last outputs discarded), every backbone position through every block (only the last 2H are read),
the memory gathered as whole FIFOs for every step and then selected, and a zero state filled for every step. The grid's patch convolution is computed by the convolution itself. The package's fast paths are
patched out for the reference pass.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from test_model_latent import TINY, _batch

from compact_agent.model import backbone as bb
from compact_agent.model import frames as fr
from compact_agent.model import latent as lt
from compact_agent.model import memory as mm
from compact_agent.model.backbone import CompactVA, compute_bc_loss
from compact_agent.model.config import VARIANTS, CompactVAConfig

torch.set_num_threads(1)


def ref_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    x1, x2 = x[..., 0::2], x[..., 1::2]
    return torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).flatten(-2)


def ref_joint_forward(self: mm.JointAttentionBlock, xs: list[torch.Tensor],
                      ropes: list[tuple[torch.Tensor, torch.Tensor]]) -> list[torch.Tensor]:
    qs, ks, vs, sizes = [], [], [], []
    for i, x in enumerate(xs):
        n, t, d = x.shape
        q, k, v = self.qkv[i](self.ln1[i](x)).view(n, t, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)
        cos, sin = ropes[i]
        qs.append(ref_rope(q, cos, sin))
        ks.append(ref_rope(k, cos, sin))
        vs.append(v)
        sizes.append(t)
    att = F.scaled_dot_product_attention(torch.cat(qs, 2), torch.cat(ks, 2), torch.cat(vs, 2))
    outs = []
    for i, (x, a) in enumerate(zip(xs, att.split(sizes, dim=2), strict=True)):
        x = x + self.out[i](a.transpose(1, 2).flatten(2))
        outs.append(x + self.mlp[i](self.ln2[i](x)))
    return outs


def ref_qformer_forward(self: mm.QFormer, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
    n = x.shape[0]
    zeros = torch.zeros(cond.shape[1], self.rot_in.shape[1])
    ropes = [(self.rot_q[..., 0], self.rot_q[..., 1]),
             (torch.cat([self.rot_in[..., 0], zeros + 1]), torch.cat([self.rot_in[..., 1], zeros]))]
    streams = [self.queries.expand(n, -1, -1), torch.cat([x, cond], dim=1)]
    for blk in self.blocks:
        streams = ref_joint_forward(blk, streams, ropes)
    return self.ln(streams[0])


def ref_causal_forward(self: bb.CausalBlock, x: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    n, s, d = x.shape
    q, k, v = self.qkv(self.ln1(x)).view(n, s, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)
    cos, sin = rot[..., 0], rot[..., 1]
    a = F.scaled_dot_product_attention(ref_rope(q, cos, sin), ref_rope(k, cos, sin), v, is_causal=True)
    x = x + self.out(a.transpose(1, 2).flatten(2))
    return x + self.mlp(self.ln2(x))


def ref_backbone_forward(self: bb.Backbone, x: torch.Tensor, tail: int | None = None) -> torch.Tensor:
    rot = self.rot[: x.shape[1]]
    for blk in self.blocks:
        x = ref_causal_forward(blk, x, rot)
    h = self.ln_f(x)  # every position through every block; the heads read the last `tail`
    return h if tail is None else h[:, -tail:]


def ref_replay(stored: torch.Tensor, new: torch.Tensor, start: torch.Tensor, offset: torch.Tensor,
               times: torch.Tensor | None = None) -> torch.Tensor:
    b, length, c = stored.shape[:3]
    t = torch.arange(length) if times is None else times
    start, offset = start[:, t], offset[:, t]
    ages = torch.arange(c - 1, -1, -1)
    n_new = (offset + 1)[..., None]
    use_new = ages < n_new
    bi = torch.arange(b)[:, None, None]
    from_new = new[bi, (t[None, :, None] - ages).clamp(min=0)]
    from_old = stored[bi, start[..., None], (c - 1 - (ages - n_new)).clamp(0, c - 1)]
    return torch.where(use_new.view(*use_new.shape, *([1] * (stored.dim() - 3))), from_new, from_old)


def ref_pool_forward(self: lt.AttentionPool, x: torch.Tensor) -> torch.Tensor:
    """Attention pooling as written before the factored form: keys and values for every token."""
    n, m, d = x.shape
    k, v = self.kv(self.ln(x)).view(n, m, 2, self.h, d // self.h).permute(2, 0, 3, 1, 4)
    q = self.q.view(1, -1, self.h, d // self.h).transpose(1, 2).expand(n, -1, -1, -1)
    return self.out(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(2))


def ref_patchify(self: fr.FrameTokenizer, grid: torch.Tensor) -> torch.Tensor:
    """The grid patches as the stride-p convolution itself."""
    return self.patch(grid).flatten(2).transpose(1, 2)


def _loss_and_grads(model: CompactVA, batch: object, reference: bool,
                    monkeypatch: pytest.MonkeyPatch) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    with monkeypatch.context() as mp:
        if reference:
            steps = CompactVA.steps
            mp.setattr(mm.QFormer, "forward", ref_qformer_forward)
            mp.setattr(bb.Backbone, "forward", ref_backbone_forward)
            mp.setattr(lt.AttentionPool, "forward", ref_pool_forward)
            mp.setattr(fr.FrameTokenizer, "patchify", ref_patchify)
            mp.setattr(bb, "replay", ref_replay)
            # The whole-FIFO path (every step's memory built, then the decoded steps selected).
            mp.setattr(CompactVA, "steps", lambda self, *a, next_state=True, **kw: steps(self, *a, **kw))
        torch.manual_seed(1)  # the posterior's sample and the codebook restart draw from the global RNG
        model.zero_grad(set_to_none=True)
        out = compute_bc_loss(model, batch, action_weight=0.5)
        out.pop("codebook", None)  # the codes picked, for update_codebook: compared through the loss terms
        out["loss"].backward()
    grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    return {k: v.detach() for k, v in out.items()}, grads


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("layers", [1, 2])
def test_bc_loss_and_gradients_equal_the_reference(variant: str, layers: int,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = CompactVAConfig.small(variant, **{**TINY, "n_layers": layers}, qformer_layers=layers, codebook_restart=0.0)
    torch.manual_seed(0)
    model = CompactVA(cfg).train()
    length = cfg.span + 4
    batch = _batch(cfg, b=3, length=length)
    g = torch.Generator().manual_seed(3)
    # Slices re-initialised mid-way from stored (non-empty) states, and steps that do not count.
    batch["is_init"] = torch.rand(3, length, generator=g) < 0.2
    for k, (shape, dt) in model.state_spec().items():
        batch[k] = (torch.randint(0, cfg.span, (3, length, *shape), generator=g) if dt == torch.int64
                    else torch.randn(3, length, *shape, generator=g)).to(dt)
    batch["loss_mask"] = torch.rand(3, length, generator=g) < 0.6
    fast, g_fast = _loss_and_grads(model, batch, False, monkeypatch)
    ref, g_ref = _loss_and_grads(model, batch, True, monkeypatch)
    for k in ref:
        assert torch.allclose(fast[k], ref[k], rtol=1e-5, atol=1e-6), (k, fast[k], ref[k])
    assert g_fast.keys() == g_ref.keys()  # the same parameters get gradients (None stays None)
    for n in g_ref:
        assert torch.allclose(g_fast[n], g_ref[n], rtol=1e-4, atol=1e-6), n


def test_bc_loss_without_stored_states_equals_the_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = CompactVAConfig.small("compact", **TINY, codebook_restart=0.0)
    torch.manual_seed(0)
    model = CompactVA(cfg).train()
    batch = _batch(cfg, b=2, length=cfg.span + 3)  # no state entries: the expanded empty memory
    fast, g_fast = _loss_and_grads(model, batch, False, monkeypatch)
    ref, g_ref = _loss_and_grads(model, batch, True, monkeypatch)
    assert torch.allclose(fast["loss"], ref["loss"], rtol=1e-5, atol=1e-6)
    assert all(torch.allclose(g_fast[n], g_ref[n], rtol=1e-4, atol=1e-6) for n in g_ref)


def test_next_state_false_needs_decode() -> None:
    model = CompactVA(CompactVAConfig.small("compact", **TINY)).eval()
    batch = _batch(model.cfg, length=3)
    obs = {k: batch[k] for k in ("ego", "objects", "grid")}
    state = {k: v[:, None].expand(2, 3, *v.shape[1:]) for k, v in model.initial_state(2).items()}
    with pytest.raises(ValueError, match="next_state=False needs decode"):
        model.steps(obs, state, torch.zeros(2, 3, dtype=torch.bool), next_state=False)


@pytest.mark.parametrize("n_queries, heads", [(1, 2), (3, 4)])
def test_factored_attention_pool_equals_keys_and_values(n_queries: int, heads: int) -> None:
    torch.manual_seed(0)
    pool = lt.AttentionPool(32, heads, n_queries)
    with torch.no_grad():
        pool.q.normal_()  # queries of ordinary size, not the 0.02 init, so the softmax is far from uniform
    x = torch.randn(5, 7, 32, requires_grad=True)
    fast = pool(x)
    ref = ref_pool_forward(pool, x)
    assert fast.shape == (5, n_queries, 32)
    assert torch.allclose(fast, ref, rtol=1e-5, atol=1e-6)
    (g_fast,) = torch.autograd.grad(fast.square().sum(), x)
    (g_ref,) = torch.autograd.grad(ref.square().sum(), x)
    assert torch.allclose(g_fast, g_ref, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("grid_shape, n_img, x_hw", [((2, 32, 32), 16, (32, 32)), ((3, 12, 20), 60, (12, 20)),
                                                   ((2, 32, 32), 64, (35, 38))])
def test_patchify_equals_the_patch_convolution(grid_shape: tuple[int, int, int], n_img: int,
                                               x_hw: tuple[int, int]) -> None:
    """Patches as one matrix product equal the stride-p convolution (values and gradients), also for an input
    whose H or W is not a multiple of p (the convolution drops the remainder)."""
    cfg = CompactVAConfig.small("compact", **{**TINY, "grid_shape": grid_shape, "n_img": n_img,
                                              "levels": ((2, 4), (2, 2), (4, 1))})
    tok = fr.FrameTokenizer(cfg)
    x = torch.randn(5, grid_shape[0], *x_hw, requires_grad=True)
    fast, ref = tok.patchify(x), ref_patchify(tok, x)
    assert fast.shape == ref.shape and torch.allclose(fast, ref, atol=1e-5)
    w = torch.randn_like(ref)
    g_fast = torch.autograd.grad((fast * w).sum(), [x, tok.patch.weight, tok.patch.bias])
    g_ref = torch.autograd.grad((ref * w).sum(), [x, tok.patch.weight, tok.patch.bias])
    for a, b in zip(g_fast, g_ref, strict=True):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-5)
