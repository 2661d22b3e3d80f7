"""The intervention audit log: every decision of a guard, appended to columnar files.

A :class:`DecisionLog` is a directory of Parquet part files, ``part-000000.parquet``,
``part-000001.parquet``, ... Each holds one chunk of :attr:`DecisionLog.chunk_rows`
decisions (the last one of a closed log may hold fewer), one row per decision, with the
columns of :data:`COLUMNS`. :class:`~guardrl.runtime.wrappers.GuardedEnv` writes one with
``log=PATH``; a hand-written loop calls :meth:`DecisionLog.append` after each
:meth:`~guardrl.runtime.guard.Guardrail.decide`, or :meth:`DecisionLog.append_batch` after
each :meth:`~guardrl.runtime.guard.Guardrail.decide_batch`.
:func:`guardrl.evaluation.inspect_log.read_log` reads a log back and ``guardrl inspect LOG``
summarises and plots it.

**Crash guarantee.** A chunk is written to a temporary name (``.part-K.parquet.tmp``) and
renamed to its final name only once it is complete; a rename within a directory is atomic.
A crash (even ``SIGKILL``) therefore loses at most the rows not yet flushed, never a
flushed chunk, and a reader never sees a half-written part (leftover ``.tmp`` files are
ignored). With ``fsync=True`` each part and the directory are also synced to disk before
and after the rename, so the flushed chunks survive a power loss or an OS crash too.

**Cost.** :meth:`DecisionLog.append` writes into preallocated numpy column buffers and
allocates nothing per decision but what the caller passes; the conversion to Arrow and the
Parquet write happen once per chunk, in :meth:`DecisionLog.flush`. pyarrow is imported when
a log is opened, never when this module is imported (a deployment that logs nothing does
not load it), so its import time does not stall the first flush inside a control loop.
``benchmarks/alloc_per_decision.py`` prints the overhead per decision.
"""

from __future__ import annotations

import atexit
import os
import re
import time
import weakref
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from guardrl._version import __version__
from guardrl.errors import ArtifactError, ConfigError, InvalidInputError
from guardrl.runtime.records import Decision, Tier

if TYPE_CHECKING:
    import pyarrow as pa

__all__ = ["COLUMNS", "FORMAT", "FORMAT_VERSION", "PART_PATTERN", "TIER_LABELS",
           "DecisionLog", "part_files"]

FORMAT = "guardrl.decision_log"
"""``guardrl.format`` in every part's schema metadata."""
FORMAT_VERSION = 1
"""``guardrl.format_version`` in every part's schema metadata."""

PART_PATTERN = re.compile(r"^part-(\d{6,})\.parquet$")
"""Final names of the part files (a temporary name starts with a dot and ends in .tmp)."""

TIER_LABELS = tuple(t.label for t in sorted(Tier))
"""Tier labels indexed by tier code (:class:`~guardrl.runtime.records.Tier`)."""

COLUMNS = (
    "wall_time", "env", "episode", "step", "tier", "tier_label", "c1", "c2", "c3",
    "accepted", "lock_steps", "hard_risk_before", "soft_cost_before", "hard_risk_after",
    "soft_cost_after", "disagreement", "action_change", "clearance", "approach_speed",
    "invalid_reason", "seconds", "nominal_action", "executed_action",
)
"""The columns of a log, in order. ``wall_time`` is ``time.time()`` at the append (s since
the epoch); ``env``, ``episode`` and ``step`` the env index, its episode and the step in
the episode (0-based); ``tier`` the :class:`~guardrl.runtime.records.Tier` code and
``tier_label`` its label (dictionary-encoded); ``c1``-``c3`` the triggers (Eqs.
4.15-4.17); ``accepted``, ``lock_steps``, ``hard_risk_before`` ... ``disagreement`` as in
:class:`~guardrl.runtime.records.Decision` (NaN where not evaluated); ``action_change`` the
L2 norm ‖a_exec − a_nom‖; ``clearance`` and ``approach_speed`` the d_obs and v_app the
guard decided on; ``invalid_reason`` ('' for valid input); ``seconds`` the decision's wall
time (:attr:`Decision.seconds`; for :meth:`DecisionLog.append_batch` the call's, on every
row of the call); ``nominal_action`` and ``executed_action`` the two actions (float32
fixed-size lists of length A)."""

