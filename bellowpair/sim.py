"""Closed-loop simulation of the paper's Section IV-A (Fig. 2), on the compiled functions.

The state is ``(x, p, P1, P2, F_hat)``: the plant of eq. (7) (compiled ``plant``), the
observer state of eq. (9) and the control law (compiled ``controller``).  The controller
sees the velocity ``xdot = p/M(x)`` (compiled ``geometry``), as the rig would measure it.
SciPy's ``solve_ivp`` integrates; its method and tolerances go into each CSV's companion
``.json`` so a run can be reproduced.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .compiled import MODEL_HASH, Controller, Geometry, Plant
from .model import GAIN_PRESETS, Gains, PhysicalParams
from .model.errors import check

__all__ = ["FORCES", "SimConfig", "SimResult", "simulate", "settling_time", "write_csv",
           "plot_fig2", "CSV_COLUMNS"]

#: Section IV-A's external forces: name -> (F(x, xdot) in N, description).
FORCES = {
    "F1": (lambda x, xdot: 5.0 * math.tanh(xdot), "F = 5 tanh(xdot) (Coulomb-like friction)"),
    "F2": (lambda x, xdot: 10.0 * x, "F = 10 x (compression spring)"),
    "F3": (lambda x, xdot: -10.0 * x, "F = -10 x (tension spring)"),
}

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
    method, rtol, atol :
        ``solve_ivp`` settings; ``atol`` per state ``(x, p, P1, P2, F_hat)``.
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

    def __post_init__(self):
        check("SimConfig.duration", self.duration, self.duration > 0, "> 0 s")
        check("SimConfig.output_dt", self.output_dt,
              0 < self.output_dt <= min(0.01, self.duration), "in (0, min(0.01, duration)] s")
        check("SimConfig.rtol", self.rtol, 0 < self.rtol < 1, "in (0, 1)")


@dataclass
class SimResult:
    """Time series of one run (arrays of equal length, SI units) and its metadata."""

    force: str
    columns: dict
    metadata: dict

    def final(self, name: str) -> float:
        return float(self.columns[name][-1])


def simulate(force: str, config: SimConfig = SimConfig()) -> SimResult:
    """Integrate the closed loop under one of :data:`FORCES`.

    Raises
    ------
    EnvelopeError
        If the trajectory leaves the validity envelope (the compiled functions check it).
    RuntimeError
        If the solver fails.
    """
    from scipy.integrate import solve_ivp

    if force not in FORCES:
        raise ValueError(f"force = {force!r} is not known: expected one of {sorted(FORCES)}")
    force_of, force_doc = FORCES[force]
    ctl = Controller(config.phys, config.gains, law=config.law)
    plant = Plant(config.phys)
    geom = Geometry(config.phys)
    ctl.envelope.x.check("x_star", config.x_star)
    ctl_eval, plant_eval, geom_eval = ctl.eval, plant.eval, geom.eval
    x_star = config.x_star

    def rhs(_t, y):
        x, p, P1, P2, F_hat = y
        xdot = p / geom_eval(x)[0]
        U1, U2, F_hat_dot, _F_tilde = ctl_eval(x, xdot, P1, P2, F_hat, x_star)
        dx, dp, dP1, dP2 = plant_eval(x, p, P1, P2, U1, U2, force_of(x, xdot))
        return (dx, dp, dP1, dP2, F_hat_dot)

    n_out = int(round(config.duration / config.output_dt)) + 1
    t_eval = np.linspace(0.0, config.duration, n_out)
    sol = solve_ivp(rhs, (0.0, config.duration), list(config.initial_state),
                    method=config.method, t_eval=t_eval, rtol=config.rtol,
                    atol=list(config.atol))
    if not sol.success:
        raise RuntimeError(f"solve_ivp ({config.method}) failed for {force}: {sol.message}")

    rows = {name: np.empty(len(sol.t)) for name in CSV_COLUMNS}
    rows["t"][:] = sol.t
    for k, (x, p, P1, P2, F_hat) in enumerate(sol.y.T):
        xdot = p / geom_eval(x)[0]
        U1, U2, _F_hat_dot, F_tilde = ctl_eval(x, xdot, P1, P2, F_hat, x_star)
        for name, value in zip(CSV_COLUMNS[1:], (x, xdot, P1, P2, F_hat, F_tilde, U1, U2)):
            rows[name][k] = value

    metadata = {
        "force": force,
        "force_law": force_doc,
        "x_star_m": x_star,
        "duration_s": config.duration,
        "output_dt_s": config.output_dt,
        "initial_state": dict(zip(("x", "p", "P1", "P2", "F_hat"), config.initial_state)),
        "solver": {"name": "scipy.integrate.solve_ivp", "method": config.method,
                   "rtol": config.rtol,
                   "atol": dict(zip(("x", "p", "P1", "P2", "F_hat"), config.atol)),
                   "nfev": int(sol.nfev)},
        "law": config.law,
        "gains": asdict(config.gains),
        "physical_params": asdict(config.phys),
        "model_hash": MODEL_HASH,
        "units": dict(zip(CSV_COLUMNS, ("s", "m", "m/s", "Pa", "Pa", "N", "N", "m^3/s",
                                        "m^3/s"))),
    }
    return SimResult(force, rows, metadata)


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
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = [result.columns[name] for name in CSV_COLUMNS]
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(CSV_COLUMNS)
        for row in zip(*cols):
            writer.writerow([repr(float(v)) for v in row])
    meta = dict(result.metadata, csv=path.name)
    path.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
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
                    label=f"{res.force}: {FORCES[res.force][1].split(' (')[0]}")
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
