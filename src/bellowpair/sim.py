"""Closed-loop simulation of the paper's Section IV-A (Fig. 2), on the compiled functions.

The state is ``(x, p, P1, P2, F_hat)``: the plant of eq. (7), the observer state of eq. (9)
and the control law.  Two engines, same model, same tolerances:

- ``"scipy"``: SciPy's ``solve_ivp`` calling the compiled ``plant``, ``controller`` and
  ``geometry`` functions (the controller sees ``xdot = p/M(x)``, as the rig would);
- ``"c"``: the generated closed-loop vector field ``bp_closed_loop`` integrated in C by the
  extension's Dormand-Prince 5(4) (same error norm and step control as SciPy's RK45): the
  fast path, for the shipped law.

The engine, method and tolerances go into each CSV's companion ``.json``.
"""

from __future__ import annotations

import csv
import io
import os
import time
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bellowpair import _bellowpair
from .compiled import MODEL_HASH, Controller, Geometry, Plant
from .files import write_atomic
from bellowpair.model import GAIN_PRESETS, Envelope, Gains, PhysicalParams, param_vector
from bellowpair.model.errors import EnvelopeError, ParameterError, SimulationError
from bellowpair.model.validate import real

__all__ = ["FORCES", "ENGINES", "ForceLaw", "SimConfig", "SimResult", "simulate",
           "robustness_batch", "perturbed_plant",
           "settling_time", "write_csv", "plot_fig2", "CSV_COLUMNS"]

@dataclass(frozen=True)
class ForceLaw:
    """External force ``F = F_0 + F_x x + F_t tanh(F_v xdot)`` in N (acts in -x in eq. (7)).

    The same four coefficients are inputs of the generated ``bp_closed_loop``.
    """

    F_0: float = 0.0
    F_x: float = 0.0
    F_t: float = 0.0
    F_v: float = 0.0
    doc: str = ""

    def __call__(self, x: float, xdot: float) -> float:
        return self.F_0 + self.F_x * x + self.F_t * math.tanh(self.F_v * xdot)

    @property
    def coefficients(self) -> tuple:
        return (self.F_0, self.F_x, self.F_t, self.F_v)


#: Section IV-A's external forces.
FORCES = {
    "F1": ForceLaw(F_t=5.0, F_v=1.0, doc="F = 5 tanh(xdot) (Coulomb-like friction)"),
    "F2": ForceLaw(F_x=10.0, doc="F = 10 x (compression spring)"),
    "F3": ForceLaw(F_x=-10.0, doc="F = -10 x (tension spring)"),
}

ENGINES = ("scipy", "c")

#: The ``solve_ivp`` methods engine ``"scipy"`` accepts.
SCIPY_METHODS = ("RK45", "RK23", "DOP853", "Radau", "BDF", "LSODA")

#: Header of the simulation CSVs (all SI: s, m, m/s, Pa, Pa, N, N, m^3/s, m^3/s).
CSV_COLUMNS = ("t", "x", "xdot", "P1", "P2", "F_hat", "F_tilde", "U1", "U2")

# Absolute tolerances per state (x m, p kg*m/s, P1 Pa, P2 Pa, F_hat N): the states differ by
# eight orders of magnitude, so one scalar atol would be either useless or ruinous.
_ATOL = (1e-12, 1e-12, 1e-6, 1e-6, 1e-10)


