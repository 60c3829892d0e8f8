"""compact-agent: COMPACT-VA planning-aligned token compression as torchrl policies, on memdrive scenarios."""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

# Public API, imported lazily so `import compact_agent` (and the CLI's --help) does not pay for torch.
_EXPORTS = {
    "CompactVAConfig": "compact_agent.model.config",
    "VARIANTS": "compact_agent.model.config",
    "CompactVA": "compact_agent.model.backbone",
    "compute_bc_loss": "compact_agent.model.backbone",
    "make_actor": "compact_agent.policy.actor",
    "CompactVAActor": "compact_agent.policy.actor",
    "make_critic": "compact_agent.policy.actor",
    "get_model": "compact_agent.policy.actor",
    "make_env_transforms": "compact_agent.policy.actor",
    "wrap_env": "compact_agent.policy.actor",
    "save": "compact_agent.policy.saving",
    "load": "compact_agent.policy.saving",
    "load_stepper": "compact_agent.policy.stepper",
    "load_pretrained": "compact_agent.policy.saving",
    "load_policy": "compact_agent.runners.gym_policy",
    "GymPolicy": "compact_agent.runners.gym_policy",
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    """Resolve the public names on first use."""
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'compact_agent' has no attribute {name!r}")


def __dir__() -> list[str]:
    """The module's names plus the lazily imported public API (so `dir()` and completion show them)."""
    return sorted(set(globals()) | set(_EXPORTS))
