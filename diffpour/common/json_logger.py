"""JSON-lines training log: one JSON object per logged step, flushed line by line."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from diffpour.common.atomic_write import atomic_open


def _plain(value: Any) -> Any:
    """Numbers as JSON numbers (NaN/Inf as null), tensors and numpy scalars as floats."""
    if hasattr(value, "item") and callable(value.item):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class JsonLogger:
    """Appends ``{"global_step": ..., key: value, ...}`` lines to ``path``.

    ``truncate_after(step)`` drops lines logged after ``step``: a run resumed from a
    checkpoint at that step rewrites them, so the log never holds two histories.
    A partial last line (a process killed while writing) is dropped too.
    """

    def __init__(self, path: str | os.PathLike, step_key: str = "global_step"):
        self.path = Path(path)
        self.step_key = step_key
        self._file = None

    def read(self) -> list[dict[str, Any]]:
        if not self.path.is_file():
            return []
        records = []
        with open(self.path, encoding="utf-8") as f:
            for line in f:
                try:
                    records.append(json.loads(line))
                except json.JSONDecodeError:
                    break  # a torn last line
        return records

    def truncate_after(self, step: int) -> None:
        if self._file is not None:
            raise RuntimeError("truncate_after must be called before start()")
        kept = [r for r in self.read() if r.get(self.step_key, -1) <= step]
        with atomic_open(self.path, "w") as f:
            for record in kept:
                f.write(json.dumps(record) + "\n")

    def start(self) -> JsonLogger:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "a", encoding="utf-8")
        return self

    def log(self, data: Mapping[str, Any]) -> None:
        if self._file is None:
            raise RuntimeError(f"{self.path}: JsonLogger.start() was not called")
        record = {key: _plain(value) for key, value in data.items()}
        self._file.write(json.dumps(record) + "\n")
        self._file.flush()

    def stop(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> JsonLogger:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