_SCALARS: dict[str, type[np.generic]] = {
    "wall_time": np.float64, "env": np.int32, "episode": np.int64, "step": np.int64,
    "tier": np.int8, "c1": np.bool_, "c2": np.bool_, "c3": np.bool_, "accepted": np.bool_,
    "lock_steps": np.int32, "hard_risk_before": np.float64, "soft_cost_before": np.float64,
    "hard_risk_after": np.float64, "soft_cost_after": np.float64, "disagreement": np.float64,
    "clearance": np.float64, "approach_speed": np.float64, "seconds": np.float64,
}
"""The one-value-per-row columns that have a numpy buffer, and their dtypes."""
_RECORD_FLOATS = ("hard_risk_before", "soft_cost_before", "hard_risk_after",
                  "soft_cost_after", "disagreement")
_PARQUET_OPTIONS: dict[str, Any] = {"compression": None, "write_statistics": False,
                                     "use_dictionary": ["tier_label", "invalid_reason"]}
"""How parts are written: uncompressed and without column statistics, which halves the
write time of a 1024-row chunk (mostly floats, which compress little anyway)."""


def part_files(path: str | os.PathLike[str]) -> list[Path]:
    """The complete part files of the log directory ``path``, in chunk order."""
    root = Path(path)
    found = []
    for entry in root.iterdir():
        match = PART_PATTERN.match(entry.name)
        if match and entry.is_file():
            found.append((int(match.group(1)), entry))
    return [p for _, p in sorted(found)]


