"""The stability conditions of Proposition 2 and Remark 3, checked over the validity envelope.

Proposition 2 asks for ``Theta`` of eq. (18) to be positive definite.  By Sylvester's
criterion its leading principal minors are

- ``(R - alpha M) / (k_m M^2)``,
- ``((R - alpha M) alpha k_m - 1/4) / (k_m^2 M^2)``,
- ``2 k_i`` times the second,

so, with ``alpha, k_m > 0`` (which :class:`~bellowpair.model.params.Gains` enforces),
``Theta > 0  <=>  k_i > 0  and  (R - alpha M) alpha k_m > 1/4`` (the second minor implies the
first).  Remark 3 adds ``alpha < R/M`` (the damping ``S22 = k_m (R - alpha M)`` must not be
negative) and, for a force with ``dF/dt = c xdot``, ``0 <= c <= epsilon``, replaces ``1/4`` by
``(1 + epsilon k_m)^2 / 4`` (eq. (21)).

The mass ``M(x) = m + rho (V1(x) + V2(x))`` of eq. (5) changes with the position, so every
condition must hold for every ``x`` of the envelope.  :func:`mass_range` encloses ``M(x)``
rigorously with interval arithmetic (``mpmath.iv``) over the closed stroke
``[-x0, x_M - x0]``; :func:`check_tuning` evaluates the conditions on that enclosure, again
in interval arithmetic, and decides "holds" only when the whole interval clears the bound
(an undecidable overlap counts as a failure).  Since ``(R - alpha M) alpha k_m`` and
``R/M`` both decrease in ``M``, the binding case is the largest mass.

SI units throughout: kg, N*s/m, 1/s; ``epsilon`` in N/m.
"""

from __future__ import annotations

import argparse
import dataclasses
import decimal
import functools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

from bellowpair.model.errors import ParameterError, check
from bellowpair.model.params import GAIN_PRESETS, Gains, PhysicalParams

__all__ = [
    "MassEnclosure",
    "Condition",
    "TuningReport",
    "mass_range",
    "mass_enclosure",
    "check_tuning",
    "admissible_region_plot",
    "add_gain_arguments",
    "gains_from_args",
    "gains_from_file",
    "GAIN_NAMES",
    "JSON_DIGITS",
    "K_I_POSITIVE",
    "ALPHA_BELOW_R_OVER_M",
    "SYLVESTER",
    "SYLVESTER_TIME_VARYING",
]

#: Condition names (stable; they read as the condition).  ``k_i > 0``: third minor of
#: eq. (18).
K_I_POSITIVE = "k_i > 0"
#: Remark 3's bound on the observer gain, for every x (``S22 = k_m (R - alpha M) >= 0``).
ALPHA_BELOW_R_OVER_M = "alpha < R/M"
#: Proposition 2, second minor of eq. (18), for every x.
SYLVESTER = "(R - alpha M) alpha k_m > 1/4"
#: Remark 3, second minor of eq. (21) (``epsilon > 0``), for every x.
SYLVESTER_TIME_VARYING = "(R - alpha M) alpha k_m > (1 + epsilon k_m)^2/4"

#: The gains a ``[gains]`` table or the command line may set, in :class:`Gains` order.
GAIN_NAMES = tuple(f.name for f in dataclasses.fields(Gains))

#: Significant digits of the interval-derived numbers in :meth:`TuningReport.as_dict`
#: (and hence in ``generated/manifest.json``): enough to show the enclosure, few enough that
#: the last bits of the interval arithmetic never reach the file.
JSON_DIGITS = 12

#: Working precision of the interval arithmetic, bits.  More than a double's 53: at the ends
#: of the stroke the square roots of eq. (3) turn a rounding width ``w`` of their argument
#: into ``sqrt(w)``, so at 53 bits even a point enclosure of ``M`` is ~2e-11 kg wide.  Ends
#: are converted to floats with directed rounding (:func:`_lo`, :func:`_hi`).
_IV_PREC = 113

#: mpmath.iv functions the lambdified mass may call (anything else is refused).
_IV_NAMES = ("mpf", "sqrt")


# --------------------------------------------------------------------------------------
# interval arithmetic helpers


@functools.lru_cache(maxsize=1)
def _iv():
    from mpmath import iv

    return iv


class _ivprec:
    """Run a block with ``mpmath.iv`` at :data:`_IV_PREC` bits (iv has no ``workprec``)."""

    def __enter__(self):
        iv = _iv()
        self._saved = iv.prec
        iv.prec = _IV_PREC
        return iv

    def __exit__(self, *exc):
        _iv().prec = self._saved
        return False


def _lo(z) -> float:
    """Lower end of an mpmath interval, as a float rounded toward -inf."""
    from mpmath.libmp import round_floor, to_float

    return to_float(z._mpi_[0], rnd=round_floor)


