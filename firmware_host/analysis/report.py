"""Run-log analysis and the paper's Fig. 4: read a host-loop log, split it where the setpoint
changes, compute the error statistics of Section IV-B, and plot the panels of Fig. 4.

Definitions (and where they come from)
--------------------------------------
Error
    ``e = x - x*`` [m], sample by sample (``x*`` as logged, so during a ramp the error is
    against the moving setpoint).  Positive: beyond the setpoint in the ``+x`` direction.
    The paper does not state a sign convention; this one is the controller's (eq. (14) has
    ``x - x*``).
After settling
    The paper reports "the maximum error after settling (corresponding to t = 135 s in
    Figure 5a) was 0.043 mm, and the mean error was 0.006 mm with a standard deviation of
    0.033 mm": its "after settling" is a fixed instant read off the plot.  Both notions are
    offered here:

    - default: the *band* rule.  A segment has settled at the first sample after which
      ``|e| <= band_m`` holds at every sample up to the segment's last one, provided that
      stretch lasts at least ``hold_s`` (otherwise the end of a log that happens to fall
      into a brief pass through the band would count as settling);
    - ``after_s``: the paper's rule.  The statistics window starts at the first sample at
      least ``after_s`` after the segment's start (for a one-setpoint run logged from
      ``t = 0``, ``after_s = 135`` is the paper's "t = 135 s").  The band still decides
      ``settled`` and ``settling_time_s``; it no longer decides the window.
Band
    :data:`DEFAULT_BAND_M` = 0.05 mm: the paper's maximum error after settling is 0.043 mm,
    so 0.05 mm is the smallest round band that the paper's own run stays inside after
    t = 135 s.  A relative band (e.g. 2 % of a 1 mm step, 0.02 mm, as ``sim.settling_time``
    uses for noise-free simulations) is below the rig's measurement noise (standard
    deviation 0.033 mm) and would never be met.  A band must exceed the noise's peak for
    the band rule to settle at all; otherwise use ``after_s``.
Mean error
    Signed (the mean of ``e``), as the paper's must be: a *mean absolute* error of 0.006 mm
    with a maximum of 0.043 mm could have a standard deviation of at most
    ``sqrt(0.006 * 0.043 - 0.006**2)`` = 0.015 mm (Bhatia-Davis), not the reported 0.033 mm;
    a signed error in [-0.043, 0.043] mm with mean 0.006 mm allows up to 0.043 mm.
Standard deviation
    Of ``e`` over the window, normalised by ``N`` (numpy's default, the spread of the
    recorded samples; defined for a single sample).  The paper does not say; for its ~300
    samples after t = 135 s at 20.84 Hz the ``N`` and ``N - 1`` conventions differ by 0.2 %,
    far below its three decimals.
Segments
    :func:`setpoint_segments`: a new segment starts where ``x*`` changes after having been
    constant.  Consecutive changes (a ramp: ``x*`` different at every sample) belong to
    the segment they lead into, so a ramp is one segment: its start is where ``x*`` began
    to move (settling is timed from the command, as for a step) and its value is where
    ``x*`` comes to rest (``ramp_end_s``).  Two steps on consecutive samples therefore read
    as one short ramp.

Everything is SI inside (m, s, Pa, N); :func:`format_statistics` and the plot convert to mm
and kPa and say so.
"""

from __future__ import annotations

import dataclasses

import csv
import io
import json
import numbers
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bellowpair.model.errors import ParameterError, check

from bellowpair.firmware_host.runlog import COLUMNS, UNITS, sidecar_path

__all__ = [
    "RunLogError", "RunLogMissing", "RunLogData", "read_log",
    "Segment", "setpoint_segments",
    "SegmentStatistics", "RunStatistics", "error_statistics", "format_statistics",
    "Fig4Line", "Fig4Panel", "Fig4Series", "fig4_series", "plot_fig4",
    "default_plot_path", "add_plot_arguments", "run_plot",
    "DEFAULT_BAND_M", "DEFAULT_HOLD_S", "FIG4_SIZE_IN", "FIG4_DPI",
]

#: Default settling band on ``|x - x*|`` [m] (0.05 mm; see the module docstring).
DEFAULT_BAND_M = 0.05e-3
#: Default time the error must stay inside the band before a segment ends [s].
DEFAULT_HOLD_S = 1.0
#: Figure size [in] and resolution [dots/in] of :func:`plot_fig4`: a 1000 x 900 px PNG.
FIG4_SIZE_IN = (10.0, 9.0)
FIG4_DPI = 100

