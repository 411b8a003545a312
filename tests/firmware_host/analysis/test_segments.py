"""firmware_host.analysis.segments: setpoint segments and the settling and error statistics
of Section IV-B, on logs of a synthetic first-order run (``runlog_helpers``) whose every
statistic is recomputed here independently (brute force, the ``statistics`` module)."""

import math
import statistics
from dataclasses import fields

import numpy as np
import pytest

from bellowpair.firmware_host.analysis.segments import (DEFAULT_BAND_M, RunStatistics,
                                                        error_statistics, format_statistics,
                                                        setpoint_segments)
from bellowpair.firmware_host.runlog import RunLog, RunLogError, read_log
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import ParameterError
from runlog_helpers import (DT_S, NOISE_M, TAU_S, _step_run, first_order, log_rows,  # noqa: F401
                            make_run, step_log, write_log)

BAND_M = DEFAULT_BAND_M
# Two sums of ~1e3 errors of ~1e-5 m in different orders differ by ~n * eps * 1e-5 m = 2e-18
# m; 1e-15 m bounds the difference between numpy's and the statistics module's results.
SUM_ATOL_M = 1e-15


# ---------------------------------------------------------------------------- independent


def brute_settling(t, e, band_m, hold_s):
    """The first index from which every |e| is inside the band, if that lasts >= hold_s."""
    for j in range(len(e)):
        if all(abs(v) <= band_m for v in e[j:]):
            return j if t[-1] - t[j] >= hold_s else None
    return None


def noise_bracket(clean_error, band_m, noise_m):
    """Where noise within +-noise_m lets the settling index fall, from the deterministic
    error alone: after the last sample surely outside (|d| > band + noise), no later than
    the first sample from which every |d| <= band - noise."""
    d = np.abs(clean_error)
    surely_out = np.flatnonzero(d > band_m + noise_m)
    maybe_out = np.flatnonzero(d > band_m - noise_m)
    lo = int(surely_out[-1]) + 1 if surely_out.size else 0
    hi = int(maybe_out[-1]) + 1 if maybe_out.size else 0
    return lo, hi


def independent_moments(e):
    e = [float(v) for v in e]
    return max(abs(v) for v in e), statistics.fmean(e), statistics.pstdev(e)


def assert_no_nan(obj):
    for f in fields(obj):
        v = getattr(obj, f.name)
        assert not (isinstance(v, float) and math.isnan(v)), (f.name, v)


# ---------------------------------------------------------------------------- segments


def test_segments_of_a_schedule_on_both_sides_of_the_start():
    schedule = SetpointSchedule.parse("0:0.001,30:-0.001,60:0")
    t = np.arange(int(90 / DT_S) + 1) * DT_S
    segs = setpoint_segments(t, [schedule.at(float(v)) for v in t])
    k30, k60 = int(np.argmax(t >= 30)), int(np.argmax(t >= 60))
    assert [(s.first, s.stop) for s in segs] == [(0, k30), (k30, k60), (k60, t.size)]
    assert [s.x_star_m for s in segs] == [0.001, -0.001, 0.0]
    assert [s.start_s for s in segs] == [0.0, t[k30], t[k60]]
    assert [s.end_s for s in segs] == [t[k30 - 1], t[k60 - 1], t[-1]]
    assert t[k30 - 1] < 30 <= t[k30] and not any(s.is_ramp for s in segs)
    assert [s.ramp_end_s for s in segs] == [s.start_s for s in segs]


def test_a_ramp_is_one_segment_timed_from_where_it_starts():
    schedule = SetpointSchedule.parse("0:0.001,30:-0.001,60:0", ramp_s=2.0)
    t = np.arange(int(90 / DT_S) + 1) * DT_S
    assert not np.any(np.isin(t, [30.0, 32.0, 60.0, 62.0]))  # no sample on a ramp's ends
    segs = setpoint_segments(t, [schedule.at(float(v)) for v in t])
    assert len(segs) == 3 and [s.is_ramp for s in segs] == [False, True, True]
    assert segs[1].start_s == t[t > 30][0] and segs[1].ramp_end_s == t[t > 32][0]
    assert segs[2].start_s == t[t > 60][0] and segs[2].ramp_end_s == t[t > 62][0]
    assert [s.x_star_m for s in segs] == [0.001, -0.001, 0.0]


