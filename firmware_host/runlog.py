"""The host loop's per-cycle CSV log, written so that it survives a crash or a kill.

:class:`RunLog` writes one CSV row per cycle: the SI columns of :data:`COLUMNS` (the
paper's pair; a rig of N pumps: :func:`standard_columns` ``(N)``, with ``P1..PN, U1..UN,
steps1..stepsN`` and so on) (times in s,
pressures in Pa relative to a reference the writer names in their units: the host loop's is
the atmosphere or the start, as configured), then the raw frame
values in their own units (:data:`RAW_COLUMNS`, each named with its unit), then any extra
columns the caller declares.  Each row is one ``write(2)`` of one whole line to an
unbuffered file (on a local file system a signal does not tear it), so a row in the file
is the kernel's: a SIGKILL of the process loses none.  When it reaches the disk is the
log's ``fsync_interval_s``:

``0`` (the default)
    Every row is written and ``os.fsync``-ed before :meth:`RunLog.write` returns, on the
    caller's thread: a row that ``write`` returned for is on disk whatever happens next.
``> 0`` (the host loop's, ``safety.log_fsync_interval_s``)
    :meth:`RunLog.write` checks the row's columns and hands its values to the log's
    writer thread through a bounded queue (:data:`WRITER_QUEUE_ROWS`); the thread formats
    and writes each row as it takes it and fsyncs at most ``fsync_interval_s`` after the
    first line not yet on disk.  The caller's cycle no longer waits for the disk.  A
    SIGKILL loses the rows still in the queue: usually none, a few on a loaded machine
    (4 in one run beside three other test workers), at most :data:`WRITER_QUEUE_ROWS`; a
    power loss, also at most ``fsync_interval_s`` of rows.
    A full queue, a failed write or a value that is not a number is
    :class:`RunLogWriteError` from the next :meth:`RunLog.write` (the host loop stops the
    pumps on it).  :meth:`RunLog.close`
    drains the queue, fsyncs and only then writes the end reason.

Beside the CSV, ``NAME.json`` (same stem) holds the run's metadata: the columns and their
units, the caller's metadata (configuration, versions), the start time, and -- once
:meth:`RunLog.close` is called -- the end time, the row count and the end reason.  It is
written when the log is opened (``"end_reason": null``: the run has not ended, or it was
killed) and replaced atomically on close; the CSV itself never gets anything but rows.

Floats are written with ``repr`` (the shortest string that reads back to the same double),
integers as integers, non-finite values as ``nan``/``inf``/``-inf``.

:func:`read_log` reads such a log back (the one reader of the package: the Fig. 4 report,
the experiments' summaries and the open-loop table builder all use it) into a
:class:`RunLogData` of read-only arrays, with the sidecar's units, metadata and end reason;
what it cannot read is a :class:`RunLogError` naming the file, the line and the column.
"""

from __future__ import annotations

import collections
import csv
import dataclasses
import datetime as _dt
import io
import json
import numbers
import os
import re
import threading
import time
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bellowpair.files import fsync_dir, write_atomic
from bellowpair.model.errors import ParameterError

__all__ = ["RunLog", "LogTail", "RunLogWriteError", "WRITER_QUEUE_ROWS", "COLUMNS", "RAW_COLUMNS", "UNITS", "standard_columns", "raw_columns",
           "standard_units", "sidecar_path",
           "RunLogError", "RunLogMissing", "RunLogData", "read_log"]

def _si(n: int) -> tuple:
    """The SI columns of a rig of ``n`` actuators, with their units, in file order."""
    each = lambda fmt, unit: tuple((fmt.format(j=j), unit) for j in range(1, n + 1))  # noqa: E731
    return (
        (("t", "s"), ("x", "m"), ("xdot", "m/s"), ("x_star", "m"))
        # The reference is the run's (the host loop says which: RunLog(units=...)).
        + each("P{j}", "Pa (relative)")
        + (("F_hat", "N"), ("F_tilde", "N"))
        + each("U{j}", "m^3/s")
        + each("steps{j}_target", "steps")
        + each("steps{j}", "steps")
        + (("period", "s"), ("compute", "s"))
    )


def _raw(n: int) -> tuple:
    """The step replies' raw fields of ``n`` pumps, in the firmware's units."""
    return (tuple((f"p{j}_raw_dmbar", f"0.1 mbar (absolute, as sent by pump {j})")
                  for j in range(1, n + 1))
            + tuple((f"millis{j}_ms", f"ms (pump {j}'s millis())") for j in range(1, n + 1)))


