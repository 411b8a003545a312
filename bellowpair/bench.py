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
- ``toolchain``: wall time of ``bellowpair generate`` and ``bellowpair verify``.

Not measured yet: the host-loop budget (it needs the rig host loop, issue 4).
"""

from __future__ import annotations

import json
import math
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["run_bench", "HARNESS_C"]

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


def _timeit(fn, n: int, repeats: int, extra=()) -> list:
    """ns per call of ``fn(*STATE, *extra)`` over ``n`` calls, per run (after a warm-up).

    The call is compiled as a direct call with local names (``timeit``), so that what is
    measured is the call itself, not argument unpacking or a lambda around it.
    """
    import timeit

    names = ["a", "b", "c", "d", "e", "g"] + [f"x{i}" for i in range(len(extra))]
    env = dict(zip(names, (*STATE, *extra)), fn=fn)
    timer = timeit.Timer(f"fn({', '.join(names)})", globals=env)
    timer.timeit(min(n, 1000))
    return [1e9 * t / n for t in timer.repeat(repeats, n)]


def _stats(samples) -> dict:
    q = np.percentile(samples, [10, 50, 90])
    return {"median": float(q[1]), "p10": float(q[0]), "p90": float(q[2]),
            "n_repeats": len(samples)}


def _plain_python_law(phys, gains):
    """The shipped law as plain Python (sympy.lambdify, math module, CSE)."""
    from dataclasses import asdict
    from types import SimpleNamespace

    import sympy as sp

    from .model import controller as ctl
    from .model.backend import sympy_backend
    from .model.plant import mass

    be = sympy_backend()
    prm = SimpleNamespace(**asdict(phys), **asdict(gains))  # numeric, like a script's constants
    x, xdot, P1, P2, F_hat, x_star, p = (be.sym(n) for n in
                                         ("x", "xdot", "P1", "P2", "F_hat", "x_star", "p"))
    U1, U2 = ctl.control_law(x, p, P1, P2, F_hat, x_star, prm, be)
    exprs = [U1, U2, ctl.observer_rate(x, p, P1, P2, F_hat, prm, be),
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

    from . import _bellowpair
    from .codegen.functions import build
    from .codegen.registry import by_name
    from .model import Envelope, param_vector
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
    fast_s, base_s = statistics.median(fast_times), statistics.median(base_times)
    diff = np.abs(y_fast - y_base)
    return {
        "fast_s": fast_s, "baseline_s": base_s, "speedup": base_s / fast_s,
        "final_state_diff": dict(zip(("x", "p", "P1", "P2", "F_hat"), map(float, diff))),
        "final_state_diff_max_over_atol": float(np.max(diff / np.asarray(_ATOL))),
        "nfev": {"fast": int(nfev_fast), "baseline": int(nfev_base)},
        "rtol": rtol, "atol": list(_ATOL),
        "fast_p10_p90_s": [float(np.percentile(fast_times, 10)),
                           float(np.percentile(fast_times, 90))],
    }


def _bench_batch(quick: bool) -> dict:
    from .sim import SimConfig, robustness_batch

    config = SimConfig(engine="c", output_dt=0.01, max_steps=200_000)
    matched = robustness_batch(100 if quick else 1000, config=config, mismatch=False)
    mismatched = robustness_batch(20 if quick else 200, config=config, mismatch=True)
    return dict(matched, mismatch_study=mismatched)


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


def run_bench(repo: Path = Path("."), out: Path = Path("build/bench.json"), quick: bool = False):
    """Run every benchmark, print the table, write ``out``; return the result dict."""
    import casadi

    from . import compiled
    from .codegen.functions import build
    from .codegen.registry import by_name
    from .model import GAIN_PRESETS, PhysicalParams, param_vector

    phys, gains = PhysicalParams(), GAIN_PRESETS["simulation"]
    params = param_vector(phys, gains)
    scale = 20 if quick else 1
    reps = 3 if quick else 7

    ctl = compiled.Controller(phys, gains)
    ext_eval = ctl.eval
    ext = _timeit(ext_eval, 200_000 // scale, reps)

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
        },
        "simulation": simulation,
        "batch": batch,
        "toolchain": {
            "generate_s": statistics.median(gen_s),
            "verify_s": statistics.median(ver_s) if ver_s else None,
        },
        "not_measured": {
            "host_loop": "needs the host loop and rig emulator (issue 4)",
        },
        "machine": {
            "cpu": _cpu_model(),
            "cores": os.cpu_count(),
            "python": platform.python_version(),
            "casadi": casadi.__version__,
            "numpy": np.__version__,
            "compiler": _compiler_version(),
        },
        "quick": quick,
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")
    print(format_table(result))
    print(f"wrote {out}")
    return result


def format_table(result) -> str:
    d = result["controller_step"]["detail"]
    ext = d["extension"]["median"]
    rows = [("path", "median", "p10-p90", "ratio")]
    for key, label in (("raw_c", "controller step: raw generated C (floor)"),
                       ("extension", "controller step: extension (Controller.eval)"),
                       ("casadi", "controller step: CasADi Function from Python"),
                       ("python", "controller step: plain Python (lambdify)")):
        s = d[key]
        rows.append((label, f"{s['median']:.0f} ns", f"{s['p10']:.0f}-{s['p90']:.0f} ns",
                     f"{s['median'] / ext:.2f} x extension"))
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
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    m = result["machine"]
    lines = [f"{m['cpu']}, {m['cores']} cores; Python {m['python']}, CasADi {m['casadi']}, "
             f"NumPy {m['numpy']}, {m['compiler']}"]
    lines += ["  ".join(r[i].ljust(widths[i]) for i in range(4)) for r in rows]
    return "\n".join(lines)
