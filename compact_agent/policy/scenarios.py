"""Which envs a policy checkpoint runs on: its scenario and observation layout against an env's.

A COMPACT-VA checkpoint fits an env when the env is the scenario it was trained on and the observation it
was built for: the same ego features, the same number of object rows with the same features per row, the
same grid shape and the same number of actions. The memdrive ids of one scenario differ as follows:

- `-v0` and `-v1` differ only in the reward (the policy never sees it): a policy trained on either runs on both;
- `-v2` adds each object row's velocity (9 features per row instead of 7): only a policy trained on `-v2`
  (or with `observation_version=1`) runs on it.

The scenario a checkpoint was trained on is read from the shipped index (`pretrained:NAME`) or from the
training run's `metadata.json` (checkpoints written by `compact-agent train`); a checkpoint saved by hand with
`compact_agent.save` records none, and only its observation layout is checked. Torch-free.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from compact_agent.io import verify_checksums
from compact_agent.model.config import CompactVAConfig

if TYPE_CHECKING:  # typing only: this module stays torch- and gymnasium-free
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnv

CONFIG_FILE = "config.json"  # as compact_agent.policy.saving writes it (not imported: that module imports torch)
METADATA_FILE = "metadata.json"


def scenario_of_id(env_id: str) -> str:
    """The scenario of a memdrive id: `memdrive/OccludedCrossing-v1` -> `OccludedCrossing`."""
    return env_id.rsplit("/", 1)[-1].rsplit("-v", 1)[0]


def scenario_of_env(env: gym.Env | VecEnv) -> str | None:
    """The memdrive scenario an env (or a wrapper, or an SB3 DummyVecEnv of them) runs; None if not memdrive."""
    envs = getattr(env, "envs", None)  # a DummyVecEnv: its first sub-env
    if envs:
        env = envs[0]
    scenario = getattr(getattr(env, "unwrapped", env), "SCENARIO", None)
    if isinstance(scenario, str) and scenario != "base":
        return scenario
    spec = getattr(env, "spec", None)
    env_id = getattr(spec, "id", None)
    if isinstance(env_id, str) and env_id.startswith("memdrive/"):
        return scenario_of_id(env_id)
    return None


def _env_label(env: gym.Env | VecEnv) -> str:
    envs = getattr(env, "envs", None)
    spec = getattr(envs[0] if envs else env, "spec", None)
    return str(getattr(spec, "id", None) or type(getattr(env, "unwrapped", env)).__name__)


def pretrained_name(directory: str | os.PathLike[str]) -> str | None:
    """The shipped policy's name when `directory` is one of the package's pretrained directories."""
    from compact_agent.pretrained import index, package_root

    d = Path(directory).resolve()
    root = Path(str(package_root())).resolve()
    if d.parent == root and d.name in index():
        return d.name
    return None


def trained_envs(directory: str | os.PathLike[str]) -> list[str]:
    """The env ids a checkpoint was trained on ([] when it records none)."""
    name = pretrained_name(directory)
    if name is not None:
        from compact_agent.pretrained import index

        return [str(index()[name]["env"])]
    meta = Path(directory) / METADATA_FILE
    if not meta.is_file():
        return []
    try:
        record = json.loads(meta.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{meta}: not valid JSON ({exc})") from None
    envs = record.get("env") if isinstance(record, dict) else None
    if isinstance(envs, str):
        return [envs]
    return [str(e) for e in envs] if isinstance(envs, list) else []


def env_layout(env: gym.Env | VecEnv) -> dict[str, Any]:
    """An env's observation layout: {ego, n_objects, object_dim, grid, actions} from its spaces."""
    space = getattr(env, "observation_space", None)
    spaces = getattr(space, "spaces", None)
    if not isinstance(spaces, dict) or not {"ego", "objects", "grid"} <= set(spaces):
        raise ValueError(f"env {_env_label(env)}: observation space {space} is not a Dict with ego, objects "
                         "and grid (a memdrive env)")
    objects = tuple(spaces["objects"].shape)
    if len(objects) != 2:
        raise ValueError(f"env {_env_label(env)}: objects shape {objects}, expected (rows, features)")
    actions = getattr(getattr(env, "action_space", None), "n", None)
    return {"ego": int(spaces["ego"].shape[0]), "n_objects": int(objects[0]), "object_dim": int(objects[1]),
            "grid": tuple(int(s) for s in spaces["grid"].shape), "actions": None if actions is None else int(actions)}


