"""Gymnasium-side policies from a COMPACT-VA network: `Stepper` (one env) and `BatchStepper` (N envs in
lockstep, one batched forward per step), each carrying the memory itself."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch

from compact_agent.backbone import OBS_KEYS, CompactVA
from compact_agent.config import CompactVAConfig
from compact_agent.policy import CompactVAModule, config_for_env
from compact_agent.saving import load_model


class Stepper:
    """Gymnasium-side policy: `reset()` then `act(obs) -> int` per step, carrying the memory itself."""

    def __init__(self, model: CompactVA, deterministic: bool = True, seed: int | None = None) -> None:
        self.model = model.eval()
        self.deterministic = deterministic
        self.gen = torch.Generator().manual_seed(seed) if seed is not None else None
        self.module = CompactVAModule(model, role="actor")
        self.reset()

    def reset(self) -> None:
        """Forget the episode (empty memory)."""
        self.state = self.model.initial_state(1, 1)

    def act(self, obs: dict[str, np.ndarray]) -> int:
        """One decision from a numpy observation dict (argmax unless deterministic=False)."""
        dev = self.model.bos.device
        x = {k: v[None, None].to(dev) for k, v in obs_tensors(obs, self.model.cfg).items()}
        with torch.no_grad():
            out = self.model.steps(x, self.state, torch.zeros(1, 1, dtype=torch.bool, device=dev))
        self.state = {k: out[f"next_{k}"] for k in self.state}
        logits = out["accel_logits"][0, 0]
        if self.deterministic:
            return int(logits.argmax())
        return int(torch.multinomial(torch.softmax(logits.cpu(), -1), 1, generator=self.gen))


def obs_tensors(obs: Any, cfg: CompactVAConfig) -> dict[str, torch.Tensor]:
    """Check a numpy observation dict against the config's layout; return float32 tensors (no batch dims)."""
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
        if not np.isfinite(a).all():
            raise ValueError(f"obs[{k!r}]: contains NaN or inf")
        x[k] = torch.as_tensor(a, dtype=torch.float32)
    return x


class BatchStepper:
    """N episodes at once (deterministic): one batched forward per step over the slots that act.

    Each slot carries its own memory; slot i's decisions are those a `Stepper` would take on its episode
    (the model treats batch rows independently).
    """

    def __init__(self, model: CompactVA, n: int) -> None:
        if n < 1:
            raise ValueError(f"n={n!r}: expected >= 1 slots")
        self.model = model.eval()
        self.n = n
        self.state = self.model.initial_state(n, 1)

    def reset(self, slot: int) -> None:
        """Forget slot `slot`'s episode (empty memory)."""
        for k, v in self.model.initial_state(1, 1).items():
            self.state[k][slot] = v[0]

    def act(self, slots: list[int], obs: list[dict[str, np.ndarray]]) -> list[int]:
        """One argmax decision for each slot in `slots`, from its observation."""
        if len(slots) != len(obs) or not slots:
            raise ValueError(f"act: {len(slots)} slots and {len(obs)} observations; expected the same, >= 1")
        cfg = self.model.cfg
        rows = [obs_tensors(o, cfg) for o in obs]
        dev = self.model.bos.device
        x = {k: torch.stack([r[k] for r in rows])[:, None].to(dev) for k in OBS_KEYS}
        idx = torch.as_tensor(slots, device=dev)
        state = {k: v[idx] for k, v in self.state.items()}
        with torch.no_grad():
            out = self.model.steps(x, state, torch.zeros(len(slots), 1, dtype=torch.bool, device=dev))
        for k in self.state:
            self.state[k][idx] = out[f"next_{k}"]
        return [int(a) for a in out["accel_logits"][:, 0].argmax(-1).cpu()]


def load_stepper(path: str | os.PathLike[str], env: Any = None, deterministic: bool = True,
                 device: str = "cpu") -> Stepper:
    """A Stepper from a checkpoint directory, `checkpoint:PATH` or `pretrained:NAME` (on `device`); with
    `env`, checks that it was trained for the env's scenario and observation/action layout."""
    from compact_agent.scenarios import check_fits, checkpoint_path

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
