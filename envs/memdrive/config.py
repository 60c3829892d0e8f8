"""The config and reward contract of the memdrive scenarios: keys, ranges, validation, reward terms.

`ConfigurableScenario` reads, checks and updates a scenario's config (the constructor's kwargs,
`default_config()`, `configure()`); `memdrive.scenario.MemDriveEnv` simulates the episode it configures.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from types import FrameType
from typing import Any

import numpy as np

from memdrive.metrics import DEFAULT_CONFIG as METRICS_DEFAULTS

# Reward terms (documented in docs/scenarios.md).
R_ARRIVE = 1.0
R_COLLISION = -1.0
R_VIOLATION = -0.5
R_ROLL_THROUGH = -0.3
R_TIME = -0.01
# Reward terms (docs/scenarios.md, "Reward"); `reward_version` picks the defaults, `reward={...}` overrides
# terms. Version 0 is the reward of the -v0 ids, kept bit for bit; version 1 (the -v1 ids) prices going
# early above any time it saves and makes waiting after the right of way is granted cost time.
# `late` is off in both versions (so neither changes); it prices the Go SR deadline that `wait` spreads thin.
REWARD_TERMS: tuple[str, ...] = ("time", "wait", "late", "arrive", "collision", "violation", "roll_through",
                                 "timeout")
REWARDS: dict[int, dict[str, float]] = {
    0: {"time": R_TIME, "wait": 0.0, "late": 0.0, "arrive": R_ARRIVE, "collision": R_COLLISION,
        "violation": R_VIOLATION, "roll_through": R_ROLL_THROUGH, "timeout": 0.0},
    1: {"time": -0.01, "wait": -0.03, "late": 0.0, "arrive": 1.0, "collision": -4.0, "violation": -2.5,
        "roll_through": -1.0, "timeout": -1.0},
}
# Seconds of waiting with the right of way after which `late` fires: the Go SR tolerance t_tol of
# docs/metrics.md, so the term charges exactly the departures Go SR counts as failures.
LATE_AFTER_S = METRICS_DEFAULTS.t_tol


def step_reward(terms: Mapping[str, float], *, new_violation: bool, new_roll_through: bool, crashed: bool,
                arrived: bool, waiting: bool, timed_out: bool, new_late: bool = False) -> float:
    """One decision step's reward from its events: each term is added when, and only when, its event happens."""
    r = terms["time"]
    r += terms["wait"] if waiting else 0.0
    r += terms["late"] if new_late else 0.0
    r += terms["violation"] if new_violation else 0.0
    r += terms["roll_through"] if new_roll_through else 0.0
    r += terms["collision"] if crashed else 0.0
    r += terms["arrive"] if arrived else 0.0
    r += terms["timeout"] if timed_out else 0.0
    return float(r)

# Common config: key -> (type, low, high, default). Scenario classes add their own keys.
COMMON_SPEC: dict[str, tuple[type, float, float, Any]] = {
    "simulation_frequency": (int, 1, 120, 12),
    "policy_frequency": (int, 1, 60, 4),
    "time_limit": (float, 1.0, 600.0, 40.0),
    "sensor_range": (float, 10.0, 300.0, 100.0),
    "render_size": (int, 64, 2048, 256),
    "reward_version": (int, 0, 1, 0),
    # 1 (the -v2 ids): each object row adds its velocity [vx, vy] in the ego frame (9 columns instead of 7), as
    # a tracker would estimate it; 0 keeps the -v0/-v1 observation bit for bit.
    "observation_version": (int, 0, 1, 0),
}
ACTION_TYPES = ("discrete", "continuous")
# Where the reference policies are validated (expert >= 98% success, rule-history within 5 points of it;
# scripts/config_ranges.py, docs/scenarios.md): a value outside is accepted, with a warning. Scenario classes
# add theirs in VALIDATED.
COMMON_VALIDATED: dict[str, tuple[float, float]] = {"time_limit": (20.0, 600.0), "simulation_frequency": (4, 120)}


class ConfigRangeWarning(UserWarning):
    """A config value outside the range where the reference policies are validated."""


