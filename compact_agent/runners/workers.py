"""The one worker pool: seeded tasks over spawned processes (or Ray tasks), surviving a dead worker.

Episodes are seeded, so a task that was running on a worker that died (SIGKILL, out of memory) can run again
on a fresh worker and give the same result: `run_tasks` restarts the pool and resubmits exactly the tasks
that have no result yet, at most `restarts` times, then stops with a one-line error naming what died. Each
worker runs torch with one intra-op thread (set before torch starts its thread pool), so N workers never
oversubscribe N cores.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from typing import Any


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with `n` torch intra-op threads, then restore the previous count."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


WORKER_THREADS_ENV = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class WorkerDied(RuntimeError):
    """A worker process died more often than the pool may restart."""


def _prepare_worker(init: Callable[..., None] | None, initargs: Sequence[Any]) -> None:
    """A worker's start, on either backend: one torch thread, then the job's own init."""
    for name in WORKER_THREADS_ENV:
        os.environ[name] = "1"
    import torch  # set before any torch op of this process starts the intra-op pool

    torch.set_num_threads(1)
    if init is not None:
        init(*initargs)


def _init_worker(init: Callable[..., None] | None, initargs: Sequence[Any]) -> None:
    # A SIGKILLed parent cannot stop its workers; without this they would wait forever on its queue.
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()
    _prepare_worker(init, initargs)


def _exit_with_parent(parent: int, period: float = 0.5) -> None:
    while os.getppid() == parent:
        time.sleep(period)
    os._exit(1)


def run_tasks(fn: Callable[[Any], Any], tasks: Iterable[Any], workers: int,
              init: Callable[..., None] | None = None, initargs: Sequence[Any] = (),
              restarts: int = 2, what: str = "worker", backend: str = "local",
              address: str | None = None) -> Iterator[tuple[Any, Any]]:
    """Yield (task, fn(task)) as tasks finish, over `workers` spawned processes (any order).

    `fn`, `init` and the tasks must be picklable (module-level functions). A worker that dies costs the
    tasks it held, which run again on a new pool; after `restarts` such deaths `WorkerDied` is raised. An
    exception raised by `fn` itself is not retried: it propagates (remaining tasks are cancelled).
    `backend="ray"` runs the same tasks as Ray tasks (`compact_agent.runners.ray_backend`), on the Ray at `address`
    or a local one with `workers` CPUs.
    """
    from compact_agent.runners.ray_backend import check_backend, run_tasks_ray

    check_backend(backend, address)
    if backend == "ray":
        yield from run_tasks_ray(fn, tasks, workers, _prepare_worker, (init, tuple(initargs)), restarts, what, address,
                                 died=WorkerDied)
        return
    items = list(tasks)
    todo = list(range(len(items)))  # indices: equal tasks stay distinct
    died = 0
    ctx = mp.get_context("spawn")  # fork would copy the parent's torch threads in a broken state
    while todo:
        pending: dict[Future, Any] = {}
        pool = ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, initargs=(init, tuple(initargs)))
        broken = False
        try:
            pending = {pool.submit(fn, items[i]): i for i in todo}
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    try:
                        result = fut.result()
                    except BrokenProcessPool:
                        broken = True  # not finished: runs again on the next pool
                        continue
                    todo.remove(i)
                    yield items[i], result
                if broken:
                    break
        except BaseException:
            for fut in pending:
                fut.cancel()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=not broken, cancel_futures=True)
        if broken:
            died += 1
            if died > restarts:
                raise WorkerDied(f"a {what} process died {died} times (killed or out of memory); "
                                 f"{len(todo)} task(s) unfinished")
