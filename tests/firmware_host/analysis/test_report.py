"""firmware_host.report: reading run logs back (torn last line, bad files), setpoint segments,
the settling and error statistics of Section IV-B, the Fig. 4 panels and the plot command.

The logs are written by the real RunLog from a synthetic but physical run: a first-order
approach to x* with a known time constant, plus bounded (uniform) measurement noise, so that
the settling time is bracketed analytically and every statistic is recomputed here
independently (brute force, the ``statistics`` module)."""

import argparse
import csv
import json
import math
import re
import shutil
import signal
import statistics
import struct
import subprocess
import sys
import textwrap
from dataclasses import fields

import numpy as np
import pytest

from bellowpair.firmware_host.analysis.report import (
    DEFAULT_BAND_M, FIG4_DPI, FIG4_SIZE_IN, RunLogData, RunLogError, RunLogMissing,
    RunStatistics, add_plot_arguments, default_plot_path, error_statistics, fig4_series,
    format_statistics, plot_fig4, read_log, run_plot, setpoint_segments)
from bellowpair.firmware_host.runlog import COLUMNS, RAW_COLUMNS, RunLog, sidecar_path
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import ParameterError

DT_S = 1 / 20.84        # the paper's sampling period
TAU_S = 3.0             # time constant of the synthetic closed loop
NOISE_M = 0.03e-3       # uniform position noise in [-NOISE_M, NOISE_M] (std NOISE_M / sqrt 3)
BAND_M = DEFAULT_BAND_M
# Two sums of ~1e3 errors of ~1e-5 m in different orders differ by ~n * eps * 1e-5 m = 2e-18
# m; 1e-15 m bounds the difference between numpy's and the statistics module's results.
SUM_ATOL_M = 1e-15


# ---------------------------------------------------------------------------- the run


def first_order(t, x_star, x0_m, tau_s):
    """Exact samples of tau * xdot = x* - x with x* held from each sample on."""
    clean = np.empty_like(t)
    clean[0] = x0_m
    for k in range(1, t.size):
        decay = math.exp(-(t[k] - t[k - 1]) / tau_s)
        clean[k] = x_star[k] + (clean[k - 1] - x_star[k]) * decay
    return clean


def make_run(schedule, duration_s, rng, *, tau_s=TAU_S, noise_m=NOISE_M, x0_m=0.0):
    t = np.arange(int(duration_s / DT_S) + 1) * DT_S
    x_star = np.array([schedule.at(float(tk)) for tk in t])
    clean = first_order(t, x_star, x0_m, tau_s)
    x = clean + rng.uniform(-noise_m, noise_m, t.size)
    return t, x, x_star, clean


def log_rows(t, x, x_star, rng):
    """Rows of a plausible rig: pressures of some kPa, a 50 g pull, integer stepper steps."""
    n = t.size
    P1 = 20e3 + 4e6 * (x - x[0]) + rng.normal(0, 30, n)
    P2 = 18e3 - 4e6 * (x - x[0]) + rng.normal(0, 30, n)
    F_tilde = -0.05 * 9.81 * (1 - np.exp(-t / 0.5)) + rng.normal(0, 0.01, n)
    F_hat = F_tilde - 0.002 * np.exp(-t / TAU_S)
    target1 = np.rint(1000 + 6e5 * x_star).astype(int)
    target2 = np.rint(1000 - 6e5 * x_star).astype(int)
    steps1 = np.rint(1000 + 6e5 * x).astype(int)
    steps2 = np.rint(1000 - 6e5 * x).astype(int)
    for k in range(n):
        yield {"t": t[k], "x": x[k], "xdot": 0.0 if k == 0 else (x[k] - x[k - 1]) / DT_S,
               "x_star": x_star[k], "P1": P1[k], "P2": P2[k], "F_hat": F_hat[k],
               "F_tilde": F_tilde[k], "U1": 1e-9, "U2": -1e-9,
               "steps1_target": int(target1[k]), "steps2_target": int(target2[k]),
               "steps1": int(steps1[k]), "steps2": int(steps2[k]), "period": DT_S,
               "compute": 2e-4, "p1_raw_dmbar": int(10132 + P1[k] / 10),
               "p2_raw_dmbar": int(10132 + P2[k] / 10), "millis1_ms": int(1000 * t[k]),
               "millis2_ms": int(1000 * t[k]) + 3}


