"""Closed-loop simulation of the paper's Section IV-A (Fig. 2), on the compiled functions.

The state is ``(x, p, P1, ..., PN, F_hat)``: the plant of eq. (7), the observer state of
eq. (9) and the control law, for the paper's pair (``N = 2``, the default) or any model file
(``SimConfig.model``, ``N >= 1`` actuators; its extension is built on demand, see
:mod:`bellowpair.extensions`).  Two engines, same model, same tolerances:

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

from .compiled import Controller, Geometry, Plant, extension_for, resolve_model
from .files import write_atomic
from bellowpair.model import GAIN_PRESETS, Envelope, Gains, PhysicalParams, param_vector
from bellowpair.model.controller import LAW_INPUTS
from bellowpair.model.errors import EnvelopeError, ParameterError, SimulationError
from bellowpair.model.modelfile import ModelFile
from bellowpair.model.params import ModelParams
from bellowpair.model.validate import real

__all__ = ["FORCES", "ENGINES", "ForceLaw", "SimConfig", "SimResult", "simulate",
           "robustness_batch", "perturbed_plant",
           "settling_time", "write_csv", "plot_fig2", "CSV_COLUMNS", "csv_columns",
           "state_names", "default_atol", "rest_state"]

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

def csv_columns(n: int = 2) -> tuple:
    """Header of the simulation CSVs of a model of ``n`` actuators (all SI: s, m, m/s, Pa
    each, N, N, m^3/s each): ``t, x, xdot, P1..Pn, F_hat, F_tilde, U1..Un``."""
    return ("t", "x", "xdot", *(f"P{j}" for j in range(1, n + 1)), "F_hat", "F_tilde",
            *(f"U{j}" for j in range(1, n + 1)))


#: Header of the paper's pair's simulation CSVs (all SI: s, m, m/s, Pa, Pa, N, N, m^3/s,
#: m^3/s).
CSV_COLUMNS = csv_columns(2)

_COLUMN_UNITS = {"t": "s", "x": "m", "xdot": "m/s", "P": "Pa", "F_hat": "N", "F_tilde": "N",
                 "U": "m^3/s"}


def state_names(n: int = 2) -> tuple:
    """The closed loop's states for ``n`` actuators: ``x, p, P1..Pn, F_hat``."""
    return ("x", "p", *(f"P{j}" for j in range(1, n + 1)), "F_hat")


def _state_units(n: int) -> tuple:
    return ("m", "kg*m/s", *(["Pa"] * n), "N")


def default_atol(n: int = 2) -> tuple:
    """Absolute tolerances per state (x m, p kg*m/s, each P Pa, F_hat N): the states differ
    by eight orders of magnitude, so one scalar atol would be either useless or ruinous."""
    return (1e-12, 1e-12, *([1e-6] * n), 1e-10)


# The pair's (bench.py reads it).
_ATOL = default_atol(2)


