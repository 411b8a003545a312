"""firmware_host.runlog: the crash-safe CSV log and its JSON sidecar, including a writer
killed with SIGKILL mid-run; and reading logs back (torn last line, bad files)."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from bellowpair.firmware_host.runlog import (COLUMNS, RAW_COLUMNS, UNITS, RunLog, RunLogData,
                                             RunLogError, RunLogMissing, read_log,
                                             sidecar_path)
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import ParameterError
from runlog_helpers import log_rows, make_run, write_log

REQUIRED = ("t, x, xdot, x_star, P1, P2, F_hat, F_tilde, U1, U2, steps1_target, "
            "steps2_target, steps1, steps2, period, compute").split(", ")


def _row(i, columns):
    row = {c: float(i) * 0.1 + 1e-17 for c in columns}
    for c in ("steps1_target", "steps2_target", "steps1", "steps2", "p1_raw_dmbar",
              "p2_raw_dmbar", "millis1_ms", "millis2_ms"):
        row[c] = 1000 + i
    return row


def test_columns_are_the_issue_s_plus_raw_ones_with_units():
    assert list(COLUMNS) == REQUIRED
    assert RAW_COLUMNS == ("p1_raw_dmbar", "p2_raw_dmbar", "millis1_ms", "millis2_ms")
    assert UNITS["t"] == "s" and UNITS["U1"] == "m^3/s" and UNITS["P1"].startswith("Pa")
    assert set(UNITS) == set(COLUMNS + RAW_COLUMNS)


def test_header_rows_and_repr_precision(tmp_path):
    path = tmp_path / "run" / "log.csv"  # the folder is created
    with RunLog(path, extra_columns=[("x_raw_m", "m"), "note"]) as log:
        cols = log.columns
        assert cols == COLUMNS + RAW_COLUMNS + ("x_raw_m", "note")
        row = _row(0, cols)
        row.update(t=0.1 + 0.2, x=-1.2345678901234567e-5, xdot=np.float64(1 / 3),
                   F_hat=float("nan"), note="start, then settle")
        log.write(row)
        log.write({**_row(1, cols), "note": ""})
        assert log.rows == 2
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(cols)
    back = list(csv.DictReader(path.open()))
    assert len(back) == 2
    assert float(back[0]["t"]) == 0.1 + 0.2  # exactly: repr round-trips
    assert float(back[0]["x"]) == -1.2345678901234567e-5
    assert float(back[0]["xdot"]) == 1 / 3
    assert math.isnan(float(back[0]["F_hat"]))
    assert back[0]["steps1"] == "1000" and back[0]["note"] == "start, then settle"
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["end_reason"] == "completed" and meta["rows"] == 2
    assert meta["units"]["x_raw_m"] == "m" and meta["columns"] == list(cols)


def test_write_validates_the_columns(tmp_path):
    log = RunLog(tmp_path / "log.csv")
    row = _row(0, log.columns)
    bad = dict(row)
    del bad["xdot"], bad["millis2_ms"]
    bad["speed"] = 1.0
    with pytest.raises(ParameterError, match=r"run log row columns = .*exactly the log's "
                                             r"columns \(missing xdot, millis2_ms; unknown "
                                             r"speed\)"):
        log.write(bad)
    log.write(row)
    log.close("completed")
    assert len((tmp_path / "log.csv").read_text().splitlines()) == 2  # header + one row


def test_a_value_that_is_not_a_number_is_refused(tmp_path):
    log = RunLog(tmp_path / "log.csv")
    row = _row(0, log.columns)
    with pytest.raises(ParameterError, match=r"run log column x = \[1.0\] .*a number"):
        log.write({**row, "x": [1.0]})
    with pytest.raises(ParameterError, match=r"run log column x = 'a\\nb' .*line breaks"):
        log.write({**row, "x": "a\nb"})
    log.close("done")
    assert log.rows == 0


def test_close_writes_only_the_sidecar(tmp_path):
    path = tmp_path / "log.csv"
    log = RunLog(path, metadata={"rig": "example", "gains": {"k_p": 4.0}})
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["end_reason"] is None and meta["rows"] is None  # written at open
    assert meta["metadata"] == {"rig": "example", "gains": {"k_p": 4.0}}
    log.write(_row(0, log.columns))
    before = path.read_bytes()
    log.close("pump LHS on /dev/ttyACM0: no step reply within 0.5 s",
              metadata={"max_error_m": 1e-5})
    assert path.read_bytes() == before  # nothing appended
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["end_reason"] == "pump LHS on /dev/ttyACM0: no step reply within 0.5 s"
    assert meta["rows"] == 1 and meta["ended"] is not None and meta["started"] is not None
    assert meta["metadata"]["max_error_m"] == 1e-5 and meta["metadata"]["rig"] == "example"
    log.close("again")  # no-op: the first reason stands
    assert json.loads(sidecar_path(path).read_text())["end_reason"].startswith("pump LHS")
    with pytest.raises(ValueError, match=r"is closed \(pump LHS"):
        log.write(_row(1, log.columns))
    assert not list(tmp_path.glob("*.tmp"))


def test_context_manager_records_an_exception(tmp_path):
    path = tmp_path / "log.csv"
    with pytest.raises(KeyboardInterrupt):
        with RunLog(path) as log:
            log.write(_row(0, log.columns))
            raise KeyboardInterrupt
    assert json.loads(sidecar_path(path).read_text())["end_reason"] == "KeyboardInterrupt: "
    with pytest.raises(RuntimeError):
        with RunLog(tmp_path / "b.csv"):
            raise RuntimeError("pressure 3600 mbar above the limit")
    meta = json.loads((tmp_path / "b.json").read_text())
    assert meta["end_reason"] == "RuntimeError: pressure 3600 mbar above the limit"


def test_an_existing_log_is_not_overwritten_by_accident(tmp_path):
    path = tmp_path / "log.csv"
    path.write_text("an earlier run\n")
    with pytest.raises(FileExistsError):
        RunLog(path)
    assert path.read_text() == "an earlier run\n"
    RunLog(path, overwrite=True).close("completed")
    assert path.read_text().startswith("t,x,")


@pytest.mark.parametrize("extra, message", [
    (["x"], r"extra column name = 'x' .*not already a column"),
    (["2x"], r"extra column name = '2x' .*identifier"),
    (["a,b"], r"extra column name = 'a,b'"),
    ("abc", r"extra_columns = 'abc' .*not one string"),
])
def test_bad_extra_columns(tmp_path, extra, message):
    with pytest.raises(ParameterError, match=message):
        RunLog(tmp_path / "log.csv", extra_columns=extra)


_CHILD = textwrap.dedent("""
    import sys, time
    from bellowpair.firmware_host.runlog import RunLog
    log = RunLog(sys.argv[1], extra_columns=["note"], metadata={"child": True})
    i = 0
    while True:
        row = {c: i * 1e-3 + 1 / 3 for c in log.columns}
        row["note"] = f"row {i}"
        log.write(row)
        i += 1
        print(f"wrote {i}", flush=True)
        time.sleep(0.001)
