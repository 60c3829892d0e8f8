"""docs/torchrl.md: its code blocks run, in order, as one script (the page's promise to torchrl users)."""

from __future__ import annotations

import re
from pathlib import Path

import torch

PAGE = Path(__file__).resolve().parents[1] / "docs" / "torchrl.md"


def test_every_code_block_of_the_torchrl_page_runs() -> None:
    blocks = re.findall(r"```python\n(.*?)```", PAGE.read_text(), flags=re.S)
    assert len(blocks) >= 4
    threads = torch.get_num_threads()
    try:
        scope: dict = {"__name__": "docs_torchrl"}
        exec(compile("\n".join(blocks), str(PAGE), "exec"), scope)  # noqa: S102 -- our own docs page
    finally:
        torch.set_num_threads(threads)
    assert torch.isfinite(scope["loss"]).all()
