"""Road geometry on highway-env lanes, routes sampled to polylines, and fast route-following vehicles.

Vehicles know their route (a polyline sampled from highway-env lanes), so their pose is an array lookup
instead of highway-env's per-frame scan over every lane; longitudinal control is IDM-like with explicit
stop targets ("walls") supplied by the scenario rules.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

LANE_WIDTH = 4.0
BOX = 8.0  # half size of the intersection square; stop lines sit on its edges
ENTRY_LEN = 160.0
EXIT_LEN = 60.0
DS = 0.25  # polyline sampling step (m)
DIRECTIONS = ("S", "E", "N", "W")  # approach index = side the vehicle comes from
TURNS = ("straight", "left", "right")

# Longitudinal control constants (NPCs); the ego's acceleration comes from the action.
A_MAX = 2.5
B_COMF = 2.0
B_MAX = 6.0
STOP_BRAKE_START = 1.5  # start braking for a stop target once v^2/(2d) exceeds this (m/s^2)
IDM_T = 1.2
IDM_S0 = 2.0
V_MAX = 15.0
_TWO_SQRT_AB = 2.0 * math.sqrt(A_MAX * B_COMF)


def _rot(points: np.ndarray, k: int) -> np.ndarray:
    """Rotate points by k quarter turns counter-clockwise about the origin."""
    c, s = np.cos(k * np.pi / 2), np.sin(k * np.pi / 2)
    c, s = round(c), round(s)
    return np.stack([c * points[..., 0] - s * points[..., 1], s * points[..., 0] + c * points[..., 1]], -1)


def _lanes_for(approach: int, turn: str) -> list[AbstractLane]:
    """highway-env lanes of one route: entry, turn (or straight crossing), exit."""
    k = approach
    ang = k * np.pi / 2
    w = LANE_WIDTH / 2
    lt = [LineType.NONE, LineType.NONE]

    def p(x: float, y: float) -> np.ndarray:
        return _rot(np.array([x, y], dtype=float), k)

    entry = StraightLane(p(w, -BOX - ENTRY_LEN), p(w, -BOX), line_types=lt, width=LANE_WIDTH)
    if turn == "straight":
        mid: AbstractLane = StraightLane(p(w, -BOX), p(w, BOX), line_types=lt, width=LANE_WIDTH)
        exit_ = StraightLane(p(w, BOX), p(w, BOX + EXIT_LEN), line_types=lt, width=LANE_WIDTH)
    elif turn == "left":
        r = BOX + w
        mid = CircularLane(p(-BOX, -BOX), r, ang + 0.0, ang + np.pi / 2, clockwise=True, line_types=lt)
        exit_ = StraightLane(p(-BOX, w), p(-BOX - EXIT_LEN, w), line_types=lt, width=LANE_WIDTH)
    elif turn == "right":
        r = BOX - w
        mid = CircularLane(p(BOX, -BOX), r, ang + np.pi, ang + np.pi / 2, clockwise=False, line_types=lt)
        exit_ = StraightLane(p(BOX, -w), p(BOX + EXIT_LEN, -w), line_types=lt, width=LANE_WIDTH)
    else:
        raise ValueError(f"turn {turn!r} is not one of {TURNS}")
    return [entry, mid, exit_]


def build_network() -> tuple[RoadNetwork, dict[tuple[int, str], list[AbstractLane]]]:
    """The 4-way intersection as a highway-env RoadNetwork, plus the lanes of every (approach, turn) route."""
    net = RoadNetwork()
    lanes: dict[tuple[int, str], list[AbstractLane]] = {}
    for a in range(4):
        for turn in TURNS:
            ls = _lanes_for(a, turn)
            lanes[(a, turn)] = ls
            ex = {"straight": (a + 2) % 4, "left": (a + 3) % 4, "right": (a + 1) % 4}[turn]
            if turn == "straight":
                net.add_lane(f"o{a}", f"ir{a}", ls[0])
                net.add_lane(f"il{ex}", f"o{ex}", ls[2])
            net.add_lane(f"ir{a}", f"il{ex}", ls[1])
    return net, lanes


@dataclass
class Route:
    """A route sampled every DS metres: positions, headings and the arc lengths of its landmarks."""

    name: str
    approach: int
    turn: str
    points: np.ndarray  # (n, 2)
    headings: np.ndarray  # (n,)
    s_line: float  # arc length of the box entry (stop line)
    s_box_exit: float  # arc length where the route leaves the box
    exit_dir: int = -1  # side the route leaves by (same numbering as approaches)
    lanes: list[AbstractLane] = field(default_factory=list)

    @property
    def length(self) -> float:
        """Total arc length (m)."""
        return float((len(self.points) - 1) * DS)

    def pose(self, s: float) -> tuple[np.ndarray, float]:
        """Position and heading at arc length s (clamped to the route)."""
        # Interpolated: a pose quantised to DS would make speeds estimated from positions jitter.
        x = min(max(s / DS, 0.0), len(self.points) - 1.000001)
        i = int(x)
        f = x - i
        p = self.points[i] * (1.0 - f) + self.points[i + 1] * f
        return p, float(self.headings[i] * (1.0 - f) + self.headings[i + 1] * f)

    def s_of(self, xy: np.ndarray) -> float:
        """Arc length of the route point nearest to xy (for map matching; not used per frame)."""
        d = np.sum((self.points - xy) ** 2, axis=1)
        return float(np.argmin(d) * DS)


def route_from_lanes(name: str, approach: int, turn: str, lanes: list[AbstractLane]) -> Route:
    """Sample a chain of highway-env lanes into a Route."""
    pts, hds = [], []
    s_marks = []
    total = 0.0
    for lane in lanes:
        n = int(round(lane.length / DS))
        ss = np.arange(n) * (lane.length / n)
        pts.append(np.array([lane.position(s, 0.0) for s in ss]))
        hds.append(np.array([lane.heading_at(s) for s in ss]))
        total += lane.length
        s_marks.append(total)
    last = lanes[-1]
    pts.append(last.position(last.length, 0.0)[None])
    hds.append(np.array([last.heading_at(last.length)]))
    points = np.concatenate(pts)
    headings = np.concatenate(hds)
    # Resample on a uniform DS grid so that index = s / DS holds exactly.
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    grid = np.arange(0.0, cum[-1], DS)
    px = np.interp(grid, cum, points[:, 0])
    py = np.interp(grid, cum, points[:, 1])
    hh = np.interp(grid, cum, np.unwrap(headings))
    ex = {"straight": (approach + 2) % 4, "left": (approach + 3) % 4, "right": (approach + 1) % 4}[turn]
    return Route(name, approach, turn, np.stack([px, py], 1), hh, s_marks[0], s_marks[1], ex, list(lanes))


def route_from_polyline(name: str, approach: int, exit_dir: int, points: np.ndarray, s_line: float,
                        s_box_exit: float) -> Route:
    """A Route from an explicit dense polyline (used for NPC paths that no standard lane covers)."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    grid = np.arange(0.0, cum[-1], DS)
    px = np.interp(grid, cum, points[:, 0])
    py = np.interp(grid, cum, points[:, 1])
    d = np.gradient(np.stack([px, py], 1), axis=0)
    hh = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return Route(name, approach, "custom", np.stack([px, py], 1), hh, s_line, s_box_exit, exit_dir)