def _check_n(n) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ParameterError("run log n_actuators", n, "an integer >= 1 (the rig's pumps)")
    return n


def standard_columns(n_actuators: int = 2) -> tuple:
    """The SI columns of the run log of a rig of ``n_actuators`` pumps, in file order:
    ``t, x, xdot, x_star, P1..PN, F_hat, F_tilde, U1..UN, steps1_target..stepsN_target,
    steps1..stepsN, period, compute`` (the pair's: :data:`COLUMNS`)."""
    return tuple(name for name, _ in _si(_check_n(n_actuators)))


def raw_columns(n_actuators: int = 2) -> tuple:
    """The raw fields' columns for ``n_actuators`` pumps: ``p1_raw_dmbar..pN_raw_dmbar,
    millis1_ms..millisN_ms`` (the pair's: :data:`RAW_COLUMNS`)."""
    return tuple(name for name, _ in _raw(_check_n(n_actuators)))


def standard_units(n_actuators: int = 2) -> dict:
    """Column -> unit of every standard column for ``n_actuators`` pumps (the pair's:
    :data:`UNITS`)."""
    n = _check_n(n_actuators)
    return dict(_si(n) + _raw(n))


#: SI columns of the paper's pair (two pumps), with units.
_SI = _si(2)
#: The pair's step replies' raw fields, in the firmware's units.
_RAW = _raw(2)
COLUMNS = tuple(name for name, _ in _SI)
RAW_COLUMNS = tuple(name for name, _ in _RAW)
#: Unit of every standard column (the pair's).
UNITS = dict(_SI + _RAW)

#: A per-actuator column's name: its index is the number in it.
_PER_ACTUATOR = re.compile(r"(?:P|U|steps|p|millis)([1-9][0-9]*)(?:_target|_raw_dmbar|_ms)?\Z")

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def sidecar_path(path) -> Path:
    """The metadata file of the log ``path``: same folder and stem, ``.json``."""
    return Path(path).with_suffix(".json")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _format(name: str, value) -> str:
    kind = type(value)  # the loop's values: floats, ints and str, checked first (cheap)
    if kind is float:
        return repr(value)
    if kind is int or kind is str and "\n" not in value and "\r" not in value:
        return str(value)
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))  # shortest round-trip form; 'nan', 'inf', '-inf' too
    if isinstance(value, str) and "\n" not in value and "\r" not in value:
        return value
    raise ParameterError(f"run log column {name}", value,
                         "a number (or a string without line breaks)")


#: The rows the writer thread's queue holds before :meth:`RunLog.write` refuses one: at the
#: host loop's fastest (1 kHz), a quarter of a second of a disk that does not answer.
WRITER_QUEUE_ROWS = 256


class RunLogWriteError(OSError):
    """The log cannot take a row: its writer thread failed to write or fsync (a disk error,
    a full disk), or its queue is full (the disk stopped answering).  Nothing was queued."""


class _Writer(threading.Thread):
    """The log's writer thread: formats each row it is handed and writes its line at once,
    fsyncs at most ``interval_s`` after the first line not yet on disk, and at the end."""

    def __init__(self, fd: int, interval_s: float, capacity: int, name: str, format_row):
        super().__init__(name=f"runlog-writer {name}", daemon=True)
        self.fd, self.interval_s, self.capacity = fd, interval_s, capacity
        self.format_row = format_row  # values -> the line (bytes)
        self.lines: collections.deque = collections.deque()
        self.cv = threading.Condition()
        self.closing = False
        self.error: OSError | None = None
        self.written = 0  # lines in the file

    def put(self, line) -> None:
        with self.cv:
            if self.error is not None:
                raise RunLogWriteError(f"the run log's writer failed: {self.error}")
            if len(self.lines) >= self.capacity:
                raise RunLogWriteError(f"the run log's queue is full ({self.capacity} rows "
                                       "not yet written: the disk does not keep up)")
            self.lines.append(line)
            self.cv.notify()

    def finish(self, timeout_s: float) -> None:
        with self.cv:
            self.closing = True
            self.cv.notify()
        self.join(timeout_s)

    def run(self) -> None:
        dirty_since = None  # monotonic time of the first line not yet fsync'ed
        try:
            while True:
                with self.cv:
                    while not self.lines and not self.closing:
                        if dirty_since is None:
                            self.cv.wait()
                        else:
                            left = dirty_since + self.interval_s - time.monotonic()
                            if left <= 0:
                                break
                            self.cv.wait(left)
                    batch = list(self.lines)
                    self.lines.clear()
                    closing = self.closing
                for values in batch:
                    _write_all(self.fd, self.format_row(values))
                    self.written += 1
                if batch and dirty_since is None:
                    dirty_since = time.monotonic()
                if dirty_since is not None and (
                        closing or time.monotonic() - dirty_since >= self.interval_s):
                    os.fsync(self.fd)
                    dirty_since = None
                if closing:
                    with self.cv:
                        if not self.lines:
                            return
        except (OSError, ParameterError) as exc:  # a disk error; a value not a number
            with self.cv:
                self.error = exc


