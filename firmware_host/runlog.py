"""The host loop's per-cycle CSV log, written so that it survives a crash or a kill.

:class:`RunLog` writes one CSV row per cycle: the SI columns of :data:`COLUMNS` (times in s,
pressures in Pa relative to a reference the writer names in their units: the host loop's is
the atmosphere or the start, as configured), then the raw frame
values in their own units (:data:`RAW_COLUMNS`, each named with its unit), then any extra
columns the caller declares.  Every row is flushed and ``os.fsync``-ed before
:meth:`RunLog.write` returns, so a row that ``write`` returned for is on disk whatever
happens to the process next; a kill can at worst lose the row being written (one
``write(2)`` of one whole line, which on a local file system is not torn by a signal).

Beside the CSV, ``NAME.json`` (same stem) holds the run's metadata: the columns and their
units, the caller's metadata (configuration, versions), the start time, and -- once
:meth:`RunLog.close` is called -- the end time, the row count and the end reason.  It is
written when the log is opened (``"end_reason": null``: the run has not ended, or it was
killed) and replaced atomically on close; the CSV itself never gets anything but rows.

Floats are written with ``repr`` (the shortest string that reads back to the same double),
integers as integers, non-finite values as ``nan``/``inf``/``-inf``.
"""

from __future__ import annotations

import csv
import datetime as _dt
import json
import numbers
import os
import re
from pathlib import Path

from bellowpair.model.errors import ParameterError

__all__ = ["RunLog", "COLUMNS", "RAW_COLUMNS", "UNITS", "sidecar_path"]

#: SI columns, with units.
_SI = (
    ("t", "s"), ("x", "m"), ("xdot", "m/s"), ("x_star", "m"),
    # The reference is the run's (the host loop says which: RunLog(units=...)).
    ("P1", "Pa (relative)"), ("P2", "Pa (relative)"),
    ("F_hat", "N"), ("F_tilde", "N"), ("U1", "m^3/s"), ("U2", "m^3/s"),
    ("steps1_target", "steps"), ("steps2_target", "steps"), ("steps1", "steps"),
    ("steps2", "steps"), ("period", "s"), ("compute", "s"),
)
#: The step replies' raw fields, in the firmware's units.
_RAW = (
    ("p1_raw_dmbar", "0.1 mbar (absolute, as sent by pump 1)"),
    ("p2_raw_dmbar", "0.1 mbar (absolute, as sent by pump 2)"),
    ("millis1_ms", "ms (pump 1's millis())"), ("millis2_ms", "ms (pump 2's millis())"),
)
COLUMNS = tuple(name for name, _ in _SI)
RAW_COLUMNS = tuple(name for name, _ in _RAW)
#: Unit of every standard column.
UNITS = dict(_SI + _RAW)

_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")


def sidecar_path(path) -> Path:
    """The metadata file of the log ``path``: same folder and stem, ``.json``."""
    return Path(path).with_suffix(".json")


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _format(name: str, value) -> str:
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


def _fsync_dir(folder: Path) -> None:
    """Make a new directory entry durable (POSIX; a no-op where directories cannot be
    opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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

    Attributes
    ----------
    path, sidecar : Path
    columns : tuple of str
        Every column, in file order.
    units : dict
        Column -> unit.
    rows : int
        Rows written (each one on disk).
    closed : bool
    end_reason : str or None

    Examples
    --------
    >>> with RunLog("build/rig/run.csv", metadata=config.as_dict()) as log:  # doctest: +SKIP
    ...     log.write(row)
    ...     log.close("completed")
    """

    def __init__(self, path, extra_columns=(), *, metadata: dict | None = None,
                 overwrite: bool = False, units: dict | None = None):
        self.path = Path(path)
        self.sidecar = sidecar_path(self.path)
        if self.path.suffix.lower() == ".json":
            raise ParameterError("run log path", str(path), "a path not ending in .json "
                                 "(that name is the metadata sidecar's)")
        overrides, extra, units = dict(units or {}), [], dict(UNITS)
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
            if name not in UNITS or not isinstance(unit, str):
                raise ParameterError("units", {name: unit}, "a unit string for one of the "
                                     f"standard columns {', '.join(UNITS)}")
            units[name] = unit
        self.columns = COLUMNS + RAW_COLUMNS + tuple(extra)
        self._column_set = frozenset(self.columns)
        self.units = units
        self.metadata = dict(metadata or {})
        self.rows = 0
        self.closed = False
        self.end_reason: str | None = None
        self.started = _now()
        self.ended: str | None = None

        self.path.parent.mkdir(parents=True, exist_ok=True)
        # newline="" hands line endings to the csv module ("\n", below): one line per row.
        self._file = open(self.path, "w" if overwrite else "x", encoding="utf-8", newline="")
        try:
            self._writer = csv.writer(self._file, lineterminator="\n")
            self._writer.writerow(self.columns)
            self._sync()
            _fsync_dir(self.path.parent)
            self._write_sidecar()
        except BaseException:
            self._file.close()
            raise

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
        self._file.flush()
        os.fsync(self._file.fileno())

    def write(self, row: dict) -> None:
        """Append one row and put it on disk (flush + fsync) before returning.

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
        values = [_format(c, row[c]) for c in self.columns]
        self._writer.writerow(values)
        self.rows += 1  # in the file's buffer now: close() flushes it if _sync is cut short
        self._sync()

    def _write_sidecar(self) -> None:
        meta = {
            "csv": self.path.name,
            "columns": list(self.columns),
            "units": {c: self.units[c] for c in self.columns},
            "started": self.started,
            "ended": self.ended,
            "rows": self.rows if self.closed else None,
            "end_reason": self.end_reason,
            "metadata": self.metadata,
        }
        text = json.dumps(meta, indent=2, sort_keys=True, default=str) + "\n"
        tmp = self.sidecar.with_name(self.sidecar.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, self.sidecar)
        _fsync_dir(self.sidecar.parent)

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
            self._sync()
        finally:
            self._file.close()
            self.closed = True
            self.end_reason = reason
            self.ended = _now()
            if metadata:
                self.metadata.update(metadata)
            self._write_sidecar()
