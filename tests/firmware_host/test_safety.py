"""The host's checks on what a pump reports (firmware_host.safety): the 16-bit pressure wrap,
the limit, an aliased jump, and the newer firmware's limit-switch jump of the step count."""

import pytest

from bellowpair.firmware_host.errors import PressureFault, PumpError
from bellowpair.firmware_host.protocol import parse_frame, wrap_pressure_field
from bellowpair.firmware_host.safety import PressureGuard, limit_switch_hit

TICK_S = 6 / 125


def _guard(limit_mbar=3000.0, rate_mbar_per_s=10_000.0):
    return PressureGuard(limit_mbar * 100, rate_mbar_per_s * 100, TICK_S, port="/dev/ttyACM0",
                         key="LHS")


def _reply(mbar, millis):
    """The frame the firmware sends for a true pressure of ``mbar`` (wrapped as it does)."""
    return parse_frame(b"000400,%d,%dE" % (wrap_pressure_field(round(mbar * 10)), millis))


def test_a_wrapped_field_is_an_over_pressure_not_a_low_reading():
    guard = _guard()
    guard.check(_reply(2900.0, 1000))
    frame = _reply(3300.0, 1048)  # the field says -32536
    assert frame.pressure_dmbar == -32536
    with pytest.raises(PressureFault, match=r"pump LHS on /dev/ttyACM0: pressure field -32536 "
                       r"is negative: the firmware's 16-bit pressure field wrapped, the "
                       r"pressure is at least 3276.8 mbar absolute \(over-pressure\)") as err:
        guard.check(frame)
    assert err.value.kind == "over_pressure" and isinstance(err.value, PumpError)
    # Even with nothing before it (the first frame a host sees).
    with pytest.raises(PressureFault, match="wrapped"):
        _guard().check(_reply(13000.0, 5))


def test_the_limit_and_the_last_good_reading():
    guard = _guard(limit_mbar=2000.0)
    guard.check(_reply(1999.9, 0))
    with pytest.raises(PressureFault, match=r"pressure 2000.1 mbar absolute, above the limit "
                                            r"2000 mbar \(safety.pressure_limit_abs_mbar\)"):
        guard.check(_reply(2000.1, 48))


def test_an_aliased_reading_is_an_implausible_jump():
    """7000 mbar reads as 446.4 mbar: from 3200 mbar one tick earlier, a jump no pressure
    makes.  A real, fast but plausible change passes."""
    guard = _guard(limit_mbar=3250.0)
    guard.check(_reply(3000.0, 1000))
    guard.check(_reply(3200.0, 1048))  # 200 mbar in a tick: 4167 mbar/s, plausible
    aliased = _reply(7000.0, 1096)
    assert aliased.pressure_abs_pa == pytest.approx(44640.0)  # looks like 446.4 mbar
    with pytest.raises(PressureFault, match=r"jumped from 3200.0 to 446.4 mbar absolute in "
                       r"48 ms .* above the plausible 10000 mbar/s") as err:
        guard.check(aliased)
    assert err.value.kind == "pressure_jump"
    # Frames a tick apart with the same millis (a board that slipped) use one tick.
    guard = _guard()
    guard.check(_reply(1000.0, 500))
    with pytest.raises(PressureFault, match=r"in 48 ms"):
        guard.check(_reply(1600.0, 500))


def test_a_rejected_frame_is_not_the_new_reference():
    guard = _guard()
    guard.check(_reply(1000.0, 0))
    with pytest.raises(PressureFault):
        guard.check(_reply(2500.0, 48))
    guard.check(_reply(1100.0, 96))  # compared with 1000 mbar, not with the rejected 2500


@pytest.mark.parametrize("previous, target, steps, hit", [
    (500, 560, 530, False),    # on its way
    (500, 560, 560, False),    # there
    (560, 500, 520, False),    # on its way down
    (1200, 1200, 400, True),   # the measured jump: -800 steps (2 mm at 400 steps/mm)
    (1200, 1260, 462, True),   # the jump, with some of the catch-up done
    (1200, 1200, 1001, False), # within the tolerance (200)
    (1200, 1200, 999, True),
    (500, 560, 800, True),     # beyond the target: not the firmware's doing either
])
def test_the_limit_switch_signature(previous, target, steps, hit):
    assert limit_switch_hit(previous, target, steps, 200) is hit


@pytest.mark.parametrize("field, values", [
    (0, (0.0, 1e5, 0.048)), (1, (3e5, True, 0.048)), (2, (3e5, 1e5, float("nan")))])
def test_a_guard_refuses_settings_that_are_not_positive_reals(field, values):
    from bellowpair.model.errors import ParameterError

    name = ("limit_abs_pa", "max_rate_pa_per_s", "min_dt_s")[field]
    with pytest.raises(ParameterError, match=rf"PressureGuard.{name} = "):
        PressureGuard(*values)