def conflict_interval(r1: Route, r2: Route, clearance: float = 2.6) -> tuple[float, float, float, float] | None:
    """Arc-length intervals (in1, out1, in2, out2) where the two routes come within `clearance`, or None."""
    w1 = (r1.points[:, 0] ** 2 < (BOX + 6) ** 2) & (r1.points[:, 1] ** 2 < (BOX + 6) ** 2)
    w2 = (r2.points[:, 0] ** 2 < (BOX + 6) ** 2) & (r2.points[:, 1] ** 2 < (BOX + 6) ** 2)
    i1, i2 = np.nonzero(w1)[0], np.nonzero(w2)[0]
    if len(i1) == 0 or len(i2) == 0:
        return None
    d = np.linalg.norm(r1.points[i1][:, None] - r2.points[i2][None], axis=2)
    close = d < clearance
    if not close.any():
        return None
    a1 = i1[np.any(close, axis=1)] * DS
    a2 = i2[np.any(close, axis=0)] * DS
    return float(a1.min()), float(a1.max()), float(a2.min()), float(a2.max())


class RoadMap:
    """The intersection: highway-env network, standard routes and the pairwise conflict table."""

    _cache: RoadMap | None = None

    def __init__(self) -> None:
        self.network, lanes = build_network()
        self.routes: list[Route] = []
        self.index: dict[tuple[int, str], int] = {}
        for (a, turn), ls in sorted(lanes.items()):
            self.index[(a, turn)] = len(self.routes)
            self.routes.append(route_from_lanes(f"{DIRECTIONS[a]}-{turn}", a, turn, ls))
        self._conflicts: dict[tuple[int, int], tuple[float, float, float, float] | None] = {}

    @classmethod
    def shared(cls) -> RoadMap:
        """One RoadMap per process: the geometry is static, so building it once saves ~100 ms per env."""
        if cls._cache is None:
            cls._cache = cls()
        return cls._cache

    def add_route(self, route: Route) -> int:
        """Register an extra route (custom polyline); returns its index."""
        for i, r in enumerate(self.routes):
            if r.name == route.name:
                return i
        self.routes.append(route)
        return len(self.routes) - 1

    def conflict(self, i: int, j: int) -> tuple[float, float, float, float] | None:
        """Cached conflict intervals between routes i and j (None for same-approach or disjoint routes)."""
        key = (i, j)
        if key not in self._conflicts:
            ri, rj = self.routes[i], self.routes[j]
            if ri.approach == rj.approach:
                self._conflicts[key] = None
            else:
                self._conflicts[key] = conflict_interval(ri, rj)
        return self._conflicts[key]


