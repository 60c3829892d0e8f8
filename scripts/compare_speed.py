"""BC step time and PPO frames/s of whichever compact_agent is first on the path: before/after in one run.

    git worktree add ../before <old commit>
    for tree in ../before .; do PYTHONPATH=$tree:$tree/envs python scripts/compare_speed.py $tree; done

Uses only APIs that the releases before and after the training-speed changes share: the recipe's model, a
synthetic BC batch of its shape, one PPO batch of 256 frames and one recurrent-mode ClipPPOLoss pass over it.
Prints one JSON line.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import gymnasium as gym
import memdrive  # noqa: F401  (registers the ids)
import torch
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss

from compact_agent.model.backbone import compute_bc_loss
from compact_agent.policy.actor import get_model, make_actor, make_critic
from compact_agent.train.bc import make_optimizer
from compact_agent.train.ppo import slices as _slices
from compact_agent.train.ppo_envs import make_train_env
from compact_agent.train.recipe import load_recipe, model_config


def main() -> int:
    """Time the BC step (median of 5) and one PPO batch; print JSON."""
    torch.set_num_threads(1)
    recipe = load_recipe(Path(__file__).resolve().parents[1] / "recipes" / "occluded_crossing.yaml")
    torch.manual_seed(0)
    actor = make_actor(gym.make(recipe.env[0]), recipe.variant, model_config(recipe))
    model = get_model(actor)
    cfg = model.cfg
    b, length = 16, 80
    g = torch.Generator().manual_seed(0)
    pos = torch.arange(length)[None]
    batch = TensorDict({
        "ego": torch.randn(b, length, cfg.ego_dim, generator=g),
        "objects": torch.rand(b, length, cfg.n_objects, cfg.object_dim, generator=g),
        "grid": (torch.rand(b, length, *cfg.grid_shape, generator=g) > 0.7).float(),
        "is_init": (pos == 0).expand(b, length).clone(),
        "loss_mask": (torch.arange(b) % 2 == 0)[:, None] | (pos >= cfg.span - 1),
        "traj_tokens": torch.stack([torch.randint(0, cfg.n_accel_bins, (b, length, cfg.horizon), generator=g),
                                    torch.randint(0, cfg.n_curv_bins, (b, length, cfg.horizon), generator=g)],
                                   -1).flatten(-2)}, [b, length])
    opt = make_optimizer(model, 1e-4, 0.01)
    model.train()

    def step() -> None:
        out = compute_bc_loss(model, batch, action_weight=1.0)
        out.pop("codebook", None)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()

    for _ in range(2):
        step()
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        step()
        times.append(time.perf_counter() - t0)

    model.eval()
    frames = 256
    col = Collector(make_train_env(recipe.env, actor, seed=0), actor, frames_per_batch=frames, total_frames=frames,
                    auto_register_policy_transforms=False, exploration_type=ExplorationType.RANDOM)
    t0 = time.perf_counter()
    data = next(iter(col))
    collect_s = time.perf_counter() - t0
    col.shutdown()
    data = (data.unsqueeze(0) if data.batch_dims == 1 else data).exclude("state_value")
    data["advantage"] = torch.randn(*data.shape, 1)
    data["value_target"] = torch.randn(*data.shape, 1)
    slices = _slices(data, 16)
    loss_mod = ClipPPOLoss(actor, make_critic(actor), normalize_advantage=True)
    model.train()
    t0 = time.perf_counter()
    for s in range(0, slices.shape[0], 16):
        with set_recurrent_mode(True):
            losses = loss_mod(slices[s:s + 16].clone())
        (losses["loss_objective"] + losses["loss_critic"]).backward()
    update_s = time.perf_counter() - t0
    print(json.dumps({"tree": sys.argv[1] if len(sys.argv) > 1 else ".", "bc_step_s": statistics.median(times),
                      "collect_fps": frames / collect_s, "update_fps": frames / update_s}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
