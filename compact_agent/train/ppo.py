"""PPO fine-tuning of a BC-trained COMPACT-VA actor with torchrl (Collector + GAE + `PPOLoss`).

One iteration, top to bottom (`train_ppo`):

1. the `Collector` rolls the current policy out for `frames_per_batch` steps (its state transforms are
   added to the env explicitly, so `auto_register_policy_transforms=False`);
2. `advantages`: GAE in recurrent mode: the critic recomputes every value from the stored frames, re-loading
   the memory stored where `is_init` is set; `shifted=True` with `shifted_budget` = truncations in the batch
   + 1 (the last step's next entry) gives exact next values (a stale `state_value` is dropped first);
3. `update`: the batch is cut into contiguous slices of `slice_len` steps (each slice re-loads the memory
   stored at its first step, so no burn-in is needed) and `epochs` passes of `PPOLoss` (ClipPPOLoss plus
   an optional KL to the frozen BC policy, `ppo_loss.py`) run over shuffled minibatches of slices;
   during the first `critic_warmup_iters` iterations only the value head learns (the actor and the shared
   trunk stay at the BC solution, so a random critic cannot push the policy around);
4. a checkpoint per iteration, and every `val_every` iterations model selection on validation seeds
   (`checkpoints/ppo-best`; BC is the first candidate).

The critic shares the actor's network (`compact_agent.make_critic`): one memory, one trunk, two heads. With
`ppo.privileged_critic` its value head also reads what the env knows and the actor does not (asymmetric
actor-critic): the policy that is trained, saved and evaluated reads its observations only.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import torch

from compact_agent.seeds import ppo_seed
from compact_agent.train.ppo_envs import make_ray_collector, make_train_env, train_env_kwargs
from compact_agent.train.ppo_loss import PPOLoss, PrivilegedValue

if TYPE_CHECKING:
    from collections.abc import Mapping
    from pathlib import Path

    from tensordict import TensorDictBase

    from compact_agent.train.recipe import PPOSpec
    from compact_agent.train.run import Run

LOGGED = ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction", "kl_approx", "ESS")


def _episode_stats(data: TensorDictBase) -> dict[str, float]:
    """Returns and outcomes of the episodes that ended in this batch."""
    done = data["next", "done"].squeeze(-1)
    n = int(done.sum())
    out: dict[str, float] = {"episodes": n, "reward_per_step": float(data["next", "reward"].mean())}
    if n:
        nxt = data["next"]
        arrived = nxt["arrived"].squeeze(-1)[done].bool()
        crashed = nxt["crashed"].squeeze(-1)[done].bool()
        violation = nxt["violation"].squeeze(-1)[done].bool()
        out.update(success_rate=float((arrived & ~crashed & ~violation).float().mean()),
                   collision_rate=float(crashed.float().mean()), violation_rate=float(violation.float().mean()))
    return out


def slices(data: TensorDictBase, slice_len: int) -> TensorDictBase:
    """[B, T] -> [B * T / slice_len, slice_len] contiguous slices (each re-loads its stored first state)."""
    b, t = data.shape
    if t % slice_len:
        raise ValueError(f"ppo.slice_len={slice_len}: must divide the {t} steps per env of a batch")
    return data.reshape(b, t // slice_len, slice_len).reshape(-1, slice_len)


def validation_score(run: Run, ckpt: Path) -> dict[str, float | None]:
    """`ckpt` on the validation seeds (`ppo.val_seed`, disjoint from eval's): success, Go SR and the
    `ppo.val_metric` score, each averaged over the run's envs."""
    from compact_agent.runners.evaluate import evaluate

    p = run.recipe.ppo
    succ, go = [], []
    for env_id in run.recipe.env:
        m = evaluate(env_id, f"checkpoint:{ckpt}", episodes=p.val_episodes, seed=p.val_seed, expert=None,
                     progress=False, batch=min(16, p.val_episodes) if p.val_episodes > 1 else 1)["metrics"]
        if p.val_metric != "success" and m.get("go_sr") is None:  # refused when the recipe is parsed
            raise ValueError(f"ppo.val_metric={p.val_metric!r}: {env_id} gave no Go SR on the validation seeds")
        succ.append(float(m["success_rate"]))
        go.append(m.get("go_sr"))
    s = sum(succ) / len(succ)
    g = None if None in go else sum(float(x) for x in go) / len(go)
    scores = {"success": s} if g is None else {"success": s, "go_sr": g, "success_go": 0.5 * (s + g)}
    return {"val_success": s, "val_go_sr": g, "val_score": scores[p.val_metric]}


def _select(run: Run, ckpt: Path, it: int, optimizers: Mapping[str, torch.optim.Optimizer],
            modules: Mapping[str, torch.nn.Module] | None = None) -> None:
    """Validate `ckpt`; if it beats the best so far (BC counts as iteration 0), save it as `ppo-best`."""
    val = validation_score(run, ckpt)
    run.logger.log("ppo_val", it, {"iter": it, **val})
    best = run.metrics.get("ppo_best")
    if best is None or val["val_score"] > best["val_score"]:
        run.metrics["ppo_best"] = {"iter": it, "val_success": val["val_success"], "val_score": val["val_score"]}
        # The live actor holds `ckpt`'s weights (at iteration 0 the BC weights PPO starts from).
        run.save("ppo-best", "ppo", optimizers=optimizers, modules=modules)


class Learner:
    """The optimisation side of PPO: the loss, its two optimizers (all weights; the value side alone during
    the critic warm-up) and the two steps of an iteration, `advantages` and `update`."""

    def __init__(self, run: Run) -> None:
        import compact_agent
        from compact_agent.policy.actor import get_model, get_module, make_critic

        p, actor = run.recipe.ppo, run.actor
        if actor is None:
            raise RuntimeError("train_ppo: the run has no actor (build it before the PPO phase)")
        self.p, self.actor, self.model = p, actor, get_model(actor)
        dev = self.model.bos.device
        self.critic = PrivilegedValue(actor).to(dev) if p.privileged_critic else make_critic(actor)
        # Training-only weights, saved with the optimizers (checkpoints of the policy never hold them).
        self.extra: dict[str, torch.nn.Module] = {"privileged_value": self.critic.embed} if p.privileged_critic else {}
        head = list(self.model.backbone.value_head.parameters())
        head_ids = {id(x) for x in head}
        self.trunk_params = [x for x in self.model.parameters() if id(x) not in head_ids]
        self.value_params = head + [x for m in self.extra.values() for x in m.parameters()]
        opt = torch.optim.AdamW([{"params": self.trunk_params, "lr": p.lr},
                                 {"params": self.value_params, "lr": p.critic_lr}], weight_decay=0.0)
        critic_opt = torch.optim.AdamW(self.value_params, lr=p.critic_lr, weight_decay=0.0)
        self.optimizers = {"ppo": opt, "ppo_critic": critic_opt}
        run.restore("ppo", optimizers=self.optimizers, modules=self.extra)
        ref = None
        if p.kl_to_bc:
            ref = compact_agent.load(run.out / "checkpoints" / "bc").to(dev)  # the frozen BC policy
            for x in ref.parameters():
                x.requires_grad_(False)
            get_module(ref).temperature = p.temperature
        get_module(actor).temperature = p.temperature
        self.loss = PPOLoss(actor, self.critic, p, ref)

    def advantages(self, data: TensorDictBase) -> TensorDictBase:
        """GAE over the batch [rows, T] in recurrent mode, with exact next values at truncations."""
        from torchrl.modules import set_recurrent_mode
        from torchrl.objectives.value import GAE

        nxt = data["next"]
        truncs = int((nxt["done"] & ~nxt["terminated"]).reshape(data.shape[0], -1).sum(-1).max())
        # One slot per internal truncation plus one for the batch's last step (whose next entry is not the
        # following row); fewer slots would mask samples out (measured).
        gae = GAE(gamma=self.p.gamma, lmbda=self.p.lmbda, value_network=self.critic, shifted=True,
                  shifted_budget=truncs + 1)
        data = data.exclude("state_value")
        self.model.eval()
        with torch.no_grad(), set_recurrent_mode(True):
            gae(data)
        valid = data.get("shifted_valid", None)
        if valid is not None and not bool(valid.all()):
            raise RuntimeError("GAE dropped samples: the shifted budget was too small")
        return data

    def update(self, data: TensorDictBase, warmup: bool) -> dict[str, float]:
        """`epochs` passes over shuffled minibatches of slices; the iteration's mean of each logged value."""
        p = self.p
        batch = slices(data, p.slice_len)
        per_mb = p.minibatch // p.slice_len
        opt = self.optimizers["ppo_critic" if warmup else "ppo"]
        params = self.value_params if warmup else [*self.trunk_params, *self.value_params]
        self.model.train()
        logs: dict[str, list[float]] = {}
        for _ in range(p.epochs):
            perm = torch.randperm(batch.shape[0])
            for start in range(0, batch.shape[0], per_mb):
                losses = self.loss(batch[perm[start:start + per_mb]].clone())
                opt.zero_grad(set_to_none=True)
                PPOLoss.total(losses, critic_only=warmup).backward()
                gn = torch.nn.utils.clip_grad_norm_(params, p.grad_clip)
                opt.step()
                self.model.zero_grad(set_to_none=True)  # the warm-up leaves trunk gradients behind
                for k in (*LOGGED, *(() if warmup else ("kl_to_bc",))):
                    if k in losses.keys():
                        logs.setdefault(k, []).append(float(losses[k].detach().mean()))
                logs.setdefault("grad_norm", []).append(float(gn))
        return {k: sum(v) / len(v) for k, v in logs.items()}


def make_collector(run: Run, seed: int, total_frames: int) -> tuple[Any, Any]:
    """PPO's collector (local torchrl Collector, or Ray collectors) and its env (None with Ray)."""
    from torchrl.collectors import Collector
    from torchrl.envs import ExplorationType

    p, actor = run.recipe.ppo, run.actor
    kwargs = dict(auto_register_policy_transforms=False, exploration_type=ExplorationType.RANDOM)
    if p.backend == "ray":
        return make_ray_collector(run.recipe.env, actor, seed, p, total_frames, kwargs), None
    from compact_agent.policy.actor import get_model

    dev = get_model(actor).bos.device  # envs step on the CPU; the policy and the stored batch live with the model
    env = make_train_env(run.recipe.env, actor, seed=seed, max_steps=p.max_episode_steps,
                         env_kwargs=train_env_kwargs(p), envs=p.envs, workers=p.env_workers,
                         privileged=p.privileged_critic)
    collector = Collector(env, actor, frames_per_batch=p.frames_per_batch, total_frames=total_frames,
                          policy_device=dev, env_device="cpu", storing_device=dev, **kwargs)
    return collector, env


def train_ppo(run: Run) -> None:
    """The PPO phase: `ppo.frames` environment steps of fine-tuning, started from the BC checkpoint."""
    from compact_agent.policy.actor import get_module

    p: PPOSpec = run.recipe.ppo
    actor = run.actor
    if actor is None:
        raise ValueError("train_ppo: the run has no actor (BC builds it, or init: gives its weights)")
    learner = Learner(run)
    done_frames, it = run.state["ppo_frames"], run.state["ppo_iter"]
    collector, env = make_collector(run, ppo_seed(run.recipe.seed, it), p.frames - done_frames)
    n_rows = len(run.recipe.env) * p.envs * p.collectors  # one row per env copy and collector
    save_kw: dict[str, Any] = dict(optimizers=learner.optimizers, modules=learner.extra)
    if p.val_episodes and "ppo_best" not in run.metrics:  # BC is the first candidate: PPO must beat it
        _select(run, run.out / "checkpoints" / "bc", 0, **save_kw)
    bar = run.logger.bar(p.frames, f"ppo {run.recipe.variant}", initial=done_frames)
    try:
        for data in collector:
            t0 = time.perf_counter()
            data = data.unsqueeze(0) if data.batch_dims == 1 else data
            data = data.reshape(n_rows, -1) if data.shape[0] != n_rows else data
            stats = _episode_stats(data)
            data = learner.advantages(data)
            warmup = it < p.critic_warmup_iters
            rec = learner.update(data, warmup)
            done_frames, it = done_frames + data.numel(), it + 1
            run.state["ppo_frames"], run.state["ppo_iter"] = done_frames, it
            rec.update(stats, frames=done_frames, critic_warmup=warmup, update_s=time.perf_counter() - t0,
                       advantage_std=float(data["advantage"].std()), value_mean=float(data["state_value"].mean()))
            run.logger.log("ppo", it, rec)
            run.metrics["ppo_last"] = rec
            bar.update(data.numel())
            bar.set_postfix(succ=f"{rec.get('success_rate', float('nan')):.2f}", warm=warmup)
            ckpt = run.save(f"ppo-{it:06d}", "ppo", **save_kw)
            if p.val_episodes and (it % p.val_every == 0 or done_frames >= p.frames):
                _select(run, ckpt, it, **save_kw)
            collector.update_policy_weights_()
    finally:
        get_module(actor).temperature = 1.0
        bar.close()
        collector.shutdown()
        if env is not None and not env.is_closed:  # the collector closes a ParallelEnv itself
            env.close()
