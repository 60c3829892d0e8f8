"""PPO fine-tuning of a BC-trained COMPACT-VA actor with torchrl (Collector + GAE + ClipPPOLoss).

One iteration, top to bottom:

1. the `Collector` rolls the current policy out for `frames_per_batch` steps (its state transforms are
   added to the env explicitly, so `auto_register_policy_transforms=False`);
2. GAE in recurrent mode: the critic recomputes every value from the stored frames, re-loading the memory
   stored where `is_init` is set; `shifted=True` with `shifted_budget` = truncations in the batch + 1 (the
   last step's next entry) gives exact next values (the stale collection-time `state_value` is dropped
   first, when an older actor wrote one);
3. the batch is cut into contiguous slices of `slice_len` steps (each slice re-loads the memory stored at
   its first step, so no burn-in is needed) and `epochs` passes of `ClipPPOLoss` run over shuffled
   minibatches of slices, plus an optional KL(pi || pi_BC) penalty to the frozen BC policy;
4. during the first `critic_warmup_iters` iterations only the value head learns (the actor and the shared
   trunk stay at the BC solution, so a random critic cannot push the policy around).

The critic shares the actor's network (`compact_agent.make_critic`): one memory, one trunk, two heads. With
`ppo.privileged_critic` its value head also reads what the env knows and the actor does not (asymmetric
actor-critic): the policy that is trained, saved and evaluated reads its observations only. With
`ppo.privileged_aux` a linear probe on the shared features learns that flag at the stopped steps, and its
cross-entropy trains the memory and trunk too (a privileged auxiliary task); the probe is not part of the policy.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import torch
from tensordict.nn import TensorDictModuleBase

from compact_agent.seeds import ppo_seed

if TYPE_CHECKING:
    from pathlib import Path

    from compact_agent.train.run import Run

INFO_KEYS = ("arrived", "crashed", "violation")
TEACHER_KEY = "teacher_action"
# What the privileged critic reads of memdrive's info: whether the ego has the right of way now. The actor
# must infer it from its memory (a car hidden behind the wall withholds it); the value of "go now" hangs on it.
PRIVILEGED_KEYS = ("right_of_way",)


def teacher_labels(env: Any, teacher: str) -> Any:
    """`env` with `info["teacher_action"]`: the action the memdrive policy `teacher` takes on the observation
    just returned (by reset, or by step), so each step's label belongs to the state it is taken from."""
    import gymnasium as gym
    import memdrive

    class TeacherLabels(gym.Wrapper):
        def reset(self, **kwargs: Any) -> Any:
            obs, info = self.env.reset(**kwargs)
            # A fresh policy per episode, made after the reset: the expert reads the new episode's scene.
            self.policy = memdrive.make_policy(teacher, self.env)
            self.policy.reset()
            return obs, {**info, TEACHER_KEY: int(self.policy.act(obs))}

        def step(self, action: Any) -> Any:
            obs, reward, term, trunc, info = self.env.step(action)
            return obs, reward, term, trunc, {**info, TEACHER_KEY: int(self.policy.act(obs))}

    return TeacherLabels(env)


def reads_privileged(p: Any) -> bool:
    """Do PPO's training envs have to put `PRIVILEGED_KEYS` in each row (privileged critic or auxiliary task)?"""
    return bool(p.privileged_critic or p.privileged_aux)


def train_env_kwargs(p: Any) -> dict[str, Any]:
    """The scenario kwargs of PPO's training envs: `ppo.env_kwargs`, plus `ppo.reward` as the `reward` key."""
    return {**p.env_kwargs, **({"reward": dict(p.reward)} if p.reward else {})}


