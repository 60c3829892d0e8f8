"""Gymnasium-side policies from a COMPACT-VA network: `Stepper` (one env) and `BatchStepper` (N envs in
lockstep, one batched forward per step), each carrying the memory itself."""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from compact_agent.model.backbone import OBS_KEYS, CompactVA
from compact_agent.model.config import CompactVAConfig
from compact_agent.policy.actor import CompactVAModule, config_for_env
from compact_agent.policy.saving import load_model
from compact_agent.policy.streaming import StreamingDecider

if TYPE_CHECKING:
    import gymnasium as gym


class Stepper:
    """Gymnasium-side policy: `reset()` then `act(obs) -> int` per step, carrying the memory itself.

    `fast=True` (default) decides through `compact_agent.policy.streaming.StreamingDecider` (the same logits as
    `CompactVA.steps` up to float rounding, several times fewer torch ops); `fast=False` calls
    `CompactVA.steps` (the reference path). `trace=True` also runs the fast decision through `torch.jit.trace`
    graphs (one per batch size and memory phase, ~0.1 s to trace; fewer Python calls per decision);
    `compile=True` `torch.compile`s the full-memory decision instead (opt-in: it compiles for 10 s to minutes).
    """

    def __init__(self, model: CompactVA, deterministic: bool = True, seed: int | None = None,
                 fast: bool = True, trace: bool = False, compile: bool = False) -> None:
        self.model = model.eval()
        self.deterministic = deterministic
        self.gen = torch.Generator().manual_seed(seed) if seed is not None else None
        self.module = CompactVAModule(model, role="actor")
        if (trace or compile) and not fast:
            raise ValueError("trace=True or compile=True needs fast=True (they run the streaming decision)")
        self.fast = StreamingDecider(model, 1, trace=trace, compile=compile) if fast else None
        self.reset()

    def reset(self) -> None:
        """Forget the episode (empty memory)."""
        if self.fast is not None:
            self.fast.reset()
        else:
            self._state = self.model.initial_state(1, 1)

    @property
    def state(self) -> dict[str, torch.Tensor]:
        """The recurrent state: `CompactVA.state_spec` entries with batch dims [1, 1] (either path)."""
        if self.fast is not None:
            return {k: v[:, None] for k, v in self.fast.state.items()}
        return self._state

    def logits(self, obs: dict[str, np.ndarray]) -> torch.Tensor:
        """One decision's action logits [n_accel] from a numpy observation dict (the memory moves on)."""
        dev = self.model.bos.device
        x = obs_tensors(obs, self.model.cfg)
        if self.fast is not None:
            return self.fast.decide({k: v[None].to(dev) for k, v in x.items()})[0]
        with torch.no_grad():
            out = self.model.steps({k: v[None, None].to(dev) for k, v in x.items()}, self._state,
                                   torch.zeros(1, 1, dtype=torch.bool, device=dev))
        self._state = {k: out[f"next_{k}"] for k in self._state}
        return out["accel_logits"][0, 0]

    def act(self, obs: dict[str, np.ndarray]) -> int:
        """One decision from a numpy observation dict (argmax unless deterministic=False)."""
        logits = self.logits(obs)
        if self.deterministic:
            return int(logits.argmax())
        return int(torch.multinomial(torch.softmax(logits.cpu(), -1), 1, generator=self.gen))


def _check_obs_layout(obs: dict[str, np.ndarray], cfg: CompactVAConfig) -> dict[str, np.ndarray]:
    """Keys, shapes and float dtypes of one numpy observation dict (finiteness is checked by the callers)."""
    if not isinstance(obs, dict):
        raise ValueError(f"obs: expected a dict with keys {OBS_KEYS}, got {type(obs).__name__}")
    expected = {"ego": (cfg.ego_dim,), "objects": (cfg.n_objects, cfg.object_dim), "grid": cfg.grid_shape}
    x = {}
    for k, shape in expected.items():
        if k not in obs:
            raise ValueError(f"obs: missing {k!r}; expected keys {list(expected)}")
        a = np.asarray(obs[k])
        if a.shape != tuple(shape):
            raise ValueError(f"obs[{k!r}]: shape {a.shape}, expected {tuple(shape)}")
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"obs[{k!r}]: dtype {a.dtype}, expected float")
        x[k] = a
    return x


def obs_tensors(obs: dict[str, np.ndarray], cfg: CompactVAConfig) -> dict[str, torch.Tensor]:
    """Check a numpy observation dict against the config's layout; return float32 tensors (no batch dims)."""
    x = _check_obs_layout(obs, cfg)
    for k, a in x.items():
        if not np.isfinite(a).all():
            raise ValueError(f"obs[{k!r}]: contains NaN or inf")
    return {k: torch.as_tensor(a, dtype=torch.float32) for k, a in x.items()}


