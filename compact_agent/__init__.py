"""compact-agent: COMPACT-VA planning-aligned token compression as torchrl policies, on memdrive scenarios."""

from __future__ import annotations

__version__ = "0.1.0"