def write_log(path, t, x, x_star, rng, *, close="completed", metadata=None):
    log = RunLog(path, metadata=metadata or {"rig": "synthetic first-order"})
    for row in log_rows(t, x, x_star, rng):
        log.write(row)
    if close:
        log.close(close)
    return log


@pytest.fixture(scope="module")
def _step_run(tmp_path_factory):
    """A 1 mm step held for 40 s, logged once (fsync per row is the slow part)."""
    rng = np.random.default_rng(20261213)
    t, x, x_star, clean = make_run(SetpointSchedule.constant(1e-3), 40.0, rng)
    path = tmp_path_factory.mktemp("step") / "step.csv"
    write_log(path, t, x, x_star, rng)
    return path, t, x, x_star, clean


@pytest.fixture
def step_log(tmp_path, _step_run):
    """The step run's log and sidecar, copied into this test's own folder."""
    src, *run = _step_run
    path = tmp_path / src.name
    shutil.copyfile(src, path)
    shutil.copyfile(sidecar_path(src), sidecar_path(path))
    return (path, *run)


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


# ---------------------------------------------------------------------------- read_log


def test_a_closed_log_reads_back_exactly(tmp_path, rng):
    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 5.0, rng)
    path = tmp_path / "run.csv"
    log = RunLog(path, extra_columns=[("x_raw_m", "m"), "note"],
                 metadata={"gains": {"k_p": 4.0}})
    for k, row in enumerate(log_rows(t, x, x_star, rng)):
        log.write({**row, "x_raw_m": x[k] + 1e-4, "note": f"cycle {k}, ok"})
    log.close("completed")

    data = read_log(path)
    assert isinstance(data, RunLogData)
    assert data.n_rows == t.size and data.names == log.columns
    assert np.array_equal(data["t"], t) and np.array_equal(data["x"], x)  # repr round trip
    assert np.array_equal(data["x_star"], x_star)
    assert data["steps1"].dtype == float and data["millis2_ms"][-1] == int(1000 * t[-1]) + 3
    assert np.array_equal(data["x_raw_m"], x + 1e-4)
    assert data["note"][7] == "cycle 7, ok"  # a text column stays text
    assert data.units["x_raw_m"] == "m" and data.units["P1"].startswith("Pa")
    assert data.metadata == {"gains": {"k_p": 4.0}} and data.end_reason == "completed"
    assert data.sidecar_rows == t.size and data.torn_line is None and data.notes == ()
    with pytest.raises(ValueError):
        data["x"][0] = 1.0  # read-only
    with pytest.raises(ParameterError, match=r"column = 'speed' .*one of t, x, xdot"):
        data["speed"]


def test_a_live_log_reads_and_says_it_has_not_ended(tmp_path, rng):
    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 2.0, rng)
    log = write_log(tmp_path / "live.csv", t, x, x_star, rng, close=None)
    try:
        data = read_log(log.path)  # plotting a run in progress
        assert data.n_rows == t.size and data.end_reason is None
        assert data.notes == ("the sidecar live.json has no end reason: the run was still "
                              "running or was killed",)
    finally:
        log.close("completed")


_KILLED_CHILD = textwrap.dedent("""
    import os, signal, sys
    from bellowpair.firmware_host.runlog import RunLog
    log = RunLog(sys.argv[1])
    for i in range(int(sys.argv[2])):
        row = {c: 0.0 for c in log.columns}
        row.update(t=i * 0.048, x=1e-3 + i * 1e-6, x_star=1e-3)
        log.write(row)
    with open(sys.argv[1], "a") as torn:  # the machine went down in the middle of a row
        torn.write(sys.argv[3])
    os.kill(os.getpid(), signal.SIGKILL)
""")


