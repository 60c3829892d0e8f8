"""Hierarchical FIFO memory: per-level Q-former compressors (MMDiT joint attention), scaled RoPE, buffers.

Design (docs/model.md, "Data flow"):

* Cascade, computed on arrival. A new frame is compressed by every level at once: level 1 reads the frame's
  tokens, level k+1 reads level k's output for that same frame (the paper's cascade). Compression therefore
  depends only on the frame, its ego-history token and the level's time token, never on when it changes
  level, and the memory at step t is a pure function of the last T frames (and, through the ego-history
  token, of the ego states just before them).
* State. Level k keeps a FIFO of its compressions of the last C_k = n_1 + ... + n_k frames; its oldest n_k
  entries are the frames currently in level k. Per-step cost is one frame through K small Q-formers plus
  one backbone pass over a fixed number of tokens: it does not grow with episode length.
* Recurrent mode recomputes every step's compressions in one batched pass and gathers each step's FIFOs
  from the stored state at the segment start (`replay`), which equals streaming (`push`) exactly.
"""

from __future__ import annotations

from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from compact_agent.model.config import CompactVAConfig
from compact_agent.model.frames import TimeEmbedding, mlp


# ---------------------------------------------------------------------------------------------- RoPE
def rope_cos_sin(pos: torch.Tensor, head_dim: int, base: float = 10000.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Rotary tables for arbitrary float positions: [..., N] -> cos, sin [..., N, head_dim // 2]."""
    inv = base ** (-torch.arange(0, head_dim, 2, device=pos.device, dtype=torch.float32) / head_dim)
    ang = pos.to(torch.float32).unsqueeze(-1) * inv
    return torch.cos(ang), torch.sin(ang)


def rope_rotation(pos: torch.Tensor, head_dim: int, base: float = 10000.0) -> torch.Tensor:
    """Rotary table as unit complex numbers stored as real pairs: [..., N] -> [..., N, head_dim // 2, 2]."""
    cos, sin = rope_cos_sin(pos, head_dim, base)
    return torch.stack([cos, sin], dim=-1)


def apply_rope(x: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """Rotate pairs (x[2i], x[2i+1]) of x [..., N, hd] by `rope_rotation` tables [N, hd/2, 2].

    One complex multiply (x[2i] + i x[2i+1]) * (cos + i sin): the same arithmetic as the two-term rotation,
    without its strided slices and stack (the largest elementwise cost of a training step).
    """
    xc = torch.view_as_complex(x.float().unflatten(-1, (-1, 2)))
    return torch.view_as_real(xc * torch.view_as_complex(rot.float())).flatten(-2).type_as(x)


def compressed_positions(n_cam: int, n_img: int, tokens: int, ratio: int, frame_index: int = 0) -> torch.Tensor:
    """RoPE positions of one frame's tokens at ratio r: camera c, token j -> (f*n_cam + c)*n_img + j*r.

    The frequency step is scaled by r (position j*r), so compressed token j sits at the position of the first
    of the r uncompressed tokens it summarises and all levels share the uncompressed axis.
    """
    c = torch.arange(n_cam).repeat_interleave(tokens)
    j = torch.arange(tokens).repeat(n_cam)
    return ((frame_index * n_cam + c) * n_img + j * ratio).to(torch.float32)


# ---------------------------------------------------------------------------------------------- Q-former
class JointAttentionBlock(nn.Module):
    """MMDiT block: separate norms/qkv/out/MLP weights per stream, one joint bidirectional attention."""

    def __init__(self, d: int, n_heads: int, mlp_ratio: int, n_streams: int = 2) -> None:
        super().__init__()
        self.h = n_heads
        self.ln1 = nn.ModuleList(nn.LayerNorm(d) for _ in range(n_streams))
        self.qkv = nn.ModuleList(nn.Linear(d, 3 * d) for _ in range(n_streams))
        self.out = nn.ModuleList(nn.Linear(d, d) for _ in range(n_streams))
        self.ln2 = nn.ModuleList(nn.LayerNorm(d) for _ in range(n_streams))
        self.mlp = nn.ModuleList(mlp(d, mlp_ratio * d, d) for _ in range(n_streams))

    def forward(self, xs: list[torch.Tensor], rots: list[torch.Tensor],
                queries_only: bool = False) -> list[torch.Tensor]:
        """xs: per stream [N, n_i, d]; rots: per stream `rope_rotation` [n_i, hd/2, 2].

        `queries_only`: return only stream 0 (a Q-former's last block: the context outputs are never read),
        so the other streams project keys and values only and skip their output projection and MLP.
        """
        qs, ks, vs = [], [], []
        for i, x in enumerate(xs):
            n, t, d = x.shape
            hx = self.ln1[i](x)
            if queries_only and i > 0:
                lin = cast(nn.Linear, self.qkv[i])
                kv = F.linear(hx, lin.weight[d:], lin.bias[d:]).view(n, t, 2, self.h, d // self.h)
                kv = kv.permute(2, 0, 3, 1, 4)
                ks.append(apply_rope(kv[0], rots[i]))
                vs.append(kv[1])
                continue
            qkv = self.qkv[i](hx).view(n, t, 3, self.h, d // self.h).permute(2, 0, 3, 1, 4)
            qk = apply_rope(qkv[:2], rots[i])  # q and k in one multiply
            qs.append(qk[0])
            ks.append(qk[1])
            vs.append(qkv[2])
        sizes = [q.shape[2] for q in qs]
        q = qs[0] if len(qs) == 1 else torch.cat(qs, 2)
        att = F.scaled_dot_product_attention(q, torch.cat(ks, 2), torch.cat(vs, 2))
        outs = []
        for i, (x, a) in enumerate(zip(xs[: len(sizes)], att.split(sizes, dim=2), strict=True)):
            x = x + self.out[i](a.transpose(1, 2).flatten(2))
            outs.append(x + self.mlp[i](self.ln2[i](x)))
        return outs


class QFormer(nn.Module):
    """One level's compressor: learnable queries read a frame's tokens (+ conditioning tokens) out."""

    rot_q: torch.Tensor  # buffers (declared for type checkers)
    rot_in: torch.Tensor

    def __init__(self, cfg: CompactVAConfig, tokens_in: int, ratio_in: int, tokens_out: int, ratio_out: int) -> None:
        super().__init__()
        d = cfg.d_model
        self.head_dim = d // cfg.n_heads
        self.queries = nn.Parameter(torch.randn(cfg.n_cam * tokens_out, d) * 0.02)
        self.blocks = nn.ModuleList(JointAttentionBlock(d, cfg.n_heads, cfg.mlp_ratio)
                                    for _ in range(cfg.qformer_layers))
        self.ln = nn.LayerNorm(d)
        self.register_buffer("rot_q", rope_rotation(compressed_positions(cfg.n_cam, cfg.n_img, tokens_out, ratio_out),
                                                    self.head_dim), persistent=False)
        self.register_buffer("rot_in", rope_rotation(compressed_positions(cfg.n_cam, cfg.n_img, tokens_in, ratio_in),
                                                     self.head_dim), persistent=False)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x [N, n_cam*tokens_in, d], cond [N, n_c, d] -> [N, n_cam*tokens_out, d]."""
        n = x.shape[0]
        # Conditioning tokens (time, ego history) carry no token-axis position: rotation angle 0.
        unrotated = torch.zeros(cond.shape[1], *self.rot_in.shape[1:], device=x.device)
        unrotated[..., 0] = 1.0
        rots = [self.rot_q, torch.cat([self.rot_in, unrotated])]
        streams = [self.queries.expand(n, -1, -1), torch.cat([x, cond], dim=1)]
        last = len(self.blocks) - 1
        for i, blk in enumerate(self.blocks):
            streams = blk(streams, rots, queries_only=i == last)
        return self.ln(streams[0])


# ---------------------------------------------------------------------------------------------- memory
class HierarchicalMemory(nn.Module):
    """Compression of frames into per-level FIFOs and assembly of the chronological memory tokens."""

    entry_age: torch.Tensor  # buffers (declared for type checkers)
    positions: torch.Tensor

    def __init__(self, cfg: CompactVAConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.layout = cfg.memory_layout()
        if cfg.raw:
            self.compressors = nn.ModuleList()
            self.buffer_lengths = [cfg.span]
        else:
            comps, m_in, r_in = [], cfg.n_img, 1
            for (_, m), r in zip(cfg.levels, cfg.ratios, strict=True):
                comps.append(QFormer(cfg, m_in, r_in, m, r))
                m_in, r_in = m, r
            self.compressors = nn.ModuleList(comps)
            self.buffer_lengths = [max(ages) + 1 for ages, _, _ in self.layout]
        self.frame_time = TimeEmbedding(d)  # Q-former time token (see compress)
        self.register_buffer("entry_age", torch.tensor([min(ages) for ages, _, _ in self.layout]), persistent=False)
        self.age = nn.Embedding(cfg.span, d)  # re-applied time embedding in the backbone (age of the frame)
        self.sensor = nn.Parameter(torch.randn(cfg.n_cam, d) * 0.02)  # re-applied camera embedding
        self.empty = nn.Parameter(torch.randn(len(self.layout), d) * 0.02)  # slot before the episode began
        self.register_buffer("positions", self._positions(), persistent=False)

    def buffer_shapes(self) -> list[tuple[int, int, int]]:
        """Shape (C_k, tokens, d) of each level's FIFO state, without batch dims."""
        return [(c, self.cfg.n_cam * m, self.cfg.d_model)
                for c, (_, m, _) in zip(self.buffer_lengths, self.layout, strict=True)]

    def compress(self, frame: torch.Tensor, ego_token: torch.Tensor | None) -> list[torch.Tensor]:
        """One frame per row: [N, n_cam, n_img, d] -> per level [N, n_cam*m_k, d] (cascade)."""
        x = frame.flatten(1, 2)
        if self.cfg.raw:
            return [x]
        n = x.shape[0]
        # Time token of level k: the frame's age when it enters level k. It is fixed per level because the
        # compression must not depend on when it is read; the backbone re-applies the current age.
        times = self.frame_time(self.entry_age.to(x.dtype) * self.cfg.dt)  # [K, d]
        outs = []
        for k, comp in enumerate(self.compressors):
            cond = [times[k].expand(n, 1, -1)]
            if ego_token is not None:
                cond.append(ego_token[:, None])
            x = comp(x, torch.cat(cond, dim=1))
            outs.append(x)
        return outs

    def _positions(self) -> torch.Tensor:
        cfg = self.cfg
        pos = []
        for ages, m, r in reversed(self.layout):
            for a in sorted(ages, reverse=True):
                pos.append(compressed_positions(cfg.n_cam, cfg.n_img, m, r, frame_index=cfg.span - 1 - a))
        return torch.cat(pos)

    @property
    def n_tokens(self) -> int:
        """Memory tokens the backbone sees."""
        return int(self.positions.numel())

    def slot_ages(self, k: int) -> torch.Tensor:
        """Ages (frames ago) of the frames level k shows the backbone, oldest first."""
        return torch.tensor(sorted(self.layout[k][0], reverse=True), device=self.entry_age.device)

    def assemble(self, buffers: list[torch.Tensor], n_seen: torch.Tensor) -> torch.Tensor:
        """FIFOs [N, C_k, tok_k, d] and frames seen [N] -> chronological memory tokens [N, M, d]."""
        return self.assemble_slots([buf[:, self.buffer_lengths[k] - 1 - self.slot_ages(k)]
                                    for k, buf in enumerate(buffers)], n_seen)

    def assemble_slots(self, slots: list[torch.Tensor], n_seen: torch.Tensor) -> torch.Tensor:
        """Per level the frames it shows [N, n_ages_k, tok_k, d] (`slot_ages` order) -> memory tokens [N, M, d].

        Slots of frames before the episode start hold a learned empty token per level (no attention mask).
        """
        cfg = self.cfg
        out = []
        for k in reversed(range(len(self.layout))):
            m = self.layout[k][1]
            ages_t = self.slot_ages(k)
            x = slots[k]
            n, a = x.shape[:2]
            x = x.view(n, a, cfg.n_cam, m, -1) + self.sensor[:, None, :] + self.age(ages_t)[:, None, None, :]
            valid = (ages_t[None, :] < n_seen[:, None])[:, :, None, None, None]
            x = torch.where(valid, x, self.empty[k])
            out.append(x.reshape(n, a * cfg.n_cam * m, -1))
        return torch.cat(out, dim=1)


# ---------------------------------------------------------------------------------------------- FIFOs
def push(buf: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """Streaming FIFO update: buf [N, C, *] (oldest first), new [N, *] -> [N, C, *]."""
    return torch.cat([buf[:, 1:], new.unsqueeze(1)], dim=1)


def segment_starts(is_init: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """is_init [B, L] -> (index of the step whose stored state each step continues from, steps since it).

    Step 0 always starts a segment: the state stored there is the carried-in memory (a slice start).
    """
    b, length = is_init.shape
    t = torch.arange(length, device=is_init.device).expand(b, length)
    start = torch.where(is_init | (t == 0), t, torch.zeros_like(t)).cummax(dim=1).values
    return start, t - start


def replay(stored: torch.Tensor, new: torch.Tensor, start: torch.Tensor, offset: torch.Tensor,
           times: torch.Tensor | None = None) -> torch.Tensor:
    """Recurrent-mode FIFOs after each step: what `push` gives step by step from the state stored at `start`.

    stored [B, L, C, *] (state going into each step), new [B, L, *] (each step's entry), start/offset [B, L]
    from `segment_starts` -> [B, L, C, *]; with `times` [L'] only those steps -> [B, L', C, *].
    """
    b, length, c = stored.shape[:3]
    dev = stored.device
    t = torch.arange(length, device=dev) if times is None else times.to(dev)
    bi = torch.arange(b, device=dev)[:, None].expand(b, len(t)).reshape(-1)
    ti = t[None, :].expand(b, len(t)).reshape(-1)
    ages = torch.arange(c - 1, -1, -1, device=dev)  # age of FIFO slot i (slot C-1 is the newest)
    out = replay_slots(stored, new, start, offset, ages, bi, ti)
    return out.view(b, len(t), *out.shape[1:])


def replay_slots(stored: torch.Tensor, new: torch.Tensor, start: torch.Tensor, offset: torch.Tensor,
                 ages: torch.Tensor, bi: torch.Tensor, ti: torch.Tensor) -> torch.Tensor:
    """The FIFO entries of the given ages after steps (bi, ti) [n] only: [n, len(ages), *].

    Same entries as `replay(...)[bi, ti][:, C - 1 - ages]`, without building the FIFOs of steps or slots
    nobody reads (training decodes a subset of steps; the backbone reads a subset of each level's slots).
    """
    c = stored.shape[2]
    n_new = (offset[bi, ti] + 1)[:, None]  # entries pushed since the segment start, this step included
    ages = ages[None, :]
    use_new = ages < n_new  # [n, A]
    from_new = new[bi[:, None], (ti[:, None] - ages).clamp(min=0)]
    from_old = stored[bi[:, None], start[bi, ti][:, None], (c - 1 - (ages - n_new)).clamp(0, c - 1)]
    mask = use_new.view(*use_new.shape, *([1] * (from_new.dim() - 2)))
    return torch.where(mask, from_new, from_old)
