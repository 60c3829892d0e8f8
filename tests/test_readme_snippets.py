"""README.md: its python snippets run as written, in order, in one scope (the README's promise to new users).

Here in the checkout; tests/test_packaging.py runs them again from the wheel, outside the checkout.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import gymnasium as gym
import pytest
import torch

import compact_agent

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
NEEDS_POLICY = ("load_policy", "evaluate_policy")


def _run(code: str, scope: dict[str, Any]) -> None:
    threads = torch.get_num_threads()
    try:
        exec(compile(code, str(README), "exec"), scope)  # noqa: S102 -- our own README
    finally:
        torch.set_num_threads(threads)


def _env_scope() -> dict[str, Any]:
    """The names the first snippet defines, for the snippets that follow it when it cannot run."""
    import memdrive

    return {"__name__": "readme", "gym": gym, "memdrive": memdrive, "compact_agent": compact_agent,
            "env": gym.make("memdrive/OccludedCrossing-v1")}


def test_readme_has_the_four_snippets() -> None:
    assert len(BLOCKS) == 4
    assert "load_policy(" in BLOCKS[0] and "evaluate_policy(" in BLOCKS[1]
    assert "load_pretrained(" in BLOCKS[2] and "make_policy(" in BLOCKS[3]


def test_gymnasium_and_sb3_snippets_run() -> None:
    pytest.importorskip("stable_baselines3")
    scope: dict[str, Any] = {"__name__": "readme"}
    _run(BLOCKS[0], scope)
    assert scope["done"] and isinstance(scope["info"]["arrived"], bool)
    _run(BLOCKS[1], scope)
    assert isinstance(scope["mean_return"], float)


def test_torchrl_and_rule_policy_snippets_run() -> None:
    scope = _env_scope()
    for block in BLOCKS[2:]:
        assert not any(name in block for name in NEEDS_POLICY)
        _run(block, scope)
    episode = scope["episode"]
    assert episode["next", "done"][-1].item()  # the rollout ran to the episode's end
    assert 0.0 <= scope["aggregate"]([scope["episode_record"](scope["infos"])])["metrics"]["success_rate"] <= 1.0
