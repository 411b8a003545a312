"""firmware_host.openloop: the calibration sweep, the open-loop table (monotone, exact
round trip, refusals) built from real run logs, and the open-loop controller, including a
calibration and open-loop run on the emulator's compiled plant."""

import datetime as dt
import hashlib
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

import bellowpair
from bellowpair.compiled import Geometry
from bellowpair.firmware_host.config import load_config
from bellowpair.firmware_host.controllers import ControlInput, LoopController
from bellowpair.firmware_host.openloop import (TABLE_FORMAT, TABLE_UNITS, OpenLoopController,
                                               OpenLoopTable, SweepController,
                                               staircase_levels, table_from_log)
from bellowpair.firmware_host.emulator.physics import Load, RigPhysics
from bellowpair.firmware_host.runlog import RunLog
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.firmware_host.steps import StepAccumulator
from bellowpair.model import EnvelopeError, PhysicalParams
from bellowpair.model.errors import ParameterError

S = math.pi * (27e-3 / 2) ** 2     # the paper's syringes, ID 27 mm [m^2]
SPM = 400e3                        # newer firmware: 400 steps/mm
START = 5e-3                       # 2000 steps from step zero
RATE_HZ = 20.84                    # the experiments' loop rate
COMPLIANT = PhysicalParams().replace(Gamma0=2e7)   # water plus tubing, as the emulator tests


def _input(t, dt_s, *, x=0.0, x_star=0.0, plungers=(START, START), P=(0.0, 0.0)):
    return ControlInput(t, dt_s, x, 0.0, P[0], P[1], x_star, tuple(plungers),
                        tuple(plungers))


def _row(log, **values):
    row = dict.fromkeys(log.columns, 0.0)
    for c in ("steps1_target", "steps2_target", "steps1", "steps2", "p1_raw_dmbar",
              "p2_raw_dmbar", "millis1_ms", "millis2_ms"):
        row[c] = 0
    row.update(values)
    return row


# ============================================================ eq. (3), independently


def _volumes(phys, x):
    """V1, V2 of eq. (3) written out here (not the compiled code)."""
    def V(s):
        return phys.K0 * (2 / 3 - s / (2 * phys.L0)) * math.sqrt(6 * s / phys.L0) + phys.V0
    return V(phys.x_M - x - phys.x0), V(x + phys.x0)


def _consistent_x(phys, d):
    """The x at which plunger displacements with difference d fill both actuators
    exactly (eq. 3, incompressible)."""
    V10, V20 = _volumes(phys, 0.0)

    def D(x):
        V1, V2 = _volumes(phys, x)
        return ((V2 - V20) - (V1 - V10)) / S - d
    return brentq(D, -phys.x0 * (1 - 1e-9), (phys.x_M - phys.x0) * (1 - 1e-9), xtol=1e-16)


# ============================================================ the sweep


def test_staircase_levels_go_up_and_down_on_both_sides():
    levels = staircase_levels(1.2e-3, 3)
    a, b, c = 0.4e-3, 0.8e-3, 1.2e-3
    assert levels == [0.0, a, b, c, b, a, 0.0, -a, -b, -c, -b, -a, 0.0]
    assert levels[1] == levels[5] and levels[7] == -levels[1]  # repeated visits: equal floats
    with pytest.raises(ParameterError, match=r"n_per_side = 0 is not allowed: expected an "
                                             r"integer >= 1"):
        staircase_levels(1e-3, 0)
    with pytest.raises(ParameterError, match=r"d_max_m = -0.001 is not allowed"):
        staircase_levels(-1e-3, 2)


