"""The live page of one run log: the paper's Fig. 4 panels, updated as rows are written.

One :class:`PageSession` per browser page.  The page's stream (:mod:`.server`) asks its
session every :data:`UPDATE_PERIOD_MS` (5 Hz) for the rows the loop appended to its log
since the last ask (:class:`~bellowpair.firmware_host.runlog.LogTail`: the file, read
only, never locked; the loop never waits for the page) and sends them on when there are
any; the page appends them to the columns every panel draws (``static/page.js``, with
uPlot, served from the package):

(a) the position ``x`` with the setpoint ``x*`` and the settling band ``x* +- band`` [mm];
(b) the force estimate ``F~`` and the observer state ``F^`` [N];
(c ...) each actuator's pressure ``P_j`` [kPa, relative to the log's reference];
(... ) each pump's step count against its target [steps];
and the loop's own panel: every cycle's period [ms] against the nominal one, overruns
marked.  A line above them says the phase, the rows, the loop's rate and, once the log is
closed, its end reason (the element ``#status``; ``#end_reason`` holds the reason alone).
The page's own data is ``window.bellowpair`` (``columns``, ``lastRow``, ``endReason``).

A finished log is drawn whole at once, or replayed at ``replay_speed`` times its own pace
(the rows revealed as their ``t`` comes due).

A panel draws at most :data:`DRAW_ROWS` points of a series: beyond, bins of rows, each as
its two extremes (the browser's work then does not grow with the rows the page holds).

The page shows at most :data:`PAGE_RATE_HZ` rows per second of the run: a faster loop's
rows are thinned before they are sent (each row shown carries the longest period and any
overrun of the rows it stands for, and the run's last row is always shown).  The browser's
work then does not grow with the loop's rate: on the rig's own machine it is CPU the loop
may want.  The paper's 20.84 Hz loop is shown row for row.
"""

from __future__ import annotations

import html
import json
import math
import time
from pathlib import Path

from bellowpair.firmware_host.runlog import LogTail, RunLogError

__all__ = ["UPDATE_PERIOD_MS", "WINDOW_ROWS", "DRAW_ROWS", "PAGE_RATE_HZ", "BAND_MM", "PageFeed",
           "PageSession", "page_html"]

#: How often a page's session is asked for what is new in the log [ms] (5 Hz: every
#: redraw of the panels costs a browser on the rig's machine CPU the loop may want).
UPDATE_PERIOD_MS = 200
#: How often the status line is redrawn [s].
STATUS_PERIOD_S = 1.0
#: The rows a page keeps (older ones scroll out): 30 min at the paper's 20.84 Hz, 20 min
#: at :data:`PAGE_RATE_HZ`.
WINDOW_ROWS = 36_000
#: The most points a panel draws of a series (a panel is 490 px wide).  Beyond, the rows are
#: drawn in bins, each as its series' two extremes in the order they came (a one-row spike
#: still shows); a zoom into as few rows draws every one.  What a headless Chromium spends
#: on a redraw grows with the points drawn (the canvas's rasterization, mostly): a page
#: holding 16,000-18,000 rows took 0.31-0.37 cores drawing every one, 0.26 with this at
#: 1,000 (510-610 points drawn), 0.16-0.17 at 500 (256); a page of a few hundred rows 0.10.
DRAW_ROWS = 500
#: The most rows per second of the run the page shows (a faster loop's are thinned; the
#: paper's 20.84 Hz passes whole, its periods' jitter included).
PAGE_RATE_HZ = 30.0
#: The cycles over which the status line's loop rate is measured.
RATE_ROWS = 200
#: The settling band drawn around x* in panel (a) [mm] (the experiments' +-0.05 mm).
BAND_MM = 0.05

_M_TO_MM = 1e3
_PA_TO_KPA = 1e-3
_S_TO_MS = 1e3


