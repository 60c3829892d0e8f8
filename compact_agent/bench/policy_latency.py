"""Per-decision cost of trained policies (`compact-agent bench efficiency --policies`): latency of each acting
path at batch 1 and 32 in alternated rounds in one process, aten ops per decision, the allocator peak of a
decision and the RSS of a fresh process, on recorded observations of the policy's scenario."""

from __future__ import annotations

import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from compact_agent.bench.measure import alloc_peak_mb, peak_rss_kb

if TYPE_CHECKING:  # typing only: this module imports torch lazily
    from collections.abc import Callable

    from compact_agent.model.backbone import CompactVA

PATHS = ("reference", "fast", "fast-trace")  # CompactVA.steps; StreamingDecider eager; StreamingDecider traced
COMPILE_PATH = "fast-compile"  # StreamingDecider with torch.compile (opt-in: --compile; minutes to compile)
POLICY_BATCHES = (1, 32)


def resolve_named_model(name: str, env_id: str | None = None) -> tuple[Any, str]:
    """(CompactVA, env id) for `pretrained:NAME` or `checkpoint:PATH` (then `env_id` names the scenario)."""
    from compact_agent.policy.saving import load_model

    if name.startswith("pretrained:"):
        from compact_agent.pretrained import index, pretrained_dir

        short = name[len("pretrained:"):]
        directory = pretrained_dir(short)  # ValueError listing the names
        return load_model(str(directory)), index()[short]["env"]
    if name.startswith("checkpoint:"):
        if env_id is None:
            raise ValueError(f"policy {name!r}: a checkpoint needs --env (the scenario whose observations it reads)")
        return load_model(name[len("checkpoint:"):]), env_id
    raise ValueError(f"policy {name!r}: expected 'pretrained:NAME' or 'checkpoint:PATH'")


def record_observations(env_id: str, n: int, seed: int = 0) -> list[dict[str, Any]]:
    """`n` observations of expert episodes of `env_id` (seeds seed, seed+1, ...), the decisions replayed."""
    import gymnasium as gym
    import memdrive

    env = gym.make(env_id)
    out: list[dict[str, Any]] = []
    try:
        s = seed
        while len(out) < n:
            obs, _ = env.reset(seed=s)
            expert = memdrive.make_policy("expert", env)
            expert.reset()
            done = False
            while not done and len(out) < n:
                out.append(obs)
                obs, _, term, trunc, _ = env.step(expert.act(obs))
                done = term or trunc
            s += 1
    finally:
        env.close()
    return out


def _stepper(model: CompactVA, path: str, batch: int) -> Any:
    from compact_agent.policy.stepper import BatchStepper, Stepper

    if path not in (*PATHS, COMPILE_PATH):
        raise ValueError(f"path={path!r}: expected one of {(*PATHS, COMPILE_PATH)}")
    kw = {"fast": path != "reference", "trace": path == "fast-trace", "compile": path == COMPILE_PATH}
    return Stepper(model, **kw) if batch == 1 else BatchStepper(model, batch, **kw)


class Feed:
    """A stepper and the recorded observations it decides on (row i of a batch reads a shifted stream)."""

    def __init__(self, model: CompactVA, path: str, batch: int, obs: list[dict[str, Any]]) -> None:
        self.stepper = _stepper(model, path, batch)
        self.batch, self.obs, self.t = batch, obs, 0
        self.slots = list(range(batch))
        for _ in range(model.cfg.span + 2):  # a full memory before anything is measured
            self.decide()

    def decide(self) -> Any:
        """One decision (batch 1: Stepper.logits; batch N: BatchStepper.logits over every slot)."""
        n, t = len(self.obs), self.t
        self.t += 1
        if self.batch == 1:
            return self.stepper.logits(self.obs[t % n])
        return self.stepper.logits(self.slots, [self.obs[(t + 13 * i) % n] for i in range(self.batch)])


def count_aten_ops(fn: Callable[[], object], calls: int = 10) -> float:
    """aten ops dispatched per call of `fn` (a TorchDispatchMode counter over `calls` calls)."""
    from torch.utils._python_dispatch import TorchDispatchMode

    class _Count(TorchDispatchMode):
        n = 0

        def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
            _Count.n += 1
            return func(*args, **(kwargs or {}))

    with _Count():
        for _ in range(calls):
            fn()
    return _Count.n / calls


def policy_rss_worker(name: str, env_id: str | None, path: str, batch: int, decisions: int, threads: int) -> dict[str, Any]:
    """In a fresh process: RSS high-water mark after `decisions` decisions of one policy (recorded obs)."""
    import torch

    torch.set_num_threads(threads)
    model, env = resolve_named_model(name, env_id)
    obs = record_observations(env, 64)
    rss_before_kb = peak_rss_kb()
    feed = Feed(model, path, batch, obs)
    for _ in range(decisions):
        feed.decide()
    peak_kb = peak_rss_kb()
    return {"policy": name, "path": path, "batch": batch, "peak_rss_mb": peak_kb / 1024,
            "rss_before_mb": rss_before_kb / 1024}


def _run_policy_rss(name: str, env_id: str | None, path: str, batch: int, decisions: int, threads: int,
                    timeout: float) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        cmd = [sys.executable, "-m", "compact_agent.bench.efficiency", "--worker-policy", name,
               "--worker-path", path, "--worker-batch", str(batch), "--worker-out", str(out),
               "--reps", str(decisions), "--threads", str(threads)]
        if env_id:
            cmd += ["--env", env_id]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"{name} {path} batch {batch}: worker failed (exit {proc.returncode}):\n"
                               f"{proc.stderr[-2000:]}")
        return json.loads(out.read_text())


