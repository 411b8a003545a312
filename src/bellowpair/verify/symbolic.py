"""Sympy machinery for the exact checks: symbols, a structured zero test, counterexamples.

Identities are proven on the generic-geometry backend (``V_1(x), V_2(x)`` unspecified
functions), so a proof holds for any differentiable volumes — in particular eq. (3) — and
the expressions stay small.  The zero test expands, and only if that is not already zero
puts the expression over one denominator and expands the numerator: no blanket
``simplify``.  A claim that fails gets a concrete state where it fails, evaluated at
40 digits with the real eq. (3) geometry and the default :class:`PhysicalParams`.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import mpmath
import sympy as sp

from bellowpair.model import GAIN_PRESETS, PhysicalParams
from bellowpair.model.backend import sympy_backend, sympy_generic_backend
from bellowpair.model.params import PARAM_LAYOUT, param_vector, symbolic_params
from bellowpair.model.plant import volumes

__all__ = ["Symbols", "symbols", "is_zero", "exact_rationals", "specialise", "evaluate",
           "CounterExample", "find_counterexample", "DEFAULT_STATE"]

_STATE_NAMES = ("x", "p", "P1", "P2", "F_hat", "x_star", "F")


@dataclass
class Symbols:
    """The symbols of one proof: state, inputs, parameters (``prm``) and the backend."""

    be: object
    prm: SimpleNamespace
    x: sp.Symbol
    p: sp.Symbol
    P1: sp.Symbol
    P2: sp.Symbol
    F_hat: sp.Symbol
    x_star: sp.Symbol
    F: sp.Symbol

    @property
    def state(self):
        return (self.x, self.p, self.P1, self.P2, self.F_hat, self.x_star, self.F)


def symbols(generic: bool = True) -> Symbols:
    """Fresh symbols; ``generic`` selects unspecified volumes ``V_j(x)``."""
    be = sympy_generic_backend() if generic else sympy_backend()
    prm = symbolic_params(be)
    return Symbols(be, prm, *(be.sym(n) for n in _STATE_NAMES))


def exact_rationals(expr):
    """``expr`` with every float constant replaced by the exact rational value it holds.

    A Python float in the model's source (``1.5e-4 * s``) reaches sympy as a ``Float``; the
    generated C computes with the same double, so its exact value is the double's exact binary
    value (``Rational(Float)`` is exact).  Interval arithmetic and the zero test then work on
    exact numbers, as they do for the rest of the model.
    """
    expr = sp.sympify(expr)
    floats = expr.atoms(sp.Float)
    if not floats:
        return expr
    return expr.xreplace({f: sp.Rational(f) for f in floats})


def is_zero(expr) -> bool:
    """Whether ``expr`` is identically zero (exact, rational-function arithmetic; float
    constants are taken at their exact values, see :func:`exact_rationals`)."""
    e = sp.expand(exact_rationals(expr))
    if e == 0:
        return True
    num = sp.numer(sp.together(e))
    return sp.expand(num) == 0


def specialise(expr, s: Symbols):
    """Replace the generic ``V_j(x)`` by eq. (3) (for numbers and geometry-specific claims)."""
    if s.be.name != "sympy-generic":
        return expr
    real = sympy_backend()
    V1, V2 = volumes(s.x, s.prm, real)
    gen1, gen2 = s.be.generic_volumes(s.x)
    return sp.sympify(expr).subs({gen1: V1, gen2: V2}).doit()


#: A state inside the envelope used for counterexamples: (x, p, P1, P2, F_hat, x_star, F).
DEFAULT_STATE = (1.0e-3, 2.0e-4, 1.5e3, -8.0e2, 0.02, 1.5e-3, 0.05)


def evaluate(expr, s: Symbols, state=DEFAULT_STATE, phys=None, gains=None, dps: int = 40):
    """``expr`` at a numeric state (default :class:`PhysicalParams` and the simulation
    gains unless given), to ``dps`` digits."""
    phys = phys if phys is not None else PhysicalParams()
    gains = gains if gains is not None else GAIN_PRESETS["simulation"]
    values = dict(zip(s.state, state))
    values.update({getattr(s.prm, n): v for (n, _, _), v in
                   zip(PARAM_LAYOUT, param_vector(phys, gains))})
    with mpmath.workdps(dps):
        e = specialise(expr, s)
        f = sp.lambdify(list(values), e, modules="mpmath")
        return f(*(mpmath.mpf(float(v)) for v in values.values()))


@dataclass
class CounterExample:
    state: dict
    value: float

    def as_dict(self):
        return {"state": self.state, "residual": self.value}

    def __str__(self):
        st = ", ".join(f"{k}={v:g}" for k, v in self.state.items())
        return f"residual {self.value:.6g} at {st} (default PhysicalParams, simulation gains)"


def find_counterexample(expr, s: Symbols, state=DEFAULT_STATE) -> CounterExample:
    """The residual at ``state`` (a concrete failing point for a false identity)."""
    value = float(evaluate(expr, s, state))
    return CounterExample(dict(zip((str(v) for v in s.state), state)), value)
