"""Reference policies: privileged expert, rule-history (tracks across frames), rule-memoryless, random.

All rule policies share one longitudinal controller and one set of traffic rules; they differ only in
what they know: the expert reads the simulator's right of way, rule-history builds it from a track of
every vehicle it has seen (extrapolating hidden ones), rule-memoryless from the current frame alone.
Every policy may use the static map and its own route (as a navigation map would provide).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

import memdrive.perception as P
from memdrive.scenario import ACCEL_BINS, STOP_ZONE, V_STOP
from memdrive.vehicles import BOX, LANE_WIDTH, idm_accel

POLICY_NAMES: tuple[str, ...] = ("expert", "rule-history", "rule-memoryless", "random")
# The two rule references every learned policy is compared with: the memory they have, and none.
RULE_BASELINES: tuple[str, ...] = ("rule-history", "rule-memoryless")
# The references of a memory gap: the privileged expert and the two rules.
REFERENCE_POLICIES: tuple[str, ...] = ("expert", *RULE_BASELINES)
V_CRUISE = 8.0
BRAKE_START = 2.0  # m/s^2: start braking for the stop point once v^2/(2d) exceeds this
STOP_POINT = -1.0  # line offset the controller stops at
SPEED_LIMIT = 12.0  # what a memoryless policy must assume for a vehicle whose speed it cannot see
TIE = 0.3
# rule-history drops a track unseen for this long, or extrapolated this far from the box, unless the env names
# other values (REFERENCE_TRACK_MEMORY_S / REFERENCE_TRACK_RANGE_M: the long tier remembers for a minute).
TRACK_MEMORY_S = 10.0
TRACK_RANGE_M = 150.0


def _bin(a: float) -> int:
    return int(np.argmin(np.abs(np.asarray(ACCEL_BINS) - a)))


def _inbound_heading(a: int) -> float:
    return np.pi / 2 + a * np.pi / 2


def _angle_diff(a: float, b: float) -> float:
    return float((a - b + np.pi) % (2 * np.pi) - np.pi)


def classify_approach(xy: np.ndarray, heading: float) -> tuple[int, float] | None:
    """(approach, distance of the centre before the stop line) for a vehicle driving in on an arm, else None."""
    for a in range(4):
        if abs(_angle_diff(heading, _inbound_heading(a))) < 0.5:
            c, s = np.cos(a * np.pi / 2), np.sin(a * np.pi / 2)
            # Rotate into the frame of approach 0 (coming from the south, x = +2).
            x = c * xy[0] + s * xy[1]
            y = -s * xy[0] + c * xy[1]
            if abs(x - LANE_WIDTH / 2) < 1.6 and y < -BOX + 3.0:
                return a, float(-BOX - y)
    return None


class _Base(abc.ABC):
    """Shared controller: approach, stop at the line when required, go when the rules allow."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env
        self.u: Any = env.unwrapped  # a MemDriveEnv: the privileged policies read its state
        self.continuous = getattr(self.u, "action_type", "discrete") == "continuous"
        self.reset()

    def reset(self) -> None:
        """Forget the episode (call before the first act of each episode)."""
        self.t = 0.0
        self.ego_t_stop: float | None = None
        self.committed = False
        self._fresh = True

    def _start_episode(self) -> None:
        self._fresh = False
        self.scenario = self.u.SCENARIO
        # The rule set: a long-tier scenario plays by the rules of the scenario it extends.
        self.rules = getattr(self.u, "RULES", self.scenario)
        self.route = self.u.ego_route
        self.s_target = float(self.u.s_target)
        self.stop_required = bool(self.u.stop_required)
        self.dt = 1.0 / self.u.config["policy_frequency"]

    def _ego_pose(self, obs: dict[str, np.ndarray]) -> tuple[np.ndarray, float]:
        s_centre = self.s_target + float(obs["ego"][4]) - 2.25
        return self.route.pose(s_centre)

    def act(self, obs: dict[str, np.ndarray]) -> Any:
        """Choose the action for this observation."""
        if self._fresh:
            self._start_episode()
        v, off = float(obs["ego"][0]), float(obs["ego"][4])
        if self.stop_required and self.ego_t_stop is None and v < V_STOP and STOP_ZONE[0] <= off <= STOP_ZONE[1]:
            self.ego_t_stop = self.t
        self.observe(obs)
        if off > 0.3:
            self.committed = True
        return self._decide(obs)

    def _decide(self, obs: dict[str, np.ndarray]) -> Any:
        """Go or hold, the acceleration for it, one decision step of time, in the env's action format."""
        go = self.committed or self.may_go(obs)
        a = self._control(obs, go)
        self.t += self.dt
        if self.continuous:
            return np.array([np.clip(a, -6.0, 3.0)], dtype=np.float32)
        return _bin(a)

    def observe(self, obs: dict[str, np.ndarray]) -> None:  # noqa: B027  (a hook: most policies keep no state)
        """Update internal state from the observation (no-op for memoryless policies)."""

    def stopped_now(self, obs: dict[str, np.ndarray]) -> bool:
        """Has the ego made its full stop (for the memoryless policy: is it stopped or starting from one)?"""
        return self.ego_t_stop is not None

    @abc.abstractmethod
    def may_go(self, obs: dict[str, np.ndarray]) -> bool:
        """May the ego pass its line now?"""

    def leader(self, obs: dict[str, np.ndarray]) -> tuple[float, float]:
        """Gap and speed of the vehicle ahead in the ego's lane (speed 0 when unknown)."""
        o = obs["objects"]
        best = float("inf")
        for row in o:
            if row[0] > 0 and 0 < row[1] < 25 and abs(row[2]) < 1.5 and row[3] > 0.5:
                best = min(best, float(row[1]) - 2.25 - row[5] / 2)
        return best, 0.0

    def _control(self, obs: dict[str, np.ndarray], go: bool) -> float:
        v, off = float(obs["ego"][0]), float(obs["ego"][4])
        must_stop = (not go) or (self.stop_required and not self.stopped_now(obs) and off < STOP_ZONE[1])
        if must_stop and off < 0.3:
            dist = STOP_POINT - off
            if dist <= 0.4:
                a = -6.0 if v > 0.0 else 0.0
                if v < 0.3 and self.stop_required and off < STOP_ZONE[0] + 0.3:
                    a = 1.0  # stopped short of the zone: creep up to it
            else:
                req = v * v / (2 * dist)
                a = -req
                if req < BRAKE_START:
                    # Largest acceleration after which a comfortable stop is still possible.
                    for cand in (3.0, 2.0, 1.0, 0.0):
                        v1 = v + cand * self.dt
                        d1 = dist - (v + v1) / 2 * self.dt
                        if cand <= 0.0 or (v1 < V_CRUISE + 0.5 and d1 > 0 and v1 * v1 / (2 * d1) < BRAKE_START):
                            a = cand
                            break
                if v < 1.0 and dist > 1.0:
                    a = max(a, 1.0)
        else:
            a = 3.0 if v < V_CRUISE - 0.5 else (0.0 if v < V_CRUISE + 0.5 else -1.5)
        gap, vl = self.leader(obs)
        if np.isfinite(gap):
            a = min(a, idm_accel(v, V_CRUISE, gap, vl))
        return a