@pytest.mark.parametrize("rows", [25, 0])
def test_a_torn_last_line_is_left_out_and_reported(tmp_path, rows):
    path = tmp_path / "killed.csv"
    fragment = "1.2,0.0010250000000000001,0.0,0.0"
    child = subprocess.run([sys.executable, "-c", _KILLED_CHILD, str(path), str(rows),
                            fragment], capture_output=True, text=True, cwd=tmp_path,
                           timeout=60)
    assert child.returncode == -signal.SIGKILL, child.stderr
    assert path.read_text().endswith(fragment)
    if rows == 0:
        with pytest.raises(RunLogError, match=r"killed.csv: no data rows \(expected at least "
                                              r"one complete row after the header\); line 2 "
                                              r"is incomplete \(33 characters"):
            read_log(path)
        return
    data = read_log(path)
    assert data.n_rows == rows and data.torn_line == fragment
    assert np.array_equal(data["t"], np.arange(rows) * 0.048)
    assert data["x"][-1] == 1e-3 + (rows - 1) * 1e-6
    assert data.end_reason is None
    assert data.notes[0] == (f"line {rows + 2} is incomplete (33 characters, no line break: "
                             f"the writer stopped mid-row) and was not read; {rows} complete "
                             "rows read")
    assert "no end reason" in data.notes[1]


def _plain_csv(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)


def test_missing_required_columns_are_all_named(tmp_path):
    header = [c for c in COLUMNS if c not in ("x_star", "P2")]
    path = tmp_path / "old.csv"
    _plain_csv(path, header, [[0.0] * len(header)])
    with pytest.raises(RunLogError, match=r"old.csv line 1, column x_star: missing required "
                                          r"column\(s\) x_star, P2 \(the header has t, x, "
                                          r"xdot, P1, F_hat") as err:
        read_log(path)
    assert err.value.column == "x_star" and err.value.value == ["x_star", "P2"]
    # the raw columns are not required: a log of the standard columns alone reads
    _plain_csv(path, COLUMNS, [[0.1] * len(COLUMNS)])
    data = read_log(path)
    assert data.n_rows == 1 and not set(RAW_COLUMNS) & set(data.names)
    assert data.notes == ("no sidecar old.json: standard units assumed, no metadata or end "
                          "reason",)
    assert data.units["x"] == "m" and data.metadata == {} and data.end_reason is None


def test_a_log_without_rows_is_refused(tmp_path):
    RunLog(tmp_path / "empty.csv").close("pump LHS on /dev/ttyACM0: no key line")
    with pytest.raises(RunLogError, match=r"empty.csv: no data rows \(expected at least one "
                                          r"complete row after the header\)$"):
        read_log(tmp_path / "empty.csv")


def test_a_value_that_is_not_a_number_is_named(tmp_path, rng):
    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 1.0, rng)
    path = tmp_path / "edited.csv"
    write_log(path, t, x, x_star, rng)
    lines = path.read_text().split("\n")
    fields_ = lines[3].split(",")
    fields_[COLUMNS.index("x")] = "1.0e-3mm"
    lines[3] = ",".join(fields_)
    path.write_text("\n".join(lines))
    with pytest.raises(RunLogError, match=r"edited.csv line 4, column x: '1.0e-3mm' is not a "
                                          r"number \(expected a decimal number, nan or inf; "
                                          r"the column's unit is m\)") as err:
        read_log(path)
    assert err.value.line == 4 and isinstance(err.value, ParameterError)


def test_a_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(RunLogMissing, match=r"run log .*nowhere.csv: no such file") as err:
        read_log(tmp_path / "nowhere.csv")
    assert isinstance(err.value, FileNotFoundError) and isinstance(err.value, ValueError)


def _sidecar_bad_json(path):
    sidecar_path(path).write_text("{\"columns\": [")


def _sidecar_other_columns(path):
    meta = json.loads(sidecar_path(path).read_text())
    meta["columns"] = meta["columns"][:-1]
    sidecar_path(path).write_text(json.dumps(meta))


