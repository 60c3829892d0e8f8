"""`compact-agent collect`: roll a policy out on a Gymnasium env and write a Minari dataset, crash-safely.

Layout under `--out DIR` (a Minari datasets root: `MINARI_DATASETS_PATH=DIR minari.load_dataset(ID)` works):

    DIR/<dataset-id>/data/...            the Minari dataset (appears only when complete, by one rename)
    DIR/<dataset-id>/collection.json     how it was collected (env, policy, seeds, info keys, versions)
    DIR/<namespace>/namespace_metadata.json   Minari's namespace metadata, at every level of a nested id
    DIR/.staging-<name>/episode_*.npz    finished episodes of an unfinished run (tmp + rename each)
    DIR/.staging-<name>/run.json         the run's configuration, checked by `--resume`

The default id is `<env namespace>/<scenario>/<policy>-v0` (memdrive/occluded-crossing/expert-v0), nested like
Minari's own `D4RL/door/human-v2`; `<name>` of the staging directory is the id with `/` spelled `__`.

Episode i is played with seed `seed + i`, so a resumed run replays exactly the missing episodes.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from compact_agent.checks import require_int
from compact_agent.data.build import BUILD_PREFIX, RunConfig, build_dataset, load_staged_episode
from compact_agent.data.ids import (
    default_dataset_id,
    namespace_levels,
    parse_dataset_id,
)
from compact_agent.io import atomic_write_text
from compact_agent.runners.rollout import Policy, make_env, resolve_policy

# Pose keys the trajectory tokenizer needs at every step (docs/contracts.md).
POSE_INFO_KEYS = ("ego_x", "ego_y", "ego_heading", "ego_speed")
STAGING_PREFIX = ".staging-"
LOCK_PREFIX = ".lock-"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `collect` options to `parser`."""
    parser.add_argument("--env", required=True, help="gymnasium id, e.g. memdrive/OccludedCrossing-v0")
    parser.add_argument(
        "--policy",
        default="expert",
        help="policy name (expert, rule-history, ...; resolved like `eval`) or module:factory(env)",
    )
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED + i")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    parser.add_argument("--out", required=True, help="datasets root directory (like MINARI_DATASETS_PATH)")
    parser.add_argument(
        "--dataset-id",
        default=None,
        help="Minari dataset id, namespaces may nest (default <env namespace>/<scenario>/<policy>-v0, e.g. "
        "memdrive/occluded-crossing/expert-v0)",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue an interrupted run from its staging dir"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    from compact_agent.runners.ray_backend import add_backend_arguments

    add_backend_arguments(parser)


def run(args: argparse.Namespace) -> int:
    """Run `compact-agent collect`."""
    t0 = time.perf_counter()
    path = collect(
        args.env,
        args.policy,
        args.episodes,
        args.seed,
        args.out,
        workers=args.workers,
        resume=args.resume,
        dataset_id=args.dataset_id,
        progress=not args.no_progress,
        backend=args.backend,
        address=args.address,
    )
    dt = time.perf_counter() - t0
    # After --resume only part of the episodes were played in this run: no rate then.
    rate = "" if args.resume else f" ({60 * args.episodes / dt:.1f} episodes/min)"
    print(f"wrote {args.episodes} episodes to {path} in {dt:.1f} s{rate}")
    return 0


def staging_dir(out: str | os.PathLike, dataset_id: str) -> Path:
    """Where an unfinished collection of `dataset_id` under the datasets root `out` keeps its episodes."""
    return Path(out) / f"{STAGING_PREFIX}{dataset_id.replace('/', '__')}"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _stale_builds(out: Path) -> list[Path]:
    """Build directories under `out` whose collecting process is gone (a live one belongs to a collection
    of another dataset in the same root, and is left alone)."""
    stale = []
    for d in out.glob(f"{BUILD_PREFIX}*"):
        pid = d.name[len(BUILD_PREFIX):]
        own = pid == str(os.getpid())
        if own or not (pid.isdigit() and _pid_alive(int(pid))):
            stale.append(d)
    return stale


class _CollectionLock:
    """An exclusive lock on one dataset id under a datasets root, held while it is collected: a second
    collection of the same dataset fails at once instead of deleting the first one's files."""

    def __init__(self, out: Path, dataset_id: str) -> None:
        self.path = out / f"{LOCK_PREFIX}{dataset_id.replace('/', '__')}"
        self.fd: int | None = None

    def __enter__(self) -> _CollectionLock:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise ValueError(f"{self.path.parent}: another collection of this dataset is running (pid {holder}); "
                             "wait for it, or use another --out") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        self.fd = fd
        return self

    def __exit__(self, *exc: object) -> None:
        assert self.fd is not None
        self.path.unlink(missing_ok=True)
        os.close(self.fd)  # closing releases the lock
        self.fd = None


# ---------------------------------------------------------------------------------------------- episodes


def _flatten_obs(obs: Any, prefix: str = "obs") -> dict[str, np.ndarray]:
    if isinstance(obs, dict):
        out: dict[str, np.ndarray] = {}
        for k, v in obs.items():
            out.update(_flatten_obs(v, f"{prefix}.{k}"))
        return out
    return {prefix: np.asarray(obs)}


def _scalar_info_keys(info: dict) -> list[str]:
    return sorted(
        k for k, v in info.items() if np.ndim(v) == 0 and isinstance(np.asarray(v).item(), (bool, int, float))
    )


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return repr(value)


def _scenario_params(env: gym.Env, reset_info: dict) -> dict:
    """Scenario parameters of the current episode: the env's `scenario_params` if it has them, else reset info."""
    params = getattr(env.unwrapped, "scenario_params", None)
    if callable(params):
        params = params()
    if isinstance(params, dict):
        return _jsonable(params)
    # No dedicated attribute: the non-numeric / non-step part of the reset info describes the scenario.
    return {k: _jsonable(v) for k, v in reset_info.items() if np.ndim(v) != 0 or isinstance(v, str)}


def run_episode(env: gym.Env, policy: Policy, seed: int, max_steps: int = 100_000) -> dict[str, np.ndarray]:
    """Play one episode (`rollout.play`); return flat arrays: obs.* [T+1], action [T],
    reward/terminated/truncated [T], info.* [T+1]."""
    from compact_agent.runners.rollout import play

    steps = play(env, policy, seed, max_steps)
    _, obs, _, _, _, info = next(steps)
    missing = [k for k in POSE_INFO_KEYS if k not in info]
    if missing:
        raise ValueError(f"env info lacks the pose keys {missing}; the dataset needs {list(POSE_INFO_KEYS)}")
    keys = _scalar_info_keys(info)
    observations = [_flatten_obs(obs)]
    infos = [{k: info[k] for k in keys}]
    actions: list[Any] = []
    rewards: list[float] = []
    terms: list[bool] = []
    truncs: list[bool] = []
    params = _scenario_params(env, info)
    strings = {k: v for k, v in info.items() if isinstance(v, str)}
    for action, obs, reward, terminated, truncated, info in steps:
        missing = [k for k in keys if k not in info]
        if missing:
            raise ValueError(f"info keys {missing} present at reset are missing at step {len(actions) + 1}")
        actions.append(np.asarray(action))
        rewards.append(reward)
        terms.append(terminated)
        truncs.append(truncated)
        observations.append(_flatten_obs(obs))
        infos.append({k: info[k] for k in keys})
    out: dict[str, np.ndarray] = {}
    for k in observations[0]:
        out[k] = np.stack([o[k] for o in observations])
    out["action"] = np.stack(actions)
    out["reward"] = np.asarray(rewards, dtype=np.float64)
    out["terminated"] = np.asarray(terms, dtype=bool)
    out["truncated"] = np.asarray(truncs, dtype=bool)
    for k in keys:
        out[f"info.{k}"] = np.asarray([i[k] for i in infos])
    meta = {"seed": int(seed), "scenario_params": params, "strings": strings}
    out["meta"] = np.asarray(json.dumps(meta))
    return out


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as its allow_pickle flag
    from compact_agent.io import atomic_write_bytes

    atomic_write_bytes(path, buf.getvalue())


def _episode_path(staging: Path, index: int) -> Path:
    return staging / f"episode_{index:07d}.npz"


# Per-process state of a worker: the env and the policy are built once, not per episode.
_WORKER: dict[str, Any] = {}


def _worker_init(env_id: str, policy_name: str) -> None:
    # Only remember the job: the env and the policy are built on the first task, where an error
    # propagates to the parent (an initializer that raises would only break the pool).
    if "env" in _WORKER:
        _WORKER["env"].close()
    _WORKER.clear()
    _WORKER.update(env_id=env_id, policy_name=policy_name)


def _worker_episode(task: tuple[int, int]) -> tuple[int, dict[str, np.ndarray]]:
    # The episode comes back to the parent, which stages it: Ray workers on other nodes need no shared disk.
    index, seed = task
    if "env" not in _WORKER:
        env = make_env(_WORKER["env_id"])
        _WORKER.update(env=env, policy=resolve_policy(_WORKER["policy_name"], env))
    return index, run_episode(_WORKER["env"], _WORKER["policy"], seed)


# ---------------------------------------------------------------------------------------------- dataset


def collect(
    env_id: str,
    policy: str,
    episodes: int,
    seed: int,
    out: str | os.PathLike,
    workers: int = 1,
    resume: bool = False,
    dataset_id: str | None = None,
    progress: bool = True,
    backend: str = "local",
    address: str | None = None,
) -> Path:
    """Collect `episodes` episodes of `policy` on `env_id` into a Minari dataset under `out`; return its path.

    `backend="ray"` collects the episodes as Ray tasks (`address`: the cluster; default a local Ray); the
    dataset holds the same episodes either way (episode i is seeded `seed + i`)."""
    from compact_agent.runners.ray_backend import check_backend

    check_backend(backend, address)
    require_int("episodes", episodes, 1)
    require_int("workers", workers, 1)
    require_int("seed", seed, 0)
    dataset_id = dataset_id or default_dataset_id(env_id, policy)
    parse_dataset_id(dataset_id)
    out = Path(out).absolute()  # Minari resolves data paths against its own root: a relative one doubles
    final = out / dataset_id
    if final.exists():
        raise ValueError(f"dataset {final} already exists; choose another --dataset-id or --out")
    for level in namespace_levels(dataset_id):
        if (out / level / "data").exists() or (out / level).is_file():
            raise ValueError(f"--dataset-id {dataset_id!r}: its namespace {level!r} is a dataset or a file at "
                             f"{out / level}; expected a namespace directory (choose another --dataset-id)")
    cfg = RunConfig(env_id, policy, episodes, seed, dataset_id)
    # Fail on a bad env id or policy name before anything is written.
    probe = make_env(env_id)
    resolve_policy(policy, probe)
    probe.close()
    with _CollectionLock(out, dataset_id):
        return _collect_locked(cfg, out, workers, resume, progress, backend, address)


def _collect_locked(cfg: RunConfig, out: Path, workers: int, resume: bool, progress: bool, backend: str,
                    address: str | None) -> Path:
    dataset_id, episodes, seed = cfg.dataset_id, cfg.episodes, cfg.seed
    if (out / dataset_id).exists():  # finished by a collection that held the lock before this one
        raise ValueError(f"dataset {out / dataset_id} already exists; choose another --dataset-id or --out")
    staging = staging_dir(out, dataset_id)
    run_file = staging / "run.json"
    if staging.exists():
        if not resume:
            raise ValueError(f"{staging} holds an interrupted run; pass --resume to continue it or delete it")
        saved = json.loads(run_file.read_text()) if run_file.exists() else None
        if saved != cfg.to_dict():
            raise ValueError(f"--resume: {run_file} records {saved}, this run is {cfg.to_dict()}")
    else:
        staging.mkdir(parents=True)
        atomic_write_text(run_file, json.dumps(cfg.to_dict(), indent=2))
    for stale in _stale_builds(out):
        shutil.rmtree(stale, ignore_errors=True)
    for tmp in staging.glob(".*.tmp"):
        tmp.unlink()
    done = {i for i in range(episodes) if _episode_path(staging, i).exists()}
    todo = [(i, seed + i) for i in range(episodes) if i not in done]
    _run_tasks(cfg, staging, todo, workers, progress, initial=len(done), backend=backend, address=address)
    first = load_staged_episode(_episode_path(staging, 0))
    info_keys = sorted(k[len("info.") :] for k in first if k.startswith("info."))
    path = build_dataset(cfg, [_episode_path(staging, i) for i in range(episodes)], out, info_keys)
    shutil.rmtree(staging)
    return path


def _run_tasks(
    cfg: RunConfig, staging: Path, todo: list[tuple[int, int]], workers: int, progress: bool, initial: int,
    backend: str = "local", address: str | None = None,
) -> None:
    from tqdm import tqdm

    bar = tqdm(
        total=cfg.episodes, initial=initial, disable=not progress, desc=f"collect {cfg.dataset_id}", unit="ep"
    )
    try:
        if not todo:
            return
        if workers == 1 and backend == "local":
            _worker_init(cfg.env_id, cfg.policy)
            try:
                for index, arrays in map(_worker_episode, todo):
                    _save_npz_atomic(_episode_path(staging, index), arrays)
                    bar.update(1)
            finally:
                if "env" in _WORKER:
                    _WORKER["env"].close()
                _WORKER.clear()
            return
        # The package's one worker pool: a worker that dies (SIGKILL, out of memory) costs only the
        # episodes it held, which run again on a fresh worker; staged episodes are seeded and written
        # atomically, so the dataset equals an uninterrupted run's.
        from compact_agent.runners.workers import run_tasks

        for _, (index, arrays) in run_tasks(_worker_episode, todo, workers, init=_worker_init,
                                            initargs=(cfg.env_id, cfg.policy), what="collection worker",
                                            backend=backend, address=address):
            _save_npz_atomic(_episode_path(staging, index), arrays)
            bar.update(1)
    finally:
        bar.close()
