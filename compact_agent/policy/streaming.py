"""Fast streaming inference for the gym-facing steppers: one decision per call with the fewest torch ops.

`StreamingDecider` computes exactly what `CompactVA.steps` computes for one step of N episodes (the same
recurrent state, the same logits up to float rounding; tests/test_streaming.py checks 1e-5 over whole
episodes), but:

* per decision only the new frame is tokenized and compressed (one frame through the Q-former cascade), the
  FIFOs of every level are carried as they are, and the backbone runs over the cached memory;
* everything that depends on the weights alone is computed once at construction: the Q-formers' query
  streams (their queries, keys and values never change), the levels' time tokens and their keys and values,
  the sensor + age embeddings of every memory slot, the RoPE tables as cos/sin rows with the pair rotation
  folded into the key projection (one matmul gives k and its rotated partner), the prior's pooled query;
* the backbone's last block runs only at the decision position (the only one whose output is read), the
  ego-history features of a state are computed once when it arrives, not at every step it stays in the FIFO;
* it runs under `torch.inference_mode`; with `trace=True` the decision is also traced (`torch.jit.trace`,
  one graph per batch size and memory phase, about 0.1 s each), which removes most of Python's share of it;
  with `compile=True` (opt-in) the full-memory decision is `torch.compile`d (inductor, one graph per batch
  size; the first full-memory decision compiles, which took 10 s to 2 min on our 2-core CPU).

The dense (raw-frame) variants take the same path without the Q-formers: every optimisation here that is
not about compression applies to them alike, so dense vs compact latencies compare the methods.
The recurrent baselines (`lstm`, `gru`) take the same path with their RNN step in place of the memory: the
new frame's pooling, one step of the LSTMModule's (GRUModule's) own `nn.LSTM` (`nn.GRU`) called directly
(the TensorDict wrapping cost more than the cell), the hidden state carried as the FIFOs are; `compile=True`
leaves their decision eager.
The weights are read at construction: a model trained further afterwards needs a new decider.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, cast

import torch
import torch.nn.functional as F
from torch import nn

from compact_agent.model.backbone import CompactVA
from compact_agent.model.memory import QFormer, apply_rope


def _rotate_pairs_weight(w: torch.Tensor) -> torch.Tensor:
    """Rows of W (or entries of a bias) such that (P W) x = rot90(W x) per RoPE pair: (x0, x1) -> (-x1, x0)."""
    out = torch.empty_like(w)
    out[0::2] = -w[1::2]
    out[1::2] = w[0::2]
    return out


def _cos_sin_rows(rot: torch.Tensor, n_heads: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`rope_rotation` tables [T, hd/2, 2] -> cos, sin [T, n_heads * hd] in the layout of a d-wide projection."""
    cos = rot[..., 0].repeat_interleave(2, dim=-1).repeat(1, n_heads)
    sin = rot[..., 1].repeat_interleave(2, dim=-1).repeat(1, n_heads)
    return cos.contiguous(), sin.contiguous()


