"""``make bench``: speed of the controller step and of the toolchain, as ratios against
baselines measured in the same run.  Never run as a test (tests do not assert on timing).

Measured (median over repeats after a warm-up, p10-p90 alongside):

- ``controller_step``: one evaluation of the shipped controller through
  the extension (``Controller.eval``), through CasADi's own evaluator from Python, through a
  plain-Python closed form (the same law turned into Python by ``sympy.lambdify`` with common
  subexpressions eliminated: derived, not hand-written), and the floor: the raw generated C
  function called in a loop by a small C harness compiled from ``generated/``;
- ``simulation``: the Fig. 2 scenario (F2, 20 s) to its final state: the fast path (the
  generated closed loop integrated in C, Dormand-Prince 5(4)) against the obvious baseline,
  SciPy's ``solve_ivp`` (RK45) calling the same closed loop as a CasADi Function from Python,
  at the same tolerances; with the final-state difference;
- ``batch``: 1,000 closed loops with the physical parameters drawn +-10 % (seeded) on every
  core, the controller given each plant's parameters; and a smaller model-mismatch study
  (controller nominal), reported beside it;
- ``toolchain``: wall time of ``bellowpair generate`` and ``bellowpair verify``;
- ``host_loop``: the rig host loop (:class:`~bellowpair.firmware_host.loop.HostLoop`) in
  real time against the rig emulator on real pseudo-terminals (the earlier firmware, which
  answers at once; the newer one answers only on its 20.83 Hz tick).  Per control cycle:
  ``compute`` (the loop's own column: position, filters, controller, step mapping), ``io``
  (the exchange with both pumps), the log write (row formatting, flush and fsync, timed
  around :meth:`~bellowpair.firmware_host.runlog.RunLog.write`) and ``busy`` (the cycle from
  its position read to the end of its log write), as p50 and p99.  At the paper's rate
  (20.84 Hz), then a sweep of higher rates and a bisection between the highest rate with
  fewer than 1 % overruns and the lowest with more; the overrun fraction of every rate tried.
  Beside them the serial link's own limit (:func:`serial_link_limit`): exchanges per second
  at 115200 baud for the worst-case request and reply.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .files import write_atomic
from .stats import percentile, percentiles
from bellowpair.model.validate import integer

__all__ = ["run_bench", "format_table", "serial_link_limit", "HARNESS_C", "PAPER_RATE_HZ",
           "MAX_OVERRUN_FRACTION"]

#: Inputs of one representative controller evaluation (x, xdot, P1, P2, F_hat, x_star).
STATE = (1.0e-3, 4.0e-4, 1.0e3, -5.0e2, 0.02, 1.5e-3)

HARNESS_C = r"""
/* Times the raw generated controller: n calls in a loop, repeated; prints ns per call. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "bellowpair_registry.h"

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

int main(int argc, char **argv) {
    long n = argc > 1 ? atol(argv[1]) : 1000000;
    int repeats = argc > 2 ? atoi(argv[2]) : 7;
    double params[BP_N_PARAMS];
    for (int i = 0; i < BP_N_PARAMS; i++)
        if (scanf("%lf", &params[i]) != 1) return 2;
    double in[6];
    for (int i = 0; i < 6; i++)
        if (scanf("%lf", &in[i]) != 1) return 2;
    double out[4];
    const casadi_real *arg[16] = {&in[0], &in[1], &in[2], &in[3], &in[4], &in[5], params};
    casadi_real *res[16] = {&out[0], &out[1], &out[2], &out[3]};
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    bp_controller_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    if (sz_arg > 16 || sz_res > 16 || sz_iw > 64 || sz_w > 1024) return 3;
    casadi_int iw[64];
    casadi_real w[1024];
    volatile double sink = 0.0;
    for (int r = 0; r < repeats + 1; r++) {
        double t0 = now_s();
        for (long k = 0; k < n; k++) {
            /* Vary one input so the compiler cannot hoist the call out of the loop. */
            in[1] = 4.0e-4 + 1e-12 * (double)(k & 1023);
            bp_controller(arg, res, iw, w, 0);
            sink += out[0];
        }
        double dt = now_s() - t0;
        if (r > 0) printf("%.3f\n", 1e9 * dt / (double)n); /* r = 0 is the warm-up */
    }
    return sink == 12345.0;
}
"""


def _timeit(fn, n: int, repeats: int, extra=(), state=STATE) -> list:
    """ns per call of ``fn(*state, *extra)`` over ``n`` calls, per run (after a warm-up).

    The call is compiled as a direct call with local names (``timeit``), so that what is
    measured is the call itself, not argument unpacking or a lambda around it.
    """
    import timeit

    names = [f"s{i}" for i in range(len(state))] + [f"x{i}" for i in range(len(extra))]
    env = dict(zip(names, (*state, *extra)), fn=fn)
    timer = timeit.Timer(f"fn({', '.join(names)})", globals=env)
    timer.timeit(min(n, 1000))
    return [1e9 * t / n for t in timer.repeat(repeats, n)]


def _stats(samples) -> dict:
    q = percentiles(samples, (10, 50, 90))
    return {"median": q[1], "p10": q[0], "p90": q[2],
            "n_repeats": len(samples)}


def _plain_python_law(phys, gains):
    """The shipped law as plain Python (sympy.lambdify, math module, CSE)."""
    from dataclasses import asdict
    from types import SimpleNamespace

    import sympy as sp

    from bellowpair.model import controller as ctl
    from bellowpair.model.backend import sympy_backend
    from bellowpair.model.plant import mass

    be = sympy_backend()
    prm = SimpleNamespace(**asdict(phys), **asdict(gains))  # numeric, like a script's constants
    x, xdot, P1, P2, F_hat, x_star, p = (be.sym(n) for n in
                                         ("x", "xdot", "P1", "P2", "F_hat", "x_star", "p"))
    U1, U2 = ctl.control_law(x, p, (P1, P2), F_hat, x_star, prm, be)
    exprs = [U1, U2, ctl.observer_rate(x, p, (P1, P2), F_hat, prm, be),
             ctl.force_estimate(F_hat, p, prm)]
    exprs = [sp.sympify(e).subs(p, mass(x, prm, be) * xdot) for e in exprs]
    return sp.lambdify((x, xdot, P1, P2, F_hat, x_star), exprs, modules="math", cse=True)


def _raw_c(repo: Path, params, state, n: int, repeats: int, workdir: Path) -> list:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (cc/gcc) on PATH for the raw-C floor")
    src = workdir / "bench_controller.c"
    src.write_text(HARNESS_C)
    exe = workdir / "bench_controller"
    gen = repo / "generated"
    subprocess.run([cc, "-std=c99", "-O2", f"-I{gen}", str(src), str(gen / "bellowpair_gen.c"),
                    "-lm", "-o", str(exe)], check=True, capture_output=True, text=True)
    stdin = " ".join(repr(float(v)) for v in (*params, *state))
    proc = subprocess.run([str(exe), str(n), str(repeats)], input=stdin, capture_output=True,
                          text=True, check=True)
    return [float(line) for line in proc.stdout.split()]


def _bench_simulation(phys, gains, quick: bool) -> dict:
    import casadi
    from scipy.integrate import solve_ivp

    from bellowpair import _bellowpair
    from bellowpair.codegen.functions import build
    from bellowpair.codegen.registry import by_name
    from bellowpair.model import Envelope, param_vector
    from .sim import _ATOL, FORCES

    params = param_vector(phys, gains)
    env = Envelope.from_params(phys)
    bounds = (env.x.low, env.x.high, env.pressure.low, env.pressure.high)
    force = FORCES["F2"].coefficients
    x_star, t_end, rtol, y0 = 1e-3, 20.0, 1e-8, (0.0,) * 5
    f = build(by_name("closed_loop"))
    dm_params = casadi.DM(params)

    def rhs(_t, y):
        out = f(y[0], y[1], y[2], y[3], y[4], x_star, *force, dm_params)
        return [float(v) for v in out]

    def baseline():
        sol = solve_ivp(rhs, (0.0, t_end), list(y0), method="RK45", rtol=rtol,
                        atol=list(_ATOL))
        return sol.y[:, -1], sol.nfev

    def fast():
        out = _bellowpair.integrate_closed_loop(params, y0, x_star, force, (0.0, t_end), rtol,
                                                _ATOL, bounds, 10_000_000)
        if out[0] != 0:
            raise RuntimeError(f"fast path failed with status {out[0]}")
        return np.asarray(out[1][-1]), out[2]

    base_times, fast_times = [], []
    for _ in range(1 if quick else 3):
        t0 = time.perf_counter()
        y_base, nfev_base = baseline()
        base_times.append(time.perf_counter() - t0)
    for _ in range(5 if quick else 21):
        t0 = time.perf_counter()
        y_fast, nfev_fast = fast()
        fast_times.append(time.perf_counter() - t0)
    fast_s, base_s = percentile(fast_times, 50), percentile(base_times, 50)
    diff = np.abs(y_fast - y_base)
    return {
        "fast_s": fast_s, "baseline_s": base_s, "speedup": base_s / fast_s,
        "final_state_diff": dict(zip(("x", "p", "P1", "P2", "F_hat"), map(float, diff))),
        "final_state_diff_max_over_atol": float(np.max(diff / np.asarray(_ATOL))),
        "nfev": {"fast": int(nfev_fast), "baseline": int(nfev_base)},
        "rtol": rtol, "atol": list(_ATOL),
        "fast_p10_p90_s": list(percentiles(fast_times, (10, 90))),
    }


def _bench_batch(quick: bool) -> dict:
    from .sim import SimConfig, robustness_batch

    config = SimConfig(engine="c", output_dt=0.01, max_steps=200_000)
    matched = robustness_batch(100 if quick else 1000, config=config, mismatch=False)
    mismatched = robustness_batch(20 if quick else 200, config=config, mismatch=True)
    return dict(matched, mismatch_study=mismatched)


# ------------------------------------------------------------------------ the host loop

#: The paper's sample rate [Hz] (Section IV-B): the newer firmware's 20.83 Hz tick.
PAPER_RATE_HZ = 20.84
#: A rate is sustained when fewer than this fraction of its control cycles overrun.
MAX_OVERRUN_FRACTION = 0.01
#: Rates tried in order after the paper's [Hz]; the sweep stops at the first one not
#: sustained, then bisects (geometrically) between it and the highest one sustained.
SWEEP_RATES_HZ = (50.0, 100.0, 200.0, 400.0)
QUICK_SWEEP_RATES_HZ = (100.0, 400.0)
#: 8N1: a start bit, eight data bits, a stop bit.
BITS_PER_BYTE = 10
#: Handshake timing for the emulator's ptys (it boots in 0.02 s, not the board's ~1 s).
_DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)


def serial_link_limit(max_steps: int, *, step_width: int = 4, baudrate: int | None = None,
                      min_steps: int | None = None) -> dict:
    """The highest exchange rate one pump's serial line allows, one request and one reply
    per cycle in turn (the legacy firmware answers each ``S<n>`` once, and the host waits for
    the reply before the next request).

    The two pumps are on separate ports, so their exchanges run in parallel: this is also
    the limit of the loop's exchange with both.  Worst case: the request for the largest
    step target and the widest reply the host's parser accepts (step count ``max_steps``,
    the parser's largest plausible pressure, ``millis()`` at its 32-bit maximum).

    Parameters
    ----------
    max_steps : int
        The largest step target the host sends [steps] (``syringe.max_steps``).
    step_width : int
        The firmware's zero-padded step-count width: 4 (earlier firmware) or 6 (newer).
    baudrate : int, optional
        [bit/s]; default the firmware's 115200.
    min_steps : int, optional
        [steps]; default the firmware's floor of 10.

    Returns
    -------
    dict
        ``request`` and ``reply`` (the bytes, as text), ``request_bytes``, ``reply_bytes``,
        ``bits_per_exchange``, ``baudrate``, ``exchange_s`` [s] and ``link_limit_hz``
        [exchanges/s].

    Raises
    ------
    ParameterError
        ``baudrate`` or ``step_width`` not a positive integer.
    ValueError, TypeError
        ``max_steps``/``min_steps`` the protocol refuses.
    """

    from bellowpair.firmware_host.protocol import (BAUDRATE, FIRMWARE_MIN_STEPS, MAX_MILLIS_MS,
                                         MIN_PRESSURE_FIELD, LegacyAsciiProtocol, StepReply,
                                         encode_frame)

    baudrate = BAUDRATE if baudrate is None else baudrate
    baudrate = integer("baudrate", baudrate, lambda b: b > 0, "> 0 bit/s")
    step_width = integer("step_width", step_width, lambda w: w > 0, "> 0 digits")
    protocol = LegacyAsciiProtocol(max_steps, min_steps=FIRMWARE_MIN_STEPS
                                   if min_steps is None else min_steps)
    request = protocol.step_request(max_steps)
    # The widest pressure field is the wrapped -32768 (the field is signed 16-bit).
    reply = encode_frame(StepReply(steps=max_steps, pressure_dmbar=MIN_PRESSURE_FIELD,
                                   millis_ms=MAX_MILLIS_MS), step_width=step_width)
    bits = BITS_PER_BYTE * (len(request) + len(reply))
    return {"request": request.decode("ascii"), "reply": reply.decode("ascii"),
            "request_bytes": len(request), "reply_bytes": len(reply),
            "bits_per_exchange": bits, "baudrate": baudrate, "exchange_s": bits / baudrate,
            "link_limit_hz": baudrate / bits}


def _host_loop_config(rate_hz: float):
    """The emulated rig at ``rate_hz``: the watchdog above two periods, the velocity
    filter's cut-off below a fifth of the rate (both as configured where that holds)."""
    from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config

    base = load_config(EMULATED_CONFIG)
    return load_config(base.source, {
        "control.sample_rate_hz": rate_hz,
        "control.start_hold_s": 0.3,  # only the zero offsets need it; keeps runs short
        "safety.watchdog_s": max(base.safety.watchdog_s, 2.0 / rate_hz),
        "filters.velocity_cutoff_hz": min(base.filters.velocity_cutoff_hz, 0.2 * rate_hz),
    })


