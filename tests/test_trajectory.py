"""Unicycle trajectory tokenizer: inversion accuracy, robustness, quantisation, save/load."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from compact_agent.model.trajectory import (
    CONTRACT_ACCEL_BINS,
    TrajectoryTokenizer,
    ade_fde,
    controls_to_poses,
    poses_to_controls,
)


def _synthetic(b: int = 128, h: int = 8, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact unicycle trajectories (forward driving) with their controls and initial speeds."""
    g = torch.Generator().manual_seed(seed)
    v0 = 2.0 + 13.0 * torch.rand(b, generator=g, dtype=torch.float64)
    a = 0.5 * torch.randn(b, h, generator=g, dtype=torch.float64)
    k = 0.05 * torch.randn(b, h, generator=g, dtype=torch.float64)
    init = 10.0 * torch.randn(b, 3, generator=g, dtype=torch.float64)
    controls = torch.stack([a, k], dim=-1)
    return controls_to_poses(controls, init, v0), controls, v0


def test_continuous_round_trip_below_1cm() -> None:
    poses, controls, v0 = _synthetic()
    rec, v0_hat = poses_to_controls(poses, v0=v0)
    back = controls_to_poses(rec.double(), poses[:, 0], v0_hat.double())
    ade, fde = ade_fde(back, poses)
    assert ade < 0.01 and fde < 0.02
    assert (rec.double() - controls).abs()[..., 1].max() < 0.02


def test_round_trip_without_initial_speed() -> None:
    poses, _, v0 = _synthetic(seed=1)
    rec, v0_hat = poses_to_controls(poses)
    assert (v0_hat.double() - v0).abs().max() < 0.2
    ade, _ = ade_fde(controls_to_poses(rec.double(), poses[:, 0], v0_hat.double()), poses)
    assert ade < 0.01


def test_heading_wraps_around_pi() -> None:
    # A left turn through heading +-pi: naive differences would see a 2 pi jump.
    controls = torch.zeros(1, 8, 2, dtype=torch.float64)
    controls[..., 1] = 0.1
    init = torch.tensor([[0.0, 0.0, math.pi - 0.3]], dtype=torch.float64)
    poses = controls_to_poses(controls, init, torch.tensor([8.0], dtype=torch.float64))
    poses[..., 2] = torch.remainder(poses[..., 2] + math.pi, 2 * math.pi) - math.pi
    rec, _ = poses_to_controls(poses, v0=torch.tensor([8.0]))
    assert torch.allclose(rec[..., 1], torch.full((1, 8), 0.1), atol=5e-3)


def test_standing_still_and_heading_flips_give_finite_tokens() -> None:
    tok = TrajectoryTokenizer()
    g = torch.Generator().manual_seed(0)
    still = torch.zeros(3, 9, 3)
    still[..., 2] = 0.05 * torch.randn(3, 9, generator=g)
    still[1, ::2, 2] += math.pi  # heading flips by pi at standstill
    still[2, :, :2] += 0.01 * torch.randn(9, 2, generator=g)  # 1 cm position jitter
    controls, _ = poses_to_controls(still, v0=torch.zeros(3))
    assert torch.isfinite(controls).all()
    tokens = tok.encode(still, v0=torch.zeros(3))
    assert tokens.dtype == torch.int64 and tokens.shape == (3, 16)
    zero_a = CONTRACT_ACCEL_BINS.index(0.0)
    # Clean standstill (even with flips): zero acceleration and the zero-curvature bin.
    assert (tokens[:2, 0::2] == zero_a).all()
    k_zero = int(torch.argmin(tok.curv_bins.abs()))
    assert (tokens[:2, 1::2] == k_zero).all()


def test_heading_flip_while_moving_is_ignored() -> None:
    poses, controls, v0 = _synthetic(b=4, seed=3)
    noisy = poses.clone()
    noisy[:, 4, 2] += math.pi
    rec, _ = poses_to_controls(noisy, v0=v0)
    assert (rec[..., 1].double() - controls[..., 1]).abs().max() < 0.02


def test_very_short_episodes() -> None:
    poses, _, v0 = _synthetic(b=5)
    rec, _ = poses_to_controls(poses[:, :2], v0=v0)
    assert rec.shape == (5, 1, 2) and torch.isfinite(rec).all()
    tok = TrajectoryTokenizer(horizon=1)
    assert tok.encode(poses[:, :2], v0=v0).shape == (5, 2)


