"""File plumbing shared by every writer: atomic writes (fsync + rename), JSON, sha256 manifests."""

from __future__ import annotations

import contextlib
import gzip
import hashlib
import json
import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

CHECKSUMS = "checksums.json"
# "1" lets checkpoints without CHECKSUMS load (`--allow-unverified` sets it, so spawned workers inherit it).
ALLOW_UNVERIFIED_ENV = "COMPACT_AGENT_ALLOW_UNVERIFIED"


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a temporary path beside `path` to write; on success it is synced and renamed onto `path`.

    Readers see the old file or the new one, never half of it. A full disk or a read-only directory raises
    before `path` is touched, and the temporary file is removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb") as fh:  # a result must survive a power cut, not only a killed process
            os.fsync(fh.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; outputs are shared like any other file
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write `data` to `path` atomically (`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write `text` to `path` atomically (`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | os.PathLike[str], data: Any, indent: int = 1) -> None:
    """Write `data` as strict JSON (no NaN) atomically."""
    atomic_write_text(path, json.dumps(data, indent=indent, allow_nan=False))


def read_json(path: str | os.PathLike[str]) -> Any:
    """Read a JSON file, gzipped or not: `X.json.gz` is decompressed, and `X.json` that is absent is read
    from `X.json.gz` beside it (docs/results keeps per-episode records gzipped; readers keep the plain name)."""
    path = Path(path)
    if not path.is_file() and path.suffix != ".gz" and path.with_name(path.name + ".gz").is_file():
        path = path.with_name(path.name + ".gz")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (nor {path.name}.gz beside it)")
    try:
        if path.suffix == ".gz":
            with gzip.open(path, "rt", encoding="utf-8") as fh:
                return json.load(fh)
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, gzip.BadGzipFile, EOFError) as exc:
        raise ValueError(f"{path}: expected a JSON file (gzipped if it ends in .gz), could not read it ({exc})") from exc


def write_checksums(directory: Path, names: Iterable[str]) -> dict[str, str]:
    """Write `checksums.json` ({file: sha256}) for the named files of `directory`; return the mapping."""
    sums = {n: sha256_file(directory / n) for n in sorted(names)}
    (directory / CHECKSUMS).write_text(json.dumps(sums, indent=1))
    return sums


def verify_checksums(directory: Path, expected: Mapping[str, str] | None = None) -> None:
    """Raise ValueError naming the first file whose sha256 differs from `checksums.json` (or `expected`).

    A directory without a manifest passes here (there is nothing to compare): the loaders that must refuse
    unverified files check for the manifest themselves (`compact_agent.policy.saving.load_model`).
    """
    if expected is None:
        f = directory / CHECKSUMS
        if not f.is_file():
            return
        try:
            expected = json.loads(f.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{f}: not valid JSON ({exc})") from exc
        if not isinstance(expected, dict):
            raise ValueError(f"{f}: expected an object {{file: sha256}}")
    for name, digest in expected.items():
        p = directory / name
        if not p.is_file():
            raise ValueError(f"{p}: listed in the checksums but missing")
        got = sha256_file(p)
        if got != digest:
            raise ValueError(f"{p}: sha256 {got[:16]}... does not match the recorded {str(digest)[:16]}... "
                             "(the file was changed or corrupted after it was written)")


def plain(value: Any, key: str = "value") -> Any:
    """A plain-JSON copy of `value`: numpy/torch scalars become numbers, arrays and tensors lists, paths
    strings, mappings dicts with string keys, tuples lists; anything else is a ValueError naming `key`.

    The package's one JSON sanitiser (episode infos, training metadata, metrics records). Floats are kept as
    they are, NaN included: writers that must not emit NaN say so themselves.
    """
    if value is None or isinstance(value, (bool, str, int, float)):
        return value
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): plain(v, f"{key}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v, key) for v in value]
    tolist = getattr(value, "tolist", None)  # numpy scalars and arrays, torch tensors (without importing torch)
    if callable(tolist) and hasattr(value, "dtype"):
        return plain(tolist(), key)
    raise ValueError(f"{key}={value!r}: expected a JSON-representable value, got {type(value).__name__}")
