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
  real time against the rig emulator on real pseudo-terminals, in a process of its own as
  a rig's pumps are (the earlier firmware, which answers as soon as it has read a request;
  the newer one answers only on its 20.83 Hz tick).  Per control cycle: ``compute`` (the
  loop's own column: position, filters, controller, step mapping), ``io`` (the exchange
  with both pumps), the log write (what :meth:`~bellowpair.firmware_host.runlog.RunLog.write`
  costs the cycle: with the writer thread the row's check and queueing, without it the
  formatting, write and fsync) and ``busy`` (the cycle from its position read to the end of
  its log write), as p50 and p99.  At the paper's rate (20.84 Hz) on the generated C cycle
  and, in the same run, on the Python cycle with every row fsync'ed (the loop before issue
  16); at :data:`COMPARE_RATE_HZ` every combination of the two (:data:`PATHS`), and the
  emulator in this process; then a sweep of higher rates and a bisection between the
  highest rate with fewer than 1 % overruns and the lowest with more; the overrun fraction
  of every rate tried.  And the generated cycle's call alone, back to back and after a
  48 ms sleep (cold caches).  And where one pump's exchange goes, by the host's times and
  the emulator's own (:func:`_exchange_parts`): the host's part (its write, its read after
  the reply was written), the modelled rig's (the bytes on the wire; the firmware's
  answer) and the emulator's (its process late on that model), at the paper's rate and at
  :data:`COMPARE_RATE_HZ`, with what made the slowest 1 % of exchanges slow.  And the live
  page's CPU holding a few rows and a long run's whole window (:func:`_page_cpu_by_rows`).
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


def _cc() -> str | None:
    """The C compiler the bench builds its harnesses with (``cc``, else ``gcc``), or None."""
    return shutil.which("cc") or shutil.which("gcc")


def _raw_c(repo: Path, params, state, n: int, repeats: int, workdir: Path) -> list:
    cc = _cc()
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


# ------------------------------------------------------------------------ sweeps on Dask

#: The sweep benchmark's spec: Fig. 2's 20 s closed loop (F2, x* = 1 mm) over a Latin
#: hypercube of gains and a damping factor.
SWEEP_BENCH_SPEC = """[sweep]
sampling = "random"
points = {points}
seed = 1
duration_s = 20.0
chunk_size = 200
[axes]
k_p = [0.5, 8.0]
alpha = [1.0, 25.0]
R_factor = [0.8, 1.2]
"""


#: The sweep benchmark's sizes: ``quick -> (points of the scaling runs, of the large run)``.
SWEEP_BENCH_POINTS = {False: (10_000, 100_000), True: (2000, 10_000)}


def _steady_points_per_s(out_dir: Path, workers: int):
    """Points per second once every worker has started (its first chunk written): the
    chunks' write times, the ``workers``-th to the last (None with too few chunks)."""
    import pyarrow.parquet as pq

    from bellowpair.sweep.engine import POINTS_DIR

    files = list((out_dir / POINTS_DIR).glob("chunk-*.parquet"))
    stamped = sorted((f.stat().st_mtime_ns, f) for f in files)
    if len(stamped) <= workers + 1:
        return None
    later = stamped[workers:]
    points = sum(pq.read_metadata(f).num_rows for _t, f in later)
    span = (stamped[-1][0] - stamped[workers - 1][0]) / 1e9
    return points / span if span > 0 else None


def _bench_sweep(quick: bool, workdir: Path) -> dict:
    """``bellowpair sweep``'s engine on this machine: points per second on 1 and 2 embedded
    workers (the same points; the 1-worker run twice, its faster kept), the engine's
    overhead against today's threads path (the same per-point function mapped by a
    ThreadPoolExecutor of 1 thread over the same points, in this process), and a large sweep
    of Fig. 2-length simulations on 2 workers with each worker's resident memory over it."""
    from concurrent.futures import ThreadPoolExecutor

    from bellowpair.sweep.engine import read_worker_memory, run_sweep
    from bellowpair.sweep.points import point_runner
    from bellowpair.sweep.sampling import point_values
    from bellowpair.sweep.spec import load_spec

    def spec_of(points, name):
        path = workdir / f"{name}.toml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(SWEEP_BENCH_SPEC.format(points=points))
        return load_spec(path)

    n, big_n = SWEEP_BENCH_POINTS[quick]
    spec = spec_of(n, "scaling")
    runs, steady = {}, {}
    for workers, tag in ((1, "1a"), (2, "2"), (1, "1b")):
        runs[tag] = run_sweep(spec, workdir / f"scaling-{tag}", workers=workers).seconds
        steady[tag] = _steady_points_per_s(workdir / f"scaling-{tag}", workers)
    one, two = min(runs["1a"], runs["1b"]), runs["2"]
    steady_one = max((v for k, v in steady.items() if k != "2" and v), default=None)
    # Today's threads path on the same points: the same per-point function, one thread.
    began = time.perf_counter()
    run = point_runner(spec)
    values = point_values(spec, range(n))
    names = spec.axis_names
    with ThreadPoolExecutor(max_workers=1) as pool:
        list(pool.map(lambda i: run({k: values[k][i] for k in names}), range(n)))
    threads = time.perf_counter() - began
    big = run_sweep(spec_of(big_n, "large"), workdir / "large", workers=2)
    memory = read_worker_memory(workdir / "large")
    per_worker = [{"chunks": len(rows), "first_rss_mb": rows[0][1] / 1e6,
                   "max_rss_mb": max(r for _c, r in rows) / 1e6,
                   "last_rss_mb": rows[-1][1] / 1e6} for rows in memory.values()]
    return {"points": n, "one_worker_s": one, "two_workers_s": two,
            "one_worker_points_per_s": n / one, "two_workers_points_per_s": n / two,
            "scaling_2_over_1": one / two, "threads_one_thread_s": threads,
            "overhead_over_threads": one / threads - 1.0,
            # Once the workers run (their start -- a process, its imports, the model --
            # left out): the engine's own cost per point, and the scaling of the work.
            "steady_one_worker_points_per_s": steady_one,
            "steady_two_workers_points_per_s": steady["2"],
            "steady_scaling_2_over_1": (steady["2"] / steady_one
                                        if steady["2"] and steady_one else None),
            "steady_overhead_over_threads": (n / threads / steady_one - 1.0
                                             if steady_one else None),
            "large_points": big_n, "large_s": big.seconds,
            "large_points_per_s": big.points_per_s, "large_workers": per_worker,
            "runs_s": runs}


