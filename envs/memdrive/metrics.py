"""Behavioural metrics of docs/metrics.md, computed from the per-step info dicts alone.

`episode_record(infos)` turns one episode's info log into a flat, JSON-ready record; `aggregate(records)`
turns records into rates (Wilson 95% intervals) and means (seeded bootstrap intervals), each with counts;
`paired_difference(a, b, metric)` compares two methods on the same seeds. The exact definitions, including
what "departure" means, are in docs/metrics.md; keep the two in step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

REQUIRED_KEYS: tuple[str, ...] = (
    "time",
    "ego_speed",
    "line_offset",
    "stop_required",
    "right_of_way",
    "crashed",
    "violation",
    "arrived",
    "background_crash",
    "seed",
)

# The results-JSON metrics of docs/contracts.md, in table order, then the extras reported beside them.
METRICS: tuple[str, ...] = (
    "go_sr",
    "stop_sr",
    "roll_through_rate",
    "stop_pos_err_m",
    "stop_dur_err_s",
    "collision_rate",
    "violation_rate",
    "success_rate",
    "timeout_rate",
)
EXTRA_METRICS: tuple[str, ...] = ("stop_sr_v01", "roll_through_rate_v01", "background_crash_rate")
ALL_METRICS: tuple[str, ...] = METRICS + EXTRA_METRICS
MEAN_METRICS: frozenset[str] = frozenset({"stop_pos_err_m", "stop_dur_err_s"})
RATE_METRICS: frozenset[str] = frozenset(ALL_METRICS) - MEAN_METRICS

_Z95 = 1.959963984540054  # two-sided 95% standard normal quantile


@dataclass(frozen=True)
class MetricsConfig:
    """Thresholds of the behavioural metrics (defaults as in docs/metrics.md)."""

    v_stop: float = 0.5  # m/s: below this the ego counts as stopped
    v_stop_strict: float = 0.1  # m/s: the CARLA/nuPlan threshold, reported beside the main one
    zone_min: float = -3.0  # m: stop zone, front bumper relative to the line (negative = before it)
    zone_max: float = 0.5
    t_tol: float = 2.0  # s: longest accepted delay between right of way and departure
    # Stops further back than this are queueing or a standing start, not a stop at the line: they are
    # ignored for the stop position (otherwise one standing start would dominate the mean error).
    approach_m: float = 10.0
    n_bootstrap: int = 2000
    bootstrap_seed: int = 0

    def __post_init__(self) -> None:
        for name in ("v_stop", "v_stop_strict", "t_tol", "approach_m"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ValueError(f"MetricsConfig.{name}={value!r}: expected a finite number > 0")
        if self.v_stop_strict > self.v_stop:
            raise ValueError(
                f"MetricsConfig.v_stop_strict={self.v_stop_strict!r}: expected <= v_stop={self.v_stop!r}"
            )
        for name in ("zone_min", "zone_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"MetricsConfig.{name}={value!r}: expected a finite number")
        if not self.zone_min < 0.0 <= self.zone_max:
            raise ValueError(
                f"MetricsConfig stop zone [{self.zone_min!r}, {self.zone_max!r}]: expected zone_min < 0 <= zone_max"
            )
        if self.approach_m < -self.zone_min:
            raise ValueError(
                f"MetricsConfig.approach_m={self.approach_m!r}: expected >= -zone_min={-self.zone_min!r}"
            )
        if not (isinstance(self.n_bootstrap, int) and self.n_bootstrap >= 100):
            raise ValueError(f"MetricsConfig.n_bootstrap={self.n_bootstrap!r}: expected an int >= 100")
        if not isinstance(self.bootstrap_seed, int):
            raise ValueError(f"MetricsConfig.bootstrap_seed={self.bootstrap_seed!r}: expected an int")

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain dict (for results JSON)."""
        return asdict(self)


DEFAULT_CONFIG = MetricsConfig()


