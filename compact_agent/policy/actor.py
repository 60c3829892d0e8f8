"""torchrl recurrent contract for COMPACT-VA: actor/critic modules, the state primer and env transforms.

Checkpoints (save/load) live in `compact_agent.policy.saving`, the numpy steppers in `compact_agent.policy.stepper`.

Recurrent state (per env, bounded): `mem_l{k}` the compressed FIFO of level k [C_k, tokens, d], `mem_ego` the
raw past ego states [ego_history, ego_dim], `mem_step` frames seen this episode [1] (int64); the recurrent
baselines `lstm` / `gru` carry torchrl's LSTM / GRU hidden state `rnn_h` (and `rnn_c`) [layers, hidden] in
place of the `mem_l{k}`. Sequential mode
(collection) pushes one frame; recurrent mode (`torchrl.modules.set_recurrent_mode(True)`, used by the loss
modules) recomputes every step from the stored frames and re-loads the state *stored* at each `is_init`
step (and at step 0), so SliceSampler slices starting mid-episode get their real memory, not zeros.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.modules import ProbabilisticActor, recurrent_mode

from compact_agent.model.backbone import OBS_KEYS, CompactVA
from compact_agent.model.config import VARIANTS, CompactVAConfig

if TYPE_CHECKING:
    import gymnasium as gym
    from torchrl.envs import EnvBase


def _under_vmap(x: torch.Tensor) -> bool:
    return bool(torch._C._functorch.is_batchedtensor(x))


class CompactVAModule(TensorDictModuleBase):
    """TensorDict module around CompactVA with LSTMModule-style in/out keys and a primer."""

    def __init__(self, model: CompactVA, role: str = "actor", features: bool = False) -> None:
        super().__init__()
        if role not in ("actor", "critic"):
            raise ValueError(f"role={role!r}: expected 'actor' or 'critic'")
        if features and role != "critic":
            raise ValueError("features=True: only the critic writes 'critic_features'")
        self.model = model
        self.role = role
        self.features = features
        # The actor's "logits" are the network's divided by this (PPO's `ppo.temperature`): argmax, hence
        # every greedy evaluation, does not depend on it. Not a buffer: checkpoints never carry it.
        self.temperature = 1.0
        self.state_keys = list(model.state_spec())
        self.in_keys = [*OBS_KEYS, *self.state_keys, "is_init"]
        # The actor writes no "state_value": torchrl's GAE (default arguments) stacks the root and "next"
        # entries of a batch, and a value present at the root only (written during collection) breaks it.
        if role == "actor":
            self.out_keys = ["logits", *[("next", k) for k in self.state_keys]]
        else:
            self.out_keys = ["state_value", *(["critic_features"] if features else [])]

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer registering the state entries (zeros at reset) in the env specs."""
        specs = {k: Unbounded(shape=s, dtype=dt) for k, (s, dt) in self.model.state_spec().items()}
        return TensorDictPrimer(specs, expand_specs=True)

    def _check_obs(self, td: TensorDictBase) -> dict[str, torch.Tensor]:
        cfg = self.model.cfg
        expected = {"ego": (cfg.ego_dim,), "objects": (cfg.n_objects, cfg.object_dim), "grid": cfg.grid_shape}
        out = {}
        for k, shape in expected.items():
            if k not in td.keys():
                raise ValueError(f"observation {k!r} missing; expected keys {list(expected)}")
            x = td.get(k)
            if tuple(x.shape[td.batch_dims:]) != tuple(shape):
                raise ValueError(f"observation {k!r}: shape {tuple(x.shape[td.batch_dims:])}, expected {shape}")
            if not x.is_floating_point():
                raise ValueError(f"observation {k!r}: dtype {x.dtype}, expected a floating dtype")
            # Under torch.vmap (torchrl's GAE default) a data-dependent check cannot run; the unbatched call checks.
            if not _under_vmap(x) and not torch.isfinite(x).all():
                raise ValueError(f"observation {k!r}: contains NaN or inf")
            out[k] = x.float()
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Sequential mode: one step per env; recurrent mode: the last batch dim is time."""
        td = tensordict
        recurrent = bool(recurrent_mode())
        if recurrent and td.batch_dims == 0:
            raise ValueError("recurrent mode needs a time dimension; got a tensordict with no batch dims")
        obs = self._check_obs(td)
        is_init = td.get("is_init", None)
        if is_init is None:
            raise ValueError("'is_init' missing: add torchrl.envs.InitTracker() to the env (see make_env_transforms)")
        is_init = is_init.reshape(td.batch_size).bool()
        batch = td.batch_size
        if recurrent:
            lead, length = batch[:-1], batch[-1]
            b = int(np.prod(lead)) if len(lead) else 1
            shape2 = (b, length)
        else:
            b = int(np.prod(batch)) if len(batch) else 1
            shape2 = (b, 1)
        n_bd = td.batch_dims

        def to2(x: torch.Tensor) -> torch.Tensor:
            return x.reshape(*shape2, *x.shape[n_bd:])

        state = {}
        for k in self.state_keys:
            if k not in td.keys():
                raise ValueError(f"state {k!r} missing: register the primer (make_env_transforms / "
                                 "make_tensordict_primer) so the memory is carried between steps")
            state[k] = to2(td.get(k))
        init2 = is_init.reshape(shape2)
        if not recurrent:
            # Each step reads the state it is given: at a real reset the primer wrote the empty memory
            # (mem_step 0 marks every slot empty whatever the buffers hold). Not zeroing at `is_init` matters
            # for torchrl's GAE, which marks the "next" entry of an episode's first step `is_init` too although
            # its stored state already holds that first frame.
            init2 = torch.zeros_like(init2)
        out = self.model.steps({k: to2(v) for k, v in obs.items()}, state, init2)
        if self.role == "critic":
            td.set("state_value", out["value"].reshape(*batch, 1))
            if self.features:
                td.set("critic_features", out["features"].reshape(*batch, -1))
        else:
            logits = out["accel_logits"]
            if self.temperature != 1.0:
                logits = logits / self.temperature
            td.set("logits", logits.reshape(*batch, -1))
            for k in self.state_keys:
                v = out[f"next_{k}"]
                td.set(("next", k), v.reshape(*batch, *v.shape[2:]))
        return td


# -------------------------------------------------------------------------------------- construction
def _obs_shapes(env: Any) -> tuple[dict[str, tuple[int, ...]], int]:
    """(observation shapes per key, number of discrete actions) of a torchrl or gymnasium env."""
    if hasattr(env, "observation_spec") and hasattr(env, "action_spec"):
        ospec = env.observation_spec
        shapes = {}
        for k in OBS_KEYS:
            if k not in ospec.keys():
                raise ValueError(f"env observation spec has no {k!r}; expected keys {OBS_KEYS}")
            shapes[k] = tuple(ospec[k].shape[len(env.batch_size):])
        aspec = env.action_spec
        n = getattr(getattr(aspec, "space", None), "n", None)
        if n is None:
            raise ValueError(f"env action spec {type(aspec).__name__}: expected a discrete (Categorical/OneHot) spec")
        return shapes, int(n)
    space = getattr(env, "observation_space", None)
    if space is None or not hasattr(space, "spaces"):
        raise ValueError(f"env {env!r}: expected a torchrl env or a gymnasium env with a Dict observation space")
    shapes = {}
    for k in OBS_KEYS:
        if k not in space.spaces:
            raise ValueError(f"env observation space has no {k!r}; expected keys {OBS_KEYS}")
        shapes[k] = tuple(space.spaces[k].shape)
    n = getattr(env.action_space, "n", None)
    if n is None:
        raise ValueError(f"env action space {env.action_space}: expected Discrete")
    return shapes, int(n)


def config_for_env(env: EnvBase | gym.Env, variant: str | None = None, config: CompactVAConfig | None = None) -> CompactVAConfig:
    """The config with the observation layout read from the env (and the variant set)."""
    cfg = config if config is not None else CompactVAConfig.small()
    if variant is not None:
        if variant not in VARIANTS:
            raise ValueError(f"variant={variant!r}: expected one of {VARIANTS}")
        cfg = cfg.replace(variant=variant)
    shapes, n_actions = _obs_shapes(env)
    if len(shapes["ego"]) != 1 or len(shapes["objects"]) != 2 or len(shapes["grid"]) != 3:
        raise ValueError(f"observation shapes {shapes}: expected ego (E,), objects (N, F), grid (C, H, W)")
    if n_actions != cfg.n_accel_bins:
        raise ValueError(f"env has {n_actions} actions, expected n_accel_bins={cfg.n_accel_bins} (ACCEL_BINS)")
    return cfg.replace(ego_dim=shapes["ego"][0], n_objects=shapes["objects"][0], object_dim=shapes["objects"][1],
                       grid_shape=tuple(shapes["grid"]))


class CompactVAActor(ProbabilisticActor):
    """ProbabilisticActor with the recurrent module's primer where torchrl users look for it (as LSTMModule)."""

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """Primer registering the memory state entries (zeros at reset) in the env specs."""
        return get_module(self).make_tensordict_primer()