# ------------------------------------------------------------------------ the host loop

#: The paper's sample rate [Hz] (Section IV-B): the newer firmware's 20.83 Hz tick.
PAPER_RATE_HZ = 20.84
#: A rate is sustained when fewer than this fraction of its control cycles overrun.
MAX_OVERRUN_FRACTION = 0.01
#: Rates tried in order after the paper's [Hz]; the sweep stops at the first one not
#: sustained, then bisects (geometrically) between it and the highest one sustained.
SWEEP_RATES_HZ = (50.0, 100.0, 200.0, 300.0, 400.0)
QUICK_SWEEP_RATES_HZ = (100.0, 400.0)
#: The rate at which the cycle's paths and the log's modes are compared side by side [Hz]:
#: the issue's goal (0.8 x the link limit).
COMPARE_RATE_HZ = 300.0
#: The paths compared at :data:`COMPARE_RATE_HZ`: name -> ``_host_loop_run`` keywords.  The
#: first is the default; "python, fsync each row" is the loop before issue 16.
PATHS = {
    "C cycle, log thread": {},
    "Python cycle, log thread": {"cycle": "python"},
    "C cycle, fsync each row": {"log_fsync_s": 0.0},
    "Python cycle, fsync each row": {"cycle": "python", "log_fsync_s": 0.0},
    "C cycle, log thread, emulator in this process": {"apart": False},
}
QUICK_PATHS = ("C cycle, log thread", "Python cycle, fsync each row")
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


def _host_loop_overrides(base, rate_hz: float) -> dict:
    return {
        "control.sample_rate_hz": rate_hz,
        "control.start_hold_s": 0.3,  # only the zero offsets need it; keeps runs short
        "safety.watchdog_s": max(base.safety.watchdog_s, 2.0 / rate_hz),
        "filters.velocity_cutoff_hz": min(base.filters.velocity_cutoff_hz, 0.2 * rate_hz),
    }


def _host_loop_config(rate_hz: float):
    """The emulated rig at ``rate_hz``: the watchdog above two periods, the velocity
    filter's cut-off below a fifth of the rate (both as configured where that holds)."""
    from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config

    base = load_config(EMULATED_CONFIG)
    return load_config(base.source, _host_loop_overrides(base, rate_hz))


def _apart_emulator(rate_hz: float, variant: str, conn, shared) -> None:
    """The child process of :class:`_ApartEmulator`: the pty rig emulator, its ports sent
    back over ``conn``, its position published into ``shared`` (a seqlock: ``[seq, t_s,
    x_m]``) every 0.5 ms until ``conn`` says stop; then its pumps' reads and writes
    (:meth:`~bellowpair.firmware_host.emulator.pty_rig.RigEmulator.timing`)."""
    from bellowpair.firmware_host.emulator.plant import make_rig_emulator

    config = _host_loop_config(rate_hz)
    emu = make_rig_emulator(config, boot_s=0.02, stable_ms=150, variant=variant).start()
    try:
        conn.send(dict(emu.ports))
        while not conn.poll(0.0005):
            t_s, x_m = emu.position_m()
            shared[0] += 1.0  # odd: being written
            shared[1], shared[2] = t_s, x_m
            shared[0] += 1.0
    finally:
        emu.stop()
    conn.send(emu.timing())


