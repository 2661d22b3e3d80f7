"""One logger for every trainer: CSV on disk, with metric names such as ``losses/q``."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any


class CSVLogger:
    """Append ``{name: value}`` rows, keyed by step, to a CSV file.

    Columns are the union of every key seen so far: when a row brings a new metric (losses
    appear only once updates start), the file is rewritten with the wider header, earlier
    rows keeping empty cells for it. An existing file is continued, so a resumed run keeps
    the rows logged before its interruption; a row whose step is not past the last one
    (a run restarted from an earlier point) first drops the rows from that step on.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fields: list[str] = []
        self._rows: list[dict[str, Any]] = []
        if self.path.is_file():
            with self.path.open(newline="") as handle:
                reader = csv.DictReader(handle)
                self._fields = list(reader.fieldnames or [])
                self._rows = [{k: v for k, v in row.items() if v != ""} for row in reader]

    def __call__(self, step: int, values: dict[str, Any]) -> None:
        row = {"step": step, **{k: float(v) for k, v in values.items()}}
        rewind = bool(self._rows) and float(self._rows[-1]["step"]) >= step
        if rewind:
            self._rows = [r for r in self._rows if float(r["step"]) < step]
        self._rows.append(row)
        new = [k for k in row if k not in self._fields]
        if new or rewind or len(self._rows) == 1:
            self._fields.extend(new)
            with self.path.open("w", newline="") as handle:
                writer = csv.DictWriter(handle, fieldnames=self._fields)
                writer.writeheader()
                writer.writerows(self._rows)
            return
        with self.path.open("a", newline="") as handle:
            csv.DictWriter(handle, fieldnames=self._fields).writerow(row)
