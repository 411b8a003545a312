"""Sympy machinery for the exact checks: symbols, a structured zero test, counterexamples, and
which model (and parameter values) a check is about.

Identities are proven on the generic-geometry backend (``V_1(x) ... V_N(x)`` unspecified
functions, ``N`` the declared model's number of actuators), so a proof holds for any
differentiable volumes — in particular the model file's — and the expressions stay small.
A model file's ``[potential]`` is kept as written (its energy is a known expression of ``x``
and the parameters).  The zero test expands, and only if that is not already zero puts the
expression over one denominator and expands the numerator: no blanket ``simplify``.  A claim
that fails gets a concrete state where it fails, evaluated at 40 digits with the model's real
volumes and its default parameters (:class:`PhysicalParams` for the paper's pair).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace

import mpmath
import sympy as sp

from bellowpair.model import GAIN_PRESETS, PhysicalParams
from bellowpair.model import plant
from bellowpair.model.backend import sympy_backend, sympy_generic_backend
from bellowpair.model.errors import ParameterError
from bellowpair.model.params import ModelParams, param_layout, param_vector, symbolic_params

__all__ = ["Symbols", "symbols", "is_zero", "exact_rationals", "specialise", "evaluate",
           "CounterExample", "find_counterexample", "DEFAULT_STATE", "default_state",
           "paper_model", "is_paper", "resolve", "pressure_names"]


# --------------------------------------------------------------------------------------
# the model a check is about


def paper_model():
    """The paper's pair, ``model/paper_bellows.toml`` (the default model)."""
    return plant.model_of(None)


def is_paper(model) -> bool:
    """Whether ``model`` is the paper's pair (``None``, or a file with the paper file's bytes)."""
    return model is None or model.sha256 == paper_model().sha256


def resolve(phys=None, model=None) -> tuple:
    """``(phys, model)``: the parameter values and the :class:`ModelFile` a check is about.

    ``phys`` is a :class:`PhysicalParams` (the paper's pair), a :class:`ModelParams` (its
    ``.model``) or ``None`` (the model's own values: :class:`PhysicalParams` for the paper);
    ``model`` is a ``ModelFile`` or ``None`` (the one of ``phys``, else the paper's).

    Raises
    ------
    ParameterError
        ``phys`` and ``model`` name different models, or ``phys`` is neither kind.
    """
    if phys is None:
        if is_paper(model):
            return PhysicalParams(), paper_model() if model is None else model
        return ModelParams(model), model
    if isinstance(phys, ModelParams):
        if model is not None and model.sha256 != phys.model.sha256:
            raise ParameterError("model", model.name,
                                 f"the model of the parameters ({phys.model.name})")
        return phys, phys.model
    if isinstance(phys, PhysicalParams):
        if not is_paper(model):
            raise ParameterError("phys", "PhysicalParams",
                                 f"a ModelParams of {model.name} (PhysicalParams is the "
                                 "paper's pair)")
        return phys, paper_model() if model is None else model
    raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams or ModelParams")


def pressure_names(n: int) -> tuple:
    """``("P1", ..., "PN")``: the pressures' symbol names (the pair's ``P1, P2``)."""
    return tuple(f"P{j}" for j in range(1, n + 1))


# --------------------------------------------------------------------------------------
# symbols


@dataclass
class Symbols:
    """The symbols of one proof: state, inputs, parameters (``prm``), the backend and the
    model (``prm.model``; the paper's when ``None``).

    ``P`` is the tuple of the ``N`` pressures ``P_1 ... P_N``, in the model file's order.
    """

    be: object
    prm: SimpleNamespace
    x: sp.Symbol
    p: sp.Symbol
    P: tuple
    F_hat: sp.Symbol
    x_star: sp.Symbol
    F: sp.Symbol
    model: object = None

    @property
    def n(self) -> int:
        """``N``, the number of actuators."""
        return len(self.P)

    @property
    def state(self):
        """``(x, p, P_1, ..., P_N, F_hat, x_star, F)``."""
        return (self.x, self.p, *self.P, self.F_hat, self.x_star, self.F)

    @property
    def rates_of(self):
        """``(x, p, P_1, ..., P_N, F_hat)``: the closed loop's state, in rate order."""
        return (self.x, self.p, *self.P, self.F_hat)

    def flows(self, prefix: str = "U") -> tuple:
        """``N`` fresh flow-rate symbols ``U1 ... UN``."""
        return tuple(self.be.sym(f"{prefix}{j}") for j in range(1, self.n + 1))