def _pcts(values) -> dict:
    q = percentiles(values, (50, 99, 100)) or (None, None, None)
    return {"p50_s": q[0], "p99_s": q[1], "max_s": q[2]}


def _host_loop_run(rate_hz: float, control_s: float, workdir: Path,
                   variant: str = "earlier") -> dict:
    """One real-time run of the host loop on the pty rig emulator; per-cycle figures of its
    control phase (see the module docstring)."""
    import csv

    from bellowpair.firmware_host.clock import MonotonicClock
    from bellowpair.firmware_host.emulator.plant import make_rig_emulator
    from bellowpair.firmware_host.emulator.firmware import VARIANTS
    from bellowpair.firmware_host.loop import CycleRecord, HostLoop
    from bellowpair.firmware_host.position import CallablePosition
    from bellowpair.firmware_host.protocol import StepReply, encode_frame
    from bellowpair.firmware_host.rig import Rig
    from bellowpair.firmware_host.runlog import RunLog

    class TimedRunLog(RunLog):
        """The real run log; each write (format, flush, fsync) timed on perf_counter."""

        spans: list

        def write(self, row):
            t0 = time.perf_counter()
            super().write(row)
            self.spans.append((t0, time.perf_counter()))

    config = _host_loop_config(rate_hz)
    reads = []  # perf_counter at each position read: the first thing a cycle does

    emu = make_rig_emulator(config, boot_s=0.02, stable_ms=150, variant=variant).start()
    clock = MonotonicClock()

    def read_position():
        reads.append(time.perf_counter())
        return emu.position_m()

    log_path = workdir / f"host_loop_{rate_hz:g}Hz.csv"
    wall0 = time.perf_counter()
    try:
        with Rig(config, position=CallablePosition(read_position, clock.now),
                 ports=list(emu.ports.values()), discovery=_DISCOVERY,
                 calibration_timeout_s=5.0) as rig:
            log = TimedRunLog(log_path, CycleRecord.extra_columns(), overwrite=True,
                              units=CycleRecord.standard_units(config), metadata={
                "config": config.as_dict(), "controller": "energy_shaping",
                "bench": {"rate_hz": rate_hz, "variant": variant}})
            log.spans = []
            result = HostLoop(config, rig.pumps, rig.position, clock=rig.clock, log=log,
                              initial=rig.initial, duration_s=control_s).run()
    finally:
        emu.stop()
    wall_s = time.perf_counter() - wall0

    with open(log_path, newline="") as f:
        rows = list(csv.DictReader(f))
    n = len(rows)
    if not (n == result.cycles == len(log.spans) and len(reads) >= n):
        raise RuntimeError(f"bench: host loop at {rate_hz:g} Hz: {n} log rows, "
                           f"{result.cycles} cycles, {len(log.spans)} timed writes and "
                           f"{len(reads)} position reads do not line up")
    # Row k's overrun flag says cycle k-1 ended late; the last cycle's is only counted.
    flags = [int(r["overrun"]) for r in rows]
    late = flags[1:] + [max(0, result.overruns - sum(flags))]
    control = [k for k, r in enumerate(rows) if r["phase"] == "control"]
    compute = [float(rows[k]["compute"]) for k in control]
    io = [float(rows[k]["io"]) for k in control]
    write = [log.spans[k][1] - log.spans[k][0] for k in control]
    busy = [log.spans[k][1] - reads[k] for k in control]
    other = [b - c - i - w for b, c, i, w in zip(busy, compute, io, write)]
    overruns = sum(late[k] for k in control)
    step_width = VARIANTS[variant].step_width
    # The bytes of each pump's exchanges, rebuilt from the logged targets and raw fields.
    request_bytes = [len(_request(config, int(rows[k][f"steps{j}_target"])))
                     for k in control for j in (1, 2)]
    reply_bytes = [len(encode_frame(StepReply(steps=int(rows[k][f"steps{j}"]),
                                              pressure_dmbar=int(rows[k][f"p{j}_raw_dmbar"]),
                                              millis_ms=int(rows[k][f"millis{j}_ms"])),
                                    step_width=step_width))
                   for k in control for j in (1, 2)]
    exchange_bytes = [a + b for a, b in zip(request_bytes, reply_bytes)]
    parts = {"compute": _pcts(compute), "io": _pcts(io), "log_write": _pcts(write),
             "other": _pcts(other)}
    return {
        "rate_hz": rate_hz, "period_s": 1.0 / rate_hz, "status": result.status,
        "message": result.message, "control_s": control_s, "wall_s": wall_s,
        "cycles": result.cycles, "overruns": result.overruns,
        "control_cycles": len(control), "control_overruns": overruns,
        "overrun_fraction": overruns / len(control) if control else None,
        "sustained": (result.status == "completed" and bool(control)
                      and overruns / len(control) < MAX_OVERRUN_FRACTION),
        "compute_p50_s": parts["compute"]["p50_s"], "compute_p99_s": parts["compute"]["p99_s"],
        "busy": _pcts(busy), "parts": parts,
        "dominant": max(parts, key=lambda p: parts[p]["p50_s"] or 0.0),
        "exchange_bytes_median": percentile(exchange_bytes, 50),
        "reply_bytes_median": percentile(reply_bytes, 50),
    }