def _column(infos: Sequence[Mapping[str, Any]], key: str, kind: type) -> np.ndarray:
    values = []
    for k, info in enumerate(infos):
        if key not in info:
            raise ValueError(f"info of step {k} has no key {key!r}: expected the keys {list(REQUIRED_KEYS)}")
        values.append(kind(info[key]))
    return np.asarray(values, dtype=kind)


def _opt(x: float | None) -> float | None:
    return None if x is None else float(x)


def episode_record(infos: Sequence[Mapping[str, Any]], config: MetricsConfig = DEFAULT_CONFIG) -> dict[str, Any]:
    """Summarise one episode from its per-step info dicts (after each env.step, in order)."""
    c, seed = _episode_columns(infos)
    t, v, x, row = c["time"], c["ego_speed"], c["line_offset"], c["right_of_way"]
    n = len(t)
    # The step period each sample stands for: time to the next sample (the last one stands for nothing).
    dt = np.append(np.diff(t), 0.0)

    # "Crossed" = front bumper beyond the far end of the stop zone, so a stop just past the line still counts.
    beyond = np.nonzero(x > config.zone_max)[0]
    k_cross = int(beyond[0]) if beyond.size else n
    crossed = bool(beyond.size)
    before = np.arange(n) < k_cross
    in_zone = (x >= config.zone_min) & (x <= config.zone_max)

    stop_mask = before & in_zone & (v < config.v_stop)
    stop_mask_strict = before & in_zone & (v < config.v_stop_strict)
    stopped_in_zone = bool(stop_mask.any())
    stopped_in_zone_strict = bool(stop_mask_strict.any())
    stop_required = bool(c["stop_required"].any())

    # Stop position: the last stopped sample before crossing within the approach window (the stop the ego
    # left from); stops further back are queueing or standing starts.
    approach_stops = np.nonzero(before & (x >= -config.approach_m) & (v < config.v_stop))[0]
    stop_position = float(x[approach_stops[-1]]) if approach_stops.size else None

    stop_time = float(t[np.argmax(stop_mask)]) if stopped_in_zone else None
    stop_duration = float(dt[stop_mask].sum())

    right_of_way_first, right_of_way_time, departure_time, departure_delay = _departure(
        t, v, row, before, stop_mask, crossed, config)

    any_crash = bool(c["crashed"].any())
    any_violation = bool(c["violation"].any())
    any_arrived = bool(c["arrived"].any())
    go_success = bool(
        stop_required
        and stopped_in_zone
        and crossed
        and any_arrived
        and not any_crash
        and not any_violation
        and departure_delay is not None
        and departure_delay <= config.t_tol
        # Starting to roll a moment before right of way is reported is anticipation, not a fault (entering
        # out of turn is a violation); but the ego must have right of way by the time it crosses.
        and right_of_way_time is not None
        and right_of_way_time <= t[k_cross]
    )
    scenario = infos[0].get("scenario")
    return {
        "seed": seed,
        "scenario": None if scenario is None else str(scenario),
        "steps": n,
        "end_time_s": float(t[-1]),
        "stop_required": stop_required,
        "crossed": crossed,
        "cross_time_s": float(t[k_cross]) if crossed else None,
        "stopped_in_zone": stopped_in_zone,
        "stopped_in_zone_v01": stopped_in_zone_strict,
        "rolled_through": bool(crossed and not stopped_in_zone),
        "rolled_through_v01": bool(crossed and not stopped_in_zone_strict),
        "stop_time_s": stop_time,
        "stop_position_m": stop_position,
        "stop_duration_s": stop_duration,
        "right_of_way_first_s": _opt(right_of_way_first),
        "right_of_way_time_s": _opt(right_of_way_time),
        "departure_time_s": _opt(departure_time),
        "departure_delay_s": _opt(departure_delay),
        "go_success": go_success,
        "arrived": any_arrived,
        "collision": any_crash,
        "violation": any_violation,
        "background_crash": bool(c["background_crash"].any()),
        "success": bool(any_arrived and not any_crash and not any_violation),
        "timeout": bool(not any_arrived and not any_crash),
    }


