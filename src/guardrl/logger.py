"""One logger for every trainer: CSV on disk, with metric names such as ``losses/q``, and
the same scalars as TensorBoard event files beside it.

``CSVLogger(folder / "metrics.csv")`` writes ``folder/metrics.csv`` and the event files of
``folder/tb/metrics/`` (one TensorBoard run per CSV, named by the CSV's stem, so two CSVs
in one folder stay two runs); ``tensorboard --logdir runs/`` shows every stage of every
run. ``tensorboard`` is imported only when a logger that writes events is constructed.
"""

from __future__ import annotations

import csv
import time
import weakref
from pathlib import Path
from typing import Any

_EVENT_PREFIX = "events.out.tfevents."


def _event_files(log_dir: Path) -> list[str]:
    """Names of the event files in ``log_dir``:
    ``events.out.tfevents.<creation second>.<host>.<pid>.<n>``."""
    return [p.name for p in log_dir.glob(_EVENT_PREFIX + "*")]


def _created_second(name: str) -> int:
    field = name[len(_EVENT_PREFIX):].split(".", 1)[0]
    return int(field) if field.isdigit() else 0


class TensorBoardSink:
    """Scalars ``{tag: value}`` at a step, as TensorBoard events in ``log_dir``.

    The writer opens at the first call, with ``SummaryWriter(purge_step=step)``, and a later
    call whose step is not past the previous one writes the same restart marker: when a run
    resumes (a new file in the same folder) or rewinds, TensorBoard drops the earlier events
    from that step on, as :class:`CSVLogger` drops its rows. Events reach disk every
    ``flush_secs`` seconds and at :meth:`close` (also called when the sink is
    garbage-collected or the interpreter exits; a killed process loses the last few).
    """

    def __init__(self, log_dir: Path, flush_secs: int = 10) -> None:
        try:
            from tensorboard.compat.proto.event_pb2 import Event, SessionLog
            from torch.utils.tensorboard import SummaryWriter
        except ImportError as exc:  # a venv made before tensorboard became a dependency
            raise ImportError(f"TensorBoard logging needs the tensorboard package ({exc}); "
                              "reinstall guardrl, or log with tensorboard=False") from exc
        self._summary_writer, self._event, self._session_log = SummaryWriter, Event, SessionLog
        self.log_dir = Path(log_dir)
        self.flush_secs = flush_secs
        self._writer: Any = None
        self._finalizer: weakref.finalize[Any, Any] | None = None
        self._last_step: int | None = None

    def __call__(self, step: int, values: dict[str, float]) -> None:
        step = int(step)
        if self._writer is None:
            self._open(step)
        elif self._last_step is not None and step <= self._last_step:
            self._writer.file_writer.add_event(self._restart(step))  # in the open file
        for tag, value in values.items():
            self._writer.add_scalar(tag, float(value), global_step=step)
        self._last_step = step

    def _open(self, step: int) -> None:
        self.close()
        self.log_dir.mkdir(parents=True, exist_ok=True)
        before = _event_files(self.log_dir)
        writer = self._new_writer(step)
        new = sorted(set(_event_files(self.log_dir)) - set(before))
        if before and new and new[0] < max(before):
            # TensorBoard reads a folder's event files in name order, and a name starts with
            # the creation second: one made in the same second as an earlier file (another
            # process's, or this one's 10th) can sort before it, and its purge would be read
            # first and miss that file's steps. Name it again in the next second (no wait if
            # a clock went back).
            wait = _created_second(max(before)) + 1 - time.time()
            if 0 < wait <= 1:
                writer.close()
                for name in new:
                    (self.log_dir / name).unlink(missing_ok=True)
                time.sleep(wait)
                writer = self._new_writer(step)
        self._writer = writer
        self._finalizer = weakref.finalize(self, writer.close)

    def _new_writer(self, step: int) -> Any:
        # every file starts with the restart marker, a fresh run's too: TensorBoard's Python
        # reader takes a run's first marker for its start and purges only at later ones
        return self._summary_writer(log_dir=str(self.log_dir), flush_secs=self.flush_secs,
                                    purge_step=step)

    def _restart(self, step: int) -> Any:
        """The marker ``SummaryWriter(purge_step=step)`` writes at the top of its file."""
        return self._event(step=step, session_log=self._session_log(
            status=self._session_log.START))

    def flush(self) -> None:
        """Write pending events to disk."""
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        """Flush and close the event file (a later call opens a new one)."""
        if self._finalizer is not None:
            self._finalizer()
        self._writer, self._finalizer = None, None


class CSVLogger:
    """Append ``{name: value}`` rows, keyed by step, to a CSV file, and the same scalars to
    TensorBoard event files in ``<csv folder>/tb/<csv stem>/`` (unless ``tensorboard`` is
    False).

    Columns are the union of every key seen so far: when a row brings a new metric (losses
    appear only once updates start), the file is rewritten with the wider header, earlier
    rows keeping empty cells for it. An existing file is continued, so a resumed run keeps
    the rows logged before its interruption; a row whose step is not past the last one
    (a run restarted from an earlier point) first drops the rows from that step on. The
    event files follow (see :class:`TensorBoardSink`), flushed every ``flush_secs`` seconds
    and at :meth:`close`; the CSV is written at every row.
    """

    def __init__(self, path: Path, tensorboard: bool = True, flush_secs: int = 10) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.tensorboard_dir = self.path.parent / "tb" / self.path.stem
        self._tensorboard = (TensorBoardSink(self.tensorboard_dir, flush_secs)
                             if tensorboard else None)
        self._fields: list[str] = []
        self._rows: list[dict[str, Any]] = []
        if self.path.is_file():
            with self.path.open(newline="") as handle:
                reader = csv.DictReader(handle)
                self._fields = list(reader.fieldnames or [])
                self._rows = [{k: v for k, v in row.items() if v != ""} for row in reader]

    def __call__(self, step: int, values: dict[str, Any]) -> None:
        self._write_csv(step, values)
        if self._tensorboard is not None:
            self._tensorboard(step, values)

    def _write_csv(self, step: int, values: dict[str, Any]) -> None:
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

    def flush(self) -> None:
        """Write pending TensorBoard events to disk (the CSV is always up to date)."""
        if self._tensorboard is not None:
            self._tensorboard.flush()

    def close(self) -> None:
        """Close the event file; the logger stays usable (a later row opens a new one)."""
        if self._tensorboard is not None:
            self._tensorboard.close()

    def __enter__(self) -> CSVLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