def _request(config, steps: int) -> bytes:
    """The bytes of the step request the host sends for ``steps`` on ``config``'s rig."""
    from bellowpair.firmware_host.protocol import LegacyAsciiProtocol

    syr = config.syringe
    return LegacyAsciiProtocol(syr.max_steps, min_steps=syr.min_steps).step_request(steps)


def _bench_host_loop(quick: bool, workdir: Path, extension_ns: float) -> dict:
    import logging

    from bellowpair.firmware_host.emulator.firmware import VARIANTS

    variant = "earlier"
    config = _host_loop_config(PAPER_RATE_HZ)

    link = serial_link_limit(config.syringe.max_steps,
                             step_width=VARIANTS[variant].step_width,
                             min_steps=config.syringe.min_steps)

    def control_s(rate):  # ~1,000 cycles (0.1 % resolution), 3-6 s of real time
        return 1.5 if quick else min(6.0, max(3.0, 1000.0 / rate))

    # Every overrun is a warning of the loop's: counted here, not printed by the hundred.
    quiet = logging.getLogger("bellowpair.firmware_host")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        paper = _host_loop_run(PAPER_RATE_HZ, 3.0 if quick else 20.0, workdir, variant)
        if paper["status"] != "completed" or not paper["control_cycles"]:
            raise RuntimeError(f"bench: the host loop at the paper's {PAPER_RATE_HZ} Hz did "
                               f"not complete on the emulator: {paper['message']}")
        runs = [paper]
        for rate in (QUICK_SWEEP_RATES_HZ if quick else SWEEP_RATES_HZ):
            runs.append(_host_loop_run(rate, control_s(rate), workdir, variant))
            if not runs[-1]["sustained"]:
                break
        for _ in range(0 if quick else 2):
            ok = [r["rate_hz"] for r in runs if r["sustained"]]
            lo = max(ok) if ok else PAPER_RATE_HZ
            bad = [r["rate_hz"] for r in runs if not r["sustained"] and r["rate_hz"] > lo]
            if not bad:
                break
            hi = min(bad)
            mid = float(round(math.sqrt(lo * hi)))
            if not lo < mid < hi:
                break
            runs.append(_host_loop_run(mid, control_s(mid), workdir, variant))
    finally:
        quiet.setLevel(level)

    runs.sort(key=lambda r: r["rate_hz"])
    ok = [r["rate_hz"] for r in runs if r["sustained"]]
    max_rate = max(ok) if ok else None
    above = [r["rate_hz"] for r in runs if not r["sustained"] and r["rate_hz"] > (max_rate or 0)]
    period = 1.0 / PAPER_RATE_HZ
    typical_bits = BITS_PER_BYTE * paper["exchange_bytes_median"]  # one pump's exchange
    return {
        "compute_p50_s": paper["compute_p50_s"], "compute_p99_s": paper["compute_p99_s"],
        "max_rate_hz": max_rate,
        "first_rate_not_sustained_hz": min(above) if above else None,
        "link_limit_hz": link["link_limit_hz"],
        "link": link,
        "link_limit_typical_hz": link["baudrate"] / typical_bits,
        "typical_exchange_bytes": typical_bits / BITS_PER_BYTE,
        "paper_rate_hz": PAPER_RATE_HZ, "paper_period_s": period,
        "compute_p50_over_paper_period": paper["compute_p50_s"] / period,
        "compute_p99_over_paper_period": paper["compute_p99_s"] / period,
        "busy_p99_over_paper_period": paper["busy"]["p99_s"] / period,
        "compute_p50_over_controller_step": paper["compute_p50_s"] / (1e-9 * extension_ns),
        "max_rate_over_paper_rate": max_rate / PAPER_RATE_HZ if max_rate else None,
        "max_rate_over_link_limit": max_rate / link["link_limit_hz"] if max_rate else None,
        "link_limit_over_paper_rate": link["link_limit_hz"] / PAPER_RATE_HZ,
        "dominant": paper["dominant"],
        # The emulator holds each reply back for its time on the wire (the request it
        # reads at once): the part of io that a real 115200-baud line would take too.
        "reply_wire_s": BITS_PER_BYTE * paper["reply_bytes_median"] / link["baudrate"],
        "io_p50_over_reply_wire": paper["parts"]["io"]["p50_s"] / (
            BITS_PER_BYTE * paper["reply_bytes_median"] / link["baudrate"]),
        "paper_rate": paper,
        "sweep": [{k: r[k] for k in ("rate_hz", "status", "control_cycles", "control_overruns",
                                     "overrun_fraction", "sustained", "compute_p50_s",
                                     "compute_p99_s", "busy", "dominant", "message")}
                  for r in runs],
        "max_overrun_fraction": MAX_OVERRUN_FRACTION,
        "variant": variant,
        "emulator": "pty rig emulator in real time (firmware threads and physics in this "
                    "process); logs fsync'ed under the output's folder",
    }


