"""Frame tokenizers: object rows -> tokens, BEV grid -> patch tokens, time embedding, ego-history token."""

from __future__ import annotations

import math

import torch
from torch import nn

from compact_agent.model.config import CompactVAConfig

SENSORS: tuple[str, ...] = ("objects", "grid")  # the two "cameras" of a memdrive frame, in token order


def sinusoidal(x: torch.Tensor, n_freq: int, max_period: float = 200.0) -> torch.Tensor:
    """Sinusoidal features of every scalar in x: [...] -> [..., 2 * n_freq] (periods 2..max_period)."""
    # Geometric periods cover metres-scale offsets and sub-unit sines alike.
    periods = torch.logspace(math.log10(2.0), math.log10(max_period), n_freq, device=x.device, dtype=x.dtype)
    ang = 2 * math.pi * x.unsqueeze(-1) / periods
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """Two-layer GELU MLP."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class TimeEmbedding(nn.Module):
    """Scalar time (seconds or frame age) -> d_model vector."""

    def __init__(self, d_model: int, n_freq: int = 16) -> None:
        super().__init__()
        self.n_freq = n_freq
        self.proj = mlp(2 * n_freq, d_model, d_model)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """[...] -> [..., d_model]."""
        return self.proj(sinusoidal(t.float(), self.n_freq))


class FrameTokenizer(nn.Module):
    """One observation frame -> [N, n_cam, n_img, d] tokens with sensor embeddings added."""

    def __init__(self, cfg: CompactVAConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.obj_mlp = mlp(cfg.object_dim - 1, d, d)
        # Absent rows (and padding up to n_img) become one learned token instead of a masked slot, so no
        # attention mask is ever needed downstream.
        self.absent = nn.Parameter(torch.randn(d) * 0.02)
        self.obj_slot = nn.Parameter(torch.randn(cfg.n_img, d) * 0.02)
        p = cfg.grid_patch
        self.patch = nn.Conv2d(cfg.grid_shape[0], d, kernel_size=p, stride=p)
        self.sensor = nn.Parameter(torch.randn(cfg.n_cam, d) * 0.02)

    def forward(self, objects: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        """objects [N, n_obj, object_dim], grid [N, C, H, W] -> tokens [N, n_cam, n_img, d]."""
        n = objects.shape[0]
        present = objects[..., :1] > 0.5
        obj = torch.where(present, self.obj_mlp(objects[..., 1:]), self.absent)
        pad = self.cfg.n_img - obj.shape[1]
        if pad:
            obj = torch.cat([obj, self.absent.expand(n, pad, -1)], dim=1)
        obj = obj + self.obj_slot
        g = self.patchify(grid)
        return torch.stack([obj, g], dim=1) + self.sensor[:, None, :]

    def patchify(self, grid: torch.Tensor) -> torch.Tensor:
        """grid [N, C, H, W] -> [N, n_img, d], row-major patches: the stride-p conv `self.patch` computed as one
        matrix product over the flattened patches (its CPU backward ran slower on two threads than on one)."""
        n, c, h, w = grid.shape
        p = self.cfg.grid_patch
        hp, wp = h // p, w // p
        x = grid[..., : hp * p, : wp * p].reshape(n, c, hp, p, wp, p).permute(0, 2, 4, 1, 3, 5)
        return nn.functional.linear(x.reshape(n, hp * wp, c * p * p), self.patch.weight.flatten(1), self.patch.bias)


class EgoHistoryEncoder(nn.Module):
    """Past ego states (sinusoidal embedding + MLP) -> one ego-history token."""

    def __init__(self, cfg: CompactVAConfig, n_freq: int = 8) -> None:
        super().__init__()
        self.n_freq = n_freq
        d_in = cfg.ego_history * (cfg.ego_dim * (2 * n_freq + 1) + 1)
        self.proj = mlp(d_in, 2 * cfg.d_model, cfg.d_model)

    def forward(self, ego: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """ego [N, H, ego_dim] (oldest first), valid [N, H] bool -> [N, d]."""
        v = valid.unsqueeze(-1).to(ego.dtype)
        feats = torch.cat([sinusoidal(ego, self.n_freq).flatten(-2), ego], dim=-1) * v
        return self.proj(torch.cat([feats, v], dim=-1).flatten(1))