_EPISODE_COLUMNS: tuple[tuple[str, type], ...] = (
    ("time", float), ("ego_speed", float), ("line_offset", float), ("stop_required", bool), ("right_of_way", bool),
    ("crashed", bool), ("violation", bool), ("arrived", bool), ("background_crash", bool))


def _episode_columns(infos: Sequence[Mapping[str, Any]]) -> tuple[dict[str, np.ndarray], int]:
    """The info keys episode_record reads, one array per key over the steps, and the episode's one seed;
    ValueError on no steps, several seeds, non-finite values or a time that does not increase."""
    if len(infos) == 0:
        raise ValueError("episode_record: expected at least one info dict, got none")
    c = {key: _column(infos, key, typ) for key, typ in _EPISODE_COLUMNS}
    t, v, x = c["time"], c["ego_speed"], c["line_offset"]
    seeds = {int(info["seed"]) for info in infos}
    if len(seeds) != 1:
        raise ValueError(f"episode_record: expected one seed per episode, got {sorted(seeds)}")
    for name, arr in (("time", t), ("ego_speed", v), ("line_offset", x)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"episode_record: non-finite {name!r} values {arr[~np.isfinite(arr)][:3].tolist()}")
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"episode_record: 'time' must increase; step {k + 1} has {t[k + 1]} after {t[k]}")

    return c, seeds.pop()


def _departure(t: np.ndarray, v: np.ndarray, row: np.ndarray, before: np.ndarray, stop_mask: np.ndarray,
               crossed: bool, config: MetricsConfig
               ) -> tuple[float | None, float | None, float | None, float | None]:
    """(first right of way, the right of way charged, departure time, departure delay) after the ego's first
    stop in the zone (`stop_mask`); all None if it never stopped there."""
    n = len(t)
    # Departure: the last sample before crossing at which the ego was still stopped; after it the ego does
    # not stop again before crossing.
    right_of_way_first = None
    right_of_way_time = None
    departure_time = None
    departure_delay = None
    if bool(stop_mask.any()):
        k_stop = int(np.argmax(stop_mask))
        k_dep = int(np.nonzero(before & (v < config.v_stop))[0][-1]) if crossed else None
        if k_dep is not None:
            departure_time = float(t[k_dep])
        for s, e in _runs(row, k_stop):
            if right_of_way_first is None:
                right_of_way_first = float(t[s])
            # A right of way withdrawn within t_tol, that the ego did not take, is not charged: a policy within
            # the tolerance may miss it (e.g. a tied vehicle stopping a moment later takes the turn).
            withdrawn_early = e + 1 < n and t[e + 1] - t[s] < config.t_tol
            if withdrawn_early and (k_dep is None or e < k_dep):
                continue
            right_of_way_time = float(t[s])
            break
        if departure_time is not None and right_of_way_time is not None:
            departure_delay = departure_time - right_of_way_time
    return right_of_way_first, right_of_way_time, departure_time, departure_delay


def _runs(flags: np.ndarray, start: int) -> list[tuple[int, int]]:
    """(first, last) indices of the runs of True in flags[start:], as indices into flags."""
    out = []
    k, n = start, len(flags)
    while k < n:
        if flags[k]:
            e = k
            while e + 1 < n and flags[e + 1]:
                e += 1
            out.append((k, e))
            k = e + 1
        else:
            k += 1
    return out


def _by_seed(records: Sequence[Mapping[str, Any]], what: str) -> dict[int, Mapping[str, Any]]:
    out: dict[int, Mapping[str, Any]] = {}
    for r in records:
        seed = int(r["seed"])
        if seed in out:
            raise ValueError(f"{what}: seed {seed} appears twice; expected one episode per seed")
        out[seed] = r
    return out


