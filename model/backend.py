"""Symbolic backends: the few functions the model's equations need, for CasADi and for sympy.

Every equation in :mod:`bellowpair.model` is written once, as a function of its inputs and of a
backend ``be``.  The same definition then evaluates on CasADi ``SX`` symbols (code generation,
structural checks) and on sympy symbols (exact proofs).  CasADi and sympy are imported lazily so
that the numeric parts of the package (parameters, envelope, the compiled extension) work in an
environment that has neither.
"""

from __future__ import annotations

import functools

__all__ = ["Backend", "casadi_backend", "sympy_backend", "sympy_generic_backend", "get_backend",
           "solve_linear", "matvec", "determinant", "inverse"]


class Backend:
    """Interface of a symbolic backend.

    Attributes
    ----------
    name : str
        ``"casadi"`` or ``"sympy"``.
    """

    name = "abstract"

    def sym(self, name: str, positive: bool = False):
        """A new real scalar symbol (``positive`` is an assumption only sympy uses)."""
        raise NotImplementedError

    def rational(self, num: int, den: int):
        """The number num/den: exact in sympy, a double in CasADi."""
        raise NotImplementedError

    def sqrt(self, z):
        raise NotImplementedError

    def exp(self, z):
        raise NotImplementedError

    def expm1(self, z):
        """``exp(z) - 1``; numerically it must not cancel for small ``z`` (P/Γ0 is ~1e-5)."""
        raise NotImplementedError

    def sin(self, z):
        raise NotImplementedError

    def cos(self, z):
        raise NotImplementedError

    def tanh(self, z):
        raise NotImplementedError

    def log(self, z):
        raise NotImplementedError

    def tan(self, z):
        raise NotImplementedError

    def floor(self, z):
        """The largest integer not above ``z``."""
        raise NotImplementedError

    def fabs(self, z):
        raise NotImplementedError

    def if_else(self, condition, then, otherwise):
        """``then`` where ``condition`` holds, else ``otherwise`` (CasADi evaluates both and
        selects; a NaN in the branch not taken does not reach the result)."""
        raise NotImplementedError

    def softmin(self, values, width):
        """The smooth minimum ``-w log(sum_j exp(-v_j/w))`` of ``values`` (``n`` scalars,
        Pa) with the width ``w > 0`` (Pa): never above ``min_j v_j`` and at most ``w log n``
        below it (``v - w log n`` when all ``n`` equal ``v``).  The numeric backend
        evaluates it shifted by the minimum (no overflow); the value is the same function."""
        raise NotImplementedError

    def diff(self, expr, var):
        """Derivative of scalar ``expr`` with respect to the scalar symbol ``var``."""
        raise NotImplementedError

    def substitute(self, expr, var, value):
        """``expr`` with the symbol ``var`` replaced by ``value``."""
        raise NotImplementedError

    def depends_on(self, expr, var) -> bool:
        """Whether ``expr`` depends structurally on the symbol ``var``."""
        raise NotImplementedError

    def generic_volumes(self, x, n: int = 2):
        """``None``, or ``(V_1(x), ..., V_n(x))`` as unspecified functions of ``x``.

        A backend that returns functions here makes eq. (3) generic, so that an identity
        proven with it holds for *any* differentiable volumes (hence for eq. (3)), with far
        smaller expressions.
        """
        return None


class _CasadiBackend(Backend):
    name = "casadi"

    def __init__(self):
        import casadi

        self.ca = casadi

    def sym(self, name, positive=False):
        return self.ca.SX.sym(name)

    def rational(self, num, den):
        return num / den

    def sqrt(self, z):
        return self.ca.sqrt(z)

    def exp(self, z):
        return self.ca.exp(z)

    def expm1(self, z):
        return self.ca.expm1(z)

    def sin(self, z):
        return self.ca.sin(z)

    def cos(self, z):
        return self.ca.cos(z)

    def tanh(self, z):
        return self.ca.tanh(z)

    def log(self, z):
        return self.ca.log(z)

    def tan(self, z):
        return self.ca.tan(z)

    def floor(self, z):
        return self.ca.floor(z)

    def fabs(self, z):
        return self.ca.fabs(z)

    def if_else(self, condition, then, otherwise):
        return self.ca.if_else(condition, then, otherwise)

    def softmin(self, values, width):
        ca = self.ca
        low = values[0]
        for v in values[1:]:
            low = ca.fmin(low, v)
        # Every exponent <= 0: no overflow whatever the pressures; the derivative through
        # fmin is multiplied by 1 - sum(e)/sum(e) = 0, so the gradient is the softmax's.
        total = sum((ca.exp(-(v - low) / width) for v in values), 0)
        return low - width * ca.log(total)

    def diff(self, expr, var):
        return self.ca.jacobian(self.ca.SX(expr), var)

    def substitute(self, expr, var, value):
        return self.ca.substitute(self.ca.SX(expr), var, self.ca.SX(value))

    def depends_on(self, expr, var):
        return bool(self.ca.depends_on(self.ca.SX(expr), var))