_M_TO_MM = 1e3
_PA_TO_KPA = 1e-3


# ---------------------------------------------------------------------------- reading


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


def _parse_floats(path, column: str, values: list, first_line: int) -> np.ndarray:
    try:
        return np.fromiter((float(v) for v in values), dtype=float, count=len(values))
    except ValueError:
        for k, v in enumerate(values):
            try:
                float(v)
            except ValueError:
                raise RunLogError(
                    path, f"{v!r} is not a number (expected a decimal number, nan or inf; "
                          f"the column's unit is {UNITS.get(column, 'unknown')})",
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
        any of :data:`~bellowpair.firmware_host.runlog.COLUMNS` (all missing ones named),
        has no complete row, has a row with the wrong number of fields or an empty line, or
        a standard column holding something that is not a number (line, column and value
        named); the sidecar is unreadable or lists other columns.

    Notes
    -----
    A last line without a line break is a row the writer did not finish (``RunLog`` puts
    every row on disk whole, so this takes a crash of the machine, a full disk, or another
    writer): it is left out, kept in :attr:`RunLogData.torn_line` and noted.  The raw
    columns (:data:`~bellowpair.firmware_host.runlog.RAW_COLUMNS`) are read when present
    but not required: nothing here uses them.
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
    required = ", ".join(COLUMNS)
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
    missing = [c for c in COLUMNS if c not in seen]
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
        if name in UNITS:
            arr = _parse_floats(path, name, values, first_line=2)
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
    units = {c: str(side_units.get(c, UNITS.get(c, ""))) for c in header}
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
    )


# ---------------------------------------------------------------------------- segments


@dataclass(frozen=True)
class Segment:
    """One stretch of the setpoint: a constant value, possibly reached by a ramp.

    Attributes
    ----------
    index : int
        0-based, in time order.
    first, stop : int
        Sample indices: the segment is ``t[first:stop]``.
    start_s, end_s : float
        Times of its first and last sample [s].
    ramp_end_s : float
        Time of the first sample at which ``x*`` holds :attr:`x_star_m` [s]; equal to
        :attr:`start_s` for a step (or the first segment).
    x_star_m : float
        The value ``x*`` comes to rest at (for a ramp still moving when the log ends: its
        last value) [m].
    """

    index: int
    first: int
    stop: int
    start_s: float
    end_s: float
    ramp_end_s: float
    x_star_m: float

    @property
    def n_samples(self) -> int:
        return self.stop - self.first

    @property
    def is_ramp(self) -> bool:
        """Whether ``x*`` moved over more than one sample into this segment."""
        return self.ramp_end_s > self.start_s


def _vector(name: str, values, n: int | None = None) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(name, values, "a 1-D array of real numbers") from None
    if arr.ndim != 1 or arr.size == 0:
        raise ParameterError(f"{name} shape", arr.shape, "(n,) with n >= 1")
    if n is not None and arr.size != n:
        raise ParameterError(f"{name} length", arr.size, f"{n}, the length of t")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        raise ParameterError(f"{name}[{bad[0]}]", float(arr[bad[0]]),
                             f"a finite number ({bad.size} non-finite value(s) in {name})")
    return arr


def _time(t) -> np.ndarray:
    t = _vector("t", t)
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise ParameterError(f"t[{i}]", float(t[i]),
                             f"a time after t[{i - 1}] = {float(t[i - 1])!r} s (times must "
                             "increase strictly)")
    return t