def _hi(z) -> float:
    """Upper end of an mpmath interval, as a float rounded toward +inf."""
    from mpmath.libmp import round_ceiling, to_float

    return to_float(z._mpi_[1], rnd=round_ceiling)


def _iv_sqrt_in_domain(z):
    """``sqrt`` over an interval whose exact values are known to be >= 0.

    Pieces of the stroke are rounded outward, so the argument of eq. (3)'s square roots (a
    dimensionless ``6 s / L0`` of order 1) may reach a few ulps below zero at the ends of the
    stroke although every exact value is >= 0; that sliver is cut off.  Anything more
    negative is a real domain violation and raises.
    """
    iv = _iv()
    if z.a >= 0:
        return iv.sqrt(z)
    if z.b < 0 or z.a < -1e-12 * max(1.0, abs(_hi(z))):
        raise ArithmeticError(f"square root of {z} in the mass of eq. (5): the interval "
                              f"leaves the stroke where eq. (3) is real")
    return iv.sqrt(iv.mpf([0, z.b]))


# --------------------------------------------------------------------------------------
# 1. the mass over the stroke


@dataclass(frozen=True)
class MassEnclosure:
    """A rigorous enclosure of the mass ``M(x)`` of eq. (5) over the closed stroke.

    ``lo <= M(x) <= hi`` for every ``x`` in ``[x_lo, x_hi]`` (exact arithmetic on the float
    parameter values, proven with outward-rounded interval arithmetic), and the bounds are
    tight: the true minimum lies in ``[lo, min_upper]`` and the true maximum in
    ``[max_lower, hi]``.

    Attributes
    ----------
    lo, hi : float
        The enclosure, kg.
    min_upper, max_lower : float
        Rigorous inner bounds: ``M`` at some stroke point is ``<= min_upper``, at another
        ``>= max_lower``, kg.
    x_lo, x_hi : float
        The stroke ``[-x0, x_M - x0]``, m (``x_hi`` rounded up when ``x_M - x0`` is not a
        double: the enclosure covers a superset).
    rtol : float
        Requested tightness: ``min_upper - lo`` and ``hi - max_lower`` are at most
        ``rtol * hi``.
    pieces : int
        Number of interval evaluations used.
    sampled_lo, sampled_hi : float
        Minimum and maximum of ``M`` over ``n_samples`` equispaced points (an estimate, for
        comparison), kg.
    x_sampled_lo, x_sampled_hi : float
        Where the sampled minimum and maximum were found, m.
    n_samples : int
    """

    lo: float
    hi: float
    min_upper: float
    max_lower: float
    x_lo: float
    x_hi: float
    rtol: float
    pieces: int
    sampled_lo: float
    sampled_hi: float
    x_sampled_lo: float
    x_sampled_hi: float
    n_samples: int

    def __iter__(self):
        # ``M_lo, M_hi = mass_enclosure(phys)`` reads like mass_range.
        return iter((self.lo, self.hi))

    @property
    def width(self) -> float:
        """``hi - lo``, kg."""
        return self.hi - self.lo

    def as_dict(self, digits: int = JSON_DIGITS) -> dict:
        """JSON-ready; bounds rounded outward, estimates to nearest, ``digits`` significant."""
        return {
            "unit": "kg",
            "lo": _round(self.lo, digits, "down"),
            "hi": _round(self.hi, digits, "up"),
            "min_upper": _round(self.min_upper, digits, "up"),
            "max_lower": _round(self.max_lower, digits, "down"),
            "x_range_m": [_round(self.x_lo, digits, "down"), _round(self.x_hi, digits, "up")],
            "rtol": self.rtol,
            "method": "mpmath.iv interval arithmetic, branch and bound over the closed stroke",
            "sampled": {"lo": _round(self.sampled_lo, digits),
                        "hi": _round(self.sampled_hi, digits),
                        "x_lo_m": _round(self.x_sampled_lo, digits),
                        "x_hi_m": _round(self.x_sampled_hi, digits),
                        "n": self.n_samples},
        }


def _exact_params(phys: PhysicalParams) -> SimpleNamespace:
    """The parameters as exact sympy Rationals (the exact values of the floats)."""
    import sympy

    return SimpleNamespace(**{f.name: sympy.Rational(getattr(phys, f.name))
                              for f in dataclasses.fields(phys)})


