"""The long-horizon tier: the memdrive scenarios with the decisive event 30-60 s before the decision.

Each class extends a scenario of the short tier and keeps its rules (`RULES`), right of way and violations;
what changes is what the seed draws, so that a short observation window no longer holds the evidence:

- OccludedCrossingLong: the ego queues behind a car held at its stop line for 30-36 s; corner buildings
  hide the cross street, and a slow vehicle seen far away on the approach is, when the ego reaches its
  line, hidden and too close to go (last seen >= 30 s earlier).
- AllWayStopLong: a vehicle stalled in the box holds every approach for 20-40 s after the last of them
  has stopped; when it leaves, the stop order set before it decides who goes.
- UnprotectedLeftLong: the ego queues behind a car held at its hold point for 40-46 s; a slow oncoming car,
  seen far away at the start either braking to a stop up the road (`yield`) or keeping its speed (`keep`),
  is then hidden by an opposing left-turner that comes down the road and waits in the box. When the ego
  reaches its hold point, a `keep` car is hidden and too close to turn in front of (last seen >= 30 s earlier).

Every step's info adds `memory_event_time`: when the decisive evidence was last observed (s; -1.0 while
the episode has none). docs/scenarios.md, "Long-horizon tier", says what each needs and measures the gap.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from memdrive.all_way_stop import EGO_BRAKE, AllWayStopEnv
from memdrive.occluded_crossing import OccludedCrossingEnv
from memdrive.unprotected_left import TURNER_WAIT, UnprotectedLeftEnv, turner_polyline
from memdrive.vehicles import BOX, LANE_WIDTH, STOP_BRAKE_START, Vehicle, route_from_polyline

LONG_CROSS_LEN = 320.0  # m of cross street before the box on the slow vehicle's lane (the standard lane is 160)
# Seconds from the held car's release to the ego's stop at the line: the rule policies' mean on 60 seeds
# (spread +-0.2 s; the expert stops 0.4 s sooner), so the hidden vehicle's time to the conflict is drawn
# at the moment a memoryless policy would go.
RELEASE_TO_STOP_S = 4.6


def _long_cross_route(side: int) -> Any:
    """A straight cross-street route from `side` (1 = east, 3 = west) with LONG_CROSS_LEN of approach."""
    w = LANE_WIDTH / 2
    x0 = BOX + LONG_CROSS_LEN
    if side == 1:  # westbound, y = +2
        pts = np.stack([np.linspace(x0, -BOX - 60.0, 4000), np.full(4000, w)], 1)
        return route_from_polyline("E-straight-long", 1, 3, pts, LONG_CROSS_LEN, LONG_CROSS_LEN + 2 * BOX)
    pts = np.stack([np.linspace(-x0, BOX + 60.0, 4000), np.full(4000, -w)], 1)
    return route_from_polyline("W-straight-long", 3, 1, pts, LONG_CROSS_LEN, LONG_CROSS_LEN + 2 * BOX)


def _name_custom_routes(env: Any, out: dict[str, Any]) -> dict[str, Any]:
    """scenario_params with custom routes named: their index depends on which envs the process built first."""
    for desc, v in zip(out["vehicles"], env.vehicles, strict=True):
        if env.map.routes[v.route].turn == "custom":
            desc["route"] = env.map.routes[v.route].name
    return out


class OccludedCrossingLongEnv(OccludedCrossingEnv):
    """OccludedCrossing where the hidden vehicle was last seen >= 30 s before the ego's decision."""

    SCENARIO = "OccludedCrossingLong"
    RULES = "OccludedCrossing"
    REFERENCE_TRACK_MEMORY_S = 90.0  # rule-history must keep a hidden track for the whole episode
    REFERENCE_TRACK_RANGE_M = 400.0
    SPEC = {
        **OccludedCrossingEnv.SPEC,
        "time_limit": (float, 1.0, 600.0, 80.0),
        "sensor_range": (float, 10.0, 300.0, 200.0),
        "ego_start_min": (float, 20.0, 150.0, 45.0),
        "ego_start_max": (float, 20.0, 150.0, 55.0),
        "wall_length_min": (float, 10.0, 150.0, 90.0),
        "wall_length_max": (float, 10.0, 150.0, 105.0),
        "hold_min": (float, 0.0, 120.0, 30.0),
        "hold_max": (float, 0.0, 120.0, 36.0),
        "hidden_speed_min": (float, 1.0, 15.0, 3.0),
        "hidden_speed_max": (float, 1.0, 15.0, 3.6),
    }
    VALIDATED = {"policy_frequency": (3, 12)}

    def _sample(self, rng: np.random.Generator) -> None:
        c = self.config
        d0 = float(rng.uniform(c["ego_start_min"], c["ego_start_max"]))
        v0 = float(rng.uniform(7.5, 9.0))
        ego_route = self.map.index[(0, "straight")]
        self._spawn_ego(ego_route, d0, v0)
        # The car ahead waits at the stop line (a delivery, a stall) and then drives on: the ego queues behind it.
        self.hold_until = float(rng.uniform(c["hold_min"], c["hold_max"]))
        self.vehicles.append(Vehicle(route=ego_route, s=self.s_target - 1.0 - 2.25, v=0.0, v_desired=9.0,
                                     kind="held", wait_until=self.hold_until))
        if c["occluders"] is not None:
            self.occluder_rects = c["occluders"].copy()
        else:
            rects = []
            for side in (-1.0, 1.0):  # corner buildings: from the line the cross street is hidden beyond ~8 m
                near = float(rng.uniform(4.2, 4.6))
                length = float(rng.uniform(c["wall_length_min"], c["wall_length_max"]))
                gap = float(rng.uniform(0.5, 1.0))
                depth = float(rng.uniform(4.0, 8.0))
                x0, x1 = sorted((side * near, side * (near + length)))
                rects.append((x0, -4.0 - gap - depth, x1, -4.0 - gap))
            self.occluder_rects = np.array(rects)
        t_decide = self.hold_until + RELEASE_TO_STOP_S
        self.hidden_episode = bool(rng.random() < c["hidden_prob"])
        main_side = int(rng.choice([1, 3]))
        self.decisive: int | None = None
        self.case = "none"
        if self.hidden_episode or rng.random() < 0.5:
            # Hidden: 3.4-4.8 s from the conflict at the decision (too close to go; hidden until the ego has
            # crossed its line, so a peek does not reveal it); control: it reached the
            # conflict 8-16 s before the decision, in view near the box (going at once is safe).
            ttc = float(rng.uniform(3.4, 4.8)) if self.hidden_episode else -float(rng.uniform(8.0, 16.0))
            route = self.map.add_route(_long_cross_route(main_side))
            v = float(rng.uniform(c["hidden_speed_min"], c["hidden_speed_max"]))
            conf = self.map.conflict(route, ego_route)
            assert conf is not None
            front = conf[0] - 1.2 - v * (t_decide + ttc)
            if front >= 5.0:
                self.decisive = len(self.vehicles)
                self.vehicles.append(Vehicle(route=route, s=front - 2.25, v=v, v_desired=v, kind="slow"))
                self.case = "hidden" if self.hidden_episode else "control"
        for _ in range(int(rng.integers(0, c["n_background_max"] + 1))):
            # Background: normal-speed cross traffic from the other side, past the box long before the release.
            self._add_background(rng, 4 - main_side, ego_route, float(rng.uniform(3.0, 15.0)))
        self.memory_event_time = -1.0

    def _add_background(self, rng: np.random.Generator, side: int, ego_route: int, t_cross: float) -> None:
        c = self.config
        route = self.map.index[(side, "straight")]
        v = float(rng.uniform(c["cross_speed_min"], c["cross_speed_max"]))
        conf = self.map.conflict(route, ego_route)
        assert conf is not None
        front = conf[0] - v * t_cross
        if front < 5.0 or any(o.route == route and abs(o.front - front) < 2.0 * max(v, o.v)
                              for o in self.vehicles[1:]):
            return
        self.vehicles.append(Vehicle(route=route, s=front - 2.25, v=v, v_desired=v))

    def _npc_walls(self, i: int) -> list[float]:
        v = self.vehicles[i]
        if v.kind == "held" and self.t < v.wait_until:
            return [self._route(v).s_line - 1.0]
        return []

    def _observe(self) -> dict[str, np.ndarray]:
        obs = super()._observe()
        if self.decisive is not None and self._last_visible[self.decisive]:
            self.memory_event_time = float(round(self.t, 6))
        return obs

    def _info(self) -> dict[str, Any]:
        return {**super()._info(), "memory_event_time": float(self.memory_event_time)}

    def _describe_spawn(self) -> dict[str, Any]:
        return _name_custom_routes(self, super()._describe_spawn())

    def _scenario_extra(self) -> dict[str, Any]:
        """The case drawn, when the held car is released, and the slow vehicle's index (None if none)."""
        return {**super()._scenario_extra(), "hold_until": round(self.hold_until, 3), "decisive": self.decisive}


