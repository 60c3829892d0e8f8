"""Behaviour cloning (and DAgger) of COMPACT-VA on expert rollouts, as one readable loop (CleanRL style).

Training data are slices of `2 * T` consecutive steps of an episode. The model starts each slice from an
empty memory, so a step counts in the loss only once its memory is exact: its slice began at the episode
start, or it lies at least `span - 1` steps into the slice (span = frames of history the variant reads).
The loss is the paper's: L_traj + lambda_KL * KL(q || p) + lambda_commit * L_commit (`compute_bc_loss`).

DAgger: the student drives (the expert's action is executed with probability beta, decayed per round),
the privileged expert labels every visited state, and the relabelled episodes join the training data. The
target of a visited step is the expert's acceleration at it and at the next H-1 visited steps, with the
curvature of the path actually driven (lateral control follows the route whatever the policy does).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict

from compact_agent.data.loading import ROW_KEYS, BCData, load_rows
from compact_agent.policy.actor import get_model

if TYPE_CHECKING:
    import gymnasium as gym

    from compact_agent.model.backbone import CompactVA
    from compact_agent.policy.actor import CompactVAActor
    from compact_agent.train.recipe import Recipe
    from compact_agent.train.run import Run

TOKENIZER_FILE = "tokenizer.json"


# ----------------------------------------------------------------------------------------------- data


def bc_data(run: Run) -> BCData:
    """The run's training rows: the expert datasets plus any DAgger rounds already on disk (cached)."""
    if "bc_data" in run.cache:
        return run.cache["bc_data"]
    from compact_agent.model.trajectory import TrajectoryTokenizer

    cfg = get_model(run.actor).cfg
    tok_file = run.out / TOKENIZER_FILE
    if tok_file.is_file():  # a resumed run keeps the bins it started with
        tok = TrajectoryTokenizer.load(tok_file)
        rows, tok = load_rows(list(run.data.values()), tok, fit_first=False)
    else:
        tok = TrajectoryTokenizer(horizon=cfg.horizon, n_curv_bins=cfg.n_curv_bins, dt=cfg.dt)
        rows, tok = load_rows(list(run.data.values()), tok, fit_first=True)
        tok.save(tok_file)
    if tuple(tok.accel_bins) != _env_accel_bins() or tok.horizon != cfg.horizon:
        raise ValueError(f"tokenizer {tok_file}: accel bins {tok.accel_bins} / horizon {tok.horizon} do not match "
                         f"the env's {_env_accel_bins()} / the model's horizon {cfg.horizon}")
    data = BCData(rows)
    for r in range(run.state["dagger_round"]):
        data.add(read_rows(run.out / "dagger" / f"round_{r}.npz"), f"dagger{r}")
    run.cache["bc_data"], run.cache["tokenizer"] = data, tok
    return data


def _env_accel_bins() -> tuple[float, ...]:
    import memdrive

    return tuple(float(x) for x in memdrive.ACCEL_BINS)


def write_rows(path: Path, rows: TensorDict) -> None:
    """Save rows as an .npz (no pickles), atomically."""
    from compact_agent.io import atomic_path

    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **{k: rows[k].numpy() for k in ROW_KEYS})


def read_rows(path: Path) -> TensorDict:
    """Inverse of write_rows."""
    with np.load(path, allow_pickle=False) as z:
        data = {k: torch.from_numpy(z[k]) for k in ROW_KEYS}
    return TensorDict(data, batch_size=[data["episode"].shape[0]])


# ----------------------------------------------------------------------------------------------- helpers


def make_model(env: gym.Env, recipe: Recipe) -> CompactVAActor:
    """A fresh actor for `env` with the recipe's variant and model configuration."""
    from compact_agent.policy.actor import make_actor
    from compact_agent.train.recipe import model_config

    return make_actor(env, recipe.variant, model_config(recipe))


def lr_at(step: int, total: int, lr: float, warmup: int, final_frac: float = 0.1) -> float:
    """Linear warm-up to `lr`, then cosine decay to `final_frac * lr` at `total` steps."""
    if warmup and step < warmup:
        return lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return lr * (final_frac + (1 - final_frac) * 0.5 * (1 + math.cos(math.pi * progress)))