def _gym_env(env_id: str, env_kwargs: Mapping[str, Any] | None = None, teacher: str = "",
             privileged: bool = False) -> Any:
    import numpy as np
    from torchrl.data import Unbounded
    from torchrl.envs import GymWrapper
    from torchrl.envs.gym_like import default_info_dict_reader

    from compact_agent.rollout import make_env

    class _OutcomeReader(default_info_dict_reader):
        """The outcome (and teacher) info keys, as arrays (torchrl's reader expects numpy values, memdrive gives
        bools and ints)."""

        def __call__(self, info_dict: dict, tensordict: Any) -> Any:
            # The privileged flags as float32, their spec's dtype: GAE's shifted mode merges root and "next"
            # entries of the critic's inputs and refuses mixed dtypes.
            return super().__call__({k: np.asarray(info_dict[k], dtype=np.float32 if k in PRIVILEGED_KEYS else None)
                                     for k in self.keys}, tensordict)

    gym_env = make_env(env_id, env_kwargs or None)
    if teacher:
        gym_env = teacher_labels(gym_env, teacher)
    # GymWrapper over gym.make: GymEnv would pass a `frameskip` kwarg the memdrive configs refuse.
    env = GymWrapper(gym_env, categorical_action_encoding=True)
    keys = [*INFO_KEYS, *(PRIVILEGED_KEYS if privileged else ()), *([TEACHER_KEY] if teacher else [])]
    env.set_info_dict_reader(_OutcomeReader(keys, spec=[Unbounded((), dtype=torch.int64) if k == TEACHER_KEY
                                                         else Unbounded(()) for k in keys]))
    return env


def make_train_env(env_ids: list[str], actor: Any, seed: int, max_steps: int = 0,
                   env_kwargs: Mapping[str, Any] | None = None, envs: int = 1, workers: bool = False,
                   teacher: str = "", privileged: bool = False) -> Any:
    """A torchrl env over the recipe's env ids (`envs` sub-envs each, env id major) with the actor's state
    transforms; `env_kwargs` (`train_env_kwargs`) configures every sub-env, with `teacher` each step carries
    that policy's action as "teacher_action", and with `privileged` the `PRIVILEGED_KEYS` of the info. The
    sub-envs step in turn in this process (SerialEnv), or with `workers` each in its own process (ParallelEnv);
    the transforms and the policy run batched here either way, and both give the same batch."""
    from functools import partial

    from torchrl.envs import ParallelEnv, SerialEnv, StepCounter, TransformedEnv

    from compact_agent.policy import make_env_transforms

    fns = [partial(_gym_env, e, env_kwargs, teacher, privileged) for e in env_ids for _ in range(envs)]
    if len(fns) == 1:
        base = fns[0]()
    elif workers:
        # The workers only step highway-env; num_threads keeps this process's torch threads as configured
        # (ParallelEnv would otherwise set workers + 1).
        base = ParallelEnv(len(fns), fns, num_threads=torch.get_num_threads(), num_sub_threads=1,
                           mp_start_method="spawn")
    else:
        base = SerialEnv(len(fns), fns)
    env = TransformedEnv(base, make_env_transforms(actor))
    if max_steps:
        env.append_transform(StepCounter(max_steps))
    env.set_seed(seed)
    return env


def make_ray_collector(env_ids: list[str], actor: Any, seed: int, p: Any, total_frames: int,
                       kwargs: dict[str, Any]) -> Any:
    """A torchrl RayCollector of `p.collectors` collectors, each on its own envs (seeded apart) with a copy
    of the actor; batches are stacked, one row per collector and env. Joins the Ray at RAY_ADDRESS, or
    starts a local one."""
    from functools import partial

    from compact_agent.ray_backend import require_ray

    ray = require_ray()
    from torchrl.collectors import Collector
    from torchrl.collectors.distributed import RayCollector

    factories = [partial(make_train_env, env_ids, actor, seed + 1_000 * i, p.max_episode_steps,
                         train_env_kwargs(p), teacher=p.teacher, privileged=reads_privileged(p))
                 for i in range(p.collectors)]
    init = None if ray.is_initialized() else {"num_cpus": p.collectors, "include_dashboard": False,
                                               "log_to_driver": False}
    return RayCollector(factories, actor, frames_per_batch=p.frames_per_batch, total_frames=total_frames,
                        collector_class=Collector, collector_kwargs=kwargs, num_collectors=p.collectors,
                        sync=True, ray_init_config=init, remote_configs={"num_cpus": 1},
                        env_device="cpu", policy_device="cpu", storing_device="cpu")