@pytest.mark.parametrize("damage, message", [
    (lambda p: p.write_text(""), r"the file is empty \(expected a header line"),
    (lambda p: p.write_text("t,x,x_st"), r"no complete header line \(8 characters, no line "
                                         r"break"),
    (lambda p: p.write_text(p.read_text().replace("\n", "\n1.0,2.0\n", 1)),
     r"line 2: 2 fields, expected 20 \(one per header column\)"),
    (lambda p: p.write_text(p.read_text().replace("\n", "\n\n", 1)), r"line 2: an empty line, "
                                                                    r"expected 20"),
    (lambda p: p.write_text(p.read_text().replace("\n0.", "\n\"0.", 2).replace(
        "\n\"0.", "\n0.", 1)), r"line 3: 1 field, expected 20"),  # a quote swallows the rest
    (lambda p: p.write_text(p.read_text().replace("\n0.", "\n" + "9" * 200_000 + "0.", 2)
                            .replace("\n" + "9" * 200_000, "\n", 1)),
     r"bad.csv line 3: is not a CSV file \(field larger than field limit"),
    (lambda p: p.write_text(p.read_text().replace("xdot", "x", 1)),
     r"line 1: the header repeats the column\(s\) x"),
    (lambda p: p.write_bytes(p.read_bytes().replace(b"x_star", b"x_st\xe4r", 1)),
     r"is not UTF-8 text \(byte \d+"),
    (_sidecar_bad_json, r"bad.json: the sidecar is not valid JSON"),
    (_sidecar_other_columns, r"bad.json: the sidecar lists the columns .* but the CSV's header "
                             r"is .*belongs to another log"),
])
def test_damaged_files_are_refused_by_name(tmp_path, rng, damage, message):
    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 1.0, rng)
    path = tmp_path / "bad.csv"
    write_log(path, t, x, x_star, rng)
    damage(path)
    with pytest.raises(RunLogError, match=message):
        read_log(path)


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


# ---------------------------------------------------------------------------- Fig. 4


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def test_fig4_panels_carry_the_logged_series_in_their_units(step_log, rng):
    path, t, x, x_star, _ = step_log
    data = read_log(path)
    stats = error_statistics(data)
    series = fig4_series(data, stats)
    assert np.array_equal(series.t_s, t) and series.xlabel == "time $t$ [s]"
    assert [p.letter for p in series.panels] == list("abcdef")
    units = [p.ylabel.split("[")[1] for p in series.panels]
    assert units == ["mm]", "N]", "kPa]", "kPa]", "steps]", "steps]"]
    a, b, c, d, e, f = series.panels
    np.testing.assert_allclose(a.lines[0].y, x * 1e3, rtol=1e-15)
    np.testing.assert_allclose(a.lines[1].y, x_star * 1e3, rtol=1e-15)
    assert [ln.role for ln in a.lines] == ["measured", "target"]
    assert np.array_equal(b.lines[0].y, data["F_tilde"]) and "estimate" in b.lines[0].label
    assert np.array_equal(b.lines[1].y, data["F_hat"])
    np.testing.assert_allclose(c.lines[0].y, data["P1"] / 1000, rtol=1e-15)
    np.testing.assert_allclose(d.lines[0].y, data["P2"] / 1000, rtol=1e-15)
    # cross-check against the raw frames: 0.1 mbar absolute, truncated (0.01 kPa steps)
    raw_kPa = (data["p1_raw_dmbar"] - 10132) / 100
    assert np.all((c.lines[0].y - raw_kPa >= 0) & (c.lines[0].y - raw_kPa < 0.01))
    assert np.array_equal(e.lines[0].y, data["steps1"])
    assert np.array_equal(e.lines[1].y, data["steps1_target"])
    assert np.array_equal(f.lines[1].y, data["steps2_target"])
    assert series.band_mm == pytest.approx(0.05, rel=1e-15)
    assert series.settled_at_s == (stats.segments[0].settled_at_s,)
    bare = fig4_series(data)
    assert bare.band_mm is None and bare.settled_at_s == ()


