"""The validators' one semantics (bellowpair.model.validate), decided once and pinned here."""

from fractions import Fraction

import numpy as np
import pytest

from bellowpair.model import validate as v
from bellowpair.model.errors import ParameterError


@pytest.mark.parametrize("value", [1, 2.5, np.float64(0.25), np.int32(3), Fraction(1, 4)])
def test_a_real_is_any_finite_real_number_returned_as_float(value):
    out = v.real("q", value)
    assert type(out) is float and out == float(value)


@pytest.mark.parametrize("value", [True, False, "1.0", None, 1j, [1.0], float("nan"),
                                   float("inf"), -float("inf")])
def test_a_bool_a_string_or_a_non_finite_value_is_not_a_real(value):
    with pytest.raises(ParameterError) as e:
        v.real("control.rate_hz", value, lambda r: r > 0, "> 0 Hz")
    assert e.value.name == "control.rate_hz" and "> 0 Hz" in e.value.allowed
    assert e.value.allowed.startswith(("a real number", "a finite real number"))


def test_a_real_outside_ok_names_what_is_allowed():
    with pytest.raises(ParameterError, match=r"control.rate_hz = -1 is not allowed: expected "
                                             r"> 0 Hz$"):
        v.real("control.rate_hz", -1, lambda r: r > 0, "> 0 Hz")


@pytest.mark.parametrize("value", [0, 7, np.int64(9)])
def test_an_integer_is_any_integral_returned_as_int(value):
    out = v.integer("n", value)
    assert type(out) is int and out == int(value)


@pytest.mark.parametrize("value", [3.0, 2.5, True, "3", None, np.float64(3.0)])
def test_a_float_is_not_an_integer_not_even_a_whole_one(value):
    with pytest.raises(ParameterError, match=r"an integer"):
        v.integer("syringe.max_steps", value, lambda n: n > 0, "> 0 steps")


def test_an_integer_outside_ok():
    with pytest.raises(ParameterError, match=r"= 0 is not allowed: expected > 0 steps$"):
        v.integer("syringe.max_steps", 0, lambda n: n > 0, "> 0 steps")


def test_a_choice_is_one_of_the_choices_of_the_same_type():
    assert v.choice("law", "shipped", ("shipped", "printed")) == "shipped"
    with pytest.raises(ParameterError, match=r"one of 'shipped', 'printed'"):
        v.choice("law", "Shipped", ("shipped", "printed"))
    with pytest.raises(ParameterError):
        v.choice("axis", True, (1, 2))  # True == 1, but it is not the integer 1


@pytest.mark.parametrize("value", ["", "   ", None, 3])
def test_a_string_is_not_empty(value):
    with pytest.raises(ParameterError):
        v.string("pump.key", value)


def test_an_address_is_a_literal_ip_and_the_version_can_be_required():
    assert v.address("host", "127.0.0.1") == "127.0.0.1"
    assert v.address("host", "::1") == "::1"
    for bad in ("localhost", "", None, "300.1.1.1"):
        with pytest.raises(ParameterError, match="not a host name"):
            v.address("host", bad)
    with pytest.raises(ParameterError, match="an IPv4 address"):
        v.address("host", "::1", version=4)


@pytest.mark.parametrize("value", [0, 65536, 80.0, True])
def test_a_port_is_an_integer_in_1_65535(value):
    with pytest.raises(ParameterError, match=r"\[1, 65535\]|an integer"):
        v.port("position.emulator_port", value)
    assert v.port("p", 65535) == 65535


@pytest.mark.parametrize("value", [1, 0, "true", None])
def test_a_flag_is_a_bool(value):
    with pytest.raises(ParameterError, match="true or false"):
        v.flag("control.allow_unstable", value)
    assert v.flag("f", False) is False
