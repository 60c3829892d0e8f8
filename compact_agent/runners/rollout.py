"""Env and policy plumbing shared by collect, evaluate, render, bench and train.

`make_env`, `resolve_policy` (names, `checkpoint:`, `sb3:`, `pretrained:`, `module:factory`), `run_episode`
(one seeded episode's infos). The process pool that runs many episodes is `compact_agent.runners.workers`.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import gymnasium as gym
import numpy as np

from compact_agent.io import plain

if TYPE_CHECKING:
    from compact_agent.policy.stepper import BatchStepper


class Policy(Protocol):
    """What evaluation needs of a policy: reset at episode start, then one action per observation."""

    def reset(self) -> None: ...

    def act(self, obs: dict[str, np.ndarray]) -> Any: ...


# A policy name (`expert`, `checkpoint:PATH`, `sb3:PATH`, ...) or a picklable factory env -> Policy.
PolicySpec = str | Callable[[gym.Env], Policy]

EXPERT = "expert"
SB3_LOADER = ("compact_agent.runners.sb3", "load_sb3_policy")  # module, function: loads `sb3:PATH` policies


def resolve_policy(name: PolicySpec, env: gym.Env, device: str = "cpu") -> Policy:
    """Build a reset()/act(obs) policy for `env` from its name, `checkpoint:PATH`, `sb3:PATH` or a factory.

    `device` is where a `checkpoint:` model runs (`cpu`, `cuda`, `auto`). A checkpoint trained for another
    scenario or observation layout than `env`'s is a one-line ValueError naming what differs
    (`compact_agent.policy.scenarios.check_fits`)."""
    if callable(name):
        return name(env)
    if not isinstance(name, str) or not name:
        raise ValueError(f"policy {name!r}: expected a policy name, 'checkpoint:PATH', 'sb3:PATH', "
                         "'pretrained:NAME' or 'module:factory'")
    if ":" in name and not name.startswith(("checkpoint:", "sb3:", "pretrained:")):
        return _from_factory(name, env)
    label = name  # named in the errors as the user wrote it
    if name.startswith("pretrained:"):
        from compact_agent.pretrained import pretrained_dir

        directory = pretrained_dir(name[len("pretrained:"):])  # ValueError listing the names
        name = f"checkpoint:{directory}"  # installed as files (a wheel is unpacked), so a real path
    for prefix in ("checkpoint:", "sb3:"):
        if name.startswith(prefix):
            path = Path(name[len(prefix) :])
            if not str(path) or str(path) == ".":
                raise ValueError(f"policy {name!r}: expected a path after {prefix!r}")
            if prefix == "sb3:" and not path.exists() and path.suffix != ".zip" and path.with_name(path.name + ".zip").is_file():
                path = path.with_name(path.name + ".zip")  # as SB3's own `load` accepts the name without .zip
            if not path.exists():
                raise FileNotFoundError(f"policy {name!r}: {path} does not exist")
            if prefix == "checkpoint:":
                # Imported here so that evaluating rule policies never pays for importing torch.
                from compact_agent.checks import resolve_device
                from compact_agent.policy.saving import checkpoint_dir
                from compact_agent.policy.scenarios import check_fits
                from compact_agent.policy.stepper import load_stepper

                directory = checkpoint_dir(path)
                check_fits(directory, env, label=label)  # another scenario or layout: one line naming it
                return load_stepper(directory, env, device=str(resolve_device(device)), threads=None)
            try:
                import importlib

                # Named, not imported: compact_agent.runners.sb3 builds on this module, so it must not be imported back.
                module, attr = SB3_LOADER
                return getattr(importlib.import_module(module), attr)(path, env)
            except ModuleNotFoundError as exc:  # sb3-contrib is imported only for a RecurrentPPO zip
                if exc.name and exc.name.split(".")[0] in ("stable_baselines3", "sb3_contrib"):
                    raise ValueError(f"policy {name!r}: needs {exc.name.split('.')[0]}, which is not installed; "
                                     "install the extra: pip install 'compact-agent[sb3]'") from None
                raise
    import memdrive

    make_policy = getattr(memdrive, "make_policy", None)
    if make_policy is None:
        raise ValueError(
            f"policy {name!r}: memdrive.make_policy is not available; expected 'checkpoint:PATH' or 'sb3:PATH'"
        )
    if name in getattr(memdrive, "POLICY_NAMES", ()) and name != "random":
        from memdrive.scenario import MemDriveEnv

        if not isinstance(env.unwrapped, MemDriveEnv):
            raise ValueError(f"policy {name!r} is a privileged memdrive policy; env {env.spec.id if env.spec else env!r} "
                             f"is not a memdrive scenario (expected one of {list(memdrive.ENV_IDS)})")
    return make_policy(name, env)


def _from_factory(name: str, env: gym.Env) -> Policy:
    """`module:factory` -> factory(env), checked for reset()/act(obs)."""
    import importlib

    module, _, attr = name.partition(":")
    try:
        factory = getattr(importlib.import_module(module), attr, None)
    except ModuleNotFoundError as exc:
        raise ValueError(f"policy {name!r}: no module {module!r} ({exc})") from None
    if not callable(factory):
        raise ValueError(f"policy {name!r}: {module} has no callable {attr!r}")
    policy = factory(env)
    if not (callable(getattr(policy, "reset", None)) and callable(getattr(policy, "act", None))):
        raise ValueError(f"policy {name!r} must have reset() and act(obs), got {type(policy).__name__}")
    return policy


def policy_label(spec: PolicySpec) -> str:
    """A policy spec as a string (a factory by its module:qualname)."""
    if isinstance(spec, str):
        return spec
    return f"{getattr(spec, '__module__', '?')}:{getattr(spec, '__qualname__', repr(spec))}"


def make_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, render_mode: str | None = None) -> gym.Env:
    """`gym.make` with the memdrive ids registered; an unknown id raises ValueError listing the known ones."""
    import memdrive  # noqa: F401  (registers the memdrive ids)

    kwargs = dict(env_kwargs or {})
    if render_mode is not None:
        kwargs["render_mode"] = render_mode
    try:
        return gym.make(env_id, **kwargs)
    except gym.error.Error as exc:
        known = sorted(k for k in gym.registry if k.startswith("memdrive/"))
        raise ValueError(f"unknown env id {env_id!r} ({exc}); expected one of {known}") from None


def to_env_action(action: Any, space: gym.Space) -> Any:
    """Convert a policy's output (int, numpy or torch scalar/array) to what `space` accepts."""
    arr = np.asarray(action)
    if isinstance(space, gym.spaces.Discrete):
        if arr.size != 1:
            raise ValueError(f"action {action!r}: expected one integer for {space}")
        return int(arr.reshape(-1)[0])
    if isinstance(space, gym.spaces.Box):
        return arr.astype(space.dtype).reshape(space.shape)
    raise ValueError(f"action space {space}: expected Discrete or Box")