def stop_accel(v: float, dist: float) -> float:
    """Deceleration that stops a vehicle at `dist` metres ahead, or +inf if no braking is needed yet."""
    if dist <= 0.15:
        return -B_MAX if v > 0 else 0.0
    req = v * v / (2.0 * dist)
    if req < STOP_BRAKE_START:
        return float("inf")
    return -min(req, B_MAX * 1.5)


def idm_accel(v: float, v0: float, gap: float = float("inf"), v_lead: float = 0.0) -> float:
    """Intelligent Driver Model acceleration, clipped to [-B_MAX*1.5, A_MAX]."""
    # Plain floats: this runs for every NPC on every physics frame, where numpy scalars cost more.
    free = 1.0 - (v / max(v0, 0.1)) ** 4
    if gap != float("inf"):
        dv = v - v_lead
        s_star = IDM_S0 + max(0.0, v * IDM_T + v * dv / _TWO_SQRT_AB)
        free -= (s_star / max(gap, 0.1)) ** 2
    return min(max(A_MAX * free, -B_MAX * 1.5), A_MAX)


@dataclass
class Vehicle:
    """One vehicle on a known route; `s` is the arc length of its centre."""

    route: int
    s: float
    v: float
    length: float = 4.5
    width: float = 2.0
    v_desired: float = 9.0
    kind: str = "car"  # car / truck / turner
    occludes: bool = False
    behaviour: str = "normal"  # normal / yield / keep
    active: bool = True
    a: float = 0.0
    # Scenario bookkeeping (stop registration time, departure flag, timers).
    t_stop: float | None = None
    departed: bool = False
    eligible_since: float | None = None
    reaction: float = 0.8
    wait_until: float = 0.0

    @property
    def front(self) -> float:
        """Arc length of the front bumper."""
        return self.s + self.length / 2

    @property
    def rear(self) -> float:
        """Arc length of the rear bumper."""
        return self.s - self.length / 2