def obs_batch_tensors(obs: list[Any], cfg: CompactVAConfig) -> dict[str, torch.Tensor]:
    """`obs_tensors` for a list of observations, stacked: float32 tensors [len(obs), ...] (one check per key)."""
    rows = [_check_obs_layout(o, cfg) for o in obs]
    out = {}
    for k in OBS_KEYS:
        a = np.stack([r[k] for r in rows]).astype(np.float32, copy=False)
        if not np.isfinite(a).all():
            bad = int(np.flatnonzero(~(np.isfinite(a.reshape(len(rows), -1)).all(axis=1)))[0])
            raise ValueError(f"obs[{k!r}]: contains NaN or inf (observation {bad})")
        out[k] = torch.from_numpy(a)
    return out


class BatchStepper:
    """N episodes at once (deterministic): one batched forward per step over the slots that act.

    Each slot carries its own memory; slot i's decisions are those a `Stepper` would take on its episode
    (the model treats batch rows independently). `fast`, `trace` and `compile` as for `Stepper`.
    """

    def __init__(self, model: CompactVA, n: int, fast: bool = True, trace: bool = False,
                 compile: bool = False) -> None:
        if n < 1:
            raise ValueError(f"n={n!r}: expected >= 1 slots")
        if (trace or compile) and not fast:
            raise ValueError("trace=True or compile=True needs fast=True (they run the streaming decision)")
        self.model = model.eval()
        self.n = n
        self.fast = StreamingDecider(model, n, trace=trace, compile=compile) if fast else None
        if self.fast is None:
            self._state = self.model.initial_state(n, 1)

    @property
    def state(self) -> dict[str, torch.Tensor]:
        """The recurrent state of every slot: `CompactVA.state_spec` entries with batch dims [n, 1] (either path)."""
        if self.fast is not None:
            return {k: v[:, None] for k, v in self.fast.state.items()}
        return self._state

    def reset(self, slot: int) -> None:
        """Forget slot `slot`'s episode (empty memory)."""
        if not 0 <= slot < self.n:
            raise ValueError(f"slot={slot!r}: expected 0..{self.n - 1}")
        if self.fast is not None:
            self.fast.reset(slot)
            return
        for k, v in self.model.initial_state(1, 1).items():
            self._state[k][slot] = v[0]

    def logits(self, slots: list[int], obs: list[dict[str, np.ndarray]]) -> torch.Tensor:
        """Action logits [len(slots), n_accel] for each slot in `slots`, from its observation."""
        if len(slots) != len(obs) or not slots:
            raise ValueError(f"act: {len(slots)} slots and {len(obs)} observations; expected the same, >= 1")
        if len(set(slots)) != len(slots) or not all(0 <= s < self.n for s in slots):
            raise ValueError(f"act: slots {slots}: expected distinct slots in 0..{self.n - 1}")
        dev = self.model.bos.device
        xb = {k: v.to(dev) for k, v in obs_batch_tensors(obs, self.model.cfg).items()}
        if self.fast is not None:
            return self.fast.decide(xb, slots)
        x = {k: v[:, None] for k, v in xb.items()}
        idx = torch.as_tensor(slots, device=dev)
        state = {k: v[idx] for k, v in self._state.items()}
        with torch.no_grad():
            out = self.model.steps(x, state, torch.zeros(len(slots), 1, dtype=torch.bool, device=dev))
        for k in self._state:
            self._state[k][idx] = out[f"next_{k}"]
        return out["accel_logits"][:, 0]

    def act(self, slots: list[int], obs: list[dict[str, np.ndarray]]) -> list[int]:
        """One argmax decision for each slot in `slots`, from its observation."""
        return [int(a) for a in self.logits(slots, obs).argmax(-1).cpu()]


def load_stepper(path: str | os.PathLike[str], env: gym.Env | None = None, deterministic: bool = True,
                 device: str = "cpu", threads: int | None = 1) -> Stepper:
    """A Stepper from a checkpoint directory, `checkpoint:PATH` or `pretrained:NAME` (on `device`); with
    `env`, checks that it was trained for the env's scenario and observation/action layout. `threads`: torch's
    intra-op threads for the process, as in `load_policy` (None leaves them)."""
    from compact_agent.checks import set_torch_threads
    from compact_agent.policy.scenarios import check_fits, checkpoint_path

    set_torch_threads(threads)

    path = checkpoint_path(path)
    if env is not None:
        check_fits(path, env)
    model = load_model(path).to(device)
    if env is not None:
        cfg = config_for_env(env, config=model.cfg)
        if cfg != model.cfg:
            raise ValueError(f"{path}: checkpoint observation layout {model.cfg.grid_shape}/{model.cfg.n_objects} "
                             f"objects does not match the env's {cfg.grid_shape}/{cfg.n_objects}")
    return Stepper(model, deterministic=deterministic)
