"""The fit: the model's own plant, compiled, driven by the logged plunger motion, its
parameters chosen so that it predicts the logged position and pressures (output error,
weighted least squares), with the Gauss-Newton covariance of the estimates.

The plant is :class:`~bellowpair.firmware_host.emulator.physics.RigPhysics`: eq. (7) of the
rig's model file, the generated ``bp_plant`` integrated by fixed-step RK4 in C (the
extension's ``integrate_plant``), the same code the emulator runs; no second model.  Each
log is simulated from rest at its first control row, with each plunger's flow
``U_j = f_S S dq_j/dt`` from the firmware's motion (:func:`~.data.plunger_path`), and
compared with the measurements at their own times.

Parameters (:data:`PARAMETERS`), each estimated on a log scale where it is positive:

==============  =====================================================================
``Gamma0``      the effective bulk modulus [Pa]; where the model file names one per
                actuator (``bulk_modulus = "Gamma0_1"``), each of those
``V0``          the dead volume [m^3]; where the model file names one per actuator
                (``dead_volume = "V0_1"``), each of those
``R``           the damping [N s/m]
``m``           the moving mass [kg] (the fluid's ``rho V`` comes on top, eq. (5))
``area_factor`` the plunger-to-volume factor: the syringe's true area over the
                configured ``syringe.inner_diameter_mm``'s
``offset_j``    sensor ``j``'s offset [Pa]: it reads ``P_j + offset_j``
``delay_p_j``   how long before its tick sensor ``j``'s reading is taken [s] (its conversion)
``delay_x``     how old a position sample is when the host reads it [s] (tracker latency)
``x0_shift``    the payload's start, less its mean reading at rest [m] (that mean is noisy,
                and the payload's position is the fluid's: an error in it would stay)
``p0_shift_j``  actuator ``j``'s start, less its mean reading at rest minus its offset
                [Pa] (likewise: an error in the fluid's start stays); with several logs
                each has its own start (``x0_shift_log2``, ``p0_shift_1_log2``, ...)
any other      optional (``extra``): any positive parameter of the model file, e.g. the
                paper's ``k0``, which scales every bellows volume (``V_j - V0``): the scale
                on the volume function
==============  =====================================================================

Intervals: ``estimate +- z sigma`` with ``sigma`` from ``s^2 (J^T J)^-1`` at the optimum,
``s^2`` the weighted residuals' variance, inflated by the residuals' correlation
(:func:`correlation_inflation`, :func:`block_inflation`: a model error makes neighbouring
residuals alike, and independent-residual intervals would be too narrow); ``z`` makes them
hold jointly at 95 % for the model's parameters (:func:`interval_z`: every one of
:func:`model_parameters` -- the paper's ``Gamma0, V0, R, m`` -- and of the ``extra`` ones
inside its interval at once, not each on its own).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from bellowpair.model.errors import ParameterError
from bellowpair.model.plant import bulk_moduli

from .data import Experiment, plunger_path

__all__ = ["FitResult", "Estimate", "fit", "simulate", "model_parameters", "LEVEL",
           "correlation_inflation", "block_inflation", "interval_z", "fitted_readings",
           "MAX_DELAY_S"]

#: The units of the fit's own parameters (a model parameter's is its model file's).
UNITS = {"area_factor": "1", "delay_x": "s", "x0_shift": "m"}


def model_parameters(model) -> tuple:
    """The model parameters the fit estimates for ``model`` (a
    :class:`~bellowpair.model.modelfile.ModelFile`), in this order: the bulk modulus of
    each actuator (its ``bulk_modulus``: the paper's one ``Gamma0``, or one per actuator),
    the dead volume of each actuator (its ``dead_volume``, where it has one: ``V0``, or one
    per actuator), ``R`` and ``m``; each named once."""
    names = list(model.bulk_moduli) + [n for n in model.dead_volumes if n is not None]
    return tuple(dict.fromkeys(names + ["R", "m"]))


def unit(model, name: str) -> str:
    """The unit of a fitted parameter [the model file's for its parameters]."""
    if name in model.parameters:
        return model.unit(name)
    if name.startswith(("offset", "p0_shift")):
        return "Pa"
    if name.startswith("delay"):
        return "s"
    return UNITS.get(name.split("_log")[0], "1")
#: The intervals' joint level: all the model's estimated parameters inside their intervals
#: together with at least this probability (Bonferroni over them).
LEVEL = 0.95
#: How far each log-scaled parameter may go from its start (a factor).
_LOG_RANGE = 30.0
_DT_MAX_S = 1e-3
#: The bound on the readings' delays (``delay_p_j``, ``delay_x``) [s].
MAX_DELAY_S = 0.05


@dataclass(frozen=True)
class Estimate:
    """One parameter's estimate and its interval (SI; :attr:`FitResult.interval` says
    which)."""

    name: str
    value: float
    ci_low: float
    ci_high: float
    std: float
    unit: str
    start: float

    def as_dict(self) -> dict:
        return {"name": self.name, "value": self.value, "ci_low": self.ci_low,
                "ci_high": self.ci_high, "std": self.std, "unit": self.unit,
                "start": self.start}


@dataclass
class FitResult:
    """What :func:`fit` found.

    Attributes
    ----------
    estimates : dict
        Name -> :class:`Estimate`.
    phys : PhysicalParams or ModelParams
        The model with the estimated parameters.
    syringe_area_m2 : float
        The estimated syringe area.
    rms : dict
        ``{"x_m": ..., "P1_pa": ..., ...}``: the residuals' root mean square.
    noise : dict
        The noise the residuals were weighted by (the logs' rest).
    inflation : float
        The intervals' correlation inflation.
    cost : float
    n_samples : int
    seconds : float
        Wall time of the fit.
    evaluations : int
    status : str
        The optimiser's message.
    correlation : list of list
        The estimates' correlation matrix, in :attr:`names`' order.
    names : tuple of str
        Every estimated parameter, in the vector's order.
    model_names : tuple of str
        Those that are the model file's parameters (written into the identified file).
    z : float
        The intervals' normal quantile (:func:`interval_z`).
    interval : str
        What the intervals are, in words.
    """

    estimates: dict
    phys: object
    syringe_area_m2: float
    rms: dict
    noise: dict
    inflation: float
    cost: float
    n_samples: int
    seconds: float
    evaluations: int
    status: str
    correlation: list = field(default_factory=list)
    names: tuple = ()
    model_names: tuple = ()
    z: float = 1.959963984540054
    interval: str = ""

    def value(self, name: str) -> float:
        return self.estimates[name].value


class _Layout:
    """The parameter vector: names, transforms, starts and bounds."""

    def __init__(self, config, n_actuators: int, *, extra: tuple = (), n_logs: int = 1):
        phys = config.phys
        self.names, self.log, self.start = [], [], []
        for name in model_parameters(config.model):
            value = float(getattr(phys, name))
            if name == "R" and value <= 0:
                value = 1.0
            self._add(name, value, True)
        self.model_names = list(self.names)
        self._add("area_factor", 1.0, True)
        known = _model_parameter_names(config)
        for name in extra:
            value = float(getattr(phys, name)) if name in known else math.nan
            if name not in known or name in self.names or not value > 0:
                allowed = ", ".join(n for n in known if n not in self.names
                                    and float(getattr(phys, n)) > 0)
                raise ParameterError("identify --fit-parameter", name,
                                     f"a positive parameter of the model {config.model.name} "
                                     f"not fitted already: {allowed}")
            self._add(name, value, True)
            self.model_names.append(name)
        for j in range(1, n_actuators + 1):
            self._add(f"offset_{j}", 0.0, False)
        for j in range(1, n_actuators + 1):
            self._add(f"delay_p_{j}", 1e-3, False)
        self._add("delay_x", 1e-3, False)
        # Each log's own start (its fluid and its payload where they were).
        for k in range(n_logs):
            sfx = start_suffix(k, n_logs)
            for j in range(1, n_actuators + 1):
                self._add(f"p0_shift_{j}{sfx}", 0.0, False)
            self._add(f"x0_shift{sfx}", 0.0, False)
        self.log = np.array(self.log)
        self.start = np.array(self.start)

    def _add(self, name, value, log):
        self.names.append(name)
        self.log.append(log)
        self.start.append(value)

    def theta0(self) -> np.ndarray:
        return np.where(self.log, np.log(np.maximum(self.start, 1e-300)), self.start)

    def bounds(self) -> tuple:
        lo, hi = [], []
        for name, log, s in zip(self.names, self.log, self.start):
            if log:
                lo.append(math.log(s / _LOG_RANGE))
                hi.append(math.log(s * _LOG_RANGE))
            elif name.startswith(("offset", "p0_shift")):
                lo.append(-20e3)
                hi.append(20e3)
            elif name.startswith("x0_shift"):
                lo.append(-1e-3)
                hi.append(1e-3)
            else:  # delays
                lo.append(0.0)
                hi.append(MAX_DELAY_S)
        return np.array(lo), np.array(hi)

    def values(self, theta) -> dict:
        v = np.array(theta, dtype=float)
        v[self.log] = np.exp(v[self.log])
        return dict(zip(self.names, (float(a) for a in v)))

    def scales(self) -> np.ndarray:
        """The least-squares variable scales (log parameters: 1; offsets: 100 Pa; delays:
        1 ms)."""
        return np.array([1.0 if log else 100.0 if n.startswith(("offset", "p0_shift")) else
                         1e-5 if n.startswith("x0_shift") else 1e-3
                         for n, log in zip(self.names, self.log)])


def _model_parameter_names(config) -> list:
    """The model file's parameters that the configuration's model has values for."""
    phys = config.phys
    return [n for n in config.model.parameters if hasattr(phys, n)]


def _plant(config, values: dict):
    """The model with ``values``' model parameters (those of the model file)."""
    known = set(_model_parameter_names(config))
    changes = {k: v for k, v in values.items() if k in known}
    return config.phys.replace(name="identified", **changes)


def start_suffix(k: int, n_logs: int) -> str:
    """The suffix of log ``k``'s (0-based) start parameters: none for a single log, else
    ``_log1``, ``_log2``, ..."""
    return "" if n_logs == 1 else f"_log{k + 1}"


def simulate(exp: Experiment, config, values: dict, *, log: int = 0,
             dt_max_s: float = _DT_MAX_S):
    """The plant with ``values`` driven by ``exp``'s plunger motion: ``(x at the position
    samples [m], (P_j at pump j's readings [Pa, true, relative], ...), ok)``; ``ok`` is False
    if the plant left its envelope (the rest of the prediction is then held)."""
    from bellowpair.firmware_host.emulator.physics import RigPhysics, hydraulic_frequency

    phys = _plant(config, values)
    S = config.syringe_area_m2 * values["area_factor"]
    spm = exp.steps_per_m
    n = exp.n_actuators
    paths = [plunger_path(p, exp.max_rate_steps_per_s, exp.tick_period_nominal_s)
             for p in exp.pumps]
    t0 = exp.t0_s
    t_x = exp.t_s - values["delay_x"]
    t_p = [p.tick_s - values[f"delay_p_{j}"] for j, p in enumerate(exp.pumps, 1)]
    sfx = "" if f"x0_shift{start_suffix(log, 2)}" not in values else start_suffix(log, 2)
    P0 = [P - values[f"offset_{j}"] + values[f"p0_shift_{j}{sfx}"]
          for j, P in enumerate(exp.rest_pressure_pa, 1)]
    omega = hydraulic_frequency(phys, exp.x0_m)
    dt = min(dt_max_s, 0.15 / omega)  # RK4: ~1e-5 of the mode's amplitude a period
    physics = RigPhysics(phys=phys, syringe_area_m2=S, dt_s=dt,
                         pressure_max_pa=0.5 * min(bulk_moduli(phys)),
                         state=[exp.x0_m + values[f"x0_shift{sfx}"], 0.0] + P0)
    grid = [t_x] + t_p + [bt for bt, _ in paths]
    times = np.unique(np.concatenate([g[g >= t0] for g in grid] + [np.array([t0])]))
    plunger = np.vstack([np.interp(times, bt, bq) for bt, bq in paths]) / spm
    states = np.empty((len(times), 2 + n))
    states[0] = physics.state
    ok = True
    dts = np.diff(times)
    flow = (np.diff(plunger, axis=1) / np.where(dts > 0, dts, 1.0) * S).T.tolist()
    steps = np.maximum(1, np.ceil(dts / dt - 1e-9)).astype(int).tolist()
    # RigPhysics.advance, without its per-call checks (the same compiled integrator, the
    # same envelope): a simulation is thousands of short intervals.
    integrate, params, load = physics._ext.integrate_plant, physics._params, (0.0,) * 4
    bounds, y = physics._bounds, tuple(physics.state)
    for i, h in enumerate(dts.tolist()):
        if ok and h > 0:
            status, y_new, _done, _bad, _value = integrate(params, y, tuple(flow[i]), load,
                                                           h / steps[i], steps[i], bounds)
            if status == 0:
                y = y_new
            else:
                ok = False
        states[i + 1] = y
    x = np.interp(t_x, times, states[:, 0])
    P = tuple(np.interp(t_p[j], times, states[:, 2 + j]) for j in range(n))
    return x, P, ok


def fitted_readings(exp: Experiment, pump) -> np.ndarray:
    """Which of ``pump``'s readings the fit compares: those a delay within its bound
    (:data:`MAX_DELAY_S`) still places after the simulation's start -- the same set for
    every parameter vector (a residual vector that changed length would break the fit)."""
    return pump.tick_s - MAX_DELAY_S >= exp.t0_s


def _residuals(theta, layout, experiments, config):
    values = layout.values(theta)
    out = []
    for k, exp in enumerate(experiments):
        # (A prediction that left the envelope is held where it left: its residuals grow
        # with the time it would have taken, continuously in the parameters.)
        x, P, _ok = simulate(exp, config, values, log=k)
        out.append((x - exp.x_m) / exp.noise_x_m)
        for j, pump in enumerate(exp.pumps):
            keep = fitted_readings(exp, pump)
            pred = P[j][keep] + values[f"offset_{j + 1}"]
            out.append((pred - pump.pressure_pa[keep]) / exp.noise_p_pa)
    return np.concatenate(out)


def correlation_inflation(r: np.ndarray, max_lag: int = 50) -> float:
    """``1 + 2 sum_k rho_k`` over the lags until the autocorrelation first drops below 0.05
    (the variance factor of a mean of correlated residuals), >= 1."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    var = float(np.dot(r, r)) / len(r)
    if var == 0:
        return 1.0
    total = 0.0
    for k in range(1, min(max_lag, len(r) // 4)):
        rho = float(np.dot(r[:-k], r[k:])) / (len(r) * var)
        if rho < 0.05:
            break
        total += rho
    return max(1.0, 1.0 + 2.0 * total)


def block_inflation(r: np.ndarray, sizes=(4, 8, 16, 32), min_blocks: int = 30) -> float:
    """The largest ``L var(means of blocks of L) / var`` over the block sizes ``L`` with at
    least ``min_blocks`` blocks, >= 1: a correlated part too weak to show at any one lag
    (a small model error under white noise) still adds up in block means.  About 1 (to
    within ~25 %: the estimate's own scatter, so on the safe side) for white residuals."""
    r = np.asarray(r, dtype=float) - np.mean(r)
    var = float(np.mean(r * r))
    if var == 0:
        return 1.0
    worst = 1.0
    for L in sizes:
        n = len(r) // L
        if n < min_blocks:
            break
        means = r[:n * L].reshape(n, L).mean(axis=1)
        worst = max(worst, L * float(np.mean(means * means)) / var)
    return worst


def interval_z(n_joint: int, level: float = LEVEL) -> float:
    """The normal quantile of intervals that hold jointly for ``n_joint`` parameters at
    ``level`` (Bonferroni): ``Phi^-1(1 - (1 - level) / (2 n_joint))``."""
    from statistics import NormalDist

    return NormalDist().inv_cdf(1.0 - (1.0 - level) / (2.0 * max(1, n_joint)))


def _channels(theta, layout, experiments, config) -> dict:
    """The unweighted residuals per channel (``x_m``, ``P1_pa`` ...)."""
    values = layout.values(theta)
    out = {"x_m": []}
    for k, exp in enumerate(experiments):
        x, P, _ok = simulate(exp, config, values, log=k)
        out["x_m"].append(x - exp.x_m)
        for j, pump in enumerate(exp.pumps):
            keep = fitted_readings(exp, pump)
            out.setdefault(f"P{j + 1}_pa", []).append(
                P[j][keep] + values[f"offset_{j + 1}"] - pump.pressure_pa[keep])
    return {k: np.concatenate(v) for k, v in out.items()}


def fit(experiments, config, *, extra: tuple = (), hold: tuple = (),
        verbose: int = 0, progress=None) -> FitResult:
    """Fit ``config``'s model to ``experiments`` (:func:`~.data.read_experiment`).

    ``extra``: further parameters of the model file to estimate (each > 0, on a log scale).
    ``hold``: parameters held at their configured values (e.g. ``area_factor`` when the
    syringe's bore is known and ``k0`` is estimated: a common scale on every volume and on
    the syringe's area leaves the data unchanged).  A held parameter's interval is its
    value.

    From the configured (nominal) model: the bulk modulus's order of magnitude on a coarse
    grid; the stiffness, area and offsets with the mass and damping held (a slow fit: the
    hydraulic mode is above the loop's Nyquist frequency, and starting the mass far off
    could lock onto an alias); then everything.  ``progress``: called with the number of
    simulations so far after each (a progress bar; the total is not known in advance).
    """
    from scipy.optimize import least_squares

    simulated = [0]

    def residuals(full):
        out = _residuals(full, layout, experiments, config)
        simulated[0] += 1
        if progress is not None:
            progress(simulated[0])
        return out

    if not experiments:
        raise ParameterError("identify logs", "none", "at least one log")
    n = experiments[0].n_actuators
    layout = _Layout(config, n, extra=tuple(extra), n_logs=len(experiments))
    lo, hi = layout.bounds()
    theta = layout.theta0()
    scales = layout.scales()
    began = time.perf_counter()
    evaluations = 0
    for name in hold:
        if name not in layout.names:
            raise ParameterError("identify --hold", name, f"one of {', '.join(layout.names)}")
    kept = [i for i, name in enumerate(layout.names) if name in hold]
    held = [i for i, name in enumerate(layout.names) if name in ("R", "m")] + kept
    free = [i for i in range(len(theta)) if i not in held]
    free2 = [i for i in range(len(theta)) if i not in kept]

    def sub(idx, theta_full):
        def f(part):
            full = theta_full.copy()
            full[idx] = part
            return residuals(full)
        return f

    # Stage 0: the stiffness's order of magnitude (the bulk moduli, together, on a coarse
    # grid, one simulation each), so that the local fits start near the rig however far the
    # configured model is.
    ig = [layout.names.index(g) for g in dict.fromkeys(config.model.bulk_moduli)
          if g not in hold]
    if ig:
        best = None
        for f in np.geomspace(0.1, 10.0, 11):
            trial = theta.copy()
            trial[ig] = theta[ig] + math.log(f)
            cost = float(np.sum(residuals(trial) ** 2))
            evaluations += 1
            if best is None or cost < best[0]:
                best = (cost, trial[ig])
        theta[ig] = best[1]
    res = least_squares(sub(free, theta), theta[free], bounds=(lo[free], hi[free]),
                        x_scale=scales[free], method="trf", diff_step=1e-4,
                        xtol=1e-8, ftol=1e-8, verbose=verbose)
    evaluations += res.nfev
    theta[free] = res.x
    res = least_squares(sub(free2, theta), theta[free2], bounds=(lo[free2], hi[free2]),
                        x_scale=scales[free2], method="trf", diff_step=1e-4,
                        xtol=1e-10, ftol=1e-10, verbose=verbose)
    evaluations += res.nfev
    theta[free2] = res.x
    J = np.zeros((len(res.fun), len(theta)))
    J[:, free2] = res.jac
    r = res.fun
    dof = max(1, len(r) - len(free2))
    s2 = float(np.dot(r, r)) / dof
    # The inflation of the channels: the residuals in time order, per channel.
    channels = _channels(theta, layout, experiments, config)
    noise = {"x_m": float(np.mean([e.noise_x_m for e in experiments])),
             **{f"P{j}_pa": float(np.mean([e.noise_p_pa for e in experiments]))
                for j in range(1, n + 1)}}
    inflation = max(max(correlation_inflation(v / noise[k]), block_inflation(v))
                    for k, v in channels.items())
    z = interval_z(len(layout.model_names))
    cov = np.zeros((len(theta), len(theta)))
    Jf = J[:, free2]
    try:
        cov_f = np.linalg.inv(Jf.T @ Jf) * s2 * inflation
    except np.linalg.LinAlgError:
        cov_f = np.linalg.pinv(Jf.T @ Jf) * s2 * inflation
    cov[np.ix_(free2, free2)] = cov_f
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    d = np.where(std > 0, std, 1.0)
    corr = (cov / np.outer(d, d)).tolist()
    values = layout.values(theta)
    estimates = {}
    for i, name in enumerate(layout.names):
        if layout.log[i]:
            low, high = math.exp(theta[i] - z * std[i]), math.exp(theta[i] + z * std[i])
            sd = values[name] * std[i]
        else:
            low, high = theta[i] - z * std[i], theta[i] + z * std[i]
            sd = std[i]
        estimates[name] = Estimate(name, values[name], low, high, float(sd),
                                   unit(config.model, name), float(layout.start[i]))
    rms = {k: float(np.sqrt(np.mean(v ** 2))) for k, v in channels.items()}
    return FitResult(
        estimates=estimates, phys=_plant(config, values),
        syringe_area_m2=config.syringe_area_m2 * values["area_factor"], rms=rms,
        noise=noise, inflation=float(inflation), cost=float(res.cost),
        n_samples=int(len(r)), seconds=time.perf_counter() - began,
        evaluations=int(evaluations), status=str(res.message), correlation=corr,
        names=tuple(layout.names), model_names=tuple(layout.model_names), z=float(z),
        interval=f"{LEVEL * 100:g} % jointly for the {len(layout.model_names)} model "
                 f"parameters (Bonferroni: z = {z:.3f}), from the Gauss-Newton covariance "
                 f"inflated x{inflation:.3g} by the residuals' correlation")