@dataclass(frozen=True)
class SimConfig:
    """One closed-loop run.

    Parameters
    ----------
    x_star : float
        Setpoint, m.  1 mm: the paper does not print it, but F2's reported equilibrium force
        of 0.01 N with ``F = 10 x`` implies it.
    duration : float
        Simulated time, s.
    output_dt : float
        Interval of the output rows, s.
    engine : str
        ``"scipy"`` or ``"c"`` (see the module docstring); ``"c"`` runs the shipped law only.
    plant_phys : PhysicalParams, optional
        The plant's true parameters where they differ from the controller's model ``phys``
        (model mismatch; engine ``"c"`` only).  The envelope is then the plant's.
    method, rtol, atol :
        Integrator settings; ``atol`` per state ``(x, p, P1, P2, F_hat)``; ``method`` names
        the ``solve_ivp`` method (the C engine is always Dormand-Prince 5(4), i.e. RK45).
    law : str
        ``"shipped"`` (default), ``"matching"`` or ``"printed"`` (eq. (16) as printed); see
        :data:`bellowpair.model.controller.LAWS`.
    """

    phys: PhysicalParams = field(default_factory=PhysicalParams)
    gains: Gains = field(default_factory=lambda: GAIN_PRESETS["simulation"])
    law: str = "shipped"
    x_star: float = 1e-3
    duration: float = 20.0
    output_dt: float = 0.005
    method: str = "DOP853"
    rtol: float = 1e-10
    atol: tuple = _ATOL
    initial_state: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    engine: str = "scipy"
    max_steps: int = 10_000_000
    plant_phys: PhysicalParams | None = None

    def __post_init__(self):
        if self.engine not in ENGINES:
            raise ParameterError("SimConfig.engine", self.engine, f"one of {list(ENGINES)}")
        if self.plant_phys is not None and self.engine != "c":
            raise ParameterError("SimConfig.plant_phys", "set", "None with engine 'scipy' "
                                 "(model mismatch runs on engine 'c')")
        if self.engine == "c" and self.law != "shipped":
            raise ParameterError("SimConfig.law", self.law,
                                 "'shipped' with engine 'c' (bp_closed_loop is the shipped "
                                 "law; use engine 'scipy' for the others)")
        if self.engine == "scipy" and self.method not in SCIPY_METHODS:
            raise ParameterError("SimConfig.method", self.method,
                                 f"a solve_ivp method, one of {list(SCIPY_METHODS)}")
        real("SimConfig.duration", self.duration, lambda v: v > 0, "> 0 s")
        real("SimConfig.output_dt", self.output_dt, lambda v: 0 < v <= min(0.01, self.duration),
             "in (0, min(0.01, duration)] s")
        real("SimConfig.rtol", self.rtol, lambda v: 0 < v < 1, "in (0, 1)")


@dataclass
class SimResult:
    """Time series of one run (arrays of equal length, SI units) and its metadata."""

    force: str
    columns: dict
    metadata: dict

    def final(self, name: str) -> float:
        return float(self.columns[name][-1])


def simulate(force, config: SimConfig = SimConfig()) -> SimResult:
    """Integrate the closed loop under ``force`` (a name of :data:`FORCES` or a ForceLaw).

    Raises
    ------
    EnvelopeError
        If the trajectory leaves the validity envelope (the compiled functions check it).
    SimulationError
        If the integrator fails (a ``RuntimeError``).
    """
    if isinstance(force, str):
        if force not in FORCES:
            raise ValueError(f"force = {force!r} is not known: expected one of "
                             f"{sorted(FORCES)} or a ForceLaw")
        name, law = force, FORCES[force]
    else:
        name, law = "custom", force
    ctl = Controller(config.phys, config.gains, law=config.law)
    ctl.envelope.x.check("x_star", config.x_star)
    n_out = int(round(config.duration / config.output_dt)) + 1
    t_eval = np.linspace(0.0, config.duration, n_out)
    if config.engine == "scipy":
        t, states, stats = _integrate_scipy(law, config, ctl, t_eval)
    else:
        t, states, stats = _integrate_c(law, config, ctl, t_eval)
    return _result(name, law, config, ctl, t, states, stats)


def _integrate_scipy(law, config, ctl, t_eval):
    from scipy.integrate import solve_ivp

    plant = Plant(config.phys)
    geom = Geometry(config.phys)
    ctl_eval, plant_eval, geom_eval = ctl.eval, plant.eval, geom.eval
    x_star = config.x_star

    def rhs(_t, y):
        x, p, P1, P2, F_hat = y
        xdot = p / geom_eval(x)[0]
        U1, U2, F_hat_dot, _F_tilde = ctl_eval(x, xdot, P1, P2, F_hat, x_star)
        dx, dp, dP1, dP2 = plant_eval(x, p, P1, P2, U1, U2, law(x, xdot))
        return (dx, dp, dP1, dP2, F_hat_dot)

    sol = solve_ivp(rhs, (0.0, config.duration), list(config.initial_state),
                    method=config.method, t_eval=t_eval, rtol=config.rtol,
                    atol=list(config.atol))
    if not sol.success:
        raise SimulationError(f"solve_ivp ({config.method}) failed: {sol.message}")
    return sol.t, sol.y.T, {"name": "scipy.integrate.solve_ivp", "method": config.method,
                            "nfev": int(sol.nfev)}


_STATE_NAMES = ("x", "p", "P1", "P2", "F_hat")
_STATE_UNITS = ("m", "kg*m/s", "Pa", "Pa", "N")


