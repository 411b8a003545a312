"""A headless browser on the live page: Debian's Chromium through Debian's ChromeDriver,
driven by Selenium (nothing downloaded).  For the page's tests and ``make bench`` (the
loop's overruns with the page open)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

__all__ = ["CHROMIUM", "CHROMEDRIVER", "available", "open_browser", "page_rows",
           "page_end_reason", "page_status", "poll", "descendants", "cpu_s"]

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"

_ROWS_JS = ("const s = window.bellowpair;"
            "return s && s.columns ? s.lastRow : null;")
_REASON_JS = "const s = window.bellowpair; return s ? s.endReason : null;"
_STATUS_JS = "return document.getElementById('status').textContent;"


def available() -> str | None:
    """None if Chromium, ChromeDriver and Selenium are there; else what is missing."""
    missing = [name for name, path in (("chromium", CHROMIUM), ("chromedriver", CHROMEDRIVER))
               if not Path(path).exists()]
    try:
        import selenium  # noqa: F401
    except ImportError:
        missing.append("selenium (pip)")
    return None if not missing else ", ".join(missing)


def open_browser(width: int = 1100, height: int = 1500, *, nice: bool = True):
    """A headless Chromium (Selenium ``WebDriver``) on a blank page; the caller quits it.
    ``nice``: the driver's and the browser's processes, every thread, below the loop
    (:func:`bellowpair.watch.server.lower_priority`: ``SCHED_IDLE``), as a browser on the
    rig's own machine should be: the loop comes first.  The renderer the page will get
    is forked from a lowered process, and inherits it."""
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    options = Options()
    options.binary_location = str(Path(CHROMIUM).resolve())
    for arg in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu",
                f"--window-size={width},{height}"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    if nice:
        from .server import lower_priority

        driver.get("about:blank")  # a renderer too, before the page's is forked
        for pid in descendants(driver.service.process.pid):
            lower_priority(pid)
    return driver


def descendants(pid: int) -> list:
    """``pid`` and every process below it (Linux's ``/proc/PID/task/*/children``)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                todo.extend(int(c) for c in (task / "children").read_text().split())
            except (OSError, ValueError):
                pass
    return out


def cpu_s(pids) -> float:
    """The CPU time the processes ``pids`` have used so far, user and system [s] (Linux's
    ``/proc/PID/stat``; a process that has ended counts 0)."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0
    for pid in pids:
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime (fields 14, 15)
    return total / tick


def page_rows(driver) -> int | None:
    """The log's rows the page's own data source has reached: the row number (1-based) of
    the newest row it holds, 0 before any (the page thins a fast loop's rows, so it holds
    fewer); None before the page has its data."""
    return driver.execute_script(_ROWS_JS)


def page_end_reason(driver) -> str | None:
    """The end reason the page shows (None while the run goes on)."""
    return driver.execute_script(_REASON_JS)


def page_status(driver) -> str:
    """The page's status line, as shown."""
    return driver.execute_script(_STATUS_JS)


def poll(fn, until, timeout_s: float, every_s: float = 0.2):
    """``fn()`` until ``until(value)`` or the timeout; the last value."""
    deadline = time.monotonic() + timeout_s
    value = fn()
    while not until(value) and time.monotonic() < deadline:
        time.sleep(every_s)
        value = fn()
    return value