def test_sweep_timing_phases_and_targets():
    sweep = SweepController([1e-3, -1e-3], 2.0, start_m=START, syringe_area_m2=S,
                            settle_fraction=0.25, ramp_s=1.0, split="symmetric")
    assert sweep.period_s == 3.0 and sweep.duration_s == 6.0
    assert sweep.targets_m == ((START - 0.5e-3, START + 0.5e-3), (START + 0.5e-3, START - 0.5e-3))
    expect = {0.0: (0, "ramp"), 0.999: (0, "ramp"), 1.0: (0, "settle"), 1.499: (0, "settle"),
              1.5: (0, "steady"), 2.999: (0, "steady"), 3.0: (1, "ramp"), 3.999: (1, "ramp"),
              4.0: (1, "settle"), 4.5: (1, "steady"), 5.999: (1, "steady")}
    for t, (k, phase) in expect.items():
        got = sweep.level_at(t)
        assert (got.index, got.phase) == (k, phase), t
        assert got.d_m == sweep.levels_m[k] and (got.p1_m, got.p2_m) == sweep.targets_m[k]
        assert got.steady == (phase == "steady")
        assert sweep.log_values(t) == {"sweep_level": k, "sweep_steady": int(phase == "steady")}
    # Ramps move d linearly from the previous level (0 before the first).
    assert sweep.targets_at(0.5) == (START - 0.25e-3, START + 0.25e-3)
    assert sweep.targets_at(3.5) == (START, START)          # half way from +1 mm to -1 mm
    assert sweep.targets_at(3.75) == (START + 0.25e-3, START - 0.25e-3)
    assert sweep.targets_at(2.0) == sweep.targets_m[0]
    # After the sweep: no level, the last targets held.
    for t in (6.0, 100.0):
        assert sweep.level_at(t) is None
        assert sweep.targets_at(t) == sweep.targets_m[1]
        assert sweep.log_values(t) == {"sweep_level": -1, "sweep_steady": 0}
    with pytest.raises(ParameterError, match=r"t_s = -0.1 is not allowed: expected >= 0 s"):
        sweep.level_at(-0.1)
    with pytest.raises(ParameterError, match=r"t_s = nan is not allowed"):
        sweep.targets_at(float("nan"))


def test_sweep_steps_report_the_implied_flow_and_hold_each_level():
    sweep = SweepController(staircase_levels(1e-3, 2), 1.5, start_m=START, syringe_area_m2=S,
                            ramp_s=0.5)
    assert isinstance(sweep, LoopController) and sweep.name == "calibration_sweep"
    period = 1 / RATE_HZ
    sweep.reset(_input(0.0, 0.0))
    last = (START, START)
    moved = [0.0, 0.0]
    steady = {}
    k = 0
    while k * period < sweep.duration_s + 1.0:
        t = k * period
        out = sweep.step(_input(t, period if k else 0.0))
        p = out.plunger_target_m
        assert p == sweep.targets_at(t)
        assert out.F_hat_n == 0.0 and out.F_tilde_n == 0.0 and out.non_finite() is None
        if k == 0:
            assert (out.U1_m3ps, out.U2_m3ps) == (0.0, 0.0)
        else:
            assert out.U1_m3ps == pytest.approx(S * (p[0] - last[0]) / period, rel=1e-12)
            assert out.U2_m3ps == pytest.approx(S * (p[1] - last[1]) / period, rel=1e-12)
        moved[0] += out.U1_m3ps * (period if k else 0.0) / S
        moved[1] += out.U2_m3ps * (period if k else 0.0) / S
        phase = sweep.level_at(t)
        if phase is not None and phase.steady:
            steady.setdefault(phase.index, set()).add(p)
        last = p
        k += 1
    # The flows integrate to the plungers' travel (the sweep ends at d = 0: back at start).
    assert moved == pytest.approx([last[0] - START, last[1] - START], abs=1e-15)
    assert last == sweep.targets_m[-1] == (START, START)
    # Every level has steady rows, and during them the targets are the level's, constant.
    assert sorted(steady) == list(range(len(sweep.levels_m)))
    for index, seen in steady.items():
        assert seen == {sweep.targets_m[index]}


def test_geometry_split_follows_eq3_volumes():
    phys = PhysicalParams()
    sweep = SweepController(staircase_levels(2e-3, 4), 2.0, start_m=START, syringe_area_m2=S)
    V10, V20 = _volumes(phys, 0.0)
    for d, (p1, p2), x in zip(sweep.levels_m, sweep.targets_m, sweep.x_model_m):
        assert x == pytest.approx(_consistent_x(phys, d), abs=1e-12)
        V1, V2 = _volumes(phys, x)
        assert p1 - START == pytest.approx((V1 - V10) / S, rel=1e-9, abs=1e-15)
        assert p2 - START == pytest.approx((V2 - V20) / S, rel=1e-9, abs=1e-15)
        assert p2 - p1 == pytest.approx(d, abs=1e-15)
    # Filling 2 and emptying 1 moves +x: along increasing d, p1 falls and p2 rises.
    order = sorted(set(zip(sweep.levels_m, sweep.targets_m)))
    for (_, (a1, a2)), (_, (b1, b2)) in zip(order, order[1:]):
        assert b1 < a1 and b2 > a2
    # The symmetric split holds p1 + p2 constant; the consistent path draws fluid back.
    top = sweep.targets_m[sweep.levels_m.index(2e-3)]
    assert (top[0] + top[1]) / 2 < START - 100 / SPM   # more than 100 steps at 2 mm of d