def setpoint_segments(t, x_star) -> tuple:
    """The segments of a logged setpoint: where ``x*`` holds a value, and since when.

    Parameters
    ----------
    t : array_like, shape (n,)
        Sample times [s], finite, strictly increasing.
    x_star : array_like, shape (n,)
        The setpoint at each sample [m], finite.

    Returns
    -------
    tuple of Segment
        In time order, covering every sample once; at least one.

    Raises
    ------
    ParameterError
        Empty or mismatched arrays, a non-finite value, or times that do not increase.

    Notes
    -----
    A segment starts at 0 and at every sample where ``x*`` differs from the previous sample
    while the previous sample did not itself differ from the one before.  A run of changes
    (a ramp) thus stays in the segment it starts, whose value is where the run ends.  Values
    are compared exactly: the log stores floats so that they read back bit for bit, and a
    constant setpoint is the same double at every sample.
    """
    t = _time(t)
    x_star = _vector("x_star", x_star, t.size)
    n = t.size
    # change[i]: x* at sample i differs from sample i-1; the first sample counts as a change
    # so that a log starting inside a ramp keeps that ramp in the first segment.
    change = np.ones(n, dtype=bool)
    change[1:] = x_star[1:] != x_star[:-1]
    starts = np.concatenate(([0], 1 + np.flatnonzero(change[1:] & ~change[:-1])))
    # last sample of each run of changes: where the setpoint comes to rest
    run_ends = np.flatnonzero(change & np.concatenate((~change[1:], [True])))
    stops = np.concatenate((starts[1:], [n]))
    segments = []
    for k, (first, stop) in enumerate(zip(starts.tolist(), stops.tolist())):
        rest = int(run_ends[np.searchsorted(run_ends, first)])
        segments.append(Segment(index=k, first=first, stop=stop, start_s=float(t[first]),
                                end_s=float(t[stop - 1]), ramp_end_s=float(t[rest]),
                                x_star_m=float(x_star[rest])))
    return tuple(segments)


# ---------------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class SegmentStatistics:
    """The error ``e = x - x*`` over one setpoint segment (SI: m, s).

    Attributes
    ----------
    segment : Segment
    n_samples : int
        Samples in the segment.
    settled : bool
        Whether the band rule holds: from some sample to the segment's last one
        ``|e| <= band_m``, for at least ``hold_s``.
    settling_time_s : float or None
        Time from the segment's start to the first sample of that stretch [s]; 0 if the
        error never left the band.  ``None`` iff not :attr:`settled`.
    settled_at_s : float or None
        The same instant on the log's time axis [s].
    window_start_s : float or None
        Time of the first sample of the statistics window [s]: the settling instant (band
        rule) or the first sample ``after_s`` after the start; ``None`` if the window is
        empty.
    n_after : int
        Samples in the window.
    max_abs_error_m, mean_error_m, std_error_m : float or None
        ``max |e|``, mean of ``e`` (signed) and its standard deviation (normalised by
        ``N``) over the window [m]; ``None`` iff ``n_after == 0``.
    final_error_m : float
        ``e`` at the segment's last sample [m].
    """

    segment: Segment
    n_samples: int
    settled: bool
    settling_time_s: float | None
    settled_at_s: float | None
    window_start_s: float | None
    n_after: int
    max_abs_error_m: float | None
    mean_error_m: float | None
    std_error_m: float | None
    final_error_m: float


@dataclass(frozen=True)
class RunStatistics:
    """Error statistics of a run: per segment and pooled (SI: m, s).

    Attributes
    ----------
    segments : tuple of SegmentStatistics
    band_m, hold_s : float
        The band rule's parameters [m, s].
    after_s : float or None
        The fixed window start after each segment's start [s], or ``None`` (band rule).
    n_samples : int
        Samples in the run.
    settled : bool
        Every segment settled.
    settling_time_s : float or None
        The longest settling time of the segments [s]; ``None`` unless every one settled.
    n_after : int
        Samples in all the segments' windows.
    max_abs_error_m, mean_error_m, std_error_m : float or None
        Over the pooled windows [m]; ``None`` iff ``n_after == 0``.
    """

    segments: tuple
    band_m: float
    hold_s: float
    after_s: float | None
    n_samples: int
    settled: bool
    settling_time_s: float | None
    n_after: int
    max_abs_error_m: float | None
    mean_error_m: float | None
    std_error_m: float | None


def _real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _check_log_series(data: RunLogData) -> None:
    """Refuse what the statistics cannot use, naming the log's line (row i is line i + 2)."""
    for name in ("t", "x", "x_star"):
        values = data[name]
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            i = int(bad[0])
            raise RunLogError(data.path, f"{name} = {float(values[i])!r} is not finite "
                                         f"({bad.size} non-finite value(s) in {name}; the "
                                         "error statistics need finite t, x and x_star)",
                              name=f"run log column {name}", value=float(values[i]),
                              allowed="a finite number", line=i + 2, column=name)
    t = data["t"]
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise RunLogError(data.path, f"t = {float(t[i])!r} s does not come after the previous "
                                     f"row's {float(t[i - 1])!r} s (times must increase "
                                     "strictly)", name="run log column t", value=float(t[i]),
                          allowed=f"> {float(t[i - 1])!r} s", line=i + 2, column="t")