def _mass_interval_function(phys: PhysicalParams):
    """``M(x)`` of :func:`bellowpair.model.plant.mass` and ``dM/dx``, as functions of an
    mpmath interval.

    The expression is built by the model's own definition on the sympy backend with exact
    rational parameters (so no float folding happens in sympy), differentiated by sympy, and
    lambdified with every name bound to ``mpmath.iv``: rational constants become
    ``iv.mpf(p)/iv.mpf(q)`` (enclosures), square roots ``iv.sqrt``.

    Returns
    -------
    (M, dM_dx, expr, x)
    """
    import sympy

    from bellowpair.model.backend import sympy_backend
    from bellowpair.model.plant import mass

    x = sympy.Symbol("x", real=True)
    expr = sympy.sympify(mass(x, _exact_params(phys), sympy_backend()))
    if expr.free_symbols - {x}:
        raise ParameterError("mass M(x)", str(expr),
                             "an expression in x alone (numeric PhysicalParams)")
    iv = _iv()
    names = {"mpf": iv.mpf, "sqrt": _iv_sqrt_in_domain}
    functions = []
    for e in (expr, sympy.diff(expr, x)):
        if e.atoms(sympy.Float):
            raise ArithmeticError(f"the mass of eq. (5) contains float constants "
                                  f"{sorted(map(str, e.atoms(sympy.Float)))}: the interval "
                                  f"enclosure needs exact ones")
        f = sympy.lambdify(x, e, modules=[names, "mpmath"])
        # Refuse any name that would evaluate in mpmath's point context (not rigorous).
        unknown = set(f.__code__.co_names) - set(_IV_NAMES)
        if unknown:
            raise ArithmeticError(f"the mass of eq. (5) uses {sorted(unknown)}, which have "
                                  f"no interval version bound here ({', '.join(_IV_NAMES)})")
        functions.append(f)
    return functions[0], functions[1], expr, x


@functools.lru_cache(maxsize=32)
def mass_enclosure(phys: PhysicalParams, rtol: float = 1e-12, pieces: int = 256,
                   n_samples: int = 1025, max_rounds: int = 200) -> MassEnclosure:
    """Enclose ``M(x)`` (eq. (5)) rigorously over the closed stroke ``[-x0, x_M - x0]``.

    Parameters
    ----------
    phys : PhysicalParams
    rtol : float
        Tightness: stop when both inner/outer gaps are at most ``rtol * hi``.
    pieces : int
        Initial number of equal subintervals.
    n_samples : int
        Equispaced points of the sampled estimate (ends included).
    max_rounds : int
        Refinement rounds before giving up (``RuntimeError``).

    Returns
    -------
    MassEnclosure

    Notes
    -----
    Branch and bound: each piece ``X`` of the stroke gets an interval enclosing ``M(X)``
    (outward rounding; the natural interval extension intersected with the mean-value form
    ``M(c) + M'(X) (X - c)``, ``M'`` by sympy's derivative of the same expression).
    Interval evaluations at stroke points give rigorous inner bounds ``max_lower`` (some
    ``M(x)`` is at least this) and ``min_upper``.
    A piece whose upper end is below ``max_lower`` cannot hold the maximum and is dropped
    from the maximum's candidates (likewise for the minimum); the remaining candidates are
    bisected until the gaps are below ``rtol * hi``.  The enclosure is
    ``[min of candidate lower ends, max of candidate upper ends]``; dropped pieces lie
    inside it by construction, so every ``M(x)`` does.
    """
    check("mass_enclosure.rtol", rtol, 0 < rtol < 1, "in (0, 1)")
    check("mass_enclosure.pieces", pieces, isinstance(pieces, int) and pieces >= 1, ">= 1")
    check("mass_enclosure.n_samples", n_samples,
          isinstance(n_samples, int) and n_samples >= 2, ">= 2")
    f, df, _expr, _x = _mass_interval_function(phys)
    with _ivprec() as iv:
        x_lo = -float(phys.x0)  # negation is exact
        x_end = iv.mpf(phys.x_M) - iv.mpf(phys.x0)  # the exact end x_M - x0 lies inside
        x_hi, x_hi_inner = _hi(x_end), _lo(x_end)

        def clip(v: float) -> float:
            # A stroke point, for the inner bounds (must be inside the exact stroke).
            return min(max(v, x_lo), x_hi_inner)

        def at(v: float):
            return f(iv.mpf(clip(v)))

        count = 0

        def enclose(a: float, b: float) -> tuple:
            # Natural extension, intersected with the mean-value form
            # M(c) + M'(X) (X - c), which is second order where M' is small (the flat
            # maximum) and useless where M' is unbounded (the ends of the stroke).
            nonlocal count
            count += 1
            X = iv.mpf([a, b])
            nat = f(X)
            lo, hi = _lo(nat), _hi(nat)
            c = (a + b) / 2
            mv = f(iv.mpf(c)) + df(X) * (X - c)
            mv_lo, mv_hi = _lo(mv), _hi(mv)
            if not math.isnan(mv_lo) and mv_lo > lo:
                lo = mv_lo
            if not math.isnan(mv_hi) and mv_hi < hi:
                hi = mv_hi
            return lo, hi

        edges = [x_lo + (x_hi - x_lo) * k / pieces for k in range(pieces)] + [x_hi]
        cells = [(a, b, *enclose(a, b)) for a, b in zip(edges[:-1], edges[1:]) if b > a]
        # Sampled estimate (and the first inner bounds): interval values at points.
        xs = [clip(x_lo + (x_hi_inner - x_lo) * k / (n_samples - 1)) for k in range(n_samples)]
        values = [at(v) for v in xs]
        mids = [(_lo(v) + _hi(v)) / 2 for v in values]
        k_lo = min(range(n_samples), key=mids.__getitem__)
        k_hi = max(range(n_samples), key=mids.__getitem__)
        min_upper = min(_hi(v) for v in values)
        max_lower = max(_lo(v) for v in values)

        # Cells are (a, b, lower, upper).
        cand_min, cand_max = list(cells), list(cells)
        for _round_no in range(max_rounds):
            lo = min(c[2] for c in cand_min)
            hi = max(c[3] for c in cand_max)
            tol = rtol * abs(hi)
            todo = [side for side, gap in (("min", min_upper - lo), ("max", hi - max_lower))
                    if gap > tol]
            if not todo:
                break
            for side in todo:
                refined = []
                for a, b, c_lo, c_hi in (cand_min if side == "min" else cand_max):
                    m = (a + b) / 2
                    if not a < m < b:  # cannot split further (adjacent doubles)
                        refined.append((a, b, c_lo, c_hi))
                        continue
                    for p in (a, m, b):
                        pv = at(p)
                        min_upper = min(min_upper, _hi(pv))
                        max_lower = max(max_lower, _lo(pv))
                    refined.append((a, m, *enclose(a, m)))
                    refined.append((m, b, *enclose(m, b)))
                if side == "min":
                    cand_min = [c for c in refined if c[2] <= min_upper]
                else:
                    cand_max = [c for c in refined if c[3] >= max_lower]
        else:
            raise RuntimeError(f"mass enclosure did not reach rtol = {rtol!r} in {max_rounds} "
                               f"rounds (gaps {min_upper - lo!r}, {hi - max_lower!r} kg)")
    return MassEnclosure(lo=lo, hi=hi, min_upper=min_upper, max_lower=max_lower,
                         x_lo=x_lo, x_hi=x_hi, rtol=rtol, pieces=count,
                         sampled_lo=mids[k_lo], sampled_hi=mids[k_hi],
                         x_sampled_lo=xs[k_lo], x_sampled_hi=xs[k_hi], n_samples=n_samples)


