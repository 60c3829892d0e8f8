"""Planning-aligned latent: posterior q(z | memory, future tokens), prior p(z | memory), VQ codebook.

Both encoders output a diagonal Gaussian (mean, log-variance) *before* quantisation; KL(q || p) is the
closed-form Gaussian KL between them. The VQ variant then quantises z (posterior: a reparameterised
sample; prior: its mean, so acting is deterministic given the memory) to the shared codebook with the
straight-through estimator; the continuous variant uses z directly.
"""

from __future__ import annotations

import torch
from torch import nn

from compact_agent.model.config import CompactVAConfig
from compact_agent.model.frames import mlp


class AttentionPool(nn.Module):
    """n_queries learned queries attend over tokens [N, M, d] -> [N, n_queries, d]."""

    def __init__(self, d: int, n_heads: int, n_queries: int = 1) -> None:
        super().__init__()
        self.h = n_heads
        self.q = nn.Parameter(torch.randn(n_queries, d) * 0.02)
        self.ln = nn.LayerNorm(d)
        self.kv = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """[N, M, d] -> [N, n_queries, d]: softmax(q k^T / sqrt(hd)) v per head, k and v = kv(ln(x)).

        Computed in factored form, the same arithmetic reassociated: with fixed queries, q . (W_k x + b_k) =
        (W_k^T q) . x + q . b_k, and sum_j p_j (W_v x_j + b_v) = W_v (sum_j p_j x_j) + b_v. So no key or value
        is formed for the M tokens (the unfactored form spent ~14% of a BC step there, on N*M rows of 2d).
        """
        n, m, d = x.shape
        h, hd = self.h, d // self.h
        hx = self.ln(x)
        wk, wv = self.kv.weight[:d].view(h, hd, d), self.kv.weight[d:].view(h, hd, d)
        bk, bv = self.kv.bias[:d].view(h, hd), self.kv.bias[d:].view(h, hd)
        q = self.q.view(-1, h, hd)
        wq = torch.einsum("qhe,hed->qhd", q, wk).flatten(0, 1)  # [nq*h, d]
        # q . b_k shifts every score of a query alike, so softmax ignores it; kept so that b_k gets the
        # gradient (zero up to rounding) that the unfactored form gives it.
        shift = torch.einsum("qhe,he->qh", q, bk).flatten()
        p = ((hx @ wq.T + shift) * hd**-0.5).softmax(dim=1)  # [N, M, nq*h]
        pooled = (p.transpose(1, 2) @ hx).view(n, -1, h, d)  # [N, nq, h, d]
        return self.out((torch.einsum("nqhd,hed->nqhe", pooled, wv) + bv).flatten(2))


