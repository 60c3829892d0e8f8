"""Render episodes of one or two policies to an annotated GIF: `compact-agent render`.

Each frame is memdrive's top view at `--size` px (default 512) with what a viewer needs to judge a decision:
the vehicles the ego cannot see drawn as ghosts where they really are, the stop (or hold) line the ego must
respect, and a text panel with the policy, the time, the ego's speed, the action chosen at this step and
the step's events (full stop registered, departed over the line, right of way, violation, collision,
arrival). With two `--policy` options the two policies run on the same seeds and their frames are put side
by side (the shorter episode holds its last frame).
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from compact_agent.checks import require_int
from compact_agent.io import atomic_path
from compact_agent.runners.rollout import PolicySpec, make_env, policy_label, resolve_policy, to_env_action

if TYPE_CHECKING:
    import gymnasium as gym

PANEL_H = 76  # px of text under each top view
GHOST = (230, 60, 200)
STOP_RED = (220, 40, 40)
DEFAULT_SIZE = 512
# Env state flags whose rise is an event, and how a viewer reads it.
_FLAG_EVENTS: tuple[tuple[str, str], ...] = (
    ("right_of_way", "right of way"), ("ego_entered", "departed (crossed the line)"),
    ("roll_through", "ROLL-THROUGH"), ("violation", "VIOLATION"), ("crashed", "COLLISION"), ("arrived", "arrived"),
)


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # Pillow >= 10.1: a scalable font, readable at any size
    except TypeError:  # an older Pillow: its fixed bitmap font
        return ImageFont.load_default()


def _flags(u: gym.Env) -> dict[str, bool]:
    flags = {k: bool(getattr(u, k, False)) for k, _ in _FLAG_EVENTS}
    flags["stopped"] = getattr(u, "ego_t_stop", None) is not None
    return flags


def step_events(before: Mapping[str, bool], after: Mapping[str, bool]) -> list[str]:
    """The events of one step: the env flags that rose between `before` and `after` (`_flags`)."""
    out = ["full stop at the line"] if after.get("stopped") and not before.get("stopped") else []
    return out + [text for key, text in _FLAG_EVENTS if after.get(key) and not before.get(key)]


class _Annotator:
    """Draws ghosts, the stop line and the text panel on one env's frames."""

    def __init__(self, env: Any, title: str) -> None:
        from memdrive.render import HALF_EXTENT

        self.u = env.unwrapped
        self.title = title
        self.extent = HALF_EXTENT
        self.font = _font(15)
        self.small = _font(12)
        self.line: tuple[np.ndarray, float] | None = None
        self.last_event = ""

    def start(self) -> None:
        """At reset: where the ego's stop/hold line is (the approach is straight up to it)."""
        u = self.u
        self.line = u.ego_route.pose(u.s_target) if getattr(u, "ego_route", None) is not None else None
        self.last_event = ""

    def _px(self, x: float, y: float, size: int) -> tuple[float, float]:
        return (x + self.extent) / (2 * self.extent) * size, (self.extent - y) / (2 * self.extent) * size

    def _box(self, cx: float, cy: float, h: float, length: float, width: float, size: int) -> list[tuple[float, float]]:
        c, s = np.cos(h), np.sin(h)
        corners = [(length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2), (-length / 2, width / 2)]
        return [self._px(cx + a * c - b * s, cy + a * s + b * c, size) for a, b in corners]

    def frame(self, image: np.ndarray, speed: float, action: int | np.ndarray | None, events: list[str], t: float) -> np.ndarray:
        """The annotated frame: top view with overlays above the text panel."""
        from PIL import Image, ImageDraw

        size = image.shape[1]
        top = Image.fromarray(image).convert("RGBA")
        over = Image.new("RGBA", top.size, (0, 0, 0, 0))
        d = ImageDraw.Draw(over)
        u = self.u
        if self.line is not None:
            (lx, ly), lh = self.line
            # A bar across the ego's lane at the line, with its kind written beside it.
            pts = self._box(float(lx), float(ly), lh, 0.8, 4.0, size)
            d.polygon(pts, fill=(*STOP_RED, 220) if u.stop_required else (255, 200, 40, 220))
            x0, y0 = max(p[0] for p in pts) + 4, min(p[1] for p in pts) - 2
            d.text((x0, y0), "STOP" if u.stop_required else "HOLD", fill=(255, 255, 255, 255), font=self.small)
        visible = u.visible_mask()
        for k, v in enumerate(u.vehicles):
            if k == 0 or not v.active or visible[k] or v.occludes:
                continue
            # A hidden vehicle: translucent where it really is; the policy never saw it this step.
            pts = self._box(float(u.xy[k, 0]), float(u.xy[k, 1]), float(u.heading[k]), v.length, v.width, size)
            d.polygon(pts, fill=(*GHOST, 110), outline=(*GHOST, 255), width=2)
            tx = max(p[0] for p in pts) + 3
            tx = tx if tx < size - 48 else min(p[0] for p in pts) - 48  # left of it at the right edge
            d.text((tx, min(p[1] for p in pts) - 3), "hidden", fill=(*GHOST, 255), font=self.small)
        top = Image.alpha_composite(top, over).convert("RGB")
        out = Image.new("RGB", (size, image.shape[0] + PANEL_H), (20, 20, 24))
        out.paste(top, (0, 0))
        d = ImageDraw.Draw(out)
        y = image.shape[0] + 4
        d.text((6, y), self.title, fill=(255, 255, 255), font=self.font)
        act = "-" if action is None else _action_text(action)
        d.text((6, y + 20), f"t {t:5.2f} s   speed {speed:4.1f} m/s   action {act}", fill=(220, 220, 220), font=self.font)
        if events:
            self.last_event = f"{', '.join(events)} at {t:.2f} s"
        colour = (255, 90, 90) if any(e.isupper() for e in events) else (255, 220, 90) if events else (150, 150, 150)
        d.text((6, y + 40), f"event {', '.join(events) if events else '-'}"
               + ("" if events or not self.last_event else f"   (last: {self.last_event})"), fill=colour, font=self.font)
        return np.asarray(out, dtype=np.uint8)


