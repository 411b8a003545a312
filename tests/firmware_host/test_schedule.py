"""firmware_host.schedule: setpoint schedules, their text form, and the stroke check."""

import pytest

from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model import Envelope, PhysicalParams
from bellowpair.model.envelope import Bound
from bellowpair.model.errors import ParameterError


@pytest.fixture(scope="module")
def stroke():
    return Envelope.from_params(PhysicalParams())  # x in (-3.75 mm, 3.75 mm)


def test_piecewise_constant():
    s = SetpointSchedule.parse("0:0.001,30:-0.001,60:0")
    assert s.breakpoints == ((0.0, 0.001), (30.0, -0.001), (60.0, 0.0))
    assert [s.at(t) for t in (0, 29.999, 30, 45, 59.9, 60, 1e6)] == \
        [0.001, 0.001, -0.001, -0.001, -0.001, 0.0, 0.0]
    assert s.end_s == 60.0 and not s.is_constant
    assert s.times_s == (0.0, 30.0, 60.0) and s.values_m == (0.001, -0.001, 0.0)


def test_linear_ramps():
    s = SetpointSchedule.parse("0:0.001, 30:-0.001, 60:0", ramp_s=2.0)
    assert s.at(29.0) == 0.001
    assert s.at(30.0) == 0.001  # the ramp starts at the breakpoint
    assert s.at(31.0) == pytest.approx(0.0, abs=1e-18)
    assert s.at(31.5) == pytest.approx(-0.0005)
    assert s.at(32.0) == -0.001
    assert s.at(61.0) == pytest.approx(-0.0005)
    assert s.end_s == 62.0


def test_constant_forms():
    for s in (SetpointSchedule.constant(0.001), SetpointSchedule.parse(" 1e-3 "),
              SetpointSchedule.from_value(0.001), SetpointSchedule.parse("0:0.001")):
        assert s.is_constant and s.at(0) == 0.001 and s.at(1e9) == 0.001
    assert SetpointSchedule.from_value([[0, 0.001], [10, 0.002]]).at(10) == 0.002


def test_text_form_round_trips():
    s = SetpointSchedule.parse("0:0.001,30:-0.001,60:0")
    assert SetpointSchedule.parse(str(s)) == s
    assert str(s) == "0.0:0.001,30.0:-0.001,60.0:0.0"


@pytest.mark.parametrize("text, item", [
    ("0:0.001,30", r"item 2, '30', is not one t_s:x_star_m pair"),
    ("0:0.001,,30:0", r"item 2, '', is empty"),
    ("0:0.001,30:0,", r"item 3, '', is empty"),
    ("0:1mm", r"item 1, '0:1mm': the setpoint '1mm' is not a finite number of metres"),
    ("0:0.001,3s:0", r"item 2, '3s:0': the time '3s' is not a finite number of seconds"),
    ("0:0.001:2", r"item 1, '0:0.001:2', is not one t_s:x_star_m pair"),
    ("0:nan", r"the setpoint 'nan' is not a finite number"),
    ("abc", r"'abc' is not a finite number"),
    ("", r"got an empty string"),
])
def test_bad_syntax_is_named(text, item):
    with pytest.raises(ParameterError, match=r"setpoint schedule = .*seconds:metres.*" + item):
        SetpointSchedule.parse(text)


@pytest.mark.parametrize("points, message", [
    ((), r"at least one"),
    (((5, 0.001),), r"setpoint schedule, breakpoint 1 t_s = 5 .*0 s \(the schedule must say "
                    r"x\* from the start"),
    (((0, 0.0), (10, 0.001), (10, 0.0)), r"setpoint schedule, breakpoint 3 t_s = 10 .*after "
                                         r"breakpoint 2's t_s = 10.0 s"),
    (((0, True),), r"setpoint schedule, breakpoint 1 x_star_m = True .*a real number"),
    (((0, "0.001"),), r"setpoint schedule, breakpoint 1 x_star_m = '0.001' .*a real number"),
    (((0, 0.0), (10, float("inf"))), r"setpoint schedule, breakpoint 2 x_star_m = inf"),
    (((0, 0.0, 1),), r"setpoint schedule, breakpoint 1 = \(0, 0.0, 1\) .*pair"),
])
def test_bad_breakpoints_are_named(points, message):
    with pytest.raises(ParameterError, match=message):
        SetpointSchedule(points)


