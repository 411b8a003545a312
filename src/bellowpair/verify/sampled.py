"""The sampled loop as the rig runs it, linearised at the equilibrium: a discrete-time model
of the whole loop, its spectral radius and its dominant mode, and the choice of ``k_U``.

:func:`~.tuning.check_tuning` checks the continuous-time conditions of Proposition 2.  The rig
does not run the continuous loop: it samples, differentiates, integrates the observer with
forward Euler, maps the flows to plunger targets (Remark 2), and the firmware spreads each
move over its own tick, one tick after the request.  This module builds that loop from the
model's own equations (the plant of :mod:`bellowpair.model.plant`, a control law of
:mod:`bellowpair.model.controller`, the stepper mapping of :mod:`bellowpair.model.stepper`,
all on the CasADi backend, differentiated by CasADi) and the host loop's timing, linearises
it at the equilibrium, and reports its eigenvalues.  Nothing of the law is written here.

One host cycle ``k`` (period ``T = 1 / sample_rate_hz``; times relative to the cycle's start
``t_k``), as ``firmware_host/loop.py`` and the firmware emulator do it:

1. **position** ``x_k = x(t_k)``; the filtered differentiator
   ``xdot_k = a_v xdot_{k-1} + (1 - a_v) (x_k - x_{k-1}) / T``, ``a_v = exp(-T/tau_v)``,
   ``tau_v = 1 / (2 pi velocity_cutoff_hz)`` (``filters.FilteredDifferentiator``);
2. **pressures** from the latest step replies: the firmware read them at its tick of the
   *previous* exchange, ``P_k = P(t_{k-1} + d_{k-1})`` (optionally low-passed:
   ``filters.LowPass``, linear hold);
3. **observer**, forward Euler over the period: ``F_hat_k = F_hat_{k-1} + T dF_hat/dt_{k-1}``
   (``EnergyShapingController``: the rate computed in cycle ``k-1`` advances the estimate in
   cycle ``k``); then the law ``(U_k, dF_hat/dt_k) = law(x_k, xdot_k, P_k, F_hat_k, x*)``
   with ``p = M(x) xdot`` (as the generated controller);
4. **stepper mapping**: the next plunger target ``x_s* = x_s0 + Delta_k``, ``x_s0`` the last
   target (``StepAccumulator.position_m``), ``Delta_k = g U_k`` with
   ``g = d x_s*/dU`` of ``stepper_target_gain`` (``k_U`` form: ``g = k_U 16 T/(15 S)``) or of
   ``stepper_target`` at ``t = T, T_f = 2T`` (min-jerk form, ``16 T/(15 S)``);
5. **the exchange and the firmware**: the request reaches the firmware after its wire time and
   is serviced at the firmware's next tick, ``t_k + d_k`` (the *tick phase* ``d_k``, ``0 <
   d_k <= 1/tick_hz``); at that tick the firmware reads the pressure (the reply of this
   exchange, used in cycle ``k+1``) and moves the plunger from the old target to the new one
   at a constant rate spread over one tick, ``T_mv = min(1/tick_hz, T)``: the flow into
   actuator ``j`` is ``S Delta_{j,k} / T_mv`` on ``[d_k, d_k + T_mv)``.  The move begun in
   cycle ``k-1`` still runs on ``[0, d_{k-1} + T_mv - T)``.
6. **plant**: eq. (7) of the plant's parameters (the controller's model by default; a
   mismatched one on request), linearised, with those piecewise-constant flows, discretised
   exactly over each piece (matrix exponential of the augmented ``[[A, B], [0, 0]]``).

The state of the discrete loop is ``(x, p, P_1..P_N)`` of the plant at ``t_k``, the previous
position and filtered velocity, the held pressures (and the pressure filter's state), the
observer's ``F_hat`` and last rate, and the move in progress ``Delta_{k-1}`` (N).  Plunger
positions are not in it: they integrate the flows and feed nothing back.

**Rates.**  The newer firmware serves one request a tick.  At a rate whose period is close to
a whole number of ticks (20.84 Hz: one tick; 10.42 Hz: two) the tick phase ``d`` is frozen
over a cycle and drifts slowly (20.84 vs 20.83 Hz: 0.015 ms a cycle; an overrun re-anchors the
loop's grid half a period after the late reply, see ``loop.py``); the one-cycle map is then
evaluated over the phases the loop can be in.  At other rates the phase follows a periodic
pattern of ``K`` cycles (``T/T_tick`` a fraction of denominator ``K``): the monodromy, the
product of the ``K`` maps, is used, and rates above the tick rate are refused (the firmware
cannot serve them).

**The equilibrium** is ``x = x*``, ``p = 0``, the observer at the load's force and the
pressures on the equilibrium set of the law (:func:`equilibrium`: for the paper's law a line,
``sum_j A_j P_j - dPhi/dx = F``, of dimension ``N - 1``).  Every point of that set is a fixed
point of the loop, so its tangent directions are eigenvectors of eigenvalue 1 of the
linearised map, whatever the tuning: *neutral*, not unstable.  They are found from the
continuous-time equilibrium conditions (the null space of their Jacobian), lifted to the
loop's state, checked to be fixed by the map, and **projected out**: the reported eigenvalues
are those of the map on the quotient space (the complement of the neutral directions), and
the neutral eigenvalues are reported separately (:attr:`SampledResult.neutral_eigenvalues`).

What is not modelled (small-signal analysis): the whole-step rounding (one step is
``1/steps_per_m`` of plunger; :attr:`SampledResult.step_pressure_pa` says what one step does
to a pressure), the clamp to the board's move per tick, the sensor noise and quantisation,
the 1 ms physics and sensor update of the emulator, the slipped ticks.

SI units inside: m, s, kg, N, Pa, m^3/s; rates in 1/s, frequencies in Hz (names say so).
"""

from __future__ import annotations

import cmath
import functools
import inspect
import math
from dataclasses import dataclass, field, replace

import numpy as np

from bellowpair.model.errors import ParameterError
from bellowpair.model.plant import bulk_moduli
from bellowpair.model.params import (GAIN_NAMES, Gains, ModelParams, PhysicalParams,
                                     param_layout, param_vector)
from bellowpair.model.validate import choice, real

__all__ = ["SampledRig", "SampledResult", "KUChoice", "GainSuggestion", "LAW_FUNCTIONS",
           "law_function", "sampled_loop", "equilibrium", "choose_k_u", "suggest_gains",
           "stiffen",
           "linear_cycle", "loop_map", "law_inputs", "TICK_HZ", "STEPPER_MAPPINGS", "STABLE_BELOW"]

#: The newer firmware's tick [Hz] (a 125 Hz timer divided by 6).
TICK_HZ = 125.0 / 6.0
#: The stepper mappings of the host loop (``control.stepper_mapping``).
STEPPER_MAPPINGS = ("gain", "min_jerk_2dt")
#: Stable means a spectral radius below this (the neutral modes excluded).
STABLE_BELOW = 1.0 - 1e-9
#: The request ``S<n>\n`` and the step reply ``NNNNNN,PPPPP,MMMMMME\n`` on the wire [bytes]
#: (115200 baud, 10 bits a byte); the reply's pressure is read at the tick, the reply written
#: ``reply_delay_s`` later.
_REQUEST_BYTES = 7
_REPLY_BYTES = 20
_BYTE_S = 10.0 / 115200.0

#: Law name -> the function of :mod:`bellowpair.model.controller` (a law added there as
#: ``control_law_<name>`` is found by :func:`law_function` without an entry here).
LAW_FUNCTIONS = {"shipped": "control_law", "matching": "control_law_matching",
                 "printed": "control_law_printed"}


# --------------------------------------------------------------------------------------
# the rig's timing and mapping