def _action_text(action: int | np.ndarray) -> str:
    from memdrive import ACCEL_BINS

    a = np.asarray(action).reshape(-1)
    if a.size == 1 and float(a[0]).is_integer() and 0 <= int(a[0]) < len(ACCEL_BINS):
        return f"{int(a[0])} ({ACCEL_BINS[int(a[0])]:+.1f} m/s2)"
    return np.array2string(a, precision=2)


def render_episodes(
    env_id: str,
    policy_name: PolicySpec,
    seed: int,
    episodes: int = 1,
    env_kwargs: Mapping[str, Any] | None = None,
    size: int = DEFAULT_SIZE,
    annotate: bool = True,
) -> tuple[list[np.ndarray], float]:
    """RGB frames of `episodes` episodes (seeds seed, seed+1, ...) and the env's frames per second.

    Frames are `size` px top views; with `annotate` (the default) ghosts, the stop line and a text panel
    are drawn on them (`size` x `size + PANEL_H`).
    """
    return _render(env_id, policy_name, seed, episodes, env_kwargs, size, annotate)[0:2]


def _render(env_id: str, policy_name: PolicySpec, seed: int, episodes: int, env_kwargs: Mapping[str, Any] | None,
            size: int, annotate: bool) -> tuple[list[np.ndarray], float, list[int]]:
    require_int("episodes", episodes, 1)
    require_int("size", size, 64)
    from memdrive.scenario import MemDriveEnv

    kwargs = dict(env_kwargs or {})
    if env_id.startswith("memdrive/"):
        kwargs.setdefault("render_size", size)
    env = make_env(env_id, kwargs, render_mode="rgb_array")
    try:
        policy = resolve_policy(policy_name, env)
        # Other envs (any gymnasium id) render as they are: the overlays read memdrive's state.
        memdrive_env = isinstance(env.unwrapped, MemDriveEnv)
        ann = _Annotator(env, policy_label(policy_name)) if annotate and memdrive_env else None
        frames: list[np.ndarray] = []
        lengths = []
        for i in range(episodes):
            obs, info = env.reset(seed=seed + i)
            env.action_space.seed(seed + i)
            policy.reset()
            n0 = len(frames)
            if ann is not None:
                ann.start()
                flags = _flags(ann.u)
            frames.append(_annotated(ann, env.render(), info, None, []))
            done = False
            while not done:
                action = to_env_action(policy.act(obs), env.action_space)
                obs, _, terminated, truncated, info = env.step(action)
                events: list[str] = []
                if ann is not None:
                    new = _flags(ann.u)
                    events, flags = step_events(flags, new), new
                frames.append(_annotated(ann, env.render(), info, action, events))
                done = terminated or truncated
            lengths.append(len(frames) - n0)
        fps = float(env.metadata.get("render_fps") or 4)
    finally:
        env.close()
    return frames, fps, lengths


