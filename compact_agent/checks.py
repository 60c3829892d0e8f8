"""Argument checks shared by the public entry points (one message format for every bad count or seed)."""

from __future__ import annotations

from typing import Any


def require_int(name: str, value: Any, minimum: int) -> int:
    """Return `value` if it is an int (not a bool) >= `minimum`; else raise ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}={value!r}: expected an int >= {minimum}")
    return value


DEVICES = ("cpu", "cuda", "auto")


def resolve_device(name: str) -> Any:
    """`cpu`, `cuda` (an error naming the problem when CUDA is unavailable) or `auto` -> a torch.device."""
    import torch

    if name not in DEVICES:
        raise ValueError(f"--device {name!r}: expected one of {list(DEVICES)}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        build = f"CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"--device cuda: CUDA is not available (torch {torch.__version__}, {build}); "
                         "use --device cpu or --device auto")
    return torch.device(name)


def set_torch_threads(threads: int | None) -> None:
    """Set torch's intra-op threads for the process (None: leave them); the loaders' default 1 is the fast path
    for one decision at a time (a few ms a step instead of hundreds with torch's default on a shared machine)."""
    check_threads(threads)
    if threads is not None:
        import torch

        torch.set_num_threads(threads)


def check_threads(threads: int | None) -> None:
    """A torch thread count must be an int >= 1 (or None: leave torch's setting)."""
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads={threads!r}: expected an int >= 1, or None to leave torch's setting")
