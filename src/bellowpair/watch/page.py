"""The live page of one run log: the paper's Fig. 4 panels, updated as rows are written.

One Bokeh document per browser session (:func:`make_document`).  A periodic callback
(every :data:`UPDATE_PERIOD_MS`, 5 Hz) reads the rows the loop appended to its log since
the last call (:class:`~bellowpair.firmware_host.runlog.LogTail`: the file, read only,
never locked; the loop never waits for the page) and streams them into one
``ColumnDataSource`` named ``"rows"``, which every panel draws:

(a) the position ``x`` with the setpoint ``x*`` and the settling band ``x* +- band`` [mm];
(b) the force estimate ``F~`` and the observer state ``F^`` [N];
(c ...) each actuator's pressure ``P_j`` [kPa, relative to the log's reference];
(... ) each pump's step count against its target [steps];
and the loop's own panel: every cycle's period [ms] against the nominal one, overruns
marked.  A line above them says the phase, the rows, the loop's rate and, once the log is
closed, its end reason (the ``Div`` named ``"status"``; ``"end_reason"`` holds the reason
alone).

A finished log is drawn whole at once, or replayed at ``replay_speed`` times its own pace
(the rows revealed as their ``t`` comes due).

The page shows at most :data:`PAGE_RATE_HZ` rows per second of the run: a faster loop's
rows are thinned before they are sent (each row shown carries the longest period and any
overrun of the rows it stands for, and the run's last row is always shown).  The browser's
work then does not grow with the loop's rate: on the rig's own machine it is CPU the loop
may want.  The paper's 20.84 Hz loop is shown row for row.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from bellowpair.firmware_host.runlog import LogTail, RunLogError

__all__ = ["UPDATE_PERIOD_MS", "WINDOW_ROWS", "PAGE_RATE_HZ", "BAND_MM", "make_document",
           "PageFeed"]

#: How often the page reads the log and streams what is new [ms] (5 Hz: every redraw of
#: the panels costs a browser on the rig's machine CPU the loop may want).
UPDATE_PERIOD_MS = 200
#: How often the status line is redrawn [s].
STATUS_PERIOD_S = 1.0
#: The rows a page keeps (older ones scroll out): 30 min at the paper's 20.84 Hz, 20 min
#: at :data:`PAGE_RATE_HZ`.
WINDOW_ROWS = 36_000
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
    page's units, and the run's state.  Pure bookkeeping (no Bokeh), so it is tested
    without a browser.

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


def make_document(doc, log_path, *, band_mm: float = BAND_MM,
                  replay_speed: float | None = None, window_rows: int = WINDOW_ROWS,
                  update_ms: int = UPDATE_PERIOD_MS,
                  page_rate_hz: float | None = PAGE_RATE_HZ) -> None:
    """Build the page for ``log_path`` into the Bokeh document ``doc`` (the server calls
    this once per browser session); ``page_rate_hz``: :class:`PageFeed`'s."""
    from bokeh.layouts import column, gridplot
    from bokeh.models import ColumnDataSource, Div

    feed = PageFeed(log_path, band_mm=band_mm, replay_speed=replay_speed,
                    page_rate_hz=page_rate_hz)
    status = Div(text=_html(feed.status(None)), name="status", width=1000)
    reason = Div(text="", name="end_reason", visible=False)
    title = Div(text=f"<b>bellowpair watch</b> &mdash; {_escape(str(Path(log_path)))}",
                width=1000)
    doc.title = f"bellowpair watch: {Path(log_path).name}"
    holder = column(title, status, reason, name="page")
    doc.add_root(holder)
    state = {"source": None, "status_at": -math.inf}

    def build():
        source = ColumnDataSource({c: [] for c in feed.columns}, name="rows")
        state["source"] = source
        holder.children.append(gridplot(_panels(source, feed), ncols=2, width=490,
                                         height=230, merge_tools=True))

    def update():
        new = feed.update()
        if new is None:
            status.text = _html(feed.status(None))
            return
        if state["source"] is None:
            build()
        if feed.restarted:
            feed.restarted = False
            state["source"].data = {c: [] for c in feed.columns}
            reason.visible = False
        if new["t"]:
            state["source"].stream(new, rollover=window_rows)
        now = time.monotonic()
        # The status line once a second (a Div's new text lays the page out again: at the
        # data's rate it costs the browser a third of its work), and at the end at once.
        if now - state["status_at"] >= STATUS_PERIOD_S or feed.end_reason:
            text = _html(feed.status(feed.rate_hz()))
            if text != status.text:
                status.text = text
            state["status_at"] = now
        if feed.end_reason and not reason.visible:
            reason.text = _html(f"end reason: {feed.end_reason}")
            reason.visible = True

    update()
    doc.add_periodic_callback(update, update_ms)


def _panels(source, feed) -> list:
    from bokeh.plotting import figure

    n = feed.n_actuators
    figs = []

    def fig(title, ylabel, x_range=None):
        shared = {} if x_range is None else {"x_range": x_range}  # every panel's t, linked
        f = figure(title=title, x_axis_label="t [s]", y_axis_label=ylabel,
                   tools="pan,wheel_zoom,box_zoom,reset,save", **shared)
        figs.append(f)
        return f

    a = fig("(a) position x, setpoint x* and the band", "x [mm]")
    shared = a.x_range
    a.varea(x="t", y1="band_lo_mm", y2="band_hi_mm", source=source, fill_alpha=0.15,
            color="green", legend_label=f"x* +- {feed.band_mm:g} mm")
    a.line(x="t", y="x_star_mm", source=source, color="black", line_dash="dashed",
           legend_label="x* (setpoint)")
    a.line(x="t", y="x_mm", source=source, legend_label="x (measured)")
    b = fig("(b) force estimate F~ = F^ + beta", "force [N]", shared)
    b.line(x="t", y="F_tilde", source=source, legend_label="F~ (estimate)")
    b.line(x="t", y="F_hat", source=source, color="gray", alpha=0.6,
           legend_label="F^ (observer state)")
    letters = "cdefghijklmnopqrstuvwxyz"
    k = 0
    for j in range(1, n + 1):
        p = fig(f"({letters[k]}) pressure P{j}", f"P{j} [kPa]", shared)
        p.line(x="t", y=f"P{j}_kpa", source=source, legend_label=f"P{j}")
        k += 1
    for j in range(1, n + 1):
        s = fig(f"({letters[k]}) stepper {j}: count and target", "[steps]", shared)
        s.line(x="t", y=f"steps{j}", source=source, legend_label=f"steps{j} (position)")
        s.line(x="t", y=f"steps{j}_target", source=source, color="black",
               line_dash="dashed", legend_label=f"steps{j}_target (command)")
        k += 1
    loop = fig(f"({letters[k]}) the loop: period of each cycle", "period [ms]", shared)
    loop.line(x="t", y="period_ms", source=source, legend_label="period")
    loop.scatter(x="t", y="period_ms", source=source, color="red", size=4,
                 alpha="overrun", legend_label="after an overrun")
    for f in figs:
        f.legend.location = "top_left"
        f.legend.label_text_font_size = "8pt"
        f.legend.click_policy = "hide"
    return figs


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _html(text: str) -> str:
    return f"<span style='font-family: monospace'>{_escape(text)}</span>"