def _moments(e: np.ndarray):
    if e.size == 0:
        return None, None, None
    return float(np.max(np.abs(e))), float(np.mean(e)), float(np.std(e))


def error_statistics(data, x=None, x_star=None, *, band_m: float = DEFAULT_BAND_M,
                     hold_s: float = DEFAULT_HOLD_S,
                     after_s: float | None = None) -> RunStatistics:
    """Settling and error after settling, per setpoint segment and overall (Section IV-B).

    Call as ``error_statistics(log_data)`` or ``error_statistics(t, x, x_star)``.

    Parameters
    ----------
    data : RunLogData or array_like, shape (n,)
        A log read by :func:`read_log` (its ``t``, ``x``, ``x_star``), or the times [s].
    x, x_star : array_like, shape (n,), optional
        Position and setpoint [m]; only with times as ``data``.
    band_m : float
        Settling band on ``|x - x*|`` [m], > 0 (default :data:`DEFAULT_BAND_M`).
    hold_s : float
        How long the error must stay inside the band before a segment ends to count as
        settled [s], >= 0 (default :data:`DEFAULT_HOLD_S`).
    after_s : float, optional
        If given: the statistics window of each segment starts at its first sample with
        ``t - start_s >= after_s`` (the paper's fixed "after settling" instant) [s], >= 0.

    Returns
    -------
    RunStatistics

    Raises
    ------
    ParameterError
        A bad parameter, mismatched or empty arrays, a non-finite ``t``/``x``/``x_star``
        (named with its index), times that do not increase, or ``x``/``x_star`` given with a
        :class:`RunLogData`.
    """
    check("band_m", band_m, _real(band_m) and band_m > 0,
          "> 0 m (the settling band on |x - x*|)")
    check("hold_s", hold_s, _real(hold_s) and hold_s >= 0, ">= 0 s")
    if after_s is not None:
        check("after_s", after_s, _real(after_s) and after_s >= 0,
              ">= 0 s after each segment's start, or None (band rule)")
    if isinstance(data, RunLogData):
        if x is not None or x_star is not None:
            raise ParameterError("error_statistics x/x_star", (x, x_star),
                                 "None when a RunLogData is given (its columns are used)")
        data = data.control_only()
        _check_log_series(data)
        t, x, x_star = data["t"], data["x"], data["x_star"]
    else:
        if x is None or x_star is None:
            raise ParameterError("error_statistics arguments", "t only",
                                 "a RunLogData, or t, x and x_star")
        t = data
    segments = setpoint_segments(t, x_star)  # validates t and x_star
    t = np.asarray(t, dtype=float)
    x = _vector("x", x, t.size)
    e = x - np.asarray(x_star, dtype=float)

    per_segment, windows = [], []
    for seg in segments:
        ts, es = t[seg.first:seg.stop], e[seg.first:seg.stop]
        outside = np.flatnonzero(np.abs(es) > band_m)
        k_in = int(outside[-1]) + 1 if outside.size else 0
        settled = k_in < es.size and ts[-1] - ts[k_in] >= hold_s
        if after_s is None:
            k_win = k_in if settled else es.size
        else:
            late = np.flatnonzero(ts - ts[0] >= after_s)
            k_win = int(late[0]) if late.size else es.size
        window = es[k_win:]
        windows.append(window)
        mx, mean, std = _moments(window)
        per_segment.append(SegmentStatistics(
            segment=seg, n_samples=seg.n_samples, settled=bool(settled),
            settling_time_s=float(ts[k_in] - ts[0]) if settled else None,
            settled_at_s=float(ts[k_in]) if settled else None,
            window_start_s=float(ts[k_win]) if k_win < es.size else None,
            n_after=int(window.size), max_abs_error_m=mx, mean_error_m=mean,
            std_error_m=std, final_error_m=float(es[-1])))
    pooled = np.concatenate(windows)
    mx, mean, std = _moments(pooled)
    all_settled = all(s.settled for s in per_segment)
    return RunStatistics(
        segments=tuple(per_segment), band_m=float(band_m), hold_s=float(hold_s),
        after_s=None if after_s is None else float(after_s), n_samples=int(t.size),
        settled=all_settled,
        settling_time_s=max(s.settling_time_s for s in per_segment) if all_settled else None,
        n_after=int(pooled.size), max_abs_error_m=mx, mean_error_m=mean, std_error_m=std)