def layout_differences(cfg: CompactVAConfig, env: gym.Env | VecEnv) -> list[str]:
    """What differs between the layout a policy was built for and the env's, one phrase per difference."""
    lay = env_layout(env)
    out = []
    if lay["object_dim"] != cfg.object_dim:
        hint = " (the -v2 ids add object velocities)" if {lay["object_dim"], cfg.object_dim} == {7, 9} else ""
        out.append(f"objects rows have {lay['object_dim']} features in the env, the policy was trained on "
                   f"{cfg.object_dim}{hint}")
    if lay["n_objects"] != cfg.n_objects:
        out.append(f"the env has {lay['n_objects']} object rows, the policy was trained on {cfg.n_objects}")
    if lay["grid"] != tuple(cfg.grid_shape):
        out.append(f"the env's grid is {lay['grid']}, the policy was trained on {tuple(cfg.grid_shape)}")
    if lay["ego"] != cfg.ego_dim:
        out.append(f"the env's ego vector has {lay['ego']} features, the policy was trained on {cfg.ego_dim}")
    if lay["actions"] is not None and lay["actions"] != cfg.n_accel_bins:
        out.append(f"the env has {lay['actions']} actions, the policy has {cfg.n_accel_bins}")
    return out


def read_config(directory: str | os.PathLike[str]) -> CompactVAConfig:
    """A checkpoint's `config.json`, verified against its `checksums.json` first (torch-free)."""
    d = Path(directory)
    f = d / CONFIG_FILE
    if not f.is_file():
        raise FileNotFoundError(f"{d}: no {CONFIG_FILE}; expected a checkpoint directory")
    verify_checksums(d)  # a corrupted config must be reported as corrupted, not as another layout
    try:
        return CompactVAConfig.from_json(f.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{f}: not valid JSON ({exc})") from None
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{f}: {exc}") from None


def check_fits(directory: str | os.PathLike[str], env: gym.Env | VecEnv, label: str | None = None,
               cfg: CompactVAConfig | None = None, check_scenario: bool = True) -> None:
    """Raise a one-line ValueError naming what differs when the checkpoint does not fit `env`.

    Checks the scenario it was trained on (when recorded; `check_scenario=False` skips it, for deliberate
    transfer experiments) and its observation layout (always: another layout cannot run at all).
    """
    label = label or str(directory)
    cfg = read_config(directory) if cfg is None else cfg
    where = _env_label(env)
    if check_scenario:
        trained = trained_envs(directory)
        scenario = scenario_of_env(env)
        scenarios = sorted({scenario_of_id(e) for e in trained})
        if trained and scenario is not None and scenario not in scenarios:
            raise ValueError(f"policy {label} was trained on {' and '.join(scenarios)} ({', '.join(trained)}); "
                             f"the env {where} is {scenario}: expected an env of the same scenario")
    diffs = layout_differences(cfg, env)
    if diffs:
        raise ValueError(f"policy {label} does not fit the observation of env {where}: {'; '.join(diffs)}")


def checkpoint_path(spec: str | os.PathLike[str]) -> Path:
    """A checkpoint directory from `pretrained:NAME`, `checkpoint:PATH` or a path (a run directory: its latest)."""
    s = os.fspath(spec)
    if s.startswith("pretrained:"):
        from compact_agent.pretrained import pretrained_dir

        return Path(str(pretrained_dir(s[len("pretrained:"):])))  # ValueError listing the names
    if s.startswith("checkpoint:"):
        s = s[len("checkpoint:"):]
        if not s:
            raise ValueError(f"policy {spec!r}: expected a path after 'checkpoint:'")
    path = Path(s)
    if not path.exists():
        raise FileNotFoundError(f"{path}: checkpoint directory not found")
    from compact_agent.policy.saving import checkpoint_dir

    return checkpoint_dir(path)
