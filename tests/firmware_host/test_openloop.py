"""firmware_host.openloop: the open-loop table (monotone, exact
round trip, refusals) built from real run logs, and the open-loop controller, including a
calibration and open-loop run on the emulator's compiled plant."""

import dataclasses
import datetime as dt
import json
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bellowpair.compiled import Geometry
from bellowpair.firmware_host.controllers import ControlInput, LoopController
from bellowpair.firmware_host.analysis.openloop_table import table_from_log
from bellowpair.firmware_host.openloop import (TABLE_FORMAT, TABLE_UNITS, OpenLoopController,
                                               OpenLoopTable)
from bellowpair.firmware_host.sweep import SweepController
from bellowpair.firmware_host.emulator.physics import Load, RigPhysics
from bellowpair.firmware_host.runlog import RunLog
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.firmware_host.steps import StepAccumulator
from bellowpair.model.errors import ParameterError
from openloop_helpers import COMPLIANT, RATE_HZ, SPM, START, S, consistent_x, control_input
from runlog_helpers import zero_row

# ============================================================ the table


@st.composite
def monotone_points(draw, min_size=2, max_size=10):
    """Physically scaled tables: x steps of 1 um to 1 mm; plunger steps of 0 to 1 mm, p1
    falling and p2 rising, never both still."""
    n = draw(st.integers(min_size, max_size))
    x = [draw(st.floats(-4e-3, 0.0))]
    p1 = [draw(st.floats(4e-3, 6e-3))]
    p2 = [draw(st.floats(4e-3, 6e-3))]
    step = st.floats(1e-6, 1e-3)
    move = st.one_of(st.just(0.0), st.floats(1e-9, 1e-3))
    for _ in range(n - 1):
        x.append(x[-1] + draw(step))
        a, b = draw(move), draw(move)
        if a == 0.0 and b == 0.0:
            b = 2.5e-6
        p1.append(p1[-1] - a)
        p2.append(p2[-1] + b)
    return x, p1, p2


def _probe_points(x):
    """Evaluation points: the knots, their floating-point neighbours, and a dense grid."""
    probes = set(np.linspace(x[0], x[-1], 257).tolist())
    for v in x:
        probes.update((v, float(np.nextafter(v, -np.inf)), float(np.nextafter(v, np.inf))))
    return sorted(p for p in probes if x[0] <= p <= x[-1])


@settings(max_examples=200, deadline=None)
@given(monotone_points())
def test_interpolant_passes_through_the_points_and_is_monotone(points):
    x, p1, p2 = points
    table = OpenLoopTable.from_points(x, p1, p2, start_m=START)
    for xi, a, b in zip(x, p1, p2):
        assert table(xi) == (a, b)                       # exactly through the points
    probes = _probe_points(x)
    values = [table(v) for v in probes]
    for (a1, a2), (b1, b2) in zip(values, values[1:]):
        assert b1 <= a1 and b2 >= a2                     # monotone, exactly, in floats
    for v, (q1, q2) in zip(probes, values):
        i = min(np.searchsorted(x, v, side="right") - 1, len(x) - 2)
        assert p1[i + 1] <= q1 <= p1[i] and p2[i] <= q2 <= p2[i + 1]   # no overshoot
        assert math.isfinite(q1) and math.isfinite(q2)


def test_interpolation_is_linear_between_points():
    table = OpenLoopTable.from_points([-1e-3, 0.0, 2e-3], [5.3e-3, 5e-3, 4.4e-3],
                                      [4.7e-3, 5e-3, 5.5e-3], start_m=START)
    assert table(-0.5e-3) == pytest.approx((5.15e-3, 4.85e-3), rel=1e-14)
    assert table(0.5e-3) == pytest.approx((5e-3 - 0.15e-3, 5e-3 + 0.125e-3), rel=1e-14)
    assert table.range_m == (-1e-3, 2e-3)
    assert table.contains(2e-3) and not table.contains(2.0001e-3)
    assert not table.contains(float("nan"))
    assert table.clamp(5e-3) == 2e-3 and table.clamp(-5e-3) == -1e-3


def test_outside_the_calibrated_range_is_refused():
    table = OpenLoopTable.from_points([-1e-3, 0.0, 2e-3], [5.3e-3, 5e-3, 4.4e-3],
                                      [4.7e-3, 5e-3, 5.5e-3], start_m=START)
    msg = (r"x\* = {} is not allowed: expected {}a position in the open-loop table's "
           r"calibrated range \[-0.001, 0.002\] m \(the table does not extrapolate")
    with pytest.raises(ParameterError, match=msg.format("0.0021", "")):
        table(2.1e-3)
    with pytest.raises(ParameterError, match=msg.format("-0.0011", "")):
        table(-1.1e-3)
    # not finite: bellowpair.model.validate.real says so first
    with pytest.raises(ParameterError, match=msg.format("nan", "a finite real number ")):
        table(float("nan"))
    with pytest.raises(ParameterError, match=msg.format("inf", "a finite real number ")):
        table(float("inf"))