class PageFeed:
    """What the page streams, from the log: the rows new since the last call, in the
    page's units, and the run's state.  Pure bookkeeping (no server, no browser), so it is
    tested without a browser.

    Parameters
    ----------
    log_path : str or Path
    band_mm : float
        Half-width of the band around ``x*`` [mm].
    replay_speed : float or None
        None: follow the log as it is written (a finished log appears whole).  ``> 0``:
        replay it, each row shown when ``t / replay_speed`` seconds have passed since the
        first call.
    clock : callable
        Wall time [s] for the replay (``time.monotonic``).
    page_rate_hz : float or None
        The most rows per second of the run's own time streamed (``t`` at least
        ``1 / page_rate_hz`` after the previous row shown); None: every row.
    """

    def __init__(self, log_path, *, band_mm: float = BAND_MM,
                 replay_speed: float | None = None, clock=time.monotonic,
                 page_rate_hz: float | None = PAGE_RATE_HZ):
        self.tail = LogTail(log_path)
        self.band_mm = float(band_mm)
        self.replay_speed = replay_speed
        self.clock = clock
        self.min_gap_s = 0.0 if page_rate_hz is None else 1.0 / page_rate_hz
        self._shown_t: float | None = None  # t of the last row streamed
        self._held: dict | None = None      # the newest row not streamed, if any
        self._held_period_ms = 0.0          # the longest period since the last row shown
        self._held_overrun = 0.0
        self._periods_ms: list = []         # the last RATE_ROWS periods, every row's
        self.n_actuators: int | None = None
        self.rows = 0
        self.phase = ""
        self.overruns = 0
        self.end_reason: str | None = None
        self.error: str | None = None
        self._pending: dict | None = None  # replay: rows read, not yet shown
        self._restarts = 0
        #: Set when the log was replaced by another run's: the page clears what it drew.
        self.restarted = False
        self._started: float | None = None
        self._t0: float | None = None

    @property
    def columns(self) -> tuple:
        """The streamed columns (every list :meth:`update` returns has one per row)."""
        n = self.n_actuators or 0
        return (("row", "t", "x_mm", "x_star_mm", "band_lo_mm", "band_hi_mm", "F_tilde", "F_hat",
                 "period_ms", "overrun")
                + tuple(f"P{j}_kpa" for j in range(1, n + 1))
                + tuple(f"steps{j}" for j in range(1, n + 1))
                + tuple(f"steps{j}_target" for j in range(1, n + 1)))

    def update(self) -> dict | None:
        """The new rows as ``{column: list}`` (possibly empty lists), or None while the log
        has no header yet.  A log this cannot read stops the feed: :attr:`error` says why
        (the page shows it)."""
        if self.error is not None:
            return {c: [] for c in self.columns} if self.n_actuators else None
        try:
            raw = self.tail.read_new()
        except RunLogError as exc:
            self.error = str(exc)
            return {c: [] for c in self.columns} if self.n_actuators else None
        if self.tail.restarts != self._restarts:  # a new run into the same file
            self._restarts = self.tail.restarts
            self.rows, self.phase, self.overruns, self.end_reason = 0, "", 0, None
            self._pending = self._started = self._t0 = None
            self._shown_t = self._held = None
            self._held_period_ms = self._held_overrun = 0.0
            self._periods_ms.clear()
            self.restarted = True
        if self.tail.header is None:
            return None
        if self.n_actuators is None:
            self.n_actuators = sum(1 for c in self.tail.header
                                   if c.startswith("P") and c[1:].isdigit())
        if self.replay_speed is not None:
            raw = self._replayed(raw)
        out = self._convert(raw, self.rows + 1)
        n = len(out["t"])
        if n:
            self.rows += n
            self.phase = raw["phase"][-1] if "phase" in raw else self.phase
            self.overruns += int(sum(out["overrun"]))
            self._periods_ms.extend(p for p in out["period_ms"] if p > 0)
            del self._periods_ms[:-RATE_ROWS]
        if self.end_reason is None and (self._pending is None or not self._pending["t"]):
            self.end_reason = self.tail.end_reason()
        return self._thinned(out, last=self.end_reason is not None)

    def _thinned(self, out: dict, *, last: bool) -> dict:
        """The rows of ``out`` at least :attr:`min_gap_s` apart in ``t``; each one shown
        carries the longest period and any overrun since the previous one shown.  ``last``
        (the log is closed): the newest row is shown whatever its gap."""
        t = out["t"]
        shown = {c: [] for c in out}
        for k, tk in enumerate(t):
            self._held_period_ms = max(self._held_period_ms, out["period_ms"][k])
            self._held_overrun = max(self._held_overrun, out["overrun"][k])
            self._held = {c: v[k] for c, v in out.items()}
            if self._shown_t is None or tk - self._shown_t >= self.min_gap_s:
                self._show(shown)
        if last and self._held is not None:  # the run's end: its last row on the page
            self._show(shown)
        return shown

    def _show(self, shown: dict) -> None:
        row = self._held
        row["period_ms"], row["overrun"] = self._held_period_ms, self._held_overrun
        for c, v in row.items():
            shown[c].append(v)
        self._shown_t = row["t"]
        self._held, self._held_period_ms, self._held_overrun = None, 0.0, 0.0

    def _replayed(self, raw: dict) -> dict:
        now = self.clock()
        if self._pending is None:
            self._pending = {c: [] for c in self.tail.header}
            self._started = now
        for c, v in raw.items():
            self._pending[c].extend(v)
        pending = self._pending
        if not pending["t"]:
            return {c: [] for c in self.tail.header}
        if self._t0 is None:
            self._t0 = pending["t"][0]
        due = self._t0 + (now - self._started) * self.replay_speed
        k = 0
        while k < len(pending["t"]) and pending["t"][k] <= due:
            k += 1
        out = {c: v[:k] for c, v in pending.items()}
        for c in pending:
            del pending[c][:k]
        return out

    def _convert(self, raw: dict, first_row: int) -> dict:
        n = self.n_actuators
        t = raw.get("t", [])
        if not t:
            return {c: [] for c in self.columns}
        x_star = [v * _M_TO_MM for v in raw["x_star"]]
        out = {
            "row": list(range(first_row, first_row + len(t))),  # the log's row number
            "t": list(t),
            "x_mm": [v * _M_TO_MM for v in raw["x"]],
            "x_star_mm": x_star,
            "band_lo_mm": [v - self.band_mm for v in x_star],
            "band_hi_mm": [v + self.band_mm for v in x_star],
            "F_tilde": list(raw["F_tilde"]),
            "F_hat": list(raw["F_hat"]),
            "period_ms": [v * _S_TO_MS for v in raw["period"]],
            "overrun": [float(v) for v in raw.get("overrun", [0.0] * len(t))],
        }
        for j in range(1, n + 1):
            out[f"P{j}_kpa"] = [v * _PA_TO_KPA for v in raw[f"P{j}"]]
            out[f"steps{j}"] = list(raw[f"steps{j}"])
            out[f"steps{j}_target"] = list(raw[f"steps{j}_target"])
        return out

    def rate_hz(self) -> float | None:
        """The loop's rate over its last :data:`RATE_ROWS` cycles (every row's period, the
        thinned ones too) [Hz]; None before two rows."""
        if not self._periods_ms:
            return None
        return 1e3 * len(self._periods_ms) / sum(self._periods_ms)

    def status(self, rate_hz: float | None) -> str:
        """The status line's text."""
        if self.error is not None:
            return f"the log cannot be read: {self.error}"
        if self.n_actuators is None:
            return f"waiting for {self.tail.path} ..."
        parts = [f"phase: {self.phase or '-'}", f"rows: {self.rows}",
                 f"overruns: {self.overruns}"]
        if rate_hz is not None and math.isfinite(rate_hz):
            parts.append(f"loop: {rate_hz:.2f} Hz")
        parts.append(f"ended: {self.end_reason}" if self.end_reason else "running")
        return " | ".join(parts)


