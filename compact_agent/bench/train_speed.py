"""`compact-agent bench train-speed`: BC step time and achieved GFLOP/s against the same core's matmul.

The BC step is the real one (`compute_bc_loss`, backward, gradient clipping, AdamW) on the model a recipe
describes, over a synthetic batch of the recipe's shape: `bc.batch` slices of `2 * bc.T` steps, half of
them starting at an episode start (every step counts) and half mid-episode (only steps with a full memory
count), as `BCData.sample` with `start_frac=0.5` draws them. FLOPs are counted once per configuration with
`torch.utils.flop_counter` (which does not count CPU attention, so SDPA's forward and backward are added
with torch's own attention formulas, causal attention counted as full). The reference is a 2048 x 2048
fp32 matmul timed in the same process with the same thread count.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

if TYPE_CHECKING:
    from tensordict import TensorDictBase

    from compact_agent.model.backbone import CompactVA
    from compact_agent.model.config import CompactVAConfig
    from compact_agent.policy.actor import CompactVAActor
    from compact_agent.train.recipe import Recipe

DEFAULT_RECIPE = "occluded_crossing"


def matmul_gflops(threads: int, n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of an n x n fp32 matmul with `threads` intra-op threads (median of `reps`)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        a @ b
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / statistics.median(times) / 1e9


def synthetic_batch(cfg: CompactVAConfig, batch: int, length: int, seed: int = 0) -> Any:
    """A BC batch of the recipe's shape with random observations and valid trajectory tokens."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    pos = torch.arange(length)[None, :]
    from_reset = (torch.arange(batch) % 2 == 0)[:, None]
    return TensorDict({
        "ego": torch.randn(batch, length, cfg.ego_dim, generator=g),
        "objects": torch.rand(batch, length, cfg.n_objects, cfg.object_dim, generator=g),
        "grid": (torch.rand(batch, length, *cfg.grid_shape, generator=g) > 0.7).float(),
        "is_init": (pos == 0).expand(batch, length).clone(),
        "loss_mask": from_reset | (pos >= cfg.span - 1),
        "traj_tokens": torch.stack([torch.randint(0, cfg.n_accel_bins, (batch, length, cfg.horizon), generator=g),
                                    torch.randint(0, cfg.n_curv_bins, (batch, length, cfg.horizon), generator=g)],
                                   -1).flatten(-2),
    }, batch_size=[batch, length])


def _attention_flops() -> dict[Any, Any]:
    from torch.utils.flop_counter import sdpa_backward_flop_count, sdpa_flop_count

    def fwd(q: Any, k: Any, v: Any, *args: Any, out_shape: Any = None, **kwargs: Any) -> int:
        return sdpa_flop_count(q, k, v)

    def bwd(grad: Any, q: Any, k: Any, v: Any, *args: Any, out_shape: Any = None, **kwargs: Any) -> int:
        return sdpa_backward_flop_count(grad, q, k, v)

    # FlopCounterMode looks ops up by their overload packet (`func._overloadpacket`): an overload such as
    # `.default` as the key is never found, and attention would count as 0 FLOPs.
    aten = torch.ops.aten
    return {aten._scaled_dot_product_flash_attention_for_cpu: fwd,
            aten._scaled_dot_product_flash_attention_for_cpu_backward: bwd}


def gemm_shapes(fn: Callable[[], object]) -> dict[tuple[int, int, int, int], int]:
    """Every matrix product `fn()` runs (forward and backward), as (batch, m, k, n) -> count."""
    from torch.utils._python_dispatch import TorchDispatchMode

    aten = torch.ops.aten
    shapes: dict[tuple[int, int, int, int], int] = {}

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
            key = None
            if func in (aten.mm.default, aten.addmm.default):
                a, b = args[-2], args[-1]
                key = (1, a.shape[0], a.shape[1], b.shape[1])
            elif func is aten.bmm.default:
                a, b = args
                key = (a.shape[0], a.shape[1], a.shape[2], b.shape[2])
            if key is not None:
                shapes[key] = shapes.get(key, 0) + 1
            return func(*args, **(kwargs or {}))

    with Record():
        fn()
    return shapes


