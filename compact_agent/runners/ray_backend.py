"""The Ray backend of `workers.run_tasks`: the same picklable tasks as Ray tasks, on a local Ray or a cluster.

Ray is optional (the `ray` extra) and imported only here and by the PPO collector (`train/ppo.py`). A task
runs `init(*initargs)` once per worker process and job (`workers.run_tasks` passes the same worker set-up the
local pool runs: one torch thread, then the job's init), then `fn(task)`,
so every caller of `run_tasks` (eval, collect, bench suite, the ladder) gets the same results on both backends.
"""

from __future__ import annotations

import hashlib
import pickle
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import argparse

BACKENDS: tuple[str, ...] = ("local", "ray")
_LAST_JOB: dict[str, str] = {}  # per worker process: the job whose init ran last


class MissingExtraError(ImportError):
    """An optional dependency that the requested feature needs is not installed."""


def check_backend(backend: str, address: str | None = None) -> None:
    """Refuse an unknown backend, or an address without the Ray backend, naming the value."""
    if backend not in BACKENDS:
        raise ValueError(f"--backend {backend!r}: expected one of {list(BACKENDS)}")
    if address is not None and backend != "ray":
        raise ValueError(f"--address {address!r} is for --backend ray (got --backend {backend!r})")
    if backend == "ray":
        require_ray()


def require_ray() -> Any:
    """Import ray, or fail in one line naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise MissingExtraError("--backend ray needs Ray, which is not installed: pip install 'compact-agent[ray]'") from None
    return ray


@contextmanager
def ray_session(address: str | None, num_cpus: int) -> Iterator[Any]:
    """Use the Ray already initialised in this process, else connect to `address` (a cluster) or start a
    local Ray with `num_cpus` CPUs; shut down only what this call started."""
    ray = require_ray()
    if ray.is_initialized():
        yield ray
        return
    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
    if address:
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=num_cpus, **kwargs)
    try:
        yield ray
    finally:
        ray.shutdown()


def _call(fn: Callable[[Any], Any], init: Callable[..., None] | None, initargs: Sequence[Any], job: str,
          task: Any) -> Any:
    if _LAST_JOB.get("job") != job:  # Ray reuses worker processes across jobs: re-run this job's init
        if init is not None:
            init(*initargs)
        _LAST_JOB["job"] = job
    return fn(task)


def run_tasks_ray(fn: Callable[[Any], Any], tasks: Iterable[Any], workers: int,
                  init: Callable[..., None] | None = None, initargs: Sequence[Any] = (),
                  restarts: int = 2, what: str = "worker", address: str | None = None,
                  died: type[Exception] = RuntimeError) -> Iterator[tuple[Any, Any]]:
    """Yield (task, fn(task)) as Ray tasks finish, at most `workers` in flight (any order).

    A task whose worker process dies (killed, out of memory, node lost) is retried by Ray up to `restarts`
    times, then `died` (the caller's `WorkerDied`) is raised; an exception raised by `fn` itself propagates as
    its own type.
    """
    items = list(tasks)
    job = hashlib.sha256(pickle.dumps((fn, init, tuple(initargs)))).hexdigest()
    with ray_session(address, workers) as ray:
        remote = ray.remote(num_cpus=1, max_retries=restarts, retry_exceptions=False)(_call)
        fn_ref, init_ref, args_ref = ray.put(fn), ray.put(init), ray.put(tuple(initargs))
        inflight: dict[Any, int] = {}
        nxt = 0
        try:
            while nxt < len(items) or inflight:
                while nxt < len(items) and len(inflight) < workers:
                    inflight[remote.remote(fn_ref, init_ref, args_ref, job, items[nxt])] = nxt
                    nxt += 1
                done, _ = ray.wait(list(inflight), num_returns=1)
                for ref in done:
                    i = inflight.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:  # fn raised: its own error, not Ray's wrapper
                        cause = getattr(exc, "cause", None)
                        raise (cause if isinstance(cause, BaseException) else exc) from None
                    except ray.exceptions.RayError as exc:
                        raise died(f"a {what} task failed {restarts + 1} times on Ray "
                                         f"({type(exc).__name__}: killed, out of memory or node lost)") from None
                    yield items[i], result
        finally:
            for ref in inflight:
                ray.cancel(ref, force=True)


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """`--backend {local,ray}` and `--address ADDR` on a command that runs worker tasks."""
    parser.add_argument("--backend", default="local", choices=list(BACKENDS),
                        help="where worker tasks run: local processes (default) or Ray tasks (the ray extra)")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="--backend ray: the Ray cluster to join (e.g. auto, or HEAD_IP:6379); "
                             "default: start a local Ray with --workers CPUs")
