// bellowpair watch: the live page of one run log (see bellowpair/watch/page.py).
// Its session's stream (server-sent events) brings the rows new in the log, at most every
// update_ms; the page appends them to the columns and redraws the panels (uPlot, served
// with this file).  Read-only: the page
// has no way to act on the loop.  Its own data, for tests: window.bellowpair.
(function () {
  "use strict";
  const cfg = JSON.parse(document.getElementById("config").textContent);
  const state = { columns: null, columnNames: null, lastRow: 0, endReason: null, status: "", charts: [],
                  zoom: null };
  window.bellowpair = state;
  const el = (id) => document.getElementById(id);

  function panels(n) {
    // The paper's Fig. 4 panels, then each pump's steps and the loop's own panel.
    const L = "abcdefghijklmnopqrstuvwxyz";
    const out = [
      { title: "(a) position x, setpoint x* and the band", y: "x [mm]", series: [
          { col: "band_lo_mm", label: "x* - " + cfg.band_mm + " mm", stroke: "rgba(0,150,0,0.5)" },
          { col: "band_hi_mm", label: "x* + " + cfg.band_mm + " mm", stroke: "rgba(0,150,0,0.5)" },
          { col: "x_star_mm", label: "x* (setpoint)", stroke: "black", dash: [6, 4] },
          { col: "x_mm", label: "x (measured)", stroke: "#1f77b4" }],
        bands: [{ series: [2, 1], fill: "rgba(0,150,0,0.15)" }] },
      { title: "(b) force estimate F~ = F^ + beta", y: "force [N]", series: [
          { col: "F_tilde", label: "F~ (estimate)", stroke: "#1f77b4" },
          { col: "F_hat", label: "F^ (observer state)", stroke: "rgba(128,128,128,0.8)" }] },
    ];
    let k = 2;
    for (let j = 1; j <= n; j++, k++) {
      out.push({ title: "(" + L[k] + ") pressure P" + j, y: "P" + j + " [kPa]", series: [
        { col: "P" + j + "_kpa", label: "P" + j, stroke: "#1f77b4" }] });
    }
    for (let j = 1; j <= n; j++, k++) {
      out.push({ title: "(" + L[k] + ") stepper " + j + ": count and target", y: "[steps]",
        series: [
          { col: "steps" + j, label: "steps" + j + " (position)", stroke: "#1f77b4" },
          { col: "steps" + j + "_target", label: "steps" + j + "_target (command)",
            stroke: "black", dash: [6, 4] }] });
    }
    out.push({ title: "(" + L[k] + ") the loop: period of each cycle", y: "period [ms]",
      series: [
        { col: "period_ms", label: "period", stroke: "#1f77b4" },
        { col: "overrun_period_ms", label: "after an overrun", stroke: "red", points: true }] });
    return out;
  }

  function zoomTo(min, max) {
    state.zoom = { min: min, max: max };
    el("follow").hidden = false;
    for (const c of state.charts) c.setScale("x", state.zoom);
  }

  function follow() {
    state.zoom = null;
    el("follow").hidden = true;
    redraw();
  }

  function build(columns) {
    state.columns = {};
    for (const c of columns) state.columns[c] = [];
    state.columns.overrun_period_ms = [];
    const n = columns.filter((c) => /^P\d+_kpa$/.test(c)).length;
    const holder = el("panels");
    holder.textContent = "";
    state.charts = [];
    for (const p of panels(n)) {
      const opts = {
        title: p.title, width: 490, height: 230,
        scales: { x: { time: false } },
        axes: [{ label: "t [s]" }, { label: p.y }],
        cursor: { sync: { key: "bellowpair" }, drag: { x: true, y: false, setScale: false } },
        series: [{ label: "t [s]" }].concat(p.series.map((s) => {
          const o = { label: s.label, stroke: s.stroke, width: 1.2 };
          if (s.dash) o.dash = s.dash;
          if (s.points) {
            o.paths = () => null;
            o.points = { show: true, size: 6, stroke: "red", fill: "red" };
          }
          return o;
        })),
        hooks: {
          setSelect: [(u) => {
            if (u.select.width > 2) {
              zoomTo(u.posToVal(u.select.left, "x"),
                     u.posToVal(u.select.left + u.select.width, "x"));
            }
            u.setSelect({ left: 0, top: 0, width: 0, height: 0 }, false);
          }],
          ready: [(u) => u.over.addEventListener("dblclick", follow)],
        },
      };
      if (p.bands) opts.bands = p.bands;
      const chart = new uPlot(opts, data(p), holder);
      chart.panel = p;
      state.charts.push(chart);
    }
  }

  function data(p) {
    return [state.columns.t].concat(p.series.map((s) => state.columns[s.col]));
  }

  function redraw() {
    for (const c of state.charts) {
      c.setData(data(c.panel), state.zoom === null);
      if (state.zoom !== null) c.setScale("x", state.zoom);
    }
  }

  function append(rows) {
    const cols = state.columns;
    const n = rows.t.length;
    if (!n) return false;
    for (const c in rows) {
      const a = cols[c];
      for (let i = 0; i < n; i++) a.push(rows[c][i]);
    }
    for (let i = 0; i < n; i++) {
      cols.overrun_period_ms.push(rows.overrun[i] > 0 ? rows.period_ms[i] : null);
    }
    const extra = cols.t.length - cfg.window_rows;  // older rows scroll out
    if (extra > 0) for (const c in cols) cols[c].splice(0, extra);
    state.lastRow = cols.row[cols.row.length - 1];
    return true;
  }

  function apply(msg) {
    if (msg.restarted) clear();  // a new run into the same file
    // The first columns, or another run's (another number of actuators): the panels anew.
    if (msg.columns && JSON.stringify(msg.columns) !== state.columnNames) {
      state.columnNames = JSON.stringify(msg.columns);
      build(msg.columns);
      clear();
    }
    if (msg.rows && append(msg.rows)) redraw();
    if (msg.status !== null) el("status").textContent = state.status = msg.status;
    if (msg.end_reason && state.endReason === null) {
      state.endReason = msg.end_reason;
      el("end_reason").textContent = "end reason: " + msg.end_reason;
      el("end_reason").hidden = false;
    }
  }

  function clear() {  // a new session (after a broken stream) draws the log from its start
    if (state.columns !== null) for (const c in state.columns) state.columns[c].length = 0;
    state.lastRow = 0;
    state.endReason = null;
    el("end_reason").hidden = true;
    if (state.charts.length) redraw();
  }

  function connect(session) {
    const events = new EventSource("events?session=" + encodeURIComponent(session));
    events.onmessage = (e) => apply(JSON.parse(e.data));
    events.onerror = () => {  // the server went, or forgot this page: ask for a new one
      events.close();
      el("status").textContent = "the page's server does not answer; " + state.status;
      setTimeout(renew, 1000);
    };
  }

  async function renew() {
    try {
      const r = await fetch("session", { cache: "no-store" });
      if (!r.ok) throw new Error("HTTP " + r.status);
      const next = (await r.json()).session;
      clear();
      connect(next);
    } catch (e) {
      setTimeout(renew, 2000);
    }
  }

  el("follow").addEventListener("click", follow);
  connect(cfg.session);
})();
