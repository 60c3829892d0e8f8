"""Model configuration: one validated dataclass, the paper configuration and the small memdrive default."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any

VARIANTS: tuple[str, ...] = ("short", "sparse", "dense", "naive", "noplan", "compact", "compact-cont", "lstm", "gru")
RAW_VARIANTS: tuple[str, ...] = ("short", "sparse", "dense")
# The recurrent baselines: one pooled vector per frame through torchrl's LSTMModule / GRUModule.
RECURRENT_VARIANTS: tuple[str, ...] = ("lstm", "gru")
# What each variant's Q-former is conditioned on and which intent latent it uses (docs/contracts.md, "Variants").
_QFORMER_EGO = {"naive": False, "noplan": True, "compact": True, "compact-cont": True}
_INTENT = {"compact": "vq", "compact-cont": "continuous"}


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


@dataclass(frozen=True)
class CompactVAConfig:
    """All sizes of the COMPACT-VA policy; validated on construction (errors name the field or level)."""

    variant: str = "compact"
    # --- observation layout (docs/contracts.md); make_actor overwrites these from the env's spec
    ego_dim: int = 6
    n_objects: int = 8
    object_dim: int = 7
    grid_shape: tuple[int, int, int] = (2, 32, 32)
    # --- frame tokens: N_cam sensors ("cameras": objects, grid), N_img tokens each
    n_cam: int = 2
    n_img: int = 16
    # --- history
    history: int = 20  # T frames (5 s at 4 Hz)
    levels: tuple[tuple[int, int], ...] = ((4, 16), (5, 4), (11, 1))  # (n_k frames, tokens per camera)
    short_frames: int = 4  # `short`: 1 s, every frame
    sparse_stride: int = 5  # `sparse`: 5 s, every 5th frame
    ego_history: int = 8  # past ego states in the ego-history token
    dt: float = 0.25
    # --- transformer sizes
    d_model: int = 64
    n_layers: int = 2
    n_heads: int = 4
    mlp_ratio: int = 4
    qformer_layers: int = 1
    # --- trajectory tokens (unicycle tokenizer): [a1, k1, a2, k2, ...]
    horizon: int = 8
    n_accel_bins: int = 7
    n_curv_bins: int = 32
    # --- planning-aligned latent
    d_latent: int = 32
    codebook_size: int = 20
    n_local: int = 4
    posterior_layers: int = 1
    util_alpha: float = 0.99
    # Dead-code restart: during training a code whose EWMA usage (prior and posterior) falls below
    # codebook_restart / codebook_size is moved onto a posterior sample; 0 disables (the paper is silent).
    codebook_restart: float = 0.1
    # --- recurrent baselines (`lstm`, `gru`): hidden width (0: 3*d_model for lstm, 29*d_model//8 for gru,
    # the widths that give both the same parameter count) and stacked layers
    rnn_hidden: int = 0
    rnn_layers: int = 1
    # --- loss weights
    lambda_kl: float = 0.1
    lambda_commit: float = 0.25
    # Weight of an auxiliary decoder of the future tokens from the posterior latent; 0 is the paper's loss
    # exactly (then nothing but the KL term shapes the posterior, see docs/model.md).
    lambda_post_rec: float = 1.0

    def __post_init__(self) -> None:
        # JSON gives lists; freeze them into tuples so configs compare and hash by value.
        object.__setattr__(self, "grid_shape", tuple(self.grid_shape))
        object.__setattr__(self, "levels", tuple(tuple(lv) for lv in self.levels))
        self.validate()

    # ------------------------------------------------------------------ validation
    def validate(self) -> None:
        """Raise ValueError naming the first bad field or level."""
        if self.variant not in VARIANTS:
            raise ValueError(f"variant={self.variant!r}: expected one of {VARIANTS}")
        for name in ("ego_dim", "n_objects", "object_dim", "n_cam", "n_img", "history", "short_frames",
                     "sparse_stride", "ego_history", "d_model", "n_layers", "n_heads", "mlp_ratio",
                     "qformer_layers", "horizon", "n_accel_bins", "n_curv_bins", "d_latent", "codebook_size",
                     "n_local", "posterior_layers"):
            v = getattr(self, name)
            if not _is_int(v) or v <= 0:
                raise ValueError(f"{name}={v!r}: expected a positive integer")
        if not _is_int(self.rnn_hidden) or self.rnn_hidden < 0:
            raise ValueError(f"rnn_hidden={self.rnn_hidden!r}: expected an integer >= 0 (0: the default width)")
        if not _is_int(self.rnn_layers) or self.rnn_layers <= 0:
            raise ValueError(f"rnn_layers={self.rnn_layers!r}: expected a positive integer")
        if len(self.grid_shape) != 3 or not all(_is_int(g) and g > 0 for g in self.grid_shape):
            raise ValueError(f"grid_shape={self.grid_shape!r}: expected (channels, height, width) positive ints")
        if self.object_dim < 2:
            raise ValueError(f"object_dim={self.object_dim}: expected >= 2 (present flag + features)")
        if self.n_cam != 2:
            raise ValueError(f"n_cam={self.n_cam}: the memdrive frame has exactly 2 sensors (objects, grid)")
        if self.n_objects > self.n_img:
            raise ValueError(f"n_objects={self.n_objects} > n_img={self.n_img}: one token per object row needed")
        _, gh, gw = self.grid_shape
        p = math.isqrt(gh * gw // self.n_img) if gh * gw >= self.n_img else 0
        if p == 0 or gh % p or gw % p or (gh // p) * (gw // p) != self.n_img:
            raise ValueError(f"n_img={self.n_img}: the grid {gh}x{gw} must split into exactly n_img square patches")
        if self.d_model % self.n_heads or (self.d_model // self.n_heads) % 2:
            raise ValueError(f"d_model={self.d_model}, n_heads={self.n_heads}: head size must be an even integer")
        if not self.levels:
            raise ValueError("levels=(): expected at least one level (n_frames, tokens_per_frame)")
        prev = None
        for k, lv in enumerate(self.levels):
            if len(lv) != 2 or not all(_is_int(x) for x in lv):
                raise ValueError(f"level {k} = {lv!r}: expected (n_frames, tokens_per_frame) integers")
            n, m = lv
            if n <= 0:
                raise ValueError(f"level {k}: n_frames={n}, expected > 0")
            if m <= 0 or m > self.n_img:
                raise ValueError(f"level {k}: tokens_per_frame={m}, expected 1..n_img={self.n_img}")
            if self.n_img % m:
                raise ValueError(f"level {k}: tokens_per_frame={m} must divide n_img={self.n_img} (ratio r_k)")
            if prev is not None and m > prev:
                raise ValueError(f"level {k}: tokens_per_frame={m} > level {k - 1}'s {prev}; expected non-increasing")
            prev = m
        if sum(n for n, _ in self.levels) != self.history:
            raise ValueError(f"levels: frame counts sum to {sum(n for n, _ in self.levels)}, "
                             f"expected history={self.history}")
        if self.short_frames > self.history or self.sparse_stride > self.history:
            raise ValueError(f"short_frames={self.short_frames}, sparse_stride={self.sparse_stride}: "
                             f"expected <= history={self.history}")
        if (2 * self.horizon) % self.n_local:
            raise ValueError(f"n_local={self.n_local}: must divide the 2*horizon={2 * self.horizon} tokens")
        if not 0.0 <= self.codebook_restart < 1.0:
            raise ValueError(f"codebook_restart={self.codebook_restart!r}: expected in [0, 1)")
        if not 0.0 < self.util_alpha < 1.0:
            raise ValueError(f"util_alpha={self.util_alpha}: expected in (0, 1)")
        if not self.dt > 0:
            raise ValueError(f"dt={self.dt}: expected > 0")
        for name in ("lambda_kl", "lambda_commit", "lambda_post_rec"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}={getattr(self, name)}: expected >= 0")

    # ------------------------------------------------------------------ derived
    @property
    def raw(self) -> bool:
        """True for the variants without a compressed memory (raw frame tokens)."""
        return self.variant in RAW_VARIANTS

    @property
    def recurrent(self) -> bool:
        """True for the recurrent baselines (`lstm`, `gru`): an RNN hidden state instead of a frame memory."""
        return self.variant in RECURRENT_VARIANTS

    @property
    def rnn_hidden_size(self) -> int:
        """Hidden width of the `lstm` / `gru` cell (`rnn_hidden`, or the default width when it is 0)."""
        if self.rnn_hidden:
            return self.rnn_hidden
        return 3 * self.d_model if self.variant == "lstm" else 29 * self.d_model // 8

    @property
    def qformer_ego(self) -> bool:
        """Whether the Q-former sees the ego-history token (`noplan` and up)."""
        return _QFORMER_EGO.get(self.variant, False)

    @property
    def intent(self) -> str:
        """'vq', 'continuous' or 'none'."""
        return _INTENT.get(self.variant, "none")

    @property
    def ratios(self) -> tuple[int, ...]:
        """Cumulative compression ratio r_k of each level relative to n_img."""
        return tuple(self.n_img // m for _, m in self.levels)

    @property
    def grid_patch(self) -> int:
        """Side of the square grid patch that yields n_img grid tokens."""
        return math.isqrt(self.grid_shape[1] * self.grid_shape[2] // self.n_img)

    def memory_layout(self) -> list[tuple[tuple[int, ...], int, int]]:
        """Per memory level: (frame ages it holds, tokens per camera, ratio r); ages 0 = newest frame.

        Empty for the recurrent variants: they keep no frames, only the RNN's hidden state.
        """
        if self.recurrent:
            return []
        if self.variant == "short":
            return [(tuple(range(self.short_frames)), self.n_img, 1)]
        if self.variant == "sparse":
            return [(tuple(range(0, self.history, self.sparse_stride)), self.n_img, 1)]
        if self.variant == "dense":
            return [(tuple(range(self.history)), self.n_img, 1)]
        out, start = [], 0
        for (n, m), r in zip(self.levels, self.ratios, strict=True):
            out.append((tuple(range(start, start + n)), m, r))
            start += n
        return out

    @property
    def span(self) -> int:
        """Frames of history covered (oldest age + 1); for `lstm` / `gru` the burn-in of a slice that starts
        mid-episode (`history`: the RNN's memory is unbounded, its training slices warm it up as long)."""
        if self.recurrent:
            return self.history
        return max(max(ages) for ages, _, _ in self.memory_layout()) + 1

    def memory_tokens(self) -> int:
        """Number of memory tokens the backbone sees (paper config: 1424 compact, 6400 dense; 1 for lstm/gru)."""
        if self.recurrent:
            return 1
        return sum(len(ages) * self.n_cam * m for ages, m, _ in self.memory_layout())

    # ------------------------------------------------------------------ constructors, IO
    @classmethod
    def paper(cls, variant: str = "compact", **overrides: Any) -> CompactVAConfig:
        """The paper's setting: T=20, N_cam=2, N_img=160, levels (4,160),(5,10),(11,2) (r = 1, 16, 80)."""
        # The grid shape only has to split into 160 patches (4x4 cells); the benchmark feeds frame tokens.
        base: dict[str, Any] = dict(variant=variant, n_img=160, grid_shape=(2, 40, 64), history=20,
                    levels=((4, 160), (5, 10), (11, 2)), short_frames=9, d_model=256, n_layers=4, n_heads=8,
                    horizon=64, n_local=4)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def small(cls, variant: str = "compact", **overrides: Any) -> CompactVAConfig:
        """The memdrive default: d_model 64, 2 layers, trains on a CPU."""
        return cls(variant=variant, **overrides)

    def replace(self, **changes: Any) -> CompactVAConfig:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON dict of every field."""
        d = dataclasses.asdict(self)
        d["grid_shape"] = list(self.grid_shape)
        d["levels"] = [list(lv) for lv in self.levels]
        return d

    def to_json(self) -> str:
        """JSON text of the config."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CompactVAConfig:
        """Build from a dict; unknown keys raise ValueError."""
        if not isinstance(d, dict):
            raise ValueError(f"config: expected a JSON object, got {type(d).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"config: unknown fields {unknown}; expected a subset of {sorted(names)}")
        return cls(**d)

    @classmethod
    def from_json(cls, text: str) -> CompactVAConfig:
        """Parse JSON text written by to_json."""
        return cls.from_dict(json.loads(text))
