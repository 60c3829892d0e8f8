"""stable-baselines3 adapters, both directions.

- `PolicyPredictor`: our reset()/act(obs) policies behind SB3's `predict` contract, so that
  `stable_baselines3.common.evaluation.evaluate_policy` can evaluate them.
- `load_sb3_policy`: a saved SB3 / sb3-contrib model (PPO, RecurrentPPO, DQN) as a reset()/act(obs) policy,
  which is what `compact-agent eval --policy sb3:PATH` uses.
- `MemDriveExtractor`: an SB3 features extractor for memdrive's Dict observation (ego MLP, object rows
  pooled without regard to order, a small CNN over the BEV grid), for `policy_kwargs`.

SB3 model files hold cloudpickled objects: load only files you trust (our own checkpoints never unpickle).
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

if TYPE_CHECKING:
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.vec_env import VecEnv

    from compact_agent.runners.rollout import PolicySpec

SUPPORTED_ALGOS: tuple[str, ...] = ("PPO", "RecurrentPPO", "DQN")


class PolicyPredictor:
    """SB3 `predict(obs, state, episode_start, deterministic)` over one reset()/act(obs) policy per env."""

    def __init__(self, policies: Sequence[Any]) -> None:
        if len(policies) == 0:
            raise ValueError("PolicyPredictor: expected at least one policy, got none")
        for p in policies:
            if not (callable(getattr(p, "reset", None)) and callable(getattr(p, "act", None))):
                raise ValueError(f"PolicyPredictor: {p!r} has no reset()/act(obs) methods")
        self.policies = list(policies)

    @classmethod
    def for_vec_env(cls, vec_env: VecEnv, policy: PolicySpec) -> PolicyPredictor:
        """One policy per sub-env of a DummyVecEnv (privileged policies read their own env's state)."""
        from stable_baselines3.common.vec_env import DummyVecEnv

        from compact_agent.runners.rollout import resolve_policy

        if not isinstance(vec_env, DummyVecEnv):
            raise ValueError(
                f"PolicyPredictor.for_vec_env: expected a DummyVecEnv (policies need the env object), "
                f"got {type(vec_env).__name__}"
            )
        return cls([resolve_policy(policy, env) for env in vec_env.envs])

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, None]:
        """Batched actions for a VecEnv observation; `episode_start[i]` resets policy i first."""
        n = len(self.policies)
        batch = next(iter(observation.values())) if isinstance(observation, dict) else observation
        if len(batch) != n:
            raise ValueError(f"PolicyPredictor.predict: got {len(batch)} observations for {n} policies")
        starts = np.ones(n, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool)
        actions = []
        for i, policy in enumerate(self.policies):
            if starts[i]:
                policy.reset()
            obs_i = {k: v[i] for k, v in observation.items()} if isinstance(observation, dict) else observation[i]
            actions.append(np.asarray(policy.act(obs_i)))
        return np.stack(actions), None