def episode_values(
    records: Sequence[Mapping[str, Any]],
    metric: str,
    expert_records: Sequence[Mapping[str, Any]] | None = None,
) -> dict[int, float]:
    """Per-seed value of `metric` (0/1 for rates) for the episodes in its population."""
    if metric not in ALL_METRICS:
        raise ValueError(f"unknown metric {metric!r}: expected one of {list(ALL_METRICS)}")
    recs = _by_seed(records, "records")
    out: dict[int, float] = {}
    if metric == "stop_dur_err_s":
        if expert_records is None:
            return out
        expert = _by_seed(expert_records, "expert_records")
        for seed, r in recs.items():
            e = expert.get(seed)
            if e is None:
                continue
            if r["stop_required"] and r["stopped_in_zone"] and e["stop_required"] and e["stopped_in_zone"]:
                out[seed] = abs(float(r["stop_duration_s"]) - float(e["stop_duration_s"]))
        return out
    for seed, r in recs.items():
        if metric == "stop_pos_err_m":
            if r["stop_required"] and r["stop_position_m"] is not None:
                out[seed] = abs(float(r["stop_position_m"]))
        elif metric in ("go_sr", "stop_sr", "roll_through_rate", "stop_sr_v01", "roll_through_rate_v01"):
            if r["stop_required"]:
                field = {
                    "go_sr": "go_success",
                    "stop_sr": "stopped_in_zone",
                    "roll_through_rate": "rolled_through",
                    "stop_sr_v01": "stopped_in_zone_v01",
                    "roll_through_rate_v01": "rolled_through_v01",
                }[metric]
                out[seed] = float(bool(r[field]))
        else:
            field = {
                "collision_rate": "collision",
                "violation_rate": "violation",
                "success_rate": "success",
                "timeout_rate": "timeout",
                "background_crash_rate": "background_crash",
            }[metric]
            out[seed] = float(bool(r[field]))
    return out


def wilson_interval(successes: int, n: int, z: float = _Z95) -> tuple[float, float] | None:
    """Wilson score interval for a binomial proportion (None when n == 0)."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"wilson_interval: expected 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return None
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    # 0/n and n/n have exact end points; the formula leaves rounding noise there.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return (lo, hi)


def bootstrap_interval(values: Sequence[float] | np.ndarray, config: MetricsConfig = DEFAULT_CONFIG
                       ) -> tuple[float, float] | None:
    """Percentile bootstrap 95% interval of the mean, seeded by the config (None when empty)."""
    arr = np.asarray(values, dtype=float)
    if arr.size == 0:
        return None
    rng = np.random.default_rng(config.bootstrap_seed)
    idx = rng.integers(0, arr.size, size=(config.n_bootstrap, arr.size))
    means = arr[idx].mean(axis=1)
    lo, hi = np.quantile(means, [0.025, 0.975])
    return (float(lo), float(hi))


def aggregate(
    records: Sequence[Mapping[str, Any]],
    expert_records: Sequence[Mapping[str, Any]] | None = None,
    config: MetricsConfig = DEFAULT_CONFIG,
) -> dict[str, dict[str, Any]]:
    """Metrics, 95% intervals and counts over episode records.

    Returns {"metrics": {m: value|None}, "ci95": {m: [lo, hi]|None}, "counts": {m: [num, den]}}. For a rate,
    counts are (successes, population); for a mean, (episodes averaged over, population they come from).
    `stop_dur_err_s` needs the expert's records on the same seeds and is None without them.
    """
    recs = list(records)
    _by_seed(recs, "records")
    n_stop_req = sum(1 for r in recs if r["stop_required"])
    metrics: dict[str, Any] = {}
    ci95: dict[str, Any] = {}
    counts: dict[str, list[int]] = {}
    for m in ALL_METRICS:
        vals = episode_values(recs, m, expert_records)
        arr = np.asarray(list(vals.values()), dtype=float)
        if m in RATE_METRICS:
            k, n = int(arr.sum()), int(arr.size)
            metrics[m] = k / n if n else None
            interval = wilson_interval(k, n)
            counts[m] = [k, n]
        else:
            metrics[m] = float(arr.mean()) if arr.size else None
            interval = bootstrap_interval(arr, config)
            counts[m] = [int(arr.size), n_stop_req]
        ci95[m] = None if interval is None else [interval[0], interval[1]]
    return {"metrics": metrics, "ci95": ci95, "counts": counts}


def paired_difference(
    records_a: Sequence[Mapping[str, Any]],
    records_b: Sequence[Mapping[str, Any]],
    metric: str,
    expert_records: Sequence[Mapping[str, Any]] | None = None,
    config: MetricsConfig = DEFAULT_CONFIG,
) -> dict[str, Any]:
    """Mean of (a - b) over seeds where both are in the metric's population, with a bootstrap 95% interval."""
    va = episode_values(records_a, metric, expert_records)
    vb = episode_values(records_b, metric, expert_records)
    seeds = sorted(set(va) & set(vb))
    diffs = np.asarray([va[s] - vb[s] for s in seeds], dtype=float)
    interval = bootstrap_interval(diffs, config)
    return {
        "metric": metric,
        "n_pairs": int(diffs.size),
        "a": float(np.mean([va[s] for s in seeds])) if seeds else None,
        "b": float(np.mean([vb[s] for s in seeds])) if seeds else None,
        "diff": float(diffs.mean()) if diffs.size else None,
        "ci95": None if interval is None else [interval[0], interval[1]],
    }