@pytest.mark.parametrize(
    "bad",
    [torch.zeros(2, 9), torch.zeros(2, 1, 3), torch.zeros(2, 9, 2), torch.full((2, 9, 3), float("nan"))],
)
def test_bad_input_raises(bad: torch.Tensor) -> None:
    with pytest.raises(ValueError):
        poses_to_controls(bad)


def test_tokenizer_rejects_wrong_horizon_and_bad_tokens() -> None:
    tok = TrajectoryTokenizer(horizon=8)
    with pytest.raises(ValueError, match="H\\+1=9"):
        tok.encode(torch.zeros(1, 5, 3))
    with pytest.raises(ValueError, match="out of range"):
        tok.dequantize(torch.full((1, 16), 99))
    with pytest.raises(ValueError, match="n_curv_bins"):
        TrajectoryTokenizer(n_curv_bins=1)


@settings(max_examples=40, deadline=None)
@given(
    v0=st.floats(1.0, 20.0),
    a=st.lists(st.floats(-2.0, 2.0), min_size=8, max_size=8),
    k=st.lists(st.floats(-0.1, 0.1), min_size=8, max_size=8),
    th0=st.floats(-math.pi, math.pi),
)
def test_round_trip_property(v0: float, a: list[float], k: list[float], th0: float) -> None:
    speeds = v0 + 0.25 * np.cumsum(a)
    if speeds.min() < 0.5:  # the model is forward driving; reversing is out of scope
        return
    controls = torch.tensor([list(zip(a, k, strict=True))], dtype=torch.float64)
    init = torch.tensor([[1.0, -2.0, th0]], dtype=torch.float64)
    poses = controls_to_poses(controls, init, torch.tensor([v0], dtype=torch.float64))
    rec, v0_hat = poses_to_controls(poses, v0=torch.tensor([v0]))
    back = controls_to_poses(rec.double(), init, v0_hat.double())
    ade, fde = ade_fde(back, poses)
    assert ade < 0.02 and fde < 0.05


def test_quantised_round_trip_and_accel_tokens_equal_bins() -> None:
    # Controls exactly on the acceleration bins: the acceleration tokens recover them exactly.
    g = torch.Generator().manual_seed(5)
    b = 64
    a_idx = torch.randint(3, 7, (b, 8), generator=g)  # non-negative bins keep the speed positive
    accel = torch.tensor(CONTRACT_ACCEL_BINS, dtype=torch.float64)[a_idx]
    k = 0.04 * torch.randn(b, 8, generator=g, dtype=torch.float64)
    init = torch.zeros(b, 3, dtype=torch.float64)
    v0 = 3.0 + 5.0 * torch.rand(b, generator=g, dtype=torch.float64)
    poses = controls_to_poses(torch.stack([accel, k], -1), init, v0)
    tok = TrajectoryTokenizer().fit(poses.float(), v0=v0)
    tokens = tok.encode(poses.float(), v0=v0)
    assert torch.equal(tokens[:, 0::2], a_idx)
    ade, fde = ade_fde(tok.decode(tokens, init, v0).double(), poses)
    assert ade < 0.3 and fde < 0.6


def test_fit_sets_percentile_range() -> None:
    controls = torch.zeros(1, 1000, 2)
    controls[0, :, 1] = torch.linspace(-0.1, 0.1, 1000)
    tok = TrajectoryTokenizer(percentiles=(1.0, 99.0)).fit_controls(controls)
    step = (tok.curv_range[1] - tok.curv_range[0]) / 31
    assert tok.curv_range[0] == pytest.approx(-0.098, abs=step)
    assert tok.curv_range[1] == pytest.approx(0.098, abs=step)
    assert tok.curv_bins.abs().min() < 1e-12  # zero curvature is a bin centre


def test_save_load_round_trip(tmp_path) -> None:
    tok = TrajectoryTokenizer(n_curv_bins=16, curv_range=(-0.05, 0.07))
    path = tmp_path / "tok.json"
    tok.save(path)
    assert not list(tmp_path.glob(".*tmp"))
    back = TrajectoryTokenizer.load(path)
    assert back.to_dict() == tok.to_dict()
    path.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        TrajectoryTokenizer.load(path)


def test_contract_accel_bins_match_memdrive() -> None:
    import memdrive

    assert tuple(float(x) for x in memdrive.ACCEL_BINS) == CONTRACT_ACCEL_BINS
