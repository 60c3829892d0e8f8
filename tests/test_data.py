"""Loading Minari datasets into TensorDicts: equality with the raw episodes, training slices, token cache."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from compact_agent.data.collect import collect
from compact_agent.data.loading import BCData, compute_tokens, dataset_to_tensordict, future_pose_windows
from compact_agent.model.trajectory import TrajectoryTokenizer, ade_fde

FAKE_ID = "test_collect:FakeDrive-v0"
POLICY = "test_collect:fake_expert"


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    path = collect(FAKE_ID, POLICY, 4, 100, root, dataset_id="fake-data-v0", progress=False)
    yield path
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


@pytest.fixture(scope="module")
def episodes(dataset):
    import minari

    return list(minari.load_dataset("fake-data-v0").iterate_episodes())


def test_rows_equal_raw_episodes(dataset, episodes) -> None:
    rows = dataset_to_tensordict(dataset, compute_tokens(dataset))
    assert rows.shape[0] == sum(len(e.rewards) for e in episodes)
    offset = 0
    for i, ep in enumerate(episodes):
        t = len(ep.rewards)
        sl = slice(offset, offset + t)
        for k in ("ego", "objects", "grid"):
            np.testing.assert_array_equal(rows[k][sl].numpy(), ep.observations[k][:t])
        np.testing.assert_array_equal(rows["action"][sl].numpy(), ep.actions)
        np.testing.assert_array_equal(rows["reward"][sl].numpy(), np.asarray(ep.rewards, np.float32))
        np.testing.assert_array_equal(rows["terminated"][sl].numpy(), ep.terminations)
        np.testing.assert_array_equal(rows["info", "ego_x"][sl].numpy(), ep.infos["ego_x"][:t])
        assert (
            (rows["episode"][sl] == i).all() and rows["is_init"][offset] and not rows["is_init"][sl][1:].any()
        )
        # Future: poses t..t+H from the infos, masked where the episode has ended.
        h = rows["future_mask"].shape[1]
        for step in (0, 3, t - 1):
            n_valid = min(h, t - step)
            assert rows["future_mask"][offset + step].tolist() == [True] * n_valid + [False] * (h - n_valid)
            np.testing.assert_allclose(rows["future_pose"][offset + step, : n_valid + 1, 0].numpy(),
                                       ep.infos["ego_x"][step : step + n_valid + 1], rtol=1e-5)
        offset += t


def test_first_accel_token_is_the_action_and_round_trip(dataset) -> None:
    cache = compute_tokens(dataset)
    rows = dataset_to_tensordict(dataset, cache)
    full = rows["future_mask"].all(dim=1)
    moving = rows["pose"][:, 3] > 0.5  # the fake env clips speed at 0: braking at standstill is not seen
    agree = (rows["future_tokens"][:, 0] == rows["action"])[full & moving].float().mean()
    assert agree > 0.9
    tok = cache.tokenizer
    poses = rows["future_pose"][full].double()
    decoded = tok.decode(rows["future_tokens"][full], poses[:, 0], rows["pose"][full, 3].double())
    ade, fde = ade_fde(decoded.double(), poses)
    assert ade < 0.5 and fde < 1.0


def test_token_cache_reused_and_invalidated(dataset) -> None:
    first = compute_tokens(dataset)
    mtime = (dataset / "tokens.npz").stat().st_mtime_ns
    again = compute_tokens(dataset)
    assert (dataset / "tokens.npz").stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(first.future_tokens, again.future_tokens)
    assert again.tokenizer.to_dict() == first.tokenizer.to_dict()
    other = compute_tokens(dataset, TrajectoryTokenizer(n_curv_bins=8, curv_range=(-0.07, 0.07)))
    assert (dataset / "tokens.npz").stat().st_mtime_ns != mtime
    assert other.future_tokens[:, 1::2].max() < 8


def test_training_slices_stay_in_episode_and_load_into_torchrl(dataset) -> None:
    data = BCData.from_datasets([dataset])
    assert data.tokenizer is not None and data.n == dataset_to_tensordict(dataset).shape[0]
    g = torch.Generator().manual_seed(0)
    s = data.sample(16, 12, span=4, generator=g)
    assert s.shape == (16, 12) and s["traj_tokens"].shape == (16, 12, 2 * data.tokenizer.horizon)
    assert s["is_init"][:, 0].all() and not s["is_init"][:, 1:].any()  # the loss mask: tests/test_train_units.py
    assert data.n_episodes == 4
    rb = data.replay_buffer(slice_len=8, batch_size=32)
    torch.manual_seed(0)
    flat = rb.sample()
    assert flat["episode"].shape[0] <= 32 and "ego" in flat.keys()
    # torchrl's SliceSampler keeps each slice inside one episode: consecutive steps of one episode id.
    ep, step = flat["episode"].view(-1, 8), flat["step"].view(-1, 8)
    assert (ep == ep[:, :1]).all() and (step.diff(dim=1) == 1).all()


def test_future_pose_windows_padding() -> None:
    poses = np.array([[0, 0, 0, 1], [1, 0, 0, 1], [2, 0, 0, 1]], dtype=np.float64)
    w, m = future_pose_windows(poses, 3)
    assert w.shape == (2, 4, 3) and m.tolist() == [[True, True, False], [True, False, False]]
    np.testing.assert_allclose(w[1, :, 0], [1, 2, 3, 4])  # constant-velocity extrapolation


def test_bad_input(dataset, tmp_path) -> None:
    with pytest.raises(ValueError, match="not a Minari dataset"):
        BCData.from_datasets([tmp_path])
    with pytest.raises(FileNotFoundError):
        BCData.from_datasets([tmp_path / "nope"])
    with pytest.raises(ValueError, match="at least one dataset"):
        BCData.from_datasets([])


def _copy(dataset, tmp_path):
    import shutil

    dst = tmp_path / "copy"
    shutil.copytree(dataset, dst)
    return dst


def test_data_check_ok(dataset, capsys) -> None:
    from compact_agent.cli.data import check_dataset, main

    summary = check_dataset(str(dataset))
    assert summary["episodes"] == 4 and summary["observation_keys"]["grid"] == [[2, 32, 32], "float32"]
    assert main(["check", str(dataset)]) == 0
    assert "OK" in capsys.readouterr().out


def test_data_check_truncated_file(dataset, tmp_path, capsys) -> None:
    from compact_agent.cli.data import main

    ds = _copy(dataset, tmp_path)
    f = ds / "data" / "main_data.hdf5"
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    assert main(["check", str(ds)]) == 2
    assert "error" in capsys.readouterr().err
    from compact_agent.cli.data import check_dataset

    with pytest.raises(ValueError, match="copy"):
        check_dataset(str(ds))


def test_data_check_nan_and_missing_episode(dataset, tmp_path) -> None:
    import h5py

    from compact_agent.cli.data import check_dataset

    ds = _copy(dataset, tmp_path)
    with h5py.File(ds / "data" / "main_data.hdf5", "a") as f:
        f["episode_1/observations/ego"][3, 0] = np.nan
    with pytest.raises(ValueError, match="episode 1 obs ego: 1 NaN"):
        check_dataset(str(ds))
    with h5py.File(ds / "data" / "main_data.hdf5", "a") as f:
        f["episode_1/observations/ego"][3, 0] = 0.0
        del f["episode_3"]
    with pytest.raises(ValueError, match="invalid|cannot open"):
        check_dataset(str(ds))


def test_data_check_cut_episode(dataset, tmp_path) -> None:
    import h5py

    from compact_agent.cli.data import check_dataset

    ds = _copy(dataset, tmp_path)
    with h5py.File(ds / "data" / "main_data.hdf5", "a") as f:
        g = f["episode_2"]
        for name in ("terminations", "truncations"):
            v = g[name][()]
            v[-1] = False
            del g[name]
            g[name] = v
    with pytest.raises(ValueError, match="exactly one terminal"):
        check_dataset(str(ds))


@pytest.fixture(scope="module")
def expert_left(tmp_path_factory):
    root = tmp_path_factory.mktemp("expert")
    return collect("memdrive/UnprotectedLeft-v0", "expert", 6, 4000, root, progress=False)


def test_tokenizer_on_expert_trajectories(expert_left) -> None:
    cache = compute_tokens(expert_left)
    rows = dataset_to_tensordict(expert_left, cache)
    full = rows["future_mask"].all(dim=1)
    poses = rows["future_pose"][full].double()
    v0 = rows["pose"][full, 3].double()
    tok = cache.tokenizer
    assert tok.n_curv_bins == 32 and tok.curv_range[1] > 0.05  # a left turn: positive curvature in range
    ade, fde = ade_fde(tok.decode(rows["future_tokens"][full], poses[:, 0], v0).double(), poses)
    assert ade < 0.10 and fde < 0.25
    assert (rows["future_tokens"][:, 0] == rows["action"]).float().mean() > 0.9
    s = BCData(rows.select("ego", "objects", "grid", "episode", "step", "is_init", "future_tokens")).sample(
        8, 20, span=20, generator=torch.Generator().manual_seed(0))
    assert s["grid"].shape == (8, 20, 2, 32, 32) and s["traj_tokens"].shape == (8, 20, 16)