def make_optimizer(model: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW with weight decay on matrices only (not on biases, norms, the BOS token), as in nanoGPT."""
    decay = [p for p in model.parameters() if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.dim() < 2]
    return torch.optim.AdamW([{"params": decay, "weight_decay": weight_decay},
                              {"params": no_decay, "weight_decay": 0.0}], lr=lr)


def codebook_stats(model: CompactVA) -> dict[str, float]:
    """Codebook utilisation of the VQ latent (empty for variants without one)."""
    latent = getattr(model, "latent", None)
    vq = getattr(latent, "vq", None) if latent is not None else None
    if vq is None:
        return {}
    return {f"codebook_{k}": v for k, v in vq.utilisation().items()}


def closed_loop_eval(run: Run, ckpt: Path, episodes: int, label: str, step: int) -> dict[str, Any]:
    """Evaluate a checkpoint on every env of the run (held-out seeds); log and return the metrics."""
    from compact_agent.runners.evaluate import evaluate

    res = {}
    for env_id in run.recipe.env:
        out = evaluate(env_id, f"checkpoint:{ckpt}", episodes=episodes, seed=run.recipe.eval.seed,
                       workers=run.recipe.eval.workers, expert=None, progress=False)
        res[env_id] = out["metrics"]
        run.logger.log(f"{label}_eval", step, {"env": env_id, **out["metrics"]})
    return res


# ----------------------------------------------------------------------------------------------- loops


def _fit(run: Run, data: BCData, opt: torch.optim.Optimizer, counter: str, total: int, lr: float,
         warmup: int, phase: str, tag: str) -> None:
    """The BC update loop shared by BC and each DAgger round: sample, loss, clip, step, log, checkpoint."""
    from compact_agent.model.backbone import compute_bc_loss, update_codebook

    b = run.recipe.bc
    model = get_model(run.actor)
    span = model.cfg.span
    length = 2 * b.T
    step = run.state[counter]
    bar = run.logger.bar(total, f"{phase} {run.recipe.variant}", initial=step)
    t0, n0 = time.perf_counter(), step
    model.train()
    while step < total:
        for group in opt.param_groups:
            group["lr"] = lr_at(step, total, lr, warmup)
        batch = data.sample(b.batch, length, span, start_frac=b.start_frac, change_weight=b.change_weight)
        batch = batch.to(model.bos.device)  # the rows stay on the CPU; one slice batch moves per step
        out = compute_bc_loss(model, batch, action_weight=b.action_weight)
        codes = out.pop("codebook", None)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), b.grad_clip)
        opt.step()
        update_codebook(model, codes)
        step += 1
        run.state[counter] = step
        bar.update(1)
        if step % b.log_every == 0 or step == total:
            rec = {k: float(v.detach()) for k, v in out.items()}
            rec.update(lr=opt.param_groups[0]["lr"], grad_norm=float(grad_norm),
                       steps_per_s=(step - n0) / max(1e-9, time.perf_counter() - t0),
                       rows=data.n, **codebook_stats(model))
            run.logger.log(phase, step, rec)
            run.metrics[f"{phase}_last"] = rec
            bar.set_postfix(loss=f"{rec['loss']:.3f}", acc=f"{rec['accel_acc']:.2f}")
        do_eval = b.eval_every and b.eval_episodes and step % b.eval_every == 0 and step < total
        if step % run.recipe.checkpoint_every == 0 or step == total or do_eval:
            ckpt = run.save(f"{tag}-{step:07d}", phase, optimizers={phase: opt})
            if do_eval:
                run.metrics[f"{phase}_eval"] = closed_loop_eval(run, ckpt, b.eval_episodes, phase, step)
                model.train()
    bar.close()


def train_bc(run: Run) -> None:
    """The BC phase: `bc.steps` updates on the expert datasets (resumes at the saved step)."""
    b = run.recipe.bc
    data = bc_data(run)
    model = get_model(run.actor)
    opt = make_optimizer(model, b.lr, b.weight_decay)
    run.restore("bc", optimizers={"bc": opt})
    t0, c0 = time.perf_counter(), time.process_time()
    _fit(run, data, opt, "bc_step", b.steps, b.lr, b.warmup, "bc", "bc")
    run.logger.log("bc", run.state["bc_step"], {"phase_wall_s": time.perf_counter() - t0,
                                                "phase_cpu_s": time.process_time() - c0})
    if b.eval_episodes and b.steps:
        ckpt = run.save(f"bc-{run.state['bc_step']:07d}", "bc", optimizers={"bc": opt})
        run.metrics["bc_eval"] = closed_loop_eval(run, ckpt, b.eval_episodes, "bc", run.state["bc_step"])


def train_dagger(run: Run) -> None:
    """DAgger rounds: roll out the student, relabel with the expert, aggregate, fine-tune `dagger.steps`."""
    g, b = run.recipe.dagger, run.recipe.bc
    data = bc_data(run)
    model = get_model(run.actor)
    opt = make_optimizer(model, b.lr, b.weight_decay)
    run.restore("dagger", optimizers={"dagger": opt})
    t0, c0 = time.perf_counter(), time.process_time()
    while run.state["dagger_round"] < g.rounds:
        r = run.state["dagger_round"]
        path = run.out / "dagger" / f"round_{r}.npz"
        if run.state["dagger_step"] == 0 and not path.is_file():
            rows, stats = dagger_rollouts(run, r)
            write_rows(path, rows)
            run.logger.log("dagger", r, {"round": r, "rows": rows.shape[0], **stats})
        if f"dagger{r}" not in data.sources:
            data.add(read_rows(path), f"dagger{r}")
        _fit(run, data, opt, "dagger_step", g.steps, b.lr, 0, "dagger", f"dagger{r}")
        run.state["dagger_round"] = r + 1
        run.state["dagger_step"] = 0
        run.save(f"dagger{r}-{g.steps:07d}", "dagger", optimizers={"dagger": opt})
    run.logger.log("dagger", g.rounds, {"phase_wall_s": time.perf_counter() - t0,
                                        "phase_cpu_s": time.process_time() - c0})


def dagger_rollouts(run: Run, round_: int) -> tuple[TensorDict, dict[str, float]]:
    """Episodes driven by the student (the teacher executed with probability beta_r), labelled by the teacher
    (`dagger.teacher`: the privileged expert by default)."""
    import memdrive

    from compact_agent.data.loading import future_pose_windows
    from compact_agent.model.trajectory import poses_to_controls
    from compact_agent.policy.stepper import Stepper
    from compact_agent.runners.rollout import make_env

    g = run.recipe.dagger
    tok = run.cache["tokenizer"]
    model = get_model(run.actor)
    model.eval()
    beta = g.beta * g.beta_decay**round_
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ROW_KEYS}
    executed_expert = steps_total = 0
    episode = 0
    for env_id in run.recipe.env:
        env = make_env(env_id)
        try:
            for i in range(g.episodes):
                seed = g.seed + round_ * g.episodes + i
                obs, info = env.reset(seed=seed)
                expert = memdrive.make_policy(g.teacher, env)
                expert.reset()
                student = Stepper(model, deterministic=True)
                frames, labels, poses = [], [], [_pose(info)]
                done = False
                while not done:
                    a_exp = int(expert.act(obs))
                    a_stu = int(student.act(obs))
                    use_expert = run.np_rng.random() < beta
                    executed_expert += use_expert
                    frames.append({k: np.asarray(obs[k], dtype=np.float32) for k in ("ego", "objects", "grid")})
                    labels.append(a_exp)
                    obs, _, term, trunc, info = env.step(a_exp if use_expert else a_stu)
                    poses.append(_pose(info))
                    done = term or trunc
                t = len(labels)
                steps_total += t
                win, _ = future_pose_windows(np.asarray(poses, dtype=np.float64), tok.horizon)
                v0 = torch.tensor([p[3] for p in poses[:-1]], dtype=torch.float64)
                controls = poses_to_controls(torch.from_numpy(win), tok.dt, v0, tok.solver)[0]
                tokens = tok.quantize(controls).numpy()
                lab = np.asarray(labels + [labels[-1]] * tok.horizon, dtype=np.int64)
                tokens[:, 0::2] = np.stack([lab[s: s + tok.horizon] for s in range(t)])
                for k in ("ego", "objects", "grid"):
                    cols[k].append(np.stack([f[k] for f in frames]))
                cols["episode"].append(np.full(t, episode, dtype=np.int64))
                cols["step"].append(np.arange(t, dtype=np.int64))
                cols["is_init"].append(np.arange(t) == 0)
                cols["future_tokens"].append(tokens.astype(np.int64))
                episode += 1
        finally:
            env.close()
    rows = TensorDict({k: torch.from_numpy(np.concatenate(v)) for k, v in cols.items()},
                      batch_size=[sum(len(x) for x in cols["step"])])
    return rows, {"beta": beta, "expert_executed_frac": executed_expert / max(1, steps_total),
                  "episodes": episode, "steps": steps_total}


def _pose(info: dict) -> list[float]:
    return [float(info[k]) for k in ("ego_x", "ego_y", "ego_heading", "ego_speed")]
