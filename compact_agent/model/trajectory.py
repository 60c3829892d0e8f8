"""Unicycle trajectory tokenizer: ego poses <-> (acceleration, curvature) controls <-> discrete tokens.

Model (exact for a unicycle with piecewise-constant acceleration and curvature per step of length dt):

    v[t+1]  = v[t] + a[t] * dt
    s[t]    = dt * (v[t] + v[t+1]) / 2                      (distance, trapezoidal)
    th[t+1] = th[t] + k[t] * s[t]
    p[t+1]  = p[t] + s[t] * sinc(dth/2) * (cos, sin)(th_mid)  (chord of the circular arc)

`poses_to_controls` inverts this from noisy poses in four regularised least-squares solves (heading, speed,
acceleration, curvature), each a small SPD system solved batched by Cholesky. `controls_to_poses` is the
forward model. `TrajectoryTokenizer` quantises controls into uniform bins and interleaves the tokens as
`[a1, k1, a2, k2, ...]`: even positions index `accel_bins` (by default the env's action bins, so the first
acceleration token of an expert step is the env action), odd positions index the curvature bins.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

# docs/contracts.md: Discrete(7) longitudinal acceleration bins (m/s^2), exported as memdrive.ACCEL_BINS.
# Kept here as well so the tokenizer does not import the env package; a test checks they agree.
CONTRACT_ACCEL_BINS: tuple[float, ...] = (-6.0, -3.0, -1.5, 0.0, 1.0, 2.0, 3.0)

DEFAULT_DT = 0.25
DEFAULT_HORIZON = 8
TOKENIZER_VERSION = 1


@dataclass(frozen=True)
class SolverConfig:
    """Regularisation weights of the pose -> control inversion (dimensionless relative to the data terms)."""

    heading_smooth: float = 1e-5  # second-difference weight on the heading
    heading_node_weight: float = 0.1  # trust in the measured heading where the chord direction is known
    moving_speed: float = 0.5  # m/s above which a step's chord direction defines the heading
    speed_smooth: float = 1e-4  # second-difference weight on the speed
    speed_prior_weight: float = 100.0  # weight of a given initial speed
    accel_smooth: float = 1e-4  # second-difference weight on the acceleration
    curv_smooth: float = 1e-3  # second-difference weight on the curvature (relative to the mean step^2)
    curv_min_step: float = 0.05  # m: steps much shorter than this carry no curvature information
    ridge: float = 1e-9  # Tikhonov ridge, raised x100 until the Cholesky factorisation succeeds


def _check_poses(poses: torch.Tensor) -> None:
    if not isinstance(poses, torch.Tensor):
        raise ValueError(f"poses must be a torch.Tensor of shape [B, H+1, 3], got {type(poses).__name__}")
    if poses.ndim != 3 or poses.shape[-1] != 3 or poses.shape[1] < 2:
        raise ValueError(f"poses must have shape [B, H+1>=2, 3] (x, y, heading), got {tuple(poses.shape)}")
    if not torch.isfinite(poses).all():
        raise ValueError("poses contain NaN or infinite values")


def _check_dt(dt: float) -> None:
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")


def _wrap(angle: torch.Tensor) -> torch.Tensor:
    return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi


def _second_diff(n: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """[n-2, n] second-difference operator (empty when n < 3)."""
    d = torch.zeros(max(n - 2, 0), n, dtype=dtype, device=device)
    for i in range(n - 2):
        d[i, i], d[i, i + 1], d[i, i + 2] = 1.0, -2.0, 1.0
    return d


def _spd_solve(lhs: torch.Tensor, rhs: torch.Tensor, ridge: float) -> torch.Tensor:
    """Solve lhs x = rhs for batched SPD lhs [B, n, n], rhs [B, n] by Cholesky, raising the ridge if needed."""
    eye = torch.eye(lhs.shape[-1], dtype=lhs.dtype, device=lhs.device)
    scale = lhs.diagonal(dim1=-2, dim2=-1).abs().amax(dim=-1).clamp_min(1.0)[:, None, None]
    r = ridge
    for _ in range(8):
        chol, info = torch.linalg.cholesky_ex(lhs + r * scale * eye)
        if bool((info == 0).all()):
            return torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1)
        r = max(r * 100.0, 1e-12)
    raise ValueError(f"least-squares system stayed singular up to ridge {r:g}; check the input poses")


def smooth_heading(
    poses: torch.Tensor, dt: float = DEFAULT_DT, cfg: SolverConfig | None = None
) -> torch.Tensor:
    """Smoothed, unwrapped heading [B, H+1] from poses [B, H+1, 3] by regularised least squares.

    Where the ego moves, the chord direction of each step defines the mid-step heading (robust to the slip
    angle of a bicycle model and to heading noise); the measured heading anchors standstill. Measured headings
    more than 90 degrees from the running reference are taken as flips and turned by pi.
    """
    _check_poses(poses)
    _check_dt(dt)
    cfg = cfg or SolverConfig()
    p = poses.to(torch.float64)
    b, n = p.shape[0], p.shape[1]
    delta = p[:, 1:, :2] - p[:, :-1, :2]
    dist = delta.norm(dim=-1)
    chord = torch.atan2(delta[..., 1], delta[..., 0])
    moving = (dist / (cfg.moving_speed * dt)).clamp(0.0, 1.0)
    # Sequential unwrapping against a running reference: cheap (n is the horizon) and handles flips.
    meas = torch.empty(b, n, dtype=torch.float64, device=p.device)
    ref_chord = torch.empty(b, n - 1, dtype=torch.float64, device=p.device)
    ref = p[:, 0, 2]
    for t in range(n):
        h = ref + _wrap(p[:, t, 2] - ref)
        flip = (h - ref).abs() > math.pi / 2
        h = torch.where(flip, h - torch.sign(h - ref) * math.pi, h)
        meas[:, t] = h
        if t < n - 1:
            c = h + _wrap(chord[:, t] - h)
            ref_chord[:, t] = c
            ref = torch.where(moving[:, t] > 0.5, c, h)
    # Data terms: nodes weighted lightly where moving, fully at standstill; mid-steps by how much it moves.
    node_w = torch.ones(b, n, dtype=torch.float64, device=p.device)
    node_w[:, :-1] = torch.minimum(node_w[:, :-1], 1.0 - (1.0 - cfg.heading_node_weight) * moving)
    node_w[:, 1:] = torch.minimum(node_w[:, 1:], 1.0 - (1.0 - cfg.heading_node_weight) * moving)
    mid = torch.zeros(n - 1, n, dtype=torch.float64, device=p.device)
    idx = torch.arange(n - 1)
    mid[idx, idx] = 0.5
    mid[idx, idx + 1] = 0.5
    d2 = _second_diff(n, torch.float64, p.device)
    lhs = torch.diag_embed(node_w) + torch.einsum("ti,bt,tj->bij", mid, moving, mid)
    lhs = lhs + cfg.heading_smooth * (d2.T @ d2)
    rhs = node_w * meas + torch.einsum("ti,bt->bi", mid, moving * ref_chord)
    return _spd_solve(lhs, rhs, cfg.ridge)


def _step_distance(poses: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Signed arc length per step [B, H] from positions and the smoothed heading."""
    delta = poses[:, 1:, :2] - poses[:, :-1, :2]
    mid = 0.5 * (heading[:, 1:] + heading[:, :-1])
    along = delta[..., 0] * torch.cos(mid) + delta[..., 1] * torch.sin(mid)
    dth = heading[:, 1:] - heading[:, :-1]
    # Chord -> arc; sinc is bounded away from 0 only for |dth| < 2 pi, so clamp against wild inputs.
    return along / torch.sinc(dth / (2 * math.pi)).clamp_min(0.1)