class _ApartEmulator:
    """The pty rig emulator in a process of its own, as a rig's pumps are: its firmware
    threads and physics do not share the host loop's interpreter (and its GIL).  The ports
    are the child's ptys; the position is the child's, read from shared memory (a tracker's
    latest frame), timestamped on the system-wide monotonic clock."""

    def __init__(self, rate_hz: float, variant: str):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._shared = ctx.RawArray("d", 3)
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_apart_emulator, daemon=True,
                                 args=(rate_hz, variant, child, self._shared))
        self._proc.start()
        if not self._conn.poll(60.0):
            self.stop()
            raise RuntimeError("bench: the emulator process did not start within 60 s")
        self.ports = self._conn.recv()
        self._timing: dict = {}  # the pumps' reads and writes, once stopped

    def timing(self) -> dict:
        """As :meth:`RigEmulator.timing
        <bellowpair.firmware_host.emulator.pty_rig.RigEmulator.timing>`, once stopped."""
        return self._timing

    def position_m(self) -> tuple:
        shared = self._shared
        while True:
            seq = shared[0]
            t_s, x_m = shared[1], shared[2]
            if seq == shared[0] and not int(seq) % 2 and seq > 0:
                return t_s, x_m

    def stop(self) -> None:
        try:
            self._conn.send("stop")
            if self._conn.poll(10.0):
                self._timing = self._conn.recv()
        except (OSError, ValueError, EOFError):
            pass
        self._proc.join(10.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()


def _pcts(values) -> dict:
    q = percentiles(values, (50, 99, 100)) or (None, None, None)
    return {"p50_s": q[0], "p99_s": q[1], "max_s": q[2]}


#: The parts of one pump's exchange (:func:`_exchange_parts`), by whose they are: the
#: host's (ours); the modelled rig's (the bytes' time on a 115200-baud line and the
#: firmware's own time to answer, 0 for the earlier firmware: what a real rig takes too);
#: the emulator's (its process late on that model).
EXCHANGE_PARTS = {
    "host_write": "host", "emulator_read": "emulator", "request_wire": "modelled",
    "answer": "modelled", "reply_wire": "modelled", "reply_write": "emulator",
    "host_read": "host"}
EXCHANGE_OWNERS = ("host", "modelled", "emulator")


class _TimedPumps:
    """Each pump's step requests timed on the monotonic clock (the emulator's too): when
    :meth:`~bellowpair.firmware_host.transport.SerialTransport.send_step` began and
    returned (the request written), and when
    :meth:`~bellowpair.firmware_host.transport.SerialTransport.receive_step` returned (the
    reply read and parsed).  The pumps' own methods, wrapped on the instances."""

    def __init__(self, pumps):
        self.sent = {p.key: [] for p in pumps.values()}
        self.received = {p.key: [] for p in pumps.values()}
        for pump in pumps.values():
            self._wrap(pump)

    def _wrap(self, pump) -> None:
        send, receive = pump.send_step, pump.receive_step
        sent, received = self.sent[pump.key], self.received[pump.key]

        def send_step(steps, timeout_s=0.5):
            t0 = time.monotonic()
            request = send(steps, timeout_s)
            sent.append((t0, time.monotonic()))
            return request

        def receive_step(request):
            reply = receive(request)
            received.append(time.monotonic())
            return reply

        pump.send_step, pump.receive_step = send_step, receive_step


def _exchange_parts(timed: _TimedPumps, timing: dict, cycles, byte_time_s: float) -> dict:
    """Where each pump's exchange of the ``cycles`` (indices) goes, from the host's times
    (``timed``) and the emulator's reads and writes (``timing``,
    :attr:`~bellowpair.firmware_host.emulator.firmware.LegacyFirmwareEmulator.timing`),
    all on the monotonic clock.  One exchange, from the request's write to its reply
    read, is, in :data:`EXCHANGE_PARTS`' order: the host's write call; the emulator's
    read of it after that call returned (below 0 when it read before); the request's
    time on the modelled wire; the firmware's answer starting after the request arrived
    (modelled); the reply's time on the wire; the emulator's write after the reply's
    last byte was due (its thread late); the host's read after that write (the pty, the
    host's wake-up, pyserial, the parser; the second pump's reply waits for the first's
    to be read).

    Returns
    -------
    dict
        ``parts``: p50, p99 and max of each part [s]; ``by``: the same of each owner's
        sum (:data:`EXCHANGE_OWNERS`) and of the whole exchange (``total``); ``tail``: over
        the slowest 1 % of exchanges (total above its p99), each owner's mean above its
        median [s]: what made them slow; ``exchanges``: how many.
    """
    import bisect

    rows = []
    for key, sent in timed.sent.items():
        received = timed.received[key]
        reads = [r for r in timing.get(key, ()) if r[0] == "read"]
        writes = [w for w in timing.get(key, ()) if w[0] == "write"]
        read_s, due_s = [r[1] for r in reads], [w[1] for w in writes]
        for k in cycles:
            (t0, t1), got = sent[k], received[k]
            i = bisect.bisect_left(read_s, t0)
            mine = reads[i:bisect.bisect_left(read_s, got)]
            if not mine:
                raise RuntimeError(f"bench: pump {key}'s request of cycle {k} is not among "
                                   "the emulator's reads")
            arrives = max(r[2] for r in mine)
            j = bisect.bisect_right(due_s, arrives)
            if j == len(writes) or writes[j][2] > got:
                raise RuntimeError(f"bench: pump {key}'s reply of cycle {k} is not among "
                                   "the emulator's writes")
            _, due, written, n = writes[j]
            wire = n * byte_time_s
            rows.append({"host_write": t1 - t0, "emulator_read": mine[0][1] - t1,
                         "request_wire": arrives - mine[0][1], "answer": due - wire - arrives,
                         "reply_wire": wire, "reply_write": written - due,
                         "host_read": got - written})
    if not rows:
        return {"exchanges": 0}
    by = {owner: [sum(r[p] for p, o in EXCHANGE_PARTS.items() if o == owner) for r in rows]
          for owner in EXCHANGE_OWNERS}
    by["total"] = [sum(r.values()) for r in rows]
    cut = percentile(by["total"], 99)
    slow = [i for i, t in enumerate(by["total"]) if t > cut]
    tail = {owner: (float(np.mean([v[i] for i in slow])) - percentile(v, 50) if slow else None)
            for owner, v in by.items()}
    return {"exchanges": len(rows),
            "parts": {p: _pcts([r[p] for r in rows]) for p in EXCHANGE_PARTS},
            "by": {owner: _pcts(v) for owner, v in by.items()},
            "tail": tail}


#: How long the bench lets an opened page settle before its run starts [s].
PAGE_SETTLE_S = 2.0


class _OpenPage:
    """A log's live page open in a headless Chromium (``bellowpair watch`` in its own
    process, the browser in its own), as a user keeps it open: loaded, ``ready(browser)``
    true (waited for up to ``ready_s``), then :data:`PAGE_SETTLE_S` more; not the
    browser's start-up.
    ``page_rate_hz``: as :class:`~bellowpair.watch.server.WatchProcess`.  Closed with
    :meth:`close`."""

    def __init__(self, log_path, ready, page_rate_hz, ready_s: float):
        from bellowpair.watch import browser as pages
        from bellowpair.watch.server import WatchProcess

        self._pages = pages
        self.watcher = WatchProcess(log_path, page_rate_hz=page_rate_hz)
        self.browser = None
        try:
            url = self.watcher.start()
            self.browser = pages.open_browser()
            self.browser.get(url)
            pages.poll(lambda: ready(self.browser), bool, ready_s)
            time.sleep(PAGE_SETTLE_S)
        except BaseException:
            self.close()
            raise

    def cpu_s(self) -> float:
        """The CPU the page's processes (server, driver, browser: every one) have used so
        far, user and system [s]."""
        pages = self._pages
        return pages.cpu_s([self.watcher.proc.pid]
                           + pages.descendants(self.browser.service.process.pid))

    def rows(self, at_least: int, timeout_s: float = 10.0) -> int | None:
        """The log's newest row the page holds, once it is ``at_least`` (or the timeout)."""
        pages = self._pages
        return pages.poll(lambda: pages.page_rows(self.browser),
                          lambda n: n is not None and n >= at_least, timeout_s)

    def close(self) -> None:
        if self.browser is not None:
            self.browser.quit()
        self.watcher.stop()


def _host_loop_run(rate_hz: float, control_s: float, workdir: Path,
                   variant: str = "earlier", *, cycle: str = "compiled",
                   log_fsync_s: float = 0.1, apart: bool = True, page: bool = False,
                   page_rate_hz: float | None = None) -> dict:
    """One real-time run of the host loop on the pty rig emulator; per-cycle figures of its
    control phase (see the module docstring).  ``cycle``: ``control.cycle``;
    ``log_fsync_s``: ``safety.log_fsync_interval_s`` (0: every row fsync'ed in its cycle);
    ``apart``: the emulator in a process of its own (else in this one, its threads beside
    the loop's); ``page``: the run's live page open in a headless Chromium while it runs
    (``bellowpair watch`` in its own process, the browser in its own), showing at most
    ``page_rate_hz`` rows per second (None: the page's default; 0: every row)."""
    import csv

    from bellowpair.firmware_host.clock import MonotonicClock
    from bellowpair.firmware_host.config import load_config
    from bellowpair.firmware_host.emulator.plant import make_rig_emulator
    from bellowpair.firmware_host.emulator.firmware import VARIANTS
    from bellowpair.firmware_host.loop import CycleRecord, HostLoop
    from bellowpair.firmware_host.position import CallablePosition
    from bellowpair.firmware_host.protocol import BAUDRATE, StepReply, encode_frame
    from bellowpair.firmware_host.rig import Rig
    from bellowpair.firmware_host.runlog import RunLog

    class TimedRunLog(RunLog):
        """The real run log; each write (format, then the writer's queue, or write and
        fsync) timed on perf_counter."""

        spans: list

        def write(self, row):
            t0 = time.perf_counter()
            super().write(row)
            self.spans.append((t0, time.perf_counter()))

    base = _host_loop_config(rate_hz)
    config = load_config(base.source, {**_host_loop_overrides(base, rate_hz),
                                       "control.cycle": cycle,
                                       "safety.log_fsync_interval_s": log_fsync_s})
    reads = []  # perf_counter at each position read: the first thing a cycle does

    emu = (_ApartEmulator(rate_hz, variant) if apart else
           make_rig_emulator(config, boot_s=0.02, stable_ms=150, variant=variant).start())
    clock = MonotonicClock()

    def read_position():
        reads.append(time.perf_counter())
        return emu.position_m()

    log_path = workdir / (f"host_loop_{rate_hz:g}Hz_{cycle}_fsync{log_fsync_s:g}s"
                          f"{'_apart' if apart else ''}{'_page' if page else ''}"
                          f"{'_every_row' if page and page_rate_hz == 0 else ''}.csv")
    opened = None
    page_rows = page_cpu = None
    wall0 = time.perf_counter()
    try:
        if page:
            from bellowpair.watch.browser import page_status
            from bellowpair.watch.page import PAGE_RATE_HZ

            def first_news(browser):  # its stream on, its first news shown
                status = page_status(browser)
                return bool(status) and not status.startswith("connecting")

            opened = _OpenPage(log_path, first_news, PAGE_RATE_HZ if page_rate_hz is None
                               else (page_rate_hz or None), 30.0)
            page_cpu = (opened.cpu_s(), time.perf_counter())
        with Rig(config, position=CallablePosition(read_position, clock.now),
                 ports=list(emu.ports.values()), discovery=_DISCOVERY,
                 calibration_timeout_s=5.0) as rig:
            log = TimedRunLog(log_path, CycleRecord.extra_columns(), overwrite=True,
                              units=CycleRecord.standard_units(config), metadata={
                "config": config.as_dict(), "controller": "energy_shaping",
                "bench": {"rate_hz": rate_hz, "variant": variant, "cycle": cycle,
                          "log_fsync_s": log_fsync_s, "apart": apart}},
                fsync_interval_s=log_fsync_s)
            log.spans = []
            timed = _TimedPumps(rig.pumps)
            result = HostLoop(config, rig.pumps, rig.position, clock=rig.clock, log=log,
                              initial=rig.initial, duration_s=control_s).run()
        if opened is not None:  # the page followed the run: its rows reach the log's
            # The page's CPU over the run (server and browser, every process), in cores.
            page_cpu = (opened.cpu_s() - page_cpu[0]) / (time.perf_counter() - page_cpu[1])
            page_rows = opened.rows(result.cycles)
    finally:
        emu.stop()
        timing = emu.timing()
        if opened is not None:
            opened.close()
    wall_s = time.perf_counter() - wall0

    with open(log_path, newline="") as f:
        rows = list(csv.DictReader(f))
    n = len(rows)
    requests = sorted({len(v) for v in timed.sent.values()}
                      | {len(v) for v in timed.received.values()})
    if not (n == result.cycles == len(log.spans) and len(reads) >= n and requests == [n]):
        raise RuntimeError(f"bench: host loop at {rate_hz:g} Hz: {n} log rows, "
                           f"{result.cycles} cycles, {len(log.spans)} timed writes, "
                           f"{len(reads)} position reads and {requests} exchanges per pump "
                           "do not line up")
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
    exchange = _exchange_parts(timed, timing, control, BITS_PER_BYTE / BAUDRATE)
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
        "page_rows": page_rows, "page_cpu_cores": page_cpu, "exchange": exchange,
    }


