"""model.params: defaults of Section IV-A, presets, validation at construction."""

import dataclasses
import math
from fractions import Fraction

import numpy as np
import pytest

from bellowpair.model import validate
from bellowpair.model import (GAIN_PRESETS, PARAM_LAYOUT, Gains, ParameterError,
                              PhysicalParams, param_vector)


def test_paper_defaults(phys):
    assert (phys.Gamma0, phys.rho, phys.R, phys.m) == (2e9, 1e3, 5.0, 0.25)
    assert (phys.L0, phys.V0, phys.n_L, phys.D_s, phys.d_c) == (30e-3, 1e-7, 3, 12e-3, 9e-3)
    assert phys.x0 == pytest.approx(phys.L0 / 8, rel=1e-15)
    assert phys.x_M == pytest.approx(phys.L0 / 4, rel=1e-15)


def test_K0_from_its_formula_is_the_papers_2p8e_minus_6(phys):
    assert phys.K0 == pytest.approx(1.05 * 0.03 ** 2 / 3 * (9e-3 / 3 + 12e-3 / 2), rel=1e-15)
    assert round(phys.K0, 7) == 2.8e-6  # the paper prints two significant digits
    assert phys.replace(k0=2.1).K0 == pytest.approx(2 * phys.K0)


def test_presets():
    assert GAIN_PRESETS["simulation"] == Gains(k_p=1, k_m=2, k_i=10, alpha=10)
    assert GAIN_PRESETS["experiment"] == Gains(k_p=4, k_m=4, k_i=10, alpha=10)
    assert Gains.preset("experiment") is GAIN_PRESETS["experiment"]
    with pytest.raises(ParameterError, match=r"gains preset = 'lab' .*'experiment', 'simulation'"):
        Gains.preset("lab")


def test_replace_validates_again_and_leaves_the_original(phys):
    before = dataclasses.asdict(phys)
    with pytest.raises(ParameterError, match=r"^PhysicalParams.R = -5.0 .* >= 0 N\*s/m"):
        phys.replace(R=-5.0)
    with pytest.raises(ParameterError, match=r"^Gains.alpha = -1.0 is not allowed"):
        GAIN_PRESETS["simulation"].replace(alpha=-1.0)
    assert phys.replace(R=1.0).R == 1.0
    assert dataclasses.asdict(phys) == before  # the shared defaults are unchanged
    assert GAIN_PRESETS["simulation"] == Gains(k_p=1, k_m=2, k_i=10, alpha=10)


@pytest.mark.parametrize("field, value, message", [
    ("Gamma0", -1.0, r"PhysicalParams.Gamma0 = -1.0 is not allowed: expected > 0 Pa"),
    ("m", 0.0, r"PhysicalParams.m = 0.0 is not allowed: expected > 0 kg"),
    ("R", -5.0, r"PhysicalParams.R = -5.0 .* >= 0 N\*s/m"),
    ("V0", math.nan, r"PhysicalParams.V0 = nan"),
    ("x0", 0.0, r"PhysicalParams.x0 = 0.0 .* 0 < x0 < x_M = 0.0075 m"),
    ("x0", 0.0075, r"PhysicalParams.x0 = 0.0075 .* 0 < x0 < x_M"),
    ("x_M", 0.02, r"PhysicalParams.x_M = 0.02 .* x_M < 4\*L0/9"),
    ("rho", "water", r"PhysicalParams.rho = 'water' .* a real number"),
])
def test_physical_validation(phys, field, value, message):
    with pytest.raises(ParameterError, match=message):
        phys.replace(**{field: value})


def test_parameter_error_is_a_value_error():
    with pytest.raises(ValueError):
        Gains(k_p=1, k_m=0, k_i=1, alpha=1)


@pytest.mark.parametrize("field", ["k_p", "k_m", "k_i", "alpha"])
def test_gains_must_be_positive(field):
    base = dict(k_p=1.0, k_m=2.0, k_i=10.0, alpha=10.0)
    with pytest.raises(ParameterError, match=rf"Gains.{field} = -1.0 is not allowed: expected > 0"):
        Gains(**dict(base, **{field: -1.0}))


def test_param_vector_follows_layout(phys, sim_gains):
    vec = param_vector(phys, sim_gains)
    assert len(vec) == len(PARAM_LAYOUT) == 16
    named = dict(zip([n for n, _, _ in PARAM_LAYOUT], vec))
    assert named["Gamma0"] == 2e9 and named["k_m"] == 2.0 and named["alpha"] == 10.0
    assert "P_atm" not in named  # an envelope bound, not used by the equations


@pytest.mark.parametrize("value", [2, 2.5, np.float64(2.0), np.int32(3), Fraction(1, 2), True,
                                   "2", None, math.nan, math.inf, 1j])
def test_the_model_accepts_the_real_numbers_bellowpair_validate_accepts(value):
    # One rule for a real number: the model's constructors accept exactly what
    # validate.real accepts (bools, strings, complex and non-finite values refused).
    base = dict(k_p=1.0, k_m=2.0, k_i=10.0, alpha=10.0)
    try:
        validate.real("v", value, lambda v: v > 0)
        expected = True
    except ParameterError:
        expected = False
    for build in (lambda: Gains(**dict(base, k_p=value)), lambda: PhysicalParams(rho=value)):
        try:
            build()
            accepted = True
        except ParameterError:
            accepted = False
        assert accepted == expected


def test_errors_name_the_parameters_as_the_caller_says(phys):
    with pytest.raises(ParameterError, match=r"^model.x0 = 1 is not allowed"):
        phys.replace(name="model", x0=1)
    assert phys.replace(name="model", R=4.0) == phys.replace(R=4.0)  # not part of the value