def symbols(generic: bool = True, model=None) -> Symbols:
    """Fresh symbols for ``model`` (default: the paper's pair); ``generic`` selects unspecified
    volumes ``V_1(x) ... V_N(x)``."""
    be = sympy_generic_backend() if generic else sympy_backend()
    model = paper_model() if model is None else model
    prm = symbolic_params(be, model=model)
    P = tuple(be.sym(n) for n in pressure_names(model.n_actuators))
    x, p, F_hat, x_star, F = (be.sym(n) for n in ("x", "p", "F_hat", "x_star", "F"))
    return Symbols(be, prm, x, p, P, F_hat, x_star, F, model)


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


def is_zero(expr, *, together_first: bool = False) -> bool:
    """Whether ``expr`` is identically zero (exact, rational-function arithmetic; float
    constants are taken at their exact values, see :func:`exact_rationals`).

    The expression is expanded; if that is not already zero, it is put over one denominator
    and the numerator expanded.  ``together_first``: put the *unexpanded* expression over one
    denominator instead -- for a rational function with large denominators (an inverse
    Jacobian's), whose expanded terms each keep their own denominator for together() to
    multiply out (measured: 12 s -> 1.9 s on the co-contraction law's Lyapunov identity;
    the paper's identities are faster the other way: 4.9 s against 8.0 s for all 44)."""
    exact = exact_rationals(expr)
    expanded = sp.expand(exact)
    if expanded == 0:
        return True
    num = sp.numer(sp.together(exact if together_first else expanded))
    return sp.expand(num) == 0


def specialise(expr, s: Symbols):
    """Replace the generic ``V_j(x)`` by the model's volumes, all ``N`` of them (for numbers
    and geometry-specific claims)."""
    if s.be.name != "sympy-generic":
        return expr
    real = plant.volumes(s.x, s.prm, sympy_backend())
    generic = s.be.generic_volumes(s.x, s.n)
    return sp.sympify(expr).subs(dict(zip(generic, real))).doit()


#: The paper's state for counterexamples: (x, p, P1, P2, F_hat, x_star, F).
DEFAULT_STATE = (1.0e-3, 2.0e-4, 1.5e3, -8.0e2, 0.02, 1.5e-3, 0.05)
#: Pressures of the default state of another model, Pa (cycled for N > 4).
_PRESSURES = (1.5e3, -8.0e2, 1.1e3, -3.0e2)


def default_state(model=None) -> tuple:
    """The state counterexamples are evaluated at, ``(x, p, P_1..P_N, F_hat, x_star, F)``.

    The paper's pair: :data:`DEFAULT_STATE` (the numbers ``verify.json`` records).  Another
    model: ``x`` and ``x*`` at 19/30 and 7/10 of its axis (where the paper's are), the same
    ``p, F_hat, F`` and ``N`` pressures of :data:`_PRESSURES` (cycled).
    """
    if is_paper(model):
        return DEFAULT_STATE
    lo, hi = model.x_min, model.x_max
    x = lo + (hi - lo) * 19 / 30
    x_star = lo + (hi - lo) * 7 / 10
    P = tuple(_PRESSURES[j % len(_PRESSURES)] for j in range(model.n_actuators))
    return (x, 2.0e-4, *P, 0.02, x_star, 0.05)


def _default_phys(s: Symbols):
    return resolve(None, s.model)[0]


def evaluate(expr, s: Symbols, state=None, phys=None, gains=None, dps: int = 40):
    """``expr`` at a numeric state (default :func:`default_state`, the model's default
    parameters and the simulation gains unless given), to ``dps`` digits."""
    state = default_state(s.model) if state is None else state
    phys = phys if phys is not None else _default_phys(s)
    gains = gains if gains is not None else GAIN_PRESETS["simulation"]
    values = dict(zip(s.state, state))
    values.update({getattr(s.prm, n): v for (n, _, _), v in
                   zip(param_layout(s.model), param_vector(phys, gains, s.model))})
    with mpmath.workdps(dps):
        e = specialise(expr, s)
        f = sp.lambdify(list(values), e, modules="mpmath")
        return f(*(mpmath.mpf(float(v)) for v in values.values()))


@dataclass
class CounterExample:
    state: dict
    value: float
    params: str = "default PhysicalParams"

    def as_dict(self):
        return {"state": self.state, "residual": self.value}

    def __str__(self):
        st = ", ".join(f"{k}={v:g}" for k, v in self.state.items())
        return f"residual {self.value:.6g} at {st} ({self.params}, simulation gains)"


def find_counterexample(expr, s: Symbols, state=None) -> CounterExample:
    """The residual at ``state`` (default :func:`default_state`): a concrete failing point
    for a false identity."""
    state = default_state(s.model) if state is None else state
    value = float(evaluate(expr, s, state))
    params = ("default PhysicalParams" if is_paper(s.model)
              else f"the parameters of {s.model.name}")
    return CounterExample(dict(zip((str(v) for v in s.state), state)), value, params)