class PrivilegedValue(TensorDictModuleBase):
    """The shared critic whose value head also reads an embedding of `PRIVILEGED_KEYS`, added to the decision
    features; the embedding starts at zero, so at first the value is the shared critic's."""

    def __init__(self, actor: Any) -> None:
        from compact_agent.policy import get_model, make_critic

        super().__init__()
        self.critic = make_critic(actor, features=True)
        self.embed = torch.nn.Linear(len(PRIVILEGED_KEYS), get_model(actor).cfg.d_model)
        torch.nn.init.zeros_(self.embed.weight)
        torch.nn.init.zeros_(self.embed.bias)
        self.in_keys = [*self.critic.in_keys, *PRIVILEGED_KEYS]
        self.out_keys = ["state_value"]

    def forward(self, tensordict: Any) -> Any:
        """Write "state_value" = value_head(features + embed(privileged))."""
        missing = [k for k in PRIVILEGED_KEYS if k not in tensordict.keys()]
        if missing:
            raise ValueError(f"privileged critic: {missing} missing from the tensordict; the training envs must "
                             "read them from the info (make_train_env(..., privileged=True))")
        td = self.critic(tensordict)
        feats = td.get("critic_features")
        priv = torch.stack([td.get(k).reshape(feats.shape[:-1]).to(feats.dtype) for k in PRIVILEGED_KEYS], -1)
        value = self.critic.model.backbone.value_head(feats + self.embed(priv))
        td.set("state_value", value.reshape(*feats.shape[:-1], 1))
        return td


def _episode_stats(data: Any) -> dict[str, float]:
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