def estimate_speed(
    poses: torch.Tensor,
    heading: torch.Tensor,
    dt: float = DEFAULT_DT,
    v0: torch.Tensor | None = None,
    cfg: SolverConfig | None = None,
) -> torch.Tensor:
    """Speed [B, H+1] from trapezoidal kinematics v[t] + v[t+1] = 2 s[t] / dt, regularised least squares."""
    cfg = cfg or SolverConfig()
    s = _step_distance(poses.to(torch.float64), heading)
    b, h = s.shape
    n = h + 1
    avg = torch.zeros(h, n, dtype=torch.float64, device=s.device)
    idx = torch.arange(h)
    avg[idx, idx] = 1.0
    avg[idx, idx + 1] = 1.0
    d2 = _second_diff(n, torch.float64, s.device)
    lhs = (avg.T @ avg + cfg.speed_smooth * (d2.T @ d2)).expand(b, n, n).clone()
    rhs = (2.0 / dt) * (s @ avg)
    if v0 is not None:
        v0 = _as_batch_vector(v0, b, "v0").to(torch.float64)
        lhs[:, 0, 0] += cfg.speed_prior_weight
        rhs[:, 0] += cfg.speed_prior_weight * v0
    return _spd_solve(lhs, rhs, cfg.ridge)


def _as_batch_vector(x: torch.Tensor | float | Sequence[float], b: int, name: str) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=torch.float64)
    if t.ndim == 0:
        t = t.expand(b)
    if t.shape != (b,):
        raise ValueError(f"{name} must be a scalar or have shape [{b}], got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return t


def poses_to_controls(
    poses: torch.Tensor,
    dt: float = DEFAULT_DT,
    v0: torch.Tensor | None = None,
    cfg: SolverConfig | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Poses [B, H+1, 3] -> (controls [B, H, 2] = (accel m/s^2, curvature 1/m), initial speed [B]).

    `v0` (the measured initial speed, e.g. `ego_speed`) pins the speed profile; without it the speed is
    inferred from the positions alone. Returns float32 on the input's device.
    """
    _check_poses(poses)
    _check_dt(dt)
    cfg = cfg or SolverConfig()
    p = poses.to(torch.float64)
    b, n = p.shape[0], p.shape[1]
    h = n - 1
    theta = smooth_heading(p, dt, cfg)
    v = estimate_speed(p, theta, dt, v0, cfg)
    lower = torch.tril(torch.ones(h, h, dtype=torch.float64, device=p.device))
    # Acceleration: v[1:] - v[0] = dt * cumsum(a), with second-difference smoothness on a.
    d2h = _second_diff(h, torch.float64, p.device)
    a_mat = dt * lower
    lhs = (a_mat.T @ a_mat + cfg.accel_smooth * dt**2 * (d2h.T @ d2h)).expand(b, h, h)
    rhs = (v[:, 1:] - v[:, :1]) @ a_mat
    accel = _spd_solve(lhs, rhs, cfg.ridge)
    # Curvature from the reconstructed speed: th[1:] - th[0] = cumsum(k * s).
    v_rec = torch.cat([v[:, :1], v[:, :1] + dt * torch.cumsum(accel, dim=1)], dim=1)
    s = 0.5 * dt * (v_rec[:, 1:] + v_rec[:, :-1])
    k_mat = lower.expand(b, h, h) * s[:, None, :]
    # Scale the smoothness with the typical step length so that standstill (s ~ 0) still gives k ~ 0.
    s_ref = s.abs().mean(dim=1).clamp_min(0.1 * dt)[:, None, None]
    # The ridge makes curvature fade to 0 over steps much shorter than `curv_min_step` (standstill jitter).
    eye = torch.eye(h, dtype=torch.float64, device=p.device)
    lhs = (
        k_mat.transpose(1, 2) @ k_mat
        + cfg.curv_smooth * s_ref**2 * (d2h.T @ d2h)
        + cfg.curv_min_step**2 * eye
    )
    rhs = torch.einsum("bti,bt->bi", k_mat, theta[:, 1:] - theta[:, :1])
    curv = _spd_solve(lhs, rhs, cfg.ridge)
    controls = torch.stack([accel, curv], dim=-1)
    return controls.to(dtype=torch.float32, device=poses.device), v[:, 0].to(torch.float32)


def controls_to_poses(
    controls: torch.Tensor, init_pose: torch.Tensor, v0: torch.Tensor | float, dt: float = DEFAULT_DT
) -> torch.Tensor:
    """Controls [B, H, 2] + initial pose [B, 3] + initial speed [B] -> poses [B, H+1, 3] (unicycle forward)."""
    if not isinstance(controls, torch.Tensor) or controls.ndim != 3 or controls.shape[-1] != 2:
        shape = tuple(controls.shape) if isinstance(controls, torch.Tensor) else type(controls).__name__
        raise ValueError(f"controls must be a tensor of shape [B, H, 2] (accel, curvature), got {shape}")
    if not torch.isfinite(controls).all():
        raise ValueError("controls contain NaN or infinite values")
    b = controls.shape[0]
    init_pose = torch.as_tensor(init_pose)
    if init_pose.shape != (b, 3) or not torch.isfinite(init_pose).all():
        raise ValueError(f"init_pose must be finite with shape [{b}, 3], got {tuple(init_pose.shape)}")
    _check_dt(dt)
    c = controls.to(torch.float64)
    v0t = _as_batch_vector(v0, b, "v0").to(c.device)
    v = torch.cat([v0t[:, None], v0t[:, None] + dt * torch.cumsum(c[..., 0], dim=1)], dim=1)
    s = 0.5 * dt * (v[:, 1:] + v[:, :-1])
    dth = c[..., 1] * s
    th0 = init_pose[:, 2].to(torch.float64)
    theta = torch.cat([th0[:, None], th0[:, None] + torch.cumsum(dth, dim=1)], dim=1)
    mid = 0.5 * (theta[:, 1:] + theta[:, :-1])
    chord = s * torch.sinc(dth / (2 * math.pi))
    xy0 = init_pose[:, None, :2].to(torch.float64)
    steps = torch.stack([chord * torch.cos(mid), chord * torch.sin(mid)], dim=-1)
    xy = torch.cat([xy0, xy0 + torch.cumsum(steps, dim=1)], dim=1)
    return torch.cat([xy, theta[..., None]], dim=-1).to(dtype=controls.dtype, device=controls.device)


def ade_fde(pred: torch.Tensor, target: torch.Tensor) -> tuple[float, float]:
    """Average and final displacement error (m) of pose tensors [B, H+1, >=2], over steps 1..H."""
    err = (pred[:, 1:, :2].double() - target[:, 1:, :2].double()).norm(dim=-1)
    return float(err.mean()), float(err[:, -1].mean())


@dataclass
class TrajectoryTokenizer:
    """Uniform-bin tokenizer of unicycle controls, tokens interleaved `[a1, k1, ..., aH, kH]` (int64).

    Acceleration token i means `accel_bins[i]` (default: the env action bins, so token == env action);
    curvature token j means `curv_bins[j]`, `n_curv_bins` values uniform between data percentiles (`fit`).
    """

    horizon: int = DEFAULT_HORIZON
    dt: float = DEFAULT_DT
    n_curv_bins: int = 32
    accel_bins: tuple[float, ...] = CONTRACT_ACCEL_BINS
    curv_range: tuple[float, float] = (-0.15, 0.16)  # 0.01 steps, 0 on a bin; `fit` replaces it
    percentiles: tuple[float, float] = (1.0, 99.0)
    solver: SolverConfig = field(default_factory=SolverConfig)

    def __post_init__(self) -> None:
        if not (isinstance(self.horizon, int) and self.horizon >= 1):
            raise ValueError(f"horizon must be an int >= 1, got {self.horizon!r}")
        _check_dt(self.dt)
        if not (isinstance(self.n_curv_bins, int) and self.n_curv_bins >= 2):
            raise ValueError(f"n_curv_bins must be an int >= 2, got {self.n_curv_bins!r}")
        bins = tuple(float(x) for x in self.accel_bins)
        if len(bins) < 2 or any(b2 <= b1 for b1, b2 in zip(bins, bins[1:], strict=False)):
            raise ValueError(f"accel_bins must be >= 2 strictly increasing values, got {self.accel_bins!r}")
        self.accel_bins = bins
        lo, hi = (float(x) for x in self.curv_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"curv_range must be finite (lo, hi) with lo < hi, got {self.curv_range!r}")
        self.curv_range = (lo, hi)
        p_lo, p_hi = self.percentiles
        if not (0.0 <= p_lo < p_hi <= 100.0):
            raise ValueError(f"percentiles must satisfy 0 <= lo < hi <= 100, got {self.percentiles!r}")

    @property
    def curv_bins(self) -> torch.Tensor:
        """Curvature bin centres [n_curv_bins] (1/m)."""
        return torch.linspace(self.curv_range[0], self.curv_range[1], self.n_curv_bins, dtype=torch.float64)

    @property
    def vocab_sizes(self) -> tuple[int, int]:
        """(number of acceleration tokens, number of curvature tokens)."""
        return len(self.accel_bins), self.n_curv_bins

    def _check_horizon(self, poses: torch.Tensor) -> None:
        _check_poses(poses)
        if poses.shape[1] != self.horizon + 1:
            raise ValueError(f"poses must have H+1={self.horizon + 1} steps, got shape {tuple(poses.shape)}")

    def fit(self, poses: torch.Tensor, v0: torch.Tensor | None = None) -> TrajectoryTokenizer:
        """Set the curvature range to the configured percentiles of the controls of `poses` [B, H+1, 3]."""
        self._check_horizon(poses)
        controls, _ = poses_to_controls(poses, self.dt, v0, self.solver)
        return self.fit_controls(controls)

    def fit_controls(self, controls: torch.Tensor) -> TrajectoryTokenizer:
        """Set the curvature range from controls [..., 2] (percentiles of the curvature)."""
        k = controls[..., 1].reshape(-1).double()
        if k.numel() == 0 or not torch.isfinite(k).all():
            raise ValueError("fit needs a non-empty, finite set of controls")
        lo = float(torch.quantile(k, self.percentiles[0] / 100.0))
        hi = float(torch.quantile(k, self.percentiles[1] / 100.0))
        # Keep zero curvature representable and the range non-degenerate (all-straight data).
        lo, hi = min(lo, -1e-3), max(hi, 1e-3)
        # Shift the grid so that zero curvature is a bin centre: straight driving must not drift.
        step = (hi - lo) / (self.n_curv_bins - 1)
        lo = round(lo / step) * step
        self.curv_range = (lo, lo + step * (self.n_curv_bins - 1))
        return self

    def quantize(self, controls: torch.Tensor) -> torch.Tensor:
        """Controls [B, H, 2] -> interleaved tokens [B, 2H] int64 (nearest bin, clamped to the range)."""
        if not isinstance(controls, torch.Tensor) or controls.ndim != 3 or controls.shape[-1] != 2:
            raise ValueError(
                f"controls must have shape [B, H, 2], got {getattr(controls, 'shape', controls)}"
            )
        if not torch.isfinite(controls).all():
            raise ValueError("controls contain NaN or infinite values")
        c = controls.double()
        abins = torch.tensor(self.accel_bins, dtype=torch.float64, device=c.device)
        a_tok = (c[..., 0, None] - abins).abs().argmin(dim=-1)
        lo, hi = self.curv_range
        step = (hi - lo) / (self.n_curv_bins - 1)
        k_tok = torch.round((c[..., 1] - lo) / step).clamp(0, self.n_curv_bins - 1).long()
        return torch.stack([a_tok, k_tok], dim=-1).reshape(c.shape[0], -1)

    def dequantize(self, tokens: torch.Tensor) -> torch.Tensor:
        """Interleaved tokens [B, 2H] -> controls [B, H, 2] (bin values, float32)."""
        if not isinstance(tokens, torch.Tensor) or tokens.ndim != 2 or tokens.shape[1] % 2:
            raise ValueError(f"tokens must have shape [B, 2H], got {getattr(tokens, 'shape', tokens)}")
        if tokens.dtype.is_floating_point or tokens.dtype == torch.bool:
            raise ValueError(f"tokens must be integers, got dtype {tokens.dtype}")
        t = tokens.reshape(tokens.shape[0], -1, 2)
        na, nk = self.vocab_sizes
        if (
            (t[..., 0] < 0).any()
            or (t[..., 0] >= na).any()
            or (t[..., 1] < 0).any()
            or (t[..., 1] >= nk).any()
        ):
            raise ValueError(f"token out of range: acceleration tokens need [0, {na}), curvature [0, {nk})")
        abins = torch.tensor(self.accel_bins, dtype=torch.float64, device=tokens.device)
        a = abins[t[..., 0]]
        k = self.curv_bins.to(tokens.device)[t[..., 1]]
        return torch.stack([a, k], dim=-1).float()

    def encode(self, poses: torch.Tensor, v0: torch.Tensor | None = None) -> torch.Tensor:
        """Poses [B, H+1, 3] (+ initial speed [B]) -> tokens [B, 2H] int64."""
        self._check_horizon(poses)
        controls, _ = poses_to_controls(poses, self.dt, v0, self.solver)
        return self.quantize(controls)

    def decode(self, tokens: torch.Tensor, init_pose: torch.Tensor, v0: torch.Tensor | float) -> torch.Tensor:
        """Tokens [B, 2H] + initial pose [B, 3] + speed [B] -> poses [B, H+1, 3]."""
        return controls_to_poses(self.dequantize(tokens), init_pose, v0, self.dt)

    def to_dict(self) -> dict:
        """JSON-able description (everything needed to rebuild the tokenizer)."""
        return {
            "version": TOKENIZER_VERSION,
            "horizon": self.horizon,
            "dt": self.dt,
            "n_curv_bins": self.n_curv_bins,
            "accel_bins": list(self.accel_bins),
            "curv_range": list(self.curv_range),
            "percentiles": list(self.percentiles),
            "solver": dict(self.solver.__dict__),
            "layout": "interleaved [a1, k1, ..., aH, kH]; a indexes accel_bins, k indexes curv_bins",
        }

    @classmethod
    def from_dict(cls, d: dict) -> TrajectoryTokenizer:
        """Rebuild from `to_dict()` output."""
        if not isinstance(d, dict) or d.get("version") != TOKENIZER_VERSION:
            raise ValueError(f"not a version-{TOKENIZER_VERSION} tokenizer description: {str(d)[:80]}")
        try:
            return cls(
                horizon=int(d["horizon"]),
                dt=float(d["dt"]),
                n_curv_bins=int(d["n_curv_bins"]),
                accel_bins=tuple(d["accel_bins"]),
                curv_range=tuple(d["curv_range"]),
                percentiles=tuple(d["percentiles"]),
                solver=SolverConfig(**d["solver"]),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed tokenizer description: {exc}") from exc

    def save(self, path: str | os.PathLike) -> None:
        """Write the tokenizer as JSON, atomically (temp file + rename)."""
        from compact_agent.io import atomic_write_text

        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2, sort_keys=True))

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrajectoryTokenizer:
        """Read a tokenizer written by `save`."""
        text = Path(path).read_text()
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from exc
        return cls.from_dict(d)
