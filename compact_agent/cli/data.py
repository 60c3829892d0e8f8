"""`compact-agent data check PATH`: verify a Minari dataset written by `collect` (or any Dict-obs dataset).

Checks episode count against the metadata (and collection.json), per-step shapes and dtypes against the
observation and action spaces, equal lengths of every field, no NaN or infinity, the pose info keys, that
every episode ends with exactly one terminal or truncated step, and the per-episode seeds. Any problem
raises `ValueError` (exit code 2 through the CLI) with the first problems found.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import TYPE_CHECKING, Any

import numpy as np

from compact_agent.data.build import COLLECTION_FILE
from compact_agent.data.collect import POSE_INFO_KEYS

if TYPE_CHECKING:  # typing only: the CLI imports gymnasium and minari lazily
    import gymnasium as gym
    from minari import EpisodeData

MAX_PROBLEMS = 10


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `data` sub-subcommands to `parser`."""
    sub = parser.add_subparsers(dest="data_command", required=True, metavar="ACTION")
    check = sub.add_parser("check", help="verify a dataset; non-zero exit on corruption or truncation")
    check.add_argument(
        "path", help="dataset directory (DIR/<dataset-id>), its data/ directory, or a Minari id"
    )
    check.add_argument("--json", default=None, help="also write the summary as JSON to this file")


def run(args: argparse.Namespace) -> int:
    """Run `compact-agent data ...`."""
    if args.data_command != "check":
        raise ValueError(f"unknown data action {args.data_command!r}; expected 'check'")
    summary = check_dataset(args.path)
    for k in ("path", "dataset_id", "episodes", "steps", "observation_keys", "info_keys", "seeds"):
        print(f"{k:>17}: {summary[k]}")
    print("OK")
    if args.json:
        from compact_agent.io import atomic_write_text

        atomic_write_text(args.json, json.dumps(summary, indent=2))
    return 0


