"""Training checkpoints (docs/contracts.md, "Checkpoints"): one directory per save, written atomically, never unpickled.

Layout of `<out>/checkpoints/<phase>-<counter>/`:

- `config.json` + `model.safetensors`: the actor, as `compact_agent.save` writes it (what
  `compact-agent eval --policy checkpoint:DIR` and `compact_agent.load` read; the PPO critic shares the
  actor's network, and the frozen BC reference is the run's `bc` checkpoint, so nothing else holds weights);
- `optimizer.safetensors`: every optimizer's tensors and the torch RNG state; the non-tensor part of the
  state dicts (param groups, hyper-parameters) is JSON in the safetensors header. Plain tensors only, so
  nothing is unpickled (`compact_agent.policy.saving.load` accepts exactly these file names);
- `metadata.json`: recipe, data, git commit, metrics at save, step counters, numpy and Python RNG states.

`<out>/latest` is a relative symlink to the newest complete checkpoint, replaced atomically.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import subprocess
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from compact_agent.io import CHECKSUMS, plain, sha256_file, verify_checksums
from compact_agent.policy.saving import LATEST, METADATA, replace_dir

CHECKPOINTS = "checkpoints"
OPTIMIZER = "optimizer.safetensors"
_PERIODIC = re.compile(r"[a-z]+[0-9]*-[0-9]+")


def git_commit(repo: str | Path | None = None) -> str | None:
    """The current git commit of the package source, or None when it is not a git checkout."""
    repo = Path(repo) if repo is not None else Path(__file__).resolve().parents[2]
    try:
        out = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True,
                             timeout=10, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def rng_state(np_rng: np.random.Generator | None = None) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """Capture Python, numpy (legacy and the run's Generator) and torch RNG states as (JSON part, tensors)."""
    py: Any = random.getstate()
    legacy: Any = np.random.get_state()
    js: dict[str, Any] = {
        "python": [py[0], list(py[1]), py[2]],
        "numpy_legacy": [legacy[0], legacy[1].tolist(), int(legacy[2]), int(legacy[3]), float(legacy[4])],
        "numpy_generator": np_rng.bit_generator.state if np_rng is not None else None,
    }
    return js, {"torch": torch.get_rng_state()}


def set_rng_state(js: Mapping[str, Any], tensors: Mapping[str, torch.Tensor],
                  np_rng: np.random.Generator | None = None) -> None:
    """Restore what `rng_state` captured."""
    py = js["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    leg = js["numpy_legacy"]
    np.random.set_state((leg[0], np.asarray(leg[1], dtype=np.uint32), leg[2], leg[3], leg[4]))
    if np_rng is not None and js.get("numpy_generator") is not None:
        np_rng.bit_generator.state = js["numpy_generator"]
    torch.set_rng_state(tensors["torch"])


def _default_save_actor(actor: torch.nn.Module, path: Path) -> None:
    import compact_agent

    compact_agent.save(actor, path)


def save_checkpoint(
    out: str | Path,
    tag: str,
    actor: torch.nn.Module,
    metadata: Mapping[str, Any],
    *,
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    np_rng: np.random.Generator | None = None,
    keep: int = 3,
    save_actor: Callable[[torch.nn.Module, Path], None] = _default_save_actor,
    modules: Mapping[str, torch.nn.Module] | None = None,
) -> Path:
    """Write `<out>/checkpoints/<tag>` atomically, point `<out>/latest` at it, keep the newest `keep`.

    Periodic tags (`<phase>-<counter>`) rotate, named ones (`bc`, `final`) are kept. `modules` are
    training-only networks (PPO's privileged value input): saved beside the optimizers, never in the policy.
    """
    if not tag or "/" in tag or tag.startswith("."):
        raise ValueError(f"checkpoint tag {tag!r}: expected a plain directory name")
    root = Path(out) / CHECKPOINTS
    root.mkdir(parents=True, exist_ok=True)
    final = root / tag
    tmp = root / f".tmp-{tag}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        _write_checkpoint_files(tmp, actor, metadata, optimizers, np_rng, save_actor, modules)
        # Re-saving a tag (after a resume, or `final` twice) swaps atomically: `latest` never dangles.
        replace_dir(tmp, final)
    except BaseException:
        # A full disk or a read-only directory: the previous checkpoint and `latest` stay as they were.
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if tmp.exists():
        shutil.rmtree(tmp)  # the previous version of the tag
    _point_latest(Path(out), final)
    _prune(root, keep, protect=final)
    return final


def _write_checkpoint_files(tmp: Path, actor: torch.nn.Module, metadata: Mapping[str, Any],
                            optimizers: Mapping[str, torch.optim.Optimizer] | None,
                            np_rng: np.random.Generator | None,
                            save_actor: Callable[[torch.nn.Module, Path], None],
                            modules: Mapping[str, torch.nn.Module] | None = None) -> None:
    save_actor(actor, tmp)
    js_rng, tensor_rng = rng_state(np_rng)
    tensors, layout = flatten_optimizers(optimizers or {})
    tensors.update({f"rng.{k}": v for k, v in tensor_rng.items()})
    for name, module in (modules or {}).items():
        tensors.update({f"module.{name}.{k}": v.detach().cpu().contiguous() for k, v in module.state_dict().items()})
    save_file(tensors, str(tmp / OPTIMIZER), metadata={"layout": json.dumps(layout)})
    meta = dict(metadata)
    meta.setdefault("git_commit", git_commit())
    meta["saved_at"] = time.time()
    meta["rng"] = js_rng
    # sha256 of every file (weights, config, optimizer): `load_training_state` and `checkpoint check` verify.
    meta["files"] = {f.name: sha256_file(f) for f in sorted(tmp.iterdir()) if f.name != CHECKSUMS}
    (tmp / METADATA).write_text(json.dumps(plain(meta, "metadata"), indent=1))
    for f in tmp.iterdir():  # a checkpoint must survive a power cut, not only a killed process
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())


def _point_latest(out: Path, target: Path) -> None:
    link = out / LATEST
    tmp = out / f".{LATEST}-{os.getpid()}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    os.symlink(os.path.relpath(target, out), tmp)
    os.replace(tmp, link)


_LEFTOVER = re.compile(r"\.(tmp|old|trash)-.*|\..+\.(tmp|old)-.*")


def _complete(path: Path) -> bool:
    """A checkpoint directory holding every file a load needs (a killed delete can leave less)."""
    return all((path / f).is_file() for f in (METADATA, OPTIMIZER, "model.safetensors", "config.json"))


def remove_dir(path: Path) -> None:
    """Delete a directory so that no crash leaves a partial one under its name.

    One atomic rename to a hidden `.trash-` sibling first, then the slow recursive delete: a kill during the
    delete leaves only the hidden leftover, which `_prune` removes on the next save.
    """
    trash = path.parent / f".trash-{path.name}-{os.getpid()}-{time.monotonic_ns()}"
    os.replace(path, trash)
    shutil.rmtree(trash)


def _saved_at(path: Path) -> float:
    try:
        return float(json.loads((path / METADATA).read_text()).get("saved_at", 0.0))
    except (OSError, ValueError):
        return 0.0


def _prune(root: Path, keep: int, protect: Path) -> None:
    # Leftovers of a killed writer or delete first: hidden names only, never a checkpoint's name.
    for p in root.iterdir():
        if _LEFTOVER.fullmatch(p.name) and not p.name.endswith(f"-{os.getpid()}"):
            shutil.rmtree(p, ignore_errors=True)
    # Only periodic checkpoints (`<phase>-<counter>`) rotate; named ones (`bc`, `final`) are kept. An
    # incomplete one (from a version without the rename-first delete) is removed like an old one.
    periodic = [p for p in root.iterdir() if p.is_dir() and not p.is_symlink() and _PERIODIC.fullmatch(p.name)]
    for p in periodic:
        if p != protect and not _complete(p):
            remove_dir(p)
    periodic = sorted((p for p in periodic if p.exists()), key=_saved_at)
    for p in periodic[:-keep] if keep > 0 else []:
        if p != protect:
            remove_dir(p)


def list_checkpoints(out: str | Path) -> list[Path]:
    """Every complete checkpoint directory of a run (temporaries excluded)."""
    root = Path(out) / CHECKPOINTS
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".") and _complete(p))


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The metadata.json of a checkpoint directory."""
    f = Path(path) / METADATA
    if not f.is_file():
        raise FileNotFoundError(f"{f} does not exist: {path} is not a training checkpoint")
    return json.loads(f.read_text())


def flatten_optimizers(optimizers: Mapping[str, torch.optim.Optimizer]) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer states as (plain tensors named `opt.<name>.<param>.<key>`, JSON-able layout of the rest)."""
    tensors: dict[str, torch.Tensor] = {}
    layout: dict[str, Any] = {}
    for name, opt in optimizers.items():
        sd = opt.state_dict()
        plain: dict[str, dict[str, Any]] = {}
        for pid, entries in sd["state"].items():
            plain[str(pid)] = {}
            for key, value in entries.items():
                if isinstance(value, torch.Tensor):
                    tensors[f"opt.{name}.{pid}.{key}"] = value.detach().cpu().contiguous().clone()
                    plain[str(pid)][key] = "__tensor__"
                else:
                    plain[str(pid)][key] = value
        layout[name] = {"state": plain, "param_groups": sd["param_groups"]}
    return tensors, layout


