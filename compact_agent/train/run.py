"""The state of one training run that every phase (BC, DAgger, PPO, evaluation) reads and updates."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # typing only: `compact-agent train --help` must not import torch
    import numpy as np

    from compact_agent.policy.actor import CompactVAActor
    from compact_agent.train.checkpoint import RunState
    from compact_agent.train.logging import RunLogger
    from compact_agent.train.recipe import Recipe


@dataclass
class Run:
    """Everything a phase needs: the recipe, the run directory, the model, counters, logging, checkpoints."""

    recipe: Recipe
    out: Path
    logger: RunLogger
    np_rng: np.random.Generator
    state: RunState
    actor: CompactVAActor | None = None
    data: dict[str, str] = field(default_factory=dict)  # env id -> dataset path
    metrics: dict[str, Any] = field(default_factory=dict)
    resume_from: Path | None = None  # the checkpoint a phase restores its optimizer/RNG from, then cleared
    resume_meta: dict[str, Any] = field(default_factory=dict)
    progress: bool = True
    cache: dict[str, Any] = field(default_factory=dict)  # what phases share in one process (data, tokenizer)

    def save(self, tag: str, phase: str, optimizers: Mapping[str, Any] | None = None,
             modules: Mapping[str, Any] | None = None) -> Path:
        """Checkpoint the actor, optimizers, training-only `modules`, RNG and counters under `checkpoints/<tag>`."""
        from compact_agent.train.checkpoint import save_checkpoint

        meta = {
            "phase": phase,
            "recipe": self.recipe.to_dict(),
            "variant": self.recipe.variant,
            "env": list(self.recipe.env),
            "data": dict(self.data),
            "metrics": dict(self.metrics),
            "counters": self.state.to_dict(),
        }
        if self.actor is None:
            raise RuntimeError("Run.save before the actor was built")
        return save_checkpoint(self.out, tag, self.actor, meta, optimizers=optimizers, np_rng=self.np_rng,
                               keep=self.recipe.keep_checkpoints, modules=modules)

    def restore(self, phase: str, optimizers: Mapping[str, Any] | None = None,
                modules: Mapping[str, Any] | None = None) -> bool:
        """If resuming inside `phase`, load its optimizers, training-only `modules` and RNG state; return whether
        it did."""
        from compact_agent.train.checkpoint import load_training_state

        if self.resume_from is None or self.resume_meta.get("phase") != phase:
            return False
        load_training_state(self.resume_from, optimizers=optimizers, np_rng=self.np_rng, modules=modules)
        self.resume_from = None
        return True
