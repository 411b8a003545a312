"""What the host loop runs each cycle: a controller from measurements to pump requests.

The loop builds a :class:`ControlInput` from its measurements (filtered, zero-offset
corrected, SI) and calls :meth:`LoopController.step`; the :class:`ControlOutput` either
requests flows ``U1, U2`` (which the loop maps to plunger targets with Remark 2), or gives
the plunger targets themselves (an open-loop table).  Controllers never talk to the pumps,
the clock or the log: the loop does, the same way for every controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

__all__ = ["ControlInput", "ControlOutput", "LoopController", "EnergyShapingController"]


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
        Actuator pressures relative to their values at the start [Pa] (optionally filtered).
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


@runtime_checkable
class LoopController(Protocol):
    """A controller the host loop can run.

    Attributes
    ----------
    name : str
        Written to the log's sidecar (``"energy_shaping"``, ``"open_loop"``, ...).
    """

    name: str

    def reset(self, first: ControlInput) -> None:
        """Called once, with the first cycle's measurements, before the first step."""
        ...

    def step(self, inp: ControlInput) -> ControlOutput:
        """One cycle.  Must not raise for finite inputs inside the validity envelope."""
        ...


class EnergyShapingController:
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

    name = "energy_shaping"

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