def test_plot_fig4_writes_a_png_of_the_expected_size(step_log, tmp_path):
    data = read_log(step_log[0])
    out = plot_fig4(data, tmp_path / "figs" / "fig4.png", stats=error_statistics(data),
                    title="1 mm step, 50 g")
    assert out == tmp_path / "figs" / "fig4.png"
    assert _png_size(out) == (round(FIG4_SIZE_IN[0] * FIG4_DPI),
                              round(FIG4_SIZE_IN[1] * FIG4_DPI)) == (1000, 900)
    assert out.stat().st_size > 20_000  # six panels of curves, not a blank canvas
    with pytest.raises(ParameterError, match=r"plot output path = '.*fig4.pdf' .*ending in "
                                             r"\.png"):
        plot_fig4(data, tmp_path / "fig4.pdf")


# ---------------------------------------------------------------------------- CLI glue


def _args(*argv):
    return add_plot_arguments(argparse.ArgumentParser(prog="bellowpair plot")).parse_args(
        [str(a) for a in argv])


def test_run_plot_prints_the_statistics_and_writes_the_png(step_log, capsys):
    path = step_log[0]
    args = _args(path)
    assert (args.band_mm, args.hold_s, args.after_s, args.out) == (0.05, 1.0, None, None)
    assert run_plot(args) == 0
    out = capsys.readouterr()
    png = default_plot_path(path)
    assert png == path.with_name("step_fig4.png") and _png_size(png) == (1000, 900)
    assert out.err == ""
    lines = out.out.splitlines()
    t = step_log[1]
    assert lines[0] == (f"{path}: {t.size} rows, {t[-1] - t[0]:.3f} s, 1 setpoint "
                        "segment(s), end reason: completed")
    assert lines[1].startswith("error e = x - x* in mm")
    assert lines[-1] == f"wrote {png}"
    # the paper's fixed-instant rule, another band, an explicit output
    assert run_plot(_args(path, "--after-s", 20, "--band-mm", 0.1, "--out",
                          path.parent / "p.png")) == 0
    out = capsys.readouterr().out
    assert "|e| <= 0.1000 mm" in out and "statistics from 20 s after each segment's start" \
        in out
    assert _png_size(path.parent / "p.png") == (1000, 900)


def test_run_plot_notes_a_torn_log(tmp_path, rng, capsys):
    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 3.0, rng)
    path = tmp_path / "torn.csv"
    write_log(path, t, x, x_star, rng, close=None)
    with open(path, "a") as f:
        f.write("3.1,0.00099")
    assert run_plot(_args(path)) == 0
    err = capsys.readouterr().err
    assert f"bellowpair plot: note: line {t.size + 2} is incomplete (11 characters" in err
    assert default_plot_path(path).is_file()


@pytest.mark.parametrize("argv, message", [
    (["{missing}"], r"^bellowpair plot: run log .*missing.csv: no such file"),
    (["{log}", "--band-mm", "0"], r"^bellowpair plot: --band-mm = 0.0 is not allowed: "
                                  r"expected > 0 mm"),
    (["{log}", "--band-mm", "nan"], r"^bellowpair plot: --band-mm = nan"),
    (["{log}", "--hold-s", "-1"], r"^bellowpair plot: --hold-s = -1.0"),
    (["{log}", "--after-s", "-2"], r"^bellowpair plot: --after-s = -2.0"),
    (["{log}", "--out", "{log}/x.png"], r"^bellowpair plot: cannot write the PNG: "),
    (["{log}", "--out", "fig.svg"], r"^bellowpair plot: plot output path = 'fig.svg'"),
])
def test_run_plot_bad_input_exits_2_with_a_message(step_log, capsys, argv, message):
    path = step_log[0]
    argv = [a.format(log=path, missing=path.parent / "missing.csv") for a in argv]
    assert run_plot(_args(*argv)) == 2
    out = capsys.readouterr()
    assert re.search(message, out.err), out.err
    assert not default_plot_path(path).exists()
