"""Minari datasets -> torchrl replay buffers of steps, with history/future windows and cached trajectory tokens.

We read Minari ourselves: torchrl 0.14.1's `MinariExperienceReplay` returns all-zero data (checked against `minari.load_dataset` in tests/test_data.py).

Storage layout: one row per environment step t of every episode (the final observation, which has no
action, contributes only its pose to the future of earlier rows). Row keys:

    ego [6], objects [8, 7], grid [2, 32, 32]   observation at t (names from the Dict observation space)
    action []                                   int64 action taken at t
    reward, terminated, truncated, done []      result of that action
    episode, step, index []                     int64 episode id, t, global row index
    is_init []                                  bool, t == 0
    pose [4]                                    (x, y, heading, speed) at t, from the info keys
    info.<key> []                               every scalar info key at t (float64 / bool / int64)
    future_pose [H+1, 3]                        poses at t..t+H (extrapolated at constant speed past the end)
    future_controls [H, 2], future_tokens [2H]  unicycle (accel, curvature) and their interleaved tokens
    future_mask [H]                             True where step t+h+1 exists in the episode

Windows (`sample_windows`) are TensorDicts of batch [B]: `ego`, `objects`, `grid` [B, T, ...] (frames
t-T+1..t, oldest first, current last; zero where invalid), `history_mask` [B, T], `history_action` [B, T],
`history_pose` [B, T, 4], and of the current step `action`, `pose`, `future_*`, `episode`, `step`,
`index`, `is_init`. Slices (`sample_slices`) are [B, L] runs of consecutive rows with `mask` and `is_init`
True at the first row of every slice (a recurrent module re-loads its stored state there).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from compact_agent.model.trajectory import TrajectoryTokenizer, poses_to_controls

TOKENS_FILE = "tokens.npz"
TOKENIZER_FILE = "tokenizer.json"
POSE_KEYS = ("ego_x", "ego_y", "ego_heading", "ego_speed")
OBS_KEYS = ("ego", "objects", "grid")


def resolve_dataset_dir(path_or_id: str | os.PathLike) -> Path:
    """Dataset directory (the one holding `data/`) from a path (dataset or its data/ dir) or a Minari id."""
    p = Path(path_or_id).absolute()  # Minari joins relative data paths onto its own root
    if (p / "data" / "metadata.json").exists():
        return p
    if (p / "metadata.json").exists() and p.name == "data":
        return p.parent
    if p.exists():
        raise ValueError(f"{p} is not a Minari dataset (no data/metadata.json)")
    from minari.storage import get_dataset_path

    if not Path(path_or_id).is_absolute():
        q = get_dataset_path(str(path_or_id))
        if (q / "data" / "metadata.json").exists():
            return q
    raise FileNotFoundError(
        f"no Minari dataset at path or id {str(path_or_id)!r} (datasets root for ids: {os.environ.get('MINARI_DATASETS_PATH', '~/.minari/datasets')})"
    )


def open_minari(path_or_id: str | os.PathLike) -> Any:
    """Open a Minari dataset by path or id."""
    import minari

    return minari.MinariDataset(resolve_dataset_dir(path_or_id) / "data")


def episode_metadata(path_or_id: str | os.PathLike, indices: list[int] | None = None) -> list[dict]:
    """Per-episode metadata of a collected dataset: id, seed, total_steps, scenario_params, strings (decoded)."""
    ds = open_minari(path_or_id)
    indices = list(range(ds.total_episodes)) if indices is None else list(indices)
    out = []
    for m in ds.storage.get_episode_metadata(indices):
        opts = m.get("options", {})
        try:
            params = json.loads(opts.get("scenario_params", "{}"))
            strings = json.loads(opts.get("strings", "{}"))
        except (TypeError, json.JSONDecodeError) as exc:
            raise ValueError(f"episode {m.get('id')}: malformed scenario metadata ({exc})") from exc
        out.append(
            {
                "id": int(m["id"]),
                "seed": m.get("seed"),
                "total_steps": int(m["total_steps"]),
                "scenario_params": params,
                "strings": strings,
            }
        )
    return out


def _fingerprint(dataset_dir: Path, tokenizer: TrajectoryTokenizer) -> str:
    """Hash of the dataset files' sizes and mtimes plus the tokenizer: the cache key of tokens.npz."""
    h = hashlib.sha256(json.dumps(tokenizer.to_dict(), sort_keys=True).encode())
    for f in sorted((dataset_dir / "data").rglob("*")):
        if f.is_file():
            st = f.stat()
            h.update(f"{f.relative_to(dataset_dir)}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()


def _episode_poses(ep: Any) -> np.ndarray:
    missing = [k for k in POSE_KEYS if k not in ep.infos]
    if missing:
        raise ValueError(f"episode {ep.id} lacks the pose info keys {missing}")
    return np.stack([np.asarray(ep.infos[k], dtype=np.float64) for k in POSE_KEYS], axis=-1)  # [T+1, 4]


def future_pose_windows(poses: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Per step t of one episode: poses t..t+H [T, H+1, 3] and the validity mask of steps t+1..t+H [T, H].

    Past the final pose the ego is extrapolated at its last speed and heading, so that the masked
    controls stay plausible and do not bias the smoothed valid ones.
    """
    n = poses.shape[0]  # T + 1
    t = n - 1
    if t < 1:
        raise ValueError(f"an episode needs at least one step, got {t}")
    last = poses[-1]
    step = poses[-1, :2] - poses[-2, :2]
    pad = np.repeat(last[None, :3], horizon, axis=0)
    pad[:, :2] = last[:2] + np.arange(1, horizon + 1)[:, None] * step
    ext = np.concatenate([poses[:, :3], pad], axis=0)  # [T+1+H, 3]
    idx = np.arange(t)[:, None] + np.arange(horizon + 1)[None, :]
    mask = (np.arange(t)[:, None] + np.arange(1, horizon + 1)[None, :]) <= t
    return ext[idx], mask


def _iter_episode_poses(ddir: Path) -> Any:
    """Pose arrays [T+1, 4] of every episode; for HDF5 read only the four info datasets, not the frames."""
    meta = json.loads((ddir / "data" / "metadata.json").read_text())
    if meta.get("data_format") != "hdf5":
        for ep in open_minari(ddir).iterate_episodes():
            yield _episode_poses(ep)
        return
    import h5py

    with h5py.File(ddir / "data" / "main_data.hdf5", "r") as f:
        for i in range(int(meta["total_episodes"])):
            infos = f[f"episode_{i}/infos"]
            missing = [k for k in POSE_KEYS if k not in infos]
            if missing:
                raise ValueError(f"episode {i} lacks the pose info keys {missing}")
            yield np.stack([np.asarray(infos[k][()], dtype=np.float64) for k in POSE_KEYS], axis=-1)


@dataclass
class TokenCache:
    """Future poses, controls and tokens of every row of a dataset, with the tokenizer that made them."""

    future_pose: np.ndarray  # [N, H+1, 3] float32
    future_controls: np.ndarray  # [N, H, 2] float32
    future_tokens: np.ndarray  # [N, 2H] int64
    future_mask: np.ndarray  # [N, H] bool
    tokenizer: TrajectoryTokenizer


def compute_tokens(
    dataset_dir: str | os.PathLike,
    tokenizer: TrajectoryTokenizer | None = None,
    fit: bool | None = None,
    chunk: int = 8192,
    use_cache: bool = True,
) -> TokenCache:
    """Tokens of every step of a dataset, computed once and cached as `<dataset>/tokens.npz` + tokenizer.json.

    With no tokenizer a default one is fitted on the dataset (curvature bin percentiles over full windows);
    a given tokenizer is used as is unless `fit=True`. The cache is reused when the dataset files and the
    tokenizer are unchanged.
    """
    ddir = resolve_dataset_dir(dataset_dir)
    fit = tokenizer is None if fit is None else fit
    tok = tokenizer or TrajectoryTokenizer()
    cache, tok_file = ddir / TOKENS_FILE, ddir / TOKENIZER_FILE
    if use_cache and cache.exists() and tok_file.exists():
        cached_tok = TrajectoryTokenizer.load(tok_file)
        with np.load(cache, allow_pickle=False) as z:
            req = json.loads(str(z["request"]))
            same_request = req == {"tokenizer": tok.to_dict(), "fit": fit}
            if same_request and str(z["fingerprint"]) == _fingerprint(ddir, cached_tok):
                return TokenCache(
                    z["future_pose"], z["future_controls"], z["future_tokens"], z["future_mask"], cached_tok
                )
    request = {"tokenizer": tok.to_dict(), "fit": fit}
    windows, masks, speeds = [], [], []
    for poses in _iter_episode_poses(ddir):
        w, m = future_pose_windows(poses, tok.horizon)
        windows.append(w)
        masks.append(m)
        speeds.append(poses[:-1, 3])
    fpose = torch.from_numpy(np.concatenate(windows))
    fmask = np.concatenate(masks)
    v0 = torch.from_numpy(np.concatenate(speeds))
    controls = torch.cat(
        [
            poses_to_controls(fpose[i : i + chunk], tok.dt, v0[i : i + chunk], tok.solver)[0]
            for i in range(0, len(fpose), chunk)
        ]
    )
    if fit:
        full = torch.from_numpy(fmask.all(axis=1))
        tok.fit_controls(controls[full] if bool(full.any()) else controls)
    tokens = tok.quantize(controls)
    out = TokenCache(
        fpose.float().numpy(),
        controls.numpy(),
        tokens.numpy(),
        fmask,
        TrajectoryTokenizer.from_dict(tok.to_dict()),
    )
    if use_cache:
        tok.save(tok_file)
        from compact_agent.io import atomic_path

        with atomic_path(cache, suffix=".npz") as tmp, open(tmp, "wb") as f:
            np.savez(
                f,
                future_pose=out.future_pose,
                future_controls=out.future_controls,
                future_tokens=out.future_tokens,
                future_mask=out.future_mask,
                fingerprint=np.asarray(_fingerprint(ddir, tok)),
                request=np.asarray(json.dumps(request)),
            )
    return out


def dataset_to_tensordict(dataset_dir: str | os.PathLike, tokens: TokenCache | None = None) -> TensorDict:
    """All steps of a Minari dataset as one TensorDict of rows [N] (layout in the module docstring)."""
    try:
        return _dataset_to_tensordict(dataset_dir, tokens)
    except OSError as exc:  # h5py reports truncated or corrupt files as OSError, naming no file
        raise ValueError(f"dataset {dataset_dir}: unreadable data file ({exc}); run "
                         f"`compact-agent data check {dataset_dir}`") from exc


def verify_dataset_files(dataset_dir: str | os.PathLike) -> list[str]:
    """Check the data files against the sha256 recorded in `collection.json` (raise ValueError naming the first
    that differs); return the files verified (none for a dataset not written by `compact-agent collect`)."""
    import json

    from compact_agent.io import verify_checksums

    ddir = resolve_dataset_dir(dataset_dir)
    f = ddir / "collection.json"
    files = json.loads(f.read_text()).get("files") if f.is_file() else None
    if not files:
        return []
    verify_checksums(ddir, files)
    return sorted(files)


def _dataset_to_tensordict(dataset_dir: str | os.PathLike, tokens: TokenCache | None) -> TensorDict:
    verify_dataset_files(dataset_dir)
    ds = open_minari(dataset_dir)
    cols: dict[str, list[np.ndarray]] = {}
    info_keys: list[str] | None = None
    for ep_i, ep in enumerate(ds.iterate_episodes()):
        t = len(ep.rewards)
        obs = ep.observations
        if not isinstance(obs, dict):
            raise ValueError(f"expected Dict observations, got {type(obs).__name__} in episode {ep.id}")
        for k, v in obs.items():
            cols.setdefault(k, []).append(np.asarray(v)[:t])
        cols.setdefault("action", []).append(np.asarray(ep.actions).astype(np.int64).reshape(t))
        cols.setdefault("reward", []).append(np.asarray(ep.rewards, dtype=np.float32))
        cols.setdefault("terminated", []).append(np.asarray(ep.terminations, dtype=bool))
        cols.setdefault("truncated", []).append(np.asarray(ep.truncations, dtype=bool))
        cols.setdefault("episode", []).append(np.full(t, ep_i, dtype=np.int64))
        cols.setdefault("step", []).append(np.arange(t, dtype=np.int64))
        cols.setdefault("pose", []).append(_episode_poses(ep)[:t].astype(np.float32))
        keys = sorted(ep.infos)
        if info_keys is None:
            info_keys = keys
        elif keys != info_keys:
            raise ValueError(f"episode {ep.id} has info keys {keys}, episode 0 has {info_keys}")
        for k in keys:
            v = np.asarray(ep.infos[k])[:t]
            v = (
                v.astype(np.float64)
                if v.dtype.kind == "f"
                else v.astype(np.int64)
                if v.dtype.kind in "iu"
                else v
            )
            cols.setdefault(f"info.{k}", []).append(v)
    if not cols:
        raise ValueError(f"dataset {dataset_dir} has no episodes")
    data = {k: torch.from_numpy(np.concatenate(v)) for k, v in cols.items() if not k.startswith("info.")}
    n = data["action"].shape[0]
    data["done"] = data["terminated"] | data["truncated"]
    data["is_init"] = data["step"] == 0
    data["index"] = torch.arange(n)
    info = {
        k[len("info.") :]: torch.from_numpy(np.concatenate(v))
        for k, v in cols.items()
        if k.startswith("info.")
    }
    td = TensorDict(data, batch_size=[n])
    td["info"] = TensorDict(info, batch_size=[n])
    if tokens is not None:
        if tokens.future_tokens.shape[0] != n:
            raise ValueError(f"token cache has {tokens.future_tokens.shape[0]} rows, the dataset {n}")
        td["future_pose"] = torch.from_numpy(tokens.future_pose)
        td["future_controls"] = torch.from_numpy(tokens.future_controls)
        td["future_tokens"] = torch.from_numpy(tokens.future_tokens)
        td["future_mask"] = torch.from_numpy(tokens.future_mask)
    return td


class SequenceData:
    """A Minari dataset in a torchrl ReplayBuffer, with window and slice sampling that respect episodes."""

    def __init__(
        self,
        dataset: str | os.PathLike,
        history: int = 20,
        tokenizer: TrajectoryTokenizer | None = None,
        storage: str = "tensor",
        scratch_dir: str | os.PathLike | None = None,
        tokens: bool = True,
    ) -> None:
        """Load `dataset` (path or Minari id); `storage` is "tensor" (RAM) or "memmap" (disk, `scratch_dir`)."""
        from torchrl.data import LazyMemmapStorage, LazyTensorStorage, ReplayBuffer

        if not (isinstance(history, int) and history >= 1):
            raise ValueError(f"history must be an int >= 1, got {history!r}")
        if storage not in ("tensor", "memmap"):
            raise ValueError(f"storage must be 'tensor' or 'memmap', got {storage!r}")
        self.dataset_dir = resolve_dataset_dir(dataset)
        self.history = history
        self.token_cache = compute_tokens(self.dataset_dir, tokenizer) if tokens else None
        self.tokenizer = self.token_cache.tokenizer if self.token_cache else None
        td = dataset_to_tensordict(self.dataset_dir, self.token_cache)
        n = td.shape[0]
        store = LazyTensorStorage(n) if storage == "tensor" else LazyMemmapStorage(n, scratch_dir=scratch_dir)
        self.buffer = ReplayBuffer(storage=store)
        self.buffer.extend(td)
        self._td = self.buffer.storage[:]  # a view of the storage, indexed by row
        self.obs_keys = tuple(k for k in OBS_KEYS if k in td.keys())
        self.num_rows = n

    def __len__(self) -> int:
        """Number of rows (steps)."""
        return self.num_rows

    def windows(self, index: torch.Tensor) -> TensorDict:
        """History windows ending at the rows `index` [B] (layout in the module docstring)."""
        index = torch.as_tensor(index, dtype=torch.int64)
        if index.ndim != 1 or (index < 0).any() or (index >= self.num_rows).any():
            raise ValueError(f"index must be a 1-d tensor of rows in [0, {self.num_rows}), got {index}")
        td = self._td
        hist = index[:, None] - (self.history - 1) + torch.arange(self.history)[None, :]  # [B, T]
        safe = hist.clamp_min(0)
        mask = (hist >= 0) & (td["episode"][safe] == td["episode"][index][:, None])
        out = td.exclude(*self.obs_keys, "info")[index]  # exclude first: do not gather frames twice
        for k in (*self.obs_keys, "pose", "action"):
            v = td[k][safe]  # a fresh gathered copy: zero the invalid frames in place
            v[~mask] = 0
            out[k if k in self.obs_keys else f"history_{k}"] = v
        out["history_mask"] = mask
        out["info"] = td["info"][index]
        return out

    def sample_windows(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDict:
        """`batch_size` windows at uniformly random rows."""
        index = torch.randint(0, self.num_rows, (batch_size,), generator=generator)
        return self.windows(index)

    def slices(self, start: torch.Tensor, length: int) -> TensorDict:
        """Runs of `length` consecutive rows from `start` [B] -> [B, L] with `mask` (same episode) and `is_init`."""
        start = torch.as_tensor(start, dtype=torch.int64)
        idx = start[:, None] + torch.arange(length)[None, :]
        safe = idx.clamp_max(self.num_rows - 1)
        mask = (idx < self.num_rows) & (self._td["episode"][safe] == self._td["episode"][start][:, None])
        out = self._td[safe]  # advanced indexing: already a copy
        out["mask"] = mask
        is_init = out["is_init"].clone()
        is_init[:, 0] = True
        out["is_init"] = is_init & mask
        return out

    def sample_slices(
        self, batch_size: int, length: int, generator: torch.Generator | None = None
    ) -> TensorDict:
        """`batch_size` slices of `length` rows starting at uniformly random rows (padded past episode ends)."""
        if not (isinstance(length, int) and length >= 1):
            raise ValueError(f"slice length must be an int >= 1, got {length!r}")
        return self.slices(torch.randint(0, self.num_rows, (batch_size,), generator=generator), length)

    def slice_buffer(self, slice_len: int, batch_size: int) -> Any:
        """A torchrl ReplayBuffer over the same rows with `SliceSampler(traj_key="episode")` (flat output)."""
        from torchrl.data import ReplayBuffer, SliceSampler

        sampler = SliceSampler(slice_len=slice_len, traj_key="episode", strict_length=False)
        return ReplayBuffer(storage=self.buffer.storage, sampler=sampler, batch_size=batch_size)
