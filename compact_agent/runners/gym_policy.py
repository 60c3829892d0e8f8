"""`load_policy`: any compact-agent policy as one object for a plain gymnasium loop and for SB3.

    import gymnasium as gym, memdrive, compact_agent
    env = gym.make("memdrive/OccludedCrossing-v0")
    policy = compact_agent.load_policy("pretrained:oc-compact-s0", env)
    obs, info = env.reset(seed=0)
    policy.reset()
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy.act(obs))
        done = terminated or truncated

The same object answers SB3's `predict(obs, state, episode_start, deterministic)`, batched over the rows of
a VecEnv observation, so `stable_baselines3.common.evaluation.evaluate_policy(policy, vec_env)` evaluates it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from compact_agent.checks import check_threads, set_torch_threads
from compact_agent.runners.rollout import EXPERT, Policy, resolve_policy, to_env_action

if TYPE_CHECKING:  # typing only: rule policies never import torch
    import gymnasium as gym
    from stable_baselines3.common.vec_env import VecEnv

    from compact_agent.model.backbone import CompactVA

_TORCH_PREFIXES = ("pretrained:", "checkpoint:", "sb3:")


class GymPolicy:
    """A policy with `reset()`, `act(obs) -> action` (one env) and SB3's `predict` (a batch of envs).

    `act` keeps one episode's memory (call `reset()` at each episode start). `predict` keeps one memory per
    row of the batch: a row is reset where `episode_start` is true, and all rows when `state` is None (the
    first call); the state it returns is a tuple holding each row's step count in its episode.
    """

    def __init__(self, name: str, make: Callable[[Any], Policy], env: gym.Env | VecEnv,
                 model: CompactVA | None = None,
                 deterministic: bool = True) -> None:
        self.name = name
        self.model = model  # the CompactVA network of a checkpoint policy (None for the others)
        self.deterministic = deterministic
        self._make = make
        self._sub_envs = list(getattr(env, "envs", None) or [env])  # an SB3 DummyVecEnv: one policy per sub-env
        self._single = make(self._sub_envs[0])
        self.action_space = self._sub_envs[0].action_space
        self._rows: list[Policy] = []
        self._batch: Any = None  # a BatchStepper over the rows, for checkpoint policies
        # memdrive's reference policies (all but `random`) read the privileged state of the env they were made for.
        self._reads_env = model is None and not name.startswith("sb3:") and name != "random"

    def __repr__(self) -> str:
        return f"GymPolicy({self.name!r})"

    def reset(self) -> None:
        """Start a new episode for `act` (empty memory)."""
        self._single.reset()

    def act(self, obs: dict[str, np.ndarray]) -> Any:
        """One action for one env's observation, in the form `env.step` accepts."""
        return to_env_action(self._single.act(obs), self.action_space)

    def _make_rows(self, n: int) -> None:
        self._batch, self._rows = None, []
        if self.model is not None and self.deterministic:
            from compact_agent.policy.stepper import BatchStepper

            self._batch = BatchStepper(self.model, n)  # one batched forward per step for all rows
            return
        if len(self._sub_envs) == n:
            envs = self._sub_envs
        elif len(self._sub_envs) == 1 and not self._reads_env:
            envs = self._sub_envs * n  # the policy reads only its observations: one env serves every row
        else:
            raise ValueError(f"policy {self.name!r} reads its env's state, so a batch of {n} observations needs "
                             f"{n} envs: pass the DummyVecEnv to load_policy (it got {len(self._sub_envs)})")
        self._rows = [self._make(e) for e in envs]

    def predict(self, observation: np.ndarray | dict[str, np.ndarray], state: tuple[np.ndarray, ...] | None = None,
                episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
        """SB3's contract: actions for a batch of observations (a VecEnv's), and the state to pass back.

        A single observation (no batch axis) gives a single action. `deterministic` must match the value
        given to `load_policy` (the memory of a sampled and an argmax episode differ).
        """
        if deterministic != self.deterministic:
            raise ValueError(f"predict(deterministic={deterministic}): this policy was loaded with "
                             f"deterministic={self.deterministic}; load it again to change that")
        if not isinstance(observation, dict) or "objects" not in observation:
            raise ValueError(f"predict: expected a dict observation with 'ego', 'objects', 'grid', got "
                             f"{type(observation).__name__}")
        single = np.ndim(observation["objects"]) == 2
        if single:
            observation = {k: np.asarray(v)[None] for k, v in observation.items()}
        n = len(observation["objects"])
        steps: np.ndarray
        actions: np.ndarray
        if state is None:
            steps = np.zeros(n, dtype=np.int64)
            starts = np.ones(n, dtype=bool)
        else:
            steps = np.asarray(state[0], dtype=np.int64).copy() if len(state) == 1 else np.empty(0)
            if steps.shape != (n,):
                raise ValueError(f"predict: state {state!r} is not what predict returned for {n} observations")
            starts = np.zeros(n, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool)
        if starts.shape != (n,):
            raise ValueError(f"predict: episode_start has shape {starts.shape}, expected ({n},)")
        if state is None or (self._batch is None and len(self._rows) != n) or (
                self._batch is not None and self._batch.n != n):
            self._make_rows(n)
            starts = np.ones(n, dtype=bool)
        rows = [{k: np.asarray(v[i]) for k, v in observation.items()} for i in range(n)]
        steps[starts] = 0
        if self._batch is not None:
            for i in np.flatnonzero(starts):
                self._batch.reset(int(i))
            actions = np.asarray(self._batch.act(list(range(n)), rows), dtype=np.int64)
        else:
            out = []
            for j, policy in enumerate(self._rows):
                if starts[j]:
                    policy.reset()
                out.append(np.asarray(to_env_action(policy.act(rows[j]), self.action_space)))
            actions = np.stack(out)
        steps += 1
        return (actions[0] if single else actions), (steps,)


def load_policy(spec: str, env: gym.Env | VecEnv, *, threads: int | None = 1, device: str = "cpu", deterministic: bool = True,
                allow_unverified: bool = False, check_scenario: bool = True) -> GymPolicy:
    """A policy by name for `env` (a gymnasium env or an SB3 DummyVecEnv of them).

    `spec`: `pretrained:NAME` (`compact-agent pretrained` lists them), `checkpoint:PATH` (a checkpoint or a
    training run directory), `sb3:PATH`, a memdrive policy name (`expert`, `rule-history`,
    `rule-memoryless`, `random`) or `module:factory`. A checkpoint trained on another scenario or another
    observation layout is refused with one line naming what differs (`check_scenario=False` allows another
    scenario of the same layout). `threads`: torch's intra-op threads, set for the whole process when the
    policy runs on torch; the default 1 is the fast path for one env step at a time (a few ms a step
    instead of hundreds with torch's default on a shared machine); None leaves torch as it is.
    `allow_unverified` loads a checkpoint without `checksums.json`.
    """
    check_threads(threads)
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"policy {spec!r}: expected a name such as 'pretrained:NAME', 'checkpoint:PATH' or "
                         f"{EXPERT!r}")
    if spec.startswith(_TORCH_PREFIXES):
        set_torch_threads(threads)
    if spec.startswith(("pretrained:", "checkpoint:")):
        from compact_agent.checks import resolve_device
        from compact_agent.policy.saving import load_model
        from compact_agent.policy.scenarios import check_fits, checkpoint_path
        from compact_agent.policy.stepper import Stepper

        directory = checkpoint_path(spec)
        model = load_model(directory, allow_unverified=allow_unverified).to(str(resolve_device(device)))
        check_fits(directory, env, label=spec, cfg=model.cfg, check_scenario=check_scenario)
        return GymPolicy(spec, lambda _env: Stepper(model, deterministic=deterministic), env, model=model,
                         deterministic=deterministic)
    if not deterministic:
        raise ValueError(f"policy {spec!r}: deterministic=False is for checkpoint policies")
    return GymPolicy(spec, lambda e: resolve_policy(spec, e, device), env)
