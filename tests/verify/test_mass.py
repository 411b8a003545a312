"""verify.mass: the rigorous enclosure of M(x) of eq. (5) over the stroke.

Reference values come from the model's own definition with exact rational parameters at 50
digits (tests/verify/conftest.py) and from the compiled extension (the generated C, an
independent implementation of eq. (5)).
"""

import math

import numpy as np
import pytest
import sympy

from bellowpair import compiled
from bellowpair.model import PhysicalParams
from bellowpair.verify.mass import mass_range

PHYS = PhysicalParams()
DIGITS = 50  # as the exact_mass fixture


def test_mass_range_is_the_enclosure(enclosure):
    assert mass_range(PHYS) == (enclosure.lo, enclosure.hi)
    M_lo, M_hi = enclosure
    assert (M_lo, M_hi) == (enclosure.lo, enclosure.hi)
    assert enclosure.x_lo == -PHYS.x0 and enclosure.x_hi >= PHYS.x_M - PHYS.x0


def test_mass_range_is_rigorous_at_high_precision(enclosure, exact_mass):
    """Every M(x), computed at 50 digits, lies in [lo, hi]: the stroke's ends included, where
    the true minimum is (lo is within 1e-12 of it, so a rounding slip would show)."""
    lo, hi = sympy.Float(enclosure.lo, DIGITS), sympy.Float(enclosure.hi, DIGITS)
    x_end = PHYS.x_M - PHYS.x0
    xs = list(np.linspace(-PHYS.x0, x_end, 301)) + [-PHYS.x0, x_end, 0.0,
                                                    math.nextafter(-PHYS.x0, 0.0),
                                                    math.nextafter(x_end, 0.0)]
    for x in xs:
        value = exact_mass(x)
        assert lo <= value <= hi, f"M({x!r}) = {value} outside [{lo}, {hi}]"


def test_mass_range_encloses_the_generated_c(enclosure):
    """Dense samples of M from the compiled extension (the generated C of eq. (5))."""
    geometry = compiled.Geometry()
    x_end = PHYS.x_M - PHYS.x0
    xs = np.linspace(math.nextafter(-PHYS.x0, 0.0), math.nextafter(x_end, 0.0), 20001)
    values = np.array([geometry.eval(float(x))[0] for x in xs])
    slack = 4 * np.finfo(float).eps * enclosure.hi  # the C's own rounding
    assert values.min() >= enclosure.lo - slack
    assert values.max() <= enclosure.hi + slack
    # ... and the enclosure is not wider than what the samples reach (plus the sampling gap
    # at the steep ends, where M grows like sqrt(x + x0)).
    assert enclosure.hi - values.max() < 1e-12 * enclosure.hi
    assert values.min() - enclosure.lo < 1e-6 * enclosure.hi


def test_mass_range_is_tight(enclosure, exact_mass):
    """The true extrema are M(0) (symmetric, concave) and M(-x0) = M(x_M - x0); the bounds
    are within 1e-12 (relative) of them, and the inner bounds bracket them too."""
    M_max, M_min = exact_mass(0.0), exact_mass(-PHYS.x0)
    assert float(M_max) == pytest.approx(0.2531666782738391, rel=1e-15)
    assert enclosure.max_lower <= M_max <= enclosure.hi
    assert enclosure.lo <= M_min <= enclosure.min_upper
    assert float(enclosure.hi - M_max) <= 1e-12 * enclosure.hi
    assert float(M_min - enclosure.lo) <= 1e-12 * enclosure.hi
    assert enclosure.width == pytest.approx(float(M_max - M_min), rel=1e-8)
    # The mass really varies over the stroke (by ~0.4 %): "for all x" is not a formality.
    assert 1e-3 < enclosure.width < 2e-3


def test_mass_range_records_a_sampled_estimate(enclosure):
    assert enclosure.lo <= enclosure.sampled_lo <= enclosure.sampled_hi <= enclosure.hi
    assert enclosure.x_sampled_hi == pytest.approx(0.0, abs=1e-5)
    assert abs(enclosure.x_sampled_lo) == pytest.approx(PHYS.x0)
    assert enclosure.hi - enclosure.sampled_hi < 1e-11
    d = enclosure.as_dict()
    assert d["lo"] <= enclosure.lo and d["hi"] >= enclosure.hi  # rounded outward
    assert d["sampled"]["n"] == enclosure.n_samples


def test_mass_range_follows_the_parameters():
    heavier = PHYS.replace(m=0.5, rho=2e3)
    lo, hi = mass_range(heavier)
    base_lo, base_hi = mass_range(PHYS)
    assert lo == pytest.approx(0.5 + 2 * (base_lo - 0.25), rel=1e-10)
    assert hi == pytest.approx(0.5 + 2 * (base_hi - 0.25), rel=1e-10)