def unflatten_optimizer(name: str, layout: Mapping[str, Any], tensors: Mapping[str, torch.Tensor]) -> dict:
    """The state dict of optimizer `name` rebuilt from `flatten_optimizers` output."""
    state = {}
    for pid, entries in layout["state"].items():
        state[int(pid)] = {k: tensors[f"opt.{name}.{pid}.{k}"] if v == "__tensor__" else v
                           for k, v in entries.items()}
    # JSON turned tuples (betas) into lists; torch keeps them as tuples.
    groups = [{k: tuple(v) if isinstance(v, list) and k != "params" else v for k, v in g.items()}
              for g in layout["param_groups"]]
    return {"state": state, "param_groups": groups}


def load_training_state(
    path: str | Path,
    *,
    optimizers: Mapping[str, torch.optim.Optimizer] | None = None,
    np_rng: np.random.Generator | None = None,
    restore_rng: bool = True,
    modules: Mapping[str, torch.nn.Module] | None = None,
) -> dict[str, Any]:
    """Load optimizer and RNG state (and the training-only `modules` saved with them) from a checkpoint into
    live objects; return its metadata.

    The actor itself is loaded with `compact_agent.load(path)` or `load_actor_weights(actor, path)`.
    """
    path = Path(path)
    meta = read_metadata(path)
    f = path / OPTIMIZER
    if not f.is_file():
        raise FileNotFoundError(f"{f} does not exist: {path} is not a training checkpoint")
    verify_checkpoint(path)
    with safe_open(str(f), framework="pt") as fh:
        layout = json.loads((fh.metadata() or {}).get("layout", "{}"))
    tensors = load_file(str(f))
    for name, opt in (optimizers or {}).items():
        if name not in layout:
            raise ValueError(f"checkpoint {path} has no optimizer {name!r}; it has {sorted(layout)}")
        opt.load_state_dict(unflatten_optimizer(name, layout[name], tensors))
    for name, module in (modules or {}).items():
        prefix = f"module.{name}."
        sd = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        if not sd:
            saved = sorted({k.split(".")[1] for k in tensors if k.startswith("module.")})
            raise ValueError(f"checkpoint {path} has no module {name!r}; it has {saved}")
        module.load_state_dict(sd)  # strict: a module of another shape is refused, naming the keys
    if restore_rng:
        set_rng_state(meta["rng"], {k[len("rng."):]: v for k, v in tensors.items() if k.startswith("rng.")},
                      np_rng)
    return meta