def test_non_monotone_points_are_refused():
    ok = dict(x_m=[-1e-3, 0.0, 1e-3], p1_m=[5.3e-3, 5e-3, 4.7e-3], p2_m=[4.7e-3, 5e-3, 5.3e-3])

    def make(**changes):
        kw = {**ok, **changes}
        return OpenLoopTable.from_points(kw["x_m"], kw["p1_m"], kw["p2_m"], start_m=START)

    make()
    with pytest.raises(ParameterError, match=r"OpenLoopTable.x_m\[2\] = 0.0 is not allowed: "
                                             r"expected > x_m\[1\] = 0.0 m: the positions must "
                                             r"strictly increase"):
        make(x_m=[-1e-3, 0.0, 0.0])
    with pytest.raises(ParameterError, match=r"OpenLoopTable.x_m\[1\] = -0.002 is not allowed"):
        make(x_m=[-1e-3, -2e-3, 1e-3])
    with pytest.raises(ParameterError, match=r"OpenLoopTable.p1_m\[2\] = 0.0051 is not "
                                             r"allowed: expected <= p1_m\[1\] = 0.005 m: "
                                             r"plunger 1 must not advance as x increases"):
        make(p1_m=[5.3e-3, 5e-3, 5.1e-3])
    with pytest.raises(ParameterError, match=r"OpenLoopTable.p2_m\[1\] = 0.0046 is not "
                                             r"allowed: expected >= p2_m\[0\] = 0.0047 m: "
                                             r"plunger 2 must not retract as x increases"):
        make(p2_m=[4.7e-3, 4.6e-3, 5.3e-3])
    with pytest.raises(ParameterError, match=r"OpenLoopTable point 2 = \(0.005, 0.005\) is not "
                                             r"allowed: expected a plunger pair other than "
                                             r"point 1's"):
        make(p1_m=[5.3e-3, 5e-3, 5e-3], p2_m=[4.7e-3, 5e-3, 5e-3])
    with pytest.raises(ParameterError, match=r"OpenLoopTable points = \(3, 2, 3\) is not "
                                             r"allowed: expected x_m, p1_m and p2_m of one "
                                             r"length >= 2"):
        make(p1_m=[5.3e-3, 5e-3])
    with pytest.raises(ParameterError, match=r"OpenLoopTable.p2_m\[0\] = nan is not allowed"):
        make(p2_m=[float("nan"), 5e-3, 5.3e-3])
    with pytest.raises(ParameterError, match=r"OpenLoopTable.x_m\[0\] = True is not allowed"):
        make(x_m=[True, 2.0, 3.0])
    with pytest.raises(ParameterError, match=r"OpenLoopTable.start_m = -0.001 is not allowed"):
        OpenLoopTable.from_points(ok["x_m"], ok["p1_m"], ok["p2_m"], start_m=-1e-3)
    with pytest.raises(ParameterError, match=r"OpenLoopTable.provenance = .* expected "
                                             r"JSON-serialisable data"):
        OpenLoopTable.from_points(ok["x_m"], ok["p1_m"], ok["p2_m"], start_m=START,
                                  provenance={"when": dt.datetime.now()})


def test_the_table_names_its_refusals_as_it_is_told():
    names = {"x_m": "t.x", "p1_m": "t.p1", "p2_m": "t.p2", "points": "t", "point": "t#",
             "start_m": "t.start", "provenance": "t.prov"}
    x, p1, p2 = [-1e-3, 0.0, 1e-3], [5.3e-3, 5e-3, 4.7e-3], [4.7e-3, 5e-3, 5.3e-3]
    with pytest.raises(ParameterError, match=r"^t.x\[2\] = 0.0 is not allowed"):
        OpenLoopTable([-1e-3, 0.0, 0.0], p1, p2, START, names=names)
    with pytest.raises(ParameterError, match=r"^t.p1\[0\] = 'a' is not allowed"):
        OpenLoopTable(x, ["a", 5e-3, 4.7e-3], p2, START, names=names)
    with pytest.raises(ParameterError, match=r"^t#2 = \(0.005, 0.005\) is not allowed"):
        OpenLoopTable(x, [5.3e-3, 5e-3, 5e-3], [4.7e-3, 5e-3, 5e-3], START, names=names)
    with pytest.raises(ParameterError, match=r"^t.start = 0 is not allowed"):
        OpenLoopTable(x, p1, p2, 0, names=names)
    with pytest.raises(ParameterError, match=r"^t.prov = 1 is not allowed: expected a dict"):
        OpenLoopTable(x, p1, p2, START, 1, names=names)
    # The names are not part of the table.
    assert OpenLoopTable(x, p1, p2, START, names=names) == OpenLoopTable(x, p1, p2, START)
    assert "names" not in {f.name for f in dataclasses.fields(OpenLoopTable)}


