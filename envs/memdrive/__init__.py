"""memdrive: memory-dependent intersection scenarios on highway-env (numpy + gymnasium only)."""

from __future__ import annotations

import gymnasium

from memdrive.scenario import ACCEL_BINS, INFO_KEYS

ENV_IDS: tuple[str, ...] = (
    "memdrive/AllWayStop-v0",
    "memdrive/OccludedCrossing-v0",
    "memdrive/UnprotectedLeft-v0",
)
_ENTRY_POINTS = {
    "memdrive/AllWayStop-v0": "memdrive.all_way_stop:AllWayStopEnv",
    "memdrive/OccludedCrossing-v0": "memdrive.occluded_crossing:OccludedCrossingEnv",
    "memdrive/UnprotectedLeft-v0": "memdrive.unprotected_left:UnprotectedLeftEnv",
}


def register_envs() -> None:
    """Register the memdrive ids with gymnasium; safe to call more than once."""
    for env_id, entry in _ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            gymnasium.register(id=env_id, entry_point=entry, disable_env_checker=False)


register_envs()

from memdrive.experts import POLICY_NAMES, make_policy  # noqa: E402

__all__ = ["ACCEL_BINS", "ENV_IDS", "INFO_KEYS", "POLICY_NAMES", "make_policy", "register_envs"]