def verify_checkpoint(path: str | Path) -> list[str]:
    """Check every file of a checkpoint directory against its recorded sha256 without loading it.

    Uses `metadata.json` "files" (training checkpoints) and `checksums.json` (any saved model); raises
    ValueError naming the first file that does not match; returns the names that were verified.
    """
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: checkpoint directory not found")
    verified: set[str] = set()
    if (path / CHECKSUMS).is_file():
        verify_checksums(path)
        verified |= set(json.loads((path / CHECKSUMS).read_text()))
    if (path / METADATA).is_file():
        files = read_metadata(path).get("files")
        if files:
            verify_checksums(path, files)
            verified |= set(files)
    if not verified:
        raise ValueError(f"{path}: no recorded checksums (neither {CHECKSUMS} nor metadata.json 'files'); "
                         "it was written by a version that recorded none")
    return sorted(verified)


def load_actor_weights(model: torch.nn.Module, path: str | Path) -> None:
    """Load `model.safetensors` of a checkpoint into the network it was saved from (strict key match)."""
    f = Path(path) / "model.safetensors"
    if not f.is_file():
        raise FileNotFoundError(f"{f} does not exist: {path} is not a model checkpoint")
    verify_checksums(Path(path))
    model.load_state_dict(load_file(str(f)))


class RunState:
    """Step counters of a run, saved in metadata.json and restored by --resume."""

    FIELDS = ("bc_step", "dagger_round", "dagger_step", "ppo_iter", "ppo_frames")

    def __init__(self, **counters: int) -> None:
        unknown = set(counters) - set(self.FIELDS) - {"phases_done"}
        if unknown:
            raise ValueError(f"unknown run counters {sorted(unknown)}; expected {list(self.FIELDS)}")
        self.counters: dict[str, int] = {k: int(counters.get(k, 0)) for k in self.FIELDS}
        self.phases_done: list[str] = list(counters.get("phases_done", []))  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, Any]:
        """JSON-able form."""
        return {**self.counters, "phases_done": list(self.phases_done)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RunState:
        """Inverse of to_dict."""
        return cls(**dict(data))

    def __getitem__(self, key: str) -> int:
        return self.counters[key]

    def __setitem__(self, key: str, value: int) -> None:
        if key not in self.counters:
            raise KeyError(key)
        self.counters[key] = int(value)
