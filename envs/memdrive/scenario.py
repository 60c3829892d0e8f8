"""Shared base of the memdrive scenarios: fast stepping, events, observation, reward (the config: memdrive.config)."""

from __future__ import annotations

import abc
import copy
import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import memdrive.perception as P
from memdrive.config import LATE_AFTER_S, REWARDS, ConfigurableScenario, step_reward
from memdrive.vehicles import (
    B_MAX,
    LANE_WIDTH,
    V_MAX,
    RoadMap,
    Route,
    Vehicle,
    idm_accel,
    stop_accel,
)

ACCEL_BINS: tuple[float, ...] = (-6.0, -3.0, -1.5, 0.0, 1.0, 2.0, 3.0)
INFO_KEYS = ("time", "ego_speed", "line_offset", "stop_required", "right_of_way", "crashed", "violation",
             "arrived", "background_crash", "seed", "ego_x", "ego_y", "ego_heading", "scenario")

V_STOP = 0.5  # registration speed of a full stop (docs/metrics.md)
STOP_ZONE = (-3.0, 0.5)  # front bumper relative to the line (docs/metrics.md, stop zone)
ROAD_HALF = LANE_WIDTH  # roads occupy |x| <= 4 and |y| <= 4


def rect_on_road(rect: tuple[float, float, float, float]) -> bool:
    """Does an axis-aligned rectangle (x0, y0, x1, y1) overlap either road strip (|x|<=4 or |y|<=4)?"""
    x0, y0, x1, y1 = rect
    return (x0 < ROAD_HALF and x1 > -ROAD_HALF) or (y0 < ROAD_HALF and y1 > -ROAD_HALF)


