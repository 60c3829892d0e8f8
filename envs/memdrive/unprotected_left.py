"""UnprotectedLeft: the ego turns left across oncoming traffic whose yield/keep-speed intent is hidden."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from memdrive.scenario import MemDriveEnv
from memdrive.vehicles import BOX, Vehicle, route_from_polyline

GAP_GO = 5.0  # s: oncoming vehicles at least this far (in time) leave room to turn
GAP_VIOLATION = 3.0  # s: turning in front of a vehicle closer than this is a failure to yield
YIELD_COMMITTED = 1.0  # m/s^2: a yielder counts as yielding once its stopping deceleration exceeds this
TURNER_WAIT = (5.25, 0.3)  # waiting position (centre y, centre x) of the opposing left-turner


def turner_polyline() -> np.ndarray:
    """The left turner's path through the box, as a polyline of (x, y) points."""
    x0, y_wait = 0.3, 5.0
    straight = np.stack([np.full(60, x0), np.linspace(30.0, y_wait, 60)], 1)
    phi = np.linspace(np.pi, 1.5 * np.pi, 40)[1:]
    r = 7.0
    arc = np.stack([x0 + r + r * np.cos(phi), y_wait + r * np.sin(phi)], 1)
    exit_ = np.stack([np.linspace(x0 + r, 70.0, 80)[1:], np.full(79, y_wait - r)], 1)
    return np.concatenate([straight, arc, exit_])


