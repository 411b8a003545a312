"""What the host loop runs each cycle: a controller from measurements to pump requests.

The loop builds a :class:`ControlInput` from its measurements (filtered, zero-offset
corrected, SI; one pressure per actuator, ``P_pa``) and calls :meth:`LoopController.step`;
the :class:`ControlOutput` either requests flows ``U1 .. UN`` (which the loop maps to plunger
targets with Remark 2), or gives the plunger targets themselves (an open-loop table).  The
paper's pair (``N = 2``) keeps its names: ``ControlInput(..., P1_pa, P2_pa, ...)``,
``ControlOutput(U1_m3ps, U2_m3ps, ...)``, ``inp.P1_pa``, ``out.U2_m3ps``.  Every controller derives from
:class:`LoopController`, which declares the optional hooks the loop calls (log columns and
values, setpoint and start checks, duration, description) with their defaults.  Controllers
never talk to the pumps, the clock or the log: the loop does, the same way for every
controller.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

__all__ = ["ControlInput", "ControlOutput", "LoopController", "EnergyShapingController",
           "check_start_position", "implied_flow", "numbered_attribute",
           "pair_or_sequence"]


def _sequence(name: str, values) -> tuple:
    if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
        raise TypeError(f"{name} must be a sequence of numbers (one per actuator), got "
                        f"{values!r}")
    values = tuple(values)
    if not values:
        raise TypeError(f"{name} must have one value per actuator (at least one)")
    return values


def pair_or_sequence(owner: str, names: tuple, pair: tuple, name: str, values,
                     element: str) -> tuple:
    """The per-actuator values given either as the pair's two (``pair``, the arguments
    ``names``) or as one sequence ``name`` of N (``element`` names its entries in the error:
    ``"P1, ..., PN"``), never both: a TypeError naming what is missing or doubled."""
    if values is None:
        if any(v is None for v in pair):
            raise TypeError(f"{owner} needs {' and '.join(names)} (the pair), or {name} = "
                            f"({element})")
        return tuple(pair)
    if any(v is not None for v in pair):
        raise TypeError(f"{owner} takes {name} or {', '.join(names)}, not both")
    return values


def numbered_attribute(obj, name: str, prefix: str, suffix: str, field: str):
    """``obj.<prefix><j><suffix>`` as the ``j``-th (1-based) entry of the tuple
    ``obj.<field>``: the by-actuator names (``P1_pa``, ``U2_m3ps``, ``p3_m``) of a value that
    holds one entry per actuator.  For ``__getattr__``; raises AttributeError otherwise."""
    middle = name[len(prefix):len(name) - len(suffix)]
    if name.startswith(prefix) and name.endswith(suffix) and middle.isdigit():
        values = obj.__dict__.get(field, ())
        if 1 <= int(middle) <= len(values):
            return values[int(middle) - 1]
    raise AttributeError(f"{type(obj).__name__!r} object has no attribute {name!r}")


@dataclass(frozen=True, init=False)
class ControlInput:
    """One cycle's measurements, SI, for ``N`` actuators.

    Construct it as the pair always has, ``ControlInput(t_s, dt_s, x_m, xdot_mps, P1_pa,
    P2_pa, x_star_m, plunger_m, plunger_target_m)``, or for any ``N`` with the pressures as
    one sequence, ``ControlInput(t_s, dt_s, x_m, xdot_mps, P_pa=(P1, ..., PN),
    x_star_m=..., plunger_m=..., plunger_target_m=...)``.

    Attributes
    ----------
    t_s : float
        Time since control started [s].
    dt_s : float
        Time since the previous cycle [s]; 0 on the first cycle.
    x_m, xdot_mps : float
        Payload position [m] and its filtered velocity estimate [m/s].
    P_pa : tuple of float
        Actuator pressures ``(P1, ..., PN)`` [Pa] (optionally filtered), relative to the
        configured ``control.pressure_reference``: each sensor's reading at the start
        (``"start"``) or the atmosphere, ``control.atmosphere_mbar`` (``"atmosphere"``).
        ``P1_pa``, ``P2_pa``, ... are its entries.
    x_star_m : float
        The setpoint [m].
    plunger_m : tuple of float
        Each syringe plunger's position from the firmware's step counts [m], measured from
        the firmware's step zero (the end of calibration); index 0 is actuator 1.
    plunger_target_m : tuple of float
        The plunger targets commanded last cycle, unrounded [m].
    """

    t_s: float
    dt_s: float
    x_m: float
    xdot_mps: float
    P_pa: tuple
    x_star_m: float
    plunger_m: tuple
    plunger_target_m: tuple

    def __init__(self, t_s, dt_s, x_m, xdot_mps, P1_pa=None, P2_pa=None, x_star_m=None,
                 plunger_m=None, plunger_target_m=None, *, P_pa=None):
        P_pa = pair_or_sequence("ControlInput", ("P1_pa", "P2_pa"), (P1_pa, P2_pa), "P_pa",
                                P_pa, "P1, ..., PN")
        if x_star_m is None or plunger_m is None or plunger_target_m is None:
            raise TypeError("ControlInput needs x_star_m, plunger_m and plunger_target_m")
        for name, value in (("t_s", t_s), ("dt_s", dt_s), ("x_m", x_m),
                            ("xdot_mps", xdot_mps), ("P_pa", _sequence("P_pa", P_pa)),
                            ("x_star_m", x_star_m), ("plunger_m", tuple(plunger_m)),
                            ("plunger_target_m", tuple(plunger_target_m))):
            object.__setattr__(self, name, value)

    @property
    def n_actuators(self) -> int:
        """``N``, the number of pressures."""
        return len(self.P_pa)

    def __getattr__(self, name: str):
        return numbered_attribute(self, name, "P", "_pa", "P_pa")  # P1_pa, P2_pa, ...


@dataclass(frozen=True, init=False)
class ControlOutput:
    """One cycle's request, for ``N`` actuators.

    Construct it as the pair always has, ``ControlOutput(U1_m3ps, U2_m3ps, F_hat_n=0.0,
    F_tilde_n=0.0, plunger_target_m=None)``, or for any ``N`` with the flows as one
    sequence, ``ControlOutput(U_m3ps=(U1, ..., UN), F_hat_n=..., ...)``.

    Attributes
    ----------
    U_m3ps : tuple of float
        Flow rate requested into each actuator ``(U1, ..., UN)`` [m^3/s]; ``U1_m3ps``,
        ``U2_m3ps``, ... are its entries.
    F_hat_n, F_tilde_n : float
        The force observer's estimate and its error term [N] (0 for a controller without
        an observer).
    plunger_target_m : tuple of float or None
        The plunger targets themselves [m from step zero] (an open-loop table); None: the
        loop maps ``U1 .. UN`` to targets with Remark 2.
    """

    U_m3ps: tuple
    F_hat_n: float
    F_tilde_n: float
    plunger_target_m: tuple | None

    def __init__(self, U1_m3ps=None, U2_m3ps=None, F_hat_n: float = 0.0,
                 F_tilde_n: float = 0.0, plunger_target_m=None, *, U_m3ps=None):
        U_m3ps = pair_or_sequence("ControlOutput", ("U1_m3ps", "U2_m3ps"), (U1_m3ps, U2_m3ps),
                                  "U_m3ps", U_m3ps, "U1, ..., UN")
        object.__setattr__(self, "U_m3ps", _sequence("U_m3ps", U_m3ps))
        object.__setattr__(self, "F_hat_n", F_hat_n)
        object.__setattr__(self, "F_tilde_n", F_tilde_n)
        object.__setattr__(self, "plunger_target_m",
                           None if plunger_target_m is None else tuple(plunger_target_m))

    @property
    def n_actuators(self) -> int:
        """``N``, the number of flows."""
        return len(self.U_m3ps)

    def __getattr__(self, name: str):
        return numbered_attribute(self, name, "U", "_m3ps", "U_m3ps")  # U1_m3ps, U2_m3ps, ...

    def non_finite(self) -> str | None:
        """The name of the first non-finite output, or None."""
        values = {f"U{j}": u for j, u in enumerate(self.U_m3ps, 1)}
        values.update({"F_hat": self.F_hat_n, "F_tilde": self.F_tilde_n})
        if self.plunger_target_m is not None:
            values.update({f"plunger{j + 1}_target": v
                           for j, v in enumerate(self.plunger_target_m)})
        for name, value in values.items():
            if not math.isfinite(value):
                return f"{name} = {value!r}"
        return None


class LoopController(abc.ABC):
    """What the host loop runs: the base of every controller.

    A controller defines :meth:`step` (required); every other hook has a default here, and
    the loop calls each of them, the same way for every controller:

    =========================  ================================================  ============
    hook                       the loop calls it                                 default
    =========================  ================================================  ============
    :attr:`name`               for the log's metadata                            class name
    :meth:`reset`              once, with the first control cycle's input        nothing
    :meth:`step`               every control cycle                               (required)
    :attr:`log_columns`        when the run log is opened: extra columns         ``()``
    :meth:`log_values`         every control cycle: those columns' values        ``{}``
    :meth:`check_model`        before anything moves, with the rig's model       accepts all
    :meth:`check_setpoints`    before anything moves, with the schedule          accepts all
    :meth:`check_start`        before anything moves, with the pre-fill's start  accepts all
    :attr:`duration_s`         when no duration is given: the control time       None
    :attr:`n_actuators`        before anything moves: the pumps it drives        None (any)
    :meth:`describe`           when the run log is opened: its details           None
    =========================  ================================================  ============

    Attributes
    ----------
    log_columns : tuple of (str, str)
        Extra run-log columns ``(name, unit)`` whose values :meth:`log_values` gives (before
        control starts they are logged as -1).
    duration_s : float or None
        How long control should run [s] (e.g. a sweep's whole length); None: the loop's
        default (the schedule's last breakpoint plus 10 s).
    n_actuators : int or None
        How many pumps the controller drives (its flows and plunger targets); the loop
        refuses it on a rig of another number before anything moves.  None: as many as the
        rig has (it reads ``inp.n_actuators``).
    """

    log_columns: tuple = ()
    duration_s: float | None = None
    n_actuators: int | None = None

    @property
    def name(self) -> str:
        """Written to the log's sidecar (``"energy_shaping"``, ``"open_loop"``, ...);
        default: the class name."""
        return type(self).__name__

    def reset(self, first: ControlInput) -> None:
        """Called once, with the first control cycle's measurements, before the first
        :meth:`step`; may refuse the state (:class:`~bellowpair.model.errors.ParameterError`,
        a clean loop fault).  Default: nothing."""

    @abc.abstractmethod
    def step(self, inp: ControlInput) -> ControlOutput:
        """One cycle.  Must not raise for finite inputs inside the validity envelope."""

    def log_values(self, t_s: float) -> dict:
        """The values of :attr:`log_columns` at ``t_s`` [s since control started].
        Default: ``{}`` (no columns)."""
        return {}

    def check_model(self, model) -> None:
        """Refuse, before anything moves, a rig whose model (a
        :class:`~bellowpair.model.modelfile.ModelFile`, ``RigConfig.model``) this controller
        was not made for (raise :class:`~bellowpair.model.errors.ParameterError`; an
        open-loop table holds only on the model it was calibrated on).  Default: any model
        is accepted."""

    def check_setpoints(self, schedule) -> None:
        """Refuse, before anything moves, setpoints this controller cannot follow (raise
        :class:`~bellowpair.model.errors.ParameterError`).  Default: every setpoint is
        accepted."""

    def check_start(self, plunger_m) -> None:
        """Refuse, before anything moves, the plungers' start ``(p1, ..., pN)`` [m from step
        zero] that the pre-fill will leave (raise
        :class:`~bellowpair.model.errors.ParameterError`).  Default: any start is
        accepted."""

    def describe(self) -> dict | None:
        """JSON-ready details for the run log's metadata (``controller_details``), or None
        (the default: nothing to add)."""
        return None


class EnergyShapingController(LoopController):
    """The paper's energy-shaping controller with its force observer, from the generated C
    (nothing of the law is written here).

    Each step evaluates the compiled controller at the measurements and the current
    estimate ``F_hat``, and integrates the observer over the *actual* elapsed time: the
    derivative computed in one cycle advances ``F_hat`` by the time until the next cycle
    (forward Euler, ``F_hat_k = F_hat_{k-1} + dt_k * dF_hat/dt_{k-1}``, with ``dt_k`` the
    measured cycle period, so a late cycle integrates the longer interval it really was).

    Parameters
    ----------
    phys : PhysicalParams or ModelParams
        The controller's model of the rig.
    gains : Gains
    law : {"shipped", "matching", "printed", "cocontraction", "floor"}
        See :class:`bellowpair.compiled.Controller`.
    law_inputs : tuple of float
        The law's inputs after ``x_star`` (:data:`bellowpair.model.controller.LAW_INPUTS`):
        ``()`` for the paper's laws, ``(P_c, k_c)`` [Pa, 1/s] for ``"cocontraction"``,
        ``(P_floor, k_c, w)`` [Pa, 1/s, Pa] for ``"floor"``; checked against the envelope
        when the controller is made.
    F_hat0_n : float
        Initial force estimate [N].
    envelope : Envelope, optional
        Where the controller's inputs are valid (default: the model's, ``P <= 1e-3
        Gamma0``); outside it :meth:`step` raises EnvelopeError.
    model : ModelFile, optional, keyword only
        The model of ``N`` actuators the compiled controller is built for (None: the paper's
        pair, the installed extension; :attr:`RigConfig.compiled_model`).  Its ``eval`` takes
        ``(x, xdot, P1..PN, F_hat, x_star)`` and gives ``(U1..UN, F_hat_dot, F_tilde)``.

    Raises
    ------
    ParameterError
        ``model`` is given but the compiled layer has no models yet (its ``Controller``
        takes no ``model``), naming what is missing.
    """

    name = "energy_shaping"  # (a class attribute overrides the base's property)

    def __init__(self, phys, gains, *, law: str = "shipped", law_inputs: tuple = (),
                 F_hat0_n: float = 0.0, envelope=None, model=None):
        from bellowpair.compiled import Controller

        if not math.isfinite(F_hat0_n):
            raise ValueError(f"F_hat0_n = {F_hat0_n!r}: expected a finite force in N")
        self._controller = Controller(phys, gains, law=law, envelope=envelope, model=model)
        names = self._controller.law_input_names
        law_inputs = tuple(law_inputs)
        if len(law_inputs) != len(names):
            raise ParameterError(f"law_inputs of law {law!r}", law_inputs,
                                 f"{len(names)} values ({', '.join(names) or 'none'})")
        for name, value in zip(names, law_inputs):
            port = next(p for p in self._controller.spec.inputs if p.name == name)
            self._controller.envelope.bound(port.bound, port.unit).check(name, value)
        self.law_inputs = law_inputs
        self.n_actuators = 2 if model is None else model.n_actuators
        self.model = model
        self.law = law
        self.F_hat0_n = float(F_hat0_n)
        self.F_hat_n = self.F_hat0_n
        self._F_hat_dot = 0.0

    @classmethod
    def from_config(cls, config, **changes) -> "EnergyShapingController":
        """The controller a :class:`~.config.RigConfig` describes: its model, gains, envelope
        and ``control.law`` with that law's inputs (``changes`` override the keywords)."""
        kw = dict(law=config.control.law, law_inputs=config.control.law_inputs,
                  envelope=config.envelope, model=config.compiled_model)
        kw.update(changes)
        return cls(config.phys, config.control.gains, **kw)

    def __repr__(self) -> str:
        return f"EnergyShapingController(law={self.law!r}, F_hat={self.F_hat_n!r})"

    def describe(self) -> dict:
        """The law and its inputs (``{"law": ..., "P_c": ..., "k_c": ...}``)."""
        return self.details(self.law, self.law_inputs)

    @staticmethod
    def details(law: str, law_inputs: tuple) -> dict:
        """``{"law": law, <input name>: value, ...}``: what :meth:`describe` gives for a law
        and its inputs (:data:`~bellowpair.model.controller.LAW_INPUTS`' names)."""
        from bellowpair.model.controller import LAW_INPUTS

        names = [name for name, _unit in LAW_INPUTS[law]]
        return {"law": law, **dict(zip(names, law_inputs))}

    def reset(self, first: ControlInput) -> None:
        self.F_hat_n = self.F_hat0_n
        self._F_hat_dot = 0.0

    def step(self, inp: ControlInput) -> ControlOutput:
        self.F_hat_n += inp.dt_s * self._F_hat_dot
        *U, F_hat_dot, F_tilde = self._controller.eval(
            inp.x_m, inp.xdot_mps, *inp.P_pa, self.F_hat_n, inp.x_star_m, *self.law_inputs)
        self._F_hat_dot = F_hat_dot
        return ControlOutput(U_m3ps=U, F_hat_n=self.F_hat_n, F_tilde_n=F_tilde)


def check_start_position(plunger_m, start_m: float, tolerance_m: float, what: str, expected: str,
                 why: str) -> None:
    """Every plunger at ``start_m`` within ``tolerance_m`` [m], else a ParameterError."""
    for j, p in enumerate(plunger_m, 1):
        if not (math.isfinite(p) and abs(p - start_m) <= tolerance_m):
            raise ParameterError(f"plunger {j} position at the start of {what}", p,
                                 f"{expected} within {tolerance_m!r} m ({why})")


def implied_flow(area_m2: float, targets: tuple, last: tuple, dt_s) -> tuple:
    """The flows ``U_j`` [m^3/s] that move plungers from ``last`` to ``targets`` [m] in
    ``dt_s`` [s] through a bore of ``area_m2`` (zero for ``dt_s = 0``)."""
    dt = real("dt_s", dt_s, lambda v: v >= 0, ">= 0 s")
    if dt == 0.0:
        return tuple(0.0 for _ in targets)
    return tuple(area_m2 * (p - q) / dt for p, q in zip(targets, last))