def _check_array(name: str, arr: np.ndarray, shape: tuple, dtype: np.dtype | None, problems: list[str]) -> None:
    if arr.shape != shape:
        problems.append(f"{name}: shape {arr.shape}, expected {shape}")
    if dtype is not None and arr.dtype != dtype:
        problems.append(f"{name}: dtype {arr.dtype}, expected {dtype}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        problems.append(f"{name}: {int((~np.isfinite(arr)).sum())} NaN/inf values")


def _check_episode(i: int, ep: EpisodeData, obs_space: gym.Space, act_space: Any, episode_meta: list[dict], collection: dict | None,
                   info_keys: list[str] | None, problems: list[str]) -> list[str] | None:
    """Append episode i's problems (shapes, dtypes, actions, ends, info keys, seed) to `problems`; return its
    sorted info keys, or None if it has no steps."""
    import gymnasium as gym

    obs_spaces = obs_space.spaces if isinstance(obs_space, gym.spaces.Dict) else {"": obs_space}
    t = len(ep.rewards)
    if t < 1:
        problems.append(f"episode {i}: no steps")
        return None
    obs = ep.observations if isinstance(obs_space, gym.spaces.Dict) else {"": ep.observations}
    if set(obs) != set(obs_spaces):
        problems.append(f"episode {i}: observation keys {sorted(obs)}, expected {sorted(obs_spaces)}")
    for k, sp in obs_spaces.items():
        if k in obs:
            _check_array(
                f"episode {i} obs {k}", np.asarray(obs[k]), (t + 1, *(sp.shape or ())), sp.dtype, problems
            )
    actions = np.asarray(ep.actions)
    _check_array(f"episode {i} actions", actions, (t, *act_space.shape), None, problems)
    if (
        isinstance(act_space, gym.spaces.Discrete)
        and actions.size
        and (actions.min() < act_space.start or actions.max() >= act_space.start + act_space.n)
    ):
        problems.append(f"episode {i}: actions outside {act_space}")
    _check_array(
        f"episode {i} rewards", np.asarray(ep.rewards, dtype=np.float64), (t,), None, problems
    )
    ends = np.asarray(ep.terminations, bool) | np.asarray(ep.truncations, bool)
    if ends.shape != (t,) or not ends[-1] or ends[:-1].any():
        problems.append(
            f"episode {i}: must end with exactly one terminal/truncated step (truncated data?)"
        )
    keys = sorted(ep.infos)
    if info_keys is not None and keys != info_keys:
        problems.append(f"episode {i}: info keys differ from episode 0")
    missing = [k for k in POSE_INFO_KEYS if k not in ep.infos]
    if missing:
        problems.append(f"episode {i}: missing pose info keys {missing}")
    for k in keys:
        v = np.asarray(ep.infos[k])
        _check_array(f"episode {i} info {k}", v, (t + 1, *v.shape[1:]), None, problems)
    meta_i = episode_meta[i]
    if "seed" not in meta_i:
        problems.append(f"episode {i}: no seed in the episode metadata")
    elif collection is not None and meta_i["seed"] != collection["seed"] + i:
        problems.append(
            f"episode {i}: seed {meta_i['seed']}, expected {collection['seed'] + i}"
        )
    return keys


def check_dataset(path: str) -> dict:
    """Verify the dataset at `path`; return a summary dict or raise ValueError listing the problems."""
    import gymnasium as gym
    import minari

    from compact_agent.data.loading import resolve_dataset_dir

    ddir = resolve_dataset_dir(path)
    meta_file = ddir / "data" / "metadata.json"
    try:
        meta = json.loads(meta_file.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{meta_file}: corrupted metadata ({exc})") from exc
    try:
        ds = minari.MinariDataset(ddir / "data")
        obs_space, act_space = ds.observation_space, ds.action_space
        episode_meta = list(ds.storage.get_episode_metadata(range(ds.total_episodes)))
    except (OSError, KeyError, ValueError, AssertionError) as exc:
        raise ValueError(f"{ddir}: cannot open the dataset ({type(exc).__name__}: {exc})") from exc
    problems: list[str] = []
    from compact_agent.data.loading import verify_dataset_files

    try:
        verified = verify_dataset_files(ddir)
    except ValueError as exc:
        problems.append(str(exc))
        verified = []
    n_meta = int(meta.get("total_episodes", -1))
    collection = None
    if (ddir / COLLECTION_FILE).exists():
        collection = json.loads((ddir / COLLECTION_FILE).read_text())
        if collection.get("episodes") != n_meta:
            problems.append(f"collection.json says {collection.get('episodes')} episodes, metadata {n_meta}")
    obs_spaces = obs_space.spaces if isinstance(obs_space, gym.spaces.Dict) else {"": obs_space}
    info_keys: list[str] | None = None
    steps = 0
    seen = 0
    try:
        for i, ep in enumerate(ds.iterate_episodes()):
            seen += 1
            steps += len(ep.rewards)
            keys = _check_episode(i, ep, obs_space, act_space, episode_meta, collection, info_keys, problems)
            if keys is None:
                continue
            if info_keys is None:
                info_keys = keys
            if len(problems) >= MAX_PROBLEMS:
                break
    except (OSError, KeyError, ValueError, TypeError) as exc:
        problems.append(f"reading episode {seen}: {type(exc).__name__}: {exc} (corrupted or truncated file?)")
    if not problems and seen != n_meta:
        problems.append(f"found {seen} episodes, metadata says {n_meta}")
    if not problems and steps != int(meta.get("total_steps", -1)):
        problems.append(f"found {steps} steps, metadata says {meta.get('total_steps')}")
    if problems:
        raise ValueError(f"dataset {ddir} is invalid: " + "; ".join(problems[:MAX_PROBLEMS]))
    seeds = [m["seed"] for m in episode_meta]
    return {
        "path": str(ddir),
        "dataset_id": meta.get("dataset_id"),
        "episodes": seen,
        "steps": steps,
        "observation_keys": {k: [list(sp.shape or ()), str(sp.dtype)] for k, sp in obs_spaces.items()},
        "action_space": str(act_space),
        "info_keys": info_keys,
        "seeds": f"{min(seeds)}..{max(seeds)}" if seeds else "none",
        "collection": collection,
        "sha256_verified": verified,
    }


def main(argv: list[str] | None = None) -> int:
    """`python -m compact_agent.cli.data check PATH`: the same as `compact-agent data check PATH`."""
    from compact_agent.cli import main as cli_main

    return cli_main(["data", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