class PageSession:
    """One browser page's view of the log: its own :class:`PageFeed` (its thinning, its
    replay), asked by the page's stream every :data:`UPDATE_PERIOD_MS`.

    Parameters
    ----------
    log_path, band_mm, replay_speed, page_rate_hz
        :class:`PageFeed`'s.
    clock : callable
        Monotonic time [s], for the status line's pace and the session's idleness.
    """

    def __init__(self, log_path, *, band_mm: float = BAND_MM,
                 replay_speed: float | None = None, page_rate_hz: float | None = PAGE_RATE_HZ,
                 clock=time.monotonic):
        self.feed = PageFeed(log_path, band_mm=band_mm, replay_speed=replay_speed,
                             clock=clock, page_rate_hz=page_rate_hz)
        self.clock = clock
        self.last_seen = clock()
        self._status_at = -math.inf
        self._status: str | None = None
        self._reading = False  # the log has a header: its rows are being read
        self._said_columns = False  # the page has been given the columns
        self._said_end: str | None = None  # the end reason the page has been given

    def poll(self) -> dict | None:
        """What is new for the page, JSON-ready, or None when nothing is: ``columns``
        (None before the log has a header), ``rows`` (``{column: list}``, non-finite
        values as None, drawn as gaps), ``restarted`` (a new run in the file: the page
        clears what it drew), ``status`` (the status line's text when it changed, at most
        once per :data:`STATUS_PERIOD_S` but at once while waiting for the log, with its
        first rows and at the end; else None) and ``end_reason``."""
        feed = self.feed
        now = self.clock()
        self.last_seen = now
        new = feed.update()
        restarted, feed.restarted = feed.restarted, False
        status = None
        # The status line once a second (its new text lays the page out again); at once
        # while waiting for the log, when its first rows come and at the end.
        first, self._reading = new is not None and not self._reading, new is not None
        if (new is None or first or now - self._status_at >= STATUS_PERIOD_S
                or feed.end_reason):
            text = feed.status(None if new is None else feed.rate_hz())
            if text != self._status:
                status = self._status = text
            self._status_at = now
        rows = None if new is None else {
            c: [v if (type(v) is int or math.isfinite(v)) else None for v in values]
            for c, values in new.items()}
        columns = None if new is None else list(feed.columns)
        if not (status is not None or restarted or (rows and rows["t"])
                or (columns is not None and not self._said_columns)
                or feed.end_reason != self._said_end):
            return None
        self._said_columns = self._said_columns or columns is not None
        self._said_end = feed.end_reason
        return {"columns": columns, "rows": rows, "restarted": restarted, "status": status,
                "end_reason": feed.end_reason}