def _ramp_on_plant(sweep, rig, t_end_s):
    """Move the plungers along the sweep's targets, each cycle at constant velocity (as the
    firmware spreads its steps), on the emulator's physics."""
    period = 1 / RATE_HZ
    last = sweep.targets_at(0.0)
    k = 1
    while k * period <= t_end_s:
        p = sweep.targets_at(k * period)
        rig.advance(period, (p[0] - last[0]) / period, (p[1] - last[1]) / period)
        last = p
        k += 1
    return rig.state


def test_geometry_split_keeps_the_pressures_near_zero_on_the_plant_and_symmetric_does_not():
    levels = [0.5e-3, -0.5e-3]
    geometry = SweepController(levels, 1.0, start_m=START, syringe_area_m2=S, ramp_s=1.0,
                               phys=COMPLIANT)
    symmetric = SweepController(levels, 1.0, start_m=START, syringe_area_m2=S, ramp_s=1.0,
                                split="symmetric")
    x, _, P1, P2 = _ramp_on_plant(geometry, RigPhysics(phys=COMPLIANT, dt_s=5e-5), 1.5)
    assert max(abs(P1), abs(P2)) < 0.01e5                 # < 10 mbar
    assert x == pytest.approx(geometry.x_model_m[0], abs=1e-7)
    x_s, _, P1_s, P2_s = _ramp_on_plant(symmetric, RigPhysics(phys=COMPLIANT, dt_s=5e-5), 1.5)
    assert min(P1_s, P2_s) > 0.5e5                         # both compressed by > 0.5 bar
    assert x_s < geometry.x_model_m[0] - 10e-6
    # With water the symmetric split over-pressures the pair; the consistent path does not.
    water = PhysicalParams()
    x_w, _, P1_w, P2_w = _ramp_on_plant(
        SweepController(levels, 1.0, start_m=START, syringe_area_m2=S, ramp_s=1.0),
        RigPhysics(phys=water), 1.5)
    assert max(abs(P1_w), abs(P2_w)) < 0.01e5
    with pytest.raises(EnvelopeError, match=r"P[12] = .* Pa is outside the validity envelope"):
        _ramp_on_plant(symmetric, RigPhysics(phys=water), 1.5)


def test_sweep_refuses_bad_parameters():
    kw = dict(start_m=START, syringe_area_m2=S)
    with pytest.raises(ParameterError, match=r"levels_m = \[0.0, 0.001\] is not allowed: "
                                             r"expected levels covering both signs of d"):
        SweepController([0.0, 1e-3], 1.0, **kw)
    with pytest.raises(ParameterError, match=r"levels_m\[1\] = nan is not allowed: expected a "
                                             r"finite displacement in m"):
        SweepController([1e-3, float("nan")], 1.0, **kw)
    with pytest.raises(ParameterError, match=r"levels_m\[0\] = 0.006 is not allowed: expected "
                                             r"in \(-0.00.*, 0.00.*\) m: the differential "
                                             r"displacement that keeps the nominal model's "
                                             r"payload inside its stroke"):
        SweepController([6e-3, -1e-3], 1.0, **kw)
    with pytest.raises(ParameterError, match=r"levels_m\[0\] = 0.001 is not allowed: expected "
                                             r"a level whose plunger 2 target \(0.0055 m\) lies "
                                             r"in plunger_range_m \[0.0, 0.0052\] m"):
        SweepController([1e-3, -1e-3], 1.0, split="symmetric", plunger_range_m=(0.0, 5.2e-3),
                        **kw)
    with pytest.raises(ParameterError, match=r"settle_fraction = 1.0 is not allowed: expected "
                                             r"in \[0, 1\)"):
        SweepController([1e-3, -1e-3], 1.0, settle_fraction=1.0, **kw)
    with pytest.raises(ParameterError, match=r"dwell_s = 0.0 is not allowed: expected > 0 s"):
        SweepController([1e-3, -1e-3], 0.0, **kw)
    with pytest.raises(ParameterError, match=r"split = 'half' is not allowed: expected one of "
                                             r"'geometry', 'symmetric'"):
        SweepController([1e-3, -1e-3], 1.0, split="half", **kw)
    with pytest.raises(ParameterError, match=r"phys = .* expected None with split = "
                                             r"'symmetric'"):
        SweepController([1e-3, -1e-3], 1.0, split="symmetric", phys=PhysicalParams(), **kw)
    with pytest.raises(ParameterError, match=r"syringe_area_m2 = 0 is not allowed"):
        SweepController([1e-3, -1e-3], 1.0, start_m=START, syringe_area_m2=0)


