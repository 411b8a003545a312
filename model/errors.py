"""The errors of the numeric model: each names the quantity, the value and what is allowed."""

from __future__ import annotations

import math

__all__ = ["ParameterError", "EnvelopeError", "EvaluationError", "check"]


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


def check(name: str, value, ok: bool, allowed: str) -> None:
    """Raise :class:`ParameterError` unless ``ok``; non-finite values are never ok."""
    try:
        finite = math.isfinite(value)
    except TypeError:
        raise ParameterError(name, value, f"a real number {allowed}") from None
    if not finite or not ok:
        raise ParameterError(name, value, allowed)