@settings(max_examples=60, deadline=None)
@given(points=monotone_points(), note=st.text(max_size=20))
def test_save_load_round_trips_values_and_bytes(tmp_path_factory, points, note):
    x, p1, p2 = points
    table = OpenLoopTable.from_points(x, p1, p2, start_m=START + 1e-19,
                                      provenance={"note": note, "levels": (0.1 + 0.2, 1 / 3)})
    path = tmp_path_factory.mktemp("rt") / "table.json"
    assert table.save(path) == path
    first = path.read_bytes()
    back = OpenLoopTable.load(path)
    assert back == table
    assert back.x_m == table.x_m and back.p1_m == table.p1_m and back.p2_m == table.p2_m
    assert back.start_m == START + 1e-19
    assert back.provenance == {"note": note, "levels": [0.1 + 0.2, 1 / 3]}
    back.save(path)
    assert path.read_bytes() == first
    assert first.decode() == table.to_json()


def test_saved_file_has_format_units_points_and_provenance(tmp_path):
    table = OpenLoopTable.from_points([-1e-3, 1e-3], [5.3e-3, 4.7e-3], [4.7e-3, 5.3e-3],
                                      start_m=START, provenance={"load": "no load"})
    data = json.loads(table.save(tmp_path / "t.json").read_text())
    assert data == {"format": TABLE_FORMAT, "format_version": 1, "units": TABLE_UNITS,
                    "start_m": START,
                    "points": {"x_m": [-1e-3, 1e-3], "p1_m": [5.3e-3, 4.7e-3],
                               "p2_m": [4.7e-3, 5.3e-3]},
                    "provenance": {"load": "no load"}}
    assert not (tmp_path / "t.json.tmp").exists()


def test_load_refuses_bad_files(tmp_path):
    table = OpenLoopTable.from_points([-1e-3, 0.0, 1e-3], [5.3e-3, 5e-3, 4.7e-3],
                                      [4.7e-3, 5e-3, 5.3e-3], start_m=START)
    good = table.to_dict()
    path = tmp_path / "bad.json"

    def load_with(data, raw=None):
        path.write_text(raw if raw is not None else json.dumps(data))
        return OpenLoopTable.load(path)

    where = str(path).replace(".", r"\.")
    with pytest.raises(ParameterError, match=rf"{where}: points.x_m\[2\] = -0.0005 is not "
                                             r"allowed: expected > x_m\[1\] = 0.0 m"):
        load_with({**good, "points": {**good["points"], "x_m": [-1e-3, 0.0, -0.5e-3]}})
    with pytest.raises(ParameterError, match=rf"{where}: format = 'other' is not allowed"):
        load_with({**good, "format": "other"})
    with pytest.raises(ParameterError, match=rf"{where}: format_version = 2 is not allowed"):
        load_with({**good, "format_version": 2})
    with pytest.raises(ParameterError, match=rf"{where}: units = .* expected exactly"):
        load_with({**good, "units": {**good["units"], "x_m": "mm"}})
    with pytest.raises(ParameterError, match=rf"{where}: start_m = None is not allowed: "
                                             r"expected a value \(required key missing\)"):
        load_with({k: v for k, v in good.items() if k != "start_m"})
    with pytest.raises(ParameterError, match=rf"{where}: extra = 1 is not allowed: expected "
                                             r"one of the keys .* \(unknown key 'extra'\)"):
        load_with({**good, "extra": 1})
    with pytest.raises(ParameterError, match=rf"{where}: points = .* expected an object "
                                             r"with exactly x_m, p1_m, p2_m"):
        load_with({**good, "points": {"x_m": [0.0, 1.0]}})
    with pytest.raises(ParameterError, match=rf"{where}: start_m = 'five' is not allowed"):
        load_with({**good, "start_m": "five"})
    # Every refusal of the points names the file's keys (the table is told the names; no
    # error is renamed afterwards).
    with pytest.raises(ParameterError, match=rf"^{where}: points = \(3, 2, 3\) is not allowed: "
                                             r"expected x_m, p1_m and p2_m of one length"):
        load_with({**good, "points": {**good["points"], "p1_m": [5.3e-3, 5e-3]}})
    with pytest.raises(ParameterError, match=rf"^{where}: points, point 2 = \(0.005, 0.005\) "
                                             r"is not allowed: expected a plunger pair"):
        load_with({**good, "points": {**good["points"], "p1_m": [5.3e-3, 5e-3, 5e-3],
                                      "p2_m": [4.7e-3, 5e-3, 5e-3]}})
    with pytest.raises(ParameterError, match=rf"^{where}: points.p2_m\[1\] = True is not "
                                             r"allowed: expected a real number"):
        load_with({**good, "points": {**good["points"], "p2_m": [4.7e-3, True, 5.3e-3]}})
    with pytest.raises(ParameterError, match=rf"^{where}: start_m = -1 is not allowed: "
                                             r"expected > 0 m from step zero"):
        load_with({**good, "start_m": -1})
    with pytest.raises(ParameterError, match=r"open-loop table = .* expected valid JSON"):
        load_with(None, raw='{"format": NaN}')
    with pytest.raises(ParameterError, match=r"open-loop table = .* expected valid JSON"):
        load_with(None, raw="{")
    with pytest.raises(ParameterError, match=r"open-loop table = .*missing.json' is not "
                                             r"allowed: expected a readable UTF-8 file"):
        OpenLoopTable.load(tmp_path / "missing.json")


