"""Staged episodes -> a Minari dataset: episode buffers, the HDF5 compression, collection.json, the final rename.

`compact_agent.data.collect` rolls the episodes out and stages them; `build_dataset` turns a complete staging
directory into `DIR/<dataset-id>/` in one rename (docs/data.md).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from compact_agent.data.ids import namespace_levels
from compact_agent.io import sha256_file
from compact_agent.runners.rollout import make_env

BUILD_PREFIX = ".build-"
COLLECTION_FILE = "collection.json"
FORMAT_VERSION = 1
NAMESPACE_METADATA_FILE = "namespace_metadata.json"  # minari.namespace.NAMESPACE_METADATA_FILENAME


@dataclass(frozen=True)
class RunConfig:
    """What defines a collection run; a resumed run must match it."""

    env_id: str
    policy: str
    episodes: int
    seed: int
    dataset_id: str

    def to_dict(self) -> dict:
        """JSON-able form."""
        return dict(self.__dict__, format_version=FORMAT_VERSION)


def load_staged_episode(path: Path) -> dict[str, np.ndarray]:
    """Read one staged episode .npz; ValueError if it is unreadable."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise ValueError(
            f"staged episode {path} is unreadable ({exc}); delete it and rerun with --resume"
        ) from exc


def _to_buffer(index: int, ep: dict[str, np.ndarray]) -> Any:
    from minari.data_collector import EpisodeBuffer

    obs: dict[str, Any] = {}
    for k, v in ep.items():
        if k.startswith("obs."):
            node = obs
            parts = k.split(".")[1:]
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = v
    observations = obs if obs else ep["obs"]  # non-Dict observation spaces are stored under "obs"
    meta = json.loads(str(ep["meta"]))
    infos = {k[len("info.") :]: v for k, v in ep.items() if k.startswith("info.")}
    # JSON strings: HDF5 attributes cannot hold None, empty dicts or ragged lists that scenario params may have.
    options = {"scenario_params": json.dumps(meta["scenario_params"]), "strings": json.dumps(meta["strings"])}
    return EpisodeBuffer(
        id=index,
        seed=meta["seed"],
        options=options,
        observations=observations,
        actions=ep["action"],
        rewards=ep["reward"],
        terminations=ep["terminated"],
        truncations=ep["truncated"],
        infos=infos,
    )


def build_dataset(cfg: RunConfig, episode_paths: list[Path], out: Path, info_keys: list[str]) -> Path:
    """Write the staged episodes (episode i at `episode_paths[i]`) as the Minari dataset `out/<cfg.dataset_id>`.

    Built under `out/.build-<pid>`, compressed, recorded in collection.json, then renamed into place: the
    dataset appears complete or not at all.
    """
    import minari

    build_root = out / f"{BUILD_PREFIX}{os.getpid()}"
    shutil.rmtree(build_root, ignore_errors=True)
    build_root.mkdir(parents=True)
    buffers = [_to_buffer(i, load_staged_episode(path)) for i, path in enumerate(episode_paths)]
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(build_root)
    try:
        env = make_env(cfg.env_id)
        with warnings.catch_warnings():
            # Minari nags about author e-mail, code permalink and eval env, which a local collection has not.
            warnings.filterwarnings(
                "ignore", message=r"`(code_permalink|author|author_email|eval_env)` is set to None"
            )
            minari.create_dataset_from_buffers(
                dataset_id=cfg.dataset_id,
                author="compact-agent",
                buffer=buffers,
                env=env,
                algorithm_name=f"compact-agent collect --policy {cfg.policy}",
                description=f"{cfg.episodes} episodes of {cfg.policy} on {cfg.env_id}, seeds {cfg.seed}..{cfg.seed + cfg.episodes - 1}",
                data_format="hdf5",
                jpeg_encoding=False,
            )
        env.close()
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    built = build_root / cfg.dataset_id
    compress_hdf5(built / "data" / "main_data.hdf5")
    collection = cfg.to_dict() | {
        "info_keys": info_keys,
        "python": sys.version.split()[0],
        "versions": _versions(),
        # sha256 of the data files, verified by `compact-agent data check` and by every training load.
        "files": {f"data/{f.name}": sha256_file(f) for f in sorted((built / "data").iterdir()) if f.is_file()},
    }
    (built / COLLECTION_FILE).write_text(json.dumps(collection, indent=2))
    final = out / cfg.dataset_id
    final.parent.mkdir(parents=True, exist_ok=True)
    # Minari wrote a namespace_metadata.json at every namespace level of the build root (create_namespace);
    # copy the ones the datasets root lacks, so `minari.list_local_namespaces()` sees each level there too.
    # Existing ones are kept: they may carry a description.
    for level in namespace_levels(cfg.dataset_id):
        src, dst = build_root / level / NAMESPACE_METADATA_FILE, out / level / NAMESPACE_METADATA_FILE
        if not dst.exists():
            if src.exists():
                shutil.copy2(src, dst)
            else:
                dst.write_text("{}")  # what Minari writes for a namespace created without a description
    os.replace(built, final)  # the dataset becomes visible here, complete
    shutil.rmtree(build_root, ignore_errors=True)
    return final


def compress_hdf5(path: Path, level: int = 4) -> None:
    """Rewrite an HDF5 file with gzip+shuffle on its array datasets (lossless; readers are unaffected).

    Minari writes uncompressed arrays; the mostly-zero float32 grids then dominate (~170 MB per 300
    OccludedCrossing episodes, ~8 MB compressed). The copy is written beside the file and renamed over it
    (both HDF5 handles are closed before the rename: the context managers exit in reverse order).
    """
    import h5py

    from compact_agent.io import atomic_path

    def copy(src: h5py.Group, dst: h5py.Group) -> None:
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for name, obj in src.items():
            if isinstance(obj, h5py.Group):
                copy(obj, dst.create_group(name))
                continue
            big = obj.shape != () and obj.size >= 1024 and obj.dtype.kind in "biuf"
            kw: dict[str, Any] = {"compression": "gzip", "compression_opts": level, "shuffle": True} if big else {}
            d = dst.create_dataset(name, data=obj[()], dtype=obj.dtype, **kw)
            for k, v in obj.attrs.items():
                d.attrs[k] = v

    with atomic_path(path) as tmp, h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
        copy(src, dst)


def _versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("gymnasium", "minari", "numpy", "highway-env", "compact-agent"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "absent"
    return out