@dataclass(frozen=True)
class SampledRig:
    """What the sampled loop is made of, besides the model and the gains (SI).

    Attributes
    ----------
    sample_rate_hz : float
        The host loop's rate [Hz] (``control.sample_rate_hz``), at most the tick rate (plus
        0.1 %: the paper's 20.84 Hz against the firmware's 20.833 Hz).
    k_U : float
        The ``k_U`` form's gain (dimensionless, ``control.k_U``), > 0.
    stepper_mapping : {"gain", "min_jerk_2dt"}
    velocity_cutoff_hz : float
        The filtered differentiator's cut-off [Hz], below the Nyquist frequency.
    pressure_cutoff_hz : float or None
        The pressure low-pass [Hz], or None (off).
    syringe_area_m2 : float
        Syringe bore ``S`` [m^2].
    steps_per_m : float
        Plunger steps per metre (only for :attr:`SampledResult.step_pressure_pa`).
    tick_hz : float
        The firmware's tick [Hz]: one request served a tick, each move spread over a tick.
    reply_delay_s : float
        The reply is written this long after its tick [s] (the newer firmware: 15 ms).
    tick_phase_s : float or None
        The tick phase ``d`` [s]: from the start of a cycle to the tick that serves its
        request.  None: every phase the loop can be in (see :meth:`phases`) and the worst
        is reported.
    """

    sample_rate_hz: float = 20.84
    k_U: float = 0.7
    stepper_mapping: str = "gain"
    velocity_cutoff_hz: float = 2.0
    pressure_cutoff_hz: float | None = None
    syringe_area_m2: float = math.pi * (27e-3 / 2) ** 2
    steps_per_m: float = 400e3
    tick_hz: float = TICK_HZ
    reply_delay_s: float = 0.015
    tick_phase_s: float | None = None

    def __post_init__(self):
        real("tick_hz", self.tick_hz, lambda v: 0 < v <= 1000, "in (0, 1000] Hz")
        real("sample_rate_hz", self.sample_rate_hz,
             lambda v: 0 < v <= self.tick_hz * 1.001,
             f"in (0, {self.tick_hz * 1.001:.6g}] Hz (the firmware serves one request a "
             f"tick at {self.tick_hz:.6g} Hz)")
        real("k_U", self.k_U, lambda v: v > 0, "> 0 (dimensionless)")
        choice("stepper_mapping", self.stepper_mapping, STEPPER_MAPPINGS)
        nyquist = self.sample_rate_hz / 2
        real("velocity_cutoff_hz", self.velocity_cutoff_hz, lambda v: 0 < v < nyquist,
             f"in (0, {nyquist:g}) Hz (below the Nyquist frequency)")
        if self.pressure_cutoff_hz is not None:
            real("pressure_cutoff_hz", self.pressure_cutoff_hz, lambda v: 0 < v < nyquist,
                 f"in (0, {nyquist:g}) Hz, or None (off)")
        real("syringe_area_m2", self.syringe_area_m2, lambda v: v > 0, "> 0 m^2")
        real("steps_per_m", self.steps_per_m, lambda v: v > 0, "> 0 steps/m")
        real("reply_delay_s", self.reply_delay_s, lambda v: 0 <= v < self.tick_s,
             f"in [0, {self.tick_s:.6g}) s (one tick)")
        if self.tick_phase_s is not None:
            real("tick_phase_s", self.tick_phase_s,
                 lambda v: self.request_wire_s <= v <= self.request_wire_s + self.tick_s,
                 f"in [{self.request_wire_s:.3g}, {self.request_wire_s + self.tick_s:.6g}] "
                 "s (the request's wire time, plus up to one tick)")

    @classmethod
    def from_config(cls, config, **changes) -> "SampledRig":
        """The sampled rig of a rig configuration (a
        :class:`~bellowpair.firmware_host.config.RigConfig`, read duck-typed: this layer
        does not import the host runtime), with ``changes``."""
        ctl, flt = config.control, config.filters
        values = dict(sample_rate_hz=ctl.sample_rate_hz, k_U=ctl.k_U,
                      stepper_mapping=ctl.stepper_mapping,
                      velocity_cutoff_hz=flt.velocity_cutoff_hz,
                      pressure_cutoff_hz=flt.pressure_cutoff_hz,
                      syringe_area_m2=config.syringe_area_m2, steps_per_m=config.steps_per_m,
                      tick_hz=config.firmware.tick_hz)
        values.update(changes)
        return cls(**values)

    def replace(self, **changes) -> "SampledRig":
        return replace(self, **changes)

    @property
    def period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def tick_s(self) -> float:
        return 1.0 / self.tick_hz

    @property
    def move_s(self) -> float:
        """How long a move takes [s]: one tick, or the host period if shorter."""
        return min(self.tick_s, self.period_s)

    @property
    def request_wire_s(self) -> float:
        return _REQUEST_BYTES * _BYTE_S

    @property
    def reply_s(self) -> float:
        """From the tick to the reply fully read [s]: the reply delay and its wire time."""
        return self.reply_delay_s + _REPLY_BYTES * _BYTE_S

    def pattern(self):
        """``(K, n)``: the tick phase repeats every ``K`` cycles, ``K T ~ n T_tick``
        (``T/T_tick`` within 0.2 % of a fraction of denominator ``K <= 12``; else the
        closest with ``K <= 12``)."""
        ratio = self.period_s / self.tick_s
        best = None
        for K in range(1, 13):
            n = max(1, round(ratio * K))
            err = abs(ratio * K - n) / K
            if best is None or err < best[2] - 1e-12:
                best = (K, n, err)
            if err <= 0.002 * ratio:
                return K, n
        return best[0], best[1]

    def phase_sequence(self, d0_s: float) -> tuple:
        """The tick phases ``(d_0, ..., d_{K-1})`` [s] of :meth:`pattern`'s cycle from the
        first cycle's ``d0_s``: request ``k`` is served at the first tick after it
        arrives."""
        K, n = self.pattern()
        Ttick, w = self.tick_s, self.request_wire_s
        Tk = n * Ttick / K  # the period the pattern is exact for
        phi = d0_s - w
        return tuple(((phi - k * Tk) % Ttick) + w for k in range(K))

    def phases(self, n: int = 7) -> tuple:
        """The first cycle's tick phases the loop can be in [s], ``n`` of them.

        With one cycle to the pattern (a period of about a whole number of ticks): from the
        phase the loop's re-anchoring leaves (an overrun restarts the grid half a period
        after the late reply) up to the last phase before the reply comes after the next
        cycle is due (an overrun); at 20.84 Hz about 7 to 31 ms.  Otherwise the whole tick.
        """
        K, _ = self.pattern()
        w, T, Tt = self.request_wire_s, self.period_s, self.tick_s
        if self.tick_phase_s is not None:
            return (self.tick_phase_s,)
        if K == 1:
            hi = min(T - self.reply_s, w + Tt)
            after = self.reply_s + T / 2  # the grid restarts here after the tick
            lo = w + ((-after - w) % Tt)
            lo = min(max(lo, w), hi)
        else:
            lo, hi = w, w + Tt * (1 - 1.0 / n)
        if n == 1 or hi - lo < 1e-6:
            return (lo,)
        return tuple(lo + (hi - lo) * i / (n - 1) for i in range(n))

    def nominal_phase_s(self) -> float:
        """The phase the loop's re-anchoring leaves (the first of :meth:`phases`) [s]."""
        return self.phases(1)[0] if self.tick_phase_s is None else self.tick_phase_s

    def as_dict(self) -> dict:
        return {"sample_rate_hz": self.sample_rate_hz, "k_U": self.k_U,
                "stepper_mapping": self.stepper_mapping,
                "velocity_cutoff_hz": self.velocity_cutoff_hz,
                "pressure_cutoff_hz": self.pressure_cutoff_hz,
                "syringe_area_m2": self.syringe_area_m2, "steps_per_m": self.steps_per_m,
                "tick_hz": self.tick_hz, "reply_delay_s": self.reply_delay_s,
                "tick_phase_s": self.tick_phase_s}


# --------------------------------------------------------------------------------------
# the law, by name


