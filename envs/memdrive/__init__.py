"""memdrive: memory-dependent intersection scenarios on highway-env (numpy + gymnasium only)."""

from __future__ import annotations

import warnings

import gymnasium

from memdrive.scenario import ACCEL_BINS, INFO_KEYS

ENV_IDS: tuple[str, ...] = (
    "memdrive/AllWayStop-v0",
    "memdrive/OccludedCrossing-v0",
    "memdrive/UnprotectedLeft-v0",
)
# The same scenarios with reward version 1 (docs/scenarios.md, "Reward"): -v0 keeps the published reward.
ENV_IDS_V1: tuple[str, ...] = tuple(e.replace("-v0", "-v1") for e in ENV_IDS)
# Reward version 1 and observation version 1: every object row adds its velocity in the ego frame.
ENV_IDS_V2: tuple[str, ...] = tuple(e.replace("-v0", "-v2") for e in ENV_IDS)
# The long-horizon tier (docs/scenarios.md, "Long-horizon tier"): the decisive event 30-60 s before the decision.
ENV_IDS_LONG: tuple[str, ...] = (
    "memdrive/AllWayStopLong-v0",
    "memdrive/OccludedCrossingLong-v0",
    "memdrive/UnprotectedLeftLong-v0",
)
ALL_ENV_IDS: tuple[str, ...] = ENV_IDS + ENV_IDS_V1 + ENV_IDS_V2 + ENV_IDS_LONG
_ENTRY_POINTS = {
    "memdrive/AllWayStop-v0": "memdrive.all_way_stop:AllWayStopEnv",
    "memdrive/OccludedCrossing-v0": "memdrive.occluded_crossing:OccludedCrossingEnv",
    "memdrive/UnprotectedLeft-v0": "memdrive.unprotected_left:UnprotectedLeftEnv",
}
_LONG_ENTRY_POINTS = {
    "memdrive/AllWayStopLong-v0": "memdrive.long_tier:AllWayStopLongEnv",
    "memdrive/OccludedCrossingLong-v0": "memdrive.long_tier:OccludedCrossingLongEnv",
    "memdrive/UnprotectedLeftLong-v0": "memdrive.long_tier:UnprotectedLeftLongEnv",
}


def register_envs() -> None:
    """Register the memdrive ids with gymnasium; safe to call more than once."""
    for env_id, entry in _ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry, disable_env_checker=False)
        v1 = env_id.replace("-v0", "-v1")
        if v1 not in gymnasium.registry:
            gymnasium.register(id=v1, entry_point=entry, disable_env_checker=False, kwargs={"reward_version": 1})
        v2 = env_id.replace("-v0", "-v2")  # the -v1 reward, and object rows with their velocities
        if v2 not in gymnasium.registry:
            gymnasium.register(id=v2, entry_point=entry, disable_env_checker=False,
                               kwargs={"reward_version": 1, "observation_version": 1})
    for env_id, entry in _LONG_ENTRY_POINTS.items():  # one version so far: the short tier's -v0 reward
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry, disable_env_checker=False)


register_envs()

# gymnasium calls an id "out of date" once a higher version exists. Here no id is deprecated: -v0 keeps the
# published reward, -v1 is the other reward version, -v2 adds object velocities, and all stay supported.
warnings.filterwarnings("ignore", message=r".*memdrive/\w+-v[01] is out of date", category=DeprecationWarning)

from memdrive.experts import POLICY_NAMES, REFERENCE_POLICIES, RULE_BASELINES, make_policy  # noqa: E402

__all__ = ["ACCEL_BINS", "ALL_ENV_IDS", "ENV_IDS", "ENV_IDS_LONG", "ENV_IDS_V1", "ENV_IDS_V2", "INFO_KEYS", "POLICY_NAMES", "REFERENCE_POLICIES", "RULE_BASELINES", "make_policy",
           "register_envs"]
