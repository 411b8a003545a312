"""The mass ``M(x) = m + rho (V_1(x) + ... + V_N(x))`` of eq. (5), enclosed rigorously over
the closed axis of the model (the paper's stroke ``[-x0, x_M - x0]``) with interval
arithmetic (``mpmath.iv``), for the stability conditions of :mod:`.tuning`; and the directed
rounding that keeps an enclosure an enclosure when it is written to JSON.

The parameters are a :class:`~bellowpair.model.params.PhysicalParams` (the paper's pair) or a
:class:`~bellowpair.model.params.ModelParams` (any model file: its volumes and its axis at
its parameter values).

The model's expression of the mass (float constants included, converted exactly) is
lambdified onto ``mpmath.iv`` at :data:`_IV_PREC` bits, evaluated on pieces of the stroke and
tightened until the enclosure is ``rtol`` wide.  SI units: kg.
"""

from __future__ import annotations

import dataclasses
import decimal
import functools
import math
from dataclasses import dataclass
from types import SimpleNamespace

from bellowpair.model.errors import ModelError
from bellowpair.model.params import PhysicalParams, model_values
from bellowpair.model.validate import integer, real

__all__ = ["MassEnclosure", "mass_enclosure", "mass_range", "lower_bound", "upper_bound",
           "interval_precision", "round_significant", "JSON_DIGITS"]

#: Significant digits of the interval-derived numbers in :meth:`.tuning.TuningReport.as_dict`
#: (and hence in ``generated/manifest.json``): enough to show the enclosure, few enough that
#: the last bits of the interval arithmetic never reach the file.
JSON_DIGITS = 12

#: Working precision of the interval arithmetic, bits.  More than a double's 53: at the ends
#: of the stroke the square roots of eq. (3) turn a rounding width ``w`` of their argument
#: into ``sqrt(w)``, so at 53 bits even a point enclosure of ``M`` is ~2e-11 kg wide.  Ends
#: are converted to floats with directed rounding (:func:`lower_bound`, :func:`upper_bound`).
_IV_PREC = 113

#: mpmath.iv functions the lambdified mass may call (anything else is refused).
_IV_NAMES = ("mpf", "sqrt", "exp", "log", "sin", "cos", "tan", "tanh", "pi")


# --------------------------------------------------------------------------------------
# interval arithmetic helpers


@functools.lru_cache(maxsize=1)
def _iv():
    from mpmath import iv

    return iv


class interval_precision:
    """Run a block with ``mpmath.iv`` at :data:`_IV_PREC` bits (iv has no ``workprec``)."""

    def __enter__(self):
        iv = _iv()
        self._saved = iv.prec
        iv.prec = _IV_PREC
        return iv

    def __exit__(self, *exc):
        _iv().prec = self._saved
        return False


def lower_bound(z) -> float:
    """Lower end of an mpmath interval, as a float rounded toward -inf."""
    from mpmath.libmp import round_floor, to_float

    return to_float(z._mpi_[0], rnd=round_floor)


def upper_bound(z) -> float:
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
    if z.b < 0 or z.a < -1e-12 * max(1.0, abs(upper_bound(z))):
        raise ModelError("the mass M(x) of eq. (5)",
                         f"takes the square root of {z}, negative on the stroke "
                         f"(the model's axis): the volumes must be real there")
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
        The stroke, the model's closed axis (the paper's ``[-x0, x_M - x0]``), m (an end
        that is not a double is rounded outward: the enclosure covers a superset).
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
            "lo": round_significant(self.lo, digits, "down"),
            "hi": round_significant(self.hi, digits, "up"),
            "min_upper": round_significant(self.min_upper, digits, "up"),
            "max_lower": round_significant(self.max_lower, digits, "down"),
            "x_range_m": [round_significant(self.x_lo, digits, "down"),
                          round_significant(self.x_hi, digits, "up")],
            "rtol": self.rtol,
            "method": "mpmath.iv interval arithmetic, branch and bound over the closed stroke",
            "sampled": {"lo": round_significant(self.sampled_lo, digits),
                        "hi": round_significant(self.sampled_hi, digits),
                        "x_lo_m": round_significant(self.x_sampled_lo, digits),
                        "x_hi_m": round_significant(self.x_sampled_hi, digits),
                        "n": self.n_samples},
        }


