"""Minari datasets -> TensorDicts of steps with cached trajectory tokens, and the slices BC trains on.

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

Training rows (`BCData`, what BC and DAgger train on): the ROW_KEYS of every step, sampled as [B, L] slices
of consecutive steps within an episode, with `is_init` True at each slice start (a recurrent module re-loads
its stored state there) and `loss_mask` where a step's memory is exact (docs/training.md).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict

from compact_agent.model.trajectory import TrajectoryTokenizer, poses_to_controls

if TYPE_CHECKING:  # typing only: minari is imported lazily
    from minari import EpisodeData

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


def _episode_poses(ep: EpisodeData) -> np.ndarray:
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


# ----------------------------------------------------------------------------------------------- training rows

# The keys of a training row (what BC and DAgger read; DAgger rounds are stored with the same keys).
ROW_KEYS = ("ego", "objects", "grid", "episode", "step", "is_init", "future_tokens")


class BCData:
    """Rows of expert (and DAgger) steps, sampled as fixed-length slices within episodes."""

    def __init__(self, rows: TensorDict) -> None:
        self.rows = rows
        self.tokenizer: TrajectoryTokenizer | None = None
        self.sources: set[str] = {"expert"}
        self._index()

    def _index(self) -> None:
        self.n = self.rows.shape[0]
        self.n_episodes = int(self.rows["episode"].max()) + 1 if self.n else 0
        first = self.rows["step"] == 0
        self.episode_starts = torch.nonzero(first).squeeze(1)
        a = self.rows["future_tokens"][:, 0]
        # Key frames: the expert changes its action here (the copycat shortcut "repeat the last action",
        # which the ego's measured acceleration makes available, is wrong exactly on these steps).
        self.changed = (a != torch.cat([a[:1], a[:-1]])) & ~first

    def add(self, rows: TensorDict, source: str) -> None:
        """Append the rows of `source` once (their episode ids are renumbered after the existing ones)."""
        if source in self.sources:
            raise ValueError(f"rows of {source!r} are already in the training data")
        self.sources.add(source)
        rows = rows.clone()
        rows["episode"] = rows["episode"] + self.n_episodes
        self.rows = torch.cat([self.rows, rows.to(self.rows.device)], 0)
        self._index()

    @classmethod
    def from_datasets(cls, paths: list[str | os.PathLike], tokenizer: TrajectoryTokenizer | None = None) -> BCData:
        """The training rows of Minari datasets (paths or ids), tokenised by `tokenizer` (default: one fitted
        on the first dataset, as a training run does); the tokenizer is `self.tokenizer`."""
        rows, tok = load_rows([str(resolve_dataset_dir(p)) for p in paths], tokenizer, fit_first=tokenizer is None)
        data = cls(rows)
        data.tokenizer = tok
        return data

    def replay_buffer(self, slice_len: int, batch_size: int) -> Any:
        """The rows in a torchrl ReplayBuffer sampled by `SliceSampler(traj_key="episode")` (flat output)."""
        from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler

        rb = ReplayBuffer(storage=LazyTensorStorage(self.n), batch_size=batch_size,
                          sampler=SliceSampler(slice_len=slice_len, traj_key="episode", strict_length=False))
        rb.extend(self.rows)
        return rb

    def sample(self, batch: int, length: int, span: int, generator: torch.Generator | None = None,
               start_frac: float = 0.0, change_weight: float = 0.0) -> TensorDict:
        """`batch` slices [batch, length] with `traj_tokens`, `is_init` (slice starts) and `loss_mask`.

        `start_frac`: that fraction of slices (in expectation) starts at an episode start, where every step's
        memory is exact; `change_weight` > 0 adds `loss_weight` = 1 + change_weight on key frames.
        """
        start = torch.randint(0, self.n, (batch,), generator=generator)
        if start_frac > 0 and len(self.episode_starts):
            use = torch.rand(batch, generator=generator) < start_frac
            pick = torch.randint(0, len(self.episode_starts), (batch,), generator=generator)
            start = torch.where(use, self.episode_starts[pick], start)
        idx = start[:, None] + torch.arange(length)[None, :]
        safe = idx.clamp_max(self.n - 1)
        r = self.rows
        same = (idx < self.n) & (r["episode"][safe] == r["episode"][start][:, None])
        out = r[safe].select("ego", "objects", "grid")
        is_init = torch.zeros(batch, length, dtype=torch.bool)
        is_init[:, 0] = True
        # A step's memory is exact if the slice holds every frame it reads (or everything since reset).
        pos = torch.arange(length)[None, :]
        from_reset = (r["step"][start] == 0)[:, None]
        out["is_init"] = is_init
        out["loss_mask"] = same & (from_reset | (pos >= span - 1))
        out["traj_tokens"] = r["future_tokens"][safe]
        if change_weight > 0:
            out["loss_weight"] = 1.0 + change_weight * self.changed[safe].float()
        return out


def load_rows(paths: list[str], tok: TrajectoryTokenizer | None, fit_first: bool) -> tuple[TensorDict, TrajectoryTokenizer]:
    """The ROW_KEYS of every dataset in `paths`, concatenated with episode ids renumbered, and the tokenizer
    (`fit_first`: fitted on the first dataset, else `tok` as given; None: a default one fitted)."""
    if not paths:
        raise ValueError("load_rows: expected at least one dataset path, got none")
    parts, offset = [], 0
    for i, path in enumerate(paths):
        cache = compute_tokens(path, tok, fit=fit_first and i == 0)
        tok = cache.tokenizer
        td = dataset_to_tensordict(path, cache).select(*ROW_KEYS)
        td["episode"] = td["episode"] + offset
        offset = int(td["episode"].max()) + 1
        parts.append(td)
    return torch.cat(parts, 0), cache.tokenizer