def mass_range(phys: PhysicalParams) -> tuple:
    """``(M_lo, M_hi)``, kg: a rigorous, tight enclosure of ``M(x)`` over the stroke.

    See :func:`mass_enclosure` (which also records a sampled estimate).
    """
    enc = mass_enclosure(phys)
    return enc.lo, enc.hi


# --------------------------------------------------------------------------------------
# 2. the conditions


@dataclass(frozen=True)
class Condition:
    """One stability condition ``quantity > required`` for every ``x`` of the envelope.

    Attributes
    ----------
    name : str
        Stable name, e.g. :data:`SYLVESTER`.
    expression : str
        The condition as text.
    source : str
        Where it comes from in the paper.
    quantity : str
        The left-hand side (that varies over the envelope).
    unit : str
        Unit of ``quantity`` and ``required``.
    value_lo, value_hi : float
        Rigorous range of ``quantity`` over the envelope.
    required : float
        The lower bound ``quantity`` must exceed (its enclosure's upper end).
    slack : float
        ``value_lo - required``: negative when the condition fails somewhere.
    relative_slack : float
        ``slack / max(|value_lo|, |required|)``, in ``(-2, 1]``; monotone in ``value_lo``.
    holds : bool
        ``value_lo > required`` proven (a range touching the bound does not hold).
    """

    name: str
    expression: str
    source: str
    quantity: str
    unit: str
    value_lo: float
    value_hi: float
    required: float
    slack: float
    relative_slack: float
    holds: bool

    def as_dict(self, digits: int = JSON_DIGITS) -> dict:
        return {
            "name": self.name,
            "expression": self.expression,
            "source": self.source,
            "quantity": self.quantity,
            "unit": self.unit,
            "range": [_round(self.value_lo, digits, "down"), _round(self.value_hi, digits, "up")],
            "required": _round(self.required, digits, "up"),
            "slack": _round(self.slack, digits),
            "relative_slack": _round(self.relative_slack, digits),
            "holds": self.holds,
        }

    def describe(self) -> str:
        """One line: the condition, its range over the envelope, what is required."""
        unit = f" {self.unit}" if self.unit else ""
        return (f"{self.name} (for all x): {self.quantity} over the envelope in "
                f"[{self.value_lo:.9g}, {self.value_hi:.9g}]{unit}, required > "
                f"{self.required:.9g}{unit} ({'holds' if self.holds else 'FAILS'}, slack "
                f"{self.slack:.6g}{unit})")


