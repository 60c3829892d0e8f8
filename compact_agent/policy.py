"""torchrl recurrent contract for COMPACT-VA: actor/critic modules, primer, save/load, numpy stepper.

Recurrent state (per env, bounded): `mem_l{k}` the compressed FIFO of level k [C_k, tokens, d], `mem_ego` the
raw past ego states [ego_history, ego_dim], `mem_step` frames seen this episode [1] (int64). Sequential mode
(collection) pushes one frame; recurrent mode (`torchrl.modules.set_recurrent_mode(True)`, used by the loss
modules) recomputes every step from the stored frames and re-loads the state *stored* at each `is_init`
step (and at step 0), so SliceSampler slices starting mid-episode get their real memory, not zeros.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical, Unbounded
from torchrl.envs import Compose, InitTracker, TensorDictPrimer, TransformedEnv
from torchrl.modules import ProbabilisticActor, recurrent_mode

from compact_agent.backbone import OBS_KEYS, CompactVA
from compact_agent.config import VARIANTS, CompactVAConfig
from compact_agent.io import CHECKSUMS, verify_checksums, write_checksums

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
# Files a checkpoint directory may also hold (written by the trainers); never read by `load`.
_ALLOWED_EXTRA = {"metadata.json", "optimizer.safetensors", CHECKSUMS}


def _under_vmap(x: torch.Tensor) -> bool:
    return bool(torch._C._functorch.is_batchedtensor(x))


class CompactVAModule(TensorDictModuleBase):
    """TensorDict module around CompactVA with LSTMModule-style in/out keys and a primer."""

    def __init__(self, model: CompactVA, role: str = "actor") -> None:
        super().__init__()
        if role not in ("actor", "critic"):
            raise ValueError(f"role={role!r}: expected 'actor' or 'critic'")
        self.model = model
        self.role = role
        self.state_keys = list(model.state_spec())
        self.in_keys = [*OBS_KEYS, *self.state_keys, "is_init"]
        # The actor writes no "state_value": torchrl's GAE (default arguments) stacks the root and "next"
        # entries of a batch, and a value present at the root only (written during collection) breaks it.
        if role == "actor":
            self.out_keys = ["logits", *[("next", k) for k in self.state_keys]]
        else:
            self.out_keys = ["state_value"]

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
        else:
            td.set("logits", out["accel_logits"].reshape(*batch, -1))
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


def config_for_env(env: Any, variant: str | None = None, config: CompactVAConfig | None = None) -> CompactVAConfig:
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


def make_actor(env: Any, variant: str | None = None, config: CompactVAConfig | None = None) -> CompactVAActor:
    """A COMPACT-VA actor for `env` (variant default: config's, or 'compact'); obs shapes from the env."""
    return actor_from_model(CompactVA(config_for_env(env, variant, config)))


def get_model(obj: Any) -> CompactVA:
    """The CompactVA network inside an actor, critic or module."""
    if isinstance(obj, CompactVA):
        return obj
    if isinstance(obj, torch.nn.Module):
        for m in obj.modules():
            if isinstance(m, CompactVA):
                return m
    raise ValueError(f"{type(obj).__name__}: expected a CompactVA actor, critic or network")


def get_module(actor: Any) -> CompactVAModule:
    """The CompactVAModule (with make_tensordict_primer) inside an actor."""
    for m in actor.modules():
        if isinstance(m, CompactVAModule):
            return m
    raise ValueError(f"{type(actor).__name__}: no CompactVAModule inside")


def make_critic(actor: Any) -> CompactVAModule:
    """Value module sharing the actor's network (and memory); writes "state_value"."""
    return CompactVAModule(get_model(actor), role="critic")


def make_env_transforms(actor: Any) -> Compose:
    """InitTracker + the state primer, to append to the env the actor runs in."""
    return Compose(InitTracker(), get_module(actor).make_tensordict_primer())


def wrap_env(env: Any, actor: Any) -> TransformedEnv:
    """A torchrl env with the transforms the recurrent actor needs."""
    return TransformedEnv(env, make_env_transforms(actor))


# -------------------------------------------------------------------------------------- save / load
def _exchange(a: Path, b: Path) -> None:
    """Swap two existing directory entries in one atomic step (Linux renameat2 RENAME_EXCHANGE)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fn = getattr(libc, "renameat2", None)
    if fn is None:
        raise OSError(errno.ENOSYS, "renameat2 is not available", str(b))
    at_fdcwd, rename_exchange = -100, 2
    if fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err), str(b))


def replace_dir(tmp: Path, dest: Path) -> None:
    """Put the complete directory `tmp` at `dest` atomically; an existing `dest` ends up at `tmp`.

    A new `dest` is one rename; an existing one is swapped in one atomic exchange, so a crash at any point
    leaves either the old or the new complete directory at `dest`. The caller removes `tmp` afterwards.
    """
    if not dest.exists():
        os.replace(tmp, dest)
        return
    try:
        _exchange(tmp, dest)
    except OSError as exc:
        if exc.errno not in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
            raise
        warnings.warn(f"{dest}: the filesystem cannot exchange directories atomically ({exc}); "
                      "overwriting with two renames (a crash between them leaves no checkpoint)", stacklevel=3)
        old = Path(tempfile.mkdtemp(prefix=f".{dest.name}.old-", dir=dest.parent))
        os.replace(dest, old / dest.name)
        os.replace(tmp, dest)
        shutil.rmtree(old)


def save(actor: Any, path: str | os.PathLike[str]) -> Path:
    """Write `config.json` + `model.safetensors` (+ their sha256 in `checksums.json`) to `path` atomically.

    The files go to a temporary sibling directory first; a new `path` is then created by one rename, an
    existing one is swapped with the temporary directory in one atomic exchange, so a crash at any point
    leaves either the old or the new complete checkpoint at `path` (at worst plus a hidden temporary dir).
    """
    model = get_model(actor)
    dest = Path(path)
    if dest.exists() and not dest.is_dir():
        raise ValueError(f"{dest}: exists and is not a directory")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        (tmp / CONFIG_FILE).write_text(model.cfg.to_json())
        tensors = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
        save_file(tensors, str(tmp / WEIGHTS_FILE))
        write_checksums(tmp, [CONFIG_FILE, WEIGHTS_FILE])  # verified by every load
        replace_dir(tmp, dest)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)  # after an exchange this is the previous version
    return dest


def load_model(path: str | os.PathLike[str]) -> CompactVA:
    """Load a CompactVA network from a checkpoint directory (safetensors + JSON only, never pickles)."""
    d = Path(path)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: checkpoint directory not found")
    names = {p.name for p in d.iterdir()}
    missing = {CONFIG_FILE, WEIGHTS_FILE} - names
    if missing:
        raise ValueError(f"{d}: missing {sorted(missing)}; a checkpoint is {CONFIG_FILE} + {WEIGHTS_FILE}")
    extra = names - {CONFIG_FILE, WEIGHTS_FILE} - _ALLOWED_EXTRA
    if extra:
        raise ValueError(f"{d}: unexpected files {sorted(extra)}; refusing to load anything but "
                         f"{CONFIG_FILE}, {WEIGHTS_FILE} (+ {sorted(_ALLOWED_EXTRA)})")
    cfg_path, w_path = d / CONFIG_FILE, d / WEIGHTS_FILE
    verify_checksums(d)  # flipped bytes inside the tensor data would otherwise load silently
    try:
        cfg = CompactVAConfig.from_json(cfg_path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{cfg_path}: not valid JSON ({exc})") from exc
    except (ValueError, TypeError) as exc:  # TypeError: a field of the wrong kind reaches the dataclass
        raise ValueError(f"{cfg_path}: {exc}") from exc
    try:
        tensors = load_file(str(w_path))
    except SafetensorError as exc:
        raise ValueError(f"{w_path}: not a readable safetensors file ({exc})") from exc
    model = CompactVA(cfg)
    try:
        model.load_state_dict(tensors, strict=True)
    except RuntimeError as exc:
        # torch's message is multi-line; keep its first lines, which name the mismatching tensors.
        detail = "; ".join(line.strip() for line in str(exc).splitlines()[1:4] if line.strip())
        raise ValueError(f"{d}: weights in {WEIGHTS_FILE} do not match {CONFIG_FILE}: {detail}") from exc
    return model.eval()


def load(path: str | os.PathLike[str]) -> CompactVAActor:
    """Load an actor saved by `save`."""
    return actor_from_model(load_model(path))


def load_pretrained(name: str) -> CompactVAActor:
    """A shipped pretrained policy by name (`compact-agent pretrained` lists them)."""
    from importlib.resources import as_file

    from compact_agent.pretrained import pretrained_dir

    with as_file(pretrained_dir(name)) as path:
        return load(path)


# -------------------------------------------------------------------------------------- numpy stepper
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
    """A Stepper from a checkpoint (on `device`); with `env`, checks its observation/action layout matches."""
    model = load_model(path).to(device)
    if env is not None:
        cfg = config_for_env(env, config=model.cfg)
        if cfg != model.cfg:
            raise ValueError(f"{path}: checkpoint observation layout {model.cfg.grid_shape}/{model.cfg.n_objects} "
                             f"objects does not match the env's {cfg.grid_shape}/{cfg.n_objects}")
    return Stepper(model, deterministic=deterministic)
