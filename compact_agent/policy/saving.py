"""Policy checkpoints: `config.json` + `model.safetensors` (+ `checksums.json`), written atomically, loaded
without unpickling anything; the atomic directory swap the training checkpoints use too."""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import tempfile
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from compact_agent.io import (
    ALLOW_UNVERIFIED_ENV,
    CHECKSUMS,
    atomic_write_text,
    sha256_file,
    verify_checksums,
    write_checksums,
)
from compact_agent.model.backbone import CompactVA
from compact_agent.model.config import CompactVAConfig
from compact_agent.policy.actor import CompactVAActor, actor_from_model, get_model

if TYPE_CHECKING:
    from torch import nn

# A training run's directory: `latest` links to its newest complete checkpoint, each of which holds metadata.json.
LATEST = "latest"
METADATA = "metadata.json"

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
# Files a checkpoint directory may also hold (written by the trainers); never read by `load`.
_ALLOWED_EXTRA = {"metadata.json", "optimizer.safetensors", CHECKSUMS}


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


def save(actor: nn.Module, path: str | os.PathLike[str]) -> Path:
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


def load_model(path: str | os.PathLike[str], allow_unverified: bool = False) -> CompactVA:
    """Load a CompactVA network from a checkpoint directory (safetensors + JSON only, never pickles).

    Every file listed in `checksums.json` must match its sha256. A directory without `checksums.json` is
    refused unless `allow_unverified=True` (or the environment variable COMPACT_AGENT_ALLOW_UNVERIFIED=1,
    which `--allow-unverified` sets); `compact-agent checkpoint seal DIR` records the checksums of a
    directory you trust.
    """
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
    if CHECKSUMS not in names and not (allow_unverified or os.environ.get(ALLOW_UNVERIFIED_ENV) == "1"):
        raise ValueError(f"{d}: no {CHECKSUMS}, so its files cannot be verified; if you trust this directory, "
                         f"record them with `compact-agent checkpoint seal {d}` (or load it with "
                         "allow_unverified=True / --allow-unverified)")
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


def load(path: str | os.PathLike[str], allow_unverified: bool = False) -> CompactVAActor:
    """Load an actor saved by `save` (`allow_unverified`: see `load_model`)."""
    return actor_from_model(load_model(path, allow_unverified=allow_unverified))


def seal(path: str | os.PathLike[str]) -> dict[str, str]:
    """Write `checksums.json` for a checkpoint directory you trust that has none; return {file: sha256}.

    The directory must load (with its layout and weights consistent). One that already has checksums is
    verified instead: a mismatch is a ValueError, never re-sealed over.
    """
    d = Path(path)
    if (d / CHECKSUMS).is_file():
        verify_checksums(d)  # a corrupted file must not be blessed by a fresh manifest
        return dict(json.loads((d / CHECKSUMS).read_text()))
    load_model(d, allow_unverified=True)
    sums = {n: sha256_file(d / n) for n in (CONFIG_FILE, WEIGHTS_FILE)}
    atomic_write_text(d / CHECKSUMS, json.dumps(sums, indent=1))  # in a directory in use: never half a manifest
    return sums


def load_pretrained(name: str, threads: int | None = 1) -> CompactVAActor:
    """A shipped pretrained policy by name (`compact-agent pretrained` lists them). `threads`: torch's intra-op
    threads for the process, as in `load_policy` (1, the fast path for one env; None leaves them)."""
    from importlib.resources import as_file

    from compact_agent.checks import set_torch_threads
    from compact_agent.pretrained import pretrained_dir

    set_torch_threads(threads)

    with as_file(pretrained_dir(name)) as path:
        return load(path)


def latest_checkpoint(out: str | Path) -> Path | None:
    """The checkpoint `<out>/latest` points at, or None when the run has none yet."""
    link = Path(out) / LATEST
    if not link.is_symlink():
        return None
    target = (link.parent / os.readlink(link)).resolve()
    if not (target / METADATA).is_file():
        raise ValueError(f"{link} points at {target}, which is not a complete checkpoint")
    return target


def checkpoint_dir(path: Path) -> Path:
    """A model checkpoint directory, or a training run directory resolved to the checkpoint its `latest` names."""
    if (path / "config.json").is_file() or not (path / "latest").is_symlink():
        return path
    latest = latest_checkpoint(path)
    return latest if latest is not None else path