@pytest.mark.slow  # the first RigConfig checks the tuning (about 5 s)
def test_sweep_for_rig_takes_the_syringe_the_step_range_and_the_model(repo):
    config = load_config(repo / "firmware_host" / "rig_example.toml")
    sweep = SweepController.for_rig(config, [1e-3, -1e-3], 1.0, start_m=START)
    assert sweep.syringe_area_m2 == config.syringe_area_m2
    assert sweep.plunger_range_m == (10 / SPM, 2526 / SPM)  # the newer firmware's maxSteps
    assert sweep.phys == config.phys and sweep.split == "geometry"
    assert SweepController.for_rig(config, [1e-3, -1e-3], 1.0, start_m=START,
                                   split="symmetric").phys is None
    with pytest.raises(ParameterError, match=r"start_m = 1e-05 is not allowed: expected in "
                                             r"plunger_range_m \[2.5e-05, 0.006315\] m"):
        SweepController.for_rig(config, [1e-5, -1e-5], 1.0, start_m=1e-5)
    with pytest.raises(ParameterError, match=r"levels_m\[1\] = -0.002 is not allowed: "
                                             r"expected a level whose plunger 1 target"):
        SweepController.for_rig(config, [1e-3, -2e-3], 1.0, start_m=2526 / SPM - 0.5e-3)


def test_sweep_reset_refuses_a_start_away_from_start_m():
    sweep = SweepController([1e-3, -1e-3], 1.0, start_m=START, syringe_area_m2=S)
    sweep.reset(_input(0.0, 0.0, plungers=(START + 5e-6, START - 5e-6)))  # within 10 um
    with pytest.raises(ParameterError, match=r"plunger 2 position at the start of the sweep = "
                                             r"0.00498 is not allowed: expected start_m = "
                                             r"0.005 m within 1e-05 m"):
        sweep.reset(_input(0.0, 0.0, plungers=(START, START - 2e-5)))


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
    msg = (r"x\* = {} is not allowed: expected a position in the open-loop table's "
           r"calibrated range \[-0.001, 0.002\] m \(the table does not extrapolate")
    with pytest.raises(ParameterError, match=msg.format("0.0021")):
        table(2.1e-3)
    with pytest.raises(ParameterError, match=msg.format("-0.0011")):
        table(-1.1e-3)
    with pytest.raises(ParameterError, match=msg.format("nan")):
        table(float("nan"))
    with pytest.raises(ParameterError, match=msg.format("inf")):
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
    with pytest.raises(ParameterError, match=r"open-loop table = .* expected valid JSON"):
        load_with(None, raw='{"format": NaN}')
    with pytest.raises(ParameterError, match=r"open-loop table = .* expected valid JSON"):
        load_with(None, raw="{")
    with pytest.raises(ParameterError, match=r"open-loop table = .*missing.json' is not "
                                             r"allowed: expected a readable UTF-8 file"):
        OpenLoopTable.load(tmp_path / "missing.json")


# ============================================================ table_from_log on a synthetic plant

X_G, D_G = 3e-3, 1.5e-3            # g(d) = X tanh(d / D): x = +-2 mm at d = +-1.2 mm
NOISE_M = 5e-6                     # tracker noise (Gaussian)
LAG_S = 0.1                        # the payload's settling time constant