def _write_all(fd: int, data: bytes) -> None:
    """``data`` into the file, whole (one ``write(2)`` unless the kernel takes less)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


class RunLog:
    """A crash-safe CSV log, one row per cycle, with a JSON sidecar.

    Parameters
    ----------
    path : str or Path
        The CSV file.  Its folder is created if needed.  An existing file is refused unless
        ``overwrite`` (a log of an earlier run is not lost by accident).
    extra_columns : sequence of str or of (str, str)
        Further columns after the standard ones: names, or ``(name, unit)`` pairs.  Names
        are identifiers and must not repeat a standard column.
    metadata : dict, optional
        JSON-serialisable data for the sidecar (e.g. ``RigConfig.as_dict()``).
    overwrite : bool
        Replace an existing file.
    units : dict, optional
        Column -> unit for standard columns whose unit the writer makes precise (e.g. what
        ``P1`` and ``P2`` are relative to).
    n_actuators : int
        The rig's pumps, >= 1 (default 2, the paper's pair): the standard columns are those
        of :func:`standard_columns` and :func:`raw_columns` for it.
    fsync_interval_s : float
        0 (default): every row fsync'ed before :meth:`write` returns.  ``> 0`` [s]: rows
        go to the writer thread, which fsyncs at most this long after a row (module
        docstring), at most 10 s.

    Attributes
    ----------
    path, sidecar : Path
    columns : tuple of str
        Every column, in file order.
    n_actuators : int
    units : dict
        Column -> unit.
    rows : int
        Rows accepted by :meth:`write` (``fsync_interval_s = 0``: each on disk).
    rows_written : int
        Rows in the file (the writer thread's count; :attr:`rows` without one).
    closed : bool
    end_reason : str or None

    Examples
    --------
    >>> with RunLog("build/rig/run.csv", metadata=config.as_dict()) as log:  # doctest: +SKIP
    ...     log.write(row)
    ...     log.close("completed")
    """

    def __init__(self, path, extra_columns=(), *, metadata: dict | None = None,
                 overwrite: bool = False, units: dict | None = None, n_actuators: int = 2,
                 fsync_interval_s: float = 0.0):
        from bellowpair.model.validate import real

        self.fsync_interval_s = real("run log fsync_interval_s", fsync_interval_s,
                                     lambda v: 0 <= v <= 10, "in [0, 10] s (0: every row)")
        self.path = Path(path)
        self.sidecar = sidecar_path(self.path)
        if self.path.suffix.lower() == ".json":
            raise ParameterError("run log path", str(path), "a path not ending in .json "
                                 "(that name is the metadata sidecar's)")
        self.n_actuators = _check_n(n_actuators)
        standard = standard_units(self.n_actuators)
        overrides, extra, units = dict(units or {}), [], dict(standard)
        if isinstance(extra_columns, str):
            raise ParameterError("extra_columns", extra_columns,
                                 "a sequence of column names, not one string")
        for item in extra_columns:
            name, unit = (item, "") if isinstance(item, str) else tuple(item)
            if not isinstance(name, str) or not _NAME.match(name):
                raise ParameterError("extra column name", name,
                                     "an identifier (letters, digits, _; not starting "
                                     "with a digit)")
            if name in units:
                raise ParameterError("extra column name", name,
                                     "a name that is not already a column")
            if not isinstance(unit, str):
                raise ParameterError(f"extra column {name} unit", unit, "a string")
            extra.append(name)
            units[name] = unit
        for name, unit in overrides.items():  # a standard column's unit, made precise
            if name not in standard or not isinstance(unit, str):
                raise ParameterError("units", {name: unit}, "a unit string for one of the "
                                     f"standard columns {', '.join(standard)}")
            units[name] = unit
        self.columns = (standard_columns(self.n_actuators) + raw_columns(self.n_actuators)
                        + tuple(extra))
        self._column_set = frozenset(self.columns)
        self.units = units
        self.metadata = dict(metadata or {})
        self.rows = 0
        self.closed = False
        self.end_reason: str | None = None
        self.started = _now()
        self.ended: str | None = None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        # Unbuffered: each row is one write(2) of one whole line (the kernel's at once).
        self._file = open(self.path, "wb" if overwrite else "xb", buffering=0)
        self._line = io.StringIO()
        # One line per row: the csv module quotes what needs it, ends lines with "\n".
        self._writer = csv.writer(self._line, lineterminator="\n")
        self._thread: _Writer | None = None
        try:
            _write_all(self._file.fileno(), self._format_line(self.columns))
            self._sync()
            fsync_dir(self.path.parent)
            self._write_sidecar()
            if self.fsync_interval_s > 0:
                self._thread = _Writer(self._file.fileno(), self.fsync_interval_s,
                                       WRITER_QUEUE_ROWS, self.path.name, self._format_row)
                self._thread.start()
        except BaseException:
            self._file.close()
            raise

    def _format_row(self, values: list) -> bytes:
        """One row's values (in column order) as its line: the writer thread's work."""
        return self._format_line([_format(c, v) for c, v in zip(self.columns, values)])

    def _format_line(self, values) -> bytes:
        buf = self._line
        buf.seek(0)
        buf.truncate()
        self._writer.writerow(values)
        return buf.getvalue().encode("utf-8")

    @property
    def rows_written(self) -> int:
        return self.rows if self._thread is None else self._thread.written

    def __repr__(self) -> str:
        state = f"closed: {self.end_reason!r}" if self.closed else "open"
        return f"RunLog({str(self.path)!r}, rows={self.rows}, {state})"

    def __enter__(self) -> "RunLog":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if not self.closed:
            if exc_type is None:
                self.close("completed")
            else:
                self.close(f"{exc_type.__name__}: {exc}")
        return False

    def _sync(self) -> None:
        os.fsync(self._file.fileno())

    def write(self, row: dict) -> None:
        """Append one row: on disk (write + fsync) before returning, or with the writer
        thread in the file at once and on disk within ``fsync_interval_s``.

        Parameters
        ----------
        row : dict
            Column -> value, every column exactly (:attr:`columns`).  Numbers (int, float,
            numpy scalars; bools as 0/1); strings without line breaks in extra columns.

        Raises
        ------
        ParameterError
            Missing or unknown columns (all named), or a value that is not a number; nothing
            is written then.
        RunLogWriteError
            The writer thread failed (a disk error, or an earlier row's value that is not a
            number) or its queue is full (``fsync_interval_s > 0``); nothing is queued.
        OSError
            The write or fsync failed (``fsync_interval_s = 0``).
        ValueError
            The log is closed.
        """
        if self.closed:
            raise ValueError(f"run log {self.path} is closed ({self.end_reason}): no more rows")
        if not isinstance(row, dict):
            raise ParameterError("run log row", row, "a dict of column -> value")
        keys = set(row)
        if keys != self._column_set:
            missing = [c for c in self.columns if c not in keys]
            unknown = sorted(map(str, keys - self._column_set))
            problems = []
            if missing:
                problems.append(f"missing {', '.join(missing)}")
            if unknown:
                problems.append(f"unknown {', '.join(unknown)}")
            raise ParameterError("run log row columns", sorted(map(str, keys)),
                                 f"exactly the log's columns ({'; '.join(problems)})")
        if self._thread is not None:  # the values now, their formatting in the writer
            self._thread.put([row[c] for c in self.columns])
            self.rows += 1
            return
        line = self._format_line([_format(c, row[c]) for c in self.columns])
        _write_all(self._file.fileno(), line)
        self.rows += 1  # in the file now (the kernel's): a kill does not lose it
        self._sync()

    def _write_sidecar(self) -> None:
        meta = {
            "csv": self.path.name,
            "n_actuators": self.n_actuators,
            "columns": list(self.columns),
            "units": {c: self.units[c] for c in self.columns},
            "started": self.started,
            "ended": self.ended,
            "rows": self.rows_written if self.closed else None,
            "end_reason": self.end_reason,
            "metadata": self.metadata,
        }
        write_atomic(self.sidecar, json.dumps(meta, indent=2, sort_keys=True, default=str)
                     + "\n")

    def close(self, reason: str, metadata: dict | None = None) -> None:
        """End the run: close the CSV (nothing is appended to it) and write the sidecar with
        the end reason, the end time and the row count.

        Parameters
        ----------
        reason : str
            Why the run ended, e.g. ``"completed"``, ``"pump LHS on /dev/ttyACM0: fault
            frame ..."``, ``"SIGTERM"``.
        metadata : dict, optional
            Merged into the metadata given at construction (e.g. error statistics).

        A second call does nothing (the first reason stands).
        """
        if self.closed:
            return
        if not isinstance(reason, str) or not reason:
            raise ParameterError("run log end reason", reason, "a non-empty string")
        try:
            if self._thread is not None:  # every queued row into the file, then fsync
                self._thread.finish(timeout_s=10.0)
                lost = self.rows - self._thread.written
                if self._thread.error is not None or self._thread.is_alive() or lost:
                    why = (f"{self._thread.error}" if self._thread.error is not None
                           else "it did not finish within 10 s")
                    reason += (f"; the run log's writer failed ({why}): {lost} of "
                               f"{self.rows} rows are not in the file")
            self._sync()
        finally:
            # A writer still stuck in a write keeps its descriptor: closed under it, the
            # number could be reused by another file, which its write would then reach.
            if self._thread is None or not self._thread.is_alive():
                self._file.close()
            self.closed = True
            self.end_reason = reason
            self.ended = _now()
            if metadata:
                self.metadata.update(metadata)
            self._write_sidecar()


# ============================================================================ reading


class RunLogError(ParameterError):
    """A run log (or its sidecar) that cannot be analysed.

    Attributes
    ----------
    path : Path
        The file at fault (the CSV, or the ``.json`` sidecar).
    problem : str
        What is wrong and what was expected.
    line : int or None
        1-based line of the CSV (the header is line 1), where one is at fault.
    column : str or None
        The column at fault, where one is.
    name, value, allowed
        As for :class:`~bellowpair.model.errors.ParameterError`.
    """

    def __init__(self, path, problem: str, *, name: str, value, allowed: str,
                 line: int | None = None, column: str | None = None):
        self.path = Path(path)
        self.problem = problem
        self.line = line
        self.column = column
        self.name = name
        self.value = value
        self.allowed = allowed
        where = f"run log {self.path}"
        if line is not None:
            where += f" line {line}"
        if column is not None:
            where += f", column {column}"
        ValueError.__init__(self, f"{where}: {problem}")


class RunLogMissing(RunLogError, FileNotFoundError):
    """The run log does not exist (a :class:`RunLogError` and a ``FileNotFoundError``)."""


@dataclass(frozen=True)
class RunLogData:
    """A run log read back: one read-only numpy array per column, and its sidecar.

    Attributes
    ----------
    path : Path
        The CSV.
    columns : Mapping[str, ndarray]
        Column -> values, shape ``(n_rows,)``, in file order.  Float for every standard
        column (:data:`~bellowpair.firmware_host.runlog.UNITS`) and for extra columns that
        hold numbers only; an extra column with text (``RunLog`` allows strings there) is a
        ``str`` array.  ``nan``/``inf`` read as such.
    units : Mapping[str, str]
        Column -> unit: the sidecar's, else the standard ones (``""`` for unknown extras).
    metadata : dict
        The sidecar's ``metadata`` (``{}`` without a sidecar).
    end_reason : str or None
        Why the run ended; ``None``: never closed (still running, or killed), or no sidecar.
    started, ended : str or None
        ISO times from the sidecar.
    sidecar_rows : int or None
        The row count the sidecar recorded at close.
    n_rows : int
        Complete rows read (>= 1).
    torn_line : str or None
        The incomplete last line (no line break: the writer stopped mid-row), which is not
        read; ``None`` if the file ends with a line break.
    notes : tuple of str
        Remarks for the reader: the torn line, a missing sidecar, a run not closed, a row
        count differing from the sidecar's.
    n_actuators : int
        The pumps the log has columns for (``P1..PN``, ...): the highest actuator index its
        header names (2 if it names none).
    """

    path: Path
    columns: types.MappingProxyType
    units: types.MappingProxyType
    metadata: dict
    end_reason: str | None
    started: str | None
    ended: str | None
    sidecar_rows: int | None
    n_rows: int
    torn_line: str | None
    notes: tuple
    n_actuators: int = 2

    def __getitem__(self, name: str) -> np.ndarray:
        try:
            return self.columns[name]
        except KeyError:
            raise ParameterError(f"run log {self.path} column", name,
                                 f"one of {', '.join(self.columns)}") from None

    def __contains__(self, name) -> bool:
        return name in self.columns

    @property
    def names(self) -> tuple:
        """The columns, in file order."""
        return tuple(self.columns)

    def control_only(self) -> "RunLogData":
        """The rows of the host loop's ``control`` phase (its log's ``phase`` column), or
        this log itself if it has no ``phase`` column.  The pre-fill and hold rows come
        before the setpoint applies: statistics are about control."""
        if "phase" not in self.columns:
            return self
        keep = np.asarray(self.columns["phase"]) == "control"
        if not keep.any():
            raise ParameterError(f"run log {self.path} phase", "no 'control' rows",
                                 "a log whose run reached the control phase")
        cols = {}
        for name, values in self.columns.items():
            sub = np.asarray(values)[keep]
            sub.setflags(write=False)
            cols[name] = sub
        return dataclasses.replace(self, columns=types.MappingProxyType(cols),
                                   n_rows=int(keep.sum()))


def _actuators_in(header) -> int:
    """How many actuators a log's header has columns for (``P3``, ``U3``, ``steps3``,
    ``p3_raw_dmbar``, ... name actuator 3); 2 (the pair) if it names none."""
    found = [int(m.group(1)) for m in map(_PER_ACTUATOR.match, header) if m]
    return max(found) if found else 2


def _parse_floats(path, column: str, values: list, first_line: int,
                  units: dict = UNITS) -> np.ndarray:
    try:
        return np.fromiter((float(v) for v in values), dtype=float, count=len(values))
    except ValueError:
        for k, v in enumerate(values):
            try:
                float(v)
            except ValueError:
                raise RunLogError(
                    path, f"{v!r} is not a number (expected a decimal number, nan or inf; "
                          f"the column's unit is {units.get(column, 'unknown')})",
                    name=f"run log column {column}", value=v,
                    allowed="a decimal number, nan or inf", line=first_line + k,
                    column=column) from None
        raise  # unreachable: some value failed above


def _read_sidecar(path: Path, header: list) -> dict | None:
    side = sidecar_path(path)
    try:
        text = side.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None
    except (OSError, UnicodeDecodeError) as exc:
        raise RunLogError(side, f"the sidecar cannot be read ({exc})", name="run log sidecar",
                          value=str(side), allowed="a readable UTF-8 JSON file") from exc
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise RunLogError(side, f"the sidecar is not valid JSON ({exc})",
                          name="run log sidecar", value=str(side),
                          allowed="the JSON a RunLog writes") from None
    if not isinstance(meta, dict):
        raise RunLogError(side, f"the sidecar holds a {type(meta).__name__}, expected a JSON "
                                "object", name="run log sidecar", value=type(meta).__name__,
                          allowed="a JSON object")
    cols = meta.get("columns")
    if cols is not None and list(cols) != header:
        raise RunLogError(side, f"the sidecar lists the columns {', '.join(map(str, cols))} "
                                f"but the CSV's header is {', '.join(header)} (the sidecar "
                                "belongs to another log?)", name="run log sidecar columns",
                          value=cols, allowed=f"the CSV's header {header}")
    return meta


def read_log(path) -> RunLogData:
    """Read a run log written by :class:`~bellowpair.firmware_host.runlog.RunLog`.

    Parameters
    ----------
    path : str or Path
        The CSV; its sidecar ``NAME.json`` is read if present.

    Returns
    -------
    RunLogData

    Raises
    ------
    RunLogMissing
        No such file.
    RunLogError
        The file is empty, not UTF-8, has no complete header line, repeats a column, lacks
        any of the standard columns of its pumps (:func:`standard_columns` for the number of
        actuators its header names, :attr:`RunLogData.n_actuators`; the pair's
        :data:`~bellowpair.firmware_host.runlog.COLUMNS`) (all missing ones named),
        has no complete row, has a row with the wrong number of fields or an empty line, or
        a standard column holding something that is not a number (line, column and value
        named); the sidecar is unreadable or lists other columns.

    Notes
    -----
    A last line without a line break is a row the writer did not finish (``RunLog`` puts
    every row on disk whole, so this takes a crash of the machine, a full disk, or another
    writer): it is left out, kept in :attr:`RunLogData.torn_line` and noted.  The raw
    columns (:func:`raw_columns`; the pair's
    :data:`~bellowpair.firmware_host.runlog.RAW_COLUMNS`) are read when present but not
    required: nothing here uses them.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise RunLogMissing(path, "no such file (expected the CSV of a RunLog)",
                            name="run log path", value=str(path),
                            allowed="an existing CSV file") from None
    except OSError as exc:
        raise RunLogError(path, f"cannot be read ({exc.strerror or exc})",
                          name="run log path", value=str(path),
                          allowed="a readable CSV file") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RunLogError(path, f"is not UTF-8 text (byte {exc.start}: "
                                f"{raw[exc.start:exc.start + 1]!r})",
                          name="run log encoding", value=raw[exc.start:exc.start + 1],
                          allowed="UTF-8 text") from None
    required = ", ".join(COLUMNS) + " (for two pumps; N pumps: P1..PN, U1..UN, ...)"
    if not text:
        raise RunLogError(path, f"the file is empty (expected a header line with the columns "
                                f"{required}, then rows)", name="run log size", value=0,
                          allowed="a header line and at least one row")
    cut = text.rfind("\n")
    if cut < 0:
        raise RunLogError(path, f"no complete header line ({len(text)} characters, no line "
                                f"break; expected the columns {required})",
                          name="run log header", value=text[:80],
                          allowed="a header line ending in a line break")
    complete, torn = text[:cut + 1], text[cut + 1:]
    reader = csv.reader(io.StringIO(complete, newline=""))
    try:
        header = next(reader)
        body = list(reader)
    except csv.Error as exc:  # e.g. a NUL byte: not something a RunLog writes
        raise RunLogError(path, f"is not a CSV file ({exc})", name="run log format",
                          value=str(exc), allowed="the CSV a RunLog writes",
                          line=reader.line_num) from None
    seen, repeated = set(), []
    for name in header:
        if name in seen and name not in repeated:
            repeated.append(name)
        seen.add(name)
    if repeated:
        raise RunLogError(path, f"the header repeats the column(s) {', '.join(repeated)} "
                                "(expected each column once)", name="run log header",
                          value=header, allowed="distinct column names", line=1)
    n_actuators = _actuators_in(header)
    standard = standard_columns(n_actuators)
    units_n = standard_units(n_actuators)
    required = ", ".join(standard)
    missing = [c for c in standard if c not in seen]
    if missing:
        raise RunLogError(path, f"missing required column(s) {', '.join(missing)} (the header "
                                f"has {', '.join(header) or 'nothing'}; required: {required})",
                          name="run log columns", value=missing,
                          allowed=f"a header with {required}", line=1,
                          column=missing[0])
    rows = []
    # RunLog writes one line per row (no line breaks inside values), so row i is line i + 2
    # unless an unbalanced quote swallowed line breaks -- which the field count then catches.
    for i, row in enumerate(body):
        if len(row) != len(header):
            got = ("an empty line" if not row else
                   f"{len(row)} field{'s' if len(row) != 1 else ''}")
            raise RunLogError(path, f"{got}, expected {len(header)} (one per header column)",
                              name="run log row", value=row,
                              allowed=f"{len(header)} fields", line=i + 2)
        rows.append(row)
    n_rows = len(rows)
    torn_line = torn if torn else None
    torn_no = complete.count("\n") + 1
    if n_rows == 0:
        extra = (f"; line {torn_no} is incomplete ({len(torn)} characters, no line break)"
                 if torn_line else "")
        raise RunLogError(path, f"no data rows (expected at least one complete row after the "
                                f"header){extra}", name="run log rows", value=0,
                          allowed="at least one complete row")

    columns = {}
    for j, name in enumerate(header):
        values = [r[j] for r in rows]
        if name in units_n:
            arr = _parse_floats(path, name, values, first_line=2, units=units_n)
        else:
            try:
                arr = np.fromiter((float(v) for v in values), dtype=float, count=n_rows)
            except ValueError:
                arr = np.array(values, dtype=str)  # an extra text column: allowed by RunLog
        arr.setflags(write=False)
        columns[name] = arr

    notes = []
    if torn_line is not None:
        notes.append(f"line {torn_no} is incomplete ({len(torn)} characters, no line break: "
                     f"the writer stopped mid-row) and was not read; {n_rows} complete rows "
                     "read")
    meta = _read_sidecar(path, header)
    side = sidecar_path(path)
    if meta is None:
        notes.append(f"no sidecar {side.name}: standard units assumed, no metadata or end "
                     "reason")
        meta = {}
    elif meta.get("end_reason") is None:
        notes.append(f"the sidecar {side.name} has no end reason: the run was still running "
                     "or was killed")
    sidecar_rows = meta.get("rows")
    if sidecar_rows is not None and sidecar_rows != n_rows:
        notes.append(f"the sidecar records {sidecar_rows} rows, the CSV has {n_rows} complete "
                     "rows")
    if meta.get("csv") not in (None, path.name):
        notes.append(f"the sidecar was written for {meta['csv']!r} (renamed since?)")
    side_units = meta.get("units") or {}
    units = {c: str(side_units.get(c, units_n.get(c, ""))) for c in header}
    return RunLogData(
        path=path,
        columns=types.MappingProxyType(columns),
        units=types.MappingProxyType(units),
        metadata=dict(meta.get("metadata") or {}),
        end_reason=meta.get("end_reason"),
        started=meta.get("started"),
        ended=meta.get("ended"),
        sidecar_rows=sidecar_rows,
        n_rows=n_rows,
        torn_line=torn_line,
        notes=tuple(notes),
        n_actuators=n_actuators,
    )