class MemDriveEnv(ConfigurableScenario, gym.Env, abc.ABC):
    """Base class: a 4-way intersection on highway-env lanes with fast route-following vehicles."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}
    stop_required = True
    STOP_APPROACHES: tuple[int, ...] = (0, 1, 2, 3)  # approaches with a stop sign (for rendering)

    def __init__(self, config: Mapping[str, Any] | None = None, render_mode: str | None = None,
                 **kwargs: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode={render_mode!r}: expected None or one of {self.metadata['render_modes']}")
        self.render_mode = render_mode
        self.map = RoadMap.shared()
        self.vehicles: list[Vehicle] = []
        self.occluder_rects = np.zeros((0, 4))
        self._static_segs = np.zeros((0, 2, 2))
        self.episode_seed = 0
        self._episode_ready = False
        self._pending_config: dict[str, Any] | None = None
        self._apply_config(self.validate_config(config, **kwargs))

    @property
    def reward_terms(self) -> dict[str, float]:
        """The reward in force: its version's terms with the `reward` overrides applied."""
        return dict(self._reward)

    def _apply_config(self, config: dict[str, Any]) -> None:
        # Everything derived from the config is rebuilt here, so a configure()d change reaches all of it.
        self.config = config
        self._reward = {**REWARDS[config["reward_version"]], **(config["reward"] or {})}
        self.action_type = config["action_type"]
        self.frames = config["simulation_frequency"] // config["policy_frequency"]
        self.dt = 1.0 / config["simulation_frequency"]
        if self.action_type == "discrete":
            self.action_space: spaces.Space = spaces.Discrete(len(ACCEL_BINS))
        else:
            self.action_space = spaces.Box(-6.0, 3.0, (1,), dtype=np.float32)
        big = 1000.0
        r = config["sensor_range"] + 20.0
        vel = int(config["observation_version"] >= 1)
        self.observation_space = spaces.Dict({
            "ego": spaces.Box(np.array([0, -10, -1, -1, -big, 0], np.float32),
                              np.array([V_MAX, 10, 1, 1, big, 1], np.float32), dtype=np.float32),
            "objects": spaces.Box(np.tile(np.array([0, -r, -r, -1, -1, 0, 0] + [-V_MAX] * 2 * vel, np.float32),
                                          (P.N_OBJ, 1)),
                                  np.tile(np.array([1, r, r, 1, 1, 30, 6] + [V_MAX] * 2 * vel, np.float32),
                                          (P.N_OBJ, 1)),
                                  dtype=np.float32),
            "grid": spaces.Box(0.0, 1.0, (2, P.GRID, P.GRID), dtype=np.float32),
        })

    # ---------------------------------------------------------------- scenario hooks
    @abc.abstractmethod
    def _sample(self, rng: np.random.Generator) -> None:
        """Create self.vehicles (ego first), self.ego_route, self.s_target, occluders."""

    def _npc_walls(self, i: int) -> list[float]:
        """Scenario stop targets (front-bumper arc lengths) for NPC i this frame."""
        return []

    def _post_physics(self) -> None:
        """Scenario bookkeeping after each physics frame (stop registration, timers)."""

    @abc.abstractmethod
    def _compute_right_of_way(self) -> bool:
        """May the ego go now (privileged: the info key `right_of_way`)?"""

    @abc.abstractmethod
    def _entry_violation(self) -> bool:
        """Called when the ego's front crosses its line: did it enter out of turn / fail to yield?"""

    # ---------------------------------------------------------------- gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Start an episode; the scenario is drawn from `seed` (or from the env's generator).

        A config set by `configure()` (or passed as `options={"config": {...}}`, as in highway-env) takes
        effect here, before the episode is drawn.
        """
        super().reset(seed=seed)
        if options and options.get("config") is not None:  # highway-env's reset(options={"config": {...}})
            self.configure(options["config"])
        if self._pending_config is not None:
            self._apply_config(self._pending_config)
            self._pending_config = None
        if seed is not None:
            self.episode_seed = int(seed)
        else:
            self.episode_seed = int(self.np_random.integers(0, 2**31 - 1))
        rng = np.random.default_rng(self.episode_seed)
        self.t = 0.0
        self.steps = 0
        self.crashed = False
        self.violation = False
        self.arrived = False
        self.background_crash = False
        self.roll_through = False
        self.wait_run_s = 0.0  # seconds of the current unbroken wait with the right of way
        self.late = False  # that wait has lasted longer than LATE_AFTER_S once this episode
        self.ego_t_stop: float | None = None
        self.ego_entered = False
        self.vehicles = []
        self.occluder_rects = np.zeros((0, 4))
        self._sample(rng)
        self._spawn_params = self._describe_spawn()
        self._static_segs = P.diagonals(P.axis_rect_corners(self.occluder_rects)) if len(
            self.occluder_rects) else np.zeros((0, 2, 2))
        self._update_poses()
        self.right_of_way = self._compute_right_of_way()
        self._episode_ready = True
        self._last_visible = np.zeros(len(self.vehicles), dtype=bool)
        return self._observe(), self._info()

    def scenario_params(self) -> dict[str, Any]:
        """What this episode's seed drew (occluders, every vehicle at spawn, scenario extras), plain JSON types.

        Datasets record it per episode (`compact-agent collect`), so episodes can be filtered by case, e.g.
        OccludedCrossing's `hidden_episode` or the oncoming vehicles' `behaviour` in UnprotectedLeft.
        """
        if not getattr(self, "_episode_ready", False):
            raise RuntimeError("scenario_params() before reset(): no episode has been drawn yet")
        return copy.deepcopy(self._spawn_params)  # callers may edit theirs

    def _scenario_extra(self) -> dict[str, Any]:
        """Scenario-specific spawn facts for scenario_params (none by default)."""
        return {}

    def _describe_spawn(self) -> dict[str, Any]:
        names = {idx: f"{side}:{turn}" for (side, turn), idx in self.map.index.items()}
        vehicles = [{"route": names.get(v.route, str(v.route)),
                     "s": round(float(v.s), 3), "v": round(float(v.v), 3), "v_desired": round(float(v.v_desired), 3),
                     "kind": v.kind, "behaviour": v.behaviour, "length": float(v.length)}
                    for v in self.vehicles]
        return {"episode_seed": int(self.episode_seed),
                "occluders": [[round(float(x), 3) for x in r] for r in self.occluder_rects],
                "vehicles": vehicles, **self._scenario_extra()}

    def step(self, action: Any) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        """Apply one longitudinal decision for `frames` physics frames."""
        if not self._episode_ready:
            raise RuntimeError("call reset() before step()")
        acc = self._action_accel(action)
        was_violation, was_roll = self.violation, self.roll_through
        for _ in range(self.frames):
            self._physics(acc)
            if self.crashed or self.arrived:
                break
        self.steps += 1
        self.right_of_way = self._compute_right_of_way()
        terminated = self.crashed or self.arrived
        truncated = (not terminated) and self.t >= self.config["time_limit"] - 1e-9
        # Waiting: standing still before the line although the right of way is granted.
        waiting = self.right_of_way and self.ego.v < V_STOP and self.ego_line_offset() < STOP_ZONE[1]
        self.wait_run_s = self.wait_run_s + self.frames * self.dt if waiting else 0.0
        new_late = not self.late and self.wait_run_s > LATE_AFTER_S + 1e-9
        self.late = self.late or new_late
        reward = step_reward(self._reward, new_violation=self.violation and not was_violation,
                             new_roll_through=self.roll_through and not was_roll, crashed=self.crashed,
                             arrived=self.arrived, waiting=waiting, timed_out=truncated, new_late=new_late)
        if terminated or truncated:
            self._episode_ready = False
        return self._observe(), float(reward), bool(terminated), bool(truncated), self._info()

    def _action_accel(self, action: Any) -> float:
        if self.action_type == "discrete":
            a = int(np.asarray(action).reshape(-1)[0]) if np.ndim(action) else int(action)
            if not 0 <= a < len(ACCEL_BINS):
                raise ValueError(f"action {action!r}: expected an integer in [0, {len(ACCEL_BINS) - 1}]")
            return ACCEL_BINS[a]
        acc = float(np.asarray(action, dtype=float).reshape(-1)[0])
        if not np.isfinite(acc):
            raise ValueError(f"action {action!r}: expected a finite acceleration in [-6, 3]")
        return float(np.clip(acc, -6.0, 3.0))

    # ---------------------------------------------------------------- dynamics
    @property
    def ego(self) -> Vehicle:
        """The ego vehicle (always index 0)."""
        return self.vehicles[0]

    def ego_line_offset(self) -> float:
        """Front bumper minus the stop/hold line along the ego route (negative before it)."""
        return self.ego.front - self.s_target

    def _route(self, v: Vehicle) -> Route:
        return self.map.routes[v.route]

    def _update_poses(self) -> None:
        n = len(self.vehicles)
        self.xy = np.zeros((n, 2))
        self.heading = np.zeros(n)
        for k, v in enumerate(self.vehicles):
            self.xy[k], self.heading[k] = self.map.routes[v.route].pose(v.s)
        self.length = np.array([v.length for v in self.vehicles])
        self.width = np.array([v.width for v in self.vehicles])
        self.active = np.array([v.active for v in self.vehicles])

    def leader_gap(self, i: int) -> tuple[float, float]:
        """Gap (m) and speed of the nearest vehicle ahead of i on a shared lane (entry or exit), or inf."""
        vi = self.vehicles[i]
        ri = self.map.routes[vi.route]
        best, vl = float("inf"), 0.0
        for j, vj in enumerate(self.vehicles):
            if j == i or not vj.active:
                continue
            rj = self.map.routes[vj.route]
            gap = float("inf")
            if (rj.approach == ri.approach and ri.turn != "custom" and rj.turn != "custom"
                    and vi.s <= ri.s_line + 2.0 and vj.s > vi.s and vj.rear <= rj.s_line + 6):
                gap = vj.rear - vi.front
            elif rj.exit_dir == ri.exit_dir:
                ei, ej = vi.s - ri.s_box_exit, vj.s - rj.s_box_exit
                if ej > ei and ei > -8.0 and ej > -2.0:
                    gap = ej - vj.length / 2 - (ei + vi.length / 2)
            if gap < best:
                best, vl = gap, vj.v
        return best, vl

    def occupies(self, j: int, s_in: float, s_out: float, margin: float = 1.2) -> bool:
        """Is vehicle j inside the arc-length interval [s_in, s_out] of its own route (with margin)?"""
        vj = self.vehicles[j]
        return vj.active and vj.front > s_in - margin and vj.rear < s_out + margin

    def _occupancy_walls(self, i: int) -> list[float]:
        # NPCs never drive into a conflict zone another vehicle is in or about to enter at speed.
        vi = self.vehicles[i]
        walls = []
        for j, vj in enumerate(self.vehicles):
            if j == i or not vj.active:
                continue
            c = self._conflict(i, j)
            if c is None:
                continue
            in_i, out_i, in_j, out_j = c
            if vi.front >= in_i - 0.3:
                continue
            if self.occupies(j, in_j, out_j) or (vj.front > in_j - 3.0 and vj.v > 1.0 and vj.rear < out_j):
                walls.append(in_i - 0.8)
        return walls

    def _conflict(self, i: int, j: int) -> tuple[float, float, float, float] | None:
        return self.map.conflict(self.vehicles[i].route, self.vehicles[j].route)

    def _physics(self, ego_acc: float) -> None:
        dt = self.dt
        accs = [ego_acc]
        for i in range(1, len(self.vehicles)):
            v = self.vehicles[i]
            if not v.active:
                accs.append(0.0)
                continue
            gap, vl = self.leader_gap(i)
            a = idm_accel(v.v, v.v_desired, gap, vl)
            for w in self._npc_walls(i) + self._occupancy_walls(i):
                a = min(a, stop_accel(v.v, w - v.front))
            accs.append(max(a, -B_MAX * 1.5))
        ego_front_before = self.ego.front
        for v, a in zip(self.vehicles, accs, strict=True):
            if not v.active:
                continue
            nv = min(max(v.v + a * dt, 0.0), V_MAX)
            v.a = (nv - v.v) / dt
            v.s += 0.5 * (v.v + nv) * dt
            v.v = nv
        for v in self.vehicles[1:]:
            if v.active and v.rear > self.map.routes[v.route].length - 2.0:
                v.active = False
        self.t += dt
        self._update_poses()
        self._collisions()
        # Ego events: stop registration, crossing the line, arrival.
        off = self.ego.front - self.s_target
        if (self.stop_required and self.ego_t_stop is None and self.ego.v < V_STOP
                and STOP_ZONE[0] <= off <= STOP_ZONE[1]):
            self.ego_t_stop = self.t
        if not self.ego_entered and ego_front_before < self.s_target <= self.ego.front:
            self.ego_entered = True
            if self.stop_required and self.ego_t_stop is None:
                self.roll_through = True
            if self._entry_violation():
                self.violation = True
        if self.ego.front >= self.s_arrive:
            self.arrived = True
        self._post_physics()

    def _collisions(self) -> None:
        # Python loops over <= 9 vehicles beat numpy's per-call overhead here (this runs every frame).
        act = [k for k, v in enumerate(self.vehicles) if v.active]
        xy = self.xy
        for ia in range(len(act)):
            a = act[ia]
            ax, ay = xy[a, 0], xy[a, 1]
            for ib in range(ia + 1, len(act)):
                b = act[ib]
                reach = (self.length[a] + self.length[b]) / 2
                dx, dy = xy[b, 0] - ax, xy[b, 1] - ay
                if dx * dx + dy * dy >= reach * reach:
                    continue
                if self._overlap(a, b):
                    if a == 0:
                        self.crashed = True
                    else:
                        self.background_crash = True

    def _overlap(self, a: int, b: int) -> bool:
        """Three-circle approximation of both rectangles (exact at the sides, rounded at the corners)."""
        circ = []
        for k in (a, b):
            c, s = math.cos(self.heading[k]), math.sin(self.heading[k])
            off = (self.length[k] - self.width[k]) / 2
            circ.append([(self.xy[k, 0] + c * off * m, self.xy[k, 1] + s * off * m) for m in (-1.0, 0.0, 1.0)])
        r = (self.width[a] + self.width[b]) / 2
        return any((p[0] - q[0]) ** 2 + (p[1] - q[1]) ** 2 < r * r for p in circ[0] for q in circ[1])

    # ---------------------------------------------------------------- observation
    def _occluder_segments(self) -> tuple[np.ndarray, np.ndarray]:
        segs = [self._static_segs]
        owner = [np.full(len(self._static_segs), -1)]
        dyn = [k for k, v in enumerate(self.vehicles) if k > 0 and v.active and v.occludes]
        if dyn:
            c = P.rect_corners(self.xy[dyn], self.heading[dyn], self.length[dyn], self.width[dyn])
            segs.append(P.diagonals(c))
            owner.append(np.tile(np.array(dyn), 2))
        return np.concatenate(segs), np.concatenate(owner)

    def sensor_point(self) -> np.ndarray:
        """The ego's sensor: the centre of its front bumper."""
        h = self.heading[0]
        return self.xy[0] + np.array([np.cos(h), np.sin(h)]) * self.ego.length / 2

    def visible_mask(self, segments: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """(n,) bool over self.vehicles: which NPCs the ego sees now (the ego itself is False)."""
        segs, owner = segments if segments is not None else self._occluder_segments()
        idx = np.nonzero(self.active)[0]
        idx = idx[idx > 0]
        vis = np.zeros(len(self.vehicles), dtype=bool)
        if len(idx):
            corners = P.rect_corners(self.xy[idx], self.heading[idx], self.length[idx], self.width[idx])
            vis[idx] = P.vehicle_visibility(self.sensor_point(), corners, self.xy[idx], idx, segs, owner,
                                            self.config["sensor_range"])
        return vis

    def _observe(self) -> dict[str, np.ndarray]:
        seg_owner = self._occluder_segments()
        vis = self.visible_mask(seg_owner)
        self._last_visible = vis
        idx = np.nonzero(vis)[0]
        ego = self.ego
        ex, eh = self.xy[0], float(self.heading[0])
        segs = seg_owner[0]
        grid = P.build_grid(ex, eh, self.sensor_point(), self.xy[idx], self.heading[idx], self.length[idx],
                            self.width[idx], segs, self.config["sensor_range"])
        speed = np.array([self.vehicles[j].v for j in idx]) if self.config["observation_version"] >= 1 else None
        objects = P.build_objects(ex, eh, self.xy[idx], self.heading[idx], self.length[idx], self.width[idx], speed)
        progress = float(np.clip(ego.front / self.s_arrive, 0.0, 1.0))
        ego_obs = np.array([ego.v, np.clip(ego.a, -10, 10), np.sin(eh), np.cos(eh),
                            np.clip(self.ego_line_offset(), -999, 999), progress], dtype=np.float32)
        return {"ego": ego_obs, "objects": objects, "grid": grid}

    def _info(self) -> dict[str, Any]:
        return {
            "time": float(round(self.t, 6)),
            "ego_speed": float(self.ego.v),
            "line_offset": float(self.ego_line_offset()),
            "stop_required": bool(self.stop_required),
            "right_of_way": bool(self.right_of_way),
            "crashed": bool(self.crashed),
            "violation": bool(self.violation),
            "arrived": bool(self.arrived),
            "background_crash": bool(self.background_crash),
            "seed": int(self.episode_seed),
            "ego_x": float(self.xy[0, 0]),
            "ego_y": float(self.xy[0, 1]),
            "ego_heading": float(self.heading[0]),
            "scenario": self.SCENARIO,
        }

    # ---------------------------------------------------------------- helpers for scenarios
    def _spawn_ego(self, route: int, dist_to_line: float, speed: float, s_target: float | None = None) -> None:
        r = self.map.routes[route]
        self.ego_route = r
        self.s_target = r.s_line if s_target is None else s_target
        self.s_arrive = r.s_box_exit + 12.0
        ego = Vehicle(route=route, s=self.s_target - dist_to_line - 2.25, v=speed, v_desired=speed, kind="ego")
        self.vehicles.insert(0, ego)

    def time_to_zone(self, j: int, s_in: float) -> float:
        """Seconds until vehicle j's front reaches s_in at its current speed (0 if already there)."""
        vj = self.vehicles[j]
        d = s_in - vj.front
        if d <= 0:
            return 0.0
        return d / max(vj.v, 0.1)

    def in_box(self, j: int) -> bool:
        """Is any part of vehicle j between its route's box entry and box exit?"""
        vj = self.vehicles[j]
        r = self.map.routes[vj.route]
        return vj.active and vj.front > r.s_line and vj.rear < r.s_box_exit

    # ---------------------------------------------------------------- rendering
    def render(self) -> np.ndarray | None:
        """RGB top view (rgb_array): occluders, shaded hidden area, visible vs hidden vehicles."""
        if self.render_mode is None:
            return None
        from memdrive.render import draw

        return draw(self)

    def close(self) -> None:
        """Nothing to release (rendering is pure numpy)."""
