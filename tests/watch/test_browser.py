"""The live page in a real headless browser: Debian's Chromium driven by Selenium through
Debian's ChromeDriver (no browser is downloaded).  ``bellowpair rig-demo --watch`` runs the
loop against the pty emulator; the page's own data (``window.bellowpair``: the columns its
panels draw) must grow while rows are written, and the end reason appear when the run stops.
The screenshot goes to ``build/watch/page.png`` (the README shows it).

Without Chromium or ChromeDriver the test is skipped, saying so (``.ci/run`` installs both
from Debian when they are missing)."""

import contextlib
import re
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from bellowpair.watch.browser import page_end_reason, page_rows, page_status, poll

# The loop runs in real time against the pty emulator, with a browser beside it: the
# second pass, two at a time, apart from the CPU-bound tests.
pytestmark = pytest.mark.realtime

SCREENSHOT = Path(__file__).resolve().parents[2] / "build" / "watch" / "page.png"


@pytest.fixture
def browser():
    from bellowpair.watch import browser as b

    missing = b.available()
    if missing:
        pytest.skip(f"no {missing}: install Debian's chromium and chromium-driver "
                    "(.ci/run does) and the test extras")
    driver = b.open_browser()
    yield driver
    driver.quit()


def test_the_live_page_follows_a_run_and_shows_its_end(browser, tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "bellowpair.cli", "rig-demo", "--watch", "--duration-s", "8",
         "--watch-linger-s", "10", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = None
        for line in proc.stdout:
            found = re.search(r"live page (http://127\.0\.0\.1:\d+/)", line)
            if found:
                url = found.group(1)
                break
        assert url, "rig-demo --watch printed no live page"
        browser.get(url)
        _all_below_the_loop(browser)
        first = poll(lambda: page_rows(browser), lambda n: n is not None and n > 0, 60)
        assert first and first > 0, "the page never showed a row"
        later = poll(lambda: page_rows(browser), lambda n: n is not None and n >= first + 20,
                     30)
        assert later >= first + 20, f"the page's rows did not grow ({first} -> {later})"
        reason = poll(lambda: page_end_reason(browser), lambda r: bool(r), 60)
        assert reason and "completed" in reason, reason
        status = page_status(browser)
        assert "ended: completed" in status and "phase: control" in status
        final = page_rows(browser)
        # Every panel draws the rows the page holds: (a), (b), two pressures, two
        # steppers and the loop's, each with its series.
        drawn = browser.execute_script(
            "const s = window.bellowpair; return [s.columns.t.length,"
            " s.charts.map(c => [c.series.length - 1, c.data[0].length, c.data[1].length])];")
        held, charts = drawn
        assert held > 20 and [c[0] for c in charts] == [4, 2, 1, 1, 2, 2, 2]
        assert all(c[1] == c[2] == held for c in charts), drawn
        SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
        assert browser.save_screenshot(str(SCREENSHOT))
        _zoom_and_follow(browser)
        out, _ = proc.communicate(timeout=60)
        assert proc.returncode == 0, out
        # Every row of the finished log is on the page.
        from bellowpair.firmware_host.runlog import read_log

        assert final == len(read_log(tmp_path / "demo.csv").columns["t"])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def _all_below_the_loop(driver):
    """Every thread of the driver's and the browser's processes, the page's renderer's
    too, in SCHED_IDLE (the loop preempts them at once)."""
    import os

    from bellowpair.watch.browser import descendants

    if not hasattr(os, "SCHED_IDLE"):
        return
    tids = [int(t.name) for pid in descendants(driver.service.process.pid)
            for t in Path(f"/proc/{pid}/task").glob("*")]
    assert len(tids) > 10
    policies = {}
    for tid in tids:
        try:
            policies[tid] = os.sched_getscheduler(tid)
        except OSError:  # a thread that ended meanwhile
            pass
    assert set(policies.values()) == {os.SCHED_IDLE}, policies


_SCALES_JS = ("const s = window.bellowpair; return [s.columns.t[0], s.columns.t[s.columns.t.length"
              " - 1], s.charts.map(c => [c.scales.x.min, c.scales.x.max]),"
              " document.getElementById('follow').hidden];")


def _zoom_and_follow(driver):
    """A drag across panel (a) zooms every panel to that time; "follow the run" undoes it."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    t0, t1, scales, hidden = driver.execute_script(_SCALES_JS)
    assert hidden and all(lo == pytest.approx(t0) and hi == pytest.approx(t1)
                          for lo, hi in scales), scales
    over = driver.find_elements(By.CSS_SELECTOR, ".u-over")[0]
    width = over.size["width"]
    (ActionChains(driver).move_to_element_with_offset(over, -width // 4, 0).click_and_hold()
     .move_by_offset(width // 4, 0).release().perform())
    _, _, zoomed, hidden = driver.execute_script(_SCALES_JS)
    lo, hi = zoomed[0]
    assert not hidden and t0 < lo < hi < t1, (t0, t1, zoomed)
    assert hi - lo == pytest.approx((t1 - t0) / 4, rel=0.2)
    assert all(z == pytest.approx(zoomed[0]) for z in zoomed), zoomed  # every panel
    driver.find_element(By.ID, "follow").click()
    t0, t1, scales, hidden = driver.execute_script(_SCALES_JS)
    assert hidden and all(lo == pytest.approx(t0) and hi == pytest.approx(t1)
                          for lo, hi in scales), scales


@contextlib.contextmanager
def _finished_log_page(browser, path):
    """The page of the finished log ``path`` (its own server, in a thread), opened and
    drawn to its end: it says the log's end reason, "completed"."""
    from bellowpair.watch.server import start_server

    server = start_server(path, port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        browser.get(f"http://127.0.0.1:{server.port}/")
        assert poll(lambda: page_end_reason(browser), lambda r: bool(r), 30) == "completed"
        yield
    finally:
        server.stop()
        thread.join(5)


@pytest.mark.parametrize("n", [1, 3])
def test_the_page_draws_a_panel_per_actuator_and_pump_of_any_log(browser, tmp_path, n):
    """A finished log of N actuators: (a), (b), N pressures, N steppers and the loop's
    panel, each drawing every row; the end reason shown."""
    from bellowpair.firmware_host.loop import CycleRecord
    from bellowpair.firmware_host.runlog import RunLog

    path = tmp_path / f"n{n}.csv"
    log = RunLog(path, CycleRecord.extra_columns(n_actuators=n), overwrite=True,
                 n_actuators=n)
    for i in range(50):
        row = {c: 0.0 for c in log.columns}
        row.update(t=0.048 * i, x=1e-5 * i, x_star=1e-3, period=0.048, phase="control",
                   overrun=int(i == 7))
        for j in range(1, n + 1):
            row.update({f"P{j}": 100.0 * j, f"steps{j}": i + j, f"steps{j}_target": i + j})
        log.write(row)
    log.close("completed")
    with _finished_log_page(browser, path):
        assert page_rows(browser) == 50
        titles, charts = browser.execute_script(
            "const s = window.bellowpair; return [s.charts.map(c => c.panel.title),"
            " s.charts.map(c => [c.series.length - 1, c.data[0].length])];")
        assert len(charts) == 2 * n + 3
        assert [c[0] for c in charts] == [4, 2] + [1] * n + [2] * n + [2]
        assert all(c[1] == 50 for c in charts)
        assert [t.split(")")[1].strip() for t in titles[2:2 + n]] == [
            f"pressure P{j}" for j in range(1, n + 1)]
        # The overrun of row 8 is a red point at its period; the others none.
        marks = browser.execute_script("return window.bellowpair.columns.overrun_period_ms;")
        assert [k for k, v in enumerate(marks) if v is not None] == [7]


_DRAWN_JS = """
const s = window.bellowpair;
const ext = (a) => { const v = a.filter((x) => x !== null); return v.length ?
  [Math.min(...v), Math.max(...v)] : null; };
return [s.columns.t.length, s.columns.t[0], s.columns.t[s.columns.t.length - 1],
        s.charts.map((c) => c.data.map((a) => a.length)),
        s.charts.map((c) => c.panel.series.map((p, i) => [ext(s.columns[p.col]),
                                                          ext(c.data[i + 1])])),
        s.charts.map((c) => [c.data[0][0], c.data[0][c.data[0].length - 1]])];
"""


def test_a_long_log_is_drawn_in_bins_that_keep_every_extreme_and_a_zoom_draws_each_row(
        browser, tmp_path):
    """A page holding more rows than a panel draws (``DRAW_ROWS``): every series drawn
    from at most that many points, from the first row's t to the last's, with the same
    extremes as its rows (a one-row spike, the one overrun); a zoom into a few rows draws
    each of them."""
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By

    from bellowpair.firmware_host.loop import CycleRecord
    from bellowpair.firmware_host.runlog import RunLog
    from bellowpair.watch.page import DRAW_ROWS

    rows = 6 * DRAW_ROWS
    path = tmp_path / "long.csv"
    log = RunLog(path, CycleRecord.extra_columns(), overwrite=True)
    for i in range(rows):
        row = {c: 0.0 for c in log.columns}
        row.update(t=0.048 * i, x=1e-4 * (i % 97), x_star=1e-3, period=0.048,
                   phase="control", overrun=int(i == 1234), P1=100.0 + 50_000.0 * (i == 2000),
                   P2=-200.0 - (i % 13), steps1=i, steps1_target=i + 1, steps2=-i,
                   steps2_target=-i)
        log.write(row)
    log.close("completed")
    with _finished_log_page(browser, path):
        assert page_rows(browser) == rows
        held, t0, t1, lengths, extremes, spans = browser.execute_script(_DRAWN_JS)
        assert held == rows
        for per_chart in lengths:
            assert all(n == per_chart[0] for n in per_chart)  # aligned: t and every series
            assert DRAW_ROWS // 4 <= per_chart[0] <= DRAW_ROWS
        assert all(span == [pytest.approx(t0), pytest.approx(t1)] for span in spans), spans
        # Each series drawn keeps its rows' lowest and highest value: the spike of row 2001
        # in P1, the overrun of row 1235 (its period), the sawtooth of x.
        for per_chart in extremes:
            for held_ext, drawn_ext in per_chart:
                assert drawn_ext == pytest.approx(held_ext), extremes
        p1 = extremes[2][0][0]
        assert p1[1] - p1[0] == pytest.approx(50.0)  # kPa: the one-row spike is drawn
        assert extremes[-1][1][0] is not None  # the overrun's red point
        # A drag over a 40th of panel (a): every row in it drawn (and one either side).
        over = browser.find_elements(By.CSS_SELECTOR, ".u-over")[0]
        width = over.size["width"]
        (ActionChains(browser).move_to_element(over).click_and_hold()
         .move_by_offset(width // 40, 0).release().perform())
        lo, hi, n_in, drawn = browser.execute_script(
            "const s = window.bellowpair; const z = s.zoom; const t = s.columns.t;"
            " return [z.min, z.max, t.filter((v) => v >= z.min && v <= z.max).length,"
            " s.charts.map((c) => c.data[0].length)];")
        assert 0 < n_in < DRAW_ROWS and t0 < lo < hi < t1
        assert all(n_in <= d <= n_in + 2 for d in drawn), (n_in, drawn)
        browser.find_element(By.ID, "follow").click()
        assert browser.execute_script(_DRAWN_JS)[3] == lengths  # the whole run again