def g(d):
    return X_G * math.tanh(d / D_G)


def g_inv(x):
    return D_G * math.atanh(x / X_G)


def write_sweep_log(path, sweep, *, plant=None, rng, noise_m=NOISE_M, flags=True,
                    max_steps=16000, stop_s=None, metadata=None, edit_row=None):
    """Run ``sweep`` as the host loop would, on a synthetic plant ``x = plant(d, direction)``
    (``d``: the plungers' actual difference, lagging the commands; ``direction``: the sign
    of the last commanded move), logging every cycle with the real RunLog."""
    plant = plant or (lambda d, direction: g(d))
    period = 1 / RATE_HZ
    meta = {"syringe": {"steps_per_mm": SPM / 1e3}} if metadata is None else metadata
    log = RunLog(path, sweep.log_columns if flags else (), metadata=meta)
    acc = [StepAccumulator(SPM, 10, max_steps, initial_steps=round(START * SPM))
           for _ in (1, 2)]
    position = [START * SPM, START * SPM]       # actual plunger positions [steps]
    direction, last_d_cmd = 1.0, 0.0
    sweep.reset(_input(0.0, 0.0))
    k = 0
    while k * period < sweep.duration_s:
        t = k * period
        if stop_s is not None and t >= stop_s:
            log.close("SIGTERM")
            return log
        d_actual = (position[1] - position[0]) / SPM
        x = plant(d_actual, direction) + rng.normal(0.0, noise_m)
        out = sweep.step(_input(t, period if k else 0.0, x=x,
                                plungers=[p / SPM for p in position]))
        cmds = [a.to_target(p) for a, p in zip(acc, out.plunger_target_m)]
        row = _row(log, t=t, x=x, U1=out.U1_m3ps, U2=out.U2_m3ps, period=period,
                   steps1_target=cmds[0].steps, steps2_target=cmds[1].steps,
                   steps1=round(position[0]), steps2=round(position[1]))
        if flags:
            row.update(sweep.log_values(t))
        if edit_row is not None:
            edit_row(k, row)
        log.write(row)
        d_cmd = (cmds[1].steps - cmds[0].steps) / SPM
        if d_cmd != last_d_cmd:
            direction = math.copysign(1.0, d_cmd - last_d_cmd)
            last_d_cmd = d_cmd
        decay = math.exp(-period / LAG_S)
        position = [c.steps + (p - c.steps) * decay for c, p in zip(cmds, position)]
        k += 1
    log.close("completed")
    return log


@pytest.fixture
def sweep():
    return SweepController(staircase_levels(1.2e-3, 3), 2.0, start_m=START, syringe_area_m2=S,
                           ramp_s=1.0, settle_fraction=0.5)


def test_table_from_log_recovers_the_plant(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng)
    table = table_from_log(path, sweep, load="no load", rig_config={"source": "test"})
    distinct = sorted(set(sweep.levels_m))
    assert len(table.x_m) == len(distinct) == 7
    visits = table.provenance["visits"]
    n_min = min(v["rows"] for v in visits)
    assert n_min >= 20                                   # 1 s of steady rows at 20.84 Hz
    # Medians of n Gaussian samples: standard error sqrt(pi/2) sigma / sqrt(n); 6 of them.
    tol = 6 * math.sqrt(math.pi / 2) * NOISE_M / math.sqrt(n_min)
    for x, p1, p2, d in zip(table.x_m, table.p1_m, table.p2_m, distinct):
        assert abs(x - g(d)) < tol
        assert (p1, p2) == sweep.targets_m[sweep.levels_m.index(d)]
    # Between the points the table inverts g up to the noise and the linear interpolation:
    # |x error| <= max g' * (node error * max dg^-1/dx + h^2/8 max |d2 g^-1/dx2|).
    grid = np.linspace(table.x_m[0], table.x_m[-1], 2001)
    h = max(np.diff(table.x_m))
    inv1 = max(D_G / X_G / (1 - (v / X_G) ** 2) for v in grid)
    inv2 = max(abs(2 * D_G * v / X_G ** 3 / (1 - (v / X_G) ** 2) ** 2) for v in grid)
    bound = (X_G / D_G) * (tol * inv1 + h ** 2 / 8 * inv2)
    worst = max(abs(g(table(v)[1] - table(v)[0]) - v) for v in grid)
    assert worst <= bound
    assert table.provenance["dropped"] == []