# ============================================================ the controller


@pytest.fixture
def table():
    return OpenLoopTable.from_points([-2e-3, -1e-3, 0.0, 1e-3, 2e-3],
                                     [5.8e-3, 5.35e-3, 5e-3, 4.7e-3, 4.45e-3],
                                     [4.55e-3, 4.72e-3, 5e-3, 5.4e-3, 5.9e-3], start_m=START,
                                     provenance={"sweep": {"syringe_area_m2": S}})


def test_controller_outputs_are_the_table_and_finite_over_the_whole_range(table):
    ctrl = OpenLoopController(table)
    assert isinstance(ctrl, LoopController) and ctrl.name == "open_loop"
    assert ctrl.syringe_area_m2 == S                       # from the table's sweep
    ctrl.reset(control_input(0.0, 0.0))
    period = 1 / RATE_HZ
    last = (START, START)
    for k, x_star in enumerate(np.linspace(-2e-3, 2e-3, 801)):
        out = ctrl.step(control_input(k * period, period if k else 0.0, x_star=float(x_star)))
        assert out.non_finite() is None
        assert out.plunger_target_m == table(float(x_star))
        assert out.F_hat_n == 0.0 and out.F_tilde_n == 0.0
        if k == 0:
            assert (out.U1_m3ps, out.U2_m3ps) == (0.0, 0.0)
        else:
            assert out.U1_m3ps == pytest.approx(S * (out.plunger_target_m[0] - last[0]) / period,
                                                rel=1e-12)
            assert out.U2_m3ps == pytest.approx(S * (out.plunger_target_m[1] - last[1]) / period,
                                                rel=1e-12)
        last = out.plunger_target_m
    # A setpoint step: the whole move at once (the paper's open-loop response).
    out = ctrl.step(control_input(1000.0, period, x_star=-2e-3))
    assert out.plunger_target_m == (5.8e-3, 4.55e-3)
    assert out.U1_m3ps == pytest.approx(S * (5.8e-3 - 4.45e-3) / period, rel=1e-12)
    assert ctrl.clamped_cycles == 0


def test_controller_out_of_range_raises_or_clamps(table):
    ctrl = OpenLoopController(table, syringe_area_m2=S)
    ctrl.reset(control_input(0.0, 0.0))
    with pytest.raises(ParameterError, match=r"x\* = 0.0025 is not allowed: expected a position "
                                             r"in the open-loop table's calibrated range "
                                             r"\[-0.002, 0.002\] m"):
        ctrl.step(control_input(0.0, 0.0, x_star=2.5e-3))
    clamp = OpenLoopController(table, syringe_area_m2=S, out_of_range="clamp")
    clamp.reset(control_input(0.0, 0.0))
    assert clamp.step(control_input(0.0, 0.0, x_star=2.5e-3)).plunger_target_m == (4.45e-3, 5.9e-3)
    assert clamp.step(control_input(0.05, 0.05, x_star=-9e-3)).plunger_target_m == (5.8e-3, 4.55e-3)
    assert clamp.step(control_input(0.1, 0.05, x_star=1e-3)).plunger_target_m == (4.7e-3, 5.4e-3)
    assert clamp.clamped_cycles == 2
    with pytest.raises(ParameterError, match=r"x\* = nan is not allowed"):
        clamp.step(control_input(0.15, 0.05, x_star=float("nan")))
    with pytest.raises(ParameterError, match=r"out_of_range = 'extrapolate' is not allowed: "
                                             r"expected one of 'raise', 'clamp'"):
        OpenLoopController(table, out_of_range="extrapolate")