def law_function(name: str):
    """The control law ``name`` of :mod:`bellowpair.model.controller`: a callable
    ``law(x, p, P, F_hat, x_star, prm, be, **extra) -> (U_1, ..., U_N)``.

    ``"shipped"``, ``"matching"``, ``"printed"`` (:data:`LAW_FUNCTIONS`); any law the module
    defines as ``control_law_<name>(x, p, P, F_hat, x_star, prm, be)``; and the
    co-contraction laws of its ``COCONTRACTION_MODES`` (``"cocontraction"``, ``"floor"``:
    ``control_law_cocontraction`` with a ``CoContraction`` built from the extra values
    ``P_c`` or ``P_floor`` [Pa], ``k_c`` [1/s] and ``w`` [Pa], the law's ``LAW_INPUTS``).
    A law's extra values are given to :func:`sampled_loop` as ``law_options`` (missing ones
    take the module's ``LAW_INPUT_DEFAULTS``); each is passed as a keyword argument if the
    law takes it, and set on the parameter namespace ``prm`` in any case.

    Raises
    ------
    ParameterError
        No such law.
    """
    from bellowpair.model import controller as ctl

    modes = getattr(ctl, "COCONTRACTION_MODES", {})
    known = dict(LAW_FUNCTIONS)
    for attr in dir(ctl):
        if attr.startswith("control_law_") and callable(getattr(ctl, attr)):
            known.setdefault(attr[len("control_law_"):], attr)
    for law in modes:
        known[law] = "control_law_cocontraction"
    if not isinstance(name, str) or name not in known:
        raise ParameterError("law", name, f"a control law of bellowpair.model.controller: "
                             f"{', '.join(sorted(known))}")
    if name in modes:
        mode = modes[name]

        def cocontraction(x, p, P, F_hat, x_star, prm, be, **extra):
            level = extra["P_c"] if mode == "mean" else extra["P_floor"]
            cc = ctl.CoContraction(level=level, k_c=extra["k_c"], mode=mode,
                                   width=extra.get("w") if mode == "floor" else None)
            return ctl.control_law_cocontraction(x, p, P, F_hat, x_star, cc, prm, be)

        cocontraction.law_inputs = tuple(n for n, _ in getattr(ctl, "LAW_INPUTS", {}).get(
            name, ()))
        return cocontraction
    return getattr(ctl, known[name])


def law_inputs(name: str) -> dict:
    """The extra values law ``name`` takes, with their defaults (SI): ``{}`` for the
    paper's laws; the module's ``LAW_INPUTS`` / ``LAW_INPUT_DEFAULTS`` otherwise."""
    from bellowpair.model import controller as ctl

    names = [n for n, _ in getattr(ctl, "LAW_INPUTS", {}).get(name, ())]
    defaults = getattr(ctl, "LAW_INPUT_DEFAULTS", {})
    return {n: float(defaults[n]) for n in names if n in defaults}


def _call_law(law, x, p, P, F_hat, x_star, prm, be, options: dict):
    if hasattr(law, "law_inputs"):  # a co-contraction law: takes every extra value
        return law(x, p, P, F_hat, x_star, prm, be, **options)
    try:
        params = inspect.signature(law).parameters
    except (TypeError, ValueError):
        params = {}
    var_kw = any(p_.kind is inspect.Parameter.VAR_KEYWORD for p_ in params.values())
    kwargs = {k: v for k, v in options.items() if var_kw or k in params}
    return law(x, p, P, F_hat, x_star, prm, be, **kwargs)


# --------------------------------------------------------------------------------------
# the model's functions, built once per (model, law, options) in CasADi


def _model_of(phys):
    """``(model, ModelFile)``: None for the paper's pair's PhysicalParams."""
    if isinstance(phys, PhysicalParams):
        return None
    if isinstance(phys, ModelParams):
        return phys.model
    raise ParameterError("phys", phys, "a PhysicalParams or a ModelParams")


_FUNCTIONS: dict = {}


def _functions(model, law: str, options: tuple):
    """:func:`_build_functions`, kept per (model's hash, law, option names)."""
    key = (None if model is None else model.sha256, law, tuple(k for k, _ in options))
    if key not in _FUNCTIONS:
        _FUNCTIONS[key] = _build_functions(model, law, options)
    return _FUNCTIONS[key]


def _build_functions(model_key, law: str, options: tuple):
    """CasADi Functions of the model ``model_key`` (``(ModelFile or None)``):

    - ``plant(z, U, F_0, F_x, params) -> zdot`` and its Jacobians (eq. (7), ``F = F_0 +
      F_x x``);
    - ``law(x, xdot, P, F_hat, x_star, params) -> (U, F_hat_dot)`` and its Jacobian in
      ``(x, xdot, P, F_hat)`` (``p = M(x) xdot``).
    """
    import casadi as ca

    from bellowpair.model import controller as ctl
    from bellowpair.model import plant
    from bellowpair.model.backend import casadi_backend
    from bellowpair.model.params import symbolic_params

    model = model_key
    be = casadi_backend()
    npar = len(param_layout(model))
    prm_vec = ca.SX.sym("params", npar)
    prm = symbolic_params(be, prm_vec, model)
    opts = dict(options)
    extra = ca.SX.sym("extra", len(opts)) if opts else ca.SX.sym("extra", 0)
    for i, key in enumerate(opts):
        setattr(prm, key, extra[i])
    n = plant.n_actuators(prm)
    x, p = be.sym("x"), be.sym("p")
    P = [be.sym(f"P{j}") for j in range(1, n + 1)]
    U = [be.sym(f"U{j}") for j in range(1, n + 1)]
    F0, Fx = be.sym("F_0"), be.sym("F_x")
    z = ca.vertcat(x, p, *P)
    u = ca.vertcat(*U)
    zdot = ca.vertcat(*[ca.SX(e) for e in plant.dynamics(x, p, P, U, F0 + Fx * x, prm, be)])
    f_plant = ca.Function("plant", [z, u, F0, Fx, prm_vec], [zdot, ca.jacobian(zdot, z),
                                                              ca.jacobian(zdot, u)])
    law_fn = law_function(law)
    F_hat, x_star, xdot = be.sym("F_hat"), be.sym("x_star"), be.sym("xdot")
    extra_kw = {k: extra[i] for i, k in enumerate(opts)}
    U_law = _call_law(law_fn, x, p, P, F_hat, x_star, prm, be, extra_kw)
    rate = ctl.observer_rate(x, p, P, F_hat, prm, be)
    outs = ca.substitute(ca.vertcat(*[ca.SX(e) for e in (*U_law, rate)]), p,
                         plant.mass(x, prm, be) * xdot)
    inputs = ca.vertcat(x, xdot, *P, F_hat)
    f_law = ca.Function("law", [inputs, x_star, prm_vec, extra],
                        [outs, ca.jacobian(outs, inputs)])
    mass = ca.Function("mass", [x, prm_vec], [ca.SX(plant.mass(x, prm, be))])
    areas = ca.Function("areas", [x, prm_vec],
                        [ca.vertcat(*[ca.SX(a) for a in plant.areas(x, prm, be)])])
    return {"plant": f_plant, "law": f_law, "mass": mass, "areas": areas, "n": n,
            "extra": tuple(opts)}


def _np(dm):
    return np.array(dm, dtype=float)


@functools.lru_cache(maxsize=8)
def _stepper_gain_function(mapping: str):
    """``d x_s*/dU`` [m per m^3/s] of Remark 2's mapping as a CasADi Function of ``(k_U, dt,
    S)``, from :mod:`bellowpair.model.stepper`."""
    import casadi as ca

    from bellowpair.model import stepper
    from bellowpair.model.backend import casadi_backend

    be = casadi_backend()
    U, kU, dt, S = (ca.SX.sym(n) for n in ("U", "k_U", "dt", "S"))
    if mapping == "gain":
        target = stepper.stepper_target_gain(U, 0, kU, dt, S, be)
    else:
        target = stepper.stepper_target(U, 0, dt, 2 * dt, S, be)
    return ca.Function("stepper_gain", [kU, dt, S], [ca.jacobian(ca.SX(target), U)])


def stepper_gain(rig: SampledRig) -> float:
    """``g = d x_s*/dU`` [m per m^3/s]: the plunger move per unit of requested flow."""
    f = _stepper_gain_function(rig.stepper_mapping)
    return float(f(rig.k_U, rig.period_s, rig.syringe_area_m2))


# --------------------------------------------------------------------------------------
# the equilibrium