@pytest.mark.parametrize("x_star, expected", [
    ([2, 2, 2, 2], [(0, 4, 0, 2)]),
    ([0, 0, 1, 1, 1, 2, 3, 4, 4, 4], [(0, 2, 0, 0), (2, 5, 2, 1), (5, 10, 7, 4)]),
    ([0, 1, 2, 2, 5], [(0, 4, 2, 2), (4, 5, 4, 5)]),    # starts inside a ramp; a step at the end
    ([0, 1, 2, 3], [(0, 4, 3, 3)]),                     # still moving when the log ends
    ([7], [(0, 1, 0, 7)]),
])
def test_segment_boundaries(x_star, expected):
    t = 0.5 * np.arange(len(x_star)) + 10.0
    segs = setpoint_segments(t, np.array(x_star, dtype=float) * 1e-3)
    assert [(s.first, s.stop, (s.ramp_end_s - 10.0) / 0.5, s.x_star_m * 1e3)
            for s in segs] == expected
    assert [s.index for s in segs] == list(range(len(expected)))


@pytest.mark.parametrize("t, x_star, message", [
    ([0, 1, 1], [0, 0, 0], r"t\[2\] = 1.0 is not allowed: expected a time after t\[1\] = 1.0 s"),
    ([0, 1, 2], [0, math.nan, 0], r"x_star\[1\] = nan .*a finite number \(1 non-finite"),
    ([0, 1, 2], [0, 0], r"x_star length = 2 .*3, the length of t"),
    ([], [], r"t shape = \(0,\) .*\(n,\) with n >= 1"),
    ([[0, 1]], [[0, 1]], r"t shape = \(1, 2\)"),
    ([0, math.inf], [0, 0], r"t\[1\] = inf"),
])
def test_bad_segment_input(t, x_star, message):
    with pytest.raises(ParameterError, match=message):
        setpoint_segments(t, x_star)


# ---------------------------------------------------------------------------- statistics


def test_a_first_order_step_settles_where_its_time_constant_says(step_log):
    path, t, x, x_star, clean = step_log
    stats = error_statistics(read_log(path))
    assert isinstance(stats, RunStatistics) and len(stats.segments) == 1
    s = stats.segments[0]
    e = x - x_star
    j = brute_settling(t, e, BAND_M, 1.0)
    assert s.settled and stats.settled and s.settling_time_s == t[j] - t[0]
    assert s.settled_at_s == t[j] == s.window_start_s and s.n_after == t.size - j
    # analytically: the error 1 mm * exp(-t / tau), plus noise within +-NOISE_M, leaves the
    # band for good after it falls below BAND_M + NOISE_M and before it falls below
    # BAND_M - NOISE_M (plus the one sample it takes to see it)
    lo = TAU_S * math.log(1e-3 / (BAND_M + NOISE_M))
    hi = TAU_S * math.log(1e-3 / (BAND_M - NOISE_M)) + DT_S
    assert lo <= s.settling_time_s <= hi, (lo, s.settling_time_s, hi)
    j_lo, j_hi = noise_bracket(clean - x_star, BAND_M, NOISE_M)
    assert j_lo <= j <= j_hi
    mx, mean, std = independent_moments(e[j:])
    assert s.max_abs_error_m == mx
    assert s.mean_error_m == pytest.approx(mean, rel=0, abs=SUM_ATOL_M)
    assert s.std_error_m == pytest.approx(std, rel=0, abs=SUM_ATOL_M)
    assert s.final_error_m == e[-1] and s.n_samples == stats.n_samples == t.size
    assert (stats.max_abs_error_m, stats.mean_error_m, stats.std_error_m, stats.n_after) == \
        (s.max_abs_error_m, s.mean_error_m, s.std_error_m, s.n_after)
    assert stats.settling_time_s == s.settling_time_s
    assert s.max_abs_error_m <= BAND_M