class ExpertPolicy(_Base):
    """Privileged: reads the simulator's right of way and the true leader."""

    def may_go(self, obs: dict[str, np.ndarray]) -> bool:
        """Go when the simulator grants the ego the right of way."""
        return bool(self.u.right_of_way)

    def stopped_now(self, obs: dict[str, np.ndarray]) -> bool:
        """The simulator's own stop registration."""
        return self.u.ego_t_stop is not None

    def leader(self, obs: dict[str, np.ndarray]) -> tuple[float, float]:
        """True gap to the vehicle ahead on a shared lane."""
        return self.u.leader_gap(0)


@dataclass
class Track:
    """A vehicle followed across frames in the world frame."""

    xy: np.ndarray
    heading: float
    length: float
    t_seen: float
    speed: float | None = None
    accel: float = 0.0
    t_stop: float | None = None
    departed: bool = False
    hist: list[tuple[float, float]] = field(default_factory=list)

    def predict(self, t: float) -> np.ndarray:
        """Position extrapolated at constant speed along the heading."""
        v = self.speed if self.speed is not None else 0.0
        dt = t - self.t_seen
        return self.xy + v * dt * np.array([np.cos(self.heading), np.sin(self.heading)])


def _objects_world(obs: dict[str, np.ndarray], ego_xy: np.ndarray, ego_h: float) -> list[tuple[np.ndarray, float, float]]:
    out = []
    c, s = np.cos(ego_h), np.sin(ego_h)
    for row in obs["objects"]:
        if row[0] <= 0:
            continue
        x, y = float(row[1]), float(row[2])
        xy = ego_xy + np.array([c * x - s * y, s * x + c * y])
        out.append((xy, ego_h + float(np.arctan2(row[4], row[3])), float(row[5])))
    return out