def _annotated(ann: _Annotator | None, image: Any, info: Mapping[str, Any], action: int | np.ndarray | None,
               events: list[str]) -> np.ndarray:
    frame = _frame(image)
    if ann is None:
        return frame
    return ann.frame(frame, float(info.get("ego_speed", 0.0)), action, events, float(info.get("time", 0.0)))


def render_side_by_side(env_id: str, policies: Sequence[PolicySpec], seed: int, episodes: int = 1,
                        env_kwargs: Mapping[str, Any] | None = None, size: int = DEFAULT_SIZE,
                        annotate: bool = True) -> tuple[list[np.ndarray], float]:
    """Frames of each policy on the same seeds, side by side (the shorter episode holds its last frame)."""
    if not policies:
        raise ValueError("policies: expected at least one policy")
    runs = [_render(env_id, p, seed, episodes, env_kwargs, size, annotate) for p in policies]
    if len(runs) == 1:
        return runs[0][0], runs[0][1]
    out: list[np.ndarray] = []
    starts = [np.concatenate([[0], np.cumsum(r[2])]) for r in runs]
    for ep in range(episodes):
        n = max(r[2][ep] for r in runs)
        for t in range(n):
            tiles = [r[0][s[ep] + min(t, r[2][ep] - 1)] for r, s in zip(runs, starts, strict=True)]
            row = np.concatenate(tiles, axis=1)
            for j in range(1, len(tiles)):
                row[:, j * tiles[0].shape[1]] = 255  # a one-pixel divider on the second tile's edge
            out.append(row)
    return out, runs[0][1]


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
    parser.add_argument("--policy", required=True, action="append",
                        help="policy name, checkpoint:PATH, pretrained:NAME, sb3:PATH or module:factory; give it "
                             "twice to put two policies side by side on the same seeds")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    parser.add_argument("--episodes", type=int, default=1, help="episodes, one after another (default 1)")
    parser.add_argument("--size", type=int, default=DEFAULT_SIZE, help=f"top view size in px (default {DEFAULT_SIZE})")
    parser.add_argument("--plain", action="store_true", help="the env's top view only: no ghosts, line or text")
    parser.add_argument("--out", required=True, metavar="FILE.gif", help="GIF to write")


def run(args: argparse.Namespace) -> int:
    """Run `compact-agent render`."""
    if not str(args.out).lower().endswith(".gif"):
        raise ValueError(f"--out {args.out}: expected a .gif file name")
    policies = args.policy if isinstance(args.policy, list) else [args.policy]  # a factory set in code
    if len(policies) > 2:
        raise ValueError(f"--policy given {len(policies)} times: expected one policy, or two side by side")
    frames, fps = render_side_by_side(args.env, policies, args.seed, args.episodes, size=args.size,
                                      annotate=not args.plain)
    path = write_gif(args.out, frames, fps)
    h, w = frames[0].shape[:2]
    print(f"wrote {path} ({len(frames)} frames of {w}x{h} px at {fps:g} fps)")
    return 0