class LogTail:
    """A run log followed while it is written: the rows appended since the last call.

    The same file format as :func:`read_log` (whose checks it shares: the header, the
    standard columns of its pumps, numbers where numbers belong), read incrementally from
    the file's end: only complete lines (a row the writer has not finished waits for the
    next call).  For a live view of a run (``bellowpair watch``): it only reads, never
    locks, and a log that does not exist yet is waited for.

    Parameters
    ----------
    path : str or Path
        The CSV; its sidecar gives :meth:`end_reason`.

    Attributes
    ----------
    header : list of str or None
        The columns, once the header line is there.
    text_columns : frozenset
        Columns holding text (``phase``, and extra columns whose first value is not a
        number); every other column reads as floats.
    rows : int
        Rows read so far.
    restarts : int
        How often the file was replaced or truncated under it (a new run into the same
        path, ``--overwrite``): each time it starts again from the new file's header.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.restarts = 0
        self._inode = None
        self._reset()

    def _reset(self) -> None:
        self.header: list | None = None
        self.text_columns: frozenset = frozenset()
        self.rows = 0
        self._offset = 0
        self._rest = b""

    def read_new(self) -> dict:
        """``{column: list}`` of the complete rows appended since the last call (empty
        lists, or ``{}`` before the header is written).

        Raises
        ------
        RunLogError
            A header or a row :func:`read_log` would refuse (line and column named).
        """
        try:
            with open(self.path, "rb") as f:
                st = os.fstat(f.fileno())
                if self._inode is not None and (st.st_ino != self._inode
                                                or st.st_size < self._offset):
                    self._reset()  # another run's log now: from its header
                    self.restarts += 1
                self._inode = st.st_ino
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return {}
        self._offset += len(data)
        data = self._rest + data
        cut = data.rfind(b"\n")
        if cut < 0:
            self._rest = data
            return {} if self.header is None else {c: [] for c in self.header}
        lines, self._rest = data[:cut + 1].decode("utf-8"), data[cut + 1:]
        records = list(csv.reader(io.StringIO(lines, newline="")))
        if self.header is None:
            self.header = records.pop(0)
            missing = [c for c in standard_columns(_actuators_in(self.header))
                       if c not in self.header]
            if missing:
                raise RunLogError(self.path, f"missing required column(s) "
                                             f"{', '.join(missing)}", name="run log columns",
                                  value=missing, allowed="a RunLog's header", line=1)
        out = {c: [] for c in self.header}
        first = self.rows + 2  # the file's line number of the first new row
        for k, record in enumerate(records):
            if len(record) != len(self.header):
                raise RunLogError(self.path, f"{len(record)} fields, the header has "
                                             f"{len(self.header)}", name="run log row",
                                  value=len(record), allowed=f"{len(self.header)} fields",
                                  line=first + k)
            for c, v in zip(self.header, record):
                out[c].append(v)
        if records and self.rows == 0:
            standard = set(standard_columns(_actuators_in(self.header)))
            texts = set()
            for c in self.header:
                if c in standard:
                    continue
                try:
                    float(out[c][0])
                except ValueError:
                    texts.add(c)
            self.text_columns = frozenset(texts)
        for c in self.header:
            if c not in self.text_columns:
                out[c] = _parse_floats(self.path, c, out[c], first).tolist()
        self.rows += len(records)
        return out

    def end_reason(self) -> str | None:
        """Why the run ended (its sidecar's), or None while it runs (or without one)."""
        try:
            meta = json.loads(sidecar_path(self.path).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        return meta.get("end_reason") if isinstance(meta, dict) else None
