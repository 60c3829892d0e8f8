"""Run logging: `metrics.jsonl` always, TensorBoard when it is installed, tqdm progress bars."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from compact_agent.io import plain

METRICS_FILE = "metrics.jsonl"


def tensorboard_available() -> bool:
    """Whether `torch.utils.tensorboard.SummaryWriter` can be used (the `tensorboard` package is installed)."""
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return False
    return True


class RunLogger:
    """Append scalar records to `<out>/metrics.jsonl` (and TensorBoard); hand out progress bars."""

    def __init__(self, out: str | Path, tensorboard: bool | None = None, progress: bool = True) -> None:
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.path = self.out / METRICS_FILE
        self._fh = open(self.path, "a", buffering=1)  # line-buffered: a killed run keeps every whole line
        self.progress = progress
        use_tb = tensorboard_available() if tensorboard is None else tensorboard
        self._tb = None
        if use_tb:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(log_dir=str(self.out / "tb"))

    def log(self, phase: str, step: int, values: Mapping[str, Any]) -> dict[str, Any]:
        """Write one record: `{"phase", "step", "time", **values}`; non-finite floats are written as null."""
        record: dict[str, Any] = {"phase": phase, "step": int(step), "time": time.time()}
        for key, value in values.items():
            value = plain(value, key)
            if isinstance(value, float) and not math.isfinite(value):
                value = None
            record[key] = value
        self._fh.write(json.dumps(record) + "\n")
        if self._tb is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)) and not isinstance(value, bool) and key not in ("step", "time"):
                    self._tb.add_scalar(f"{phase}/{key}", value, step)
        return record

    def bar(self, total: int, desc: str, initial: int = 0) -> tqdm:
        """A tqdm progress bar (disabled when the logger was made with progress=False)."""
        return tqdm(total=total, desc=desc, initial=initial, disable=not self.progress, dynamic_ncols=True,
                    leave=False)

    def close(self) -> None:
        """Flush and close the files."""
        self._fh.close()
        if self._tb is not None:
            self._tb.close()

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_metrics(out: str | Path, phase: str | None = None) -> list[dict[str, Any]]:
    """Read back `metrics.jsonl`, optionally only one phase; a torn last line (killed writer) is skipped."""
    path = Path(out) / METRICS_FILE
    records = []
    lines = path.read_text().splitlines() if path.is_file() else []
    for i, line in enumerate(lines):
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                continue  # only the last line can be torn by SIGKILL
            raise ValueError(f"{path}: line {i + 1} is not JSON") from None
        if phase is None or rec.get("phase") == phase:
            records.append(rec)
    return records