def _mm(value_m: float | None) -> str:
    return "-" if value_m is None else f"{value_m * _M_TO_MM:.4f}"


def _sec(value_s: float | None) -> str:
    return "-" if value_s is None else f"{value_s:.3f}"


def format_statistics(stats: RunStatistics) -> str:
    """A table of :func:`error_statistics`' result, errors in mm and times in s.

    Parameters
    ----------
    stats : RunStatistics

    Returns
    -------
    str
        A header explaining the rule, one line per segment and an ``all`` line; ``-`` where
        a value does not exist (a segment that did not settle has no window).
    """
    if not isinstance(stats, RunStatistics):
        raise ParameterError("format_statistics stats", type(stats).__name__,
                             "a RunStatistics from error_statistics")
    rule = (f"settled: |e| <= {stats.band_m * _M_TO_MM:.4f} mm from the settling time to "
            f"the segment's end, held >= {stats.hold_s:g} s")
    if stats.after_s is None:
        window = "statistics after settling"
    else:
        window = f"statistics from {stats.after_s:g} s after each segment's start"
    lines = [f"error e = x - x* in mm (mean signed, std normalised by N), times in s; "
             f"{rule}; {window}"]
    head = ("segment", "start [s]", "end [s]", "x* [mm]", "settled", "settling time [s]",
            "samples after", "max |e| [mm]", "mean e [mm]", "std e [mm]", "final e [mm]")
    widths = [max(len(h), 10) for h in head]
    widths[3] = max(widths[3], 17)

    def row(cells):
        return "  ".join(f"{c:>{w}}" for c, w in zip(cells, widths))

    lines.append(row(head))
    for s in stats.segments:
        seg = s.segment
        x_star = f"{seg.x_star_m * _M_TO_MM:.4f}"
        if seg.is_ramp:
            x_star = f"ramp to {x_star}"
        lines.append(row((str(seg.index + 1), _sec(seg.start_s), _sec(seg.end_s), x_star,
                          "yes" if s.settled else "no", _sec(s.settling_time_s),
                          str(s.n_after), _mm(s.max_abs_error_m), _mm(s.mean_error_m),
                          _mm(s.std_error_m), _mm(s.final_error_m))))
    first, last = stats.segments[0].segment, stats.segments[-1].segment
    lines.append(row(("all", _sec(first.start_s), _sec(last.end_s), "", 
                      "yes" if stats.settled else "no", _sec(stats.settling_time_s),
                      str(stats.n_after), _mm(stats.max_abs_error_m), _mm(stats.mean_error_m),
                      _mm(stats.std_error_m), "")))
    return "\n".join(line.rstrip() for line in lines)


# ---------------------------------------------------------------------------- Fig. 4


@dataclass(frozen=True)
class Fig4Line:
    """One curve of a panel: ``label``, values ``y`` (shape ``(n,)``, in the panel's unit)
    and its ``role``: ``"measured"``, ``"target"`` (setpoint or commanded) or
    ``"secondary"``."""

    label: str
    y: np.ndarray
    role: str


@dataclass(frozen=True)
class Fig4Panel:
    """One panel: ``letter`` (``"a"``..``"f"``, the paper's), ``title``, ``ylabel`` (with
    the unit) and its ``lines``."""

    letter: str
    title: str
    ylabel: str
    lines: tuple


@dataclass(frozen=True)
class Fig4Series:
    """What :func:`plot_fig4` draws.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        The shared time axis [s].
    xlabel : str
    panels : tuple of Fig4Panel
        The paper's (a)-(f), in order.
    band_mm : float or None
        With statistics: the band drawn around ``x*`` in panel (a) [mm].
    settled_at_s : tuple of float
        With statistics: the segments' settling instants, marked in panel (a) [s].
    """

    t_s: np.ndarray
    xlabel: str
    panels: tuple
    band_mm: float | None
    settled_at_s: tuple


def _reference(data, column: str) -> str:
    """What the log says ``column`` (a pressure) is relative to: its unit's parenthesis
    (``"Pa (relative to the atmosphere, ...)"`` -> ``"relative to the atmosphere, ..."``)."""
    unit = data.units.get(column, "")
    inside = unit[unit.find("(") + 1:unit.rfind(")")] if "(" in unit else ""
    return inside or "relative"