def bench_policies(names: list[str], env_id: str | None, rounds: int, decisions: int, thread_counts: list[int],
                   timeout: float, rss: bool = True, paths: tuple[str, ...] = PATHS) -> dict[str, Any]:
    """Per-decision latency (alternated rounds, one process), aten ops, allocator peak and fresh-process RSS."""
    import torch

    models, envs, obs_by_env = {}, {}, {}
    for name in names:
        models[name], envs[name] = resolve_named_model(name, env_id)
        if envs[name] not in obs_by_env:
            obs_by_env[envs[name]] = record_observations(envs[name], 120)
    rows: list[dict[str, Any]] = []
    old_threads = torch.get_num_threads()
    try:
        for threads in thread_counts:
            torch.set_num_threads(threads)
            feeds = {(n, p, b): Feed(models[n], p, b, obs_by_env[envs[n]])
                     for n in names for p in paths for b in POLICY_BATCHES}
            per_round: dict[tuple[str, str, int], list[float]] = {k: [] for k in feeds}
            for _ in range(rounds):
                for key, feed in feeds.items():  # alternated: every configuration once per round
                    t0 = time.perf_counter()
                    for _ in range(decisions):
                        feed.decide()
                    per_round[key].append((time.perf_counter() - t0) / decisions)
            for (n, p, b), times in per_round.items():
                row = {"policy": n, "env": envs[n], "variant": models[n].cfg.variant, "path": p, "batch": b,
                       "threads": threads, "memory_tokens": models[n].cfg.memory_tokens(),
                       "decision_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times),
                       "max_ms": 1e3 * max(times), "per_env_ms": 1e3 * statistics.median(times) / b,
                       "rounds": rounds, "decisions_per_round": decisions}
                if threads == thread_counts[0]:
                    feed = feeds[(n, p, b)]
                    if p == COMPILE_PATH:
                        # A compiled graph runs fused kernels, not aten ops, and dynamo refuses to run under a
                        # dispatch mode; it also runs under no_grad (its own mode), not inference_mode.
                        row["alloc_peak_mb"] = alloc_peak_mb(feed.decide)
                    else:
                        with torch.inference_mode():
                            row["alloc_peak_mb"] = alloc_peak_mb(feed.decide)
                        if b == 1:
                            row["aten_ops"] = count_aten_ops(feed.decide)
                rows.append(row)
    finally:
        torch.set_num_threads(old_threads)
    rss_rows = []
    if rss:
        for n in names:
            for b in POLICY_BATCHES:
                rss_rows.append(_run_policy_rss(n, env_id, "fast", b, 20, thread_counts[0], timeout))
    return {"rows": rows, "rss": rss_rows, "summary": summarise_policies(rows, rss_rows)}


def summarise_policies(rows: list[dict[str, Any]], rss_rows: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Dense / other ratios per scenario: latency per decision (path, batch, threads), allocator peak, RSS.

    Policies pair by scenario, whatever their env version (`-v0` and `-v1` differ in the reward only, so a
    `-v1` compact policy and a `-v0` dense one read the same observations)."""
    out: dict[str, Any] = {}
    by = {(r["policy"], r["path"], r["batch"], r["threads"]): r for r in rows}
    policies = {r["policy"]: (re.sub(r"-v\d+$", "", r["env"]), r["variant"]) for r in rows}
    dense = [p for p, (_, v) in policies.items() if v == "dense"]
    for d in dense:
        for p, (env, v) in policies.items():
            if v == "dense" or env != policies[d][0]:
                continue
            pair: dict[str, Any] = {"dense": d, "other": p, "env": env}
            for (pol, path, b, th), r in by.items():
                if pol != d or (p, path, b, th) not in by:
                    continue
                o = by[(p, path, b, th)]
                pair[f"latency_{path}_b{b}_t{th}"] = r["decision_ms"] / o["decision_ms"]
                if "alloc_peak_mb" in r and o.get("alloc_peak_mb"):
                    pair[f"alloc_peak_{path}_b{b}"] = r["alloc_peak_mb"] / o["alloc_peak_mb"]
            rss = {(x["policy"], x["batch"]): x["peak_rss_mb"] for x in rss_rows or []}
            for b in POLICY_BATCHES:
                if (d, b) in rss and (p, b) in rss:
                    pair[f"peak_rss_fast_b{b}"] = rss[(d, b)] / rss[(p, b)]
            out[f"{d}_vs_{p}"] = pair
    return out


def print_policy_table(res: dict[str, Any]) -> None:
    """One line per (policy, path, batch, threads): tokens, ms per decision and per env, ops, peaks."""
    print(f"{'policy':<26}{'path':<12}{'batch':>6}{'thr':>4}{'tokens':>7}{'ms/decision':>13}{'ms/env':>9}"
          f"{'ops':>6}{'alloc MB':>10}")
    for r in res["rows"]:
        ops = f"{r['aten_ops']:.0f}" if "aten_ops" in r else ""
        alloc = f"{r['alloc_peak_mb']:.2f}" if "alloc_peak_mb" in r else ""
        print(f"{r['policy']:<26}{r['path']:<12}{r['batch']:>6}{r['threads']:>4}{r['memory_tokens']:>7}"
              f"{r['decision_ms']:>13.3f}{r['per_env_ms']:>9.3f}{ops:>6}{alloc:>10}")
    for r in res["rss"]:
        print(f"peak RSS (fresh process, fast path) {r['policy']} batch {r['batch']}: {r['peak_rss_mb']:.0f} MB")
    for key, pair in res["summary"].items():
        parts = ", ".join(f"{k} x{v:.2f}" for k, v in pair.items() if isinstance(v, float))
        print(f"{key}: {parts}")