class Prior(nn.Module):
    """p(z | compressed memory): attention pooling + MLP -> (mu, logvar)."""

    def __init__(self, cfg: CompactVAConfig) -> None:
        super().__init__()
        self.pool = AttentionPool(cfg.d_model, cfg.n_heads)
        self.head = mlp(cfg.d_model, 2 * cfg.d_model, 2 * cfg.d_latent)

    def forward(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """memory [N, M, d] -> mu, logvar [N, d_latent]."""
        mu, logvar = self.head(self.pool(memory)[:, 0]).chunk(2, dim=-1)
        return mu, logvar.clamp(-8.0, 8.0)


class Posterior(nn.Module):
    """q(z | memory, future trajectory tokens): token embeddings, MLP aggregation, small transformer."""

    def __init__(self, cfg: CompactVAConfig) -> None:
        super().__init__()
        d, n_tok = cfg.d_model, 2 * cfg.horizon
        self.cfg = cfg
        de = max(8, d // 4)
        self.accel = nn.Embedding(cfg.n_accel_bins, de)
        self.curv = nn.Embedding(cfg.n_curv_bins, de)
        self.step = nn.Parameter(torch.randn(n_tok, de) * 0.02)
        seg = n_tok // cfg.n_local
        self.local = mlp(seg * de, d, d)  # shared over the uniformly divided segments
        self.glob = mlp(n_tok * de, d, d)
        self.mem_pool = AttentionPool(d, cfg.n_heads)
        self.kind = nn.Parameter(torch.randn(3, d) * 0.02)  # global / local / memory token types
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, cfg.mlp_ratio * d, dropout=0.0, batch_first=True,
                                           norm_first=True, activation="gelu")
        self.encoder = nn.TransformerEncoder(layer, cfg.posterior_layers, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, 2 * cfg.d_latent))

    def forward(self, memory: torch.Tensor, traj: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """memory [N, M, d], traj [N, 2H] int64 interleaved [a1, k1, ...] -> mu, logvar [N, d_latent]."""
        n = traj.shape[0]
        e = torch.stack([self.accel(traj[:, 0::2]), self.curv(traj[:, 1::2])], dim=2).flatten(1, 2) + self.step
        local = self.local(e.reshape(n, self.cfg.n_local, -1)) + self.kind[1]
        glob = self.glob(e.flatten(1))[:, None] + self.kind[0]
        mem = self.mem_pool(memory) + self.kind[2]
        h = self.encoder(torch.cat([glob, local, mem], dim=1))
        mu, logvar = self.head(h[:, 0]).chunk(2, dim=-1)
        return mu, logvar.clamp(-8.0, 8.0)


def gaussian_kl(mu_q: torch.Tensor, logvar_q: torch.Tensor, mu_p: torch.Tensor, logvar_p: torch.Tensor) -> torch.Tensor:
    """KL(N(mu_q, var_q) || N(mu_p, var_p)) summed over the latent dim: [N, d] -> [N]."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p) ** 2) / logvar_p.exp() - 1.0).sum(-1)


class VectorQuantizer(nn.Module):
    """Shared K x d codebook, nearest-code lookup, straight-through gradients, EWMA utilisation."""

    usage: torch.Tensor  # buffers (declared for type checkers)
    usage_q: torch.Tensor

    def __init__(self, n_codes: int, dim: int, alpha: float = 0.99, restart: float = 0.0) -> None:
        super().__init__()
        self.codebook = nn.Parameter(torch.randn(n_codes, dim) * (1.0 / dim**0.5))
        self.alpha = alpha
        self.restart = restart
        self.register_buffer("usage", torch.full((n_codes,), 1.0 / n_codes))  # prior codes (what acting uses)
        self.register_buffer("usage_q", torch.full((n_codes,), 1.0 / n_codes))  # posterior codes

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """z [N, d] -> (straight-through quantised z [N, d], code index [N], VQ loss per row [N]).

        The loss is mean_d (sg(z) - c)^2 (moves the code) + mean_d (z - sg(c))^2 (commitment, moves the encoder).
        """
        idx = torch.cdist(z.detach(), self.codebook.detach()).argmin(dim=-1)
        c = self.codebook[idx]
        loss = ((z.detach() - c) ** 2).mean(-1) + ((z - c.detach()) ** 2).mean(-1)
        return z + (c - z).detach(), idx, loss

    @torch.no_grad()
    def track(self, idx: torch.Tensor, posterior: bool = False) -> None:
        """Update the EWMA code frequencies (of the prior's codes, or the posterior's) with code indices."""
        if idx.numel() == 0:
            return
        usage = self.usage_q if posterior else self.usage
        freq = torch.bincount(idx.flatten(), minlength=usage.numel()).to(usage.dtype) / idx.numel()
        usage.mul_(self.alpha).add_((1 - self.alpha) * freq)

    @torch.no_grad()
    def restart_dead(self, z: torch.Tensor) -> int:
        """Move codes that neither prior nor posterior picks (EWMA usage < restart/K) onto random rows of z.

        The standard cure for codebook collapse (dead-code re-initialisation, as in Jukebox / SoundStream):
        a dead code gets no gradient from the nearest-code loss, so it stays dead unless it is moved to where
        the encoder's outputs are. Returns the number of codes moved.
        """
        k = self.usage.numel()
        if not self.restart or z.shape[0] == 0:
            return 0
        dead = torch.nonzero((self.usage < self.restart / k) & (self.usage_q < self.restart / k)).squeeze(1)
        if dead.numel() == 0:
            return 0
        rows = torch.randint(0, z.shape[0], (dead.numel(),), device=z.device)
        self.codebook[dead] = z[rows].detach().to(self.codebook.dtype)
        self.usage[dead] = 1.0 / k
        self.usage_q[dead] = 1.0 / k
        return int(dead.numel())

    def utilisation(self) -> dict[str, float]:
        """Prior codes: active (EWMA frequency above 1/K), their fraction, usage perplexity; posterior: q_*."""
        k = self.usage.numel()
        out: dict[str, float] = {}
        for prefix, usage in (("", self.usage), ("q_", self.usage_q)):
            p = usage / usage.sum()
            active = int((usage > 1.0 / k).sum())
            out[f"{prefix}active_codes"] = active
            out[f"{prefix}perplexity"] = float(torch.exp(-(p * p.clamp_min(1e-12).log()).sum()))
        out["active_fraction"] = out["active_codes"] / k
        return out


INTERVENTIONS: tuple[str, ...] = ("none", "mean", "shuffle", "randomize", "remove")


class IntentLatent(nn.Module):
    """Prior (+ posterior for training) and the VQ or continuous latent -> one intent token."""

    def __init__(self, cfg: CompactVAConfig) -> None:
        super().__init__()
        self.kind = cfg.intent
        self.prior = Prior(cfg)
        self.posterior = Posterior(cfg)
        self.vq = (VectorQuantizer(cfg.codebook_size, cfg.d_latent, cfg.util_alpha, cfg.codebook_restart)
                   if self.kind == "vq" else None)
        self.to_token = nn.Linear(cfg.d_latent, cfg.d_model)  # the "re-projection" of z_skill
        # Auxiliary decoder of the future tokens from the posterior latent (lambda_post_rec, docs/model.md).
        self.rec_head = mlp(cfg.d_latent, 2 * cfg.d_model,
                            cfg.horizon * (cfg.n_accel_bins + cfg.n_curv_bins))
        # Inference-time intervention on the intent (the paper's intent ablation; `set_intervention`).
        self.intervention = "none"
        self._gen = torch.Generator().manual_seed(0)

    def prior_token(self, memory: torch.Tensor) -> dict[str, torch.Tensor]:
        """The policy's intent from the prior: token [N, d] plus mu, logvar, code, vq_loss."""
        mu, logvar = self.prior(memory)
        out = {"mu_p": mu, "logvar_p": logvar}
        if self.vq is not None:
            z, idx, vq_loss = self.vq(mu)
            out.update(code_p=idx, vq_loss_p=vq_loss)
        else:
            z = mu
        if self.intervention != "none":
            z = self._intervene(z)
        out["z_p"] = z
        out["token"] = self.to_token(z)
        if self.intervention == "remove":
            out["token"] = torch.zeros_like(out["token"])
        return out

    def set_intervention(self, mode: str, seed: int = 0) -> None:
        """Change z_skill at inference: none | mean (usage-weighted mean code) | shuffle (a code drawn from the
        prior's own code frequencies, whatever the situation) | randomize (a uniform code) | remove (zero token)."""
        if mode not in INTERVENTIONS:
            raise ValueError(f"intervention {mode!r}: expected one of {INTERVENTIONS}")
        if mode != "none" and self.vq is None:
            raise ValueError(f"intervention {mode!r}: needs the VQ intent of variant 'compact' (this latent is {self.kind!r})")
        self.intervention = mode
        self._gen = torch.Generator().manual_seed(seed)

    def _intervene(self, z: torch.Tensor) -> torch.Tensor:
        assert self.vq is not None
        book, usage = self.vq.codebook.detach(), self.vq.usage / self.vq.usage.sum()
        n = z.shape[0]
        if self.intervention == "mean":
            return (usage[:, None] * book).sum(0).expand(n, -1)
        if self.intervention == "shuffle":
            return book[torch.multinomial(usage.cpu(), n, replacement=True, generator=self._gen).to(z.device)]
        if self.intervention == "randomize":
            return book[torch.randint(0, book.shape[0], (n,), generator=self._gen).to(z.device)]
        return z  # remove: the token itself is zeroed

    def posterior_terms(self, memory: torch.Tensor, traj: torch.Tensor, sample: bool) -> dict[str, torch.Tensor]:
        """Training-only terms: posterior mu/logvar, quantised z_q, its code and VQ loss."""
        mu, logvar = self.posterior(memory, traj)
        z = mu + torch.randn_like(mu) * (0.5 * logvar).exp() if sample else mu
        out = {"mu_q": mu, "logvar_q": logvar, "z_cont_q": z}
        if self.vq is not None:
            z, idx, vq_loss = self.vq(z)
            out.update(code_q=idx, vq_loss_q=vq_loss)
        out["z_q"] = z
        return out