@dataclass(frozen=True)
class TuningReport:
    """Proposition 2 / Remark 3 for one tuning, over the validity envelope.

    Attributes
    ----------
    gains : Gains
    R : float
        Damping of the transmission, N*s/m.
    epsilon : float
        Bound on ``c`` of ``dF/dt = c xdot`` (Remark 3), N/m; 0 for a constant force.
    mass : MassEnclosure
        The mass range over the stroke.
    conditions : tuple of Condition
    product_lo, product_hi : float
        ``(R - alpha M(x)) alpha k_m`` over the envelope (rigorous range).
    holds : bool
        Every condition holds.
    margin : float
        The smallest relative slack.
    binding : str
        The condition with the smallest relative slack.
    """

    gains: Gains
    R: float
    epsilon: float
    mass: MassEnclosure
    conditions: tuple
    product_lo: float
    product_hi: float
    holds: bool
    margin: float
    binding: str

    @property
    def failures(self) -> tuple:
        """The conditions that do not hold."""
        return tuple(c for c in self.conditions if not c.holds)

    @property
    def mass_range(self) -> tuple:
        """``(M_lo, M_hi)``, kg (see :func:`mass_range`)."""
        return self.mass.lo, self.mass.hi

    @property
    def product_range(self) -> tuple:
        """``(R - alpha M(x)) alpha k_m`` over the envelope, ``(lo, hi)``."""
        return self.product_lo, self.product_hi

    def summary(self) -> str:
        """One line: verdict, margin and binding condition, the product's range, M's range."""
        g = self.gains
        verdict = ("holds" if self.holds
                   else f"FAILS ({', '.join(c.name for c in self.failures)})")
        eps = f", epsilon = {self.epsilon:g} N/m" if self.epsilon else ""
        return (f"k_p={g.k_p:g}, k_m={g.k_m:g}, k_i={g.k_i:g}, alpha={g.alpha:g}{eps}: "
                f"{verdict}; margin {self.margin:.4g} (binding: {self.binding}); "
                f"(R - alpha M) alpha k_m in [{self.product_lo:.6g}, {self.product_hi:.6g}] "
                f"for M in [{self.mass.lo:.7g}, {self.mass.hi:.7g}] kg")

    def condition(self, name: str) -> Condition:
        for c in self.conditions:
            if c.name == name:
                return c
        raise KeyError(name)

    def as_dict(self, digits: int = JSON_DIGITS) -> dict:
        """JSON-ready (for ``build/verify.json``'s ``"tuning"``; serialize with sort_keys)."""
        return {
            "gains": _gains_dict(self.gains),
            "R": self.R,
            "epsilon": self.epsilon,
            "mass_range": self.mass.as_dict(digits),
            "product_R_minus_alpha_M_alpha_k_m": [_round(self.product_lo, digits, "down"),
                                                  _round(self.product_hi, digits, "up")],
            "conditions": [c.as_dict(digits) for c in self.conditions],
            "holds": self.holds,
            "failures": [c.name for c in self.failures],
            "margin": _round(self.margin, digits),
            "binding": self.binding,
        }

    def manifest_record(self, digits: int = JSON_DIGITS) -> dict:
        """The ``"tuning"`` entry of ``generated/manifest.json``: which tuning the generation
        was checked for, and the verdict."""
        return {
            "gains": _gains_dict(self.gains),
            "epsilon": self.epsilon,
            "verified": self.holds,
            "failures": [c.name for c in self.failures],
            "margin": _round(self.margin, digits),
            "binding": self.binding,
            "mass_range_kg": [_round(self.mass.lo, digits, "down"),
                              _round(self.mass.hi, digits, "up")],
            "checked_by": "bellowpair.verify.tuning.check_tuning",
        }


def _gains_dict(gains: Gains) -> dict:
    return {name: float(getattr(gains, name)) for name in GAIN_NAMES}


def _condition(name, expression, source, quantity, unit, value, required) -> Condition:
    """A condition ``value > required`` from interval enclosures."""
    v_lo, v_hi, req = _lo(value), _hi(value), _hi(required)
    holds = bool(value.a > required.b)
    slack = v_lo - req
    scale = max(abs(v_lo), abs(req))
    rel = slack / scale if scale > 0 else 0.0
    return Condition(name=name, expression=expression, source=source, quantity=quantity,
                     unit=unit, value_lo=v_lo, value_hi=v_hi, required=req, slack=slack,
                     relative_slack=rel, holds=holds)


