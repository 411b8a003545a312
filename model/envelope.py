"""The validity envelope of the model: where eqs. (3)-(7) mean something.

- position: the model file's axis, open (the paper's ``-x0 < x < x_M - x0``: the square
  roots of eq. (3));
- pressures: ``-P_atm <= P <= P_max`` with ``P_max = pressure_ratio * Gamma0`` (Assumption 3,
  ``|P| << Gamma0``; default ratio 1e-3, i.e. 2 MPa for water; where each actuator has its
  own bulk modulus, the smallest);
- every other input: finite.

Everything downstream (the compiled extension, simulation, the rig) checks against this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import EnvelopeError
from .validate import real
from .params import ModelParams
from .plant import bulk_moduli

__all__ = ["Bound", "Envelope"]


@dataclass(frozen=True)
class Bound:
    """An allowed range for one scalar: ``low``/``high`` with each end open or closed."""

    low: float
    high: float
    unit: str
    low_closed: bool = False
    high_closed: bool = False

    def contains(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        above = value >= self.low if self.low_closed else value > self.low
        below = value <= self.high if self.high_closed else value < self.high
        return above and below

    def check(self, name: str, value: float) -> float:
        """``value`` as a float, or :class:`EnvelopeError` naming ``name``."""
        value = float(value)
        if not self.contains(value):
            raise EnvelopeError(name, value, self.low, self.high, self.unit,
                                self.low_closed, self.high_closed)
        return value




@dataclass(frozen=True)
class Envelope:
    """Bounds on the model's inputs, derived from the physical parameters.

    Attributes
    ----------
    x : Bound
        Position, m (open interval).
    pressure : Bound
        Relative pressure, Pa (closed interval).
    """

    x: Bound
    pressure: Bound

    @classmethod
    def from_params(cls, phys, pressure_ratio: float = 1e-3) -> "Envelope":
        """The envelope of ``phys`` (a :class:`PhysicalParams`: the paper's pair, or a
        :class:`~.params.ModelParams`: its model file's axis at its values);
        ``pressure_ratio`` sets ``P_max = ratio * Gamma0`` (the smallest actuator's bulk
        modulus where each has its own: :func:`~.plant.bulk_moduli`)."""

        real("Envelope.pressure_ratio", pressure_ratio, lambda v: 0 < v < 1, "in (0, 1)")
        if isinstance(phys, ModelParams):
            x_lo, x_hi = phys.model.axis(phys.values)
        else:
            x_lo, x_hi = -phys.x0, phys.x_M - phys.x0
        return cls(
            x=Bound(x_lo, x_hi, "m"),
            pressure=Bound(-phys.P_atm, pressure_ratio * min(bulk_moduli(phys)), "Pa",
                           True, True),
        )

    def bound(self, kind: str, unit: str = "") -> Bound:
        """The bound of an input kind: ``"x"``, ``"pressure"`` or ``"finite"`` (any unit)."""
        if kind == "x":
            return self.x
        if kind == "pressure":
            return self.pressure
        if kind == "finite":
            return Bound(-math.inf, math.inf, unit)
        if kind == "positive":
            return Bound(0.0, math.inf, unit)
        raise ValueError(f"bound kind = {kind!r} is not known: expected x, pressure, finite "
                         f"or positive")

    def sample(self, n: int, rng, margin: float = 1e-3, n_actuators: int = 2):
        """``n`` states ``(x, xdot, P_1, ..., P_N)`` drawn uniformly inside the envelope.

        ``margin`` is the fraction of each range kept clear of its ends; velocities are drawn
        in +-0.1 m/s.  Returns a float array of shape ``(n, 2 + n_actuators)``.
        """
        import numpy as np

        def uniform(b: Bound, size):
            span = b.high - b.low
            return rng.uniform(b.low + margin * span, b.high - margin * span, size)

        return np.column_stack([
            uniform(self.x, n),
            rng.uniform(-0.1, 0.1, n),
            *[uniform(self.pressure, n) for _ in range(n_actuators)],
        ])