class _Level:
    """The constants of one Q-former level (qformer_layers == 1): its query stream and time token precomputed."""

    def __init__(self, comp: QFormer, time_tok: torch.Tensor, n_heads: int, ego: bool) -> None:
        blk: Any = comp.blocks[0]
        d = comp.queries.shape[1]
        h, hd = n_heads, d // n_heads
        self.h, self.hd, self.d = h, hd, d
        nq = comp.queries.shape[0]
        # Query stream: the learned queries never change, so their q, k, v are constants (as the reference
        # computes them: LayerNorm, projection, RoPE at the queries' positions).
        qkv = blk.qkv[0](blk.ln1[0](comp.queries)).view(nq, 3, h, hd).permute(1, 2, 0, 3)  # [3, h, nq, hd]
        qk = apply_rope(qkv[:2], comp.rot_q)
        self.q0 = qk[0][None].contiguous()  # [1, h, nq, hd]
        self.k0 = qk[1][None].contiguous()
        self.v0 = qkv[2][None].contiguous()
        self.x0 = comp.queries.detach().clone()  # residual of the query stream [nq, d]
        # Context stream: keys and values of [frame tokens, ego token]; the time token's are constants.
        ln = blk.ln1[1]
        lin = cast(nn.Linear, blk.qkv[1])
        wk, wv = lin.weight[d:2 * d], lin.weight[2 * d:]
        bk, bv = lin.bias[d:2 * d], lin.bias[2 * d:]
        self.ln_w, self.ln_b, self.ln_eps = ln.weight, ln.bias, ln.eps
        self.w_ctx = torch.cat([wk, _rotate_pairs_weight(wk), wv]).contiguous()  # [3d, d]: k, rot90(k), v
        self.b_ctx = torch.cat([bk, _rotate_pairs_weight(bk), bv]).contiguous()
        ht = ln(time_tok[None])
        self.kt = F.linear(ht, wk, bk).view(1, 1, h, hd).transpose(1, 2).contiguous()  # angle 0: unrotated
        self.vt = F.linear(ht, wv, bv).view(1, 1, h, hd).transpose(1, 2).contiguous()
        rots = comp.rot_in
        if ego:  # the ego token carries no token-axis position: angle 0 (cos 1, sin 0)
            rots = torch.cat([rots, torch.stack([torch.ones_like(rots[:1, :, 0]),
                                                 torch.zeros_like(rots[:1, :, 0])], -1)])
        self.cos, self.sin = _cos_sin_rows(rots, h)
        self.out_w, self.out_b = blk.out[0].weight, blk.out[0].bias
        self.ln2_w, self.ln2_b, self.ln2_eps = blk.ln2[0].weight, blk.ln2[0].bias, blk.ln2[0].eps
        m = blk.mlp[0]
        self.m1_w, self.m1_b, self.m2_w, self.m2_b = m[0].weight, m[0].bias, m[2].weight, m[2].bias
        self.lnf_w, self.lnf_b, self.lnf_eps = comp.ln.weight, comp.ln.bias, comp.ln.eps

    def __call__(self, x: torch.Tensor, ego: torch.Tensor | None) -> torch.Tensor:
        """x [N, t, d] (the previous level's output for this frame), ego [N, d] -> this level's [N, nq, d]."""
        n, d, h, hd = x.shape[0], self.d, self.h, self.hd
        ctx = x if ego is None else torch.cat([x, ego[:, None]], dim=1)
        t = ctx.shape[1]
        kkv = F.linear(F.layer_norm(ctx, (d,), self.ln_w, self.ln_b, self.ln_eps), self.w_ctx, self.b_ctx)
        ka, kb, v = kkv.split(d, dim=-1)
        k = torch.addcmul(ka * self.cos, kb, self.sin)
        keys = torch.cat([self.k0.expand(n, -1, -1, -1), k.view(n, t, h, hd).transpose(1, 2),
                          self.kt.expand(n, -1, -1, -1)], dim=2)
        vals = torch.cat([self.v0.expand(n, -1, -1, -1), v.view(n, t, h, hd).transpose(1, 2),
                          self.vt.expand(n, -1, -1, -1)], dim=2)
        att = F.scaled_dot_product_attention(self.q0.expand(n, -1, -1, -1), keys, vals)
        y = self.x0 + F.linear(att.transpose(1, 2).flatten(2), self.out_w, self.out_b)
        hy = F.layer_norm(y, (d,), self.ln2_w, self.ln2_b, self.ln2_eps)
        y = y + F.linear(F.gelu(F.linear(hy, self.m1_w, self.m1_b)), self.m2_w, self.m2_b)
        return F.layer_norm(y, (d,), self.lnf_w, self.lnf_b, self.lnf_eps)