@dataclass(frozen=True)
class Equilibrium:
    """The loop's equilibrium (SI).

    Attributes
    ----------
    x, F_hat : float
        ``x = x*`` [m], the observer state [N].
    P : tuple of float
        The pressures [Pa]: the point of the equilibrium set nearest to the atmosphere
        (``P = 0``) in the Gauss-Newton sense (minimum-norm steps from ``P = 0``).
    neutral : ndarray
        ``(N + 3) x m``: the equilibrium set's tangent directions in ``(x, p, P_1..P_N,
        F_hat)`` (``m = N - 1`` for the paper's law; 0 columns for a point).
    residual : float
        The largest scaled residual of the equilibrium conditions.
    """

    x: float
    F_hat: float
    P: tuple
    neutral: np.ndarray
    residual: float


def _params_vec(phys, gains, model):
    return np.array(param_vector(phys, gains, model), dtype=float)


def equilibrium(phys, gains, x_star_m: float, load_n: float, *, law: str = "shipped",
                law_options: dict | None = None, plant_phys=None,
                load_stiffness_n_per_m: float = 0.0) -> Equilibrium:
    """The equilibrium of the controller ``(phys, gains, law)`` on the plant ``plant_phys``
    (default ``phys``) under the load ``F = load_n + load_stiffness_n_per_m x`` [N, in -x]:
    ``x = x*``, ``p = 0``, the plant at rest (eq. (7) with the law's flows), the observer at
    rest.  Solved by Gauss-Newton with minimum-norm steps from ``P = 0``, ``F_hat = F``.

    Raises
    ------
    ParameterError
        No equilibrium found (the conditions' residual does not vanish).
    """
    model = _model_of(phys)
    plant_phys = phys if plant_phys is None else plant_phys
    fns = _functions(model, law, tuple(sorted((law_options or {}).items())))
    n = fns["n"]
    pc = _params_vec(phys, gains, model)
    pp = _params_vec(plant_phys, gains, model)
    extra = np.array([v for _, v in sorted((law_options or {}).items())], dtype=float)
    A = _np(fns["areas"](x_star_m, pc)).ravel()
    F = load_n + load_stiffness_n_per_m * x_star_m
    f_scale = max(1.0, abs(F))
    p_scale = f_scale / max(float(np.abs(A).mean()), 1e-30)
    M = float(fns["mass"](x_star_m, pc))

    def residual(v):
        x, p, P, Fh = v[0], v[1], v[2:2 + n], v[2 + n]
        xdot = p / M
        out, J = fns["law"](np.r_[x, xdot, P, Fh], x_star_m, pc, extra)
        out, J = _np(out).ravel(), _np(J)
        U = out[:n]
        zdot, Az, Bu = fns["plant"](np.r_[x, p, P], U, load_n, load_stiffness_n_per_m, pp)
        zdot, Az, Bu = _np(zdot).ravel(), _np(Az), _np(Bu)
        # d(U, rate)/d(x, p, P, F_hat): the law's inputs are (x, xdot = p/M, P, F_hat)
        Jz = np.zeros((n + 1, n + 3))
        Jz[:, 0] = J[:, 0]
        Jz[:, 1] = J[:, 1] / M
        Jz[:, 2:2 + n] = J[:, 2:2 + n]
        Jz[:, 2 + n] = J[:, 2 + n]
        r = np.r_[zdot, out[n]]
        Jr = np.zeros((n + 3, n + 3))
        Jr[:n + 2, :n + 2] = Az
        Jr[:n + 2, :] += Bu @ Jz[:n]
        Jr[n + 2, :] = Jz[n]
        return r, Jr

    # Unknowns in their typical sizes; each row normalised by its Jacobian's norm.
    Mv = max(M, 1e-12)
    col_scale = np.r_[1e-3, 1e-3 * Mv, np.full(n, p_scale), f_scale]
    v = np.r_[x_star_m, 0.0, np.zeros(n), F]
    # x = x* and p = 0 are the regulation goal; only (P, F_hat) are solved for.
    free = np.r_[2:3 + n]

    def scaled(v):
        r, Jr = residual(v)
        Js = Jr * col_scale[None, :]
        norm = np.linalg.norm(Js, axis=1)
        norm[norm == 0] = 1.0
        return r / norm, Js / norm[:, None]

    for _ in range(60):
        rs, Jn = scaled(v)
        step = np.linalg.lstsq(Jn[:, free], -rs, rcond=1e-10)[0]
        v[free] += step * col_scale[free]
        if np.max(np.abs(step)) < 1e-13:
            break
    rs, Jn = scaled(v)
    res = float(np.max(np.abs(rs)))
    if not res < 1e-8:
        raise ParameterError("equilibrium", f"x* = {x_star_m!r} m, load {load_n!r} N",
                             f"a state where the law {law!r} and the plant come to rest "
                             f"(no equilibrium found: scaled residual {res:.3g})")
    # The equilibrium set's tangent: the null space of the conditions' Jacobian (all of
    # (x, p, P, F_hat) free), rows normalised, columns scaled.
    _, s, Vt = np.linalg.svd(Jn)
    tol = 1e-9 * max(s.max(), 1.0)
    rank = int(np.sum(s > tol))
    null = Vt[rank:].T * col_scale[:, None]
    return Equilibrium(x=float(v[0]), F_hat=float(v[2 + n]), P=tuple(map(float, v[2:2 + n])),
                       neutral=null, residual=res)


# --------------------------------------------------------------------------------------
# the linearised loop


def _expm_pair(A, B, tau):
    """``(Phi, Gamma)`` of ``zdot = A z + B u`` over ``tau`` with ``u`` held: the matrix
    exponential of ``[[A, B], [0, 0]] tau``."""
    from scipy.linalg import expm

    nz, nu = B.shape
    Maug = np.zeros((nz + nu, nz + nu))
    Maug[:nz, :nz] = A
    Maug[:nz, nz:] = B
    E = expm(Maug * tau)
    return E[:nz, :nz], E[:nz, nz:]


class _Linear:
    """The loop's pieces, linearised: plant ``(A, B)`` at the equilibrium, the law's
    Jacobian ``J`` in ``(x, xdot, P, F_hat)`` (rows ``U_1..U_N, F_hat_dot``); the matrix
    exponentials of ``(A, B)`` are kept by length (they do not depend on ``k_U``)."""

    def __init__(self, A, B, J, n):
        self.A, self.B, self.J, self.n = A, B, J, n
        self._expm = {}

    def expm(self, tau: float):
        key = round(tau, 15)
        if key not in self._expm:
            self._expm[key] = _expm_pair(self.A, self.B, tau)
        return self._expm[key]


class _Layout:
    """Indices of the discrete loop's state."""

    def __init__(self, n: int, pressure_filter: bool):
        self.n = n
        i = 0

        def take(k):
            nonlocal i
            s = slice(i, i + k)
            i += k
            return s

        self.z = take(n + 2)
        self.x_prev = take(1)
        self.v_f = take(1)
        self.P_held = take(n)
        self.y_P = take(n) if pressure_filter else None
        self.u_P = take(n) if pressure_filter else None
        self.F_hat = take(1)
        self.F_dot = take(1)
        self.delta = take(n)
        self.size = i

    def names(self) -> tuple:
        n = self.n
        out = ["x", "p"] + [f"P{j}" for j in range(1, n + 1)] + ["x_prev", "xdot_f"]
        out += [f"P{j}_held" for j in range(1, n + 1)]
        if self.y_P is not None:
            out += [f"P{j}_filtered" for j in range(1, n + 1)]
            out += [f"P{j}_filter_input" for j in range(1, n + 1)]
        out += ["F_hat", "F_hat_dot"] + [f"delta{j}" for j in range(1, n + 1)]
        return tuple(out)