def test_controller_checks_a_schedule_before_the_run(table):
    ctrl = OpenLoopController(table)
    ctrl.check_setpoints(SetpointSchedule.parse("0:0.001,30:-0.002,60:0", ramp_s=2.0))
    ctrl.check_setpoints([0.0, 2e-3])
    with pytest.raises(ParameterError, match=r"x\* = -0.003 is not allowed: expected a position "
                                             r"in the open-loop table's calibrated range"):
        ctrl.check_setpoints(SetpointSchedule.parse("0:0.001,30:-0.003"))


def test_controller_refuses_another_start_and_a_missing_area(table):
    ctrl = OpenLoopController(table)
    with pytest.raises(ParameterError, match=r"plunger 1 position at the start of open-loop "
                                             r"control = 0.0051 is not allowed: expected the "
                                             r"table's start_m = 0.005 m within 1e-05 m"):
        ctrl.reset(control_input(0.0, 0.0, plungers=(5.1e-3, START)))
    bare = OpenLoopTable.from_points(table.x_m, table.p1_m, table.p2_m, start_m=START)
    with pytest.raises(ParameterError, match=r"syringe_area_m2 = None is not allowed: expected "
                                             r"the syringe cross-section in m\^2"):
        OpenLoopController(bare)
    assert OpenLoopController(bare, syringe_area_m2=S).syringe_area_m2 == S
    with pytest.raises(ParameterError, match=r"table = .* expected an OpenLoopTable"):
        OpenLoopController({"x_m": [0.0]})


# ============================================================ on the emulator's plant


def run_on_plant(rig, ctrl, x_star, duration_s, log=None, v_max_steps_per_s=2000.0):
    """The host loop's cycle on the emulator's physics: the controller's targets through
    the real StepAccumulator; each plunger moves towards its whole-step target at constant
    velocity over the cycle, at most at the firmware's step rate."""
    period = 1 / RATE_HZ
    acc = [StepAccumulator(SPM, 10, 16000, initial_steps=round(START * SPM)) for _ in (1, 2)]
    steps = [START * SPM, START * SPM]
    last = (START, START)
    x, _, P1, P2 = rig.state
    ctrl.reset(control_input(0.0, 0.0, x=x, x_star=x_star(0.0)))
    k = 0
    while k * period < duration_s:
        t = k * period
        x, _, P1, P2 = rig.state
        inp = ControlInput(t, period if k else 0.0, x, 0.0, P1, P2, x_star(t),
                           tuple(s / SPM for s in steps), last)
        out = ctrl.step(inp)
        cmds = [a.to_target(p) for a, p in zip(acc, out.plunger_target_m)]
        if log is not None:
            row = zero_row(log, t=t, x=x, x_star=x_star(t), P1=P1, P2=P2, U1=out.U1_m3ps,
                           U2=out.U2_m3ps, steps1_target=cmds[0].steps,
                       steps2_target=cmds[1].steps, steps1=round(steps[0]),
                       steps2=round(steps[1]), period=period)
            row.update(ctrl.log_values(t))
            log.write(row)
        v = [max(-v_max_steps_per_s, min(v_max_steps_per_s, (c.steps - s) / period))
             for c, s in zip(cmds, steps)]
        rig.advance(period, v[0] / SPM, v[1] / SPM)
        steps = [s + vi * period for s, vi in zip(steps, v)]
        last = out.plunger_target_m
        k += 1
    return rig.state