def jsonable(value: Any, key: str = "info") -> Any:
    """Plain-JSON copy of an info value (`io.plain`: numpy scalars and arrays become numbers and lists)."""
    return plain(value, key)


def play(env: gym.Env, policy: Policy, seed: int,
         max_steps: int = 100_000) -> Iterator[tuple[Any, Any, float, bool, bool, dict[str, Any]]]:
    """The package's one episode loop: reset with `seed`, then step `policy` until the episode ends.

    Yields (action, obs, reward, terminated, truncated, info): first the reset (action None, reward 0),
    then every step. An episode that has not ended after `max_steps` steps is a ValueError.
    """
    obs, info = env.reset(seed=seed)
    # Seeding the action space makes `action_space.sample()` policies reproducible per episode.
    env.action_space.seed(seed)
    policy.reset()
    yield None, obs, 0.0, False, False, info
    for _ in range(max_steps):
        action = to_env_action(policy.act(obs), env.action_space)
        obs, reward, terminated, truncated, info = env.step(action)
        yield action, obs, float(reward), bool(terminated), bool(truncated), info
        if terminated or truncated:
            return
    raise ValueError(f"episode with seed {seed} did not end within {max_steps} steps")


def run_episode(env: gym.Env, policy: Policy, seed: int) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run one episode from `env.reset(seed=seed)`; return the per-step infos and its outcome."""
    infos: list[dict[str, Any]] = []
    total, end = 0.0, (False, False)
    for action, _, reward, terminated, truncated, info in play(env, policy, seed):
        if action is not None:
            total += reward
            infos.append({k: jsonable(v, k) for k, v in info.items()})
            end = (terminated, truncated)
    return infos, {"return": total, "terminated": end[0], "truncated": end[1]}


def set_intent_intervention(policy: Policy | BatchStepper, mode: str) -> None:
    """Apply an intent intervention (docs/model.md) to a loaded `checkpoint:` policy's model."""
    model = getattr(policy, "model", None)
    latent = getattr(model, "latent", None)
    if latent is None:
        raise ValueError(f"intent intervention {mode!r}: needs a 'checkpoint:' policy of variant 'compact'")
    latent.set_intervention(mode)