def page_html(log_path, *, session: str, band_mm: float = BAND_MM,
              window_rows: int = WINDOW_ROWS, update_ms: int = UPDATE_PERIOD_MS,
              draw_rows: int = DRAW_ROWS) -> str:
    """The page itself (its script and uPlot come from ``/static/``): for the browser
    session ``session`` (the id its stream claims)."""
    name = Path(log_path).name
    config = json.dumps({"session": session, "band_mm": band_mm, "window_rows": window_rows,
                         "update_ms": update_ms, "draw_rows": draw_rows}
                        ).replace("<", "\\u003c")
    return _PAGE.format(title=html.escape(f"bellowpair watch: {name}"),
                        path=html.escape(str(Path(log_path))), config=config)


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<link rel="stylesheet" href="static/uPlot.min.css">
<link rel="stylesheet" href="static/page.css">
</head><body>
<div id="title"><b>bellowpair watch</b> &mdash; {path}
  <button id="follow" title="after a zoom (drag across a panel): follow the run again"
          hidden>follow the run</button></div>
<div id="status">connecting ...</div>
<div id="end_reason" hidden></div>
<div id="panels"></div>
<script id="config" type="application/json">{config}</script>
<script src="static/uPlot.iife.min.js"></script>
<script src="static/page.js"></script>
</body></html>
"""