def _mass_interval_function(phys):
    """``M(x)`` of :func:`bellowpair.model.plant.mass` and ``dM/dx``, as functions of an
    mpmath interval.

    The expression is built by the model's own definition on the sympy backend with symbolic
    parameters; then every float constant the model's source may contain (``1.5e-4 * s``)
    becomes the exact rational value of its double (:func:`~.symbolic.exact_rationals`), and
    the parameters their exact rational values.  Building with symbols first keeps sympy from
    folding a float constant with the parameters in rounded float arithmetic.  The result is
    differentiated by sympy and lambdified with every name bound to ``mpmath.iv``: rational
    constants become ``iv.mpf(p)/iv.mpf(q)`` (enclosures), ``pi`` an enclosure of pi,
    ``sqrt``, ``exp``, ``log``, ``sin``, ``cos``, ``tan`` their interval versions and
    ``tanh`` the interval evaluation of ``1 - 2/(exp(2 z) + 1)``.

    Returns
    -------
    (M, dM_dx, expr, x)

    Raises
    ------
    ModelError
        If the model's mass cannot be built in sympy, depends on anything but ``x`` and the
        physical parameters, or uses a function that has no interval version here.
    """
    import sympy

    from bellowpair.model.backend import sympy_backend
    from bellowpair.model.plant import mass
    from .symbolic import exact_rationals

    from .symbolic import resolve

    what = "the mass M(x) of eq. (5) (bellowpair.model.plant.mass)"
    x = sympy.Symbol("x", real=True)
    phys, model = resolve(phys)
    if isinstance(phys, PhysicalParams):
        numbers = {f.name: getattr(phys, f.name) for f in dataclasses.fields(phys)}
    else:
        numbers = model_values(phys, model)
    prm = SimpleNamespace(**{n: sympy.Symbol(f"_{n}", real=True) for n in numbers},
                          model=model)
    try:
        built = sympy.sympify(mass(x, prm, sympy_backend()))
        values = {getattr(prm, n): sympy.Rational(v) for n, v in numbers.items()}
        expr = exact_rationals(built).xreplace(values)
    except ModelError:
        raise
    except Exception as exc:
        raise ModelError.wrap(f"{what}, built in sympy", exc) from exc
    if expr.free_symbols - {x}:
        raise ModelError(what, f"depends on {sorted(map(str, expr.free_symbols - {x}))} "
                               f"besides x: expected an expression in x and the physical "
                               f"parameters alone")
    iv = _iv()
    with interval_precision():
        pi = iv.pi + 0  # an enclosure of pi at the working precision
    bound = {"mpf": iv.mpf, "sqrt": _iv_sqrt_in_domain, "exp": iv.exp, "log": iv.log,
             "sin": iv.sin, "cos": iv.cos, "tan": iv.tan,
             # tanh z = 1 - 2/(exp(2 z) + 1): a correct formula, so a rigorous enclosure.
             "tanh": lambda z: 1 - 2 / (iv.exp(2 * z) + 1), "pi": pi}
    functions = []
    for e in (expr, sympy.diff(expr, x)):
        f = sympy.lambdify(x, e, modules=[bound, "mpmath"])
        # Refuse any name that would evaluate in mpmath's point context (not rigorous).
        unknown = set(f.__code__.co_names) - set(_IV_NAMES)
        if unknown:
            raise ModelError(what, f"uses {sorted(unknown)}, which have no interval version "
                                   f"here (allowed: {', '.join(_IV_NAMES[1:])})")
        functions.append(_guarded(f, what))
    return functions[0], functions[1], expr, x


def _guarded(f, what):
    """``f`` with any failure of an interval evaluation raised as a :class:`ModelError`."""
    def call(X):
        try:
            return f(X)
        except ModelError:
            raise
        except Exception as exc:
            raise ModelError.wrap(f"{what}, in interval arithmetic on x in {X}", exc) from exc
    return call


def _axis_interval(phys):
    """``(x_lo, x_hi, x_hi_inner)``: floats with ``x_lo <=`` the axis' lower end (exact when
    it is a double), ``x_hi >=`` its upper end ``>= x_hi_inner`` (the paper's: ``-x0`` and
    ``x_M - x0`` in interval arithmetic, as always)."""
    iv = _iv()
    if isinstance(phys, PhysicalParams):
        x_end = iv.mpf(phys.x_M) - iv.mpf(phys.x0)  # the exact end x_M - x0 lies inside
        return -float(phys.x0), upper_bound(x_end), lower_bound(x_end)  # negation is exact
    from .exact import exact_axis

    lo, hi = exact_axis(phys)
    return (_outward(lo, "down"), _outward(hi, "up"), _outward(hi, "down"))