def check_tuning(gains: Gains, phys: PhysicalParams | None = None,
                 epsilon: float = 0.0) -> TuningReport:
    """Check Proposition 2 (with Remark 3) for ``gains`` over the envelope of ``phys``.

    Parameters
    ----------
    gains : Gains
    phys : PhysicalParams, optional
        Default: the paper's (Section IV-A).
    epsilon : float
        Remark 3's bound on ``c`` in ``dF/dt = c xdot``, N/m (default 0: constant force).

    Returns
    -------
    TuningReport
        Conditions, in this order:

        :data:`K_I_POSITIVE`
            ``k_i > 0`` (the third minor of eq. (18)).
        :data:`ALPHA_BELOW_R_OVER_M`
            ``alpha < R/M(x)`` for all ``x`` (Remark 3: ``S22 = k_m (R - alpha M) >= 0``).
        :data:`SYLVESTER` (``epsilon = 0``) or :data:`SYLVESTER_TIME_VARYING`
            ``(R - alpha M(x)) alpha k_m > (1 + epsilon k_m)^2 / 4`` for all ``x`` (the second
            minor of eq. (18); of eq. (21) when ``epsilon > 0``).

        The margin is the smallest relative slack, ``slack / max(|worst value|, |bound|)``
        (see :class:`Condition`); the binding condition is the one that attains it.

    Raises
    ------
    ParameterError
        For gains that are not :class:`Gains`, or a negative / non-finite ``epsilon``.
    """
    if not isinstance(gains, Gains):
        raise ParameterError("gains", gains, "a bellowpair.model.Gains")
    phys = PhysicalParams() if phys is None else phys
    if not isinstance(phys, PhysicalParams):
        raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams")
    check("epsilon", epsilon, not isinstance(epsilon, bool) and epsilon >= 0, ">= 0 N/m")
    enc = mass_enclosure(phys)
    with _ivprec() as iv:
        M = iv.mpf([enc.lo, enc.hi])
        R, alpha, k_m, k_i = (iv.mpf(v) for v in (phys.R, gains.alpha, gains.k_m, gains.k_i))
        eps = iv.mpf(epsilon)
        product = (R - alpha * M) * alpha * k_m  # one occurrence of M: the exact range
        required = (1 + eps * k_m) ** 2 / 4
        eps_text = ("1/4" if epsilon == 0
                    else f"(1 + epsilon k_m)^2/4 with epsilon = {epsilon!r} N/m")
        conditions = (
            _condition(K_I_POSITIVE, "k_i > 0", "Proposition 2 (eq. (18), third minor)",
                       "k_i", "1/s", k_i, iv.mpf(0)),
            _condition(ALPHA_BELOW_R_OVER_M, "alpha < R/M(x) for all x",
                       "Remark 3 (S22 = k_m (R - alpha M) >= 0)", "R/M(x)", "1/s", R / M, alpha),
            _condition(SYLVESTER if epsilon == 0 else SYLVESTER_TIME_VARYING,
                       f"(R - alpha M(x)) alpha k_m > {eps_text} for all x",
                       "Proposition 2 (eq. (18), second minor)" if epsilon == 0
                       else "Remark 3 (eq. (21), second minor)",
                       "(R - alpha M(x)) alpha k_m", "", product, required),
        )
    binding = min(conditions, key=lambda c: c.relative_slack)
    return TuningReport(gains=gains, R=float(phys.R), epsilon=float(epsilon), mass=enc,
                        conditions=conditions, product_lo=_lo(product),
                        product_hi=_hi(product), holds=all(c.holds for c in conditions),
                        margin=binding.relative_slack, binding=binding.name)


# --------------------------------------------------------------------------------------
# 3. the admissible region


def _km_bounds(alpha, q_of_alpha, epsilon):
    """Admissible ``k_m`` interval(s) for each ``alpha`` (numpy arrays; nan where none).

    ``q = (R - alpha M_max) alpha``.  ``epsilon = 0``: ``k_m > 1/(4 q)`` for ``q > 0``.
    ``epsilon > 0``: ``eps^2 k^2 - 2 k (2q - eps) + 1 < 0``, i.e. ``k`` between the roots,
    which are real only for ``q >= epsilon``.
    """
    import numpy as np

    q = q_of_alpha(alpha)
    with np.errstate(divide="ignore", invalid="ignore"):
        if epsilon == 0:
            low = np.where(q > 0, 1 / (4 * q), np.nan)
            high = np.full_like(low, np.inf)
        else:
            disc = np.where(q >= epsilon, 4 * q * (q - epsilon), np.nan)
            b = 2 * q - epsilon
            low = (b - np.sqrt(disc)) / epsilon ** 2
            high = (b + np.sqrt(disc)) / epsilon ** 2
    return low, high