def _slices(data: Any, slice_len: int) -> Any:
    """[B, T] -> [B * T / slice_len, slice_len] contiguous slices (each re-loads its stored first state)."""
    b, t = data.shape
    if t % slice_len:
        raise ValueError(f"ppo.slice_len={slice_len}: must divide the {t} steps per env of a batch")
    return data.reshape(b, t // slice_len, slice_len).reshape(-1, slice_len)


def teacher_terms(logits: torch.Tensor, teacher_action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean cross-entropy of softmax(`logits`) [..., A] to the teacher's actions [...] (any trailing 1 dims),
    and the fraction of steps where the student's greedy action is the teacher's."""
    target = teacher_action.reshape(logits.shape[:-1]).long()
    ce = torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), target.reshape(-1))
    agree = (logits.argmax(-1) == target).float().mean()
    return ce, agree


def depart_terms(logits: torch.Tensor, teacher_action: torch.Tensor,
                 speed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """At the steps with `speed` below memdrive's full-stop speed: the mean binary cross-entropy of the student's
    probability of an accelerating action (bins > 0) to whether the teacher's action accelerates, the fraction of
    those steps where the two decisions agree, and the fraction of steps that count (0 and 1 when none does)."""
    from memdrive.scenario import ACCEL_BINS, V_STOP

    go = torch.tensor([b > 0 for b in ACCEL_BINS], device=logits.device)
    if logits.shape[-1] != go.numel():
        raise ValueError(f"ppo.teacher_target='depart': expected {go.numel()} acceleration bins, got logits of "
                         f"shape {tuple(logits.shape)}")
    lp = torch.log_softmax(logits, -1)
    lp_go, lp_stay = torch.logsumexp(lp[..., go], -1), torch.logsumexp(lp[..., ~go], -1)
    teacher_go = go[teacher_action.reshape(logits.shape[:-1]).long()]
    stopped = speed.reshape(logits.shape[:-1]) < V_STOP
    n = stopped.sum()
    if not bool(n):
        zero = logits.sum() * 0.0  # keeps the graph, so the caller's backward needs no special case
        return zero, torch.ones(()), torch.zeros(())
    nll = torch.where(teacher_go, -lp_go, -lp_stay)[stopped]
    agree = ((lp_go > lp_stay) == teacher_go)[stopped].float().mean()
    return nll.mean(), agree, n.float() / stopped.numel()


def privileged_aux_terms(aux_logits: torch.Tensor, flags: torch.Tensor,
                         speed: torch.Tensor) -> dict[str, torch.Tensor]:
    """The probe's terms at the steps with `speed` below memdrive's full-stop speed: "bce", the mean binary
    cross-entropy of sigmoid(`aux_logits`) [..., 1] to `flags` [...] (the env's right of way, 0 or 1; any
    trailing 1 dims); "acc_clear" and "acc_blocked", its accuracy where the flag is 1 and where it is 0 (NaN
    where no step counts); "frac", the fraction of steps that count."""
    from memdrive.scenario import V_STOP

    if aux_logits.shape[-1] != 1:
        raise ValueError(f"ppo.privileged_aux: expected probe logits of shape [..., 1], got {tuple(aux_logits.shape)}")
    shape = aux_logits.shape[:-1]
    z, y = aux_logits.reshape(shape), flags.reshape(shape).to(aux_logits.dtype)
    if not bool(((y == 0) | (y == 1)).all()):
        raise ValueError(f"ppo.privileged_aux: the right-of-way flags must be 0 or 1, got {y.unique().tolist()}")
    stopped = speed.reshape(shape) < V_STOP
    n = stopped.sum()
    nan = torch.full((), float("nan"))
    if not bool(n):
        return {"bce": z.sum() * 0.0, "acc_clear": nan, "acc_blocked": nan, "frac": torch.zeros(())}
    bce = torch.nn.functional.binary_cross_entropy_with_logits(z[stopped], y[stopped])
    right = ((z > 0) == (y > 0.5))[stopped].float()
    clear = y[stopped] > 0.5
    return {"bce": bce, "frac": n.float() / stopped.numel(),
            "acc_clear": right[clear].mean() if bool(clear.any()) else nan,
            "acc_blocked": right[~clear].mean() if bool((~clear).any()) else nan}


def _kl_categorical(logits: torch.Tensor, ref_logits: torch.Tensor) -> torch.Tensor:
    logp, logq = torch.log_softmax(logits, -1), torch.log_softmax(ref_logits, -1)
    return (logp.exp() * (logp - logq)).sum(-1)


def validation_score(run: Run, ckpt: Path) -> dict[str, float | None]:
    """`ckpt` on the validation seeds (`ppo.val_seed`, disjoint from eval's): success, Go SR and the
    `ppo.val_metric` score, each averaged over the run's envs."""
    from compact_agent.evaluate import evaluate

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


def _select(run: Run, ckpt: Path, it: int, optimizers: Any, modules: Any = None) -> None:
    """Validate `ckpt`; if it beats the best so far (BC counts as iteration 0), save it as `ppo-best`."""
    val = validation_score(run, ckpt)
    run.logger.log("ppo_val", it, {"iter": it, **val})
    best = run.metrics.get("ppo_best")
    # Runs from before `val_metric` recorded only val_success (their metric was success).
    if best is None or val["val_score"] > best.get("val_score", best["val_success"]):
        run.metrics["ppo_best"] = {"iter": it, "val_success": val["val_success"], "val_score": val["val_score"]}
        # The live actor holds `ckpt`'s weights (at iteration 0 the BC weights PPO starts from).
        run.save("ppo-best", "ppo", optimizers=optimizers, modules=modules)


def train_ppo(run: Run) -> None:
    """The PPO phase: `ppo.frames` environment steps of fine-tuning, started from the BC checkpoint."""
    from torchrl.collectors import Collector
    from torchrl.envs import ExplorationType
    from torchrl.modules import set_recurrent_mode
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    import compact_agent
    from compact_agent.policy import get_model, get_module, make_critic

    p = run.recipe.ppo
    actor = run.actor
    if actor is None:
        raise RuntimeError("train_ppo: the run has no actor (build it before the PPO phase)")
    model = get_model(actor)
    critic = PrivilegedValue(actor).to(model.bos.device) if p.privileged_critic else make_critic(actor)
    # Training-only weights, saved with the optimizers (checkpoints of the policy never hold them).
    extra: dict[str, torch.nn.Module] = {"privileged_value": critic.embed} if p.privileged_critic else {}
    if p.privileged_aux:
        features = make_critic(actor, features=True)
        extra["privileged_probe"] = torch.nn.Linear(model.cfg.d_model, len(PRIVILEGED_KEYS)).to(model.bos.device)
    head_params = list(model.backbone.value_head.parameters())
    value_ids = {id(x) for x in head_params}
    trunk_params = [x for x in model.parameters() if id(x) not in value_ids]
    value_params = head_params + [x for m in extra.values() for x in m.parameters()]
    opt = torch.optim.AdamW([{"params": trunk_params, "lr": p.lr}, {"params": value_params, "lr": p.critic_lr}],
                            weight_decay=0.0)
    critic_opt = torch.optim.AdamW(value_params, lr=p.critic_lr, weight_decay=0.0)
    optimizers = {"ppo": opt, "ppo_critic": critic_opt}
    run.restore("ppo", optimizers=optimizers, modules=extra)
    ref = None
    if p.kl_to_bc:
        ref = compact_agent.load(run.out / "checkpoints" / "bc").to(model.bos.device)  # the frozen BC policy
        for x in ref.parameters():
            x.requires_grad_(False)
        get_module(ref).temperature = p.temperature
    get_module(actor).temperature = p.temperature
    loss_mod = ClipPPOLoss(actor, critic, clip_epsilon=p.clip, entropy_coeff=p.entropy, critic_coeff=p.critic_coef,
                           normalize_advantage=True, loss_critic_type="smooth_l1")

    done_frames = run.state["ppo_frames"]
    it = run.state["ppo_iter"]
    seed = ppo_seed(run.recipe.seed, it)  # inside the ppo seed range, apart from every evaluation seed
    dev = model.bos.device  # envs step on the CPU; the policy and the stored batch live with the model
    kwargs = dict(auto_register_policy_transforms=False, exploration_type=ExplorationType.RANDOM)
    if p.backend == "ray":
        env = None
        collector = make_ray_collector(run.recipe.env, actor, seed, p, p.frames - done_frames, kwargs)
    else:
        env = make_train_env(run.recipe.env, actor, seed=seed, max_steps=p.max_episode_steps,
                             env_kwargs=train_env_kwargs(p), envs=p.envs, workers=p.env_workers,
                             teacher=p.teacher, privileged=reads_privileged(p))
        collector = Collector(env, actor, frames_per_batch=p.frames_per_batch, total_frames=p.frames - done_frames,
                              policy_device=dev, env_device="cpu", storing_device=dev, **kwargs)
    # Rows of a batch: one per env copy and collector (RayCollector stacks its collectors' batches).
    n_rows = len(run.recipe.env) * p.envs * p.collectors
    if p.val_episodes and "ppo_best" not in run.metrics:  # BC is the first candidate: PPO must beat it
        _select(run, run.out / "checkpoints" / "bc", 0, optimizers=optimizers, modules=extra)
    bar = run.logger.bar(p.frames, f"ppo {run.recipe.variant}", initial=done_frames)
    t_phase, c_phase = time.perf_counter(), time.process_time()
    try:
        for data in collector:
            t0 = time.perf_counter()
            if data.batch_dims == 1:
                data = data.unsqueeze(0)
            data = data.reshape(n_rows, -1) if data.shape[0] != n_rows else data
            stats = _episode_stats(data)
            nxt = data["next"]
            truncs = int((nxt["done"] & ~nxt["terminated"]).reshape(data.shape[0], -1).sum(-1).max())
            # One slot per internal truncation plus one for the batch's last step (whose next entry
            # is not the following row); fewer slots would mask samples out (measured).
            gae = GAE(gamma=p.gamma, lmbda=p.lmbda, value_network=critic, shifted=True,
                      shifted_budget=truncs + 1)
            data = data.exclude("state_value")
            model.eval()
            with torch.no_grad(), set_recurrent_mode(True):
                gae(data)
            valid = data.get("shifted_valid", None)
            if valid is not None and not bool(valid.all()):
                raise RuntimeError("GAE dropped samples: the shifted budget was too small")
            warmup = it < p.critic_warmup_iters
            slices = _slices(data, p.slice_len)
            per_mb = p.minibatch // p.slice_len
            model.train()
            logs: dict[str, list[float]] = {}
            for _ in range(p.epochs):
                perm = torch.randperm(slices.shape[0])
                for start in range(0, slices.shape[0], per_mb):
                    mb = slices[perm[start:start + per_mb]].clone()
                    with set_recurrent_mode(True):
                        losses = loss_mod(mb)
                    if p.privileged_aux:
                        # During the warm-up only the probe learns (the trunk's gradients are dropped): a linear
                        # probe of the BC memory, whose accuracies say how well that memory tells the cases apart.
                        with set_recurrent_mode(True):
                            feats = features(mb.select(*features.in_keys).clone())["critic_features"]
                        aux = privileged_aux_terms(extra["privileged_probe"](feats), mb[PRIVILEGED_KEYS[0]],
                                                   mb["ego"][..., 0])
                        aux_loss = p.privileged_aux * aux["bce"]
                        logs.setdefault("aux_stopped_frac", []).append(float(aux["frac"]))
                        if bool(aux["frac"] > 0):
                            logs.setdefault("aux_bce", []).append(float(aux["bce"].detach()))
                        for k in ("acc_clear", "acc_blocked"):
                            if not bool(torch.isnan(aux[k])):
                                logs.setdefault(f"aux_{k}", []).append(float(aux[k]))
                    if warmup:
                        loss = losses["loss_critic"]
                    else:
                        loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                        if ref is not None or p.teacher:
                            with set_recurrent_mode(True):
                                cur = actor(mb.select(*actor.in_keys).clone())["logits"]
                        if ref is not None:
                            with torch.no_grad(), set_recurrent_mode(True):
                                ref_logits = ref(mb.select(*ref.in_keys).clone())["logits"]
                            kl = _kl_categorical(cur, ref_logits).mean()
                            loss = loss + p.kl_to_bc * kl
                            logs.setdefault("kl_to_bc", []).append(float(kl.detach()))
                        if p.teacher:
                            counted = True
                            if p.teacher_target == "depart":
                                ce, agree, frac = depart_terms(cur, mb[TEACHER_KEY], mb["ego"][..., 0])
                                logs.setdefault("teacher_stopped_frac", []).append(float(frac))
                                counted = bool(frac > 0)  # a minibatch without stopped steps has no decision
                            else:
                                ce, agree = teacher_terms(cur, mb[TEACHER_KEY])
                            loss = loss + p.teacher_coef * ce
                            if counted:
                                logs.setdefault("teacher_ce", []).append(float(ce.detach()))
                                logs.setdefault("teacher_agree", []).append(float(agree))
                    if p.privileged_aux:
                        loss = loss + aux_loss
                    o = critic_opt if warmup else opt
                    o.zero_grad(set_to_none=True)
                    loss.backward()
                    params = value_params if warmup else [*trunk_params, *value_params]
                    gn = torch.nn.utils.clip_grad_norm_(params, p.grad_clip)
                    o.step()
                    model.zero_grad(set_to_none=True)  # the warm-up leaves trunk gradients behind
                    for k in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction",
                              "kl_approx", "ESS"):
                        if k in losses.keys():
                            logs.setdefault(k, []).append(float(losses[k].detach().mean()))
                    logs.setdefault("grad_norm", []).append(float(gn))
            frames = data.numel()
            done_frames += frames
            it += 1
            run.state["ppo_frames"] = done_frames
            run.state["ppo_iter"] = it
            rec = {k: sum(v) / len(v) for k, v in logs.items()}
            rec.update(stats, frames=done_frames, critic_warmup=warmup, update_s=time.perf_counter() - t0,
                       advantage_std=float(data["advantage"].std()), value_mean=float(data["state_value"].mean()))
            run.logger.log("ppo", it, rec)
            run.metrics["ppo_last"] = rec
            bar.update(frames)
            bar.set_postfix(succ=f"{rec.get('success_rate', float('nan')):.2f}", warm=warmup)
            ckpt = run.save(f"ppo-{it:06d}", "ppo", optimizers=optimizers, modules=extra)
            if p.val_episodes and (it % p.val_every == 0 or done_frames >= p.frames):
                _select(run, ckpt, it, optimizers=optimizers, modules=extra)
            collector.update_policy_weights_()
    finally:
        get_module(actor).temperature = 1.0
        bar.close()
        collector.shutdown()
        if env is not None and not env.is_closed:  # the collector closes a ParallelEnv itself
            env.close()
    run.logger.log("ppo", it, {"phase_wall_s": time.perf_counter() - t_phase,
                               "phase_cpu_s": time.process_time() - c_phase})