def gemm_ceiling(shapes: dict[tuple[int, int, int, int], int], threads: int, reps: int = 3) -> dict[str, float]:
    """GFLOP/s of the step's own matrix products, each timed alone at its shape: what the step would reach if
    everything else (attention, norms, elementwise work, bookkeeping) were free."""
    torch.set_num_threads(threads)
    flops = seconds = 0.0
    for (bt, m, k, n), count in shapes.items():
        a, b = torch.randn(bt, m, k), torch.randn(bt, k, n)
        torch.bmm(a, b)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            torch.bmm(a, b)
            times.append(time.perf_counter() - t0)
        flops += count * 2 * bt * m * k * n
        seconds += count * statistics.median(times)
    return {"gemm_gflop": flops / 1e9, "gemm_alone_s": seconds, "gemm_ceiling_gflops": flops / seconds / 1e9}


def bc_update_step(model: CompactVA, batch: TensorDictBase, action_weight: float = 1.0) -> Callable[[], None]:
    """A closure doing one full BC update (loss, backward, clip, AdamW, codebook) of `model` on `batch`."""
    from compact_agent.model.backbone import compute_bc_loss, update_codebook
    from compact_agent.train.bc import make_optimizer

    model.train()
    opt = make_optimizer(model, 1e-4, 0.01)

    def step() -> None:
        out = compute_bc_loss(model, batch, action_weight=action_weight)
        codes = out.pop("codebook", None)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        update_codebook(model, codes)

    return step


def bc_step_figures(model: CompactVA, batch: TensorDictBase, threads: int, steps: int, warmup: int = 2,
                    action_weight: float = 1.0) -> dict[str, float]:
    """Median wall time of one BC update, its FLOPs (counted once) and the GEMM ceiling of its shapes."""
    from torch.utils.flop_counter import FlopCounterMode

    torch.set_num_threads(threads)
    step = bc_update_step(model, batch, action_weight)
    with FlopCounterMode(display=False, custom_mapping=_attention_flops()) as fc:
        step()
    flops = fc.get_total_flops()
    ceiling = gemm_ceiling(gemm_shapes(step), threads)
    for _ in range(warmup):
        step()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    return {"step_s": sec, "gflop": flops / 1e9, "gflops": flops / sec / 1e9, **ceiling}