class AllWayStopLongEnv(AllWayStopEnv):
    """AllWayStop where a vehicle stalled in the box holds everyone 20-40 s after the last stop."""

    SCENARIO = "AllWayStopLong"
    RULES = "AllWayStop"
    REFERENCE_TRACK_MEMORY_S = 90.0
    SPEC = {
        **AllWayStopEnv.SPEC,
        "time_limit": (float, 1.0, 600.0, 100.0),
        "hold_min": (float, 0.0, 120.0, 20.0),
        "hold_max": (float, 0.0, 120.0, 40.0),
    }
    VALIDATED = {**AllWayStopEnv.VALIDATED}

    def _sample(self, rng: np.random.Generator) -> None:
        super()._sample(rng)
        c = self.config
        b = STOP_BRAKE_START
        ego = self.ego
        d0, v0 = self.s_target - ego.front, ego.v
        t_ego = (d0 - 1.0 - v0**2 / (2 * EGO_BRAKE)) / v0 + v0 / EGO_BRAKE - 0.57  # as AllWayStopEnv plans it
        # Planned stop time of the first vehicle on each approach (a queued one stops only after its leader left).
        planned: dict[int, float] = {}
        for v in self.vehicles[1:]:
            a = self._route(v).approach
            if a in planned:
                continue
            if v.t_stop is not None:
                planned[a] = float(v.t_stop)
            else:
                dist = self._route(v).s_line - 1.0 - v.front
                planned[a] = (dist - v.v**2 / (2 * b)) / max(v.v, 0.1) + v.v / b
        self.case = "alone" if not planned else ("ego_later" if min(planned.values()) < t_ego else "ego_first")
        t_last = max([t_ego, *planned.values()])
        # Released `hold` s after the last planned stop (+1 s: a policy may stop a little after the plan).
        self.hold_until = t_last + 1.0 + float(rng.uniform(c["hold_min"], c["hold_max"]))
        side = int(rng.choice([1, 2, 3]))
        route = self.map.index[(side, "straight")]
        r = self.map.routes[route]
        self.vehicles.append(Vehicle(route=route, s=r.s_line + BOX, v=0.0, v_desired=8.0, kind="stalled",
                                     departed=True, wait_until=self.hold_until))
        self.memory_event_time = -1.0

    def _npc_walls(self, i: int) -> list[float]:
        v = self.vehicles[i]
        if v.kind == "stalled":
            return [v.front] if self.t < v.wait_until else []
        return super()._npc_walls(i)

    def _post_physics(self) -> None:
        super()._post_physics()
        if self.t < self.hold_until:  # the order is what it is when the box clears
            stops = [s for s in [self.ego_t_stop, *(v.t_stop for v in self.vehicles[1:])] if s is not None]
            if stops:
                self.memory_event_time = float(round(max(stops), 6))

    def _info(self) -> dict[str, Any]:
        return {**super()._info(), "memory_event_time": float(self.memory_event_time)}

    def _scenario_extra(self) -> dict[str, Any]:
        """The case drawn (who stops first) and when the stalled vehicle leaves the box."""
        return {**super()._scenario_extra(), "case": self.case, "hold_until": round(self.hold_until, 3)}