def _page_runs(runs, paper, control_s, workdir, variant, quick) -> dict:
    """The paper's rate and the highest sustained one again, with the run's live page open
    in a headless browser: the overrun fractions beside the same rates' without it (those
    of ``runs``), or why not measured (no Chromium).  At the highest rate also with the
    page showing every row (``--page-rate-hz 0``; at the paper's rate it does anyway)."""
    from bellowpair.watch.browser import available
    from bellowpair.watch.page import PAGE_RATE_HZ

    missing = available()
    if missing:
        return {"measured": False, "why": f"no {missing}"}
    sustained = [r for r in runs if r["sustained"] and r["rate_hz"] != PAPER_RATE_HZ]
    top = max(sustained, key=lambda r: r["rate_hz"]) if sustained else None
    out = {"measured": True, "rates": []}
    for closed in filter(None, (paper, top)):
        rate = closed["rate_hz"]
        seconds = closed["control_s"]
        opened = _host_loop_run(rate, seconds, workdir, variant, page=True)
        every = None
        if rate > PAGE_RATE_HZ:
            every = _host_loop_run(rate, seconds, workdir, variant, page=True, page_rate_hz=0)
            every = {k: every[k] for k in ("overrun_fraction", "control_cycles", "sustained",
                                            "status", "page_rows", "cycles",
                                            "page_cpu_cores")}
        out["rates"].append({
            "open_every_row": every,
            "rate_hz": rate, "control_s": seconds,
            "closed": {k: closed[k] for k in ("overrun_fraction", "control_cycles",
                                              "sustained")},
            "open": {k: opened[k] for k in ("overrun_fraction", "control_cycles",
                                            "sustained", "status", "page_rows", "cycles",
                                            "page_cpu_cores")},
            "open_compute_p99_s": opened["compute_p99_s"],
            "closed_compute_p99_s": closed["compute_p99_s"]})
    return out