def ppo_figures(actor: CompactVAActor, recipe: Recipe, frames: int, threads: int, envs: int = 1) -> dict[str, float]:
    """PPO throughput of the recipe's model: Collector frames/s over `envs` env copies (streaming: one new frame
    compressed per step), frames/s of one ClipPPOLoss epoch in recurrent mode over that batch (slices of
    `ppo.slice_len`), and frames/s of an iteration as the recipe runs it (collection + `ppo.epochs` epochs)."""
    from torchrl.collectors import Collector
    from torchrl.envs import ExplorationType
    from torchrl.modules import set_recurrent_mode
    from torchrl.objectives import ClipPPOLoss

    from compact_agent.policy.actor import make_critic
    from compact_agent.train.ppo import slices as _slices
    from compact_agent.train.ppo_envs import make_train_env

    torch.set_num_threads(threads)
    env = make_train_env(recipe.env, actor, seed=0, envs=envs)
    col = Collector(env, actor, frames_per_batch=frames, total_frames=frames, auto_register_policy_transforms=False,
                    exploration_type=ExplorationType.RANDOM)
    t0 = time.perf_counter()
    data = next(iter(col))
    collect_s = time.perf_counter() - t0
    col.shutdown()
    data = data.unsqueeze(0) if data.batch_dims == 1 else data
    data["advantage"] = torch.randn(*data.shape, 1)
    data["value_target"] = torch.randn(*data.shape, 1)
    steps = data.shape[-1]
    slice_len = recipe.ppo.slice_len if steps % recipe.ppo.slice_len == 0 else steps
    slices = _slices(data, slice_len)
    loss_mod = ClipPPOLoss(actor, make_critic(actor), normalize_advantage=True)
    t0 = time.perf_counter()
    per_mb = max(1, recipe.ppo.minibatch // slice_len)
    for start in range(0, slices.shape[0], per_mb):
        with set_recurrent_mode(True):
            losses = loss_mod(slices[start:start + per_mb].clone())
        (losses["loss_objective"] + losses["loss_critic"]).backward()
    update_s = time.perf_counter() - t0
    n = data.numel()
    return {"envs": envs, "collect_frames_per_s": n / collect_s, "update_frames_per_s": n / update_s,
            "iteration_frames_per_s": n / (collect_s + recipe.ppo.epochs * update_s)}


def eval_figures(checkpoint: str, env_id: str, episodes: int, batch: int, workers: int = 1) -> dict[str, float]:
    """Closed-loop episodes/s of a checkpoint policy: the one-env path, `batch` envs in lockstep, and (with
    `workers > 1`) `workers` processes each running batches of `batch` envs (one torch thread each)."""
    from compact_agent.runners.evaluate import evaluate

    out = {}
    for b, w in [(1, 1), (batch, 1)] + ([(batch, workers)] if workers > 1 else []):
        t0 = time.perf_counter()
        evaluate(env_id, checkpoint, episodes=episodes, seed=300_000, expert=None, progress=False, batch=b,
                 workers=w)
        out[f"episodes_per_s_batch{b}" + (f"_workers{w}" if w > 1 else "")] = episodes / (time.perf_counter() - t0)
    out["batched_speedup"] = out[f"episodes_per_s_batch{batch}"] / out["episodes_per_s_batch1"]
    if workers > 1:
        out["batched_workers_speedup"] = out[f"episodes_per_s_batch{batch}_workers{workers}"] / out["episodes_per_s_batch1"]
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """CLI flags."""
    p.add_argument("--recipe", default=DEFAULT_RECIPE, help="recipe file or shipped recipe name (model, bc.batch, bc.T)")
    p.add_argument("--variant", default=None, help="override the recipe's variant")
    p.add_argument("--steps", type=int, default=8, help="timed BC steps per thread count (median reported)")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch thread counts to measure")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ppo-frames", type=int, default=256, help="frames collected for the PPO figures (0: skip)")
    p.add_argument("--ppo-envs", type=int, nargs="+", default=[1, 8],
                   help="env copies (ppo.envs, in this process) to measure PPO collection with")
    p.add_argument("--eval-episodes", type=int, default=32, help="episodes for the evaluation figures (0: skip)")
    p.add_argument("--eval-batch", type=int, default=32, help="envs in lockstep for the batched evaluation")
    p.add_argument("--eval-workers", type=int, default=2,
                   help="also time batched evaluation in this many worker processes (1: skip)")
    p.add_argument("--json", default=None, help="write the figures here")