def linear_cycle(lin: _Linear, rig: SampledRig, d_prev_s: float, d_s: float):
    """The one-cycle map ``xi_{k+1} = Phi_k xi_k`` of the linearised loop (see the module
    docstring), for the previous cycle's tick phase ``d_prev_s`` and this one's ``d_s``
    [s].  Returns ``(Phi_k, layout)``."""
    n = lin.n
    L = _Layout(n, rig.pressure_cutoff_hz is not None)
    N = L.size
    I = np.eye(N)
    T, S, Tmv = rig.period_s, rig.syringe_area_m2, rig.move_s

    def E(s):
        return I[s]

    X = E(L.z)[0:1]
    V = (X - E(L.x_prev)) / T
    tau_v = 1.0 / (2 * math.pi * rig.velocity_cutoff_hz)
    a_v = math.exp(-T / tau_v)
    XD = a_v * E(L.v_f) + (1 - a_v) * V
    if L.y_P is not None:
        tau_p = 1.0 / (2 * math.pi * rig.pressure_cutoff_hz)
        a_p = math.exp(-T / tau_p)
        u = E(L.P_held)
        PM = a_p * E(L.y_P) + (1 - a_p) * u + (a_p - (1 - a_p) * tau_p / T) * (u - E(L.u_P))
    else:
        PM = E(L.P_held)
    FH = E(L.F_hat) + T * E(L.F_dot)
    IN = np.vstack([X, XD, PM, FH])
    OUT = lin.J @ IN
    DL = stepper_gain(rig) * OUT[:n]
    flow_prev = (S / Tmv) * E(L.delta)
    flow_new = (S / Tmv) * DL
    # The pieces of the cycle: the previous move's tail, nothing, the new move, nothing.
    e_prev = min(max(0.0, d_prev_s + Tmv - T), d_s)
    e_new = min(d_s + Tmv, T)
    pieces = [(e_prev, flow_prev), (d_s - e_prev, None), (e_new - d_s, flow_new),
              (T - e_new, None)]
    Z = E(L.z)
    t = 0.0
    Z_at_tick = None
    for length, flow in pieces:
        if t >= d_s - 1e-15 and Z_at_tick is None:
            Z_at_tick = Z.copy()
        if length > 0:
            Phi, Gam = lin.expm(length)
            Z = Phi @ Z + (Gam @ flow if flow is not None else 0.0)
        t += length
    if Z_at_tick is None:
        Z_at_tick = Z.copy()
    new = np.zeros((N, N))
    new[L.z] = Z
    new[L.x_prev] = X
    new[L.v_f] = XD
    new[L.P_held] = Z_at_tick[2:2 + n]
    if L.y_P is not None:
        new[L.y_P] = PM
        new[L.u_P] = E(L.P_held)
    new[L.F_hat] = FH
    new[L.F_dot] = OUT[n:n + 1]
    new[L.delta] = DL
    return new, L


def _lift_neutral(eq: Equilibrium, L: _Layout) -> np.ndarray:
    """The equilibrium set's tangent directions in the loop's state: every copy of a
    variable moves with it (held and filtered pressures with ``P``, the previous position
    with ``x``), rates and moves stay 0."""
    n = L.n
    m = eq.neutral.shape[1]
    out = np.zeros((L.size, m))
    for c in range(m):
        v = eq.neutral[:, c]
        out[L.z, c] = v[:n + 2]
        out[L.x_prev, c] = v[0]
        out[L.P_held, c] = v[2:2 + n]
        if L.y_P is not None:
            out[L.y_P, c] = v[2:2 + n]
            out[L.u_P, c] = v[2:2 + n]
        out[L.F_hat, c] = v[2 + n]
    return out


def _state_scale(L: _Layout, M: float, p_scale: float, f_scale: float, T: float) -> np.ndarray:
    """Typical sizes of the state's entries (for orthogonality and norms)."""
    s = np.ones(L.size)
    n = L.n
    s[L.z] = np.r_[1e-3, 1e-3 * M, np.full(n, p_scale)]
    s[L.x_prev] = 1e-3
    s[L.v_f] = 1e-3
    s[L.P_held] = p_scale
    if L.y_P is not None:
        s[L.y_P] = p_scale
        s[L.u_P] = p_scale
    s[L.F_hat] = f_scale
    s[L.F_dot] = f_scale
    s[L.delta] = 1e-6
    return s


def _quotient_eigs(Phi, Vn, scale):
    """Eigenvalues of ``Phi`` on the quotient by the invariant subspace ``span(Vn)``, and
    those on ``span(Vn)``; in scaled coordinates (``scale``: the state's typical sizes)."""
    D = np.diag(scale)
    Di = np.diag(1.0 / scale)
    Ps = Di @ Phi @ D
    if Vn.shape[1] == 0:
        return np.linalg.eigvals(Ps), np.zeros(0, dtype=complex), 0.0
    Vs = Di @ Vn
    Q, _ = np.linalg.qr(Vs, mode="complete")
    m = Vs.shape[1]
    Vq, W = Q[:, :m], Q[:, m:]
    # Phi V = V C (C = I for fixed points): how far from invariant, and the neutral block.
    C = Vq.T @ Ps @ Vq
    leak = float(np.linalg.norm(W.T @ Ps @ Vq))
    return np.linalg.eigvals(W.T @ Ps @ W), np.linalg.eigvals(C), leak


# --------------------------------------------------------------------------------------
# the result


@dataclass(frozen=True)
class SampledResult:
    """The sampled loop at one tuning, linearised at the equilibrium.

    Attributes
    ----------
    rig : SampledRig
    gains : Gains
    law : str
    x_star_m, load_n : float
        The setpoint [m] and the load [N, in -x].
    equilibrium : Equilibrium
    spectral_radius : float
        Of the loop's map per host cycle, the neutral modes excluded (the worst over the
        tick phases); for a pattern of ``K`` cycles, the monodromy's to the power ``1/K``.
    decay_rate_per_s : float
        The dominant mode's decay rate ``-ln(spectral_radius) / T`` [1/s] (negative:
        growth).
    frequency_hz : float
        The dominant mode's frequency [Hz] (0: a real mode; for ``K > 1`` aliased to the
        pattern's rate).
    stable : bool
        ``spectral_radius < 1`` (:data:`STABLE_BELOW`).
    worst_phase_s : float
        The tick phase of the worst case [s] (the first cycle's, for ``K > 1``).
    by_phase : tuple of (float, float, float)
        ``(phase [s], spectral radius, frequency [Hz])`` at every phase evaluated.
    eigenvalues : ndarray
        The map's eigenvalues at the worst phase, neutral ones excluded, largest first.
    neutral_eigenvalues : ndarray
        The eigenvalues on the equilibrium set's tangent directions (1 for a fixed-point
        set), excluded from the spectral radius.
    neutral_leak : float
        How far the map is from leaving those directions invariant (0 exactly; a check).
    continuous_decay_rate_per_s, continuous_frequency_hz : float
        The dominant mode of the continuous closed loop (law on eq. (7), flows applied at
        once, no sampling), linearised at the same equilibrium, for comparison.
    pattern : tuple of int
        ``(K, n)`` of :meth:`SampledRig.pattern`.
    stepper_gain : float
        ``g = dx_s*/dU`` [m per m^3/s].
    step_pressure_pa : float
        One plunger step into the actuator of the smallest volume at the equilibrium with
        the payload held, ``Gamma0 S / (V steps_per_m)`` [Pa]: the quantisation not
        modelled.
    """

    rig: SampledRig
    gains: Gains
    law: str
    x_star_m: float
    load_n: float
    equilibrium: Equilibrium
    spectral_radius: float
    decay_rate_per_s: float
    frequency_hz: float
    stable: bool
    worst_phase_s: float
    by_phase: tuple
    eigenvalues: np.ndarray
    neutral_eigenvalues: np.ndarray
    neutral_leak: float
    continuous_decay_rate_per_s: float
    continuous_frequency_hz: float
    pattern: tuple
    stepper_gain: float
    step_pressure_pa: float
    law_options: dict = field(default_factory=dict)

    def summary(self) -> str:
        """One line: verdict, spectral radius, the dominant mode."""
        r = self.rig
        mapping = (f"k_U = {r.k_U:g}" if r.stepper_mapping == "gain"
                   else "min-jerk 2dt mapping")
        verdict = "stable" if self.stable else "UNSTABLE"
        mode = (f"{self.frequency_hz:.3g} Hz" if self.frequency_hz > 0 else "real")
        return (f"sampled loop at {r.sample_rate_hz:g} Hz, {mapping}: {verdict}, spectral "
                f"radius {self.spectral_radius:.6f} per cycle (neutral modes excluded: "
                f"{len(self.neutral_eigenvalues)}), dominant mode decay "
                f"{self.decay_rate_per_s:.4g} 1/s, {mode} (worst tick phase "
                f"{self.worst_phase_s * 1e3:.1f} ms)")

    def as_dict(self) -> dict:
        g = self.gains
        return {"rig": self.rig.as_dict(),
                "gains": {name: getattr(g, name) for name in GAIN_NAMES},
                "law": self.law, "law_options": dict(self.law_options),
                "x_star_m": self.x_star_m, "load_n": self.load_n,
                "equilibrium": {"x_m": self.equilibrium.x, "F_hat_n": self.equilibrium.F_hat,
                                "P_pa": list(self.equilibrium.P),
                                "neutral_directions": int(self.equilibrium.neutral.shape[1])},
                "spectral_radius": self.spectral_radius,
                "decay_rate_per_s": self.decay_rate_per_s,
                "frequency_hz": self.frequency_hz, "stable": self.stable,
                "worst_phase_s": self.worst_phase_s,
                "by_phase": [list(b) for b in self.by_phase],
                "neutral_eigenvalues": [[float(e.real), float(e.imag)]
                                        for e in self.neutral_eigenvalues],
                "neutral_leak": self.neutral_leak,
                "continuous_decay_rate_per_s": self.continuous_decay_rate_per_s,
                "continuous_frequency_hz": self.continuous_frequency_hz,
                "pattern": list(self.pattern), "stepper_gain": self.stepper_gain,
                "step_pressure_pa": self.step_pressure_pa}


