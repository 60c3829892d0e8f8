"""Train stable-baselines3 baselines on a memdrive env, for `compact-agent bench suite --policies sb3:PATH`.

    python -m compact_agent.experiments.sb3_baselines --env memdrive/OccludedCrossing-v0 --algo ppo \
        --timesteps 50000 --seed 0 --out runs/sb3/occluded_ppo.zip

Settings follow highway-env's own `scripts/sb3_highway_{ppo,dqn}.py` (rl-baselines3-zoo has none for
intersections): PPO pi/vf [256, 256], lr 5e-4, batch 64, 10 epochs, 128 steps per env per rollout; DQN
[256, 256], lr 5e-4, buffer 15000, learning_starts 200, batch 32, target update every 50 steps.
RecurrentPPO (no highway-env script) uses the PPO settings plus a 128-unit LSTM, but 64 steps per env
per rollout, one minibatch of all of them and 4 epochs (sb3-contrib's step-by-step LSTM backward is ~10x
slower per minibatch than the MLP's on this CPU). One deliberate change:
gamma defaults to 0.99, not highway-env's 0.8. highway-env decides at 1 Hz with a dense per-step reward;
memdrive decides at 4 Hz and pays its main reward (+1 arrive, -1 collision) at the end of 30-140 step
episodes, where 0.8**40 ~ 1e-4 would make it invisible. `--gamma 0.8` reproduces the original.

The model zip is written atomically (a killed run never leaves a truncated zip at PATH) with a
`PATH.json` sidecar: settings, timesteps, wall time, training steps/s and the last episodes' returns.

Long runs: `--checkpoint-every N` trains in segments of N steps (rounded up to whole rollouts) and after each
writes `PATH.ckpt.safetensors` (policy and optimizer tensors, counters and settings as JSON in the header;
nothing is unpickled when it is read). `--resume` continues from it: the same settings are required, a
larger `--timesteps` extends the run. Uninterrupted segments train exactly as one `learn()` call. A resumed
run starts fresh episodes (envs and RNGs seeded with seed + the steps done), so it is not bit-identical to
an uninterrupted one; the sidecar lists where it resumed. PPO and RecurrentPPO only: DQN's replay buffer is
not saved.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compact_agent.checks import require_int

if TYPE_CHECKING:  # typing only: stable-baselines3 is an optional extra, imported lazily
    from stable_baselines3.common.base_class import BaseAlgorithm

ALGOS: tuple[str, ...] = ("ppo", "recurrent-ppo", "dqn")
EXTRACTORS: tuple[str, ...] = ("flatten", "memdrive")
RESUMABLE: tuple[str, ...] = ("ppo", "recurrent-ppo")
# algo -> (SB3 class name, policy)
_CLASSES: dict[str, tuple[str, str]] = {"ppo": ("PPO", "MultiInputPolicy"),
                                        "recurrent-ppo": ("RecurrentPPO", "MultiInputLstmPolicy"),
                                        "dqn": ("DQN", "MultiInputPolicy")}


def default_hyperparams(algo: str, n_envs: int) -> dict[str, Any]:
    """Constructor kwargs (highway-env's sb3 script settings, gamma 0.99) for `algo` with `n_envs` envs."""
    if algo in ("ppo", "recurrent-ppo"):
        # highway-env: n_steps = batch_size * 12 // n_cpu with 6 CPUs -> 128 per env.
        params: dict[str, Any] = {
            "n_steps": 128,
            "batch_size": 64,
            "n_epochs": 10,
            "learning_rate": 5e-4,
            "gamma": 0.99,
            "policy_kwargs": {"net_arch": {"pi": [256, 256], "vf": [256, 256]}},
        }
        if algo == "recurrent-ppo":
            params["policy_kwargs"]["lstm_hidden_size"] = 128
            # sb3-contrib unrolls the LSTM step by step in Python and backpropagates each minibatch through
            # the whole unroll: highway-env's 10 epochs x batch 64 measured 13 steps/s here. Shorter rollouts
            # (64 per env, truncated BPTT of 16 s) in one minibatch of 4 x 64, 4 epochs, cost ~4x less.
            params["n_steps"] = 64
            params["n_epochs"] = 4
            params["batch_size"] = 64 * n_envs
        return params
    if algo == "dqn":
        return {
            "learning_rate": 5e-4,
            "buffer_size": 15000,
            "learning_starts": 200,
            "batch_size": 32,
            "gamma": 0.99,
            "train_freq": 1,
            "gradient_steps": 1,
            "target_update_interval": 50,
            "policy_kwargs": {"net_arch": [256, 256]},
        }
    raise ValueError(f"algo {algo!r}: expected one of {list(ALGOS)}")


def _check_tensorboard(tensorboard_log: str | None) -> None:
    # SB3 raises only at learn(), after building everything; fail before any work instead.
    if tensorboard_log is not None and importlib.util.find_spec("tensorboard") is None:
        raise ValueError(
            f"--tensorboard-log {tensorboard_log!r}: tensorboard is not installed; drop the option or install it"
        )


def checkpoint_path(out: str | Path) -> Path:
    """Where `train_baseline` keeps the resumable state of the run that saves its model at `out`."""
    return Path(out).with_suffix(".ckpt.safetensors")


def _settings(env_id: str, algo: str, seed: int, n_envs: int, extractor: str, params: dict[str, Any]) -> dict[str, Any]:
    # What must match for a checkpoint to continue: everything but the step budget.
    return {"env": env_id, "algo": algo, "seed": seed, "n_envs": n_envs, "extractor": extractor,
            "hyperparams": {k: v for k, v in params.items() if k != "policy_kwargs"},
            "policy_kwargs": {k: (v.__name__ if isinstance(v, type) else v)
                              for k, v in params["policy_kwargs"].items()}}


def _save_checkpoint(path: Path, model: BaseAlgorithm, state: dict[str, Any]) -> None:
    from safetensors.torch import save_file

    from compact_agent.io import atomic_path
    from compact_agent.train.checkpoint import flatten_optimizers

    # Clones: SB3 policies share their features extractor between actor and critic, safetensors refuses aliases.
    tensors = {f"policy.{k}": v.detach().cpu().contiguous().clone() for k, v in model.policy.state_dict().items()}
    opt_tensors, layout = flatten_optimizers({"policy": model.policy.optimizer})
    tensors.update(opt_tensors)
    header = {**state, "optimizer_layout": layout}
    with atomic_path(path, suffix=".safetensors") as tmp:
        save_file(tensors, str(tmp), metadata={"state": json.dumps(header)})


def _load_checkpoint(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(state JSON, tensors) of a checkpoint; a file that is not one raises ValueError naming it."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as exc:  # safetensors raises its own error types for a damaged file
        raise ValueError(f"checkpoint {str(path)!r} cannot be read ({exc}); delete it to start again") from exc
    if "state" not in meta:
        raise ValueError(f"checkpoint {str(path)!r}: no training state in its header; delete it to start again")
    return json.loads(meta["state"]), tensors


def _restore(model: BaseAlgorithm, state: dict[str, Any], tensors: dict[str, Any]) -> None:
    from collections import deque

    from compact_agent.train.checkpoint import unflatten_optimizer

    model.policy.load_state_dict({k[len("policy."):]: v for k, v in tensors.items() if k.startswith("policy.")})
    model.policy.optimizer.load_state_dict(unflatten_optimizer("policy", state["optimizer_layout"]["policy"], tensors))
    model.num_timesteps = int(state["num_timesteps"])
    model._n_updates = int(state["n_updates"])
    # learn(reset_num_timesteps=False) keeps a buffer it finds, so the "last 100 episodes" span the resume.
    model.ep_info_buffer = deque(state["ep_info"], maxlen=model._stats_window_size)
    model.ep_success_buffer = deque(maxlen=model._stats_window_size)  # memdrive infos carry no `is_success`


def _check_arguments(env_id: str, algo: str, timesteps: int, seed: int, out: str | Path, n_envs: int,
                     extractor: str, tensorboard_log: str | None, threads: int | None, checkpoint_every: int | None,
                     resume: bool) -> Path:
    """train_baseline's argument checks (one-line errors before any training); sets torch's thread count to
    `threads`; return `out` as a Path."""
    import torch

    from compact_agent.runners.rollout import make_env

    if algo not in ALGOS:
        raise ValueError(f"algo {algo!r}: expected one of {list(ALGOS)}")
    if extractor not in EXTRACTORS:
        raise ValueError(f"extractor {extractor!r}: expected one of {list(EXTRACTORS)}")
    require_int("timesteps", timesteps, 1)
    require_int("n_envs", n_envs, 1)
    require_int("seed", seed, 0)
    out = Path(out)
    if out.suffix != ".zip":
        raise ValueError(f"out {str(out)!r}: expected a path ending in .zip (SB3 appends .zip otherwise)")
    if checkpoint_every is not None:
        require_int("checkpoint_every", checkpoint_every, 1)
    if (checkpoint_every is not None or resume) and algo not in RESUMABLE:
        raise ValueError(f"algo {algo!r}: checkpoints and --resume are for {list(RESUMABLE)} "
                         "(DQN's replay buffer is not saved)")
    _check_tensorboard(tensorboard_log)
    if threads is not None:
        require_int("threads", threads, 1)
        # Small MLP updates on a shared 2-core CPU: extra intra-op threads measured ~15x slower, not faster.
        torch.set_num_threads(threads)
    make_env(env_id).close()  # an unknown id fails here with the list of known ones
    return out


def _start_state(ckpt: Path, settings: dict[str, Any], resume: bool
                 ) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """(state, tensors) to start from: a fresh state, or the checkpoint's when resuming (its settings must equal
    this run's); a checkpoint without `resume` is refused."""
    state: dict[str, Any] = {"settings": settings, "num_timesteps": 0, "n_updates": 0, "wall_s": 0.0,
                             "ep_info": [], "resumed_at": []}
    tensors: dict[str, Any] | None = None
    if ckpt.exists():
        if not resume:
            raise ValueError(f"checkpoint {str(ckpt)!r} exists: pass --resume to continue it, or delete it")
        state, tensors = _load_checkpoint(ckpt)
        for key, value in settings.items():
            if state["settings"].get(key) != value:
                raise ValueError(f"checkpoint {str(ckpt)!r} was trained with {key}={state['settings'].get(key)!r}, "
                                 f"this run asks for {value!r}; use another --out or delete the checkpoint")
        state["resumed_at"].append(state["num_timesteps"])
    return state, tensors


def _segment_steps(timesteps: int, checkpoint_every: int | None, params: Mapping[str, Any], n_envs: int) -> int:
    """Steps per learn() call: all of them, or `checkpoint_every` rounded up to whole rollouts, so that the
    segments train exactly as one learn() call would."""
    if checkpoint_every is None:
        return timesteps
    rollout = params["n_steps"] * n_envs
    return -(-checkpoint_every // rollout) * rollout


def _learn(model: Any, timesteps: int, segment: int, fresh: bool, checkpoint_every: int | None, ckpt: Path,
           state: dict[str, Any], wall_before: float, start: float, verbose: int) -> None:
    """model.learn() in segments of `segment` steps up to `timesteps`, saving a checkpoint after each one when
    `checkpoint_every` is set (`start`: when this process began training, for the recorded wall time)."""
    while model.num_timesteps < timesteps:
        model.learn(total_timesteps=min(segment, timesteps - model.num_timesteps), progress_bar=False,
                    reset_num_timesteps=fresh)
        fresh = False
        if checkpoint_every is not None:
            state.update(num_timesteps=int(model.num_timesteps), n_updates=int(model._n_updates),
                         wall_s=wall_before + time.perf_counter() - start,
                         ep_info=[{k: float(v) for k, v in ep.items()} for ep in model.ep_info_buffer])
            _save_checkpoint(ckpt, model, state)
            if verbose:
                recent = [ep["r"] for ep in state["ep_info"]]
                print(f"checkpoint {model.num_timesteps}/{timesteps} steps, {state['wall_s']:.0f} s, "
                      f"mean return {np.mean(recent) if recent else float('nan'):+.3f}", file=sys.stderr)


def train_baseline(
    env_id: str,
    algo: str,
    timesteps: int,
    seed: int,
    out: str | Path,
    n_envs: int = 4,
    gamma: float | None = None,
    extractor: str = "flatten",
    tensorboard_log: str | None = None,
    verbose: int = 1,
    threads: int | None = 1,
    checkpoint_every: int | None = None,
    resume: bool = False,
) -> dict[str, Any]:
    """Train one SB3 baseline on `env_id`, save it atomically at `out` (.zip); return the sidecar metadata."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env

    from compact_agent.io import atomic_path, write_json
    from compact_agent.runners.rollout import make_env
    from compact_agent.runners.sb3 import MemDriveExtractor, algo_class

    out = _check_arguments(env_id, algo, timesteps, seed, out, n_envs, extractor, tensorboard_log, threads,
                           checkpoint_every, resume)

    params = default_hyperparams(algo, n_envs)
    if gamma is not None:
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma!r}: expected 0 < gamma <= 1")
        params["gamma"] = float(gamma)
    settings = _settings(env_id, algo, seed, n_envs, extractor, params)
    ckpt = checkpoint_path(out)
    state, tensors = _start_state(ckpt, settings, resume)
    done, wall_before = int(state["num_timesteps"]), float(state["wall_s"])
    if extractor == "memdrive":
        params["policy_kwargs"]["features_extractor_class"] = MemDriveExtractor
    # A resumed run plays new episodes: seeding with the steps done keeps it from replaying the first ones.
    run_seed = seed + done
    # DummyVecEnv: the 2 shared cores gain little from subprocess envs and the policy update dominates.
    vec_env = make_vec_env(lambda: make_env(env_id), n_envs=n_envs, seed=run_seed)
    cls, policy = _CLASSES[algo]
    model = algo_class(cls)(policy, vec_env, seed=run_seed, verbose=verbose, device="cpu",
                            tensorboard_log=tensorboard_log, **params)
    if tensors is not None:
        _restore(model, state, tensors)
    segment = _segment_steps(timesteps, checkpoint_every, params, n_envs)
    start = time.perf_counter()
    _learn(model, timesteps, segment, tensors is None, checkpoint_every, ckpt, state, wall_before, start, verbose)
    wall = wall_before + time.perf_counter() - start
    with atomic_path(out, suffix=".zip") as tmp:
        model.save(str(tmp))
    returns = [float(ep["r"]) for ep in model.ep_info_buffer or []]
    meta = {
        "env": env_id,
        "algo": algo,
        "timesteps": int(model.num_timesteps),
        "requested_timesteps": timesteps,
        "seed": seed,
        "n_envs": n_envs,
        "extractor": extractor,
        "torch_threads": torch.get_num_threads(),
        "hyperparams": settings["hyperparams"],
        "policy_kwargs": settings["policy_kwargs"],
        "wall_s": wall,
        # This process's rate: the segments before a resume may have run on a differently loaded machine.
        "steps_per_s": (model.num_timesteps - done) / (wall - wall_before) if model.num_timesteps > done else None,
        "last_episodes": len(returns),
        "last_mean_return": float(np.mean(returns)) if returns else None,
        "checkpoint_every": checkpoint_every,
        "resumed_at": state["resumed_at"],
        "python": platform.python_version(),
    }
    write_json(out.with_suffix(".zip.json"), meta)
    vec_env.close()
    return meta


def build_parser() -> argparse.ArgumentParser:
    """Command-line arguments of `python -m compact_agent.experiments.sb3_baselines`."""
    p = argparse.ArgumentParser(prog="python -m compact_agent.experiments.sb3_baselines", description=__doc__.split("\n")[0])
    p.add_argument("--env", required=True, help="memdrive env id, e.g. memdrive/OccludedCrossing-v0")
    p.add_argument("--algo", required=True, choices=ALGOS)
    p.add_argument("--timesteps", type=int, required=True, help="environment steps to train for")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="model path, ending in .zip")
    p.add_argument("--n-envs", type=int, default=4, help="DummyVecEnv sub-envs (default 4)")
    p.add_argument("--gamma", type=float, default=None, help="discount (default 0.99; highway-env uses 0.8)")
    p.add_argument("--extractor", choices=EXTRACTORS, default="flatten",
                   help="flatten: SB3's CombinedExtractor; memdrive: compact_agent.runners.sb3.MemDriveExtractor")
    p.add_argument("--tensorboard-log", default=None, help="TensorBoard dir (needs tensorboard installed)")
    p.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    p.add_argument("--quiet", action="store_true", help="no SB3 training log")
    p.add_argument("--checkpoint-every", type=int, default=None, metavar="N",
                   help="save a resumable checkpoint (PATH.ckpt.safetensors) every N steps (PPO, RecurrentPPO)")
    p.add_argument("--resume", action="store_true", help="continue from the checkpoint beside --out if there is one")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: train, save, print the sidecar metadata; bad input -> one line on stderr, exit 2."""
    args = build_parser().parse_args(argv)
    try:
        meta = train_baseline(
            args.env, args.algo, args.timesteps, args.seed, args.out, n_envs=args.n_envs, gamma=args.gamma,
            extractor=args.extractor, tensorboard_log=args.tensorboard_log, verbose=0 if args.quiet else 1,
            threads=args.threads, checkpoint_every=args.checkpoint_every, resume=args.resume,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(meta, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
