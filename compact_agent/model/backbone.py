"""Causal transformer backbone and the whole COMPACT-VA model (tokenizers + memory + latent + backbone).

Sequence: [memory tokens (chronological), ego-history token, intent token (BOS for variants without one),
trajectory tokens so far]. The output at the intent position predicts a1 (the action), the output at
trajectory token i predicts token i+1 (teacher forcing); the value head reads the intent position.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from torch import nn

from compact_agent.model.config import CompactVAConfig
from compact_agent.model.frames import EgoHistoryEncoder, FrameTokenizer, mlp
from compact_agent.model.latent import IntentLatent, gaussian_kl
from compact_agent.model.memory import (
    HierarchicalMemory,
    apply_rope,
    replay,
    replay_slots,
    rope_rotation,
    segment_starts,
)
from compact_agent.model.recurrent import RecurrentMemory

OBS_KEYS: tuple[str, ...] = ("ego", "objects", "grid")


class CausalBlock(nn.Module):
    """Pre-LN transformer block; RoPE on q/k; causal SDPA without a materialised mask."""

    def __init__(self, d: int, n_heads: int, mlp_ratio: int) -> None:
        super().__init__()
        self.h = n_heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = mlp(d, mlp_ratio * d, d)

    def forward(self, x: torch.Tensor, rot: torch.Tensor, tail: int | None = None) -> torch.Tensor:
        """x [N, S, d], rot `rope_rotation` [S, hd/2, 2] -> [N, S, d].

        `tail`: only the last `tail` positions are read after this block, so only they query, and only they
        get the output projection and MLP (keys and values still come from every position) -> [N, tail, d].
        """
        n, s, d = x.shape
        hd = d // self.h
        if tail is None or tail >= s:
            qkv = self.qkv(self.ln1(x)).view(n, s, 3, self.h, hd).permute(2, 0, 3, 1, 4)
            qk, v = qkv.split([2, 1])  # split, not indexing: its backward concatenates instead of zero-filling
            q, k = apply_rope(qk, rot).unbind(0)  # q and k in one multiply
            a = F.scaled_dot_product_attention(q, k, v[0], is_causal=True)
        else:
            # Only the tail queries: projecting and rotating q at every position, then slicing, cost a third of
            # the projection, half the rotation and a zero-filled gradient for positions nobody reads.
            h = self.ln1(x)
            w, b = self.qkv.weight, self.qkv.bias
            q = F.linear(h[:, s - tail:], w[:d], b[:d]).view(n, tail, self.h, hd).transpose(1, 2)
            k, v = F.linear(h, w[d:], b[d:]).view(n, s, 2, self.h, hd).permute(2, 0, 3, 1, 4).unbind(0)
            # Causal for queries at positions s-tail..s-1 (SDPA's is_causal aligns a short query block to the
            # first keys, not the last).
            mask = torch.ones(tail, s, dtype=torch.bool, device=x.device).tril(s - tail)
            a = F.scaled_dot_product_attention(apply_rope(q, rot[s - tail:]), apply_rope(k, rot), v, attn_mask=mask)
            x = x[:, s - tail:]
        x = x + self.out(a.transpose(1, 2).flatten(2))
        return x + self.mlp(self.ln2(x))


class Backbone(nn.Module):
    """The shared causal transformer with trajectory-token embeddings, token heads and the value head."""

    rot: torch.Tensor  # buffer (declared for type checkers)

    def __init__(self, cfg: CompactVAConfig, positions: torch.Tensor) -> None:
        super().__init__()
        d = cfg.d_model
        self.head_dim = d // cfg.n_heads
        self.accel_emb = nn.Embedding(cfg.n_accel_bins, d)
        self.curv_emb = nn.Embedding(cfg.n_curv_bins, d)
        self.blocks = nn.ModuleList(CausalBlock(d, cfg.n_heads, cfg.mlp_ratio) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(d)
        self.accel_head = nn.Linear(d, cfg.n_accel_bins)
        self.curv_head = nn.Linear(d, cfg.n_curv_bins)
        self.value_head = mlp(d, d, 1)
        self.register_buffer("rot", rope_rotation(positions, self.head_dim), persistent=False)

    def embed_traj(self, traj: torch.Tensor) -> torch.Tensor:
        """Interleaved tokens [N, n] (even: accel, odd: curvature) -> [N, n, d], separate tables."""
        n = traj.shape[1]
        out = torch.empty(*traj.shape, self.accel_emb.embedding_dim, device=traj.device,
                          dtype=self.accel_emb.weight.dtype)
        out[:, 0::2] = self.accel_emb(traj[:, 0::2])
        if n > 1:
            out[:, 1::2] = self.curv_emb(traj[:, 1::2])
        return out

    def forward(self, x: torch.Tensor, tail: int | None = None) -> torch.Tensor:
        """Token sequence [N, S, d] at positions 0..S-1 of the fixed layout -> hidden states [N, S, d].

        `tail`: return only the last `tail` positions [N, tail, d] (the ones heads read); the last block then
        computes only those (the same values as the full pass, which a causal model allows).
        """
        rot = self.rot[: x.shape[1]]
        last = len(self.blocks) - 1
        for i, blk in enumerate(self.blocks):
            x = blk(x, rot, tail if i == last else None)
        return self.ln_f(x if tail is None else x[:, -tail:])


class CompactVA(nn.Module):
    """The whole policy network. `steps` runs any number of steps given the state stored before each."""

    def __init__(self, cfg: CompactVAConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.tokenizer = FrameTokenizer(cfg)
        self.ego_enc = EgoHistoryEncoder(cfg)
        # Modules are built in this order (memory, latent, BOS, backbone): it fixes which random draws each
        # one's initial weights take, so a seeded model is the same as before the recurrent variants existed.
        self.memory: HierarchicalMemory | RecurrentMemory
        if cfg.recurrent:
            # lstm / gru: one memory token (the RNN's output), then the same tail as every variant.
            self.memory = RecurrentMemory(cfg)
            positions = torch.arange(3 + 2 * cfg.horizon, dtype=torch.float32)
        else:
            self.memory = HierarchicalMemory(cfg)
            base = float(cfg.span * cfg.n_cam * cfg.n_img)  # first position after the uncompressed frames
            tail = base + torch.arange(2 + 2 * cfg.horizon, dtype=torch.float32)
            positions = torch.cat([self.memory.positions, tail])
        self.latent = IntentLatent(cfg) if cfg.intent != "none" else None
        self.bos = nn.Parameter(torch.randn(cfg.d_model) * 0.02)
        self.backbone = Backbone(cfg, positions)

    # ------------------------------------------------------------------ state
    def state_spec(self) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
        """Recurrent state entries: name -> (shape without batch dims, dtype)."""
        spec: dict[str, tuple[tuple[int, ...], torch.dtype]] = {}
        if isinstance(self.memory, RecurrentMemory):
            for name, hshape in self.memory.state_shapes().items():
                spec[name] = (hshape, torch.float32)
        else:
            for k, shape in enumerate(self.memory.buffer_shapes()):
                spec[f"mem_l{k}"] = (shape, torch.float32)
        spec["mem_ego"] = ((self.cfg.ego_history, self.cfg.ego_dim), torch.float32)
        spec["mem_step"] = ((1,), torch.int64)
        return spec

    def initial_state(self, *batch: int) -> dict[str, torch.Tensor]:
        """The empty memory (what the primer writes at reset)."""
        dev = self.bos.device
        return {k: torch.zeros(*batch, *s, dtype=dt, device=dev) for k, (s, dt) in self.state_spec().items()}

    # ------------------------------------------------------------------ forward
    def steps(self, obs: dict[str, torch.Tensor], state: dict[str, torch.Tensor], is_init: torch.Tensor,
              traj: torch.Tensor | None = None, last_only: bool = False,
              decode: torch.Tensor | None = None, next_state: bool = True) -> dict[str, torch.Tensor]:
        """Run B sequences of L steps. obs [B, L, ...]; state [B, L, ...] = state stored before each step;
        is_init [B, L] bool (re-load the stored state there; step 0 always loads it).

        Over ~80 lines on purpose: every caller (BC, PPO, the reference acting path) goes through this one pass,
        and the modes below only choose which steps decode; split per mode, the memory update and the state
        bookkeeping they share would be written once per mode.

        Returns accel_logits [B, L, n_accel], value [B, L], the decision features `features` [B, L, d] that
        the action and value heads read, next-state entries `next_<name>` [B, L, ...],
        memory tokens and latent terms; with traj [B, L, 2H] also teacher-forced logits of every token.
        `last_only`: compress all L frames but decide only at the last step (outputs have L = 1); this is
        "recompute the memory from the stored frames" for one decision.
        `decode` [B, L] bool: compress every frame but run the latent and backbone only where True (the
        steps a loss counts); the decision outputs are then flat over those steps, [n_decoded, ...].
        `next_state=False` (with `decode`): leave out the `next_<name>` entries, so the memory is gathered
        for the decoded steps only (what a loss needs; the outputs are the same).
        `lstm` / `gru`: the memory is the RNN's one output token per step (`compact_agent.model.recurrent`).
        """
        cfg = self.cfg
        b, length = is_init.shape
        if last_only and traj is not None:
            raise ValueError("last_only=True is for single decisions; pass traj=None")
        start, offset = segment_starts(is_init)
        bi = torch.arange(b, device=is_init.device)[:, None]
        n_seen = state["mem_step"][..., 0][bi, start] + offset + 1  # frames seen including this one
        ego_buf = replay(state["mem_ego"], obs["ego"], start, offset)
        ego_ages = torch.arange(cfg.ego_history - 1, -1, -1, device=is_init.device)
        ego_valid = ego_ages < n_seen[..., None]
        n = b * length
        ego_tok = self.ego_enc(ego_buf.reshape(n, *ego_buf.shape[2:]), ego_valid.reshape(n, -1))
        frame = self.tokenizer(obs["objects"].reshape(n, *obs["objects"].shape[2:]),
                               obs["grid"].reshape(n, *obs["grid"].shape[2:]))
        if last_only and decode is not None:
            raise ValueError("last_only and decode are exclusive")
        if not next_state and decode is None:
            raise ValueError("next_state=False needs decode (the steps whose memory is gathered)")
        next_mem: dict[str, torch.Tensor] = {}
        if isinstance(self.memory, RecurrentMemory):
            x_in = self.memory.inputs(frame, ego_tok).view(b, length, -1)
            tok, next_mem = self.memory.run(x_in, state, is_init, next_state=next_state)
            if last_only:
                tok, ego_tok = tok[:, -1:], ego_tok.view(b, length, -1)[:, -1]
                next_mem = {k: v[:, -1:] for k, v in next_mem.items()}
                ego_buf, n_seen, length = ego_buf[:, -1:], n_seen[:, -1:], 1
                n = b
            mem = tok.reshape(n, 1, -1)
            if decode is not None:
                sel = decode.reshape(n)
                mem, ego_tok = mem[sel], ego_tok[sel]
                if traj is not None:
                    traj = traj.reshape(n, -1)[sel]
                n = int(sel.sum())
            return self._decide(mem, ego_tok, traj, n, (n,) if decode is not None else (b, length),
                                next_mem if next_state else None, ego_buf, n_seen)
        comps = self.memory.compress(frame, ego_tok if cfg.qformer_ego else None)
        if decode is not None and not next_state:
            sel = decode.reshape(n)
            idx = torch.nonzero(sel).squeeze(1)
            bsel, tsel = idx // length, idx % length
            slots = [replay_slots(state[f"mem_l{k}"], c.view(b, length, *c.shape[1:]), start, offset,
                                  self.memory.slot_ages(k), bsel, tsel) for k, c in enumerate(comps)]
            ego_tok = ego_tok[sel]
            if traj is not None:
                traj = traj.reshape(n, -1)[sel]
            n = int(idx.numel())
            mem = self.memory.assemble_slots(slots, n_seen.reshape(-1)[sel])
            bufs = []
        else:
            times = torch.tensor([length - 1], device=is_init.device) if last_only else None
            bufs = [replay(state[f"mem_l{k}"], c.view(b, length, *c.shape[1:]), start, offset, times)
                    for k, c in enumerate(comps)]
            if last_only:
                ego_tok = ego_tok.view(b, length, -1)[:, -1]
                ego_buf, n_seen, length = ego_buf[:, -1:], n_seen[:, -1:], 1
                n = b
            flat_bufs = [x.reshape(n, *x.shape[2:]) for x in bufs]
            seen = n_seen.reshape(n)
            if decode is not None:
                sel = decode.reshape(n)
                flat_bufs, seen, ego_tok = [x[sel] for x in flat_bufs], seen[sel], ego_tok[sel]
                if traj is not None:
                    traj = traj.reshape(n, -1)[sel]
                n = int(sel.sum())
            mem = self.memory.assemble(flat_bufs, seen)
        next_mem = {f"mem_l{k}": x for k, x in enumerate(bufs)}
        return self._decide(mem, ego_tok, traj, n, (n,) if decode is not None else (b, length),
                            next_mem if next_state else None, ego_buf, n_seen)

    def _decide(self, mem: torch.Tensor, ego_tok: torch.Tensor, traj: torch.Tensor | None, n: int,
                shape: tuple[int, ...], next_mem: dict[str, torch.Tensor] | None, ego_buf: torch.Tensor,
                n_seen: torch.Tensor) -> dict[str, torch.Tensor]:
        """The intent, backbone and heads over `n` decisions from their memory tokens [n, M, d] (see `steps`);
        `next_mem`: the memory entries after each step (None: no `next_<name>` entries)."""
        out: dict[str, torch.Tensor] = {"memory_tokens": mem}
        if self.latent is not None:
            lat = self.latent.prior_token(mem)
            out.update(lat)
            intent = lat["token"]
        else:
            intent = self.bos.expand(n, -1)
        seq = [mem, ego_tok[:, None], intent[:, None]]
        if traj is not None:
            seq.append(self.backbone.embed_traj(traj.reshape(n, -1)[:, :-1]))
        x = torch.cat(seq, dim=1)
        p = mem.shape[1] + 1  # intent position
        ht = self.backbone(x, tail=x.shape[1] - p)  # positions p.. predict tokens 0..2H-1 (p: the action)
        h0 = ht[:, 0]
        out["value"] = self.backbone.value_head(h0).view(shape)
        out["features"] = h0.view(*shape, -1)
        if traj is not None:
            out["traj_accel_logits"] = self.backbone.accel_head(ht[:, 0::2])
            out["traj_curv_logits"] = self.backbone.curv_head(ht[:, 1::2])
            out["accel_logits"] = out["traj_accel_logits"][:, 0].view(*shape, -1)  # a1 is token 0
        else:
            out["accel_logits"] = self.backbone.accel_head(h0).view(*shape, -1)
        if next_mem is not None:
            for k, x in next_mem.items():
                out[f"next_{k}"] = x
            out["next_mem_ego"] = ego_buf
            out["next_mem_step"] = n_seen[..., None]
        return out


def _as_bl(x: torch.Tensor, batch_dims: int) -> torch.Tensor:
    return x if batch_dims == 2 else x.unsqueeze(0)


def compute_bc_loss(model: CompactVA, batch: TensorDictBase, action_weight: float = 0.0) -> dict[str, Any]:
    """Behaviour-cloning loss L_traj + lambda_KL*KL(q||p) + lambda_commit*L_commit (+ lambda_post_rec*L_rec).

    One function over ~80 lines on purpose: the paper's loss reads term by term, top to bottom, as its
    method section writes it; split, each term's masking and weighting would be read in two places.

    `batch` is a TensorDict with batch dims [B, L] (or [L]) holding, per step:
      "ego", "objects", "grid" (observations as in docs/contracts.md), "is_init" [.., 1] bool (episode or
      slice start; optional, default: only step 0), "traj_tokens" [.., 2H] int64 (future [a1, k1, ...],
      from compact_agent.model.trajectory), optional "loss_mask" [..] bool (steps that count, e.g. False during a
      burn-in), optional "loss_weight" [..] float >= 0 (per-step weights, e.g. key frames), optional state
      entries (`mem_l0`, ... as in CompactVA.state_spec; default: empty memory at step 0, so slices should
      start at episode starts or mask a burn-in of `history` steps).
    `action_weight` adds that multiple of the action token's cross-entropy (a1, what the env executes) to
    L_traj; 0 is the paper's loss.
    Returns a dict of scalars: loss, traj, kl, commit, post_rec, accel_acc (accuracy of the action token),
    plus for a VQ latent "codebook" (the codes picked, detached) for `update_codebook` after the step.
    """
    if not action_weight >= 0:
        raise ValueError(f"action_weight={action_weight!r}: expected >= 0")
    cfg = model.cfg
    nd = batch.batch_dims
    if nd not in (1, 2):
        raise ValueError(f"batch: batch_dims={nd}, expected 1 ([L]) or 2 ([B, L])")
    for key in (*OBS_KEYS, "traj_tokens"):
        if key not in batch.keys():
            raise ValueError(f"batch: missing key {key!r}; expected {(*OBS_KEYS, 'traj_tokens')}")
    obs = {k: _as_bl(batch.get(k), nd).float() for k in OBS_KEYS}
    b, length = obs["ego"].shape[:2]
    traj = _as_bl(batch.get("traj_tokens"), nd).long()
    if traj.shape != (b, length, 2 * cfg.horizon):
        raise ValueError(f"traj_tokens: shape {tuple(traj.shape)}, expected {(b, length, 2 * cfg.horizon)}")
    if traj.min() < 0 or traj[..., 0::2].max() >= cfg.n_accel_bins or traj[..., 1::2].max() >= cfg.n_curv_bins:
        raise ValueError(f"traj_tokens: values outside [0, {cfg.n_accel_bins}) / [0, {cfg.n_curv_bins})")
    if "is_init" in batch.keys():
        is_init = _as_bl(batch.get("is_init"), nd).reshape(b, length).bool()
    else:
        is_init = torch.zeros(b, length, dtype=torch.bool, device=traj.device)
    spec = model.state_spec()
    state = {}
    for k, (shape, dt) in spec.items():
        # Without stored states every step reads the empty memory: one zero state, expanded (not filled).
        state[k] = (_as_bl(batch.get(k), nd).to(dt) if k in batch.keys()
                    else torch.zeros(b, 1, *shape, dtype=dt, device=traj.device).expand(b, length, *shape))
    mask = (_as_bl(batch.get("loss_mask"), nd).reshape(b, length).bool() if "loss_mask" in batch.keys()
            else torch.ones(b, length, dtype=torch.bool, device=traj.device)).reshape(-1)
    w = mask.float()
    if "loss_weight" in batch.keys():
        lw = _as_bl(batch.get("loss_weight"), nd).reshape(-1).float()  # the TensorDict fixes its shape
        if not bool((torch.isfinite(lw) & (lw >= 0)).all()):
            raise ValueError(f"loss_weight: expected finite values >= 0 (one per step), got min {float(lw.min())}, "
                             f"max {float(lw.max())}")
        w = w * lw
    denom = mask.sum().clamp_min(1)
    wsum = w.sum().clamp_min(1e-8)

    # Only the steps that count are decoded (their memory still reads every frame of the slice).
    # (A batch where nothing counts decodes everything at weight 0, so the loss is 0 but still a graph.)
    sel = mask if bool(mask.any()) else torch.ones_like(mask)
    out = model.steps(obs, state, is_init, traj=traj, decode=sel.view(b, length), next_state=False)
    flat = traj.reshape(b * length, -1)[sel]
    w = w[sel]
    ce_a = F.cross_entropy(out["traj_accel_logits"].transpose(1, 2), flat[:, 0::2], reduction="none").mean(1)
    ce_k = F.cross_entropy(out["traj_curv_logits"].transpose(1, 2), flat[:, 1::2], reduction="none").mean(1)
    per_step = 0.5 * (ce_a + ce_k)
    if action_weight:
        ce_a1 = F.cross_entropy(out["accel_logits"].reshape(-1, cfg.n_accel_bins), flat[:, 0], reduction="none")
        per_step = per_step + action_weight * ce_a1
    l_traj = (per_step * w).sum() / wsum
    acc = ((out["accel_logits"].argmax(-1) == flat[:, 0]) & mask[sel]).sum() / denom
    zero = l_traj.new_zeros(())
    kl = commit = post_rec = zero
    codes: dict[str, torch.Tensor] | None = None
    if model.latent is not None:
        post = model.latent.posterior_terms(out["memory_tokens"], flat, sample=model.training)
        kl = (gaussian_kl(post["mu_q"], post["logvar_q"], out["mu_p"], out["logvar_p"]) * w).sum() / wsum
        if model.latent.vq is not None:
            commit = ((out["vq_loss_p"] + post["vq_loss_q"]) * w).sum() / wsum
            codes = {"code_p": out["code_p"].detach(), "code_q": post["code_q"].detach(),
                     "z_cont_q": post["z_cont_q"].detach()}
        rec = model.latent.rec_head(post["z_q"]).view(flat.shape[0], cfg.horizon, -1)
        rec_a = F.cross_entropy(rec[..., : cfg.n_accel_bins].transpose(1, 2), flat[:, 0::2], reduction="none")
        rec_k = F.cross_entropy(rec[..., cfg.n_accel_bins:].transpose(1, 2), flat[:, 1::2], reduction="none")
        post_rec = (0.5 * (rec_a.mean(1) + rec_k.mean(1)) * w).sum() / wsum
    loss = l_traj + cfg.lambda_kl * kl + cfg.lambda_commit * commit + cfg.lambda_post_rec * post_rec
    out_terms: dict[str, Any] = {"loss": loss, "traj": l_traj, "kl": kl, "commit": commit, "post_rec": post_rec, "accel_acc": acc}
    if codes is not None:
        out_terms["codebook"] = codes  # for update_codebook, after the step
    return out_terms


def update_codebook(model: CompactVA, codes: dict[str, torch.Tensor] | None) -> None:
    """After an optimiser step: track which codes the prior and posterior picked and restart dead codes.

    `codes` is the "codebook" entry of `compute_bc_loss` (None for variants without a VQ latent). A loss
    stays a pure function of its inputs; this is the one place the codebook's bookkeeping changes.
    """
    if codes is None or model.latent is None or model.latent.vq is None:
        return
    vq = model.latent.vq
    with torch.no_grad():
        vq.track(codes["code_p"])
        vq.track(codes["code_q"], posterior=True)
        vq.restart_dead(codes["z_cont_q"])


def decision_cost_inputs(cfg: CompactVAConfig, batch: int = 1) -> tuple[CompactVA, dict[str, Any]]:
    """A model and one step of random inputs (obs, state, is_init) for timing a decision (benchmarks)."""
    model = CompactVA(cfg).eval()
    g = torch.Generator().manual_seed(0)
    obs = {"ego": torch.randn(batch, 1, cfg.ego_dim, generator=g),
           "objects": torch.rand(batch, 1, cfg.n_objects, cfg.object_dim, generator=g),
           "grid": torch.rand(batch, 1, *cfg.grid_shape, generator=g)}
    state = {k: v.unsqueeze(1) for k, v in model.initial_state(batch).items()}
    state["mem_step"] += cfg.span  # a full memory
    return model, {"obs": obs, "state": state, "is_init": torch.zeros(batch, 1, dtype=torch.bool)}