class UnprotectedLeftEnv(MemDriveEnv):
    """Unprotected left turn; an opposing left-turner waiting in the box can hide oncoming traffic."""

    SCENARIO = "UnprotectedLeft"
    stop_required = False
    STOP_APPROACHES = ()
    SPEC = {
        "time_limit": (float, 1.0, 600.0, 30.0),
        "n_oncoming_min": (int, 0, 4, 1),
        "n_oncoming_max": (int, 0, 4, 3),
        "yield_prob": (float, 0.0, 1.0, 0.5),
        "turner_prob": (float, 0.0, 1.0, 0.5),
        "turner_wait_min": (float, 0.0, 30.0, 2.0),
        "turner_wait_max": (float, 0.0, 30.0, 8.0),
        "ego_start_min": (float, 15.0, 150.0, 30.0),
        "ego_start_max": (float, 15.0, 150.0, 40.0),
        "oncoming_speed_min": (float, 1.0, 15.0, 8.0),
        "oncoming_speed_max": (float, 1.0, 15.0, 11.0),
    }
    VALIDATED = {"policy_frequency": (1, 12), "oncoming_speed_max": (4.5, 15.0), "turner_wait_min": (0.0, 15.0),
                 "turner_wait_max": (0.0, 22.5)}

    def __init__(self, config: Mapping[str, Any] | None = None, render_mode: str | None = None,
                 **kwargs: Any) -> None:
        super().__init__(config, render_mode=render_mode, **kwargs)
        self.turner_route = self.map.add_route(
            route_from_polyline("N-left-turner", 2, 1, turner_polyline(), 30.0 - BOX, 25.0 + 7.0 * np.pi / 2 + 0.7))
        self.oncoming_route = self.map.index[(2, "straight")]
        self.ego_route_index = self.map.index[(0, "left")]
        conf = self.map.conflict(self.ego_route_index, self.oncoming_route)
        assert conf is not None
        self.hold_s = conf[0] - 1.0

    def _sample(self, rng: np.random.Generator) -> None:
        c = self.config
        d0 = float(rng.uniform(c["ego_start_min"], c["ego_start_max"]))
        v0 = float(rng.uniform(7.0, 9.0))
        self._spawn_ego(self.ego_route_index, d0, v0, s_target=self.hold_s)
        t_hold = d0 / v0
        r = self.map.routes[self.oncoming_route]
        n = int(rng.integers(c["n_oncoming_min"], c["n_oncoming_max"] + 1))
        t_line = t_hold + float(rng.uniform(-3.0, 2.0))
        for _ in range(n):
            v = float(rng.uniform(c["oncoming_speed_min"], c["oncoming_speed_max"]))
            front = r.s_line - v * max(t_line, 0.5)
            if front < 5.0:
                break
            if any(o.front - front < 1.5 * max(v, o.v) for o in self.vehicles[1:]):
                t_line += float(rng.uniform(1.8, 4.0))
                continue  # keep a headway of at least 1.5 s behind the previous oncoming vehicle
            behaviour = "yield" if rng.random() < c["yield_prob"] else "keep"
            self.vehicles.append(Vehicle(route=self.oncoming_route, s=front - 2.25, v=v, v_desired=v,
                                         behaviour=behaviour))
            t_line += float(rng.uniform(1.8, 4.0))
        if rng.random() < c["turner_prob"]:
            wait = float(rng.uniform(c["turner_wait_min"], c["turner_wait_max"]))
            tr = self.map.routes[self.turner_route]
            s_wait = tr.s_of(np.array([TURNER_WAIT[1], TURNER_WAIT[0]]))
            self.vehicles.append(Vehicle(route=self.turner_route, s=s_wait, v=0.0, v_desired=6.0, length=6.5,
                                         width=2.2, kind="turner", occludes=True, wait_until=wait))

    def _conflict(self, i: int, j: int) -> tuple[float, float, float, float] | None:
        # The waiting turner sits beside the through lane: parallel, not crossing.
        if self.vehicles[i].kind == "turner" or self.vehicles[j].kind == "turner":
            return None
        return super()._conflict(i, j)

    def ego_cleared(self) -> bool:
        """Has the ego's rear left its conflict zone with the oncoming lane?"""
        conf = self.map.conflict(self.ego_route_index, self.oncoming_route)
        assert conf is not None
        return self.ego.rear > conf[1] + 1.0

    def _npc_walls(self, i: int) -> list[float]:
        v = self.vehicles[i]
        if v.kind == "turner":
            if v.s > self._route(v).s_line + 4.0:
                return []
            line = self.map.routes[self.oncoming_route].s_line
            # It swings across the through lane's edge as it turns: wait for a gap beside it.
            busy = any(o.active and o.route == self.oncoming_route and o.v > 0.5 and line - 25.0 < o.front
                       and o.rear < line + 12.0
                       for o in self.vehicles[1:])
            return [v.front] if (self.t < v.wait_until or busy) else []
        if v.behaviour == "yield" and not self.ego_cleared() and v.front < self._route(v).s_line + 0.5:
            return [self._route(v).s_line - 1.0]
        return []

    def _yielding(self, j: int) -> bool:
        v = self.vehicles[j]
        if v.behaviour != "yield" or self.ego_cleared():
            return False
        d = self._route(v).s_line - 1.0 - v.front
        return d > -1.0 and (v.v < 0.5 or v.v * v.v / (2 * max(d, 0.1)) >= YIELD_COMMITTED)

    def oncoming_threat(self, gap: float) -> bool:
        """Is an oncoming vehicle (not yielding, not held behind a yielder) within `gap` s of the conflict?"""
        yielders = [j for j in range(1, len(self.vehicles)) if self.vehicles[j].active and self._yielding(j)]
        for j in range(1, len(self.vehicles)):
            vj = self.vehicles[j]
            if not vj.active or vj.route != self.oncoming_route or j in yielders:
                continue
            conf = self.map.conflict(vj.route, self.ego_route_index)
            assert conf is not None
            if vj.rear > conf[1] + 1.2:
                continue
            if any(self.vehicles[y].s > vj.s for y in yielders):
                continue
            if self.occupies(j, conf[0], conf[1]) or self.time_to_zone(j, conf[0] - 1.2) < gap:
                return True
        return False

    def _compute_right_of_way(self) -> bool:
        if self.ego_entered:
            return not self.violation
        return not self.oncoming_threat(GAP_GO)

    def _entry_violation(self) -> bool:
        return self.oncoming_threat(GAP_VIOLATION)