def test_a_ramp_longer_than_a_gap_is_refused():
    with pytest.raises(ParameterError, match=r"setpoint ramp_s = 6.0 .*<= 5.0 s, the gap "
                                             r"between breakpoints 2 and 3"):
        SetpointSchedule(((0, 0.0), (10, 0.001), (15, 0.0)), ramp_s=6.0)
    with pytest.raises(ParameterError, match=r"setpoint ramp_s = -1 .*>= 0 s"):
        SetpointSchedule(((0, 0.0),), ramp_s=-1)


def test_errors_take_the_names_the_caller_gives():
    # A rig file's loader names the keys it read the values from.
    names = dict(name="setpoint.schedule", ramp_name="setpoint.ramp_s")
    with pytest.raises(ParameterError, match=r"^setpoint.schedule, breakpoint 2 t_s = 0 "):
        SetpointSchedule.from_value([[0, 0.0], [0, 0.001]], **names)
    with pytest.raises(ParameterError, match=r"^setpoint.ramp_s = 40.0 .*<= 30.0 s"):
        SetpointSchedule.parse("0:0.001,30:0", ramp_s=40.0, **names)
    with pytest.raises(ParameterError, match=r"^setpoint.schedule = '0:1;2' .*item 1"):
        SetpointSchedule.parse("0:1;2", **names)
    s = SetpointSchedule.from_value(0.001, **names)
    assert s == SetpointSchedule.constant(0.001)  # the names are not part of the value
    with pytest.raises(ParameterError, match=r"^rig.margin = -1 .*>= 0 m"):
        s.validate(Bound(-0.1, 0.1, "m"), -1, margin_name="rig.margin")


def test_at_refuses_negative_times():
    with pytest.raises(ParameterError, match=r"setpoint time t_s = -0.1 .*>= 0 s"):
        SetpointSchedule.constant(0.0).at(-0.1)


def test_validated_against_the_stroke(stroke):
    ok = SetpointSchedule.parse("0:0.001,30:-0.001,60:0")
    assert ok.validate(stroke) is ok
    assert ok.validate(stroke, margin_m=0.0005) is ok
    bad = SetpointSchedule.parse("0:0.001,30:-0.004,60:0")
    with pytest.raises(ParameterError, match=r"setpoint schedule, breakpoint 2 \(t_s = 30.0 s\) x_star_m "
                                             r"= -0.004 .*in \(-0.00375, 0.00375\) m \(the "
                                             r"stroke\)"):
        bad.validate(stroke)
    # the stroke is open: its ends are refused
    with pytest.raises(ParameterError, match=r"breakpoint 1 .*x_star_m = 0.00375"):
        SetpointSchedule.constant(0.00375).validate(stroke)


def test_the_margin_from_the_stroke_ends(stroke):
    s = SetpointSchedule.parse("0:0,10:0.0033")
    s.validate(stroke, margin_m=0.0004)
    with pytest.raises(ParameterError, match=r"setpoint schedule, breakpoint 2 \(t_s = 10.0 s\) "
                                             r"x_star_m = 0.0033 .*in \[-0.00325, 0.00325\] m "
                                             r"\(the stroke \(-0.00375, 0.00375\) m less a "
                                             r"margin of 0.0005 m"):
        s.validate(stroke, margin_m=0.0005)
    with pytest.raises(ParameterError, match=r"setpoint margin_m = 0.004 .*half of the stroke"):
        s.validate(stroke, margin_m=0.004)
    with pytest.raises(ParameterError, match=r"setpoint stroke = 'x' .*Envelope or Bound"):
        s.validate("x")
    assert s.validate(Bound(-0.01, 0.01, "m")) is s