def fig4_series(data: RunLogData, stats: RunStatistics | None = None) -> Fig4Series:
    """The data of the paper's Fig. 4 panels, in the units they are drawn in.

    Parameters
    ----------
    data : RunLogData
    stats : RunStatistics, optional
        Adds the settling band and instants to panel (a).

    Returns
    -------
    Fig4Series
        (a) ``x`` and ``x*`` [mm]; (b) the force estimate ``F_tilde`` (the paper's
        :math:`\\tilde F = \\hat F + \\beta`) and the observer state ``F_hat`` [N]; (c) ``P1``,
        (d) ``P2`` [kPa, relative to the reference the log's units name]; (e) ``steps1`` and ``steps1_target``,
        (f) ``steps2`` and ``steps2_target`` [steps].
    """
    if not isinstance(data, RunLogData):
        raise ParameterError("fig4_series data", type(data).__name__,
                             "a RunLogData from read_log")
    if stats is not None and not isinstance(stats, RunStatistics):
        raise ParameterError("fig4_series stats", type(stats).__name__,
                             "a RunStatistics from error_statistics, or None")
    c = data.columns
    panels = (
        Fig4Panel("a", "position $x$", "$x$ [mm]", (
            Fig4Line("$x$ (measured)", c["x"] * _M_TO_MM, "measured"),
            Fig4Line("$x^*$ (setpoint)", c["x_star"] * _M_TO_MM, "target"))),
        Fig4Panel("b", r"force estimate $\tilde F$", "force [N]", (
            Fig4Line(r"$\tilde F = \hat F + \beta$ (estimate)", c["F_tilde"], "measured"),
            Fig4Line(r"$\hat F$ (observer state)", c["F_hat"], "secondary"))),
        Fig4Panel("c", "pressure $P_1$", "$P_1$ [kPa]", (
            Fig4Line(f"$P_1$ ({_reference(data, 'P1')})", c["P1"] * _PA_TO_KPA,
                     "measured"),)),
        Fig4Panel("d", "pressure $P_2$", "$P_2$ [kPa]", (
            Fig4Line(f"$P_2$ ({_reference(data, 'P2')})", c["P2"] * _PA_TO_KPA,
                     "measured"),)),
        Fig4Panel("e", "stepper position $x_{s1}$", "$x_{s1}$ [steps]", (
            Fig4Line("steps1 (position)", c["steps1"], "measured"),
            Fig4Line("steps1_target (command)", c["steps1_target"], "target"))),
        Fig4Panel("f", "stepper position $x_{s2}$", "$x_{s2}$ [steps]", (
            Fig4Line("steps2 (position)", c["steps2"], "measured"),
            Fig4Line("steps2_target (command)", c["steps2_target"], "target"))),
    )
    band_mm, settled = None, ()
    if stats is not None:
        band_mm = stats.band_m * _M_TO_MM
        settled = tuple(s.settled_at_s for s in stats.segments if s.settled)
    return Fig4Series(t_s=c["t"], xlabel="time $t$ [s]", panels=panels, band_mm=band_mm,
                      settled_at_s=settled)


_STYLE = {"measured": {"lw": 1.0}, "target": {"lw": 1.0, "ls": "--", "color": "k"},
          "secondary": {"lw": 0.8, "alpha": 0.6}}