@dataclass(frozen=True)
class SimConfig:
    """One closed-loop run.

    Parameters
    ----------
    x_star : float
        Setpoint, m.  1 mm: the paper does not print it, but F2's reported equilibrium force
        of 0.01 N with ``F = 10 x`` implies it.  The same default for a model file; it must
        lie inside the model's axis.
    duration : float
        Simulated time, s.
    output_dt : float
        Interval of the output rows, s.
    engine : str
        ``"scipy"`` or ``"c"`` (see the module docstring); ``"c"`` runs the shipped law only.
    plant_phys : PhysicalParams or ModelParams, optional
        The plant's true parameters where they differ from the controller's model ``phys``
        (model mismatch; engine ``"c"`` only; the same model file).  The envelope is then
        the plant's.
    method, rtol, atol :
        Integrator settings; ``atol`` per state ``(x, p, P1, ..., PN, F_hat)`` (default
        :func:`default_atol`); ``method`` names the ``solve_ivp`` method (the C engine is
        always Dormand-Prince 5(4), i.e. RK45).
    law : str
        ``"shipped"`` (default), ``"matching"``, ``"printed"`` (eq. (16) as printed), or a
        co-contraction law ``"cocontraction"``, ``"floor"``; see
        :data:`bellowpair.model.controller.LAWS`.
    law_inputs : tuple of float
        The law's inputs after ``x_star`` (:attr:`bellowpair.compiled.Controller.
        law_input_names`): ``()`` for the paper's laws, ``(P_c, k_c)`` [Pa, 1/s] for
        ``"cocontraction"``, ``(P_floor, k_c, w)`` [Pa, 1/s, Pa] for ``"floor"``.
    initial_state : tuple, optional
        ``(x, p, P1, ..., PN, F_hat)`` at t = 0 in m, kg*m/s, Pa, N.  Default:
        :func:`rest_state` (at rest in the middle of the axis; the paper's pair: all zero).
    model : ModelFile, optional
        The model file (:func:`~bellowpair.model.modelfile.load_model`); ``None``: the
        paper's pair, or the model of ``phys`` if that is a
        :class:`~bellowpair.model.params.ModelParams`.
    phys : PhysicalParams or ModelParams, optional
        The controller's (and, without ``plant_phys``, the plant's) parameters; default
        ``PhysicalParams()`` for the paper's pair, ``ModelParams(model)`` for a model file.

    ``phys``, ``atol`` and ``initial_state`` left ``None`` are filled in at construction, so
    a made config always has them.
    """

    phys: PhysicalParams | ModelParams | None = None
    gains: Gains = field(default_factory=lambda: GAIN_PRESETS["simulation"])
    law: str = "shipped"
    law_inputs: tuple = ()
    x_star: float = 1e-3
    duration: float = 20.0
    output_dt: float = 0.005
    method: str = "DOP853"
    rtol: float = 1e-10
    atol: tuple | None = None
    initial_state: tuple | None = None
    engine: str = "scipy"
    max_steps: int = 10_000_000
    plant_phys: PhysicalParams | ModelParams | None = None
    model: ModelFile | None = None

    @property
    def n_actuators(self) -> int:
        """``N``: 2 for the paper's pair, else the model file's."""
        return 2 if self.model is None else self.model.n_actuators

    def __post_init__(self):
        if self.model is not None and not isinstance(self.model, ModelFile):
            raise ParameterError("SimConfig.model", self.model,
                                 "a ModelFile (bellowpair.model.modelfile.load_model) or None")
        phys, model = resolve_model(self.phys, self.model)
        _check_params_of("SimConfig.phys", phys, model)
        object.__setattr__(self, "phys", phys)
        object.__setattr__(self, "model", model)
        if self.plant_phys is not None:
            _check_params_of("SimConfig.plant_phys", self.plant_phys, model)
        n = self.n_actuators
        if self.atol is None:
            object.__setattr__(self, "atol", default_atol(n))
        if self.initial_state is None:
            object.__setattr__(self, "initial_state", rest_state(phys, model))
        for what, value in (("atol", self.atol), ("initial_state", self.initial_state)):
            if not isinstance(value, (tuple, list)) or len(value) != n + 3:
                raise ParameterError(f"SimConfig.{what}", value,
                                     f"{n + 3} numbers, one per state "
                                     f"({', '.join(state_names(n))})")
            for name, v in zip(state_names(n), value):
                real(f"SimConfig.{what}[{name}]", v, None, "a finite number")
        if self.engine not in ENGINES:
            raise ParameterError("SimConfig.engine", self.engine, f"one of {list(ENGINES)}")
        if self.plant_phys is not None and self.engine != "c":
            raise ParameterError("SimConfig.plant_phys", "set", "None with engine 'scipy' "
                                 "(model mismatch runs on engine 'c')")
        if self.engine == "c" and self.law != "shipped":
            raise ParameterError("SimConfig.law", self.law,
                                 "'shipped' with engine 'c' (bp_closed_loop is the shipped "
                                 "law; use engine 'scipy' for the others)")
        names = tuple(name for name, _unit in LAW_INPUTS.get(self.law, ()))
        expected = len(names)
        if (not isinstance(self.law_inputs, (tuple, list))
                or len(self.law_inputs) != expected):
            raise ParameterError("SimConfig.law_inputs", self.law_inputs,
                                 f"{expected} numbers for law {self.law!r} "
                                 f"({', '.join(names) or 'none'})")
        object.__setattr__(self, "law_inputs", tuple(
            real(f"SimConfig.law_inputs[{name}]", v, None, "a finite number")
            for name, v in zip(names, self.law_inputs)))
        if self.engine == "scipy" and self.method not in SCIPY_METHODS:
            raise ParameterError("SimConfig.method", self.method,
                                 f"a solve_ivp method, one of {list(SCIPY_METHODS)}")
        real("SimConfig.duration", self.duration, lambda v: v > 0, "> 0 s")
        real("SimConfig.output_dt", self.output_dt, lambda v: 0 < v <= min(0.01, self.duration),
             "in (0, min(0.01, duration)] s")
        real("SimConfig.rtol", self.rtol, lambda v: 0 < v < 1, "in (0, 1)")