def test_table_from_log_records_its_provenance_and_round_trips(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng)
    table = table_from_log(path, sweep, load="50 g on a pulley", rig_config={"source": "x"})
    prov = table.provenance
    assert prov["source_log"] == str(path.resolve())
    assert prov["source_log_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert prov["source_log_rows"] == sum(1 for _ in open(path)) - 1
    assert prov["log_end_reason"] == "completed"
    assert prov["log_metadata"] == {"syringe": {"steps_per_mm": 400.0}}
    assert prov["rig_config"] == {"source": "x"} and prov["load"] == "50 g on a pulley"
    assert prov["bellowpair_version"] == bellowpair.__version__
    created = dt.datetime.fromisoformat(prov["created_utc"])
    assert created.utcoffset() == dt.timedelta(0)
    assert abs(dt.datetime.now(dt.timezone.utc) - created) < dt.timedelta(minutes=5)
    assert prov["sweep"]["levels_m"] == list(sweep.levels_m)
    assert prov["sweep"]["split"] == "geometry" and prov["sweep"]["syringe_area_m2"] == S
    assert prov["analysis"]["steps_per_m"] == SPM      # from the log's metadata
    assert table.start_m == START
    saved = table.save(tmp_path / "table.json")
    assert OpenLoopTable.load(saved) == table


def test_table_from_log_without_flag_columns_uses_the_sweep_timing(tmp_path, sweep):
    with_flags, without = tmp_path / "a.csv", tmp_path / "b.csv"
    write_sweep_log(with_flags, sweep, rng=np.random.default_rng(7))
    write_sweep_log(without, sweep, rng=np.random.default_rng(7), flags=False)
    a = table_from_log(with_flags, sweep)
    b = table_from_log(without, sweep)
    assert (a.x_m, a.p1_m, a.p2_m) == (b.x_m, b.p1_m, b.p2_m)


def test_hysteresis_is_refused(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng, plant=lambda d, direction: g(d) + 0.1e-3 * direction)
    with pytest.raises(ParameterError, match=r"calibration levels 8, 10 \(d = -0.0008 m\) = "
                                             r"\{8: .*, 10: .*\} is not allowed: expected "
                                             r"positions that agree within hysteresis_tol_m = "
                                             r"5e-05 m \(they differ by 0.000"):
        table_from_log(path, sweep)
    # A tolerance above it accepts the mean of the two branches.
    table = table_from_log(path, sweep, hysteresis_tol_m=0.3e-3)
    assert len(table.x_m) == 7


def test_interior_non_monotone_data_is_refused(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    bump = lambda d, direction: g(d) + 1e-3 * math.exp(-((d - 0.4e-3) / 0.05e-3) ** 2)  # noqa
    write_sweep_log(path, sweep, rng=rng, plant=bump)
    with pytest.raises(ParameterError, match=r"calibration levels 2, 4 \(d = 0.0008 m\) = "
                                             r"0.0014.* is not allowed: expected a position "
                                             r"above x = 0.0017.* m of levels 1, 5 \(d = "
                                             r"0.0004 m\) by more than 3 standard errors"):
        table_from_log(path, sweep)


def test_a_saturated_end_is_dropped_with_its_reason_or_refused(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    stop = g(0.6e-3)                          # a stop between d = 0.4 mm and 0.8 mm
    write_sweep_log(path, sweep, rng=rng, plant=lambda d, direction: min(g(d), stop))
    table = table_from_log(path, sweep)
    dropped = table.provenance["dropped"]
    assert [item["d_m"] for item in dropped] == [sweep.levels_m[3], sweep.levels_m[2]]
    assert dropped[0]["levels"] == [3] and dropped[1]["levels"] == [2, 4]
    assert dropped[0]["reason"].startswith("saturated: x = ")
    assert "(a stop)" in dropped[0]["reason"]
    assert dropped[1]["reason"].startswith("first level of a saturated plateau")
    assert table.range_m[1] == pytest.approx(g(0.4e-3), abs=20e-6) and table.range_m[1] < stop
    assert len(table.x_m) == 5
    with pytest.raises(ParameterError, match=r"calibration level 3 \(d = 0.0012 m\) = .* is "
                                             r"not allowed: expected an unsaturated end of the "
                                             r"sweep; saturated: x = .* \(a stop\) "
                                             r"\(drop_saturated_ends is off\)"):
        table_from_log(path, sweep, drop_saturated_ends=False)


def test_clamped_plungers_at_the_ends_are_dropped(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    top = sweep.targets_m[3]                            # d = +1.2 mm: plunger 2 furthest in
    bottom = sweep.targets_m[9]                         # d = -1.2 mm: plunger 1 furthest in
    assert bottom[0] == pytest.approx(top[1], abs=1e-12)   # the pair is symmetric
    limit = round(top[1] * SPM) - 10                    # the pumps' max_steps 10 short
    assert limit > round(sweep.targets_m[2][1] * SPM) + 1
    write_sweep_log(path, sweep, rng=rng, max_steps=limit)
    table = table_from_log(path, sweep)
    high, low = table.provenance["dropped"]
    assert high["levels"] == [3] and low["levels"] == [9]
    assert high["reason"] == (f"saturated: plunger 2 did not reach its target: logged steps2 "
                              f"= {limit} vs {top[1] * SPM:.1f} steps ({top[1]!r} m)")
    assert low["reason"] == (f"saturated: plunger 1 did not reach its target: logged steps1 "
                             f"= {limit} vs {bottom[0] * SPM:.1f} steps ({bottom[0]!r} m)")
    assert len(table.x_m) == 5
    assert table.range_m == pytest.approx((g(-0.8e-3), g(0.8e-3)), abs=20e-6)


def test_a_swapped_sign_is_refused_with_a_hint(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng, plant=lambda d, direction: -g(d))
    with pytest.raises(ParameterError, match=r"calibration level 3 \(d = 0.0012 m\) = -0.00.* "
                                             r"expected a position above .* x falls as d = p2 - "
                                             r"p1 rises, .* position.sign or the pumps' sides "
                                             r"are swapped\?"):
        table_from_log(path, sweep)


def test_the_log_of_another_sweep_is_refused(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng)
    other = SweepController(sweep.levels_m, 1.5, start_m=START, syringe_area_m2=S, ramp_s=1.0)
    with pytest.raises(ParameterError, match=r"calibration log .*cal.csv line \d+ \(t = .* s\) "
                                             r"= \{'sweep_level': \d+, 'sweep_steady': \d\} is "
                                             r"not allowed: expected .* as the given sweep "
                                             r"declares it at that time \(is this the log of "
                                             r"another sweep\?\)"):
        table_from_log(path, other)


def test_a_truncated_log_names_the_missing_level(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng, stop_s=20.0)     # levels 0-5 complete, 6 not
    with pytest.raises(ParameterError, match=r"calibration level 6 \(d = 0.0 m\) = '\d+ steady "
                                             r"rows' is not allowed: expected >= 5 steady rows "
                                             r".*the log ends at t = 19.9.* s \(end reason: "
                                             r"'SIGTERM'\)"):
        table_from_log(path, sweep)


def test_rows_without_a_position_are_skipped_and_counted(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"

    def lose_every_seventh(k, row):   # the tracker lost the markers
        if k % 7 == 0:
            row["x"] = float("nan")
    write_sweep_log(path, sweep, rng=rng, edit_row=lose_every_seventh)
    table = table_from_log(path, sweep)
    visits = table.provenance["visits"]
    assert all(v["rows_without_position"] >= 2 for v in visits)
    assert all(v["rows"] >= 17 for v in visits)
    assert all(math.isfinite(x) for x in table.x_m) and len(table.x_m) == 7


def test_a_plunger_without_step_counts_inside_the_sweep_is_refused(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    level_2 = (2 * sweep.period_s, 3 * sweep.period_s)

    def no_reply(k, row):             # pump 1 stopped answering during level 2
        if level_2[0] <= row["t"] < level_2[1]:
            row["steps1"] = float("nan")
    write_sweep_log(path, sweep, rng=rng, edit_row=no_reply)
    with pytest.raises(ParameterError, match=r"calibration levels 2, 4 \(d = 0.0008 m\) = .* is "
                                             r"not allowed: expected a level whose plungers "
                                             r"reached their targets inside the sweep \(plunger "
                                             r"1 did not reach its target: logged steps1 = nan"):
        table_from_log(path, sweep)


def test_steps_per_m_must_be_known(tmp_path, sweep, rng):
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng, metadata={})
    with pytest.raises(ParameterError, match=r"steps_per_m = None is not allowed: expected "
                                             r"steps per metre of plunger travel: pass "
                                             r"steps_per_m"):
        table_from_log(path, sweep)
    assert len(table_from_log(path, sweep, steps_per_m=SPM).x_m) == 7
    rig = {"syringe": {"steps_per_mm": 400}}
    assert table_from_log(path, sweep, rig_config=rig).provenance["rig_config"] == rig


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
    ctrl.reset(_input(0.0, 0.0))
    period = 1 / RATE_HZ
    last = (START, START)
    for k, x_star in enumerate(np.linspace(-2e-3, 2e-3, 801)):
        out = ctrl.step(_input(k * period, period if k else 0.0, x_star=float(x_star)))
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
    out = ctrl.step(_input(1000.0, period, x_star=-2e-3))
    assert out.plunger_target_m == (5.8e-3, 4.55e-3)
    assert out.U1_m3ps == pytest.approx(S * (5.8e-3 - 4.45e-3) / period, rel=1e-12)
    assert ctrl.clamped_cycles == 0


def test_controller_out_of_range_raises_or_clamps(table):
    ctrl = OpenLoopController(table, syringe_area_m2=S)
    ctrl.reset(_input(0.0, 0.0))
    with pytest.raises(ParameterError, match=r"x\* = 0.0025 is not allowed: expected a position "
                                             r"in the open-loop table's calibrated range "
                                             r"\[-0.002, 0.002\] m"):
        ctrl.step(_input(0.0, 0.0, x_star=2.5e-3))
    clamp = OpenLoopController(table, syringe_area_m2=S, out_of_range="clamp")
    clamp.reset(_input(0.0, 0.0))
    assert clamp.step(_input(0.0, 0.0, x_star=2.5e-3)).plunger_target_m == (4.45e-3, 5.9e-3)
    assert clamp.step(_input(0.05, 0.05, x_star=-9e-3)).plunger_target_m == (5.8e-3, 4.55e-3)
    assert clamp.step(_input(0.1, 0.05, x_star=1e-3)).plunger_target_m == (4.7e-3, 5.4e-3)
    assert clamp.clamped_cycles == 2
    with pytest.raises(ParameterError, match=r"x\* = nan is not allowed"):
        clamp.step(_input(0.15, 0.05, x_star=float("nan")))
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
        ctrl.reset(_input(0.0, 0.0, plungers=(5.1e-3, START)))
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
    ctrl.reset(_input(0.0, 0.0, x=x, x_star=x_star(0.0)))
    k = 0
    while k * period < duration_s:
        t = k * period
        x, _, P1, P2 = rig.state
        inp = ControlInput(t, period if k else 0.0, x, 0.0, P1, P2, x_star(t),
                           tuple(s / SPM for s in steps), last)
        out = ctrl.step(inp)
        cmds = [a.to_target(p) for a, p in zip(acc, out.plunger_target_m)]
        if log is not None:
            row = _row(log, t=t, x=x, x_star=x_star(t), P1=P1, P2=P2, U1=out.U1_m3ps,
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
        x_interp = _consistent_x(COMPLIANT, p2 - p1)
        _, _, _, A1, A2 = geometry.eval(x_star)
        rounding = (1 / SPM) * S / (A2 - A1)
        assert abs(x - x_star) <= abs(x_interp - x_star) + rounding, x_star
        assert max(abs(P1), abs(P2)) < 0.5e5

        x_loaded = run_on_plant(RigPhysics(phys=COMPLIANT, dt_s=1e-4,
                                           load=Load.hanging_mass(0.1)),
                                OpenLoopController(table), ramp, 4.0)[0]
        assert x_loaded < x - 0.2e-6                # open loop: the load's shift stays