def actor_from_model(model: CompactVA) -> CompactVAActor:
    """ProbabilisticActor (Categorical over the accel bins) around a CompactVA network."""
    module = CompactVAModule(model, role="actor")
    return CompactVAActor(module, in_keys=["logits"], out_keys=["action"],
                          distribution_class=torch.distributions.Categorical, return_log_prob=True,
                          spec=Categorical(model.cfg.n_accel_bins))


def make_actor(env: EnvBase | gym.Env, variant: str | None = None, config: CompactVAConfig | None = None) -> CompactVAActor:
    """A COMPACT-VA actor for `env` (variant default: config's, or 'compact'); obs shapes from the env."""
    return actor_from_model(CompactVA(config_for_env(env, variant, config)))


def get_model(obj: torch.nn.Module | None) -> CompactVA:
    """The CompactVA network inside an actor, critic or module."""
    if isinstance(obj, CompactVA):
        return obj
    if isinstance(obj, torch.nn.Module):
        for m in obj.modules():
            if isinstance(m, CompactVA):
                return m
    raise ValueError(f"{type(obj).__name__}: expected a CompactVA actor, critic or network")


def get_module(actor: torch.nn.Module) -> CompactVAModule:
    """The CompactVAModule (with make_tensordict_primer) inside an actor."""
    for m in actor.modules():
        if isinstance(m, CompactVAModule):
            return m
    raise ValueError(f"{type(actor).__name__}: no CompactVAModule inside")


def make_critic(actor: torch.nn.Module, features: bool = False) -> CompactVAModule:
    """Value module sharing the actor's network (and memory); writes "state_value" (and, with `features`, the
    [d] decision features the value head read as "critic_features")."""
    return CompactVAModule(get_model(actor), role="critic", features=features)


def make_env_transforms(actor: torch.nn.Module) -> Compose:
    """InitTracker + the state primer, to append to the env the actor runs in."""
    return Compose(InitTracker(), get_module(actor).make_tensordict_primer())


def wrap_env(env: EnvBase, actor: torch.nn.Module) -> TransformedEnv:
    """A torchrl env with the transforms the recurrent actor needs."""
    return TransformedEnv(env, make_env_transforms(actor))