class UnknownConfigKeyError(ValueError, TypeError):
    """An unknown env kwarg: a ValueError by this project's rules, a TypeError by Python's (torchrl's
    GymEnv probes for `frameskip` support by catching the TypeError of an unexpected keyword argument)."""


def check_number(key: str, value: Any, typ: type, lo: float, hi: float) -> Any:
    """`value` as a `typ` in [lo, hi], or a one-line ValueError naming the key, the value and the range."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"config {key}={value!r}: expected a {typ.__name__} in [{lo}, {hi}]")
    # Finite and in range first: NaN/inf would otherwise reach int() and raise an error naming no key.
    if not (np.isfinite(float(value)) and lo <= float(value) <= hi):
        raise ValueError(f"config {key}={value!r} out of range: expected a finite {typ.__name__} in [{lo}, {hi}]")
    if typ is int and float(value) != int(value):
        raise ValueError(f"config {key}={value!r}: expected an integer in [{lo}, {hi}]")
    return typ(value)


def same_value(a: Any, b: Any) -> bool:
    """Do two spellings of one config value agree (12 and 12.0 do; occluder lists compare element-wise)?"""
    if a is b:
        return True
    if isinstance(a, (list, tuple, np.ndarray)) or isinstance(b, (list, tuple, np.ndarray)):
        try:
            return bool(np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float)))
        except (TypeError, ValueError):
            return False
    # bool and str are told apart from numbers: True == 1 and "3" != 3 would hide a type error.
    if isinstance(a, (bool, str)) != isinstance(b, (bool, str)) or isinstance(a, bool) != isinstance(b, bool):
        return False
    try:
        return bool(a == b)
    except (TypeError, ValueError):
        return False


def merge_config(config: Any, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """One dict from highway-env's `config={...}` and memdrive's keyword arguments (a key in both must agree)."""
    if config is None:
        return dict(kwargs)
    if not isinstance(config, Mapping):
        raise ValueError(f"config={config!r}: expected a dict of config keys (see default_config()) or None")
    if "render_mode" in config:
        # gym.make handles render_mode itself (render wrappers, metadata checks): inside config it would be bypassed.
        raise ValueError(f"config['render_mode']={config['render_mode']!r}: render_mode is not a config key; "
                         f"expected it as gym.make(id, render_mode=...) or the constructor's render_mode")
    for key in sorted(config.keys() & kwargs.keys()):
        if not same_value(config[key], kwargs[key]):
            raise ValueError(f"config key {key!r} given twice with different values: config[{key!r}]="
                             f"{config[key]!r} and keyword argument {key}={kwargs[key]!r}; give it once")
    return {**config, **kwargs}


def _user_stacklevel() -> int:
    """The `stacklevel` that points a warning at the first caller outside memdrive and gymnasium (the user's
    `gym.make`, constructor, `configure` or `validate_config` call, however deep the call came from)."""
    import os
    import sys

    import gymnasium

    inside = (os.path.dirname(__file__), os.path.dirname(gymnasium.__file__))
    frame: FrameType | None = sys._getframe(1)  # the frame that calls warnings.warn is stacklevel 1
    level = 1
    while frame is not None and frame.f_code.co_filename.startswith(inside):
        frame, level = frame.f_back, level + 1
    return level


class ConfigurableScenario:
    """The config half of a memdrive scenario env: its keys (COMMON_SPEC plus the class's SPEC), validation
    with one-line errors, range warnings (VALIDATED), and `configure()` updates applied at the next reset."""

    SCENARIO = "base"
    SPEC: dict[str, tuple[type, float, float, Any]] = {}
    VALIDATED: dict[str, tuple[float, float]] = {}
    config: dict[str, Any]
    _pending_config: dict[str, Any] | None

    @classmethod
    def default_config(cls) -> dict[str, Any]:
        """Every config key with its default, as a fresh dict (highway-env's `Env.default_config()`)."""
        out: dict[str, Any] = {key: default for key, (_, _, _, default) in {**COMMON_SPEC, **cls.SPEC}.items()}
        out["action_type"] = ACTION_TYPES[0]
        out.update({key: None for key in cls._extra_keys()})  # None: drawn per episode
        return out

    def configure(self, config: Mapping[str, Any] | None) -> None:
        """Update some config keys (highway-env's `env.configure`); they take effect at the next `reset()`.

        Validated now, exactly like the constructor's kwargs, over the config already set (keys not given
        keep their value); an invalid update raises and changes nothing. The running episode keeps the
        config it was drawn with: `env.config` is the config in force, updated at the next `reset()`.
        """
        update = merge_config(config, {})
        if not update:
            return
        base = self._pending_config if self._pending_config is not None else self.config
        self._pending_config = self._validate({**base, **update})

    @classmethod
    def validate_config(cls, config: Mapping[str, Any] | None = None, **kwargs: Any) -> dict[str, Any]:
        """The full config that the constructor's `config` and keyword arguments give (defaults filled in),
        checked as the constructor checks it, without building an env; raises ValueError
        (UnknownConfigKeyError for a key the scenario does not have)."""
        return cls._validate(merge_config(config, kwargs))

    @classmethod
    def _validate(cls, config: dict[str, Any]) -> dict[str, Any]:
        spec = {**COMMON_SPEC, **cls.SPEC}
        unknown = sorted(set(config) - set(spec) - set(cls._extra_keys()) - {"action_type"}, key=str)
        if unknown:
            raise UnknownConfigKeyError(
                f"unexpected keyword argument {unknown[0]!r}: unknown config key for {cls.SCENARIO}; allowed keys: "
                f"{sorted(set(spec) | set(cls._extra_keys()) | {'action_type', 'render_mode'})}")
        action_type = config.get("action_type", ACTION_TYPES[0])
        if not isinstance(action_type, str) or action_type not in ACTION_TYPES:
            raise ValueError(f"config action_type={action_type!r}: expected one of {ACTION_TYPES}")
        out: dict[str, Any] = {}
        for key, (typ, lo, hi, default) in spec.items():
            out[key] = check_number(key, config[key], typ, lo, hi) if key in config else default
        out["action_type"] = action_type
        for key in cls._extra_keys():
            out[key] = cls._validate_extra(key, config.get(key))
        cls._validate_pairs(out)
        sim, pol = out["simulation_frequency"], out["policy_frequency"]
        if sim % pol != 0:
            raise ValueError(f"config simulation_frequency={sim} must be a multiple of policy_frequency={pol}")
        for key, (lo, hi) in {**COMMON_VALIDATED, **cls.VALIDATED}.items():
            if key in config and not lo <= out[key] <= hi:
                warnings.warn(f"memdrive {cls.SCENARIO}: config {key}={out[key]} is outside [{lo}, {hi}], the range "
                              "where the reference policies are validated (docs/scenarios.md); the expert's "
                              "success there is not guaranteed", ConfigRangeWarning, stacklevel=_user_stacklevel())
        return out

    @classmethod
    def _extra_keys(cls) -> tuple[str, ...]:
        return ("reward",)

    @classmethod
    def _validate_extra(cls, key: str, value: Any) -> Any:
        if key != "reward" or value is None:
            return value
        if not isinstance(value, Mapping):
            raise ValueError(f"config reward={value!r}: expected a dict of reward terms {{term: value}} with "
                             f"terms among {list(REWARD_TERMS)}")
        out = {}
        for term, v in value.items():
            if term not in REWARD_TERMS:
                raise ValueError(f"config reward[{term!r}]: unknown reward term; expected one of {list(REWARD_TERMS)}")
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
                raise ValueError(f"config reward[{term!r}]={v!r}: expected a finite number")
            out[str(term)] = float(v)
        return out

    @classmethod
    def _validate_pairs(cls, config: dict[str, Any]) -> None:
        for key in config:
            if key.endswith("_min"):
                base = key[:-4]
                if base + "_max" in config and config[key] > config[base + "_max"]:
                    raise ValueError(f"config {key}={config[key]} must be <= {base}_max={config[base + '_max']}")