""")


def test_log_survives_sigkill_mid_run(tmp_path):
    path = tmp_path / "killed.csv"
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(path)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=tmp_path)  # cwd: import the installed package
    reported = 0
    try:
        deadline = time.monotonic() + 60
        while reported < 150:
            line = child.stdout.readline()
            assert line, f"the child stopped early: {child.stderr.read()}"
            assert line == f"wrote {reported + 1}\n"
            reported += 1
            assert time.monotonic() < deadline
        assert child.poll() is None  # mid-run
        os.kill(child.pid, signal.SIGKILL)
        # what the child printed before it died is still in the pipe
        for line in child.stdout:
            assert line == f"wrote {reported + 1}\n"
            reported += 1
        assert child.wait(10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
        child.stderr.close()

    data = path.read_text()
    lines = data.split("\n")
    assert lines[-1] == ""  # the file ends with a newline: no partial line at all
    lines = lines[:-1]
    header = lines[0].split(",")
    assert header == list(COLUMNS + RAW_COLUMNS) + ["note"]
    rows = list(csv.reader(lines[1:]))
    for i, row in enumerate(rows):
        assert len(row) == len(header), (i, row)
        assert row[-1] == f"row {i}"
        assert all(float(v) == i * 1e-3 + 1 / 3 for v in row[:-1])  # every complete line parses
    # every row the child reported is there; at most one more was written before the kill
    # landed between its write and its report
    assert reported <= len(rows) <= reported + 1, (reported, len(rows))
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["end_reason"] is None and meta["metadata"] == {"child": True}  # never closed


def test_a_writer_makes_a_standard_columns_unit_precise(tmp_path):
    log = RunLog(tmp_path / "run.csv", units={"P1": "Pa (relative to the start)"})
    log.close("completed")
    units = json.loads(sidecar_path(tmp_path / "run.csv").read_text())["units"]
    assert units["P1"] == "Pa (relative to the start)" and units["P2"] == "Pa (relative)"
    with pytest.raises(ParameterError, match=r"units = \{'bogus': 'm'\} is not allowed: "
                                             r"expected a unit string for one of the standard"):
        RunLog(tmp_path / "other.csv", units={"bogus": "m"})
    assert not (tmp_path / "other.csv").exists()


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


# ---------------------------------------------------------------------- N pumps

THREE = ("t x xdot x_star P1 P2 P3 F_hat F_tilde U1 U2 U3 steps1_target steps2_target "
         "steps3_target steps1 steps2 steps3 period compute p1_raw_dmbar p2_raw_dmbar "
         "p3_raw_dmbar millis1_ms millis2_ms millis3_ms").split()


def test_the_pairs_header_is_unchanged_byte_for_byte(tmp_path):
    from bellowpair.firmware_host.runlog import raw_columns, standard_columns, standard_units

    path = tmp_path / "pair.csv"
    RunLog(path).close("completed")
    assert path.read_bytes() == (
        b"t,x,xdot,x_star,P1,P2,F_hat,F_tilde,U1,U2,steps1_target,steps2_target,steps1,"
        b"steps2,period,compute,p1_raw_dmbar,p2_raw_dmbar,millis1_ms,millis2_ms\n")
    assert standard_columns(2) == COLUMNS and raw_columns(2) == RAW_COLUMNS
    assert standard_units(2) == UNITS
    assert json.loads(sidecar_path(path).read_text())["n_actuators"] == 2


def test_a_log_of_three_pumps_has_every_per_pump_column_and_reads_back(tmp_path):
    from bellowpair.firmware_host.runlog import standard_units

    path = tmp_path / "three.csv"
    log = RunLog(path, [("phase", "")], n_actuators=3, units={"P3": "Pa (relative to x)"})
    assert list(log.columns) == THREE + ["phase"]
    rows = []
    for i in range(4):
        row = {c: 1e-3 * i + j * 1e-6 for j, c in enumerate(THREE)}
        for c in THREE:
            if c.startswith(("steps", "p", "millis")) and c not in ("period",):
                row[c] = 100 * i + len(c)
        row["phase"] = "control"
        log.write(row)
        rows.append(row)
    log.close("completed")
    data = read_log(path)
    assert data.n_actuators == 3 and list(data.names) == THREE + ["phase"]
    for c in THREE:
        assert list(data[c]) == [r[c] for r in rows], c
    assert data.units["P3"] == "Pa (relative to x)"
    assert data.units["steps3"] == "steps" == standard_units(3)["steps3_target"]
    assert data.units["p3_raw_dmbar"] == "0.1 mbar (absolute, as sent by pump 3)"
    # A log of three pumps without P3 is missing it (U3 says there are three).
    header = [c for c in THREE if c != "P3"]
    _plain_csv(tmp_path / "no_p3.csv", header, [[0.5] * len(header)])
    with pytest.raises(RunLogError, match=r"missing required column\(s\) P3 "):
        read_log(tmp_path / "no_p3.csv")
    with pytest.raises(ParameterError, match=r"run log n_actuators = 0 .*>= 1"):
        RunLog(tmp_path / "none.csv", n_actuators=0)


def test_a_log_of_one_pump(tmp_path):
    path = tmp_path / "one.csv"
    log = RunLog(path, n_actuators=1)
    assert log.columns == ("t", "x", "xdot", "x_star", "P1", "F_hat", "F_tilde", "U1",
                           "steps1_target", "steps1", "period", "compute", "p1_raw_dmbar",
                           "millis1_ms")
    log.write({c: 1 for c in log.columns})
    log.close("completed")
    data = read_log(path)
    assert data.n_actuators == 1 and data.n_rows == 1 and "P2" not in data


# ------------------------------------------------------------------ the writer thread

_THREAD_CHILD = textwrap.dedent("""
    import sys, time
    from bellowpair.firmware_host.runlog import RunLog
    log = RunLog(sys.argv[1], extra_columns=["note"], fsync_interval_s=0.05)
    i = 0
    while True:
        row = {c: i * 1e-3 + 1 / 3 for c in log.columns}
        row["note"] = f"row {i}"
        log.write(row)
        i += 1
        print(f"accepted {i} written {log.rows_written}", flush=True)
        time.sleep(0.001)
