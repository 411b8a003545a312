"""The errors of the numeric model: each names the quantity, the value and what is allowed."""

from __future__ import annotations

import math

__all__ = ["ParameterError", "EnvelopeError", "EvaluationError", "ModelError",
           "SimulationError"]


class ParameterError(ValueError):
    """A model parameter or gain that physics or the model's derivation does not allow.

    Attributes
    ----------
    name : str
        The parameter, e.g. ``"PhysicalParams.R"``.
    value : float
        What arrived.
    allowed : str
        What is allowed, e.g. ``"> 0 N*s/m"``.
    """

    def __init__(self, name: str, value, allowed: str):
        self.name = name
        self.value = value
        self.allowed = allowed
        super().__init__(f"{name} = {value!r} is not allowed: expected {allowed}")


class EnvelopeError(ValueError):
    """An input outside the model's validity envelope, or not finite.

    Attributes
    ----------
    name : str
        The input, e.g. ``"x"``.
    value : float
        What arrived.
    low, high : float
        The allowed range.
    unit : str
        Unit of ``value``, ``low`` and ``high``.
    closed : tuple of bool
        Whether each end of the range is allowed.
    """

    def __init__(self, name: str, value: float, low: float, high: float, unit: str,
                 low_closed: bool = False, high_closed: bool = False):
        self.name = name
        self.value = value
        self.low = low
        self.high = high
        self.unit = unit
        self.closed = (bool(low_closed), bool(high_closed))
        lo_br = "[" if low_closed else "("
        hi_br = "]" if high_closed else ")"
        what = "not finite" if not math.isfinite(value) else "outside the validity envelope"
        super().__init__(
            f"{name} = {value!r} {unit} is {what}: allowed {lo_br}{low!r}, {high!r}{hi_br} {unit}"
        )


class EvaluationError(ArithmeticError):
    """A compiled function returned a non-finite output for inputs inside the envelope."""


class ModelError(ValueError):
    """The model in ``model/`` cannot be derived, generated or checked as it is written.

    Raised where the model's equations are evaluated (CasADi code generation, the sympy
    checks, the interval enclosure of the mass), so that an edit to ``model/`` that breaks a
    step ends in one line naming the step and the cause, not in a traceback.

    Attributes
    ----------
    what : str
        The step or quantity, e.g. ``"the mass M(x) of eq. (5)"``.
    problem : str
        What went wrong, in words.
    """

    def __init__(self, what: str, problem: str):
        self.what = what
        self.problem = problem
        super().__init__(f"{what}: {problem}")

    @classmethod
    def wrap(cls, what: str, exc: BaseException) -> "ModelError":
        """A :class:`ModelError` for ``what`` caused by ``exc`` (its type and message)."""
        text = " ".join(str(exc).split()) or "(no message)"
        return cls(what, f"{type(exc).__name__}: {text}")


class SimulationError(RuntimeError):
    """An integration of the model stopped before its end (step size, step count, a
    non-finite rate); the message says where and why."""
