"""firmware_host.controllers: the controller protocol's hooks and their defaults, and the
energy-shaping controller from the generated C."""

import math

import pytest

from bellowpair.firmware_host.controllers import (ControlInput, ControlOutput,
                                                  EnergyShapingController, LoopController)
from bellowpair.model import Gains, PhysicalParams


def _input(**kw):
    values = dict(t_s=0.0, dt_s=0.0, x_m=0.0, xdot_mps=0.0, P1_pa=0.0, P2_pa=0.0,
                  x_star_m=1e-3, plunger_m=(5e-4, 5e-4), plunger_target_m=(5e-4, 5e-4))
    values.update(kw)
    return ControlInput(**values)


class _OnlyStep(LoopController):
    def step(self, inp):
        return ControlOutput(1e-9, -1e-9)


def test_the_optional_hooks_have_their_documented_defaults():
    c = _OnlyStep()
    assert c.name == "_OnlyStep"
    assert c.log_columns == () and c.log_values(1.0) == {}
    assert c.duration_s is None and c.describe() is None
    assert c.reset(_input()) is None
    assert c.check_setpoints(object()) is None and c.check_start((0.0, 0.0)) is None
    assert c.step(_input()) == ControlOutput(1e-9, -1e-9)


def test_step_is_required():
    class NoStep(LoopController):
        name = "no_step"

    with pytest.raises(TypeError, match=r"abstract method.*step"):
        NoStep()


def test_a_subclass_overrides_name_and_duration_with_plain_attributes():
    class Named(_OnlyStep):
        name = "named"
        duration_s = 3.0

    assert Named().name == "named" and Named().duration_s == 3.0


def test_the_shipped_controllers_are_loop_controllers():
    from bellowpair.firmware_host.openloop import OpenLoopController
    from bellowpair.firmware_host.sweep import SweepController

    assert issubclass(EnergyShapingController, LoopController)
    assert issubclass(OpenLoopController, LoopController)
    assert issubclass(SweepController, LoopController)


def test_energy_shaping_integrates_the_observer_over_the_measured_period():
    es = EnergyShapingController(PhysicalParams(), Gains.preset("simulation"))
    assert es.name == "energy_shaping" and es.log_columns == () and es.duration_s is None
    first = _input(xdot_mps=2e-3, P1_pa=500.0)

    def estimate_after(dt_s):
        es.reset(first)
        out = es.step(first)
        assert out.plunger_target_m is None and out.non_finite() is None
        assert out.F_hat_n == 0.0  # the first step has no elapsed time
        return es.step(_input(dt_s=dt_s, xdot_mps=2e-3, P1_pa=500.0)).F_hat_n

    short, long = estimate_after(0.05), estimate_after(0.1)
    assert short != 0.0 and long == pytest.approx(2 * short, rel=1e-12)
    es.reset(first)
    assert es.F_hat_n == 0.0


def test_control_output_names_its_first_non_finite_value():
    assert ControlOutput(0.0, math.nan).non_finite() == "U2 = nan"
    assert ControlOutput(0.0, 0.0, plunger_target_m=(0.0, math.inf)).non_finite() == \
        "plunger2_target = inf"
    with pytest.raises(ValueError, match=r"F_hat0_n = nan"):
        EnergyShapingController(PhysicalParams(), Gains.preset("simulation"), F_hat0_n=math.nan)


def test_the_pairs_values_or_a_sequence_never_both_nor_half():
    from bellowpair.firmware_host.controllers import ControlInput, ControlOutput
    from bellowpair.firmware_host.openloop import OpenLoopTable

    with pytest.raises(TypeError, match=r"ControlInput needs P1_pa and P2_pa \(the pair\), "
                                        r"or P_pa = \(P1, ..., PN\)"):
        ControlInput(0.0, 0.0, 0.0, 0.0, 1.0, x_star_m=0.0, plunger_m=(0, 0),
                     plunger_target_m=(0, 0))
    with pytest.raises(TypeError, match="ControlOutput takes U_m3ps or U1_m3ps, U2_m3ps, "
                                        "not both"):
        ControlOutput(1e-9, 2e-9, U_m3ps=(1e-9, 2e-9))
    with pytest.raises(TypeError, match=r"OpenLoopTable needs p1_m and p2_m"):
        OpenLoopTable([0.0, 1e-3], [0.0, 1e-3], start_m=0.0)
    assert ControlOutput(U_m3ps=(1e-9,)).U_m3ps == (1e-9,)
