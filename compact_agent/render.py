"""Render episodes of a policy to a GIF: `compact-agent render`."""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from compact_agent.checks import require_int
from compact_agent.io import atomic_path
from compact_agent.rollout import PolicySpec, make_env, resolve_policy, to_env_action


def render_episodes(
    env_id: str,
    policy_name: PolicySpec,
    seed: int,
    episodes: int = 1,
    env_kwargs: Mapping[str, Any] | None = None,
) -> tuple[list[np.ndarray], float]:
    """RGB frames of `episodes` episodes (seeds seed, seed+1, ...) and the env's frames per second."""
    require_int("episodes", episodes, 1)
    env = make_env(env_id, env_kwargs, render_mode="rgb_array")
    try:
        policy = resolve_policy(policy_name, env)
        frames: list[np.ndarray] = []
        for i in range(episodes):
            obs, _ = env.reset(seed=seed + i)
            env.action_space.seed(seed + i)
            policy.reset()
            frames.append(_frame(env.render()))
            done = False
            while not done:
                obs, _, terminated, truncated, _ = env.step(to_env_action(policy.act(obs), env.action_space))
                frames.append(_frame(env.render()))
                done = terminated or truncated
        fps = float(env.metadata.get("render_fps") or 4)
    finally:
        env.close()
    return frames, fps


def _frame(image: Any) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4):
        raise ValueError(f"env.render() returned shape {arr.shape}: expected an RGB(A) image (H, W, 3|4)")
    return arr[:, :, :3].astype(np.uint8)


def write_gif(path: str | os.PathLike, frames: list[np.ndarray], fps: float) -> Path:
    """Write frames as a looping GIF atomically (temporary file in the same folder, then os.replace)."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix.lower() != ".gif":
        raise ValueError(f"--out {path}: expected a .gif file name")
    if not frames:
        raise ValueError("write_gif: expected at least one frame")
    with atomic_path(path, suffix=".gif") as tmp:
        # Pillow's GIF writer takes the frame duration in milliseconds.
        imageio.mimsave(tmp, list(frames), format="GIF", duration=1000.0 / fps, loop=0)  # type: ignore[arg-type]
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `compact-agent render`."""
    parser.add_argument("--env", required=True, help="env id, e.g. memdrive/AllWayStop-v0")
    parser.add_argument("--policy", required=True, help="policy name, checkpoint:PATH, pretrained:NAME, sb3:PATH or module:factory")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes, one after another (default 1)")
    parser.add_argument("--out", required=True, metavar="FILE.gif", help="GIF to write")


def run(args: argparse.Namespace) -> int:
    """Run `compact-agent render`."""
    if not str(args.out).lower().endswith(".gif"):
        raise ValueError(f"--out {args.out}: expected a .gif file name")
    frames, fps = render_episodes(args.env, args.policy, args.seed, args.episodes)
    path = write_gif(args.out, frames, fps)
    print(f"wrote {path} ({len(frames)} frames at {fps:g} fps)")
    return 0