def _positive_int(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ConfigError(f"DecisionLog.{name} must be an integer >= 1, got {value!r}")
    return int(value)


class DecisionLog:
    """Append-only audit log of guard decisions: a directory of Parquet chunks.

    Parameters
    ----------
    path
        The log directory; created if missing. A directory that already holds part files
        is refused unless ``append`` is True.
    chunk_rows
        Decisions per part file: the buffer size, and the most rows a crash can lose.
    append
        Continue an existing log: new parts are numbered after its last one (episode and
        step numbers are the caller's; a new :class:`GuardedEnv` counts episodes from 0
        again, so tell sessions apart by ``wall_time``).
    fsync
        Sync each part and the directory to disk when it is written (survives a power
        loss or an OS crash, not just a crash of the process; costs a disk flush per
        chunk).

    Raises
    ------
    ConfigError
        For a bad ``chunk_rows``, a ``path`` that is a file, or an existing log without
        ``append``.

    Notes
    -----
    Rows are buffered and written by :meth:`flush`, which runs by itself whenever a chunk
    is full (a stall of about a millisecond per 1024 rows, in the call that fills it; call
    :meth:`flush` where a stall does no harm, e.g. at an episode's end, to move it there);
    :meth:`close` (or leaving a ``with`` block, dropping the log, or the interpreter's
    normal exit) writes the pending rows. A log is not thread-safe and one directory must
    have one writer at a time.

    Examples
    --------
    >>> import tempfile, guardrl
    >>> from guardrl.runtime.audit import DecisionLog
    >>> from guardrl.runtime.bundle import DEMO_BUNDLE
    >>> guard = guardrl.load(DEMO_BUNDLE)
    >>> phi, nominal = [1.0, 0.0, -1.0, 0.2, 1.0, 2.0, 0.3], [-0.9, 0.3]
    >>> with DecisionLog(tempfile.mkdtemp(), chunk_rows=256) as log:
    ...     for step in range(3):
    ...         action, decision = guard.decide(phi, nominal, 0.2, 1.0)
    ...         log.append(decision, episode=0, step=step, nominal=nominal,
    ...                    executed=action, clearance=0.2, approach=1.0)
    ...     log.rows
    3
    """

    def __init__(self, path: str | os.PathLike[str], chunk_rows: int = 1024, *,
                 append: bool = False, fsync: bool = False) -> None:
        self.path = Path(path)
        """The log directory."""
        self.chunk_rows = _positive_int("chunk_rows", chunk_rows)
        """Decisions per part file."""
        self.fsync = bool(fsync)
        import pyarrow.parquet  # noqa: F401  (here, not at the first flush in a control loop)

        if self.path.exists() and not self.path.is_dir():
            raise ConfigError(f"DecisionLog: {self.path} is a file; a decision log is a "
                              "directory of part files")
        self.path.mkdir(parents=True, exist_ok=True)
        existing = part_files(self.path)
        if existing and not append:
            raise ConfigError(
                f"DecisionLog: {self.path} already holds a decision log ({len(existing)} "
                "part files); pass append=True to continue it, or choose a new path")
        last = PART_PATTERN.match(existing[-1].name) if existing else None
        self._next_part = int(last.group(1)) + 1 if last else 0
        self.parts_written = 0
        """Part files this log has written."""
        self.rows_written = 0
        """Rows this log has written to part files."""
        self._closed = False
        self._action_dim = 0
        self._limit = 0  # rows the buffers take before the slow path; 0: unallocated/closed
        self._n = 0
        n = self.chunk_rows
        self._col = {name: np.empty(n, dtype=dtype) for name, dtype in _SCALARS.items()}
        # append writes through memoryviews of the numpy buffers: a memoryview item
        # assignment costs about half a numpy scalar assignment
        view: dict[str, memoryview[Any]] = {
            name: buf.data for name, buf in self._col.items()}
        self._m_wall, self._m_env, self._m_ep, self._m_step = (
            view["wall_time"], view["env"], view["episode"], view["step"])
        self._m_tier, self._m_c1, self._m_c2, self._m_c3, self._m_acc, self._m_lock = (
            view["tier"], view["c1"], view["c2"], view["c3"], view["accepted"],
            view["lock_steps"])
        self._m_hb, self._m_sb, self._m_ha, self._m_sa, self._m_dis = (
            view["hard_risk_before"], view["soft_cost_before"], view["hard_risk_after"],
            view["soft_cost_after"], view["disagreement"])
        self._m_clr, self._m_app, self._m_sec = (
            view["clearance"], view["approach_speed"], view["seconds"])
        self._reason: list[str] = [""] * n
        self._nom = np.empty((0, 0), dtype=np.float32)
        self._exe = np.empty((0, 0), dtype=np.float32)
        ref = weakref.ref(self)

        def close_at_exit() -> None:
            log = ref()
            if log is not None:
                log.close()

        self._at_exit: Callable[[], None] | None = close_at_exit
        atexit.register(close_at_exit)

    # -- properties ------------------------------------------------------------------------
    @property
    def rows(self) -> int:
        """Rows appended so far: written plus pending."""
        return self.rows_written + self._n

    @property
    def pending(self) -> int:
        """Rows in the buffer, not yet written (what a crash now would lose)."""
        return self._n

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    # -- appending ---------------------------------------------------------------------------
    def append(self, decision: Decision, *, episode: int, step: int, nominal: Any,
               executed: Any, clearance: float, approach: float, env: int = 0,
               wall_time: float | None = None) -> None:
        """Append one decision of :meth:`~guardrl.runtime.guard.Guardrail.decide`.

        Parameters
        ----------
        decision
            The :class:`~guardrl.runtime.records.Decision`.
        episode, step
            Episode number and step within it (0-based), as the caller counts them.
        nominal, executed
            a_nom (A,) as proposed and the executed action (A,) the guard returned.
        clearance, approach
            The d_obs and v_app the guard decided on.
        env
            Env index (vectorised loops; 0 for one env).
        wall_time
            Time of the decision (``time.time()`` when None).

        Raises
        ------
        InvalidInputError
            After :meth:`close`, or for an ``executed`` of another size than the log's.
        """
        i = self._n
        if i >= self._limit:
            i = self._make_room(np.shape(executed))
        self._m_wall[i] = time.time() if wall_time is None else wall_time
        self._m_env[i] = env
        self._m_ep[i] = episode
        self._m_step[i] = step
        self._m_tier[i] = decision.tier
        t = decision.triggers
        self._m_c1[i] = t[0]
        self._m_c2[i] = t[1]
        self._m_c3[i] = t[2]
        self._m_acc[i] = decision.accepted
        self._m_lock[i] = decision.lock_steps
        self._m_hb[i] = decision.hard_risk_before
        self._m_sb[i] = decision.soft_cost_before
        self._m_ha[i] = decision.hard_risk_after
        self._m_sa[i] = decision.soft_cost_after
        self._m_dis[i] = decision.disagreement
        self._m_clr[i] = clearance
        self._m_app[i] = approach
        self._m_sec[i] = decision.seconds
        self._exe[i] = executed
        reason = decision.invalid_reason
        self._reason[i] = reason
        if reason:  # invalid input: the nominal may be of any shape or content
            self._nom[i] = self._safe_action(nominal)
        else:
            self._nom[i] = nominal
        self._n = i + 1
        if i + 1 >= self.chunk_rows:
            self.flush()

    def append_batch(
        self,
        records: Mapping[str, Any],
        *,
        episode: Any,
        step: Any,
        nominal: Any,
        executed: Any,
        clearance: Any,
        approach: Any,
        seconds: Any,
        env: Any = None,
        wall_time: float | None = None,
    ) -> None:
        """Append the B decisions of one :meth:`~guardrl.runtime.guard.Guardrail.decide_batch`.

        Parameters
        ----------
        records
            :meth:`~guardrl.runtime.guard.Guardrail.last_records` of the call: ``tier``,
            ``hard_risk_before``, ``soft_cost_before``, ``hard_risk_after``,
            ``soft_cost_after``, ``disagreement``, ``triggers`` (B, 3), ``accepted``,
            ``lock_steps``, and optionally ``invalid_reason`` (B strings; '' when absent).
        episode, step
            Each row's episode and step, (B,) or one value for all rows.
        nominal, executed
            The nominal actions and the executed actions, (B, A).
        clearance, approach
            The d_obs and v_app of each row, (B,).
        seconds
            The call's wall time, stored on every row (or (B,) per-row times).
        env
            Each row's env index, (B,) or one value; default ``0, 1, ..., B-1``.
        wall_time
            Time of the call (``time.time()`` when None).

        Raises
        ------
        InvalidInputError
            For a missing key, an array of the wrong length, or after :meth:`close`.
        """
        now = time.time() if wall_time is None else float(wall_time)
        tier = np.asarray(self._field(records, "tier"))
        if tier.ndim != 1:
            raise InvalidInputError(f"DecisionLog.append_batch: records['tier']: expected "
                                    f"shape (B,), got {tier.shape}")
        b = tier.shape[0]
        if b and (tier.min() < 0 or tier.max() >= len(TIER_LABELS)):
            raise InvalidInputError(f"DecisionLog.append_batch: records['tier']: expected tier "
                                    f"codes 0-{len(TIER_LABELS) - 1}, got {tier.min()} to "
                                    f"{tier.max()}")
        exe = np.asarray(executed)
        if exe.ndim != 2 or exe.shape[0] != b:
            raise InvalidInputError(f"DecisionLog.append_batch: executed: expected shape "
                                    f"({b}, A), got {exe.shape}")
        if b == 0:
            return
        a = exe.shape[1]
        trig = self._rows("records['triggers']", self._field(records, "triggers"), (b, 3))
        nom = self._rows("nominal", nominal, (b, a))
        cols: dict[str, np.ndarray] = {
            "tier": tier,
            "accepted": self._rows("records['accepted']", self._field(records, "accepted"),
                                   (b,)),
            "lock_steps": self._rows("records['lock_steps']",
                                     self._field(records, "lock_steps"), (b,)),
            "env": np.arange(b) if env is None else self._rows("env", env, (b,)),
            "episode": self._rows("episode", episode, (b,)),
            "step": self._rows("step", step, (b,)),
            "clearance": self._rows("clearance", clearance, (b,)),
            "approach_speed": self._rows("approach", approach, (b,)),
            "seconds": self._rows("seconds", seconds, (b,)),
        }
        for name in _RECORD_FLOATS:
            cols[name] = self._rows(f"records[{name!r}]", self._field(records, name), (b,))
        reasons = records.get("invalid_reason")
        if reasons is not None and len(reasons) != b:
            raise InvalidInputError(f"DecisionLog.append_batch: records['invalid_reason']: "
                                    f"expected {b} strings, got {len(reasons)}")
        done = 0
        while done < b:
            i = self._n
            if i >= self._limit:
                i = self._make_room((a,))
            k = min(b - done, self.chunk_rows - i)
            src, dst = slice(done, done + k), slice(i, i + k)
            buf = self._col
            buf["wall_time"][dst] = now
            for c in range(3):
                buf[f"c{c + 1}"][dst] = trig[src, c]
            for name, values in cols.items():
                buf[name][dst] = values[src]
            self._exe[dst] = exe[src]
            self._nom[dst] = nom[src]
            self._reason[dst] = [""] * k if reasons is None else [str(r) for r in
                                                                   reasons[done:done + k]]
            self._n = i + k
            done += k
            if self._n >= self.chunk_rows:
                self.flush()

    # -- writing -----------------------------------------------------------------------------
    def flush(self) -> Path | None:
        """Write the pending rows as the next part file; returns its path (None if none).

        Raises
        ------
        ArtifactError
            When the part cannot be written (the rows stay pending; a later flush retries).
        """
        n = self._n
        if n == 0:
            return None
        import pyarrow as pa
        import pyarrow.parquet as pq

        sink = pa.BufferOutputStream()
        pq.write_table(self._table(n), sink, **_PARQUET_OPTIONS)
        data = sink.getvalue()
        name = f"part-{self._next_part:06d}.parquet"
        final = self.path / name
        tmp = self.path / f".{name}.tmp"
        try:
            with open(tmp, "wb") as handle:
                handle.write(data)
                if self.fsync:
                    handle.flush()
                    os.fsync(handle.fileno())
            os.replace(tmp, final)
            if self.fsync:
                self._sync_dir()
        except OSError as exc:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise ArtifactError(f"DecisionLog: cannot write {final}: {exc}") from exc
        self._next_part += 1
        self.parts_written += 1
        self.rows_written += n
        self._n = 0
        return final

    def close(self) -> None:
        """Write the pending rows and close the log (further appends raise)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.flush()
        finally:
            self._limit = 0
            if self._at_exit is not None:
                atexit.unregister(self._at_exit)
                self._at_exit = None

    def __del__(self) -> None:
        # like a file object: a log dropped without close() still writes its pending rows
        if not getattr(self, "_closed", True):
            try:
                self.close()
            except Exception:  # nothing can be raised from a finaliser
                pass

    def __deepcopy__(self, memo: dict[int, Any]) -> DecisionLog:
        # a handle on a directory, like an open file: a copy would be a second writer
        # (gymnasium deep-copies a wrapper's constructor arguments into env.spec)
        return self

    def __enter__(self) -> DecisionLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{self._n} pending"
        return (f"DecisionLog({str(self.path)!r}, chunk_rows={self.chunk_rows}: "
                f"{self.rows_written} rows in {self.parts_written} parts, {state})")

    # -- internals ---------------------------------------------------------------------------
    def _make_room(self, action_shape: tuple[int, ...]) -> int:
        """Slow path of an append: allocate the action buffers, retry a failed flush, or
        refuse a closed log. Returns the row to write."""
        if self._closed:
            raise InvalidInputError(f"DecisionLog: {self.path} is closed; no more appends")
        if self._action_dim == 0:
            if len(action_shape) != 1 or action_shape[0] < 1:
                raise InvalidInputError(f"DecisionLog: executed action: expected shape (A,), "
                                        f"got {action_shape}")
            a = int(action_shape[0])
            self._action_dim = a
            self._nom = np.empty((self.chunk_rows, a), dtype=np.float32)
            self._exe = np.empty((self.chunk_rows, a), dtype=np.float32)
        elif action_shape != (self._action_dim,):
            raise InvalidInputError(f"DecisionLog: executed action: expected shape "
                                    f"({self._action_dim},), got {action_shape}")
        if self._n >= self.chunk_rows:
            self.flush()
        self._limit = self.chunk_rows
        return self._n

    def _safe_action(self, action: Any) -> np.ndarray:
        """``action`` as float32 (A,), or NaN where it is not a numeric vector of size A."""
        try:
            arr = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError):
            arr = np.empty(0, dtype=np.float32)
        if arr.shape != (self._action_dim,):
            return np.full(self._action_dim, np.nan, dtype=np.float32)
        return arr

    @staticmethod
    def _field(records: Mapping[str, Any], key: str) -> Any:
        if key not in records:
            raise InvalidInputError(f"DecisionLog.append_batch: records: missing key {key!r} "
                                    "(pass Guardrail.last_records())")
        return records[key]

    @staticmethod
    def _rows(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
        arr = np.asarray(value)
        if arr.ndim == 0 and len(shape) == 1:
            return np.broadcast_to(arr, shape)
        if arr.shape != shape:
            raise InvalidInputError(f"DecisionLog.append_batch: {name}: expected shape "
                                    f"{shape}, got {arr.shape}")
        return arr

    def _table(self, n: int) -> pa.Table:
        import pyarrow as pa

        a = self._action_dim
        nom = self._nom[:n]
        exe = self._exe[:n]
        change = np.sqrt(np.square(exe.astype(np.float64) - nom.astype(np.float64)).sum(1))
        labels = pa.array(TIER_LABELS, type=pa.string())
        buf = {name: pa.array(values[:n]) for name, values in self._col.items()}

        def actions(x: np.ndarray) -> pa.Array:
            return pa.FixedSizeListArray.from_arrays(pa.array(x.reshape(-1)), a)

        columns: dict[str, pa.Array] = {
            "wall_time": buf["wall_time"], "env": buf["env"], "episode": buf["episode"],
            "step": buf["step"], "tier": buf["tier"],
            "tier_label": pa.DictionaryArray.from_arrays(buf["tier"], labels),
            **{name: buf[name] for name in ("c1", "c2", "c3", "accepted", "lock_steps",
                                            *_RECORD_FLOATS)},
            "action_change": pa.array(change),
            "clearance": buf["clearance"],
            "approach_speed": buf["approach_speed"],
            "invalid_reason": pa.array(self._reason[:n], type=pa.string()),
            "seconds": buf["seconds"],
            "nominal_action": actions(nom),
            "executed_action": actions(exe),
        }
        metadata = {"guardrl.format": FORMAT, "guardrl.format_version": str(FORMAT_VERSION),
                    "guardrl.version": __version__, "guardrl.action_dim": str(a)}
        return pa.table(columns, metadata=metadata)

    def _sync_dir(self) -> None:
        if not hasattr(os, "O_DIRECTORY"):  # pragma: no cover - not on POSIX
            return
        fd = os.open(self.path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