def _check_gains(gains):
    if not isinstance(gains, Gains):
        raise ParameterError("gains", gains, "a bellowpair.model.Gains")
    return gains


def loop_map(phys, gains: Gains, rig: SampledRig, *, d_prev_s: float, d_s: float,
             x_star_m: float, load_n: float = 0.0, load_stiffness_n_per_m: float = 0.0,
             law: str = "shipped", law_options: dict | None = None, plant_phys=None):
    """The linearised loop's one-cycle map at the equilibrium, in full (neutral directions
    included), for the tick phases ``d_prev_s`` (the previous cycle's) and ``d_s`` [s].

    Returns
    -------
    Phi : ndarray
        ``xi_{k+1} = Phi xi_k`` for the deviations ``xi`` from the equilibrium.
    names : tuple of str
        The state's entries, in order (``x, p, P1.., x_prev, xdot_f, P1_held.., F_hat,
        F_hat_dot, delta1..``; SI).
    equilibrium : Equilibrium
    neutral : ndarray
        The equilibrium set's tangent directions in that state (columns).
    """
    plant_phys = phys if plant_phys is None else plant_phys
    law_function(law)
    options = {**law_inputs(law), **dict(law_options or {})}
    eq, lin, _M, _A = _prepared(phys, gains, float(x_star_m), float(load_n),
                                float(load_stiffness_n_per_m), law,
                                tuple(sorted(options.items())), plant_phys)
    Phi, L = linear_cycle(lin, rig, d_prev_s, d_s)
    return Phi, L.names(), eq, _lift_neutral(eq, L)


@functools.lru_cache(maxsize=64)
def _prepared(phys, gains, x_star_m, load_n, load_k, law, options: tuple, plant_phys):
    """The equilibrium and the linearised pieces (independent of the rig's timing and
    mapping: cached for scans over ``k_U``)."""
    law_options = dict(options)
    eq = equilibrium(phys, gains, x_star_m, load_n, law=law, law_options=law_options,
                     plant_phys=plant_phys, load_stiffness_n_per_m=load_k)
    model = _model_of(phys)
    fns = _functions(model, law, options)
    n = fns["n"]
    pc = _params_vec(phys, gains, model)
    pp = _params_vec(plant_phys, gains, model)
    extra = np.array([v for _, v in options], dtype=float)
    _, J = fns["law"](np.r_[eq.x, 0.0, eq.P, eq.F_hat], x_star_m, pc, extra)
    _, A, B = fns["plant"](np.r_[eq.x, 0.0, eq.P], np.zeros(n), load_n, load_k, pp)
    lin = _Linear(A=_np(A), B=_np(B), J=_np(J), n=n)
    M = float(fns["mass"](eq.x, pc))
    areas = _np(fns["areas"](eq.x, pc)).ravel()
    return eq, lin, M, areas


def _dominant(eigs):
    k = int(np.argmax(np.abs(eigs)))
    return eigs[k]


def _continuous_mode(lin: _Linear, M: float, eq: Equilibrium):
    """The continuous closed loop's dominant mode (neutral directions excluded):
    ``(decay rate [1/s], frequency [Hz])``."""
    n = lin.n
    # state (x, p, P, F_hat); the law reads xdot = p/M
    Jz = np.zeros((n + 1, n + 3))
    Jz[:, 0] = lin.J[:, 0]
    Jz[:, 1] = lin.J[:, 1] / M
    Jz[:, 2:2 + n] = lin.J[:, 2:2 + n]
    Jz[:, 2 + n] = lin.J[:, 2 + n]
    Acl = np.zeros((n + 3, n + 3))
    Acl[:n + 2, :n + 2] = lin.A
    Acl[:n + 2] += lin.B @ Jz[:n]
    Acl[n + 2] = Jz[n]
    Vn = eq.neutral
    if Vn.shape[1]:
        Q, _ = np.linalg.qr(Vn, mode="complete")
        W = Q[:, Vn.shape[1]:]
        eigs = np.linalg.eigvals(W.T @ Acl @ W)
    else:
        eigs = np.linalg.eigvals(Acl)
    lam = eigs[int(np.argmax(eigs.real))]
    return float(-lam.real), float(abs(lam.imag) / (2 * math.pi))