def test_segments_on_both_sides_each_settle_and_pool(tmp_path, rng):
    schedule = SetpointSchedule.parse("0:0.001,30:-0.001,60:0", ramp_s=2.0)
    t, x, x_star, clean = make_run(schedule, 90.0, rng)
    path = tmp_path / "fig6.csv"
    write_log(path, t, x, x_star, rng)
    stats = error_statistics(read_log(path), hold_s=2.0)
    assert len(stats.segments) == 3
    e = x - x_star
    pooled = []
    for s in stats.segments:
        seg = s.segment
        j = brute_settling(t[seg.first:seg.stop], e[seg.first:seg.stop], BAND_M, 2.0)
        assert j is not None and s.settled
        j_lo, j_hi = noise_bracket((clean - x_star)[seg.first:seg.stop], BAND_M, NOISE_M)
        assert j_lo <= j <= j_hi
        assert s.settled_at_s == t[seg.first + j]
        assert s.settling_time_s == t[seg.first + j] - seg.start_s
        window = e[seg.first + j:seg.stop]
        pooled.extend(window)
        mx, mean, std = independent_moments(window)
        assert (s.n_after, s.max_abs_error_m) == (len(window), mx)
        assert s.mean_error_m == pytest.approx(mean, rel=0, abs=SUM_ATOL_M)
        assert s.std_error_m == pytest.approx(std, rel=0, abs=SUM_ATOL_M)
    times = [s.settling_time_s for s in stats.segments]
    assert stats.settled and stats.settling_time_s == max(times)
    mx, mean, std = independent_moments(pooled)
    assert stats.n_after == len(pooled) and stats.max_abs_error_m == mx
    assert stats.mean_error_m == pytest.approx(mean, rel=0, abs=SUM_ATOL_M)
    assert stats.std_error_m == pytest.approx(std, rel=0, abs=SUM_ATOL_M)


def test_the_paper_s_fixed_instant_window_recovers_the_noise(tmp_path, rng):
    """``after_s`` (the paper's "after settling, t = 135 s"), here 10 time constants: what
    is left is the noise, so the mean and std are the noise's within their sampling
    error."""
    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 60.0, rng)
    stats = error_statistics(t, x, x_star, after_s=30.0)
    s = stats.segments[0]
    k = int(np.flatnonzero(t - t[0] >= 30.0)[0])
    e = x - x_star
    mx, mean, std = independent_moments(e[k:])
    assert s.window_start_s == t[k] and s.n_after == t.size - k
    assert s.max_abs_error_m == mx
    assert s.mean_error_m == pytest.approx(mean, rel=0, abs=SUM_ATOL_M)
    assert s.std_error_m == pytest.approx(std, rel=0, abs=SUM_ATOL_M)
    n = s.n_after
    sigma = NOISE_M / math.sqrt(3)
    # standard errors of the mean and of the std of n uniform samples (kurtosis 9/5)
    assert abs(s.mean_error_m) < 5 * sigma / math.sqrt(n)
    assert abs(s.std_error_m - sigma) < 5 * sigma * math.sqrt((9 / 5 - 1) / (4 * n))
    assert s.max_abs_error_m <= NOISE_M + 1e-3 * math.exp(-30.0 / TAU_S)
    # the band rule still reports when it settled, which is earlier than 30 s here
    assert s.settled and s.settling_time_s < 30.0
    # a window that starts after the segment ends is empty, not NaN
    late = error_statistics(t, x, x_star, after_s=100.0)
    assert late.segments[0].n_after == 0 and late.max_abs_error_m is None
    assert late.segments[0].window_start_s is None and late.settled


@pytest.mark.parametrize("case", ["still approaching", "limit cycle"])
def test_a_run_that_never_settles(tmp_path, rng, case):
    t = np.arange(int(20 / DT_S) + 1) * DT_S
    x_star = np.full(t.size, 1e-3)
    if case == "still approaching":
        x = first_order(t, x_star, 0.0, tau_s=30.0)  # far too slow for 20 s
    else:  # five periods, ending at a peak of the error
        x = x_star + 0.2e-3 * np.cos(2 * np.pi * t / (t[-1] / 5))
    path = tmp_path / "never.csv"
    write_log(path, t, x, x_star, rng, close="SIGTERM")
    stats = error_statistics(read_log(path))
    s = stats.segments[0]
    assert not s.settled and not stats.settled
    assert s.settling_time_s is None and s.settled_at_s is None and s.window_start_s is None
    assert s.n_after == 0 and s.max_abs_error_m is s.mean_error_m is s.std_error_m is None
    assert stats.settling_time_s is None and stats.n_after == 0
    assert s.final_error_m == x[-1] - x_star[-1]
    for obj in (s, stats):
        assert_no_nan(obj)
    table = format_statistics(stats)
    row = table.splitlines()[2].split()
    assert row[4:8] == ["no", "-", "0", "-"]


