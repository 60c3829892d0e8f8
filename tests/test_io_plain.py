"""`io.plain`, the package's one JSON sanitiser (episode infos, training metadata, metrics records)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from compact_agent.io import plain


def test_numpy_torch_paths_and_nesting_become_plain_json() -> None:
    value = {"a": np.float32(1.5), "b": np.arange(3), "c": torch.tensor(2.0), "d": torch.ones(2, dtype=torch.int64),
             "e": Path("/x/y"), "f": (np.bool_(True), None, "s"), 3: {"g": [np.int64(7)]}}
    out = plain(value)
    assert out == {"a": 1.5, "b": [0, 1, 2], "c": 2.0, "d": [1, 1], "e": "/x/y", "f": [True, None, "s"],
                   "3": {"g": [7]}}
    assert json.loads(json.dumps(out)) == out
    assert type(out["b"][0]) is int and type(out["f"][0]) is bool


def test_nan_is_kept_and_unknown_types_name_their_key() -> None:
    assert math.isnan(plain({"x": np.float64("nan")})["x"])
    with pytest.raises(ValueError, match=r"info\.pose=<object .*expected a JSON-representable value, got object"):
        plain({"pose": object()}, "info")