class _SympyBackend(Backend):
    name = "sympy"

    def __init__(self):
        import sympy

        self.sp = sympy

    def sym(self, name, positive=False):
        return self.sp.Symbol(name, positive=True) if positive else self.sp.Symbol(name, real=True)

    def rational(self, num, den):
        return self.sp.Rational(num, den)

    def sqrt(self, z):
        return self.sp.sqrt(z)

    def exp(self, z):
        return self.sp.exp(z)

    def expm1(self, z):
        # Exactly exp(z) - 1: the proofs need the identity, not the rounding behaviour.
        return self.sp.exp(z) - 1

    def sin(self, z):
        return self.sp.sin(z)

    def cos(self, z):
        return self.sp.cos(z)

    def tanh(self, z):
        return self.sp.tanh(z)

    def log(self, z):
        return self.sp.log(z)

    def tan(self, z):
        return self.sp.tan(z)

    def floor(self, z):
        return self.sp.floor(z)

    def fabs(self, z):
        return self.sp.Abs(z)

    def if_else(self, condition, then, otherwise):
        return self.sp.Piecewise((then, condition), (otherwise, True))

    def softmin(self, values, width):
        total = sum((self.sp.exp(-v / width) for v in values), 0)
        return -width * self.sp.log(total)

    def diff(self, expr, var):
        return self.sp.diff(expr, var)

    def substitute(self, expr, var, value):
        return self.sp.sympify(expr).subs(var, value)

    def depends_on(self, expr, var):
        return var in self.sp.sympify(expr).free_symbols


class _SympyGenericGeometryBackend(_SympyBackend):
    name = "sympy-generic"

    def softmin(self, values, width):
        # Unspecified: an identity proven with it holds for any smooth common-mode function
        # (the smooth minimum in particular), with far smaller expressions.
        return self.sp.Function("L_min")(*values)

    def generic_volumes(self, x, n: int = 2):
        return tuple(self.sp.Function(f"V_{j}")(x) for j in range(1, n + 1))


@functools.lru_cache(maxsize=None)
def casadi_backend() -> Backend:
    """The CasADi ``SX`` backend (imports CasADi)."""
    return _CasadiBackend()


@functools.lru_cache(maxsize=None)
def sympy_backend() -> Backend:
    """The sympy backend (imports sympy)."""
    return _SympyBackend()


@functools.lru_cache(maxsize=None)
def sympy_generic_backend() -> Backend:
    """The sympy backend with unspecified volume functions ``V_1(x) ... V_N(x)`` (see
    :meth:`Backend.generic_volumes`)."""
    return _SympyGenericGeometryBackend()


def get_backend(name: str) -> Backend:
    """Backend by name: ``"casadi"`` or ``"sympy"``."""
    if name == "casadi":
        return casadi_backend()
    if name == "sympy":
        return sympy_backend()
    raise ValueError(f"backend = {name!r} is not known: expected 'casadi' or 'sympy'")


def solve_linear(expr, var, be: Backend):
    """The value of ``var`` that makes ``expr`` zero, where ``expr`` is affine in ``var``.

    Raises
    ------
    ValueError
        If ``expr`` is not affine in ``var`` (its derivative still depends on ``var``).
    """
    slope = be.diff(expr, var)
    if be.depends_on(slope, var):
        raise ValueError(f"expression is not affine in {var}: cannot solve it linearly")
    offset = be.substitute(expr, var, 0)
    return -offset / slope


def determinant(matrix):
    """The determinant of a small square matrix (nested lists of scalars of either backend)
    by cofactor expansion: exact, no pivoting, no square roots (``N <= 5`` actuators)."""
    n = len(matrix)
    if n == 1:
        return matrix[0][0]
    total = 0
    for j in range(n):
        if isinstance(matrix[0][j], (int, float)) and matrix[0][j] == 0:
            continue
        minor = [row[:j] + row[j + 1:] for row in matrix[1:]]
        term = matrix[0][j] * determinant(minor)
        total = total + term if j % 2 == 0 else total - term
    return total


def inverse(matrix):
    """``(inverse, det)`` of a small square matrix by its adjugate: ``inverse[i][j] =
    cofactor(j, i) / det``.  Nested lists of either backend's scalars; the caller decides
    where ``det != 0`` (the verifier proves it for a model)."""
    n = len(matrix)
    det = determinant(matrix)
    if n == 1:
        return [[1 / det]], det
    out = [[0] * n for _ in range(n)]
    for i in range(n):
        for j in range(n):
            minor = [row[:j] + row[j + 1:] for k, row in enumerate(matrix) if k != i]
            cof = determinant(minor) if (i + j) % 2 == 0 else -determinant(minor)
            out[j][i] = cof / det
    return out, det


def matvec(matrix, vector):
    """``matrix @ vector`` for nested lists of scalars of either backend."""
    return [sum((a * b for a, b in zip(row, vector)), 0) for row in matrix]