def test_a_brief_pass_through_the_band_at_the_end_is_not_settling():
    """A limit cycle whose log ends 0.1 s after a zero crossing: inside the band for
    ~0.2 s, less than the default hold of 1 s; with no hold required it counts."""
    period_s = 4.0
    t = np.arange(int((5 * period_s + 0.1) / DT_S) + 1) * DT_S
    x_star = np.full(t.size, 1e-3)
    x = x_star + 0.2e-3 * np.sin(2 * np.pi * t / period_s)
    e = x - x_star
    assert abs(e[-1]) <= BAND_M and not error_statistics(t, x, x_star).settled
    j = brute_settling(t, e, BAND_M, 0.0)
    assert 0 < t[-1] - t[j] < 1.0
    s = error_statistics(t, x, x_star, hold_s=0.0).segments[0]
    assert s.settled and s.settled_at_s == t[j] and s.n_after == t.size - j


@pytest.mark.parametrize("kwargs, message", [
    ({"band_m": 0.0}, r"band_m = 0.0 is not allowed: expected > 0 m \(the settling band"),
    ({"band_m": math.nan}, r"band_m = nan"),
    ({"band_m": True}, r"band_m = True"),
    ({"hold_s": -1.0}, r"hold_s = -1.0 .*>= 0 s"),
    ({"after_s": -5.0}, r"after_s = -5.0 .*>= 0 s after each segment's start"),
])
def test_bad_statistics_parameters(kwargs, message):
    t = np.arange(10) * DT_S
    with pytest.raises(ParameterError, match=message):
        error_statistics(t, np.zeros(10), np.zeros(10), **kwargs)


def test_statistics_refuse_what_they_cannot_use(tmp_path, rng, step_log):
    t = np.arange(10) * DT_S
    with pytest.raises(ParameterError, match=r"x\[3\] = nan .*a finite number"):
        error_statistics(t, np.where(np.arange(10) == 3, np.nan, 0.0), np.zeros(10))
    with pytest.raises(ParameterError, match=r"arguments = 't only' .*a RunLogData, or t, x "
                                             r"and x_star"):
        error_statistics(t)
    data = read_log(step_log[0])
    with pytest.raises(ParameterError, match=r"x/x_star .*None when a RunLogData is given"):
        error_statistics(data, np.zeros(3), np.zeros(3))
    # a log whose position dropped out names the line
    t2, x2, xs2, _ = make_run(SetpointSchedule.constant(1e-3), 1.0, rng)
    with RunLog(tmp_path / "lost.csv") as log:
        for k, row in enumerate(log_rows(t2, x2, xs2, rng)):
            log.write({**row, "x": math.nan} if k == 5 else row)  # the tracker lost the plate
    with pytest.raises(RunLogError, match=r"lost.csv line 7, column x: x = nan is not finite "
                                          r"\(1 non-finite value\(s\) in x"):
        error_statistics(read_log(tmp_path / "lost.csv"))


def test_the_table_is_in_mm_and_s(step_log):
    path, t, x, x_star, _ = step_log
    stats = error_statistics(read_log(path))
    s = stats.segments[0]
    lines = format_statistics(stats).splitlines()
    assert lines[0].startswith("error e = x - x* in mm (mean signed, std normalised by N), "
                               "times in s; settled: |e| <= 0.0500 mm")
    for head in ("start [s]", "x* [mm]", "settling time [s]", "max |e| [mm]", "mean e [mm]",
                 "std e [mm]"):
        assert head in lines[1]
    cells = lines[2].split()
    assert cells[0] == "1" and cells[3] == "1.0000" and cells[4] == "yes"
    assert float(cells[5]) == pytest.approx(s.settling_time_s, abs=5e-4)
    assert int(cells[6]) == s.n_after
    assert float(cells[7]) == pytest.approx(s.max_abs_error_m * 1e3, abs=5e-5)
    assert float(cells[8]) == pytest.approx(s.mean_error_m * 1e3, abs=5e-5)
    assert float(cells[9]) == pytest.approx(s.std_error_m * 1e3, abs=5e-5)
    assert lines[3].split()[0] == "all" and len(lines) == 4
    with pytest.raises(ParameterError, match=r"stats = 'dict' .*a RunStatistics"):
        format_statistics({})