class _RuleLogic(_Base):
    """Traffic rules over a list of (position, heading, length, speed, accel, t_stop) estimates."""

    @abc.abstractmethod
    def vehicles(self, obs: dict[str, np.ndarray]) -> list[Track]:
        """The other vehicles as the policy knows them (seen now, and for the history policy, remembered)."""

    def may_go(self, obs: dict[str, np.ndarray]) -> bool:
        """Apply the scenario's rule to the current estimates."""
        tracks = self.vehicles(obs)
        if self.rules == "AllWayStop":
            return self._all_way(obs, tracks)
        if self.rules == "OccludedCrossing":
            return self._crossing(obs, tracks)
        return self._left_turn(obs, tracks)

    def _all_way(self, obs: dict[str, np.ndarray], tracks: list[Track]) -> bool:
        if not self.stopped_now(obs):
            return False
        for tr in tracks:
            p = tr.predict(self.t)
            if abs(p[0]) < BOX + 1.0 and abs(p[1]) < BOX + 1.0:
                return False  # someone is crossing
            if self.ego_t_stop is None or tr.t_stop is None or tr.departed:
                continue
            appr = classify_approach(p, tr.heading)
            if tr.t_stop < self.ego_t_stop - TIE:
                return False
            if abs(tr.t_stop - self.ego_t_stop) <= TIE and appr is not None and appr[0] == 1:
                return False  # tie: yield to the vehicle on the right
        return True

    def _threat_ttc(self, tr: Track, zone_dist: float) -> float:
        v = tr.speed if tr.speed is not None else SPEED_LIMIT
        return zone_dist / max(v, 0.1)

    def _crossing(self, obs: dict[str, np.ndarray], tracks: list[Track]) -> bool:
        if not self.stopped_now(obs):
            return False
        for tr in tracks:
            p = tr.predict(self.t)
            ex = np.cos(tr.heading)
            if abs(np.sin(tr.heading)) > 0.5:
                continue  # not on the cross street
            # Distance of the front to the ego's lane (x in [0, 4]), along its direction of travel.
            front = p[0] + ex * tr.length / 2
            if ex > 0:
                d = -1.2 - front
                passed = p[0] - tr.length / 2 > LANE_WIDTH + 1.2
            else:
                d = front - (LANE_WIDTH + 1.2)
                passed = p[0] + tr.length / 2 < -1.2
            if passed:
                continue
            if d <= 0 or self._threat_ttc(tr, d) < 6.0:
                return False
        return True

    def _oncoming_visible(self, obs: dict[str, np.ndarray], ego_xy: np.ndarray, ego_h: float) -> bool:
        pts = np.stack([np.full(14, -LANE_WIDTH / 2), np.linspace(4.0, 30.0, 14)], 1)
        row, col = P.world_to_cell(ego_xy, ego_h, pts)
        ok = row >= 0
        if not ok.any():
            return False
        return bool(np.all(obs["grid"][1][row[ok], col[ok]] > 0.5))

    def _left_turn(self, obs: dict[str, np.ndarray], tracks: list[Track]) -> bool:
        ego_xy, ego_h = self._ego_pose(obs)
        # Wait for a clear view of the oncoming lane, unless the env vouches that every vehicle in its
        # shadows was seen going in (REFERENCE_TURNS_UNSEEN, UnprotectedLeftLong): then tracks decide.
        if not getattr(self.u, "REFERENCE_TURNS_UNSEEN", False) and not self._oncoming_visible(obs, ego_xy, ego_h):
            return False
        oncoming = []
        for tr in tracks:
            p = tr.predict(self.t)
            if abs(_angle_diff(tr.heading, -np.pi / 2)) > 0.5 or abs(p[0] + LANE_WIDTH / 2) > 1.5:
                continue
            if p[1] + tr.length / 2 < -4.5 - 1.2:
                continue  # past the conflict
            oncoming.append((p, tr))
        yielders = [p[1] for p, tr in oncoming if self._yielding(p, tr)]
        for p, tr in oncoming:
            if self._yielding(p, tr) or any(y < p[1] for y in yielders):
                continue
            d = (p[1] - tr.length / 2) - (3.5 + 1.2)
            if d <= 0 or self._threat_ttc(tr, d) < 5.5:
                return False
        return True

    def _yielding(self, p: np.ndarray, tr: Track) -> bool:
        if tr.speed is None:
            return False
        d_line = (p[1] - tr.length / 2) - (BOX - 1.5)
        if tr.speed < 0.5:
            return -1.5 < d_line < 6.0
        if tr.accel < -0.7:
            stop = tr.speed**2 / (2 * -tr.accel)
            return stop < d_line + 4.0
        return False