LONG_TURNER_LEN = 200.0  # m of turn lane added before the short tier's turner path (which starts 30 m out)
# Seconds from the held car's release to the ego crossing its hold line when it turns at once (the rule
# policies took 3.7-3.9 s on 40 seeds): the hidden car's time to the conflict is drawn for that moment.
RELEASE_TO_ENTRY_S = 3.85
# The decision, for measurements: 3 s after the release a policy that turns at once is 2-4 m before its line.
DECISION_AFTER_RELEASE_S = 3.0


def _long_turner_route() -> Any:
    """The opposing left-turner's path with LONG_TURNER_LEN more of approach down its lane (x = 0.3)."""
    short = turner_polyline()
    n = int(LONG_TURNER_LEN / 0.25)
    pre = np.stack([np.full(n, short[0, 0]), np.linspace(short[0, 1] + LONG_TURNER_LEN, short[0, 1], n,
                                                         endpoint=False)], 1)
    pts = np.concatenate([pre, short])
    return route_from_polyline("N-left-turner-long", 2, 1, pts, LONG_TURNER_LEN + 30.0 - BOX,
                               LONG_TURNER_LEN + 25.0 + 7.0 * np.pi / 2 + 0.7)


class UnprotectedLeftLongEnv(UnprotectedLeftEnv):
    """UnprotectedLeft where the oncoming car's braking (or not) was last seen >= 30 s before the turn."""

    SCENARIO = "UnprotectedLeftLong"
    RULES = "UnprotectedLeft"
    REFERENCE_TRACK_MEMORY_S = 90.0
    REFERENCE_TRACK_RANGE_M = 400.0
    # Every vehicle here is in view at the start, before the turner's shadow covers the oncoming lane (sensor
    # range 250 m, the road 168 m), so what is in the shadow is what a policy saw go in: the rule policies may
    # turn on what they know instead of waiting for a clear view (which the turner gives only after the turn).
    REFERENCE_TURNS_UNSEEN = True
    SPEC = {
        "time_limit": (float, 1.0, 600.0, 90.0),
        "sensor_range": (float, 10.0, 300.0, 250.0),
        "ego_start_min": (float, 15.0, 150.0, 45.0),
        "ego_start_max": (float, 15.0, 150.0, 55.0),
        "hold_min": (float, 0.0, 120.0, 40.0),
        "hold_max": (float, 0.0, 120.0, 46.0),
        "yield_prob": (float, 0.0, 1.0, 0.5),
        "oncoming_speed_min": (float, 1.0, 15.0, 3.0),
        "oncoming_speed_max": (float, 1.0, 15.0, 3.6),
    }
    VALIDATED = {"policy_frequency": (3, 12)}

    def __init__(self, config: Any = None, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(config, render_mode=render_mode, **kwargs)
        self.long_turner_route = self.map.add_route(_long_turner_route())

    def _sample(self, rng: np.random.Generator) -> None:
        c = self.config
        d0 = float(rng.uniform(c["ego_start_min"], c["ego_start_max"]))
        v0 = float(rng.uniform(7.0, 9.0))
        self._spawn_ego(self.ego_route_index, d0, v0, s_target=self.hold_s)
        # The car ahead turns left too but waits at the hold point (a blocked exit): the ego queues behind it.
        self.hold_until = float(rng.uniform(c["hold_min"], c["hold_max"]))
        self.vehicles.append(Vehicle(route=self.ego_route_index, s=self.hold_s - 1.0 - 2.25, v=0.0, v_desired=8.0,
                                     kind="held", wait_until=self.hold_until))
        t_entry = self.hold_until + RELEASE_TO_ENTRY_S
        self.case = "yield" if rng.random() < c["yield_prob"] else "keep"
        v = float(rng.uniform(c["oncoming_speed_min"], c["oncoming_speed_max"]))
        conf = self.map.conflict(self.oncoming_route, self.ego_route_index)
        assert conf is not None
        # Keep: 1.0-2.4 s from the conflict when a policy that turns at once enters it (a violation, < 3 s);
        # yield: the same start, but it brakes to a stop 6-10 m on and waits there until the ego has turned.
        ttc = float(rng.uniform(1.0, 2.4))
        front = conf[0] - 1.2 - v * (t_entry + ttc)
        self.decisive = len(self.vehicles)
        self.vehicles.append(Vehicle(route=self.oncoming_route, s=front - 2.25, v=v, v_desired=v, kind="decisive",
                                     behaviour=self.case))
        self.stop_front = front + float(rng.uniform(6.0, 10.0))
        # The opposing turner starts 20-35 m beyond the slow car, overtakes it in its own lane and waits in
        # the box until after the ego's turn: from then on it hides the oncoming lane from the ego.
        tr = self.map.routes[self.long_turner_route]
        y_car = float(self.map.routes[self.oncoming_route].pose(front - 2.25)[0][1])
        y0 = y_car + float(rng.uniform(20.0, 35.0))
        s0 = tr.s_of(np.array([TURNER_WAIT[1], y0]))
        # A truck (10 m), so that from the queue too it hides the far oncoming lane; it stops with its front
        # where the short tier's turner has it.
        self.turner_stop = tr.s_of(np.array([TURNER_WAIT[1], TURNER_WAIT[0] - 3.25]))
        vt = float(rng.uniform(9.0, 11.0))
        self.vehicles.append(Vehicle(route=self.long_turner_route, s=s0, v=vt, v_desired=vt, length=10.0, width=2.5,
                                     kind="turner", occludes=True, wait_until=t_entry + float(rng.uniform(8.0, 14.0))))
        self.memory_event_time = -1.0

    def _npc_walls(self, i: int) -> list[float]:
        v = self.vehicles[i]
        if v.kind == "held":
            return [self.hold_s - 1.0] if self.t < v.wait_until else []
        if v.kind == "decisive":
            return [self.stop_front] if v.behaviour == "yield" and not self.ego_cleared() else []
        if v.kind == "turner":
            if v.s > self._route(v).s_line + 4.0:
                return []
            line = self.map.routes[self.oncoming_route].s_line
            busy = any(o.active and o.route == self.oncoming_route and o.v > 0.5 and line - 25.0 < o.front
                       and o.rear < line + 12.0 for o in self.vehicles[1:])
            return [self.turner_stop] if (self.t < v.wait_until or busy) else []
        return []

    def _observe(self) -> dict[str, np.ndarray]:
        obs = super()._observe()
        if self._last_visible[self.decisive]:
            self.memory_event_time = float(round(self.t, 6))
        return obs

    def _info(self) -> dict[str, Any]:
        return {**super()._info(), "memory_event_time": float(self.memory_event_time)}

    def _describe_spawn(self) -> dict[str, Any]:
        return _name_custom_routes(self, super()._describe_spawn())

    def _scenario_extra(self) -> dict[str, Any]:
        """The case drawn (the slow car yields or keeps going), when the held car is released, its index."""
        return {**super()._scenario_extra(), "case": self.case, "hold_until": round(self.hold_until, 3),
                "decisive": self.decisive}
