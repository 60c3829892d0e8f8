"""OccludedCrossing: two-way stop; walls along the near cross street hide it from the stop line."""

from __future__ import annotations

from typing import Any

import numpy as np

from memdrive.scenario import MemDriveEnv, rect_on_road
from memdrive.vehicles import Vehicle

EGO_BRAKE = 2.0
GAP_GO = 5.5  # s: right of way needs every cross vehicle at least this far (in time) from the conflict
GAP_VIOLATION = 4.0  # s: entering with a cross vehicle closer than this is a failure to yield


class OccludedCrossingEnv(MemDriveEnv):
    """The ego (stop sign) crosses a priority street whose near part is hidden at the line."""

    SCENARIO = "OccludedCrossing"
    STOP_APPROACHES = (0,)
    SPEC = {
        "time_limit": (float, 1.0, 600.0, 35.0),
        "hidden_prob": (float, 0.0, 1.0, 0.5),
        "n_background_max": (int, 0, 4, 2),
        "ego_start_min": (float, 20.0, 150.0, 40.0),
        "ego_start_max": (float, 20.0, 150.0, 50.0),
        "wall_length_min": (float, 10.0, 100.0, 35.0),
        "wall_length_max": (float, 10.0, 100.0, 50.0),
        "cross_speed_min": (float, 1.0, 15.0, 9.0),
        "cross_speed_max": (float, 1.0, 15.0, 12.0),
    }
    VALIDATED = {"policy_frequency": (3, 12), "ego_start_max": (50.0, 150.0), "wall_length_min": (10.0, 35.0),
                 "wall_length_max": (10.0, 55.0), "cross_speed_min": (1.0, 11.5), "cross_speed_max": (4.5, 12.0)}

    @classmethod
    def _extra_keys(cls) -> tuple[str, ...]:
        return (*super()._extra_keys(), "occluders")

    @classmethod
    def _validate_extra(cls, key: str, value: Any) -> Any:
        if key != "occluders":
            return super()._validate_extra(key, value)
        if value is None:
            return None
        rects = []
        try:
            items = list(value)
        except TypeError as exc:
            raise ValueError(f"config occluders={value!r}: expected a list of (x0, y0, x1, y1)") from exc
        for k, r in enumerate(items):
            try:
                arr = np.asarray(r, dtype=float).reshape(-1)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"config occluders[{k}]={r!r}: expected 4 numbers (x0, y0, x1, y1)") from exc
            if arr.shape != (4,) or not np.all(np.isfinite(arr)) or arr[0] >= arr[2] or arr[1] >= arr[3]:
                raise ValueError(f"config occluders[{k}]={r!r}: expected (x0, y0, x1, y1) with x0 < x1, y0 < y1")
            if rect_on_road(tuple(arr)):
                raise ValueError(f"config occluders[{k}]={r!r} overlaps the road: occluders must lie outside "
                                 f"|x| <= 4 and |y| <= 4")
            if np.max(np.abs(arr)) > 200:
                raise ValueError(f"config occluders[{k}]={r!r}: coordinates must lie in [-200, 200]")
            rects.append(arr)
        return np.array(rects).reshape(-1, 4)

    def _sample(self, rng: np.random.Generator) -> None:
        c = self.config
        d0 = float(rng.uniform(c["ego_start_min"], c["ego_start_max"]))
        v0 = float(rng.uniform(7.5, 9.0))
        self._spawn_ego(self.map.index[(0, "straight")], d0, v0)
        if c["occluders"] is not None:
            self.occluder_rects = c["occluders"].copy()
        else:
            rects = []
            for side in (-1.0, 1.0):  # west wall hides eastbound traffic, east wall hides westbound
                near = float(rng.uniform(8.5, 10.0))
                length = float(rng.uniform(c["wall_length_min"], c["wall_length_max"]))
                gap = float(rng.uniform(0.5, 1.5))
                depth = float(rng.uniform(2.5, 6.0))
                x0, x1 = sorted((side * near, side * (near + length)))
                rects.append((x0, -4.0 - gap - depth, x1, -4.0 - gap))
            self.occluder_rects = np.array(rects)
        t_stop = (d0 - 1.0 - v0**2 / (2 * EGO_BRAKE)) / v0 + v0 / EGO_BRAKE - 0.57  # calibrated on the expert
        self.hidden_episode = bool(rng.random() < c["hidden_prob"])
        ego_route = self.ego.route
        main_side = int(rng.choice([1, 3]))
        n0 = len(self.vehicles)
        self.case = "none"
        if self.hidden_episode:
            # Seen far away on the approach, inside the hidden stretch when the ego is at the line.
            # 2.8-4.8 s from the conflict at the stop: far enough to be behind the wall, too close to go.
            self._add_cross(rng, main_side, ego_route, t_stop, None, float(rng.uniform(2.8, 4.8)))
            self.case = "hidden" if len(self.vehicles) > n0 else "none"
        elif rng.random() < 0.5:
            # Control: also seen on the approach, but far enough that going at once is safe.
            self._add_cross(rng, main_side, ego_route, t_stop, None, float(rng.uniform(9.0, 14.0)))
            self.case = "control" if len(self.vehicles) > n0 else "none"
        for _ in range(int(rng.integers(0, c["n_background_max"] + 1))):
            # Background: passes the crossing well before the ego reaches the line.
            side = int(rng.choice([1, 3]))
            self._add_cross(rng, side, ego_route, t_stop, None, -float(rng.uniform(2.0, 8.0)))

    def _scenario_extra(self) -> dict[str, Any]:
        """Whether this episode drew the seen-then-hidden vehicle, and the case that was spawned.

        `case`: "hidden" (seen on the approach, hidden at the line, too close to go), "control" (seen, far
        enough to go at once) or "none" (no such vehicle; background traffic only).
        """
        return {"hidden_episode": bool(self.hidden_episode), "case": self.case}

    def _add_cross(self, rng: np.random.Generator, side: int, ego_route: int, t_stop: float,
                   dist_at_stop: float | None, ttc_at_stop: float | None) -> None:
        c = self.config
        route = self.map.index[(side, "straight")]
        v = float(rng.uniform(c["cross_speed_min"], c["cross_speed_max"]))
        conf = self.map.conflict(route, ego_route)
        assert conf is not None
        s_in = conf[0]
        d = dist_at_stop if dist_at_stop is not None else v * float(ttc_at_stop)  # type: ignore[arg-type]
        front = s_in - d - v * t_stop
        if front < 5.0:
            return  # would start before the modelled road: skip rather than teleport
        for o in self.vehicles[1:]:
            if o.route == route and abs(o.front - front) < 2.0 * max(v, o.v):
                return  # keep a 2 s headway on the same lane
        self.vehicles.append(Vehicle(route=route, s=front - 2.25, v=v, v_desired=v))

    def cross_threats(self, gap: float) -> bool:
        """Is any cross vehicle inside the ego's conflict zone or less than `gap` seconds from it?"""
        for j in range(1, len(self.vehicles)):
            vj = self.vehicles[j]
            if not vj.active:
                continue
            conf = self._conflict(j, 0)
            if conf is None:
                continue
            s_in, s_out = conf[0], conf[1]
            if vj.rear > s_out + 1.2:
                continue  # already past
            if self.occupies(j, s_in, s_out) or self.time_to_zone(j, s_in - 1.2) < gap:
                return True
        return False

    def _compute_right_of_way(self) -> bool:
        if self.ego_entered:
            return not self.violation
        return self.ego_t_stop is not None and not self.cross_threats(GAP_GO)

    def _entry_violation(self) -> bool:
        return self.ego_t_stop is None or self.cross_threats(GAP_VIOLATION)
