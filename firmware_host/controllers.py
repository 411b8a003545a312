"""What the host loop runs each cycle: a controller from measurements to pump requests.

The loop builds a :class:`ControlInput` from its measurements (filtered, zero-offset
corrected, SI) and calls :meth:`LoopController.step`; the :class:`ControlOutput` either
requests flows ``U1, U2`` (which the loop maps to plunger targets with Remark 2), or gives
the plunger targets themselves (an open-loop table).  Every controller derives from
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
           "check_start_position", "implied_flow"]


@dataclass(frozen=True)
class ControlInput:
    """One cycle's measurements, SI.

    Attributes
    ----------
    t_s : float
        Time since control started [s].
    dt_s : float
        Time since the previous cycle [s]; 0 on the first cycle.
    x_m, xdot_mps : float
        Payload position [m] and its filtered velocity estimate [m/s].
    P1_pa, P2_pa : float
        Actuator pressures [Pa] (optionally filtered), relative to the configured
        ``control.pressure_reference``: each sensor's reading at the start (``"start"``) or
        the atmosphere, ``control.atmosphere_mbar`` (``"atmosphere"``).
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
    P1_pa: float
    P2_pa: float
    x_star_m: float
    plunger_m: tuple
    plunger_target_m: tuple


@dataclass(frozen=True)
class ControlOutput:
    """One cycle's request.

    Attributes
    ----------
    U1_m3ps, U2_m3ps : float
        Flow rate requested into actuator 1 and 2 [m^3/s].
    F_hat_n, F_tilde_n : float
        The force observer's estimate and its error term [N] (0 for a controller without
        an observer).
    plunger_target_m : tuple of float or None
        The plunger targets themselves [m from step zero] (an open-loop table); None: the
        loop maps ``U1, U2`` to targets with Remark 2.
    """

    U1_m3ps: float
    U2_m3ps: float
    F_hat_n: float = 0.0
    F_tilde_n: float = 0.0
    plunger_target_m: tuple | None = None

    def non_finite(self) -> str | None:
        """The name of the first non-finite output, or None."""
        values = {"U1": self.U1_m3ps, "U2": self.U2_m3ps, "F_hat": self.F_hat_n,
                  "F_tilde": self.F_tilde_n}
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
    :meth:`check_setpoints`    before anything moves, with the schedule          accepts all
    :meth:`check_start`        before anything moves, with the pre-fill's start  accepts all
    :attr:`duration_s`         when no duration is given: the control time       None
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
    """

    log_columns: tuple = ()
    duration_s: float | None = None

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

    def check_setpoints(self, schedule) -> None:
        """Refuse, before anything moves, setpoints this controller cannot follow (raise
        :class:`~bellowpair.model.errors.ParameterError`).  Default: every setpoint is
        accepted."""

    def check_start(self, plunger_m) -> None:
        """Refuse, before anything moves, the plungers' start ``(p1, p2)`` [m from step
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
    phys : PhysicalParams
        The controller's model of the rig.
    gains : Gains
    law : {"shipped", "matching", "printed"}
        See :class:`bellowpair.compiled.Controller`.
    F_hat0_n : float
        Initial force estimate [N].
    envelope : Envelope, optional
        Where the controller's inputs are valid (default: the model's, ``P <= 1e-3
        Gamma0``); outside it :meth:`step` raises EnvelopeError.
    """

    name = "energy_shaping"  # (a class attribute overrides the base's property)

    def __init__(self, phys, gains, *, law: str = "shipped", F_hat0_n: float = 0.0,
                 envelope=None):
        from bellowpair.compiled import Controller

        if not math.isfinite(F_hat0_n):
            raise ValueError(f"F_hat0_n = {F_hat0_n!r}: expected a finite force in N")
        self._controller = Controller(phys, gains, law=law, envelope=envelope)
        self.law = law
        self.F_hat0_n = float(F_hat0_n)
        self.F_hat_n = self.F_hat0_n
        self._F_hat_dot = 0.0

    def __repr__(self) -> str:
        return f"EnergyShapingController(law={self.law!r}, F_hat={self.F_hat_n!r})"

    def reset(self, first: ControlInput) -> None:
        self.F_hat_n = self.F_hat0_n
        self._F_hat_dot = 0.0

    def step(self, inp: ControlInput) -> ControlOutput:
        self.F_hat_n += inp.dt_s * self._F_hat_dot
        U1, U2, F_hat_dot, F_tilde = self._controller.eval(
            inp.x_m, inp.xdot_mps, inp.P1_pa, inp.P2_pa, self.F_hat_n, inp.x_star_m)
        self._F_hat_dot = F_hat_dot
        return ControlOutput(U1, U2, self.F_hat_n, F_tilde)


def check_start_position(plunger_m, start_m: float, tolerance_m: float, what: str, expected: str,
                 why: str) -> None:
    """Both plungers at ``start_m`` within ``tolerance_m`` [m], else a ParameterError."""
    for j, p in enumerate(plunger_m, 1):
        if not (math.isfinite(p) and abs(p - start_m) <= tolerance_m):
            raise ParameterError(f"plunger {j} position at the start of {what}", p,
                                 f"{expected} within {tolerance_m!r} m ({why})")


def implied_flow(area_m2: float, targets: tuple, last: tuple, dt_s) -> tuple:
    """The flows ``U_j`` [m^3/s] that move plungers from ``last`` to ``targets`` [m] in
    ``dt_s`` [s] through a bore of ``area_m2`` (zero for ``dt_s = 0``)."""
    dt = real("dt_s", dt_s, lambda v: v >= 0, ">= 0 s")
    if dt == 0.0:
        return 0.0, 0.0
    return tuple(area_m2 * (p - q) / dt for p, q in zip(targets, last))