class StreamingDecider:
    """N episodes' memories and one fast decision per call (see the module docstring); `state` is the
    reference recurrent state (`CompactVA.state_spec` layout), equal to what `CompactVA.steps` carries."""

    def __init__(self, model: CompactVA, n: int = 1, trace: bool = False, compile: bool = False) -> None:
        if n < 1:
            raise ValueError(f"n={n!r}: expected >= 1 episodes")
        if trace and compile:
            raise ValueError("trace=True and compile=True: expected at most one of them")
        self.model = model.eval()
        self.n = n
        self.recurrent = model.cfg.recurrent
        # torch.compile's full graph does not take the RNN cell: the recurrent variants stay eager.
        self.compile = compile and not self.recurrent
        # torch.compile runs under no_grad with ordinary tensors: fed inference-mode tensors, its graphs gave
        # wrong decisions in our runs (torch 2.13, CPU).
        self._mode: Any = torch.no_grad if self.compile else torch.inference_mode
        with self._mode():
            self._build()
            self._bufs, self._ego_feat = self._empty(n)
        self._seen = [0] * n  # frames seen per episode (mem_step), mirrored in Python for the validity masks
        self.trace = trace
        self._traces: dict[tuple[int, bool], Any] = {}  # (rows, memory full) -> traced decision
        self._compiled: dict[int, Any] = {}  # rows -> torch.compile'd decision (memory full)

    # ------------------------------------------------------------------ constants
    def _build(self) -> None:
        m: Any = self.model
        cfg = m.cfg
        d, h = cfg.d_model, cfg.n_heads
        self.d, self.h, self.hd = d, h, d // h
        dev = m.bos.device
        tok: Any = m.tokenizer
        self.t_w1, self.t_b1 = tok.obj_mlp[0].weight, tok.obj_mlp[0].bias
        self.t_w2, self.t_b2 = tok.obj_mlp[2].weight, tok.obj_mlp[2].bias
        self.absent = tok.absent
        n_obj = cfg.n_objects
        self.obj_add = (tok.obj_slot[:n_obj] + tok.sensor[0]).contiguous()
        pad = cfg.n_img - n_obj
        self.obj_pad = ((tok.absent + tok.obj_slot[n_obj:]) + tok.sensor[0])[None].contiguous() if pad else None
        self.patch_w = tok.patch.weight.flatten(1).contiguous()
        self.patch_b = (tok.patch.bias + tok.sensor[1]).contiguous()
        enc: Any = m.ego_enc
        self.ego_periods = torch.logspace(math.log10(2.0), math.log10(200.0), enc.n_freq, device=dev)
        self.e_w1, self.e_b1 = enc.proj[0].weight, enc.proj[0].bias
        self.e_w2, self.e_b2 = enc.proj[2].weight, enc.proj[2].bias
        self.ego_width = cfg.ego_dim * (2 * enc.n_freq + 1) + 1
        mem: Any = m.memory
        self.raw = cfg.raw
        self.qformer_ego = cfg.qformer_ego
        self.levels: list[_Level] | None = None
        # The carried state tensors, in this order: each level's FIFO, or the RNN's hidden (and cell) state.
        self.buf_keys = list(mem.state_keys) if cfg.recurrent else [f"mem_l{k}" for k in range(len(mem.layout))]
        self.rnn_cell: Any = (getattr(mem.rnn, "lstm", None) or getattr(mem.rnn, "gru", None)) if cfg.recurrent else None
        if not cfg.raw and not cfg.recurrent:
            if cfg.qformer_layers == 1:
                times = mem.frame_time(mem.entry_age.to(torch.float32) * cfg.dt)
                self.levels = [_Level(cast(QFormer, c), times[k], h, cfg.qformer_ego)
                               for k, c in enumerate(mem.compressors)]
        # Memory slots the backbone reads: level k shows FIFO entries C_k-1-age for its ages, oldest first,
        # always an evenly strided slice; each slot gets its sensor + age embedding (one table per level).
        self.slot_slices: list[slice] = []
        self.slot_tables: list[torch.Tensor] = []
        self.slot_ages: list[torch.Tensor] = []
        for k, (_, mk, _) in enumerate(mem.layout if not cfg.recurrent else []):
            ages = mem.slot_ages(k)
            idx = (mem.buffer_lengths[k] - 1 - ages).tolist()
            step = idx[1] - idx[0] if len(idx) > 1 else 1
            if any(b - a != step for a, b in zip(idx, idx[1:], strict=False)) or step < 1:
                raise ValueError(f"level {k}: memory slots {idx} are not an evenly strided slice")
            self.slot_slices.append(slice(idx[0], idx[-1] + 1, step))
            table = mem.sensor[None, :, None, :] + mem.age(ages)[:, None, None, :]  # [A, n_cam, 1, d]
            self.slot_tables.append(table.expand(-1, -1, mk, -1).reshape(len(idx), cfg.n_cam * mk, d).contiguous())
            self.slot_ages.append(ages)
        self.empty: Any = None if cfg.recurrent else mem.empty
        self.span = cfg.span
        self.n_mem = mem.n_tokens
        # Latent: the prior's pooled query and its key-bias shift are constants of the weights.
        lat: Any = m.latent
        self.latent = lat
        if lat is not None:
            pool = lat.prior.pool
            ph, phd = pool.h, d // pool.h
            wk = pool.kv.weight[:d].view(ph, phd, d)
            bk = pool.kv.bias[:d].view(ph, phd)
            q = pool.q.view(-1, ph, phd)
            self.p_wqT = torch.einsum("qhe,hed->qhd", q, wk).flatten(0, 1).T.contiguous()
            self.p_shift = torch.einsum("qhe,he->qh", q, bk).flatten()
            self.p_wv = pool.kv.weight[d:].view(ph, phd, d)
            self.p_bv = pool.kv.bias[d:].view(ph, phd)
            self.p_scale = phd**-0.5
            self.p_h = ph
        # Backbone: blocks before the last run as they are; the last one only at the decision position.
        bb: Any = m.backbone
        s = self.n_mem + 2
        blk: Any = bb.blocks[-1]
        wq, wk, wv = blk.qkv.weight[:d], blk.qkv.weight[d:2 * d], blk.qkv.weight[2 * d:]
        bq, bk, bv = blk.qkv.bias[:d], blk.qkv.bias[d:2 * d], blk.qkv.bias[2 * d:]
        self.b_w_kv = torch.cat([wk, _rotate_pairs_weight(wk), wv]).contiguous()
        self.b_b_kv = torch.cat([bk, _rotate_pairs_weight(bk), bv]).contiguous()
        self.b_w_q = torch.cat([wq, _rotate_pairs_weight(wq)]).contiguous()
        self.b_b_q = torch.cat([bq, _rotate_pairs_weight(bq)]).contiguous()
        self.b_cos, self.b_sin = _cos_sin_rows(bb.rot[:s], h)
        self.b_rot = bb.rot[:s]
        self.b_blk = blk
        self.b_early = list(bb.blocks[:-1])

    def _empty(self, n: int) -> tuple[list[torch.Tensor], torch.Tensor]:
        st = self.model.initial_state(n)
        bufs = [st[k] for k in self.buf_keys]
        ego = torch.zeros(n, self.model.cfg.ego_history, self.ego_width, device=self.model.bos.device)
        return bufs, ego

    # ------------------------------------------------------------------ state
    @property
    def state(self) -> dict[str, torch.Tensor]:
        """The recurrent state in the reference layout (`mem_l{k}` or the RNN's `rnn_h` / `rnn_c`, `mem_ego`,
        `mem_step`), batch dim first."""
        e = self.model.cfg.ego_dim
        w = self.ego_width
        out = {k: b.clone() for k, b in zip(self.buf_keys, self._bufs, strict=True)}
        out["mem_ego"] = self._ego_feat[..., w - 1 - e: w - 1].clone()
        out["mem_step"] = torch.tensor(self._seen, dtype=torch.int64, device=self.model.bos.device)[:, None]
        return out

    def reset(self, slot: int | None = None) -> None:
        """Forget episode `slot`'s memory (all episodes with None)."""
        with self._mode():
            if slot is None:
                self._bufs, self._ego_feat = self._empty(self.n)
                self._seen = [0] * self.n
                return
            if not 0 <= slot < self.n:
                raise ValueError(f"slot={slot!r}: expected 0..{self.n - 1}")
            for b in self._bufs:
                b[slot] = 0.0
            self._ego_feat[slot] = 0.0
            self._seen[slot] = 0

    # ------------------------------------------------------------------ decision
    def decide(self, obs: dict[str, torch.Tensor], slots: list[int] | None = None) -> torch.Tensor:
        """One decision for the episodes `slots` (all with None) from obs tensors [n, ...]: logits [n, n_accel]."""
        rows = list(range(self.n)) if slots is None else list(slots)
        everyone = rows == list(range(self.n))
        with self._mode():
            if everyone:
                bufs, ego_feat = self._bufs, self._ego_feat
            else:
                idx = torch.as_tensor(rows, device=self.model.bos.device)
                bufs, ego_feat = [b[idx] for b in self._bufs], self._ego_feat[idx]
            seen = [self._seen[r] + 1 for r in rows]
            # Masks for memory slots before the episode began: only while some memory is still filling.
            if min(seen) >= self.span or self.recurrent:  # an RNN has no memory slots to mask
                valid: list[torch.Tensor] | None = None
            else:
                n_seen = torch.as_tensor(seen, device=self.model.bos.device)
                valid = [(a[None, :] < n_seen[:, None])[:, :, None, None] for a in self.slot_ages]
            logits, new_bufs, new_ego = self._run(obs["ego"], obs["objects"], obs["grid"], bufs, ego_feat, valid)
            if everyone:
                self._bufs, self._ego_feat = list(new_bufs), new_ego
            else:
                for b, nb in zip(self._bufs, new_bufs, strict=True):
                    b[idx] = nb
                self._ego_feat[idx] = new_ego
            for r in rows:
                self._seen[r] += 1
            return logits

    def _run(self, ego: torch.Tensor, objects: torch.Tensor, grid: torch.Tensor, bufs: list[torch.Tensor],
             ego_feat: torch.Tensor, valid: list[torch.Tensor] | None
             ) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        """The decision, eager or through its trace for this batch size and memory phase."""
        if (not self.trace and not self.compile) or (self.latent is not None and self.latent.intervention != "none"):
            return self._decide(ego, objects, grid, bufs, ego_feat, valid)
        if self.compile:
            if valid is not None:  # the first `span` decisions of an episode: eager (one graph only)
                return self._decide(ego, objects, grid, bufs, ego_feat, valid)
            rows = int(ego.shape[0])
            if rows not in self._compiled:
                def full(*a: Any) -> Any:
                    return self._decide(a[0], a[1], a[2], a[3], a[4], None)

                self._compiled[rows] = torch.compile(full, fullgraph=True, dynamic=False)
            logits, new_bufs, new_ego = self._compiled[rows](ego, objects, grid, bufs, ego_feat)
            return logits, list(new_bufs), new_ego
        args: tuple[Any, ...] = (ego, objects, grid, bufs, ego_feat) + (() if valid is None else (valid,))
        key = (int(ego.shape[0]), valid is None)
        fn = self._traces.get(key)
        if fn is None:
            fn = self._traces[key] = self._make_trace(args)
        out = fn(*args)
        return out[0], list(out[1]), out[2]

    def _make_trace(self, args: tuple[Any, ...]) -> Any:
        """torch.jit.trace of `_decide` for these shapes (Python branches are fixed by the key of `_run`)."""
        params = list(self.model.parameters())
        flags = [p.requires_grad for p in params]
        try:
            # A trace keeps the weights as constants, which it refuses while they require grad.
            for p in params:
                p.requires_grad_(False)
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch.jit.trace's deprecation notice
                if len(args) == 5:
                    def fn(*a: Any) -> Any:
                        return self._decide(a[0], a[1], a[2], a[3], a[4], None)
                else:
                    fn = self._decide
                return torch.jit.trace(fn, args, check_trace=False)
        finally:
            for p, f in zip(params, flags, strict=True):
                p.requires_grad_(f)

    def _decide(self, ego: torch.Tensor, objects: torch.Tensor, grid: torch.Tensor, bufs: list[torch.Tensor],
                ego_feat: torch.Tensor, valid: list[torch.Tensor] | None
                ) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        n, d = ego.shape[0], self.d
        if self.rnn_cell is not None:
            return self._decide_rnn(ego, objects, grid, bufs, ego_feat)
        ego_tok, frame, ego_feat = self._ego_and_frame(ego, objects, grid, ego_feat)
        # Memory: the new frame through the cascade, pushed into every level's FIFO.
        if self.raw:
            comps = [frame]
        elif self.levels is not None:
            comps, x = [], frame
            e = ego_tok if self.qformer_ego else None
            for lv in self.levels:
                x = lv(x, e)
                comps.append(x)
        else:
            memory: Any = self.model.memory
            comps = memory.compress(frame.view(n, self.model.cfg.n_cam, -1, d), ego_tok if self.qformer_ego else None)
        bufs = [torch.cat([b[:, 1:], c_[:, None]], dim=1) for b, c_ in zip(bufs, comps, strict=True)]
        mem_parts = []
        for k in reversed(range(len(bufs))):
            x = bufs[k][:, self.slot_slices[k]] + self.slot_tables[k]
            if valid is not None:
                x = torch.where(valid[k], x, self.empty[k])
            mem_parts.append(x.flatten(1, 2))
        mem = torch.cat(mem_parts, dim=1)
        # Intent: the prior's mean (VQ: its nearest code), as CompactVA.steps computes it.
        if self.latent is None:
            intent = self.model.bos.expand(n, -1)
        elif self.latent.intervention != "none":
            intent = self.latent.prior_token(mem)["token"]
        else:
            lat: Any = self.latent
            pool = lat.prior.pool
            hx = pool.ln(mem)
            pr = ((hx @ self.p_wqT + self.p_shift) * self.p_scale).softmax(dim=1)
            pooled = (pr.transpose(1, 2) @ hx).view(n, -1, self.p_h, d)
            pooled = pool.out((torch.einsum("nqhd,hed->nqhe", pooled, self.p_wv) + self.p_bv).flatten(2))
            mu = lat.prior.head(pooled[:, 0]).chunk(2, dim=-1)[0]
            if lat.vq is not None:
                code = torch.cdist(mu, lat.vq.codebook).argmin(dim=-1)
                cb = lat.vq.codebook[code]
                z = mu + (cb - mu)
            else:
                z = mu
            intent = lat.to_token(z)
        x = torch.cat([mem, ego_tok[:, None], intent[:, None]], dim=1)
        for blk in self.b_early:
            x = blk(x, self.b_rot)
        return self._last_block(x), bufs, ego_feat

    def _ego_and_frame(self, ego: torch.Tensor, objects: torch.Tensor, grid: torch.Tensor, ego_feat: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The ego-history token [N, d], the new frame's tokens [N, n_cam * n_img, d] and the ego FIFO after it."""
        n = ego.shape[0]
        # Ego-history token: this state's features once, then the FIFO of features (zeros = not seen yet).
        ang = 2 * math.pi * ego.unsqueeze(-1) / self.ego_periods
        sincos = torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1).flatten(1)  # the reference's layout
        entry = torch.cat([sincos, ego, ego.new_ones(n, 1)], dim=1)
        ego_feat = torch.cat([ego_feat[:, 1:], entry[:, None]], dim=1)
        ego_tok = F.linear(F.gelu(F.linear(ego_feat.flatten(1), self.e_w1, self.e_b1)), self.e_w2, self.e_b2)
        # Frame tokens: object rows (absent rows: one learned token), padding, grid patches; sensor added.
        present = objects[..., :1] > 0.5
        obj = F.linear(F.gelu(F.linear(objects[..., 1:], self.t_w1, self.t_b1)), self.t_w2, self.t_b2)
        obj = torch.where(present, obj, self.absent) + self.obj_add
        b_, c, hh, ww = grid.shape
        p = self.model.cfg.grid_patch
        hp, wp = hh // p, ww // p
        patches = grid[..., : hp * p, : wp * p].reshape(b_, c, hp, p, wp, p).permute(0, 2, 4, 1, 3, 5)
        g = F.linear(patches.reshape(n, hp * wp, c * p * p), self.patch_w, self.patch_b)
        parts = [obj] if self.obj_pad is None else [obj, self.obj_pad.expand(n, -1, -1)]
        frame = torch.cat([*parts, g], dim=1)  # [N, n_cam * n_img, d]
        return ego_tok, frame, ego_feat

    def _decide_rnn(self, ego: torch.Tensor, objects: torch.Tensor, grid: torch.Tensor, bufs: list[torch.Tensor],
                    ego_feat: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor], torch.Tensor]:
        """`lstm` / `gru`: the frame pooled, one RNN step from the carried state [N, layers, hidden], the
        backbone over [memory token, ego-history token, BOS]."""
        n = ego.shape[0]
        ego_tok, frame, ego_feat = self._ego_and_frame(ego, objects, grid, ego_feat)
        mem: Any = self.model.memory
        x = torch.cat([mem.pool(frame).flatten(1), ego_tok], dim=1)
        hidden = [b.transpose(0, 1).contiguous() for b in bufs]  # nn.LSTM / nn.GRU: [layers, N, hidden]
        y, new = self.rnn_cell(x[:, None], tuple(hidden) if len(hidden) == 2 else hidden[0])
        new_bufs = [t.transpose(0, 1) for t in (new if isinstance(new, tuple) else (new,))]
        seq = torch.stack([mem.out(y[:, 0]), ego_tok, self.model.bos.expand(n, -1)], dim=1)
        for blk in self.b_early:
            seq = blk(seq, self.b_rot)
        return self._last_block(seq), new_bufs, ego_feat

    def _last_block(self, x: torch.Tensor) -> torch.Tensor:
        """The backbone's last block at the decision position only, then the action head: [N, S, d] -> logits."""
        n, s = x.shape[:2]
        d, h, hd = self.d, self.h, self.hd
        blk: Any = self.b_blk
        hx = F.layer_norm(x, (d,), blk.ln1.weight, blk.ln1.bias, blk.ln1.eps)
        ka, kb, v = F.linear(hx, self.b_w_kv, self.b_b_kv).split(d, dim=-1)
        k = torch.addcmul(ka * self.b_cos, kb, self.b_sin)
        qa, qb = F.linear(hx[:, -1], self.b_w_q, self.b_b_q).split(d, dim=-1)
        q = torch.addcmul(qa * self.b_cos[-1], qb, self.b_sin[-1])
        # The last position attends to every position (causal): no mask.
        att = F.scaled_dot_product_attention(q.view(n, h, 1, hd), k.view(n, s, h, hd).transpose(1, 2),
                                             v.view(n, s, h, hd).transpose(1, 2))
        y = x[:, -1] + blk.out(att.view(n, d))
        y = y + blk.mlp(blk.ln2(y))
        bb: Any = self.model.backbone
        return bb.accel_head(bb.ln_f(y))
