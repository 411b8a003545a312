"""Setpoint segments and the error statistics of Section IV-B: split a run log where the
setpoint changes, and compute settling and the error after settling per segment and pooled.
(The log is read by :func:`~bellowpair.firmware_host.runlog.read_log`; the paper's Fig. 4
panels are drawn by :mod:`.fig4`.)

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

Everything is SI inside (m, s); :func:`format_statistics` converts to mm and says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bellowpair.firmware_host.runlog import RunLogData, RunLogError
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

__all__ = ["Segment", "setpoint_segments", "SegmentStatistics", "RunStatistics",
           "error_statistics", "error_moments", "format_statistics", "DEFAULT_BAND_M",
           "DEFAULT_HOLD_S"]

#: Default settling band on ``|x - x*|`` [m] (0.05 mm; see the module docstring).
DEFAULT_BAND_M = 0.05e-3
#: Default time the error must stay inside the band before a segment ends [s].
DEFAULT_HOLD_S = 1.0

_M_TO_MM = 1e3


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


def error_moments(e: np.ndarray) -> tuple:
    """``(max |e|, mean e, std e)`` of an error array [m] (the standard deviation normalised
    by ``N``), as floats; ``(None, None, None)`` for an empty one."""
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
        A log read by :func:`~bellowpair.firmware_host.runlog.read_log` (its ``t``, ``x``,
        ``x_star``), or the times [s].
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
    band_m = real("band_m", band_m, lambda v: v > 0, "> 0 m (the settling band on |x - x*|)")
    hold_s = real("hold_s", hold_s, lambda v: v >= 0, ">= 0 s")
    if after_s is not None:
        after_s = real("after_s", after_s, lambda v: v >= 0,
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
        mx, mean, std = error_moments(window)
        per_segment.append(SegmentStatistics(
            segment=seg, n_samples=seg.n_samples, settled=bool(settled),
            settling_time_s=float(ts[k_in] - ts[0]) if settled else None,
            settled_at_s=float(ts[k_in]) if settled else None,
            window_start_s=float(ts[k_win]) if k_win < es.size else None,
            n_after=int(window.size), max_abs_error_m=mx, mean_error_m=mean,
            std_error_m=std, final_error_m=float(es[-1])))
    pooled = np.concatenate(windows)
    mx, mean, std = error_moments(pooled)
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