def rest_state(phys, model=None) -> tuple:
    """The default initial state: at rest in the middle of the axis.

    ``(x_mid, 0, P_1, ..., P_N, 0)``: ``x_mid`` the middle of the axis of ``phys`` [m],
    momentum and observer state 0, and the pressures [Pa] that hold the model file's
    ``[potential]`` force there, ``sum_j A_j P_j = dPhi/dx`` (the least-norm solution,
    ``P = A dPhi/dx / |A|^2``; all 0 without a potential).  The paper's pair (``model``
    None): ``(0, 0, 0, 0, 0)``, today's start of Fig. 2.  (The internal energies make the
    momentum rate at that state not exactly 0: 3e-11 N for the single piston's 3 N spring.)
    """
    if model is None:
        return (0.0,) * 5
    axis = Envelope.from_params(phys).x
    x_mid = 0.5 * (axis.low + axis.high)
    n = model.n_actuators
    if model.potential_energy is None:
        return (x_mid, 0.0, *([0.0] * n), 0.0)
    import sympy

    from bellowpair.model.backend import sympy_backend

    be = sympy_backend()
    x = be.sym("x")
    values = dict(phys.values) if isinstance(phys, ModelParams) else None
    dphi = float(sympy.diff(model.potential(x, be, values), x).subs(x, x_mid).evalf())
    areas = [float(sympy.diff(v, x).subs(x, x_mid).evalf())
             for v in model.volumes(x, be, values)]
    norm2 = sum(a * a for a in areas)
    return (x_mid, 0.0, *(a * dphi / norm2 for a in areas), 0.0)


def _check_params_of(what: str, params, model) -> None:
    """``params`` are parameters of ``model``: a ModelParams of that file, or (for the paper's
    pair, ``model`` None or its file) a PhysicalParams."""
    if isinstance(params, ModelParams):
        if model is None or params.model.sha256 != model.sha256:
            name = "the paper's pair" if model is None else f"model {model.name!r}"
            raise ParameterError(what, params, f"parameters of {name} (the controller's "
                                 f"model), not of model {params.model.name!r}")
        return
    if not isinstance(params, PhysicalParams):
        raise ParameterError(what, params, "a PhysicalParams or a ModelParams")
    if model is not None and any(not hasattr(params, name) for name in model.parameters):
        raise ParameterError(what, params, f"ModelParams(model) of model {model.name!r} "
                             "(a PhysicalParams is the paper's pair's)")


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
    ctl = Controller(config.phys, config.gains, law=config.law, model=config.model)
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

    plant = Plant(config.phys, model=config.model)
    geom = Geometry(config.phys, model=config.model)
    ctl_eval, plant_eval, geom_eval = ctl.eval, plant.eval, geom.eval
    x_star, law_inputs = config.x_star, config.law_inputs
    n = config.n_actuators

    def rhs(_t, y):
        x, p, F_hat = y[0], y[1], y[n + 2]
        P = y[2:n + 2]
        xdot = p / geom_eval(x)[0]
        out = ctl_eval(x, xdot, *P, F_hat, x_star, *law_inputs)  # U1..UN, F_hat_dot, F_tilde
        return (*plant_eval(x, p, *P, *out[:n], law(x, xdot)), out[n])

    sol = solve_ivp(rhs, (0.0, config.duration), list(config.initial_state),
                    method=config.method, t_eval=t_eval, rtol=config.rtol,
                    atol=list(config.atol))
    if not sol.success:
        raise SimulationError(f"solve_ivp ({config.method}) failed: {sol.message}")
    return sol.t, sol.y.T, {"name": "scipy.integrate.solve_ivp", "method": config.method,
                            "nfev": int(sol.nfev)}