""")


@pytest.mark.subprocess
def test_the_writer_threads_log_survives_sigkill_mid_run(tmp_path):
    from bellowpair.firmware_host.runlog import WRITER_QUEUE_ROWS

    path = tmp_path / "killed.csv"
    child = subprocess.Popen([sys.executable, "-c", _THREAD_CHILD, str(path)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             cwd=tmp_path)
    accepted = written = 0
    try:
        deadline = time.monotonic() + 60
        while accepted < 300:
            line = child.stdout.readline()
            assert line, f"the child stopped early: {child.stderr.read()}"
            _, a, _, w = line.split()
            accepted, written = int(a), max(written, int(w))
            assert time.monotonic() < deadline
        os.kill(child.pid, signal.SIGKILL)
        for line in child.stdout:
            _, a, _, w = line.split()
            accepted, written = int(a), max(written, int(w))
        assert child.wait(10) == -signal.SIGKILL
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        child.stdout.close()
        child.stderr.close()
    text = path.read_text()
    assert text.endswith("\n")  # whole lines only
    rows = list(csv.reader(text.split("\n")[1:-1]))
    assert [r[-1] for r in rows] == [f"row {i}" for i in range(len(rows))]
    # every row the writer had written is there; what was lost was still in the queue
    # (usually nothing; a few rows when the machine is loaded), never more than it holds
    assert written <= len(rows) <= accepted + 1, (written, len(rows), accepted)
    assert accepted - len(rows) <= WRITER_QUEUE_ROWS


def test_the_writer_thread_drains_its_queue_on_close(tmp_path):
    # A burst (the loop writes one row a cycle; this is faster than the writer takes them,
    # which needs the GIL), then close at once: the rows still queued reach the file.
    path = tmp_path / "drained.csv"
    log = RunLog(path, fsync_interval_s=0.2)
    n = 200  # below the queue's capacity
    for i in range(n):
        log.write(_row(i, log.columns))
    assert log.rows == n
    log.close("completed")
    assert log.rows_written == n
    back = read_log(path)
    assert len(back["t"]) == n and back.end_reason == "completed"
    assert np.array_equal(back["x"], np.arange(n) * 0.1 + 1e-17)
    assert json.loads(sidecar_path(path).read_text())["rows"] == n


def _write_until_refused(log, limit=100_000):
    from bellowpair.firmware_host.runlog import RunLogWriteError

    deadline = time.monotonic() + 30
    for k in range(limit):
        try:
            log.write(_row(k, log.columns))
        except RunLogWriteError as exc:
            return k, exc
        time.sleep(0.0005)
        assert time.monotonic() < deadline, "the writer's failure never reached write()"
    raise AssertionError("never refused")


def test_a_full_disk_refuses_the_next_row_and_close_says_what_was_lost(tmp_path):
    log = RunLog(tmp_path / "full.csv", fsync_interval_s=0.05)
    full = os.open("/dev/full", os.O_WRONLY)  # every write: ENOSPC, a full disk
    try:
        log._thread.fd = full
        accepted, exc = _write_until_refused(log)
        assert "writer failed" in str(exc) and "No space left on device" in str(exc)
        assert log.rows == accepted  # the refused row was not counted
        log.close("completed")
    finally:
        os.close(full)
    reason = json.loads(sidecar_path(tmp_path / "full.csv").read_text())["end_reason"]
    assert reason.startswith("completed; the run log's writer failed")
    assert f"of {accepted} rows are not in the file" in reason


def test_a_disk_that_stops_answering_fills_the_queue(tmp_path):
    from bellowpair.firmware_host.runlog import WRITER_QUEUE_ROWS

    log = RunLog(tmp_path / "stuck.csv", fsync_interval_s=5.0)
    read_end, write_end = os.pipe()  # nobody reads: the writer blocks once it is full
    try:
        log._thread.fd = write_end
        accepted, exc = _write_until_refused(log)
        assert "queue is full" in str(exc) and str(WRITER_QUEUE_ROWS) in str(exc)
        assert accepted >= WRITER_QUEUE_ROWS
        os.read(read_end, 1 << 20)  # the disk answers again: the writer carries on
    finally:
        os.close(read_end)
        os.close(write_end)


def test_the_writer_threads_log_refuses_the_row_after_a_value_that_is_not_a_number(tmp_path):
    log = RunLog(tmp_path / "bad.csv", fsync_interval_s=0.05)
    row = _row(0, log.columns)
    row["x"] = "a\nb"  # formatted by the writer: its error reaches the next write
    log.write(row)
    accepted, exc = _write_until_refused(log)
    assert "writer failed" in str(exc) and "run log column x" in str(exc)
    log.close("completed")
    assert log.rows_written == 0
