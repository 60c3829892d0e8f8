"""Shared test fixtures: the CPU-test-sized model and the machine settings every test file wants."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pytest

# A CPU-test-sized COMPACT-VA: 32-d, one layer, 8 frames of history in three levels (tests import it).
TINY: dict[str, Any] = dict(d_model=32, n_heads=2, n_layers=1, history=8, levels=((2, 16), (2, 4), (4, 1)),
                            ego_history=4)


@pytest.fixture
def tiny_config() -> Callable[..., Any]:
    """Factory: tiny_config(variant="compact", **overrides) -> CompactVAConfig of the TINY size."""
    from compact_agent.model.config import CompactVAConfig

    def make(variant: str = "compact", **overrides: Any) -> CompactVAConfig:
        return CompactVAConfig.small(variant, **{**TINY, **overrides})

    return make
