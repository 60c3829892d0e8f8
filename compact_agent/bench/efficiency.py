"""`compact-agent bench efficiency`: per-decision latency and peak memory, dense context vs compressed memory.

Two modes. Without `--policies`: the paper configuration, untrained (below). With `--policies pretrained:A
pretrained:B ...`: the given trained policies on recorded observations of their scenarios, each through the
reference path (`CompactVA.steps`) and the fast streaming path (`compact_agent.policy.streaming`, eager and traced),
at batch 1 and 32, in alternated rounds in one process, at one thread and at all cores; plus aten ops per
decision, the allocator peak of a decision and the RSS of a fresh process; dense / other ratios per scenario.
Both modes record the load average at the start and the end and refuse to write `--json` from a loaded
machine unless `--allow-loaded` (the file then says so).

Every configuration is the same `CompactVA` network (same backbone size, dtype and attention kernel:
`scaled_dot_product_attention(is_causal=True)` with no materialised mask); only the memory layout changes.
A decision is one step: tokenize the new frame, update the memory, one backbone pass over
[memory, ego-history, intent] that yields the action logits (the first acceleration token).

- `dense`: 20 raw frames (6,400 tokens at the paper configuration); raw frame tokens are carried in the state,
  so dense pays only for its backbone pass, the most favourable setting for the baseline.
- `short`: the paper's short baseline, 9 raw frames (2 s).
- `compact-scratch`: all 20 frames compressed again (`steps(..., last_only=True)`), then one backbone pass
  over the 1,424 memory tokens.
- `compact-stream`: the state carried; only the new frame goes through the Q-formers.

Peak memory: each configuration runs in a fresh subprocess; its RSS high-water mark (`peak_rss_kb`: VmHWM on
Linux, which unlike `ru_maxrss` does not carry the parent's peak across fork + exec) is read after the timed
decisions, and the RSS just before the
first decision (model, weights and inputs built) is reported too, so the activation peak is the difference.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from compact_agent.bench.measure import alloc_peak_mb, load_average, machine_loaded, peak_rss_kb
from compact_agent.bench.policy_latency import (
    COMPILE_PATH,
    PATHS,
    POLICY_BATCHES,
    bench_policies,
    policy_rss_worker,
    print_policy_table,
)
from compact_agent.io import write_json

if TYPE_CHECKING:  # typing only: this module imports torch lazily
    from compact_agent.model.config import CompactVAConfig

PAPER = {"latency_ratio": 3.3, "memory_ratio": 2.7, "dense_ms": 1253.0, "compact_ms": 377.0,
         "dense_gb": 10.51, "compact_gb": 3.95, "device": "A100"}
MODES = ("dense", "short", "compact-scratch", "compact-stream")


@dataclass(frozen=True)
class BenchCase:
    """One measured configuration: a mode and the history length in frames."""

    mode: str
    history: int = 20

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode={self.mode!r}: expected one of {MODES}")
        if self.history < 20:
            raise ValueError(f"history={self.history}: expected >= 20 (the paper's T)")

    @property
    def name(self) -> str:
        """Row label, e.g. `compact-stream@40`."""
        return f"{self.mode}@{self.history}"


def case_config(case: BenchCase, d_model: int = 256, n_layers: int = 4, n_heads: int = 8) -> Any:
    """The paper configuration for a case; extra frames beyond 20 join the most compressed level."""
    from compact_agent.model.config import CompactVAConfig

    extra = case.history - 20
    levels = ((4, 160), (5, 10), (11 + extra, 2))
    variant = {"dense": "dense", "short": "short"}.get(case.mode, "compact")
    return CompactVAConfig.paper(variant=variant, history=case.history, levels=levels,
                                 d_model=d_model, n_layers=n_layers, n_heads=n_heads)


def _random_obs(cfg: CompactVAConfig, length: int, seed: int = 0) -> dict[str, Any]:
    import torch

    g = torch.Generator().manual_seed(seed)
    objects = torch.rand(1, length, cfg.n_objects, cfg.object_dim, generator=g)
    objects[..., 0] = 1.0  # every object row present: the tokenizer's full path
    return {"ego": torch.randn(1, length, cfg.ego_dim, generator=g), "objects": objects,
            "grid": torch.rand(1, length, *cfg.grid_shape, generator=g)}


def _worker(case: BenchCase, reps: int, warmup: int, threads: int, d_model: int, n_layers: int,
            n_heads: int, device: str = "cpu") -> dict[str, Any]:
    """Time `reps` decisions of one case in this process; read its RSS high-water mark and allocator peak."""
    import torch

    from compact_agent.model.backbone import CompactVA

    torch.set_num_threads(threads)
    torch.manual_seed(0)
    dev = torch.device(device)
    cfg = case_config(case, d_model, n_layers, n_heads)
    model = CompactVA(cfg).eval().to(dev)
    length = cfg.span
    obs = {k: v.to(dev) for k, v in _random_obs(cfg, length).items()}
    last = {k: v[:, -1:] for k, v in obs.items()}
    is_init = torch.zeros(1, 1, dtype=torch.bool, device=dev)
    if case.mode == "compact-scratch":
        # All frames of the window compressed again in one batched pass; the backbone runs once (last step).
        empty = {k: v.unsqueeze(1).expand(1, length, *v.shape[1:]) for k, v in model.initial_state(1).items()}
        no_init = torch.zeros(1, length, dtype=torch.bool, device=dev)

        def decide() -> Any:
            return model.steps(obs, empty, no_init, last_only=True)["accel_logits"]
    else:
        # A full memory carried in the state: the streaming step (raw variants carry raw frame tokens).
        state = {k: v.unsqueeze(1) for k, v in model.initial_state(1).items()}
        state["mem_step"] += length

        def decide() -> Any:
            return model.steps(last, state, is_init)["accel_logits"]
    rss_before_kb = peak_rss_kb()
    times = []
    cuda = dev.type == "cuda"
    with torch.inference_mode():
        for i in range(warmup + reps):
            if cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            logits = decide()
            if cuda:
                torch.cuda.synchronize()  # kernels are asynchronous: time them to completion
            dt = time.perf_counter() - t0
            if i >= warmup:
                times.append(dt)
        if cuda:
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            decide()
            torch.cuda.synchronize()
            alloc_peak = (torch.cuda.max_memory_allocated() - base) / 2**20
        else:
            alloc_peak = alloc_peak_mb(decide)
    if not torch.isfinite(logits).all():
        raise RuntimeError(f"{case.name}: non-finite logits")
    peak_kb = peak_rss_kb()
    return {"case": case.name, "mode": case.mode, "history": case.history,
            "memory_tokens": cfg.memory_tokens(), "median_ms": 1e3 * statistics.median(times),
            "min_ms": 1e3 * min(times), "max_ms": 1e3 * max(times), "reps": reps,
            "peak_rss_mb": peak_kb / 1024, "rss_before_mb": rss_before_kb / 1024,
            "activation_peak_mb": (peak_kb - rss_before_kb) / 1024, "alloc_peak_mb": alloc_peak,
            "device": str(dev),
            "params": sum(p.numel() for p in model.parameters())}


def _run_case(case: BenchCase, reps: int, warmup: int, threads: int, d_model: int, n_layers: int,
              n_heads: int, timeout: float, device: str = "cpu") -> dict[str, Any]:
    """Run one case in a fresh interpreter so its memory high-water mark is its own."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "result.json"
        cmd = [sys.executable, "-m", "compact_agent.bench.efficiency", "--worker", case.mode,
               "--worker-history", str(case.history), "--worker-out", str(out), "--reps", str(reps),
               "--warmup", str(warmup), "--threads", str(threads), "--d-model", str(d_model),
               "--n-layers", str(n_layers), "--n-heads", str(n_heads), "--device", device]
        env = dict(os.environ, OMP_NUM_THREADS=str(threads))
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
        if proc.returncode != 0:
            raise RuntimeError(f"{case.name}: worker failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
        return json.loads(out.read_text())


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Ratios against dense@20 and the growth of streaming latency with history, from one run's rows."""
    by = {r["case"]: r for r in rows}
    out: dict[str, Any] = {}
    dense = by.get("dense@20")
    if dense:
        for name, r in by.items():
            if r["history"] == 20 and name != "dense@20":
                out[f"latency_ratio_dense_vs_{r['mode']}"] = dense["median_ms"] / r["median_ms"]
                out[f"peak_rss_ratio_dense_vs_{r['mode']}"] = dense["peak_rss_mb"] / r["peak_rss_mb"]
                if r.get("alloc_peak_mb"):
                    out[f"alloc_peak_ratio_dense_vs_{r['mode']}"] = dense["alloc_peak_mb"] / r["alloc_peak_mb"]
                if r["activation_peak_mb"] > 0:
                    out[f"activation_ratio_dense_vs_{r['mode']}"] = (
                        dense["activation_peak_mb"] / r["activation_peak_mb"])
    for mode in ("dense", "compact-stream"):
        hs = sorted(r["history"] for r in rows if r["mode"] == mode)
        if len(hs) > 1:
            out[f"latency_growth_{mode}_{hs[0]}_to_{hs[-1]}"] = (
                by[f"{mode}@{hs[-1]}"]["median_ms"] / by[f"{mode}@{hs[0]}"]["median_ms"])
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of `compact-agent bench efficiency`."""
    parser.add_argument("--json", type=Path, default=None, help="write the results JSON here")
    parser.add_argument("--policies", nargs="+", default=None, metavar="NAME",
                        help="measure these policies (pretrained:NAME or checkpoint:PATH) on recorded observations "
                             "of their scenario instead of the paper configuration: reference vs fast streaming "
                             "path, batch 1 and 32, dense / other ratios per scenario")
    parser.add_argument("--env", default=None, help="scenario of checkpoint: policies (pretrained: ones know theirs)")
    parser.add_argument("--rounds", type=int, default=7,
                        help="--policies: alternated rounds (every configuration once per round; median reported)")
    parser.add_argument("--decisions", type=int, default=20, help="--policies: timed decisions per round")
    parser.add_argument("--policy-threads", type=int, nargs="+", default=None,
                        help="--policies: torch thread counts to time (default: 1 and all cores)")
    parser.add_argument("--no-rss", action="store_true", help="--policies: skip the fresh-process RSS runs")
    parser.add_argument("--compile", action="store_true",
                        help="--policies: also time the torch.compile'd fast path (compiles per policy and batch "
                             "size: minutes on a small CPU)")
    parser.add_argument("--max-load", type=float, default=0.5,
                        help="1-minute load average per core above which the machine counts as loaded (at the "
                             "start, or at the end beyond the run's own one thread per core); a loaded run's "
                             "--json is refused unless --allow-loaded")
    parser.add_argument("--allow-loaded", action="store_true",
                        help="write --json even from a loaded machine (the file then says loaded: true)")
    parser.add_argument("--reps", type=int, default=20, help="timed decisions per case (median reported)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed decisions first")
    parser.add_argument("--long-reps", type=int, default=5,
                        help="timed decisions for the 40/80-frame dense cases (each takes seconds on a CPU)")
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--histories", type=int, nargs="+", default=[20, 40, 80],
                        help="history lengths (frames) for the growth table")
    parser.add_argument("--d-model", type=int, default=256)
    parser.add_argument("--n-layers", type=int, default=4)
    parser.add_argument("--n-heads", type=int, default=8)
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per case")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"], help="where the model runs")
    parser.add_argument("--worker", choices=MODES, help=argparse.SUPPRESS)
    parser.add_argument("--worker-history", type=int, default=20, help=argparse.SUPPRESS)
    parser.add_argument("--worker-out", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--worker-policy", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--worker-path", default="fast", choices=(*PATHS, COMPILE_PATH), help=argparse.SUPPRESS)
    parser.add_argument("--worker-batch", type=int, default=1, help=argparse.SUPPRESS)


def _write_checked(args: argparse.Namespace, payload: dict[str, Any], load_start: dict[str, float]) -> int:
    """Record the load at the end; write --json unless the machine was loaded (then only with --allow-loaded)."""
    load_end = load_average()
    loaded = machine_loaded(load_start, load_end, args.max_load)
    payload["load"] = {"start": load_start, "end": load_end, "max_load_per_core": args.max_load, "loaded": loaded}
    print(f"load average (1 min) at start {load_start['load1']:.2f}, at end {load_end['load1']:.2f} on "
          f"{load_end['cores']} cores" + (" -- LOADED: timings are not fair" if loaded else ""))
    if not args.json:
        return 0
    if loaded and not args.allow_loaded:
        print(f"refusing to write {args.json}: the machine was loaded (1-min load per core above "
              f"--max-load={args.max_load}); rerun on an idle machine or pass --allow-loaded", file=sys.stderr)
        return 2
    write_json(args.json, payload)
    return 0


def _run_policies(args: argparse.Namespace) -> int:
    import torch

    load_start = load_average()
    threads = args.policy_threads or sorted({1, os.cpu_count() or 1})
    if any(t < 1 for t in threads):
        raise ValueError(f"--policy-threads={threads}: expected counts >= 1")
    paths = (*PATHS, COMPILE_PATH) if args.compile else PATHS
    res = bench_policies(args.policies, args.env, args.rounds, args.decisions, threads, args.timeout,
                         rss=not args.no_rss, paths=paths)
    print_policy_table(res)
    res["setup"] = {"policies": args.policies, "rounds": args.rounds, "decisions_per_round": args.decisions,
                    "threads": threads, "batches": list(POLICY_BATCHES), "paths": list(paths),
                    "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
                    "observations": "120 recorded expert-episode observations per scenario; batch row i reads "
                                    "the stream shifted by 13 i",
                    "latency": "median over rounds of the mean time per decision (Stepper.logits at batch 1, "
                               "BatchStepper.logits over 32 slots), memory full, numpy observation checks included",
                    "alloc_peak": "live bytes allocated during one decision (torch.profiler memory timeline)",
                    "aten_ops": "aten ops per decision at batch 1 (TorchDispatchMode counter, 10 decisions)",
                    "peak_rss": "RSS high-water mark (VmHWM) of a fresh process after 20 decisions of the fast "
                                "path (its 120 observations recorded first)"}
    return _write_checked(args, res, load_start)


def run(args: argparse.Namespace) -> int:
    """Run every case (one subprocess each), print the table and the ratios, write the JSON."""
    for name in ("reps", "long_reps", "threads", "rounds", "decisions"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')}={getattr(args, name)}: expected >= 1")
    if args.warmup < 0:
        raise ValueError(f"--warmup={args.warmup}: expected >= 0")
    from compact_agent.checks import resolve_device

    device = str(resolve_device(args.device))
    if args.worker_policy:
        write_json(args.worker_out, policy_rss_worker(args.worker_policy, args.env, args.worker_path,
                                                               args.worker_batch, args.reps, args.threads))
        return 0
    if args.policies:
        return _run_policies(args)
    if args.worker:
        res = _worker(BenchCase(args.worker, args.worker_history), args.reps, args.warmup, args.threads,
                      args.d_model, args.n_layers, args.n_heads, device)
        write_json(args.worker_out, res)
        return 0
    load_start = load_average()
    cases = [BenchCase(m) for m in MODES]
    cases += [BenchCase(m, h) for h in args.histories if h != 20 for m in ("dense", "compact-stream")]
    rows = []
    from tqdm import tqdm

    for case in tqdm(cases, desc="bench efficiency", unit="case"):
        reps = args.long_reps if (case.history > 20 and case.mode == "dense") else args.reps
        rows.append(_run_case(case, reps, args.warmup, args.threads, args.d_model, args.n_layers,
                              args.n_heads, args.timeout, device))
    summary = summarise(rows)
    print(f"{'case':<22}{'tokens':>8}{'median ms':>12}{'peak RSS MB':>13}{'act. MB':>10}{'alloc MB':>10}{'reps':>6}")
    for r in rows:
        print(f"{r['case']:<22}{r['memory_tokens']:>8}{r['median_ms']:>12.1f}{r['peak_rss_mb']:>13.0f}"
              f"{r['activation_peak_mb']:>10.0f}{r['alloc_peak_mb']:>10.1f}{r['reps']:>6}")
    for k, v in summary.items():
        print(f"{k}: {v:.2f}x")
    import torch

    payload = {"rows": rows, "summary": summary, "paper": PAPER,
               "setup": {"d_model": args.d_model, "n_layers": args.n_layers, "n_heads": args.n_heads,
                         "dtype": "float32", "batch": 1, "threads": args.threads, "device": device,
                         "torch": torch.__version__, "machine": platform.processor() or platform.machine(),
                         "attention": "F.scaled_dot_product_attention(is_causal=True)",
                         "peak_memory": "RSS high-water mark (VmHWM) of a fresh subprocess per case",
                         "alloc_peak": "live bytes allocated during one decision (torch.profiler memory timeline "
                                       "on CPU, torch.cuda.max_memory_allocated on CUDA), weights excluded"}}
    return _write_checked(args, payload, load_start)


if __name__ == "__main__":
    _p = argparse.ArgumentParser(prog="python -m compact_agent.bench.efficiency")
    add_arguments(_p)
    sys.exit(run(_p.parse_args()))
