"""Measurements the benchmarks share: RSS high-water mark, allocator peak of one call, the load average."""

from __future__ import annotations

import os
import resource
from collections.abc import Callable
from pathlib import Path


def peak_rss_kb() -> int:
    """This process's RSS high-water mark in KiB: VmHWM on Linux (reset by exec), else ru_maxrss.

    `ru_maxrss` survives fork + exec, so a fresh worker would report its parent's peak if that is higher;
    VmHWM belongs to the new address space.
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1])
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def alloc_peak_mb(fn: Callable[[], object]) -> float:
    """Peak of the bytes allocated and still live during one call of `fn`, from torch.profiler's memory
    timeline (CPU allocator events): tensors that existed before the call (weights, the stored state) are
    not counted, only what the decision itself allocates."""
    from torch.profiler import ProfilerActivity, profile
    from torch.profiler._memory_profiler import Action

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True, record_shapes=True,
                 with_stack=True) as prof:
        fn()
    live = peak = 0
    for _, action, _, size in prof._memory_profile().timeline:
        if action == Action.CREATE:
            live += size
        elif action == Action.DESTROY:
            live -= size
        peak = max(peak, live)
    return peak / 2**20


def load_average() -> dict[str, float]:
    """The 1/5/15-minute load averages and the load per core (1 min), to judge whether timings are fair."""
    one, five, fifteen = os.getloadavg()
    cores = os.cpu_count() or 1
    return {"load1": one, "load5": five, "load15": fifteen, "cores": cores, "load1_per_core": one / cores}


def machine_loaded(load_start: dict[str, float], load_end: dict[str, float], max_load: float) -> bool:
    """Whether a timing run's machine was loaded: the 1-min load per core above `max_load` at the start, or at
    the end beyond the one runnable thread per core that the run's own last rounds account for."""
    # Without that allowance an idle machine would always be flagged at the end.
    return load_start["load1_per_core"] > max_load or load_end["load1_per_core"] - 1.0 > max_load