def _integrate_c(law, config, ctl, t_eval):
    true_phys = config.plant_phys if config.plant_phys is not None else config.phys
    env = Envelope.from_params(true_phys)
    bounds = (env.x.low, env.x.high, env.pressure.low, env.pressure.high)
    plant_params = (None if config.plant_phys is None
                    else param_vector(config.plant_phys, config.gains))
    (status, rows, nfev, naccept, nreject, bad, value, t_bad, t_reached,
     y_reached) = _bellowpair.integrate_closed_loop(
        ctl.params, tuple(config.initial_state), config.x_star, law.coefficients,
        tuple(t_eval), config.rtol, tuple(config.atol), bounds, config.max_steps, plant_params)
    if status == 1:
        b = env.x if bad == 0 else env.pressure if bad in (2, 3) else env.bound("finite")
        raise EnvelopeError(_STATE_NAMES[bad], value, b.low, b.high, _STATE_UNITS[bad],
                            b.low_closed, b.high_closed)
    if status != 0:
        reason = {2: f"a rate became {value!r} at t = {t_bad!r} s", 3: "bp_closed_loop failed",
                  -1: f"more than {config.max_steps} steps",
                  -2: "the step size underflowed (near a stroke end, where A_j = dV_j/dx "
                      "grows without bound, the closed loop becomes infinitely stiff)"}
        state = ", ".join(f"{n}={v:.6g} {u}" for n, v, u in
                          zip(_STATE_NAMES, y_reached, _STATE_UNITS))
        raise SimulationError(f"C integrator stopped at t = {t_reached:.6g} s ({state}): "
                           f"{reason.get(status, f'status {status}')}")
    return t_eval, np.asarray(rows), {"name": "bellowpair C Dormand-Prince 5(4)",
                                      "method": "RK45", "nfev": int(nfev),
                                      "naccept": int(naccept), "nreject": int(nreject)}


def _result(name, law, config, ctl, t, states, stats) -> SimResult:
    # The controller measures the true velocity p/M_true, so the outputs are computed so too.
    true_phys = config.plant_phys if config.plant_phys is not None else config.phys
    geom_eval, ctl_eval = Geometry(true_phys).eval, ctl.eval
    rows = {col: np.empty(len(t)) for col in CSV_COLUMNS}
    rows["t"][:] = t
    for k, (x, p, P1, P2, F_hat) in enumerate(states):
        xdot = p / geom_eval(x)[0]
        U1, U2, _F_hat_dot, F_tilde = ctl_eval(x, xdot, P1, P2, F_hat, config.x_star)
        for col, value in zip(CSV_COLUMNS[1:], (x, xdot, P1, P2, F_hat, F_tilde, U1, U2)):
            rows[col][k] = value
    metadata = {
        "force": name,
        "force_law": law.doc or f"F = {law.F_0!r} + {law.F_x!r} x + {law.F_t!r} tanh("
                                f"{law.F_v!r} xdot)",
        "force_coefficients": dict(zip(("F_0", "F_x", "F_t", "F_v"), law.coefficients)),
        "x_star_m": config.x_star,
        "duration_s": config.duration,
        "output_dt_s": config.output_dt,
        "initial_state": dict(zip(_STATE_NAMES, config.initial_state)),
        "solver": dict(stats, engine=config.engine, rtol=config.rtol,
                       atol=dict(zip(_STATE_NAMES, config.atol))),
        "law": config.law,
        "gains": asdict(config.gains),
        "physical_params": asdict(config.phys),
        "plant_physical_params": (asdict(config.plant_phys) if config.plant_phys is not None
                                  else "same as physical_params"),
        "model_hash": MODEL_HASH,
        "units": dict(zip(CSV_COLUMNS, ("s", "m", "m/s", "Pa", "Pa", "N", "N", "m^3/s",
                                        "m^3/s"))),
    }
    return SimResult(name, rows, metadata)


def settling_time(t, x, x_star: float, band: float = 0.02) -> float:
    """The time after which ``|x - x*|`` stays within ``band * |x*|``, s (NaN if never)."""
    t, x = np.asarray(t), np.asarray(x)
    outside = np.flatnonzero(np.abs(x - x_star) > band * abs(x_star))
    if len(outside) == 0:
        return float(t[0])
    if outside[-1] == len(t) - 1:
        return math.nan
    return float(t[outside[-1] + 1])