def _compiler_version() -> str:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        return "none"
    return subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[0]


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _wall(cmd, repeats: int) -> list:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, text=True)
        out.append(time.perf_counter() - t0)
    return out


#: The models of the per-N figures: (label, file relative to model/).
BENCH_MODELS = (("N=1 single_piston", "examples/single_piston.toml"),
                ("N=2 paper_bellows", "paper_bellows.toml"),
                ("N=3 three_on_one_axis", "examples/three_on_one_axis.toml"))


def _controller_state(ctl) -> tuple:
    """A controller input inside ``ctl``'s envelope: (x, xdot, P_1..P_N, F_hat, x_star)."""
    x = ctl.envelope.x
    mid = 0.5 * (x.low + x.high)
    n = len(ctl.input_names) - 4
    return (mid + 0.1 * (x.high - x.low), 4.0e-4, *(1.0e3 - 700.0 * j for j in range(n)),
            0.02, mid)


def _bench_models(exe: str, quick: bool, workdir: Path, installed_ns: float,
                  extra_models=()) -> dict:
    """``generate`` and ``verify`` wall time for N = 1, 2, 3 (the CLI, as a user runs it),
    and the controller call time of a model built on demand against the installed one.

    The on-demand model is a copy of the paper's file under another name: the same C, built
    by :mod:`bellowpair.extensions` into ``workdir`` and loaded by path, so the ratio says
    whether loading by path costs anything (it should not: same code, same call path).
    """
    from . import compiled, extensions
    from bellowpair.model import GAIN_PRESETS
    from bellowpair.model.modelfile import PAPER_MODEL, load_model

    gains = GAIN_PRESETS["simulation"]
    calls, reps = 200_000 // (20 if quick else 1), 3 if quick else 7
    saved = os.environ.get(extensions.BUILD_DIR_ENV)
    os.environ[extensions.BUILD_DIR_ENV] = str(workdir / "build")
    try:
        rows = []
        models = [(label, PAPER_MODEL.parent / rel) for label, rel in BENCH_MODELS]
        models += [(f"--model {Path(p).name}", Path(p)) for p in extra_models]
        for label, path in models:
            gen = _wall([exe, "generate", "--model", str(path), "--out",
                         str(workdir / "gen" / path.stem)], 1 if quick else 3)
            ver = [] if quick else _wall([exe, "verify", "--model", str(path), "--out",
                                          str(workdir / "verify" / path.stem)], 1)
            model = load_model(path)
            is_paper = path.read_bytes() == PAPER_MODEL.read_bytes()
            ctl = compiled.Controller(None, gains, model=None if is_paper else model)
            step = _stats(_timeit(ctl.eval, calls, reps, state=_controller_state(ctl)))
            rows.append({"model": label, "n_actuators": model.n_actuators,
                         "generate_s": percentile(gen, 50),
                         "verify_s": percentile(ver, 50) if ver else None,
                         "controller_ns": step["median"],
                         "extension": "installed" if is_paper else "built on demand"})
        copy = workdir / "paper_copy.toml"
        copy.write_text(PAPER_MODEL.read_text().replace('name = "paper_bellows"',
                                                        'name = "paper_copy"', 1))
        t0 = time.perf_counter()
        ctl = compiled.Controller(None, gains, model=load_model(copy))
        build_s = time.perf_counter() - t0
    finally:
        if saved is None:
            os.environ.pop(extensions.BUILD_DIR_ENV, None)
        else:
            os.environ[extensions.BUILD_DIR_ENV] = saved
    on_demand = _stats(_timeit(ctl.eval, calls, reps))
    return {"per_model": rows, "on_demand_build_s": build_s,
            "on_demand_controller_ns": on_demand["median"],
            "installed_controller_ns": installed_ns,
            "on_demand_over_installed": on_demand["median"] / installed_ns}


