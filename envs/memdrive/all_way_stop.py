"""AllWayStop: stop lines on all four approaches, first-stopped-first-go (ties: right-hand rule)."""

from __future__ import annotations

import numpy as np

from memdrive.scenario import STOP_ZONE, V_STOP, MemDriveEnv
from memdrive.vehicles import STOP_BRAKE_START, TURNS, Vehicle

EGO_BRAKE = 2.0  # mean deceleration of the reference ego approach (for planning NPC arrival times)


class AllWayStopEnv(MemDriveEnv):
    """All-way stop: 1-4 other vehicles stop before or after the ego and go in stop order."""

    SCENARIO = "AllWayStop"
    SPEC = {
        "time_limit": (float, 1.0, 600.0, 45.0),
        "n_vehicles_min": (int, 0, 4, 1),
        "n_vehicles_max": (int, 0, 4, 4),
        "ego_start_min": (float, 15.0, 150.0, 30.0),
        "ego_start_max": (float, 15.0, 150.0, 40.0),
        "arrival_spread": (float, 0.0, 30.0, 6.0),
        "min_arrival_gap": (float, 0.0, 5.0, 1.2),
        "tie_window": (float, 0.0, 2.0, 0.3),
    }
    VALIDATED = {"policy_frequency": (2, 12), "tie_window": (0.0, 0.5)}

    def _sample(self, rng: np.random.Generator) -> None:
        c = self.config
        turn = str(rng.choice(TURNS, p=[0.5, 0.25, 0.25]))
        d0 = float(rng.uniform(c["ego_start_min"], c["ego_start_max"]))
        v0 = float(rng.uniform(7.0, 9.0))
        self._spawn_ego(self.map.index[(0, turn)], d0, v0)
        t_ego = (d0 - 1.0 - v0**2 / (2 * EGO_BRAKE)) / v0 + v0 / EGO_BRAKE - 0.57  # calibrated on the expert
        n = int(rng.integers(c["n_vehicles_min"], c["n_vehicles_max"] + 1))
        base = [int(a) for a in rng.permutation([1, 2, 3])]
        approaches = base[: min(n, 3)] + ([int(rng.choice(base))] if n == 4 else [])
        last_on: dict[int, Vehicle] = {}
        b = STOP_BRAKE_START
        for a in approaches:
            route = self.map.index[(a, str(rng.choice(TURNS)))]
            r = self.map.routes[route]
            v = float(rng.uniform(7.0, 9.0))
            veh = Vehicle(route=route, s=0.0, v=v, v_desired=v, reaction=float(rng.uniform(0.6, 1.2)))
            if a in last_on:
                lead = last_on[a]
                veh.s = lead.s - lead.length - float(rng.uniform(6.0, 14.0))
                veh.v = veh.v_desired = min(v, lead.v) if lead.v > 0 else v
            else:
                while True:
                    off = float(rng.uniform(-c["arrival_spread"], c["arrival_spread"] + 2.0))
                    if abs(off) >= c["min_arrival_gap"]:
                        break
                t_stop = t_ego + off
                target = r.s_line - 1.0  # front-bumper stop point
                if t_stop >= v / b:
                    dist = v * (t_stop - v / b) + v * v / (2 * b)
                elif t_stop > 0.8:
                    v = t_stop * b
                    dist = v * v / (2 * b)
                    veh.v = v
                else:
                    dist, veh.v = 0.0, 0.0
                    veh.t_stop = t_stop  # already waiting at its line when the episode starts
                veh.s = target - dist - veh.length / 2
            # Extreme configs can plan a start before the modelled road: start at its beginning instead.
            veh.s = max(veh.s, veh.length / 2)
            last_on[a] = veh
            self.vehicles.append(veh)

    # ---------------------------------------------------------------- queue
    def _waiting(self) -> list[int]:
        out = [0] if (self.ego_t_stop is not None and not self.ego_entered) else []
        out += [k for k, v in enumerate(self.vehicles) if k > 0 and v.active and v.t_stop is not None
                and not v.departed]
        return out

    def _stop_time(self, k: int) -> float:
        return float(self.ego_t_stop if k == 0 else self.vehicles[k].t_stop)  # type: ignore[arg-type]

    def queue_head(self) -> int | None:
        """Index of the vehicle whose turn it is (first stopped; ties by the right-hand rule), or None."""
        waiting = self._waiting()
        if not waiting:
            return None
        t_min = min(self._stop_time(k) for k in waiting)
        cand = sorted((k for k in waiting if self._stop_time(k) <= t_min + self.config["tie_window"]),
                      key=lambda k: (self._stop_time(k), self._route(self.vehicles[k]).approach))
        appr = {k: self._route(self.vehicles[k]).approach for k in cand}
        for k in cand:
            # Yield to a tied vehicle on your right (the approach one quarter turn counter-clockwise).
            if not any(appr[o] == (appr[k] + 1) % 4 for o in cand if o != k):
                return k
        return cand[0]

    def box_clear(self, exclude: int) -> bool:
        """No vehicle other than `exclude` is inside the intersection box."""
        # A vehicle that has been released counts as in the box until it has left it.
        for k, v in enumerate(self.vehicles):
            if k == exclude or not v.active:
                continue
            if self.in_box(k) or (k > 0 and v.departed and v.front <= self._route(v).s_line):
                return False
        return True

    def _npc_walls(self, i: int) -> list[float]:
        v = self.vehicles[i]
        if v.departed:
            return []
        return [self._route(v).s_line - 1.0]

    def _post_physics(self) -> None:
        for k, v in enumerate(self.vehicles):
            if k == 0 or not v.active or v.departed:
                continue
            off = v.front - self._route(v).s_line
            if v.t_stop is None and v.v < V_STOP and STOP_ZONE[0] <= off <= STOP_ZONE[1]:
                v.t_stop = self.t
        head = self.queue_head()
        for k, v in enumerate(self.vehicles):
            if k == 0 or v.departed or v.t_stop is None:
                continue
            if k == head and self.box_clear(k):
                if v.eligible_since is None:
                    v.eligible_since = self.t
                if self.t - v.eligible_since >= v.reaction:
                    v.departed = True
            else:
                v.eligible_since = None

    def _ego_turn(self) -> bool:
        return self.ego_t_stop is not None and self.queue_head() == 0 and self.box_clear(0)

    def _compute_right_of_way(self) -> bool:
        if self.ego_entered:
            return not self.violation
        return self._ego_turn()

    def _entry_violation(self) -> bool:
        if self.ego_t_stop is None:
            return True
        # ego_entered is already set: evaluate the turn as it stood just before entering.
        self.ego_entered = False
        ok = self._ego_turn()
        self.ego_entered = True
        return not ok