def plot_fig4(data: RunLogData, out_png, *, stats: RunStatistics | None = None,
              title: str | None = None) -> Path:
    """Draw the paper's Fig. 4 panels of one run to a PNG (Agg, no screen).

    Parameters
    ----------
    data : RunLogData
    out_png : str or Path
        The PNG to write (suffix ``.png``); its folder is created.
    stats : RunStatistics, optional
        Draws ``x* +- band`` and the settling instants in panel (a).
    title : str, optional
        Default: the log's name and end reason.

    Returns
    -------
    Path
        ``out_png``: a :data:`FIG4_SIZE_IN` x :data:`FIG4_DPI` PNG (1000 x 900 px).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise ParameterError("plot output path", str(out_png), "a file name ending in .png")
    series = fig4_series(data, stats)
    fig = Figure(figsize=FIG4_SIZE_IN, dpi=FIG4_DPI)
    FigureCanvasAgg(fig)  # explicit Agg canvas: no pyplot, no global backend switch
    axes = fig.subplots(3, 2, sharex=True)
    t = series.t_s
    for ax, panel in zip(axes.flat, series.panels):
        for line in panel.lines:
            ax.plot(t, line.y, label=line.label, **_STYLE[line.role])
        ax.set_title(f"({panel.letter}) {panel.title}", fontsize=10)
        ax.set_ylabel(panel.ylabel)
        ax.grid(True, alpha=0.3)
        if len(panel.lines) > 1:
            ax.legend(fontsize=7, loc="best")
    if series.band_mm is not None:
        ax = axes[0, 0]
        x_star_mm = series.panels[0].lines[1].y
        ax.fill_between(t, x_star_mm - series.band_mm, x_star_mm + series.band_mm,
                        color="tab:green", alpha=0.2, lw=0,
                        label=f"$x^* \\pm$ {series.band_mm:g} mm")
        for k, at in enumerate(series.settled_at_s):
            ax.axvline(at, color="tab:green", ls=":", lw=1.0,
                       label="settled" if k == 0 else None)
        ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel(series.xlabel)
    fig.suptitle(title if title is not None else
                 f"{data.path.name}: run {data.end_reason or 'not closed'} "
                 f"({data.n_rows} rows)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=FIG4_DPI)
    return out


# ---------------------------------------------------------------------------- CLI glue


def default_plot_path(log_path) -> Path:
    """Where ``bellowpair plot LOG.csv`` writes its PNG: ``LOG_fig4.png`` beside the log."""
    log_path = Path(log_path)
    return log_path.with_name(f"{log_path.stem}_fig4.png")


def add_plot_arguments(parser):
    """Add the options of the ``plot`` subcommand to an ``argparse`` parser; return it.

    ``LOG.csv`` (positional), ``--out PNG``, ``--band-mm``, ``--hold-s``, ``--after-s``,
    ``--title``.  The subcommand runs :func:`run_plot`.
    """
    parser.add_argument("log", metavar="LOG.csv",
                        help="a run log written by the host loop (its NAME.json sidecar is "
                             "read if present)")
    parser.add_argument("--out", metavar="PNG", default=None,
                        help="the Fig. 4 PNG (default: LOG_fig4.png beside the log)")
    parser.add_argument("--band-mm", type=float, default=DEFAULT_BAND_M * _M_TO_MM,
                        help="settling band on |x - x*|, mm (default %(default)g: just above "
                             "the paper's 0.043 mm maximum error after settling)")
    parser.add_argument("--hold-s", type=float, default=DEFAULT_HOLD_S,
                        help="the error must stay in the band this long before a segment "
                             "ends to count as settled, s (default %(default)g)")
    parser.add_argument("--after-s", type=float, default=None,
                        help="statistics from this long after each segment's start, s, "
                             "instead of from the settling instant (the paper's 'after "
                             "settling' is t = 135 s)")
    parser.add_argument("--title", default=None, help="figure title (default: the log's name "
                                                      "and end reason)")
    return parser


def run_plot(args) -> int:
    """Run ``bellowpair plot``: print the error statistics of a log and write its Fig. 4.

    Parameters
    ----------
    args : argparse.Namespace
        From a parser set up by :func:`add_plot_arguments`.

    Returns
    -------
    int
        0 on success; 2 on bad input (the message, naming the file or option, on stderr).
    """
    import sys

    prog = "bellowpair plot"
    try:
        check("--band-mm", args.band_mm, args.band_mm > 0, "> 0 mm (the settling band)")
        check("--hold-s", args.hold_s, args.hold_s >= 0, ">= 0 s")
        if args.after_s is not None:
            check("--after-s", args.after_s, args.after_s >= 0,
                  ">= 0 s after each segment's start")
        data = read_log(args.log)
        for note in data.notes:
            print(f"{prog}: note: {note}", file=sys.stderr)
        stats = error_statistics(data, band_m=args.band_mm / _M_TO_MM, hold_s=args.hold_s,
                                 after_s=args.after_s)
        out = Path(args.out) if args.out is not None else default_plot_path(args.log)
        print(f"{data.path}: {data.n_rows} rows, "
              f"{data.columns['t'][-1] - data.columns['t'][0]:.3f} s, "
              f"{len(stats.segments)} setpoint segment(s), end reason: "
              f"{data.end_reason or 'none (not closed)'}")
        print(format_statistics(stats))
        plot_fig4(data.control_only(), out, stats=stats, title=args.title)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. the PNG's folder is a file
        print(f"{prog}: cannot write the PNG: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