def sampled_loop(phys, gains: Gains, rig: SampledRig, *, x_star_m: float | None = None,
                 load_n: float = 0.0, load_stiffness_n_per_m: float = 0.0,
                 law: str = "shipped", law_options: dict | None = None, plant_phys=None,
                 n_phases: int = 7) -> SampledResult:
    """The sampled loop ``rig`` running the controller ``(phys, gains, law)`` on the plant
    ``plant_phys`` (default: the controller's model), linearised at its equilibrium.

    Parameters
    ----------
    phys : PhysicalParams or ModelParams
        The controller's model (any model file: ``ModelParams(load_model(FILE))``).
    gains : Gains
    rig : SampledRig
    x_star_m : float, optional
        The setpoint [m]; default the middle of the model's axis for a model file, 0 for
        the paper's pair.
    load_n : float
        The constant load [N, acting in -x]: a mass ``m`` on the pulley is ``m g``.
    load_stiffness_n_per_m : float
        A load ``F_x x`` on top [N/m].
    law : str
        A control law by name (:func:`law_function`).
    law_options : dict, optional
        The law's extra values (SI), e.g. ``{"P_c": 2000.0, "k_c": 2.0}``.
    plant_phys : PhysicalParams or ModelParams, optional
        The plant's parameters if they differ from the controller's model (mismatch).
    n_phases : int
        Tick phases evaluated when ``rig.tick_phase_s`` is None.

    Raises
    ------
    ParameterError
        A bad value (named), or no equilibrium.
    """
    _check_gains(gains)
    if not isinstance(rig, SampledRig):
        raise ParameterError("rig", rig, "a SampledRig")
    model = _model_of(phys)
    plant_phys = phys if plant_phys is None else plant_phys
    if _model_of(plant_phys) is not model and (
            model is None or _model_of(plant_phys) is None
            or _model_of(plant_phys).sha256 != model.sha256):
        raise ParameterError("plant_phys", plant_phys, "parameters of the controller's model")
    if x_star_m is None:
        if model is None:
            x_star_m = 0.0
        else:
            lo, hi = model.axis(dict(phys.values))
            x_star_m = 0.5 * (lo + hi)
    real("x_star_m", x_star_m, None, "a setpoint in m")
    real("load_n", load_n, None, "a force in N")
    real("load_stiffness_n_per_m", load_stiffness_n_per_m, None, "a stiffness in N/m")
    from bellowpair.model.envelope import Envelope

    env = Envelope.from_params(phys)
    if not env.x.low < x_star_m < env.x.high:
        raise ParameterError("x_star_m", x_star_m, f"a setpoint inside the model's axis "
                             f"({env.x.low:.6g}, {env.x.high:.6g}) m")
    law_function(law)
    law_options = {**law_inputs(law), **dict(law_options or {})}
    for k, v in law_options.items():
        real(f"law option {k}", v, None, "a finite number (SI)")
    eq, lin, M, A_areas = _prepared(phys, gains, float(x_star_m), float(load_n),
                                    float(load_stiffness_n_per_m), law,
                                    tuple(sorted(law_options.items())), plant_phys)
    f_scale = max(1.0, abs(load_n))
    p_scale = f_scale / max(float(np.abs(A_areas).mean()), 1e-30)
    K, nt = rig.pattern()
    T = rig.period_s
    worst = None
    by_phase = []
    for d0 in rig.phases(n_phases):
        seq = rig.phase_sequence(d0) if K > 1 else (d0,)
        Phi = None
        for k in range(K):
            Ak, L = linear_cycle(lin, rig, seq[k - 1], seq[k])
            Phi = Ak if Phi is None else Ak @ Phi
        Vn = _lift_neutral(eq, L)
        scale = _state_scale(L, M, p_scale, f_scale, T)
        eigs, neutral, leak = _quotient_eigs(Phi, Vn, scale)
        lam = _dominant(eigs)
        rho = abs(lam) ** (1.0 / K)
        freq = abs(cmath.phase(lam)) / (2 * math.pi * K * T)
        by_phase.append((float(d0), float(rho), float(freq)))
        if worst is None or rho > worst[1]:
            worst = (d0, rho, freq, eigs, neutral, leak)
    d0, rho, freq, eigs, neutral, leak = worst
    order = np.argsort(-np.abs(eigs))
    decay = -math.log(rho) / T if rho > 0 else math.inf
    c_decay, c_freq = _continuous_mode(lin, M, eq)
    # One step into the stiffest actuator, the payload held: Gamma0_j S / (V_j steps_per_m).
    pp = _params_vec(plant_phys, gains, model)
    Vs = _volumes(model, eq.x, pp)
    step_pa = max(g / v for g, v in zip(bulk_moduli(plant_phys), Vs)) \
        * rig.syringe_area_m2 / rig.steps_per_m
    return SampledResult(
        rig=rig, gains=gains, law=law, x_star_m=float(x_star_m), load_n=float(load_n),
        equilibrium=eq, spectral_radius=float(rho), decay_rate_per_s=float(decay),
        frequency_hz=float(freq), stable=bool(rho < STABLE_BELOW), worst_phase_s=float(d0),
        by_phase=tuple(by_phase), eigenvalues=eigs[order], neutral_eigenvalues=neutral,
        neutral_leak=float(leak), continuous_decay_rate_per_s=c_decay,
        continuous_frequency_hz=c_freq, pattern=(K, nt), stepper_gain=stepper_gain(rig),
        step_pressure_pa=float(step_pa), law_options=law_options)


_VOLUMES: dict = {}


def _volume_function(model):
    key = None if model is None else model.sha256
    if key not in _VOLUMES:
        _VOLUMES[key] = _build_volume_function(model)
    return _VOLUMES[key]


def _build_volume_function(model):
    import casadi as ca

    from bellowpair.model import plant
    from bellowpair.model.backend import casadi_backend
    from bellowpair.model.params import symbolic_params

    be = casadi_backend()
    vec = ca.SX.sym("params", len(param_layout(model)))
    prm = symbolic_params(be, vec, model)
    x = be.sym("x")
    return ca.Function("volumes", [x, vec],
                       [ca.vertcat(*[ca.SX(v) for v in plant.volumes(x, prm, be)])])


def _volumes(model, x, pvec):
    return tuple(_np(_volume_function(model)(x, pvec)).ravel())


# --------------------------------------------------------------------------------------
# choosing k_U (and suggesting gains)


@dataclass(frozen=True)
class KUChoice:
    """:func:`choose_k_u`'s choice.

    Attributes
    ----------
    k_U : float
        The chosen gain (dimensionless).
    result : SampledResult
        The sampled loop with it (worst over the tick phases).
    stable_range : tuple of float
        ``(k_lo, k_hi)``: the scanned ``k_U`` whose worst case is stable, around the choice.
    scan : tuple of (float, float)
        ``(k_U, worst decay rate [1/s])`` of the scan.
    margin : float
        ``min(k_U / k_lo, k_hi / k_U)``: how far ``k_U`` can be off by a factor and stay
        stable (the gain margin of the mapping).
    """

    k_U: float
    result: SampledResult
    stable_range: tuple
    scan: tuple
    margin: float

    def summary(self) -> str:
        lo, hi = self.stable_range
        return (f"chosen k_U = {self.k_U:.4g}: predicted decay "
                f"{self.result.decay_rate_per_s:.4g} 1/s (time constant "
                f"{1 / self.result.decay_rate_per_s:.3g} s) worst over the tick phases; "
                f"stable for k_U in [{lo:.3g}, {hi:.3g}] (gain margin x{self.margin:.3g})")


def choose_k_u(phys, gains: Gains, rig: SampledRig, *, k_min: float = 0.05,
               k_max: float = 8.0, n: int = 48, min_margin: float = 1.25,
               plants: tuple = (), **options) -> KUChoice:
    """Choose ``k_U`` for a rig: the largest worst-case decay rate (over the tick phases,
    and over ``plants`` if given) among the ``k_U`` whose stability survives a factor
    ``min_margin`` either way; a log-spaced scan of ``n`` values in ``[k_min, k_max]``,
    refined by golden-section search around the best.

    Parameters
    ----------
    phys, gains, rig
        As :func:`sampled_loop` (``rig.k_U`` is ignored; ``rig.stepper_mapping`` is set to
        ``"gain"``).
    k_min, k_max : float
        The scan's range (> 0).
    n : int
        Scan points (>= 5).
    min_margin : float
        The chosen ``k_U`` times and divided by this must still be stable (>= 1); if no
        ``k_U`` has that margin, the most stable one is chosen and its margin reported.
    plants : tuple of PhysicalParams or ModelParams
        Plants besides the controller's model to be robust against (e.g. a mismatched one).
    **options
        For :func:`sampled_loop` (``x_star_m``, ``load_n``, ``law``, ...).

    Raises
    ------
    ParameterError
        A bad value, or no ``k_U`` in the range is stable.
    """
    real("k_min", k_min, lambda v: v > 0, "> 0")
    real("k_max", k_max, lambda v: v > k_min, f"> k_min = {k_min!r}")
    real("min_margin", min_margin, lambda v: v >= 1, ">= 1")
    if not (isinstance(n, int) and n >= 5):
        raise ParameterError("n", n, "an integer >= 5")
    base = rig.replace(stepper_mapping="gain")
    candidates = (None,) + tuple(plants)

    def worst(k):
        res = None
        for pl in candidates:
            r = sampled_loop(phys, gains, base.replace(k_U=float(k)), plant_phys=pl,
                             **options)
            if res is None or r.spectral_radius > res.spectral_radius:
                res = r
        return res

    ks = np.geomspace(k_min, k_max, n)
    results = [worst(k) for k in ks]
    decay = np.array([r.decay_rate_per_s for r in results])
    stable = decay > 0
    if not stable.any():
        raise ParameterError("k_U", f"[{k_min:g}, {k_max:g}]",
                             "a range holding a stable k_U: none of the scanned values gives "
                             "a stable sampled loop (change the gains or the rate)")
    step = ks[1] / ks[0]

    def is_stable(k):
        return worst(k).stable

    # The margin-feasible candidates: stable at k/min_margin and k*min_margin too.
    feasible = []
    for i, k in enumerate(ks):
        if stable[i] and is_stable(k / min_margin) and is_stable(k * min_margin):
            feasible.append(i)
    pool = feasible if feasible else list(np.flatnonzero(stable))
    i = max(pool, key=lambda j: decay[j])
    # Golden-section refinement of the decay rate in [ks[i-1], ks[i+1]] (log scale).
    lo, hi = math.log(ks[max(i - 1, 0)]), math.log(ks[min(i + 1, n - 1)])
    gr = (math.sqrt(5) - 1) / 2
    a, b = lo, hi
    c, d = b - gr * (b - a), a + gr * (b - a)
    fc, fd = worst(math.exp(c)).decay_rate_per_s, worst(math.exp(d)).decay_rate_per_s
    for _ in range(20):
        if fc > fd:
            b, d, fd = d, c, fc
            c = b - gr * (b - a)
            fc = worst(math.exp(c)).decay_rate_per_s
        else:
            a, c, fc = c, d, fd
            d = a + gr * (b - a)
            fd = worst(math.exp(d)).decay_rate_per_s
    k_best = math.exp((a + b) / 2)
    best = worst(k_best)
    if best.decay_rate_per_s < decay[i]:
        k_best, best = float(ks[i]), results[i]
    if feasible and not (is_stable(k_best / min_margin) and is_stable(k_best * min_margin)):
        k_best, best = float(ks[i]), results[i]
    # The stable interval around the choice, on the scan's grid, refined by bisection.
    j_lo = j_hi = int(np.argmin(np.abs(np.log(ks / k_best))))
    while j_lo > 0 and stable[j_lo - 1]:
        j_lo -= 1
    while j_hi < n - 1 and stable[j_hi + 1]:
        j_hi += 1

    def edge(k_in, k_out):
        for _ in range(30):
            mid = math.sqrt(k_in * k_out)
            if is_stable(mid):
                k_in = mid
            else:
                k_out = mid
        return k_in

    k_lo = edge(ks[j_lo], ks[j_lo] / step) if j_lo > 0 else float(ks[0])
    k_hi = edge(ks[j_hi], ks[j_hi] * step) if j_hi < n - 1 else float(ks[-1])
    k_lo = min(k_lo, k_best)
    k_hi = max(k_hi, k_best)
    margin = min(k_best / k_lo, k_hi / k_best)
    return KUChoice(k_U=float(k_best), result=best, stable_range=(float(k_lo), float(k_hi)),
                    scan=tuple((float(k), float(r.decay_rate_per_s))
                               for k, r in zip(ks, results)),
                    margin=float(margin))


