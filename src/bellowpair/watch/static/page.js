// bellowpair watch: the live page of one run log (see bellowpair/watch/page.py).
// Its session's stream (server-sent events) brings the rows new in the log, at most every
// update_ms; the page appends them to the columns and redraws the panels (uPlot, served
// with this file).  Read-only: the page
// has no way to act on the loop.  Its own data, for tests: window.bellowpair.
(function () {
  "use strict";
  const cfg = JSON.parse(document.getElementById("config").textContent);
  const state = { columns: null, columnNames: null, lastRow: 0, endReason: null, status: "", charts: [],
                  zoom: null, dropped: 0, drawn: [] };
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
    redraw();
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
    const all = panels(n);
    state.drawn = [...new Set(all.flatMap((p) => p.series.map((s) => s.col)))];
    for (const p of all) {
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
      const chart = new uPlot(opts, data(p, state.columns), holder);
      chart.panel = p;
      state.charts.push(chart);
    }
  }

  // What the panels draw.  While the rows to draw are at most cfg.draw_rows, every one;
  // beyond, each bin of consecutive rows as two points, at its first and its last row's t:
  // each series' extreme that came first, then its other one (a one-row spike still
  // shows).  Following the run, the bins are a power of two of rows, counted from the log's
  // first row, and a whole bin is kept from one redraw to the next: a redraw costs the
  // bins, not the rows.
  const env = { size: 0, k0: 0, bins: [], dropped: 0, end: 0 };

  function bin(from, to) {  // the held rows [from, to)
    const cols = state.columns;
    const b = { t0: cols.t[from], t1: cols.t[to - 1], one: to - from === 1, first: {}, then: {} };
    for (const c of state.drawn) {
      const a = cols[c];
      let lo = null, hi = null, loAt = -1, hiAt = -1;
      for (let i = from; i < to; i++) {
        const v = a[i];
        if (v === null) continue;
        if (lo === null || v < lo) { lo = v; loAt = i; }
        if (hi === null || v > hi) { hi = v; hiAt = i; }
      }
      b.first[c] = loAt <= hiAt ? lo : hi;
      b.then[c] = loAt <= hiAt ? hi : lo;
    }
    return b;
  }

  function binSize(n) {  // rows a bin: at most cfg.draw_rows points in all
    let size = 1;
    while (Math.ceil(n / size) + 1 > cfg.draw_rows / 2) size *= 2;
    return size;
  }

  function following() {  // env's bins brought up to the held rows
    const n = state.columns.t.length, dropped = state.dropped, end = dropped + n;
    const size = binSize(n);
    const k0 = Math.floor(dropped / size), k1 = Math.floor((end - 1) / size);
    if (size !== env.size || end < env.end || k0 >= env.k0 + env.bins.length) {
      env.size = size; env.k0 = k0; env.bins = []; env.end = dropped;  // all anew
    }
    while (env.k0 < k0) { env.bins.shift(); env.k0++; }  // scrolled out
    // The last bins were partial (rows came since): again; then the new ones.
    while (env.bins.length && (env.k0 + env.bins.length) * size > env.end) env.bins.pop();
    const rel = (k) => Math.max(0, k * size - dropped);
    if (env.bins.length && dropped !== env.dropped && env.k0 * size < dropped) {
      env.bins[0] = bin(0, Math.min(n, rel(env.k0 + 1)));  // the first, partial now
    }
    for (let k = env.k0 + env.bins.length; k <= k1; k++) {
      env.bins.push(bin(rel(k), Math.min(n, rel(k + 1))));
    }
    env.dropped = dropped;
    env.end = end;
    return env.bins;
  }

  function drawnRows() {  // {t: [...], column: [...]} as the panels draw them
    const cols = state.columns, n = cols.t.length;
    let from = 0, to = n;
    if (state.zoom !== null) {  // the rows in the zoom, and one either side
      while (from < n && cols.t[from] < state.zoom.min) from++;
      while (to > from && cols.t[to - 1] > state.zoom.max) to--;
      from = Math.max(0, from - 1);
      to = Math.min(n, to + 1);
    }
    if (to - from <= cfg.draw_rows) {
      if (from === 0 && to === n) return cols;
      const out = {};
      for (const c of ["t"].concat(state.drawn)) out[c] = cols[c].slice(from, to);
      return out;
    }
    let bins;
    if (state.zoom === null) {
      bins = following();
    } else {
      const size = binSize(to - from);
      bins = [];
      for (let i = from; i < to; i += size) bins.push(bin(i, Math.min(to, i + size)));
    }
    const out = { t: [] };
    for (const c of state.drawn) out[c] = [];
    for (const b of bins) {
      out.t.push(b.t0);
      for (const c of state.drawn) out[c].push(b.first[c]);
      if (!b.one) {
        out.t.push(b.t1);
        for (const c of state.drawn) out[c].push(b.then[c]);
      }
    }
    return out;
  }

  function data(p, rows) {
    return [rows.t].concat(p.series.map((s) => rows[s.col]));
  }

  function redraw() {
    const rows = drawnRows();
    for (const c of state.charts) {
      c.setData(data(c.panel, rows), state.zoom === null);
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
    if (extra > 0) {
      for (const c in cols) cols[c].splice(0, extra);
      state.dropped += extra;
    }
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
    state.dropped = 0;
    env.size = 0;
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
