"""The co-contraction laws' pieces in the model: the small exact linear algebra, the smooth
minimum on both backends, the null-space coordinates and their target."""

import itertools
import math

import mpmath
import numpy as np
import pytest

from bellowpair.model import controller as ctl
from bellowpair.model.backend import casadi_backend, determinant, inverse, sympy_backend


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_determinant_and_inverse_agree_with_numpy(n):
    rng = np.random.default_rng(n)
    for _ in range(5):
        A = rng.normal(size=(n, n))
        rows = A.tolist()
        assert determinant(rows) == pytest.approx(np.linalg.det(A), rel=1e-12)
        inv, det = inverse(rows)
        assert det == pytest.approx(np.linalg.det(A), rel=1e-12)
        np.testing.assert_allclose(np.array(inv), np.linalg.inv(A), rtol=1e-10, atol=1e-12)


def test_inverse_is_exact_on_sympy():
    import sympy as sp

    a, b, c, d = sp.symbols("a b c d")
    inv, det = inverse([[a, b], [c, d]])
    assert sp.simplify(det - (a * d - b * c)) == 0
    product = sp.Matrix(inv) * sp.Matrix([[a, b], [c, d]])
    assert sp.simplify(product - sp.eye(2)) == sp.zeros(2)


def _exact_softmin(values, width):
    with mpmath.workdps(60):
        total = mpmath.fsum(mpmath.exp(-mpmath.mpf(v) / mpmath.mpf(width)) for v in values)
        return float(-mpmath.mpf(width) * mpmath.log(total))


def test_the_numeric_smooth_minimum_never_overflows_and_is_the_same_function():
    import casadi as ca

    be = casadi_backend()
    P = [ca.SX.sym(f"P{j}") for j in range(3)]
    w = ca.SX.sym("w")
    f = ca.Function("f", [*P, w], [be.softmin(P, w), ca.gradient(be.softmin(P, w),
                                                                 ca.vertcat(*P))])
    cases = [(-1e5, 2e6, 3e3), (1500.0, 1500.0, 1500.0), (-8e4, -8e4 + 1e-6, 5e5),
             (2e6, 2e6, -1e5)]
    for values, width in itertools.product(cases, (1e-3, 1.0, 50.0, 1e5)):
        value, grad = f(*values, width)
        value, grad = float(value), np.array(grad).ravel()
        assert math.isfinite(value) and np.all(np.isfinite(grad))
        assert value <= min(values) + 1e-9 * max(1.0, abs(min(values)))
        assert value >= min(values) - width * math.log(3) - 1e-9 * abs(min(values)) - 1e-12
        assert value == pytest.approx(_exact_softmin(values, width), rel=1e-12, abs=1e-9)
        # The gradient is the softmax: positive (or 0 far above the minimum), summing to 1.
        assert np.all(grad >= 0) and grad.sum() == pytest.approx(1.0, rel=1e-12)


def test_the_exact_smooth_minimum_is_the_log_sum_exp():
    import sympy as sp

    a, b = sp.symbols("a b", real=True)
    w = sp.Symbol("w", positive=True)
    L = sympy_backend().softmin([a, b], w)
    assert sp.simplify(sp.exp(-L / w) - (sp.exp(-a / w) + sp.exp(-b / w))) == 0


def test_co_contraction_target_is_checked():
    ctl.CoContraction(1000.0, 1.0)
    ctl.CoContraction(200.0, 1.0, "floor", 50.0)
    with pytest.raises(ValueError, match="mode = 'median' is not known"):
        ctl.CoContraction(1000.0, 1.0, "median")
    with pytest.raises(ValueError, match="width"):
        ctl.CoContraction(200.0, 1.0, "floor")
    with pytest.raises(ValueError, match="width"):
        ctl.CoContraction(200.0, 1.0, "mean", 50.0)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_there_are_n_minus_one_null_coordinates(n):
    be = sympy_backend()
    P = [float(100 * j) for j in range(1, n + 1)]
    eta = ctl.null_coordinates(P, ctl.CoContraction(150.0, 1.0), be)
    assert len(eta) == n - 1
    if n >= 2:
        assert eta[0] == pytest.approx(sum(P) / n - 150.0)
        assert all(e == pytest.approx(-100.0) for e in eta[1:])  # P_k - P_(k+1)


def test_every_law_has_its_inputs_and_defaults():
    assert set(ctl.LAW_INPUTS) == set(ctl.LAWS)
    for law, inputs in ctl.LAW_INPUTS.items():
        for name, unit in inputs:
            assert name in ctl.LAW_INPUT_DEFAULTS and unit in ("Pa", "1/s")
    assert set(ctl.COCONTRACTION_MODES) == {law for law, i in ctl.LAW_INPUTS.items() if i}


def test_the_registry_ports_are_the_law_inputs():
    from bellowpair.codegen.registry import by_name, registry_for
    from bellowpair.compiled import Controller

    for n in (1, 2, 3):
        for law, function in Controller.FUNCTION_OF_LAW.items():
            spec = by_name(function, registry_for(n))
            names = [p.name for p in spec.inputs]
            after = names[names.index("x_star") + 1:-1]  # params last
            assert after == [name for name, _ in ctl.LAW_INPUTS[law]], law
            units = {p.name: p.unit for p in spec.inputs}
            assert all(units[name] == unit for name, unit in ctl.LAW_INPUTS[law])