def admissible_region_plot(phys: PhysicalParams | None, path, gains_marks=None,
                           epsilon: float = 0.0):
    """Plot the admissible region of Proposition 2 in the ``(alpha, k_m)`` plane (PNG).

    Parameters
    ----------
    phys : PhysicalParams, optional
        Gives ``R`` and, through :func:`mass_enclosure`, the mass range; default the paper's.
    path : str or Path
        The PNG to write (folders are created).
    gains_marks : dict of str to Gains, or Gains, optional
        Tunings to mark besides the two presets (which are always marked), e.g.
        ``{"under test": gains}``; each is drawn filled when it passes
        :func:`check_tuning` and hollow when it fails.
    epsilon : float
        Remark 3's bound, N/m (0: the region of Proposition 2).

    Returns
    -------
    Path
        ``path``.

    Notes
    -----
    The boundary is computed at the largest mass ``M_max`` (the binding case): for
    ``epsilon = 0``, ``k_m = 1/(4 alpha (R - alpha M_max))`` for ``0 < alpha < R/M_max``.
    The band between ``R/M_max`` and ``R/M_min`` shows how far the mass's variation over the
    stroke moves the limit of Remark 3.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    phys = PhysicalParams() if phys is None else phys
    check("epsilon", epsilon, not isinstance(epsilon, bool) and epsilon >= 0, ">= 0 N/m")
    enc = mass_enclosure(phys)
    R, M_lo, M_hi = float(phys.R), enc.lo, enc.hi
    marks = dict(GAIN_PRESETS)
    if isinstance(gains_marks, Gains):
        gains_marks = {"under test": gains_marks}
    for label, g in (gains_marks or {}).items():
        if not isinstance(g, Gains):
            raise ParameterError(f"gains_marks[{label!r}]", g, "a bellowpair.model.Gains")
        marks[label] = g

    fig, ax = plt.subplots(figsize=(7.5, 5.2), dpi=120)
    if R > 0:
        a_lim = R / M_hi
        alpha = np.linspace(a_lim * 1e-4, a_lim * (1 - 1e-9), 4000)
        low, high = _km_bounds(alpha, lambda a: (R - a * M_hi) * a, epsilon)
        k_vals = [g.k_m for g in marks.values()] + list(low[np.isfinite(low)])
        k_min = max(min(k_vals) / 10, 1e-4)
        finite_low = low[np.isfinite(low)]
        k_max = max(max(g.k_m for g in marks.values()) * 30,
                    (np.nanmin(finite_low) * 1e4) if finite_low.size else 10)
        top = np.minimum(high, k_max)
        ok = np.isfinite(low) & (low < top)
        ax.fill_between(alpha, np.clip(low, k_min, k_max), top, where=ok, color="tab:green",
                        alpha=0.25, linewidth=0, label="admissible (all x)")
        ax.plot(alpha[ok], low[ok], color="tab:green",
                label=("k_m = 1/(4 α (R − α M_max))" if epsilon == 0
                       else "(R − α M_max) α k_m = (1 + ε k_m)²/4"))
        if epsilon > 0:  # close the curve: the roots meet where q = epsilon
            ax.plot(np.concatenate([alpha[ok][-1:], alpha[ok][::-1], alpha[ok][:1]]),
                    np.concatenate([low[ok][-1:], high[ok][::-1], low[ok][:1]]),
                    color="tab:green")
        ax.axvline(a_lim, color="tab:red", linestyle="--",
                   label=f"α = R/M_max = {a_lim:.5g} 1/s")
        ax.axvspan(a_lim, R / M_lo, color="tab:red", alpha=0.15,
                   label=f"R/M(x) over the stroke: [{a_lim:.5g}, {R / M_lo:.5g}] 1/s")
        a_max = max(max(g.alpha for g in marks.values()) * 1.1, R / M_lo * 1.15)
    else:
        k_min, k_max, a_max = 1e-3, 1e3, max(g.alpha for g in marks.values()) * 1.5
        ax.text(0.5, 0.5, "R = 0: no admissible tuning", transform=ax.transAxes,
                ha="center", color="tab:red")
    # Presets labelled to the right of their point, other marks above-left (so a tuning under
    # test that equals a preset does not cover the preset's label).
    extra_offsets = [(-10, 10), (-10, -16), (-10, 24), (-10, -30)]
    n_extra = 0
    for label, g in marks.items():
        ok = check_tuning(g, phys, epsilon).holds
        is_test = label not in GAIN_PRESETS
        if is_test:
            offset, ha = extra_offsets[n_extra % len(extra_offsets)], "right"
            n_extra += 1
        else:
            offset, ha = (10, -3), "left"
        ax.plot([g.alpha], [g.k_m], marker="*" if is_test else "o",
                markersize=13 if is_test else 8,
                markerfacecolor=("tab:blue" if ok else "white") if not is_test
                else ("tab:orange" if ok else "white"),
                markeredgecolor="tab:orange" if is_test else "tab:blue", linestyle="none")
        ax.annotate(f"{label} (α={g.alpha:g}, k_m={g.k_m:g})" + ("" if ok else ": fails"),
                    (g.alpha, g.k_m), textcoords="offset points", xytext=offset, ha=ha,
                    fontsize=8)
    ax.set_yscale("log")
    ax.set_xlim(0, a_max)
    ax.set_ylim(k_min, k_max)
    ax.set_xlabel("α [1/s]")
    ax.set_ylabel("k_m [1]")
    eps_txt = "" if epsilon == 0 else f", ε = {epsilon:g} N/m"
    ax.set_title(f"{'Proposition 2' if epsilon == 0 else 'Remark 3'} admissible region: "
                 f"R = {R:g} N·s/m, "
                 f"M ∈ [{M_lo:.6g}, {M_hi:.6g}] kg{eps_txt}", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


# --------------------------------------------------------------------------------------
# 4. gains from the command line


def add_gain_arguments(parser: argparse.ArgumentParser, default: str = "simulation"):
    """Add ``--gains``, ``--gains-file``, ``--k-p``, ``--k-m``, ``--k-i``, ``--alpha``.

    Precedence: the preset (``--gains``, default ``default``), then the ``[gains]`` table of
    ``--gains-file`` (any subset of the four gains), then the single-gain options.  Read them
    back with :func:`gains_from_args`.
    """
    group = parser.add_argument_group(
        "gains", "tuning: a preset, then a TOML file's [gains] table, then single overrides")
    group.add_argument("--gains", default=default, choices=sorted(GAIN_PRESETS),
                       metavar="PRESET",
                       help=f"gains preset: {' or '.join(sorted(GAIN_PRESETS))} "
                            f"(default: {default})")
    group.add_argument("--gains-file", metavar="PATH",
                       help="TOML file with a [gains] table of k_p, k_m, k_i, alpha "
                            "(overrides the preset)")
    units = {"k_p": "N/m", "k_m": "1", "k_i": "1/s", "alpha": "1/s"}
    for name in GAIN_NAMES:
        group.add_argument(f"--{name.replace('_', '-')}", dest=name, type=float, default=None,
                           metavar="VALUE", help=f"{name}, {units[name]} (overrides)")
    return group


def gains_from_file(path) -> dict:
    """The ``[gains]`` table of a TOML file, as ``{name: float}`` (a subset of the gains).

    Raises
    ------
    ParameterError
        Missing or unreadable file, invalid TOML, no ``[gains]`` table, an unknown key (in
        the table or at the top level) or a value that is not a number.
    """
    path = Path(path)
    if not path.is_file():
        raise ParameterError("--gains-file", str(path), "an existing TOML file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError("--gains-file", str(path), f"a readable UTF-8 file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("--gains-file", str(path), f"valid TOML ({exc})") from None
    extra = sorted(set(data) - {"gains"})
    if extra:
        raise ParameterError(f"{path}: top-level key {extra[0]!r}", data[extra[0]],
                             "only a [gains] table")
    table = data.get("gains")
    if not isinstance(table, dict):
        raise ParameterError(f"{path}: [gains]", table,
                             f"a table with some of {', '.join(GAIN_NAMES)}")
    out = {}
    for key, value in table.items():
        if key not in GAIN_NAMES:
            raise ParameterError(f"{path}: [gains].{key}", value,
                                 f"a key among {', '.join(GAIN_NAMES)} (unknown key {key!r})")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParameterError(f"{path}: [gains].{key}", value, "a number")
        out[key] = float(value)
    return out


def gains_from_args(args: argparse.Namespace) -> Gains:
    """The :class:`Gains` that :func:`add_gain_arguments`' options describe.

    Raises
    ------
    ParameterError
        Unknown preset, a bad ``--gains-file`` (see :func:`gains_from_file`), or a gain that
        :class:`Gains` refuses (not > 0, not finite).
    """
    preset = getattr(args, "gains", None) or "simulation"
    gains = Gains.preset(preset)
    changes = {}
    if getattr(args, "gains_file", None):
        changes.update(gains_from_file(args.gains_file))
    for name in GAIN_NAMES:
        value = getattr(args, name, None)
        if value is not None:
            changes[name] = float(value)
    return gains.replace(**changes) if changes else gains


# --------------------------------------------------------------------------------------
# rounding for JSON


def _round(value: float, digits: int = JSON_DIGITS, direction: str = "nearest") -> float:
    """``value`` to ``digits`` significant digits; ``direction`` "down"/"up" rounds toward
    -inf/+inf (so a rounded enclosure still encloses)."""
    if not math.isfinite(value) or value == 0:
        return float(value)
    mode = {"nearest": decimal.ROUND_HALF_EVEN, "down": decimal.ROUND_FLOOR,
            "up": decimal.ROUND_CEILING}[direction]
    d = decimal.Decimal(value)  # exact
    quantum = decimal.Decimal(1).scaleb(d.adjusted() - digits + 1)
    return float(d.quantize(quantum, rounding=mode))