def test_calibrate_then_run_open_loop_on_the_emulator_plant(tmp_path):
    """The whole baseline on the compiled plant: a sweep, its table, open-loop setpoints
    (ramped, as a schedule's ramp_s gives) reached up to the table's interpolation and the
    steps' rounding; a hanging mass then shifts the payload towards -x, uncorrected."""
    levels = [i * 0.2e-3 for i in range(-8, 9)]     # d in [-1.6, 1.6] mm, once each
    sweep = SweepController(levels, 1.0, start_m=START, syringe_area_m2=S, ramp_s=0.5,
                            phys=COMPLIANT)
    with RunLog(tmp_path / "cal.csv", sweep.log_columns) as log:
        run_on_plant(RigPhysics(phys=COMPLIANT, dt_s=1e-4), sweep, lambda t: 0.0,
                     sweep.duration_s, log)
    table = table_from_log(tmp_path / "cal.csv", sweep, steps_per_m=SPM, load="no load")
    assert len(table.x_m) == 17 and table.provenance["dropped"] == []
    for x, xm in zip(table.x_m, sorted(sweep.x_model_m)):
        assert x == pytest.approx(xm, abs=5e-6)     # plant = model: the model's positions

    geometry = Geometry(COMPLIANT)
    for x_star in (1e-3, -1.5e-3, 2.2e-3, 0.3e-3):
        ramp = (lambda x_star: lambda t: x_star * min(t / 2.0, 1.0))(x_star)
        x, _, P1, P2 = run_on_plant(RigPhysics(phys=COMPLIANT, dt_s=1e-4),
                                    OpenLoopController(table), ramp, 4.0)
        # Interpolation: where the commanded difference p2 - p1 puts the model's payload;
        # rounding: each plunger within half a step, so p2 - p1 within one step.
        p1, p2 = table(x_star)
        x_interp = consistent_x(COMPLIANT, p2 - p1)
        _, _, _, A1, A2 = geometry.eval(x_star)
        rounding = (1 / SPM) * S / (A2 - A1)
        assert abs(x - x_star) <= abs(x_interp - x_star) + rounding, x_star
        assert max(abs(P1), abs(P2)) < 0.5e5

        x_loaded = run_on_plant(RigPhysics(phys=COMPLIANT, dt_s=1e-4,
                                           load=Load.hanging_mass(0.1)),
                                OpenLoopController(table), ramp, 4.0)[0]
        assert x_loaded < x - 0.2e-6                # open loop: the load's shift stays


# ============================================================ N plungers, the model, old files

from bellowpair.firmware_host.config import load_config  # noqa: E402
from bellowpair.firmware_host.loop import HostLoop  # noqa: E402
from bellowpair.firmware_host.openloop import (LEGACY_FORMAT_VERSION,  # noqa: E402
                                               TABLE_FORMAT_VERSION, table_units)
from bellowpair.firmware_host.sweep import model_record  # noqa: E402
from bellowpair.model.modelfile import PAPER_MODEL, load_model  # noqa: E402

EXAMPLES = PAPER_MODEL.parent / "examples"
THREE = load_model(EXAMPLES / "three_on_one_axis.toml")
PISTONS = load_model(EXAMPLES / "piston_pair.toml")
PAPER = load_model(PAPER_MODEL)

#: A pair's table as `bellowpair calibrate` wrote it before N actuators (format 1, no model
#: record), byte for byte (provenance shortened).
OLD_PAIR_TABLE = """{
  "format": "bellowpair.openloop_table",
  "format_version": 1,
  "points": {
    "p1_m": [
      0.0008318392299997064,
      0.0005,
      3.1839229999715106e-05
    ],
    "p2_m": [
      3.1839229999715106e-05,
      0.0005,
      0.0008318392299997064
    ],
    "x_m": [
      -0.001422386113890591,
      5.047779635023341e-07,
      0.0014241499816847396
    ]
  },
  "provenance": {
    "load": "no load (emulated rig)",
    "sweep": {
      "split": "geometry",
      "syringe_area_m2": 0.0005725552611167398
    }
  },
  "start_m": 0.0005,
  "units": {
    "p1_m": "m (plunger 1 from the firmware's step zero)",
    "p2_m": "m (plunger 2 from the firmware's step zero)",
    "start_m": "m (both plungers at the pre-filled start, from the firmware's step zero)",
    "x_m": "m (payload position, as the host loop measures it)"
  }
}
"""


def _three_table(**changes):
    kw = dict(p_m=[[4.8e-3, 5e-3, 5.2e-3], [4.7e-3, 5e-3, 5.3e-3], [5.4e-3, 5e-3, 4.6e-3]],
              start_m=START, provenance={"sweep": {"syringe_area_m2": S}},
              model=model_record(THREE))
    kw.update(changes)
    return OpenLoopTable.from_points([-1e-3, 0.0, 1e-3], **kw)