def run_bench(repo: Path = Path("."), out: Path = Path("build/bench.json"), quick: bool = False,
              models=()):
    """Run every benchmark and write ``out`` (JSON); return the result dict (the command
    prints it with :func:`format_table`).  ``models``: model files measured beside
    :data:`BENCH_MODELS` (``bench --model FILE``)."""
    import casadi

    from . import compiled
    from bellowpair.codegen.functions import build
    from bellowpair.codegen.registry import by_name
    from bellowpair.model import GAIN_PRESETS, PhysicalParams, param_vector

    phys, gains = PhysicalParams(), GAIN_PRESETS["simulation"]
    params = param_vector(phys, gains)
    # Other work on the machine shows in the real-time figures: say how much there was.
    load_1min = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    scale = 20 if quick else 1
    reps = 3 if quick else 7

    ctl = compiled.Controller(phys, gains)
    ext_eval = ctl.eval
    ext = _timeit(ext_eval, 200_000 // scale, reps)
    laws = _bench_laws(phys, gains, scale, reps, _stats(ext)["median"])

    f = build(by_name("controller"))
    dm_params = casadi.DM(params)
    cas = _timeit(f, 5_000 // scale, reps, extra=(dm_params,))

    py_law = _plain_python_law(phys, gains)
    # Same numbers from the three paths before any of them is timed against the others.
    ref = ext_eval(*STATE)
    for name, got in (("casadi", [float(v) for v in f(*STATE, dm_params)]),
                      ("python", py_law(*STATE))):
        for a, b in zip(ref, got):
            if not math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-300):
                raise RuntimeError(f"bench: {name} path disagrees with the extension: {got} "
                                   f"vs {ref}")
    py = _timeit(py_law, 20_000 // scale, reps)

    with tempfile.TemporaryDirectory() as tmp:
        raw = _raw_c(repo, params, STATE, 2_000_000 // scale, reps, Path(tmp))

        exe = str(Path(sys.executable).parent / "bellowpair")
        gen_s = _wall([exe, "generate", "--out", str(Path(tmp) / "gen")], 1 if quick else 3)
        simulation = _bench_simulation(phys, gains, quick)
        batch = _bench_batch(quick)
        ver_s = [] if quick else _wall([exe, "verify", "--out", str(Path(tmp) / "v")], 1)
        models = _bench_models(exe, quick, Path(tmp) / "models", _stats(ext)["median"],
                               models)

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # The host loop's logs go to the output's disk, as a rig's would: fsync is part of a cycle.
    with tempfile.TemporaryDirectory(dir=out.parent, prefix="bench-host-loop-") as tmp:
        host_loop = _bench_host_loop(quick, Path(tmp), _stats(ext)["median"])

    step = {"extension": _stats(ext), "casadi": _stats(cas), "python": _stats(py),
            "raw_c": _stats(raw)}
    result = {
        "controller_step": {
            "extension_ns": step["extension"]["median"],
            "casadi_ns": step["casadi"]["median"],
            "python_ns": step["python"]["median"],
            "raw_c_ns": step["raw_c"]["median"],
            "casadi_over_extension": step["casadi"]["median"] / step["extension"]["median"],
            "python_over_extension": step["python"]["median"] / step["extension"]["median"],
            "extension_over_raw_c": step["extension"]["median"] / step["raw_c"]["median"],
            "detail": step,
            "laws": laws,
        },
        "simulation": simulation,
        "batch": batch,
        "toolchain": {
            "generate_s": percentile(gen_s, 50),
            "verify_s": percentile(ver_s, 50),
        },
        "models": models,
        "host_loop": host_loop,
        "machine": {
            "cpu": _cpu_model(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "casadi": casadi.__version__,
            "numpy": np.__version__,
            "compiler": _compiler_version(),
            "load_average_1min": load_1min,
        },
        "quick": quick,
    }
    write_atomic(out, json.dumps(result, indent=2, sort_keys=True) + "\n")
    return result


def _bench_laws(phys, gains, scale: int, reps: int, shipped_ns: float) -> dict:
    """Every control law of the extension, one call each at :data:`STATE` (the
    co-contraction laws with their default inputs), against the shipped law's call timed in
    the same run."""
    from . import compiled
    from bellowpair.model.controller import LAW_INPUT_DEFAULTS, LAW_INPUTS

    out = {}
    for law in compiled.Controller.FUNCTION_OF_LAW:
        c = compiled.Controller(phys, gains, law=law)
        extra = tuple(LAW_INPUT_DEFAULTS[name] for name, _unit in LAW_INPUTS[law])
        stats = _stats(_timeit(c.eval, 200_000 // scale, reps, extra=extra))
        out[law] = {"ns": stats["median"], "over_shipped": stats["median"] / shipped_ns,
                    "inputs": dict(zip((n for n, _ in LAW_INPUTS[law]), extra))}
    return out


def format_table(result) -> str:
    d = result["controller_step"]["detail"]
    ext = d["extension"]["median"]
    rows = [("path", "median", "p10-p90 (or as named)", "ratio")]
    for key, label in (("raw_c", "controller step: raw generated C (floor)"),
                       ("extension", "controller step: extension (Controller.eval)"),
                       ("casadi", "controller step: CasADi Function from Python"),
                       ("python", "controller step: plain Python (lambdify)")):
        s = d[key]
        rows.append((label, f"{s['median']:.0f} ns", f"{s['p10']:.0f}-{s['p90']:.0f} ns",
                     f"{s['median'] / ext:.2f} x extension"))
    for law, row in result["controller_step"].get("laws", {}).items():
        rows.append((f"controller step, law {law}: extension", f"{row['ns']:.0f} ns", "",
                     f"{row['over_shipped']:.2f} x shipped"))
    sm, bt = result["simulation"], result["batch"]
    rows.append(("Fig. 2 F2 20 s: C Dormand-Prince (fast path)", f"{sm['fast_s'] * 1e3:.2f} ms",
                 f"{sm['fast_p10_p90_s'][0] * 1e3:.2f}-{sm['fast_p10_p90_s'][1] * 1e3:.2f} ms",
                 f"{sm['speedup']:.0f} x faster"))
    rows.append(("Fig. 2 F2 20 s: solve_ivp + CasADi Function (baseline)",
                 f"{sm['baseline_s']:.3f} s", "", "1"))
    rows.append((f"batch: {bt['n']} plants +-10 %, {bt['workers']} threads",
                 f"{bt['seconds']:.2f} s", "",
                 f"settled {bt['settled_fraction']:.1%}, worst {bt['worst_final_error_m']:.2g} m"))
    ms = bt["mismatch_study"]
    rows.append((f"mismatch study: {ms['n']} plants, nominal controller",
                 f"{ms['seconds']:.2f} s", "",
                 f"settled {ms['settled_fraction']:.1%}, failed {ms['failed']}"))
    tc = result["toolchain"]
    rows.append(("toolchain: bellowpair generate", f"{tc['generate_s']:.2f} s", "", ""))
    if tc["verify_s"] is not None:
        rows.append(("toolchain: bellowpair verify", f"{tc['verify_s']:.2f} s", "", ""))
    md = result["models"]
    for row in md["per_model"]:
        verify = "" if row["verify_s"] is None else f"verify {row['verify_s']:.1f} s"
        rows.append((f"model {row['model']}: bellowpair generate --model",
                     f"{row['generate_s']:.2f} s", verify,
                     f"controller step {row['controller_ns']:.0f} ns ({row['extension']})"))
    rows.append(("controller step: a model built on demand (the paper's C, loaded by path)",
                 f"{md['on_demand_controller_ns']:.0f} ns",
                 f"built in {md['on_demand_build_s']:.2f} s",
                 f"{md['on_demand_over_installed']:.2f} x installed"))
    rows += _host_loop_rows(result["host_loop"])
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    m = result["machine"]
    lines = [f"{m['cpu']}, {m['cores']} cores; Python {m['python']}, CasADi {m['casadi']}, "
             f"NumPy {m['numpy']}, {m['compiler']}"
             + (f"; load average {m['load_average_1min']:.2f} at the start"
                if m.get("load_average_1min") is not None else "")]
    lines += ["  ".join(r[i].ljust(widths[i]) for i in range(4)) for r in rows]
    return "\n".join(lines)


def _ms(seconds) -> str:
    return "n/a" if seconds is None else f"{seconds * 1e3:.2f} ms"


def _host_loop_rows(hl) -> list:
    """The host loop's rows of the table (see :func:`_bench_host_loop`)."""
    pr = hl["paper_rate"]
    at = f"host loop at {hl['paper_rate_hz']:g} Hz"
    period_ms = f"{hl['paper_period_s'] * 1e3:.0f} ms"
    rows = [(f"{at}: compute per control cycle", _ms(pr["compute_p50_s"]),
             f"p99 {_ms(pr['compute_p99_s'])}",
             f"p50 {hl['compute_p50_over_paper_period']:.2%}, p99 "
             f"{hl['compute_p99_over_paper_period']:.2%} of the {period_ms} period; "
             f"{hl['compute_p50_over_controller_step']:.0f} x controller step")]
    for key, label in (("io", "exchange with both pumps (io)"),
                       ("log_write", "log write (flush + fsync)"),
                       ("other", "rest (reply checks, log row)")):
        part = pr["parts"][key]
        note = "dominant" if key == hl["dominant"] else ""
        if key == "io":
            note = ", ".join(filter(None, (note, f"{hl['io_p50_over_reply_wire']:.1f} x the "
                                           f"reply's {_ms(hl['reply_wire_s'])} on the wire")))
        rows.append((f"{at}: {label}", _ms(part["p50_s"]), f"p99 {_ms(part['p99_s'])}", note))
    rows.append((f"{at}: whole cycle (position read to log written)",
                 _ms(pr["busy"]["p50_s"]), f"p99 {_ms(pr['busy']['p99_s'])}",
                 f"p99 {hl['busy_p99_over_paper_period']:.1%} of the period"))
    for run in hl["sweep"]:
        frac = run["overrun_fraction"]
        verdict = ("sustained" if run["sustained"] else
                   "not sustained" if run["status"] == "completed" else run["status"])
        rows.append((f"host loop at {run['rate_hz']:g} Hz: overrun fraction "
                     f"({run['control_cycles']} control cycles)",
                     "n/a" if frac is None else f"{frac:.2%}",
                     f"cycle p50-p99 {_ms(run['busy']['p50_s'])}-{_ms(run['busy']['p99_s'])}",
                     verdict))
    mr = hl["max_rate_hz"]
    rows.append((f"host loop: highest rate with < {hl['max_overrun_fraction']:.0%} overruns "
                 f"({hl['variant']} firmware, pty emulator)",
                 "none" if mr is None else f"{mr:g} Hz", "",
                 "" if mr is None else f"{hl['max_rate_over_paper_rate']:.1f} x the paper's "
                 f"{hl['paper_rate_hz']:g} Hz; {hl['max_rate_over_link_limit']:.2f} x link limit"))
    ln = hl["link"]
    rows.append((f"serial link limit: {ln['request_bytes']} + {ln['reply_bytes']} bytes at "
                 f"{ln['baudrate']} baud (worst case)", f"{ln['link_limit_hz']:.0f} Hz",
                 f"typical {hl['link_limit_typical_hz']:.0f} Hz "
                 f"({hl['typical_exchange_bytes']:.0f} bytes)",
                 f"{hl['link_limit_over_paper_rate']:.1f} x the paper's rate"))
    return rows