class RuleHistoryPolicy(_RuleLogic):
    """The rules from observations only, tracking every vehicle seen and extrapolating hidden ones.

    `track_memory_s`: how long a track is kept unseen (None: the env's REFERENCE_TRACK_MEMORY_S, else 10 s).
    """

    def __init__(self, env: gym.Env, track_memory_s: float | None = None) -> None:
        u = env.unwrapped
        memory = getattr(u, "REFERENCE_TRACK_MEMORY_S", TRACK_MEMORY_S) if track_memory_s is None else track_memory_s
        if isinstance(memory, bool) or not isinstance(memory, (int, float)) or not (0 < float(memory) < float("inf")):
            raise ValueError(f"track_memory_s={memory!r}: expected a finite number of seconds > 0")
        self.track_memory_s = float(memory)
        self.track_range_m = float(getattr(u, "REFERENCE_TRACK_RANGE_M", TRACK_RANGE_M))
        super().__init__(env)

    def reset(self) -> None:
        """Forget the tracks."""
        super().reset()
        self.tracks: list[Track] = []

    def observe(self, obs: dict[str, np.ndarray]) -> None:
        """Associate detections with tracks (nearest prediction within 4 m); update speed and stops."""
        ego_xy, ego_h = self._ego_pose(obs)
        dets = _objects_world(obs, ego_xy, ego_h)
        used = set()
        for xy, h, length in dets:
            best, bi = 4.0, -1
            for i, tr in enumerate(self.tracks):
                if i in used:
                    continue
                d = float(np.linalg.norm(tr.predict(self.t) - xy))
                if d < best:
                    best, bi = d, i
            if bi < 0:
                self.tracks.append(Track(xy=xy, heading=h, length=length, t_seen=self.t))
                used.add(len(self.tracks) - 1)
                continue
            tr = self.tracks[bi]
            used.add(bi)
            dt = self.t - tr.t_seen
            if dt > 0:
                v = float(np.dot(xy - tr.xy, [np.cos(tr.heading), np.sin(tr.heading)])) / dt
                v = max(v, 0.0)
                if tr.speed is not None:
                    tr.accel = (v - tr.speed) / dt
                tr.speed = v
            tr.xy, tr.heading, tr.t_seen = xy, h, self.t
            appr = classify_approach(xy, h)
            if appr is not None and tr.speed is not None and tr.speed < V_STOP and 1.0 < appr[1] < 6.0:
                if tr.t_stop is None:
                    tr.t_stop = self.t
            if tr.t_stop is not None and (appr is None or appr[1] < 1.0):
                tr.departed = True
        # Drop tracks hidden too long or extrapolated far away.
        self.tracks = [tr for tr in self.tracks
                       if self.t - tr.t_seen < self.track_memory_s
                       and np.linalg.norm(tr.predict(self.t)) < self.track_range_m]

    def vehicles(self, obs: dict[str, np.ndarray]) -> list[Track]:
        """All tracks, hidden ones extrapolated."""
        return self.tracks


class RuleMemorylessPolicy(_RuleLogic):
    """The same rules from the current frame: unknown speeds are taken as the speed limit."""

    def stopped_now(self, obs: dict[str, np.ndarray]) -> bool:
        """Stopped in the zone now, or pulling away from it (positive acceleration at low speed)."""
        v, acc, off = float(obs["ego"][0]), float(obs["ego"][1]), float(obs["ego"][4])
        in_zone = STOP_ZONE[0] <= off <= STOP_ZONE[1] + 0.3
        # Pulling away from the line uses the strongest bin; creeping up to it uses +1 m/s^2.
        return in_zone and (v < V_STOP or (acc > 2.0 and v < 4.0))

    def act(self, obs: dict[str, np.ndarray]) -> Any:
        """Act on this frame only (the ego's own stop is judged from the frame too)."""
        if self._fresh:
            self._start_episode()
        self.ego_t_stop = self.t if self.stopped_now(obs) else None
        self.committed = float(obs["ego"][4]) > 0.3
        return self._decide(obs)

    def vehicles(self, obs: dict[str, np.ndarray]) -> list[Track]:
        """Detections of this frame as tracks without speed."""
        ego_xy, ego_h = self._ego_pose(obs)
        return [Track(xy=xy, heading=h, length=length, t_seen=self.t)
                for xy, h, length in _objects_world(obs, ego_xy, ego_h)]


class RandomPolicy:
    """Uniformly random actions from a generator seeded at construction."""

    def __init__(self, env: gym.Env, seed: int = 0) -> None:
        self.space = env.action_space
        self.space.seed(seed)

    def reset(self) -> None:
        """Nothing to forget."""

    def act(self, obs: dict[str, np.ndarray]) -> Any:
        """A random action."""
        return self.space.sample()


def make_policy(name: str, env: gym.Env) -> Any:
    """A reference policy by name: one of POLICY_NAMES; it has reset() and act(obs) -> action."""
    classes = {"expert": ExpertPolicy, "rule-history": RuleHistoryPolicy,
               "rule-memoryless": RuleMemorylessPolicy, "random": RandomPolicy}
    if name not in classes:
        raise ValueError(f"unknown policy {name!r}; expected one of {list(POLICY_NAMES)}")
    return classes[name](env)