def test_a_table_of_three_plungers_follows_the_signs_of_its_model(tmp_path):
    table = _three_table()
    assert table.n_actuators == 3 and table.actuator_names == ("AAA", "BBB", "CCC")
    assert table.directions == (1, 1, -1)
    assert table(0.5e-3) == pytest.approx((5.1e-3, 5.15e-3, 4.8e-3), rel=1e-14)
    assert table(1e-3) == (5.2e-3, 5.3e-3, 4.6e-3) and table.p3_m == (5.4e-3, 5e-3, 4.6e-3)
    # Each column must move the way its actuator's area says.
    with pytest.raises(ParameterError, match=r"^OpenLoopTable.p3_m\[1\] = 0.0055 is not "
                                             r"allowed: expected <= p3_m\[0\] = 0.0054 m: "
                                             r"plunger 3 must not advance as x increases "
                                             r"\(filling actuator 3 \(CCC\) moves the payload "
                                             r"towards -x\)$"):
        _three_table(p_m=[[4.8e-3, 5e-3, 5.2e-3], [4.7e-3, 5e-3, 5.3e-3],
                          [5.4e-3, 5.5e-3, 4.6e-3]])
    with pytest.raises(ParameterError, match=r"^OpenLoopTable.p1_m\[2\] = 0.0049 is not "
                                             r"allowed: expected >= p1_m\[1\] = 0.005 m: "
                                             r"plunger 1 must not retract as x increases "
                                             r"\(filling actuator 1 \(AAA\) moves the payload "
                                             r"towards \+x\)$"):
        _three_table(p_m=[[4.8e-3, 5e-3, 4.9e-3], [4.7e-3, 5e-3, 5.3e-3],
                          [5.4e-3, 5e-3, 4.6e-3]])
    with pytest.raises(ParameterError, match=r"OpenLoopTable point 2 = \(0.005, 0.005, 0.005\) "
                                             r"is not allowed: expected plunger positions "
                                             r"other than point 1's"):
        _three_table(p_m=[[4.8e-3, 5e-3, 5e-3], [4.7e-3, 5e-3, 5e-3], [5.4e-3, 5e-3, 5e-3]])
    with pytest.raises(ParameterError, match=r"OpenLoopTable points = '2 plunger column\(s\)' "
                                             r"is not allowed: expected 3 \(one per actuator "
                                             r"of the model three_pistons"):
        _three_table(p_m=[[4.8e-3, 5e-3, 5.2e-3], [4.7e-3, 5e-3, 5.3e-3]])
    with pytest.raises(ParameterError, match=r"OpenLoopTable.model = None is not allowed: "
                                             r"expected the model the table was calibrated "
                                             r"on \(a table of 3 plungers needs its model "
                                             r"record"):
        _three_table(model=None)
    with pytest.raises(ParameterError, match=r"OpenLoopTable.model.area_signs = \[1, 0, -1\] "
                                             r"is not allowed"):
        _three_table(model={**model_record(THREE), "area_signs": [1, 0, -1]})
    # Saved as format 2 with its model record, N columns and N units; loaded back exactly.
    path = table.save(tmp_path / "three.json")
    data = json.loads(path.read_text())
    assert data["format_version"] == TABLE_FORMAT_VERSION == 2
    assert data["model"] == {"name": "three_pistons", "sha256": THREE.sha256,
                             "n_actuators": 3, "actuators": ["AAA", "BBB", "CCC"],
                             "area_signs": [1, 1, -1]}
    assert sorted(data["points"]) == ["p1_m", "p2_m", "p3_m", "x_m"]
    assert data["units"] == table_units(3) and "p3_m" in data["units"]
    back = OpenLoopTable.load(path, model=THREE)
    assert back == table and path.read_text() == back.to_json()


def test_a_table_is_refused_on_a_rig_of_another_model_or_another_n(tmp_path):
    path = _three_table().save(tmp_path / "three.json")
    where = str(path).replace(".", r"\.")
    with pytest.raises(ParameterError) as info:
        OpenLoopTable.load(path, model=PISTONS)
    message = str(info.value)
    assert "\n" not in message
    assert re.match(rf"open-loop table {where} model = 'three_pistons \(3 actuators: AAA, "
                    rf"BBB, CCC; sha256 {THREE.sha256[:12]}\.\.\.\)' is not allowed: expected "
                    rf"the rig's model piston_pair \(2 actuators: PSH, PUL; sha256 "
                    rf"{PISTONS.sha256[:12]}\.\.\.\): a table holds only on the model it was "
                    r"calibrated on", message), message
    # Another model of the same N (the same pair of names, even) is refused too.
    cylinders = load_model(EXAMPLES / "cylinders.toml")
    pair = OpenLoopTable.from_points([-1e-3, 1e-3], [5.3e-3, 4.7e-3], [4.7e-3, 5.3e-3],
                                     start_m=START, model=model_record(PAPER))
    pair.check_model(PAPER)
    with pytest.raises(ParameterError, match=r"^open-loop table model = 'paper_bellows .*' is "
                                             r"not allowed: expected the rig's model "
                                             r"cylinder_pair \(2 actuators: LHS, RHS"):
        pair.check_model(cylinders)
    # The controller drives the table's N plungers and refuses another model up front.
    ctrl = OpenLoopController(_three_table(), model=THREE)
    assert ctrl.n_actuators == 3
    ctrl.reset(ControlInput(0.0, 0.0, 0.0, 0.0, P_pa=(0.0,) * 3, x_star_m=0.0,
                            plunger_m=(START,) * 3, plunger_target_m=(START,) * 3))
    out = ctrl.step(ControlInput(0.05, 0.05, 0.0, 0.0, P_pa=(0.0,) * 3, x_star_m=1e-3,
                                 plunger_m=(START,) * 3, plunger_target_m=(START,) * 3))
    assert out.plunger_target_m == (5.2e-3, 5.3e-3, 4.6e-3) and out.n_actuators == 3
    assert out.U3_m3ps == pytest.approx(S * (4.6e-3 - START) / 0.05, rel=1e-12)
    with pytest.raises(ParameterError, match=r"open-loop table model = 'three_pistons"):
        OpenLoopController(_three_table(), model=PISTONS)