def _page_cpu_by_rows(workdir: Path, quick: bool) -> dict:
    """The live page's CPU (server, driver and browser, every process; in cores) while a
    paper-rate loop's rows (20.84 a second) come into a log that already holds a few rows,
    or a long run's whole window (:data:`~bellowpair.watch.page.WINDOW_ROWS`: 29 min of
    it); no loop running.  What a long run's page costs its machine, beside a short run's
    (the bench's page runs are short); or why not measured (no Chromium)."""
    from bellowpair.firmware_host.loop import CycleRecord
    from bellowpair.firmware_host.runlog import RunLog
    from bellowpair.watch import browser as pages
    from bellowpair.watch.page import PAGE_RATE_HZ, WINDOW_ROWS

    missing = pages.available()
    if missing:
        return {"measured": False, "why": f"no {missing}"}
    seconds = 3.0 if quick else 15.0
    out = {"measured": True, "rows_per_s": PAPER_RATE_HZ, "seconds": seconds, "runs": []}
    for held in (100, 3_000 if quick else WINDOW_ROWS):
        path = workdir / f"page_holding_{held}_rows.csv"
        with RunLog(path, CycleRecord.extra_columns(), overwrite=True,
                    fsync_interval_s=0.1) as log:

            def write(i):  # a settling loop's row, a step now and then, as far as it goes
                row = {c: 0.0 for c in log.columns}
                row.update(t=i / PAPER_RATE_HZ, x=1e-3 * ((i // 500) % 2) + 1e-5 * (i % 17),
                           x_star=1e-3 * ((i // 500) % 2), P1=1500.0 + i % 23,
                           P2=-500.0 - i % 19, F_tilde=0.4, F_hat=0.3,
                           period=1 / PAPER_RATE_HZ, steps1=i % 400, steps1_target=i % 400 + 1,
                           steps2=400 - i % 400, steps2_target=400 - i % 400,
                           phase="control", overrun=int(i % 1000 == 7))
                log.write(row)
                while log.rows_written < i - 128:  # the writer's queue holds 256
                    time.sleep(0.001)

            for i in range(held):
                write(i)
            opened = _OpenPage(path, lambda b: (pages.page_rows(b) or 0) >= held,
                               PAGE_RATE_HZ, 60.0)
            try:
                cpu0, t0 = opened.cpu_s(), time.perf_counter()
                i = held
                while time.perf_counter() - t0 < seconds:
                    write(i)
                    i += 1
                    time.sleep(max(0.0, t0 + (i - held) / PAPER_RATE_HZ
                                   - time.perf_counter()))
                cores = (opened.cpu_s() - cpu0) / (time.perf_counter() - t0)
                shown = opened.rows(i)
            finally:
                opened.close()
        out["runs"].append({"held_rows": held, "rows": i, "page_rows": shown, "cores": cores})
    short, long = out["runs"]
    out["long_over_short"] = long["cores"] / short["cores"]
    return out


def _cold_cycle(n: int) -> dict:
    """The generated cycle's call (the extension's ``eval`` of ``bp_cycle`` at a loop's
    state) back to back and after a 48 ms sleep, as the paper's loop calls it: on a machine
    whose caches another process or a hypervisor reuses while the loop sleeps, the second
    is what a slow loop pays."""
    from .compiled import Cycle

    f = Cycle()
    state = dict.fromkeys(f.input_names, 0.0)
    state.update(x=1e-3, t_src=1.0, new_sample=1.0, d_started=1.0, d_t_prev=0.952,
                 d_x_prev=1e-3, tau_v=0.8, P1_abs=1.0e5 + 200.0, P2_abs=1.0e5 - 150.0,
                 P1_zero=1.0e5, P2_zero=1.0e5, pf_started=1.0, pf_on=1.0, tau_p=0.3,
                 dt=0.048, x_star=1e-3, steps1_prev=400.0, steps2_prev=400.0,
                 gain_form=1.0, k_U=6.0, T=0.048, S=1.5e-4, steps_per_m=4e5, min_steps=10.0,
                 max_steps=2526.0, max_move=62.0, x_lo=-3.75e-3, x_hi=3.75e-3, P_lo=-1e5,
                 P_hi=2e5)
    args = [state[name] for name in f.input_names]
    f.eval(*args)
    out = {}
    clock = time.perf_counter
    for label, gap_s, busy in (("back_to_back", 0.0, False), ("after_48ms", 0.048, False),
                               ("after_48ms_busy", 0.048, True)):
        spans = []
        for _ in range(n):
            if busy:  # awake all along: the caches are not lost to the sleep
                end = clock() + gap_s
                while clock() < end:
                    pass
            elif gap_s:
                time.sleep(gap_s)
            t0 = clock()
            f.eval(*args)
            spans.append(clock() - t0)
        out[label] = _pcts(spans)
    return out


GAPS_C = r"""
/* Reads the monotonic clock in a loop for argv[1] seconds; prints every gap between two
   readings longer than argv[2] seconds: "start_s length_s", start from the first reading. */
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double now_s(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + 1e-9 * (double)ts.tv_nsec;
}

int main(int argc, char **argv) {
    double seconds = argc > 1 ? atof(argv[1]) : 2.0, floor_s = argc > 2 ? atof(argv[2]) : 5e-6;
    static double start[200000], length[200000];
    long n = 0;
    double t0 = now_s(), prev = t0, end = t0 + seconds;
    for (;;) {
        double t = now_s();
        if (t - prev > floor_s && n < 200000) { start[n] = prev - t0; length[n] = t - prev; n++; }
        prev = t;
        if (t > end) break;
    }
    for (long k = 0; k < n; k++) printf("%.9f %.9f\n", start[k], length[k]);
    return 0;
}
"""

#: The window whose chance of meeting one of the machine's own interruptions the bench
#: reports: the compute goal's 50 us.
GAP_WINDOW_S = 50e-6


def _machine_gaps(workdir: Path, seconds: float = 2.0) -> dict:
    """This machine's own interruptions: a C loop that only reads the clock, for
    ``seconds``; how often it loses the CPU for more than 5, 20 and 50 us (the timer
    tick, other tenants, the hypervisor), and the chance that a :data:`GAP_WINDOW_S` window
    of work meets a gap over 20 us: the floor under the p99 of any work that long here."""
    cc = _cc()
    if cc is None:
        return {"measured": False, "why": "no C compiler"}
    src, exe = workdir / "bench_gaps.c", workdir / "bench_gaps"
    src.write_text(GAPS_C)
    subprocess.run([cc, "-std=c99", "-O2", str(src), "-o", str(exe)], check=True,
                   capture_output=True, text=True)
    proc = subprocess.run([str(exe), repr(seconds), "5e-6"], capture_output=True, text=True,
                          check=True)
    gaps = [tuple(map(float, line.split())) for line in proc.stdout.splitlines()]
    big = [(a, n) for a, n in gaps if n > 20e-6]
    # A window [w, w + W] meets a gap (a, n) when a - W < w < a + n: the union of those.
    hit, reach = 0.0, -math.inf
    for a, n in big:
        lo, hi = max(a - GAP_WINDOW_S, reach), a + n
        hit += max(0.0, hi - lo)
        reach = max(reach, hi)
    return {"measured": True, "seconds": seconds,
            "gaps_over_5us_per_s": len(gaps) / seconds,
            "gaps_over_20us_per_s": len(big) / seconds,
            "gaps_over_50us_per_s": sum(1 for _, n in gaps if n > 50e-6) / seconds,
            "lost_fraction": sum(n for _, n in gaps) / seconds,
            "longest_s": max((n for _, n in gaps), default=0.0),
            "window_s": GAP_WINDOW_S, "window_hit_fraction": hit / seconds}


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
        # The loop before issue 16 at the same rate: the Python cycle, every row fsync'ed.
        paper_python = _host_loop_run(PAPER_RATE_HZ, 3.0 if quick else 20.0, workdir, variant,
                                      cycle="python", log_fsync_s=0.0)
        compare = {name: _host_loop_run(COMPARE_RATE_HZ, control_s(COMPARE_RATE_HZ), workdir,
                                        variant, **PATHS[name])
                   for name in (QUICK_PATHS if quick else PATHS)}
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
        page = _page_runs(runs, paper, control_s, workdir, variant, quick)
    finally:
        quiet.setLevel(level)
    cold = _cold_cycle(20 if quick else 200)
    gaps = _machine_gaps(workdir, 0.5 if quick else 2.0)
    page_by_rows = _page_cpu_by_rows(workdir, quick)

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
        "paper_rate_python": paper_python,
        "compute_python_p50_s": paper_python["compute_p50_s"],
        "compute_python_p99_s": paper_python["compute_p99_s"],
        "compute_p99_python_over_c": paper_python["compute_p99_s"] / paper["compute_p99_s"],
        "log_write_thread": paper["parts"]["log_write"],
        "log_write_inline": paper_python["parts"]["log_write"],
        "compare_rate_hz": COMPARE_RATE_HZ,
        "compare": {name: {k: r[k] for k in ("status", "control_cycles", "control_overruns",
                                             "overrun_fraction", "sustained", "busy",
                                             "parts", "exchange")}
                    for name, r in compare.items()},
        # Where one pump's exchange goes, at the paper's rate and on the default path at
        # the compare rate: the host's part, the modelled rig's, the emulator's.
        "exchange": {"paper_rate": paper["exchange"],
                     "compare_rate": compare[next(iter(PATHS))]["exchange"]},
        "cold_cycle": cold,
        "machine_gaps": gaps,
        "page": page,
        "page_by_rows": page_by_rows,
        "sweep": [{k: r[k] for k in ("rate_hz", "status", "control_cycles", "control_overruns",
                                     "overrun_fraction", "sustained", "compute_p50_s",
                                     "compute_p99_s", "busy", "dominant", "message")}
                  for r in runs],
        "max_overrun_fraction": MAX_OVERRUN_FRACTION,
        "variant": variant,
        "emulator": "pty rig emulator in real time, in a process of its own (firmware "
                    "threads and physics); logs fsync'ed under the output's folder",
    }


def _compiler_version() -> str:
    cc = _cc()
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


#: The benchmark's parts, in the order :func:`run_bench` runs them (its progress).
BENCH_PARTS = ("controller step", "raw C", "generate", "simulation", "batch", "sweep",
               "verify", "models", "host loop")


def run_bench(repo: Path = Path("."), out: Path = Path("build/bench.json"), quick: bool = False,
              models=(), progress=None):
    """Run every benchmark and write ``out`` (JSON); return the result dict (the command
    prints it with :func:`format_table`).  ``models``: model files measured beside
    :data:`BENCH_MODELS` (``bench --model FILE``).  ``progress``: called as
    ``progress(done, total)`` with the parts of :data:`BENCH_PARTS` done."""
    done = [0]

    def part_done():
        done[0] += 1
        if progress is not None:
            progress(done[0], len(BENCH_PARTS))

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
    part_done()

    with tempfile.TemporaryDirectory() as tmp:
        raw = _raw_c(repo, params, STATE, 2_000_000 // scale, reps, Path(tmp))
        part_done()
        exe = str(Path(sys.executable).parent / "bellowpair")
        gen_s = _wall([exe, "generate", "--out", str(Path(tmp) / "gen")], 1 if quick else 3)
        part_done()
        simulation = _bench_simulation(phys, gains, quick)
        part_done()
        batch = _bench_batch(quick)
        part_done()
        sweep = _bench_sweep(quick, Path(tmp) / "sweep")
        part_done()
        ver_s = [] if quick else _wall([exe, "verify", "--out", str(Path(tmp) / "v")], 1)
        part_done()
        models = _bench_models(exe, quick, Path(tmp) / "models", _stats(ext)["median"],
                               models)
        part_done()

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # The host loop's logs go to the output's disk, as a rig's would: fsync is part of a cycle.
    with tempfile.TemporaryDirectory(dir=out.parent, prefix="bench-host-loop-") as tmp:
        host_loop = _bench_host_loop(quick, Path(tmp), _stats(ext)["median"])
    part_done()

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
        "sweep": sweep,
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
    sw = result.get("sweep")
    if sw:
        rows.append((f"sweep: {sw['points']} points (Fig. 2 length), 1 embedded worker",
                     f"{sw['one_worker_s']:.1f} s", f"{sw['one_worker_points_per_s']:.0f} "
                     "points/s", f"{sw['overhead_over_threads']:+.1%} over 1 thread"))
        rows.append((f"sweep: {sw['points']} points, 2 embedded workers",
                     f"{sw['two_workers_s']:.1f} s", f"{sw['two_workers_points_per_s']:.0f} "
                     "points/s", f"{sw['scaling_2_over_1']:.2f} x 1 worker"))
        rows.append((f"sweep: {sw['points']} points, today's threads path (1 thread)",
                     f"{sw['threads_one_thread_s']:.1f} s", "", "1"))
        if sw.get("steady_scaling_2_over_1"):
            rows.append(("sweep, workers started: 1 / 2 workers",
                         f"{sw['steady_one_worker_points_per_s']:.0f} / "
                         f"{sw['steady_two_workers_points_per_s']:.0f} points/s", "",
                         f"{sw['steady_scaling_2_over_1']:.2f} x; "
                         f"{sw['steady_overhead_over_threads']:+.1%} over 1 thread"))
        mem = ", ".join(f"{w['first_rss_mb']:.0f}->{w['last_rss_mb']:.0f} MB "
                        f"(max {w['max_rss_mb']:.0f})" for w in sw["large_workers"])
        rows.append((f"sweep: {sw['large_points']} points, 2 embedded workers",
                     f"{sw['large_s']:.1f} s", f"{sw['large_points_per_s']:.0f} points/s",
                     f"worker memory {mem}"))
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


def _us(seconds) -> str:
    return "n/a" if seconds is None else f"{seconds * 1e6:.0f} us"


def _host_loop_rows(hl) -> list:
    """The host loop's rows of the table (see :func:`_bench_host_loop`)."""
    from bellowpair.watch.page import PAGE_RATE_HZ

    pr = hl["paper_rate"]
    at = f"host loop at {hl['paper_rate_hz']:g} Hz"
    period_ms = f"{hl['paper_period_s'] * 1e3:.0f} ms"
    pp = hl["paper_rate_python"]
    rows = [(f"{at}: compute per control cycle (C cycle)", _us(pr["compute_p50_s"]),
             f"p99 {_us(pr['compute_p99_s'])}",
             f"p50 {hl['compute_p50_over_paper_period']:.2%}, p99 "
             f"{hl['compute_p99_over_paper_period']:.2%} of the {period_ms} period; "
             f"{hl['compute_p50_over_controller_step']:.0f} x controller step"),
            (f"{at}: compute per control cycle (Python cycle, same run)",
             _us(pp["compute_p50_s"]), f"p99 {_us(pp['compute_p99_s'])}",
             f"p99 {hl['compute_p99_python_over_c']:.1f} x the C cycle's"),
            (f"{at}: log write on the cycle's path (writer thread)",
             _us(hl["log_write_thread"]["p50_s"]), f"p99 {_us(hl['log_write_thread']['p99_s'])}",
             "row checked, values queued; formatted, written, fsync'ed every 0.1 s by the "
             "thread"),
            (f"{at}: log write on the cycle's path (fsync every row)",
             _us(hl["log_write_inline"]["p50_s"]), f"p99 {_us(hl['log_write_inline']['p99_s'])}",
             "formatted, written and fsync'ed in the cycle (the loop before issue 16)")]
    page = hl.get("page") or {}
    if page.get("measured"):
        for r in page["rates"]:
            op, cl = r["open"], r["closed"]
            rows.append((f"host loop at {r['rate_hz']:g} Hz: overruns with the live page open "
                         f"/ closed", f"{op['overrun_fraction']:.2%} / "
                         f"{cl['overrun_fraction']:.2%}",
                         f"compute p99 {_us(r['open_compute_p99_s'])} / "
                         f"{_us(r['closed_compute_p99_s'])}",
                         f"the page reached row {op['page_rows']} of {op['cycles']}; "
                         f"the page used {op['page_cpu_cores']:.2f} cores"))
            every = r.get("open_every_row")
            if every:
                rows.append((f"host loop at {r['rate_hz']:g} Hz: overruns with the page "
                             f"showing every row", f"{every['overrun_fraction']:.2%}", "",
                             f"--page-rate-hz 0 (default {PAGE_RATE_HZ:g} rows/s); "
                             f"{every['page_cpu_cores']:.2f} cores"))
    elif page:
        rows.append(("host loop with the live page open", "not measured", "", page["why"]))
    by_rows = hl.get("page_by_rows") or {}
    if by_rows.get("measured"):
        short, long = by_rows["runs"]
        rows.append((f"the live page's CPU, holding {short['held_rows']} / "
                     f"{long['held_rows']} rows", f"{short['cores']:.2f} / "
                     f"{long['cores']:.2f} cores", f"{by_rows['long_over_short']:.1f} x",
                     f"{by_rows['rows_per_s']:g} rows/s more for {by_rows['seconds']:g} s, "
                     "every one shown; no loop running"))
    cold = hl["cold_cycle"]
    rows.append(("bp_cycle through the extension: back to back / after a 48 ms sleep",
                 f"{_us(cold['back_to_back']['p50_s'])} / {_us(cold['after_48ms']['p50_s'])}",
                 f"p99 {_us(cold['back_to_back']['p99_s'])} / {_us(cold['after_48ms']['p99_s'])}",
                 "the same call, cold caches after the sleep (this machine)"))
    rows.append(("bp_cycle through the extension: after a 48 ms busy wait",
                 _us(cold["after_48ms_busy"]["p50_s"]),
                 f"p99 {_us(cold['after_48ms_busy']['p99_s'])}",
                 "awake all along (no sleep): what the caches lose to the machine alone"))
    gaps = hl.get("machine_gaps") or {}
    if gaps.get("measured"):
        rows.append(("this machine's own interruptions: a C loop reading the clock",
                     f"{gaps['gaps_over_20us_per_s']:.0f} gaps/s over 20 us",
                     f"{gaps['gaps_over_50us_per_s']:.0f}/s over 50 us; longest "
                     f"{_us(gaps['longest_s'])}",
                     f"{gaps['lost_fraction']:.2%} of the time lost; a "
                     f"{_us(gaps['window_s'])} window meets one over 20 us "
                     f"{gaps['window_hit_fraction']:.1%} of the time"))
    for name, run in hl["compare"].items():
        parts = run["parts"]
        frac = run["overrun_fraction"]
        rows.append((f"host loop at {hl['compare_rate_hz']:g} Hz, {name}",
                     "n/a" if frac is None else f"{frac:.2%} overruns",
                     f"compute p99 {_us(parts['compute']['p99_s'])}, log p99 "
                     f"{_us(parts['log_write']['p99_s'])}, io p50 {_ms(parts['io']['p50_s'])}",
                     "sustained" if run["sustained"] else "not sustained"))
    for key, label in (("io", "exchange with both pumps (io)"),
                       ("log_write", "log write (to the writer thread)"),
                       ("other", "rest (reply checks, log row)")):
        part = pr["parts"][key]
        note = "dominant" if key == hl["dominant"] else ""
        if key == "io":
            note = ", ".join(filter(None, (note, f"{hl['io_p50_over_reply_wire']:.1f} x the "
                                           f"reply's {_ms(hl['reply_wire_s'])} on the wire")))
        rows.append((f"{at}: {label}", _ms(part["p50_s"]), f"p99 {_ms(part['p99_s'])}", note))
    for where, rate in (("paper_rate", hl["paper_rate_hz"]),
                        ("compare_rate", hl["compare_rate_hz"])):
        ex = hl["exchange"][where]
        if not ex.get("exchanges"):
            continue
        by, tail = ex["by"], ex["tail"]
        rows.append((f"host loop at {rate:g} Hz: one pump's exchange, host / modelled rig / "
                     "emulator", " / ".join(_us(by[o]["p50_s"]) for o in EXCHANGE_OWNERS),
                     "p99 " + " / ".join(_us(by[o]["p99_s"]) for o in EXCHANGE_OWNERS),
                     f"whole {_ms(by['total']['p50_s'])} (p99 {_ms(by['total']['p99_s'])}); "
                     "its slowest 1 % above the medians: "
                     + " / ".join(_us(tail[o]) for o in EXCHANGE_OWNERS)))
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