_STATE_NAMES = state_names(2)
_STATE_UNITS = _state_units(2)


def _integrate_c(law, config, ctl, t_eval):
    n = config.n_actuators
    names, units = state_names(n), _state_units(n)
    true_phys = config.plant_phys if config.plant_phys is not None else config.phys
    env = Envelope.from_params(true_phys)
    bounds = (env.x.low, env.x.high, env.pressure.low, env.pressure.high)
    plant_params = (None if config.plant_phys is None
                    else param_vector(config.plant_phys, config.gains, config.model))
    (status, rows, nfev, naccept, nreject, bad, value, t_bad, t_reached,
     y_reached) = ctl.extension.integrate_closed_loop(
        ctl.params, tuple(config.initial_state), config.x_star, law.coefficients,
        tuple(t_eval), config.rtol, tuple(config.atol), bounds, config.max_steps, plant_params)
    if status == 1:
        b = (env.x if bad == 0 else env.pressure if 2 <= bad < n + 2
             else env.bound("finite"))
        raise EnvelopeError(names[bad], value, b.low, b.high, units[bad],
                            b.low_closed, b.high_closed)
    if status != 0:
        reason = {2: f"a rate became {value!r} at t = {t_bad!r} s", 3: "bp_closed_loop failed",
                  -1: f"more than {config.max_steps} steps",
                  -2: "the step size underflowed (near a stroke end, where A_j = dV_j/dx "
                      "grows without bound, the closed loop becomes infinitely stiff)"}
        state = ", ".join(f"{name}={v:.6g} {u}" for name, v, u in
                          zip(names, y_reached, units))
        raise SimulationError(f"C integrator stopped at t = {t_reached:.6g} s ({state}): "
                           f"{reason.get(status, f'status {status}')}")
    return t_eval, np.asarray(rows), {"name": "bellowpair C Dormand-Prince 5(4)",
                                      "method": "RK45", "nfev": int(nfev),
                                      "naccept": int(naccept), "nreject": int(nreject)}


def _params_dict(phys) -> dict:
    return asdict(phys) if isinstance(phys, PhysicalParams) else dict(phys.values)