def _seed_matrix(cells: Sequence[Sequence[Mapping[str, Any]]], metric: str, seeds: Sequence[int],
                 expert_records: Sequence[Mapping[str, Any]] | None) -> np.ndarray:
    values = [episode_values(c, metric, expert_records) for c in cells]
    return np.asarray([[v[s] for s in seeds] for v in values], dtype=float)


def seed_level_difference(
    cells_a: Sequence[Sequence[Mapping[str, Any]]],
    cells_b: Sequence[Sequence[Mapping[str, Any]]],
    metric: str,
    expert_records: Sequence[Mapping[str, Any]] | None = None,
    config: MetricsConfig = DEFAULT_CONFIG,
) -> dict[str, Any]:
    """a - b where each method is several training seeds (one records list each), with a 95% interval that
    carries training-seed variance: every bootstrap replicate resamples each method's training seeds and,
    shared by both, the episode seeds (so episodes stay paired).

    Only episode seeds in every cell's population count. Returns the per-training-seed means of each method,
    their mean and sd, the difference of the means, its interval and the counts.
    """
    if not cells_a or not cells_b:
        raise ValueError(f"seed_level_difference: expected >= 1 training seed per method, got "
                         f"{len(cells_a)} and {len(cells_b)}")
    pops = [set(episode_values(c, metric, expert_records)) for c in (*cells_a, *cells_b)]
    seeds = sorted(set.intersection(*pops))
    out: dict[str, Any] = {"metric": metric, "n_pairs": len(seeds), "train_seeds": [len(cells_a), len(cells_b)]}
    if not seeds:
        return out | {"a": None, "b": None, "diff": None, "ci95": None}
    a, b = _seed_matrix(cells_a, metric, seeds, expert_records), _seed_matrix(cells_b, metric, seeds, expert_records)
    rng = np.random.default_rng(config.bootstrap_seed)
    reps = np.empty(config.n_bootstrap)
    for i in range(config.n_bootstrap):
        e = rng.integers(0, len(seeds), size=len(seeds))
        ia = rng.integers(0, len(cells_a), size=len(cells_a))
        ib = rng.integers(0, len(cells_b), size=len(cells_b))
        reps[i] = a[ia][:, e].mean() - b[ib][:, e].mean()
    lo, hi = np.quantile(reps, [0.025, 0.975])
    per_a, per_b = a.mean(axis=1), b.mean(axis=1)
    return out | {
        "a_per_seed": per_a.tolist(), "b_per_seed": per_b.tolist(),
        "a": float(per_a.mean()), "b": float(per_b.mean()),
        "a_sd": float(per_a.std(ddof=1)) if per_a.size > 1 else None,
        "b_sd": float(per_b.std(ddof=1)) if per_b.size > 1 else None,
        "diff": float(per_a.mean() - per_b.mean()), "ci95": [float(lo), float(hi)],
    }
