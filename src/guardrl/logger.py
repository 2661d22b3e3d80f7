"""One logger for every trainer: CSV on disk, with metric names such as ``losses/q``."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any


class CSVLogger:
    """Append ``{name: value}`` rows to ``<run_dir>/<name>.csv``; columns fixed by the first row."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fields: list[str] | None = None

    def __call__(self, step: int, values: dict[str, Any]) -> None:
        row = {"step": step, **{k: float(v) for k, v in values.items()}}
        new = self._fields is None
        fields = self._fields = list(row) if self._fields is None else self._fields
        with self.path.open("w" if new else "a", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)