def write_csv(result: SimResult, path) -> Path:
    """Write ``path`` (header :data:`CSV_COLUMNS`) and its metadata beside it as ``.json``."""
    path = Path(path)
    cols = [result.columns[name] for name in CSV_COLUMNS]
    text = io.StringIO(newline="")
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(CSV_COLUMNS)
    for row in zip(*cols):
        writer.writerow([repr(float(v)) for v in row])
    write_atomic(path, text.getvalue())
    meta = dict(result.metadata, csv=path.name)
    write_atomic(path.with_suffix(".json"), json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return path


def plot_fig2(results, path) -> Path:
    """The paper's Fig. 2 panels (a)-(f), forces overlaid, to ``path`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("x", 1e3, "(a) position $x$ [mm]"),
        ("F_tilde", 1.0, r"(b) force estimate $\tilde F$ [N]"),
        ("P1", 1e-2, "(c) pressure $P_1$ [mbar]"),
        ("P2", 1e-2, "(d) pressure $P_2$ [mbar]"),
        ("U1", 1e9, "(e) control input $U_1$ [mm$^3$/s]"),
        ("U2", 1e9, "(f) control input $U_2$ [mm$^3$/s]"),
    ]
    fig, axes = plt.subplots(3, 2, figsize=(10, 9), sharex=True)
    for ax, (name, scale, label) in zip(axes.flat, panels):
        for res in results:
            ax.plot(res.columns["t"], res.columns[name] * scale,
                    label=f"{res.force}: {res.metadata['force_law'].split(' (')[0]}")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time $t$ [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Closed loop, eq. (7) with the energy-shaping controller (Fig. 2)")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


#: Physical parameters perturbed by :func:`robustness_batch` (x0, x_M follow L0 as L0/8, L0/4).
PERTURBED = ("Gamma0", "rho", "R", "m", "L0", "V0", "D_s", "d_c", "k0")


def perturbed_plant(phys: PhysicalParams, rng, spread: float = 0.1) -> PhysicalParams:
    """A plant with each of :data:`PERTURBED` drawn uniformly within ``+-spread``."""
    changes = {name: getattr(phys, name) * rng.uniform(1 - spread, 1 + spread)
               for name in PERTURBED}
    changes["x0"] = phys.x0 / phys.L0 * changes["L0"]
    changes["x_M"] = phys.x_M / phys.L0 * changes["L0"]
    return phys.replace(**changes)


def robustness_batch(n: int = 1000, seed: int = 20261212, spread: float = 0.1,
                     force: str = "F2", config: SimConfig | None = None,
                     workers: int | None = None, mismatch: bool = True) -> dict:
    """``n`` closed loops on plants perturbed by ``+-spread`` (seeded), on ``workers`` threads
    (the C integration releases the GIL).

    ``mismatch=True``: the controller keeps the nominal model (a robustness study);
    ``mismatch=False``: the controller is given each perturbed plant's parameters (does the
    design work across rigs whose parameters are identified).  Returns the settled fraction
    (2 % band, within the run), the worst final error and the failures (a trajectory that
    leaves the envelope or stalls counts as not settled), with the wall time."""
    from concurrent.futures import ThreadPoolExecutor

    base = config if config is not None else SimConfig(engine="c", output_dt=0.01)
    rng = np.random.default_rng(seed)
    plants = [perturbed_plant(base.phys, rng, spread) for _ in range(n)]
    nominal = param_vector(base.phys, base.gains)
    law = FORCES[force]
    t_out = tuple(np.linspace(0.0, base.duration,
                              int(round(base.duration / base.output_dt)) + 1))

    def one(plant):
        env = Envelope.from_params(plant)
        true = param_vector(plant, base.gains)
        out = _bellowpair.integrate_closed_loop(
            nominal if mismatch else true, tuple(base.initial_state), base.x_star,
            law.coefficients, t_out, base.rtol, tuple(base.atol),
            (env.x.low, env.x.high, env.pressure.low, env.pressure.high), base.max_steps,
            true if mismatch else None)
        if out[0] != 0:
            return None
        x = np.asarray(out[1])[:, 0]
        return settling_time(t_out, x, base.x_star), abs(x[-1] - base.x_star)

    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=workers or os.cpu_count() or 1) as pool:
        results = list(pool.map(one, plants))
    seconds = time.perf_counter() - t0
    done = [r for r in results if r is not None]
    settled = [r for r in done if math.isfinite(r[0])]
    return {
        "n": n, "seed": seed, "spread": spread, "force": force, "mismatch": mismatch,
        "seconds": seconds, "workers": workers or os.cpu_count() or 1,
        "settled_fraction": len(settled) / n,
        "failed": n - len(done),
        "worst_final_error_m": float(max((r[1] for r in done), default=math.nan)),
        "worst_settling_s": float(max((r[0] for r in settled), default=math.nan)),
    }