def _outward(value, direction: str) -> float:
    """A float on the ``direction`` side of the exact real sympy number ``value`` (the
    nearest such double)."""
    import sympy

    f = float(sympy.N(value, 40))
    exact = sympy.Rational(f)
    if exact == value:
        return f
    if direction == "down" and exact > value:
        return math.nextafter(f, -math.inf)
    if direction == "up" and exact < value:
        return math.nextafter(f, math.inf)
    return f


@functools.lru_cache(maxsize=32)
def mass_enclosure(phys, rtol: float = 1e-12, pieces: int = 256,
                   n_samples: int = 1025, max_rounds: int = 200) -> MassEnclosure:
    """Enclose ``M(x)`` (eq. (5)) rigorously over the closed axis (the paper's stroke
    ``[-x0, x_M - x0]``).

    Parameters
    ----------
    phys : PhysicalParams or ModelParams
    rtol : float
        Tightness: stop when both inner/outer gaps are at most ``rtol * hi``.
    pieces : int
        Initial number of equal subintervals.
    n_samples : int
        Equispaced points of the sampled estimate (ends included).
    max_rounds : int
        Refinement rounds before giving up (:class:`~bellowpair.model.errors.ModelError`).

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
    real("mass_enclosure.rtol", rtol, lambda v: 0 < v < 1, "in (0, 1)")
    integer("mass_enclosure.pieces", pieces, lambda v: v >= 1, ">= 1")
    integer("mass_enclosure.n_samples", n_samples, lambda v: v >= 2, ">= 2")
    f, df, _expr, _x = _mass_interval_function(phys)
    with interval_precision() as iv:
        x_lo, x_hi, x_hi_inner = _axis_interval(phys)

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
            lo, hi = lower_bound(nat), upper_bound(nat)
            c = (a + b) / 2
            mv = f(iv.mpf(c)) + df(X) * (X - c)
            mv_lo, mv_hi = lower_bound(mv), upper_bound(mv)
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
        mids = [(lower_bound(v) + upper_bound(v)) / 2 for v in values]
        k_lo = min(range(n_samples), key=mids.__getitem__)
        k_hi = max(range(n_samples), key=mids.__getitem__)
        min_upper = min(upper_bound(v) for v in values)
        max_lower = max(lower_bound(v) for v in values)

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
                        min_upper = min(min_upper, upper_bound(pv))
                        max_lower = max(max_lower, lower_bound(pv))
                    refined.append((a, m, *enclose(a, m)))
                    refined.append((m, b, *enclose(m, b)))
                if side == "min":
                    cand_min = [c for c in refined if c[2] <= min_upper]
                else:
                    cand_max = [c for c in refined if c[3] >= max_lower]
        else:
            raise ModelError("the mass M(x) of eq. (5)",
                             f"its interval enclosure over the stroke did not reach rtol = "
                             f"{rtol!r} in {max_rounds} rounds (gaps {min_upper - lo!r}, "
                             f"{hi - max_lower!r} kg): is M bounded and finite there?")
    return MassEnclosure(lo=lo, hi=hi, min_upper=min_upper, max_lower=max_lower,
                         x_lo=x_lo, x_hi=x_hi, rtol=rtol, pieces=count,
                         sampled_lo=mids[k_lo], sampled_hi=mids[k_hi],
                         x_sampled_lo=xs[k_lo], x_sampled_hi=xs[k_hi], n_samples=n_samples)


def mass_range(phys) -> tuple:
    """``(M_lo, M_hi)``, kg: a rigorous, tight enclosure of ``M(x)`` over the stroke.

    See :func:`mass_enclosure` (which also records a sampled estimate).
    """
    enc = mass_enclosure(phys)
    return enc.lo, enc.hi


# --------------------------------------------------------------------------------------
# rounding for JSON


def round_significant(value: float, digits: int = JSON_DIGITS, direction: str = "nearest") -> float:
    """``value`` to ``digits`` significant digits; ``direction`` "down"/"up" rounds toward
    -inf/+inf (so a rounded enclosure still encloses)."""
    if not math.isfinite(value) or value == 0:
        return float(value)
    mode = {"nearest": decimal.ROUND_HALF_EVEN, "down": decimal.ROUND_FLOOR,
            "up": decimal.ROUND_CEILING}[direction]
    d = decimal.Decimal(value)  # exact
    quantum = decimal.Decimal(1).scaleb(d.adjusted() - digits + 1)
    return float(d.quantize(quantum, rounding=mode))
