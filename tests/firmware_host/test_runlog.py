"""firmware_host.runlog: the crash-safe CSV log and its JSON sidecar, including a writer
killed with SIGKILL mid-run."""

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

from bellowpair.firmware_host.runlog import COLUMNS, RAW_COLUMNS, UNITS, RunLog, sidecar_path
from bellowpair.model.errors import ParameterError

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