@dataclass(frozen=True)
class GainSuggestion:
    """:func:`suggest_gains`' suggestion.

    Attributes
    ----------
    gains : Gains
    choice : KUChoice
        The ``k_U`` chosen with them.
    tried : int
        Admissible tunings evaluated.
    """

    gains: Gains
    choice: KUChoice
    tried: int

    def summary(self) -> str:
        g = self.gains
        return (f"suggested gains k_p = {g.k_p:g}, k_m = {g.k_m:g}, k_i = {g.k_i:g}, "
                f"alpha = {g.alpha:g} with k_U = {self.choice.k_U:.4g}: predicted decay "
                f"{self.choice.result.decay_rate_per_s:.4g} 1/s (of {self.tried} admissible "
                "tunings tried)")


def suggest_gains(phys, gains: Gains, rig: SampledRig, *, factors=(0.5, 1.0, 2.0),
                  **options) -> GainSuggestion:
    """Suggest gains for the sampled loop: every tuning ``gains`` times a factor of
    ``factors`` in each of ``k_p, k_m, k_i, alpha`` that satisfies the continuous-time
    conditions over the envelope (:func:`~.tuning.check_tuning`), each with its ``k_U``
    (:func:`choose_k_u`, a coarse scan), and the one of the largest predicted decay.

    Raises
    ------
    ParameterError
        No admissible tuning gives a stable sampled loop.
    """
    import itertools

    from .tuning import check_tuning

    _check_gains(gains)
    best = None
    tried = 0
    coarse = dict(n=12, min_margin=options.pop("min_margin", 1.25))
    for fs in itertools.product(factors, repeat=4):
        g = gains.replace(**{name: getattr(gains, name) * f
                             for name, f in zip(GAIN_NAMES, fs)})
        if not check_tuning(g, phys).holds:
            continue
        tried += 1
        try:
            c = choose_k_u(phys, g, rig, **coarse, **options)
        except ParameterError:
            continue
        if best is None or c.result.decay_rate_per_s > best[1].result.decay_rate_per_s:
            best = (g, c)
    if best is None:
        raise ParameterError("gains", gains, "a tuning near which some admissible gains give "
                             "a stable sampled loop (none found)")
    g, c = best
    c = choose_k_u(phys, g, rig, min_margin=coarse["min_margin"], **options)
    return GainSuggestion(gains=g, choice=c, tried=tried)


def stiffen(phys, gains: Gains, rig: SampledRig, *, margin: float = 2.0,
            k_p_max: float | None = None, step: float = math.sqrt(2.0),
            min_margin: float = 1.25, **options) -> GainSuggestion:
    """The stiffest desired potential ``k_p`` the sampled loop allows: the law made faster by
    accounting for the sampling, the delays and the steppers (``k_m, k_i, alpha`` kept).

    ``k_p`` enters none of Proposition 2's conditions (:func:`~.tuning.check_tuning` holds
    for every ``k_p > 0`` if it holds for one): what bounds it is the sampled loop.  From
    ``gains.k_p`` upwards by factors ``step``, each ``k_p`` gets its ``k_U``
    (:func:`choose_k_u`, margin ``min_margin``); it is admissible if the loop is still
    stable at ``margin`` times that ``k_p`` with the same ``k_U`` (a gain margin on the
    stiffness: a plant stiffer or softer than the model, a load, a late tick).  The
    admissible ``k_p`` of the largest predicted decay is returned.

    Parameters
    ----------
    phys, gains, rig, **options
        As :func:`choose_k_u` (``x_star_m``, ``load_n``, ``law``, ``plants``, ...).
    margin : float
        The stiffness gain margin, > 1 (default 2).
    k_p_max : float, optional
        Where the scan stops [N/m] (default ``gains.k_p * 2**12``).
    step : float
        The scan's factor, > 1.
    min_margin : float
        ``k_U``'s margin for :func:`choose_k_u`.

    Raises
    ------
    ParameterError
        A bad value, or not even ``gains.k_p`` is admissible.
    """
    _check_gains(gains)
    real("margin", margin, lambda v: v > 1, "> 1 (a factor on k_p)")
    real("step", step, lambda v: v > 1, "> 1")
    k_p_max = gains.k_p * 2.0 ** 12 if k_p_max is None else real(
        "k_p_max", k_p_max, lambda v: v >= gains.k_p, f">= k_p = {gains.k_p:g} N/m")
    best = None
    tried = 0
    i = 0
    k_p = gains.k_p
    while k_p <= k_p_max * (1 + 1e-12):
        g = gains.replace(k_p=float(f"{k_p:.12g}"))  # 4 * sqrt(2)**12 is 256, not 256.00..06
        tried += 1
        try:
            c = choose_k_u(phys, g, rig, n=16, min_margin=min_margin, **options)
        except ParameterError:
            break  # no stable k_U at this stiffness: stiffer is worse
        plants = options.get("plants", ())
        rest = {k: v for k, v in options.items() if k != "plants"}
        stiff_ok = all(sampled_loop(phys, g.replace(k_p=float(g.k_p * margin)),
                                    rig.replace(k_U=c.k_U, stepper_mapping="gain"),
                                    plant_phys=pl, **rest).stable
                       for pl in (None, *plants))
        if not stiff_ok:
            break
        if best is None or c.result.decay_rate_per_s > best.choice.result.decay_rate_per_s:
            best = GainSuggestion(gains=g, choice=c, tried=tried)
        i += 1
        k_p = gains.k_p * step ** i
    if best is None:
        raise ParameterError("gains.k_p", gains.k_p,
                             f"a stiffness whose sampled loop stays stable at {margin:g} times "
                             "it (none: lower k_p, or change the rate or the other gains)")
    return GainSuggestion(gains=best.gains, choice=best.choice, tried=tried)
