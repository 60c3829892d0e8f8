"""PPO's training environments: torchrl envs over the recipe's env ids, in this process or on Ray collectors.

Each row carries the outcome info keys (for the iteration's success statistics) and, for the privileged
critic, the env's right-of-way flag; the actor's state transforms are added to the env explicitly.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from tensordict import TensorDictBase

    from compact_agent.train.recipe import PPOSpec

INFO_KEYS = ("arrived", "crashed", "violation")
# What the privileged critic reads of memdrive's info: whether the ego has the right of way now. The actor
# must infer it from its memory (a car hidden behind the wall withholds it); the value of "go now" hangs on it.
PRIVILEGED_KEYS = ("right_of_way",)


def train_env_kwargs(p: PPOSpec) -> dict[str, Any]:
    """The scenario kwargs of PPO's training envs: `ppo.env_kwargs`, plus `ppo.reward` as the `reward` key."""
    return {**p.env_kwargs, **({"reward": dict(p.reward)} if p.reward else {})}


def gym_train_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, privileged: bool = False) -> Any:
    """One torchrl GymWrapper of `env_id` whose rows carry the outcome info keys (and `PRIVILEGED_KEYS`)."""
    import numpy as np
    from torchrl.data import Unbounded
    from torchrl.envs import GymWrapper
    from torchrl.envs.gym_like import default_info_dict_reader

    from compact_agent.runners.rollout import make_env

    class _OutcomeReader(default_info_dict_reader):
        """The outcome info keys, as arrays (torchrl's reader expects numpy values, memdrive gives bools)."""

        def __call__(self, info_dict: dict, tensordict: TensorDictBase) -> Any:
            # The privileged flags as float32, their spec's dtype: GAE's shifted mode merges root and "next"
            # entries of the critic's inputs and refuses mixed dtypes.
            return super().__call__({k: np.asarray(info_dict[k], dtype=np.float32 if k in PRIVILEGED_KEYS else None)
                                     for k in self.keys}, tensordict)

    gym_env = make_env(env_id, env_kwargs or None)
    # GymWrapper over gym.make: GymEnv would pass a `frameskip` kwarg the memdrive configs refuse.
    env = GymWrapper(gym_env, categorical_action_encoding=True)
    keys = [*INFO_KEYS, *(PRIVILEGED_KEYS if privileged else ())]
    env.set_info_dict_reader(_OutcomeReader(keys, spec=[Unbounded(()) for k in keys]))
    return env


def make_train_env(env_ids: list[str], actor: Any, seed: int, max_steps: int = 0,
                   env_kwargs: Mapping[str, Any] | None = None, envs: int = 1, workers: bool = False,
                   privileged: bool = False) -> Any:
    """A torchrl env over the recipe's env ids (`envs` sub-envs each, env id major) with the actor's state
    transforms; `env_kwargs` (`train_env_kwargs`) configures every sub-env, and
    with `privileged` each row carries the `PRIVILEGED_KEYS` of the info. The
    sub-envs step in turn in this process (SerialEnv), or with `workers` each in its own process (ParallelEnv);
    the transforms and the policy run batched here either way, and both give the same batch."""
    from functools import partial

    from torchrl.envs import ParallelEnv, SerialEnv, StepCounter, TransformedEnv

    from compact_agent.policy.actor import make_env_transforms

    fns = [partial(gym_train_env, e, env_kwargs, privileged) for e in env_ids for _ in range(envs)]
    if len(fns) == 1:
        base = fns[0]()
    elif workers:
        # The workers only step highway-env; num_threads keeps this process's torch threads as configured
        # (ParallelEnv would otherwise set workers + 1).
        base = ParallelEnv(len(fns), fns, num_threads=torch.get_num_threads(), num_sub_threads=1,
                           mp_start_method="spawn")
    else:
        base = SerialEnv(len(fns), fns)
    env = TransformedEnv(base, make_env_transforms(actor))
    if max_steps:
        env.append_transform(StepCounter(max_steps))
    env.set_seed(seed)
    return env


def make_ray_collector(env_ids: list[str], actor: Any, seed: int, p: PPOSpec, total_frames: int,
                       kwargs: dict[str, Any]) -> Any:
    """A torchrl RayCollector of `p.collectors` collectors, each on its own envs (seeded apart) with a copy
    of the actor; batches are stacked, one row per collector and env. Joins the Ray at RAY_ADDRESS, or
    starts a local one."""
    from functools import partial

    from compact_agent.runners.ray_backend import require_ray

    ray = require_ray()
    from torchrl.collectors import Collector
    from torchrl.collectors.distributed import RayCollector

    factories = [partial(make_train_env, env_ids, actor, seed + 1_000 * i, p.max_episode_steps,
                         train_env_kwargs(p), privileged=p.privileged_critic)
                 for i in range(p.collectors)]
    init = None if ray.is_initialized() else {"num_cpus": p.collectors, "include_dashboard": False,
                                               "log_to_driver": False}
    return RayCollector(factories, actor, frames_per_batch=p.frames_per_batch, total_frames=total_frames,
                        collector_class=Collector, collector_kwargs=kwargs, num_collectors=p.collectors,
                        sync=True, ray_init_config=init, remote_configs={"num_cpus": 1},
                        env_device="cpu", policy_device="cpu", storing_device="cpu")