def _result(name, law, config, ctl, t, states, stats) -> SimResult:
    # The controller measures the true velocity p/M_true, so the outputs are computed so too.
    n = config.n_actuators
    columns = csv_columns(n)
    true_phys = config.plant_phys if config.plant_phys is not None else config.phys
    geom_eval, ctl_eval = Geometry(true_phys, model=config.model).eval, ctl.eval
    rows = {col: np.empty(len(t)) for col in columns}
    rows["t"][:] = t
    for k, y in enumerate(states):
        x, p, F_hat = y[0], y[1], y[n + 2]
        P = tuple(y[2:n + 2])
        xdot = p / geom_eval(x)[0]
        out = ctl_eval(x, xdot, *P, F_hat, config.x_star, *config.law_inputs)  # U.., F_hat_dot, F_tilde
        for col, value in zip(columns[1:], (x, xdot, *P, F_hat, out[n + 1], *out[:n])):
            rows[col][k] = value
    model = config.model
    metadata = {
        "force": name,
        "force_law": law.doc or f"F = {law.F_0!r} + {law.F_x!r} x + {law.F_t!r} tanh("
                                f"{law.F_v!r} xdot)",
        "force_coefficients": dict(zip(("F_0", "F_x", "F_t", "F_v"), law.coefficients)),
        "x_star_m": config.x_star,
        "duration_s": config.duration,
        "output_dt_s": config.output_dt,
        "initial_state": dict(zip(state_names(n), config.initial_state)),
        "solver": dict(stats, engine=config.engine, rtol=config.rtol,
                       atol=dict(zip(state_names(n), config.atol))),
        "law": config.law,
        "gains": asdict(config.gains),
        "model": ({"name": "paper_bellows", "n_actuators": 2} if model is None else
                  {"name": model.name, "n_actuators": n, "file": str(model.source),
                   "file_sha256": model.sha256, "actuators": list(model.actuator_names)}),
        "physical_params": _params_dict(config.phys),
        "plant_physical_params": (_params_dict(config.plant_phys)
                                  if config.plant_phys is not None
                                  else "same as physical_params"),
        "model_hash": ctl.extension.MODEL_HASH,
        "units": {col: _COLUMN_UNITS[col if col[0] not in "PU" else col[0]]
                  for col in columns},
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
    """Write ``path`` (header :func:`csv_columns`: :data:`CSV_COLUMNS` for the pair) and its
    metadata beside it as ``.json``."""
    path = Path(path)
    header = tuple(result.columns)
    cols = [result.columns[name] for name in header]
    text = io.StringIO(newline="")
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(header)
    for row in zip(*cols):
        writer.writerow([repr(float(v)) for v in row])
    write_atomic(path, text.getvalue())
    meta = dict(result.metadata, csv=path.name)
    write_atomic(path.with_suffix(".json"), json.dumps(meta, indent=2, sort_keys=True) + "\n")
    return path


def plot_fig2(results, path) -> Path:
    """The paper's Fig. 2 panels (a)-(f), forces overlaid, to ``path`` (PNG).

    A model of ``N`` actuators: position and force estimate in the first row, the ``N``
    pressures in the second, the ``N`` flows in the third (the pair: Fig. 2's layout)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = list(results)
    n = sum(1 for col in results[0].columns if col[0] == "P") if results else 2
    ncols = max(2, n)
    rows_of_panels = [
        [("x", 1e3, "position $x$ [mm]"), ("F_tilde", 1.0, r"force estimate $\tilde F$ [N]")],
        [(f"P{j}", 1e-2, f"pressure $P_{j}$ [mbar]") for j in range(1, n + 1)],
        [(f"U{j}", 1e9, f"control input $U_{j}$ [mm$^3$/s]") for j in range(1, n + 1)],
    ]
    fig, axes = plt.subplots(3, ncols, figsize=(5 * ncols, 9), sharex=True, squeeze=False)
    panels, used = [], []
    for r, row in enumerate(rows_of_panels):
        for c in range(ncols):
            if c < len(row):
                letter = chr(ord("a") + len(panels))
                name, scale, label = row[c]
                panels.append((name, scale, f"({letter}) {label}"))
                used.append(axes[r, c])
            else:
                axes[r, c].set_visible(False)
    for ax, (name, scale, label) in zip(used, panels):
        for res in results:
            ax.plot(res.columns["t"], res.columns[name] * scale,
                    label=f"{res.force}: {res.metadata['force_law'].split(' (')[0]}")
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time $t$ [s]")
    axes[0, 0].legend(fontsize=8)
    model = results[0].metadata.get("model", {}).get("name") if results else None
    fig.suptitle("Closed loop, eq. (7) with the energy-shaping controller (Fig. 2)"
                 if model in (None, "paper_bellows") else
                 f"Closed loop of model {model}, eq. (7) with the energy-shaping controller")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


#: Physical parameters perturbed by :func:`robustness_batch` (x0, x_M follow L0 as L0/8, L0/4).
PERTURBED = ("Gamma0", "rho", "R", "m", "L0", "V0", "D_s", "d_c", "k0")


def perturbed_plant(phys, rng, spread: float = 0.1):
    """A plant with each of :data:`PERTURBED` drawn uniformly within ``+-spread``.

    ``phys`` a :class:`PhysicalParams` (the paper's pair), or a
    :class:`~bellowpair.model.params.ModelParams`: then only the parameters every model has
    (each actuator's bulk modulus, ``rho, R, m``) are perturbed; a model file's geometry
    has no known scaling rule."""
    if isinstance(phys, ModelParams):
        names = dict.fromkeys(phys.model.bulk_moduli + ("rho", "R", "m"))
        return phys.replace(**{name: phys.values[name] * rng.uniform(1 - spread, 1 + spread)
                               for name in names})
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
    nominal = param_vector(base.phys, base.gains, base.model)
    law = FORCES[force]
    t_out = tuple(np.linspace(0.0, base.duration,
                              int(round(base.duration / base.output_dt)) + 1))
    extension = extension_for(base.model)

    def one(plant):
        env = Envelope.from_params(plant)
        true = param_vector(plant, base.gains, base.model)
        out = extension.integrate_closed_loop(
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
