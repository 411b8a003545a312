"""Fixtures of the verify tests: the mass of eq. (5) from the model with exact rational
parameters at 50 digits (independent of the interval code), and the enclosure under test."""

import dataclasses
from types import SimpleNamespace

import pytest
import sympy

from bellowpair.model import PhysicalParams
from bellowpair.model.backend import sympy_backend
from bellowpair.model.plant import mass
from bellowpair.verify.mass import mass_enclosure

PHYS = PhysicalParams()
DIGITS = 50


@pytest.fixture(scope="module")
def exact_mass():
    """``x -> M(x)`` at 50 digits, from the model with the exact values of the floats."""
    prm = SimpleNamespace(**{f.name: sympy.Rational(getattr(PHYS, f.name))
                             for f in dataclasses.fields(PHYS)})
    x = sympy.Symbol("x", real=True)
    expr = mass(x, prm, sympy_backend())

    def at(value):
        return sympy.Float(expr.subs(x, sympy.Rational(value)).evalf(DIGITS), DIGITS)

    return at


@pytest.fixture(scope="module")
def enclosure():
    return mass_enclosure(PHYS)