@pytest.mark.slow  # the first RigConfig checks the tuning
def test_the_host_loop_refuses_a_table_of_another_n_or_model_before_anything_moves(repo):
    pair_rig = load_config(repo / "firmware_host" / "rig_emulated.toml")
    three = OpenLoopController(_three_table())
    with pytest.raises(ParameterError, match=r"^controller open_loop actuators = 3 is not "
                                             r"allowed: expected 2, the actuators of the rig's "
                                             r"model paper_bellows \(LHS, RHS\)$"):
        HostLoop.check_controller(pair_rig, three, SetpointSchedule.constant(0.0))
    start = pair_rig.syringe.start_steps / pair_rig.steps_per_m
    other = OpenLoopController(OpenLoopTable.from_points(
        [-1e-3, 1e-3], [start + 1e-4, start - 1e-4], [start - 1e-4, start + 1e-4],
        start_m=start, provenance={"sweep": {"syringe_area_m2": S}},
        model=model_record(load_model(EXAMPLES / "cylinders.toml"))))
    with pytest.raises(ParameterError, match=r"^open-loop table model = 'cylinder_pair .*' is "
                                             r"not allowed: expected the rig's model "
                                             r"paper_bellows"):
        HostLoop.check_controller(pair_rig, other, SetpointSchedule.constant(0.0))


def test_a_pair_table_written_before_n_actuators_still_loads(tmp_path):
    path = tmp_path / "old.json"
    path.write_text(OLD_PAIR_TABLE)
    table = OpenLoopTable.load(path, model=PAPER)
    assert table.model is None and table.n_actuators == 2 and table.directions == (-1, 1)
    assert table.p1_m[0] == 0.0008318392299997064 and table.x_m[1] == 5.047779635023341e-07
    assert table(0.0) == pytest.approx((0.0005, 0.0005), abs=2e-7)
    assert path.read_text() == table.to_json()          # written back byte for byte, format 1
    assert json.loads(table.to_json())["format_version"] == LEGACY_FORMAT_VERSION == 1
    # On any pair with the paper's signs, as before; refused, in one line, elsewhere.
    table.check_model(load_model(EXAMPLES / "cylinders.toml"))
    OpenLoopController(table, model=PAPER)
    for model, why in ((PISTONS, r"piston_pair \(2 actuators: PSH, PUL"),
                       (THREE, r"three_pistons \(3 actuators: AAA, BBB, CCC")):
        with pytest.raises(ParameterError, match=r"^open-loop table .*old.json model = 'none "
                                                 r"recorded \(format 1, from before N "
                                                 r"actuators: a pair of 2 plungers, A1 < 0 < "
                                                 r"A2\)' is "
                                                 rf"not allowed: expected the rig's model {why}"):
            OpenLoopTable.load(path, model=model)
    # The versions and the model record go together.
    data = json.loads(OLD_PAIR_TABLE)
    path.write_text(json.dumps({**data, "model": model_record(PAPER)}))
    with pytest.raises(ParameterError, match=r"old.json: model = .* is not allowed: expected "
                                             r"absent from a format_version 1 table"):
        OpenLoopTable.load(path)
    path.write_text(json.dumps({**data, "format_version": 3}))
    with pytest.raises(ParameterError, match=r"old.json: format_version = 3 is not allowed: "
                                             r"expected 2 \(or 1, a pair's table without a "
                                             r"model record\)"):
        OpenLoopTable.load(path)