def sb3_algorithm(path: str | os.PathLike) -> str:
    """Which supported algorithm saved the SB3 zip at `path` (read from its JSON metadata, no unpickling)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SB3 model {path} does not exist (expected the .zip written by model.save)")
    try:
        with zipfile.ZipFile(path) as zf:
            data = json.loads(zf.read("data"))
    except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as exc:
        raise ValueError(f"SB3 model {path}: not a stable-baselines3 zip ({exc})") from None
    module = str(data.get("policy_class", {}).get("__module__", ""))
    if "recurrent" in module:
        return "RecurrentPPO"
    if module.startswith("stable_baselines3.dqn"):
        return "DQN"
    # PPO and A2C share the actor-critic policy classes; PPO alone stores a clip range.
    if module.startswith("stable_baselines3.common.policies") and "clip_range" in data:
        return "PPO"
    raise ValueError(f"SB3 model {path}: policy module {module!r} is not one of {list(SUPPORTED_ALGOS)}")


def algo_class(name: str) -> Any:
    """The SB3 / sb3-contrib class of an algorithm name (`PPO`, `DQN`, `RecurrentPPO`)."""
    if name == "PPO":
        from stable_baselines3 import PPO

        return PPO
    if name == "DQN":
        from stable_baselines3 import DQN

        return DQN
    if name == "RecurrentPPO":
        from sb3_contrib import RecurrentPPO

        return RecurrentPPO
    raise ValueError(f"SB3 algorithm {name!r}: expected one of {list(SUPPORTED_ALGOS)}")


class SB3Policy:
    """A saved SB3 model as a reset()/act(obs) policy; recurrent models carry their (h, c) state."""

    def __init__(self, model: BaseAlgorithm, algorithm: str, deterministic: bool = True) -> None:
        self.model = model
        self.algorithm = algorithm
        self.deterministic = deterministic
        self.reset()

    def reset(self) -> None:
        """Forget the recurrent state: the next act() starts an episode."""
        self.state: tuple[np.ndarray, ...] | None = None
        self.episode_start = True

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The model's action for one (unbatched) observation."""
        action, self.state = self.model.predict(
            obs,
            state=self.state,
            episode_start=np.array([self.episode_start]),
            deterministic=self.deterministic,
        )
        self.episode_start = False
        return action


def load_sb3_policy(path: str | os.PathLike, env: gym.Env, deterministic: bool = True) -> SB3Policy:
    """Load an SB3 PPO / RecurrentPPO / DQN zip as a policy for `env` (spaces must match)."""
    from stable_baselines3.common.utils import check_for_correct_spaces

    algorithm = sb3_algorithm(path)
    model = algo_class(algorithm).load(str(path), device="cpu")
    check_for_correct_spaces(env, model.observation_space, model.action_space)
    return SB3Policy(model, algorithm, deterministic=deterministic)


class MemDriveExtractor(BaseFeaturesExtractor):
    """Features of a memdrive observation {ego (E,), objects (N, F) with a present flag first, grid (C, H, W)}."""

    def __init__(self, observation_space: gym.spaces.Dict, features_dim: int = 128) -> None:
        shapes = _memdrive_shapes(observation_space)
        super().__init__(observation_space, features_dim)
        (e,), (_, f), (c, _, _) = shapes["ego"], shapes["objects"], shapes["grid"]
        self.ego_net = nn.Sequential(nn.Linear(e, 32), nn.ReLU())
        self.obj_net = nn.Sequential(nn.Linear(f, 32), nn.ReLU(), nn.Linear(32, 32), nn.ReLU())
        self.grid_net = nn.Sequential(
            nn.Conv2d(c, 16, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(4),
            nn.Flatten(),
        )
        self.head = nn.Sequential(nn.Linear(32 + 32 + 32 * 16, features_dim), nn.ReLU())

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        """(B, features_dim) features; absent object rows (present flag 0) do not contribute."""
        objects = observations["objects"]
        present = (objects[..., 0] > 0.5).to(objects.dtype).unsqueeze(-1)
        # Row features are >= 0 (ReLU), so zeroing absent rows makes them neutral for the max.
        rows = (self.obj_net(objects) * present).amax(dim=1)
        return self.head(torch.cat([self.ego_net(observations["ego"]), rows, self.grid_net(observations["grid"])], 1))


def _memdrive_shapes(space: gym.Space) -> dict[str, tuple[int, ...]]:
    ranks = {"ego": 1, "objects": 2, "grid": 3}
    if not isinstance(space, gym.spaces.Dict) or set(space.spaces) != set(ranks):
        raise ValueError(f"MemDriveExtractor: expected a Dict space with keys {sorted(ranks)}, got {space}")
    shapes = {}
    for key, rank in ranks.items():
        sub = space.spaces[key]
        if not isinstance(sub, gym.spaces.Box) or len(sub.shape) != rank:
            raise ValueError(f"MemDriveExtractor: observation[{key!r}] must be a rank-{rank} Box, got {sub}")
        shapes[key] = tuple(sub.shape)
    return shapes