def run(args: argparse.Namespace) -> int:
    """Print BC step time, GFLOP/s and the ratio to matmul GFLOP/s for each thread count."""
    from compact_agent.checks import require_int
    from compact_agent.policy.actor import get_model
    from compact_agent.train.pipeline import build_actor
    from compact_agent.train.recipe import load_recipe, model_config
    from compact_agent.train.shipped import resolve_recipe

    require_int("--steps", args.steps, 1)
    for n in args.ppo_envs:
        require_int("--ppo-envs", n, 1)
    require_int("--eval-workers", args.eval_workers, 1)
    for t in args.threads:
        require_int("--threads", t, 1)
    overrides = [f"variant={args.variant}"] if args.variant else []
    recipe = load_recipe(resolve_recipe(args.recipe), overrides)
    cfg = model_config(recipe)
    torch.manual_seed(args.seed)
    model = get_model(build_actor(recipe))
    batch = synthetic_batch(cfg, recipe.bc.batch, 2 * recipe.bc.T, args.seed)
    n_params = sum(p.numel() for p in model.parameters())
    print(f"recipe {recipe.name} variant {recipe.variant}: {n_params} parameters, batch {recipe.bc.batch} x "
          f"{2 * recipe.bc.T} steps, {int(batch['loss_mask'].sum())} counted")
    rows = []
    for t in args.threads:
        mm = matmul_gflops(t)
        fig = bc_step_figures(model, batch, t, args.steps, action_weight=recipe.bc.action_weight)
        row = {"threads": t, **fig, "matmul_gflops": mm, "fraction_of_matmul": fig["gflops"] / mm,
               "gemm_ceiling_fraction": fig["gemm_ceiling_gflops"] / mm}
        rows.append(row)
        print(f"threads {t}: BC step {fig['step_s'] * 1e3:7.1f} ms  {fig['gflop']:.2f} GFLOP  "
              f"{fig['gflops']:6.1f} GFLOP/s  matmul {mm:6.1f} GFLOP/s  ratio {row['fraction_of_matmul']:.1%}")
        print(f"  the step's own GEMMs ({fig['gemm_gflop']:.2f} GFLOP, {fig['gemm_gflop'] / fig['gflop']:.0%} of its "
              f"FLOPs), each timed alone at its shape: {fig['gemm_ceiling_gflops']:.1f} GFLOP/s "
              f"({row['gemm_ceiling_fraction']:.1%} of the matmul), {fig['gemm_alone_s'] * 1e3:.0f} ms")
    if len(rows) > 1:
        print(f"speed-up {rows[0]['threads']} -> {rows[-1]['threads']} threads: "
              f"x{rows[0]['step_s'] / rows[-1]['step_s']:.2f}")
    result: dict[str, Any] = {"recipe": recipe.name, "variant": recipe.variant, "parameters": n_params,
                              "batch": [recipe.bc.batch, 2 * recipe.bc.T], "rows": rows, "torch": torch.__version__}
    from compact_agent.policy.actor import actor_from_model

    actor = actor_from_model(model)
    if args.ppo_frames:
        result["ppo"] = []
        for n in args.ppo_envs:
            fig = ppo_figures(actor, recipe, args.ppo_frames, 1, envs=n)
            result["ppo"].append(fig)
            print(f"PPO (1 thread, ppo.envs {n}): collection {fig['collect_frames_per_s']:.0f} frames/s, "
                  f"update {fig['update_frames_per_s']:.0f} frames/s, iteration with {recipe.ppo.epochs} epochs "
                  f"{fig['iteration_frames_per_s']:.0f} frames/s")
        if len(result["ppo"]) > 1:
            a, b = result["ppo"][0], result["ppo"][-1]
            print(f"PPO iteration ppo.envs {a['envs']} -> {b['envs']}: "
                  f"x{b['iteration_frames_per_s'] / a['iteration_frames_per_s']:.2f}")
    if args.eval_episodes:
        import tempfile

        import compact_agent

        with tempfile.TemporaryDirectory() as tmp:
            path = compact_agent.save(actor, Path(tmp) / "ck")
            result["eval"] = eval_figures(f"checkpoint:{path}", recipe.env[0], args.eval_episodes, args.eval_batch,
                                          args.eval_workers)
        e = result["eval"]
        print(f"eval (1 thread, untrained model): {e['episodes_per_s_batch1']:.2f} episodes/s one env, "
              f"{e[f'episodes_per_s_batch{args.eval_batch}']:.2f} with {args.eval_batch} envs in lockstep "
              f"(x{e['batched_speedup']:.2f})")
        if args.eval_workers > 1:
            print(f"eval, {args.eval_workers} workers x {args.eval_batch} envs in lockstep: "
                  f"{e[f'episodes_per_s_batch{args.eval_batch}_workers{args.eval_workers}']:.2f} episodes/s "
                  f"(x{e['batched_workers_speedup']:.2f} the one-env path)")
    if args.json:
        from compact_agent.io import write_json

        write_json(args.json, result)
    return 0
