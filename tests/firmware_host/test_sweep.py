"""firmware_host.sweep: the calibration sweep's staircase, timing, flows, the geometry split
against eq. (3) written out independently, and its refusals."""

import math

import numpy as np
import pytest

from bellowpair.firmware_host.config import load_config
from bellowpair.firmware_host.controllers import LoopController
from bellowpair.firmware_host.emulator.physics import RigPhysics
from bellowpair.firmware_host.sweep import SweepController, staircase_levels
from bellowpair.model import EnvelopeError, PhysicalParams
from bellowpair.model.errors import ParameterError
from openloop_helpers import COMPLIANT, RATE_HZ, SPM, START, S, consistent_x, control_input, volumes


# ============================================================ the sweep


def test_staircase_levels_go_up_and_down_on_both_sides():
    levels = staircase_levels(1.2e-3, 3)
    a, b, c = 0.4e-3, 0.8e-3, 1.2e-3
    assert levels == [0.0, a, b, c, b, a, 0.0, -a, -b, -c, -b, -a, 0.0]
    assert levels[1] == levels[5] and levels[7] == -levels[1]  # repeated visits: equal floats
    with pytest.raises(ParameterError, match=r"n_per_side = 0 is not allowed: expected >= 1$"):
        staircase_levels(1e-3, 0)
    # The shared validators' rules: no bool, no float (not even 2.0); the type in front only
    # when the type is wrong; NumPy integers are integers.
    for wrong in (True, 2.0, "2"):
        with pytest.raises(ParameterError, match=r"n_per_side = .* is not allowed: expected an "
                                                 r"integer >= 1$"):
            staircase_levels(1e-3, wrong)
    assert staircase_levels(1e-3, np.int64(1)) == [0.0, 1e-3, 0.0, -1e-3, 0.0]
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
    sweep.reset(control_input(0.0, 0.0))
    last = (START, START)
    moved = [0.0, 0.0]
    steady = {}
    k = 0
    while k * period < sweep.duration_s + 1.0:
        t = k * period
        out = sweep.step(control_input(t, period if k else 0.0))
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


def test_geometry_split_follows_eq3volumes():
    phys = PhysicalParams()
    sweep = SweepController(staircase_levels(2e-3, 4), 2.0, start_m=START, syringe_area_m2=S)
    V10, V20 = volumes(phys, 0.0)
    for d, (p1, p2), x in zip(sweep.levels_m, sweep.targets_m, sweep.x_model_m):
        assert x == pytest.approx(consistent_x(phys, d), abs=1e-12)
        V1, V2 = volumes(phys, x)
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
                                             r"finite real number a finite displacement in m"):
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
    sweep.reset(control_input(0.0, 0.0, plungers=(START + 5e-6, START - 5e-6)))  # within 10 um
    with pytest.raises(ParameterError, match=r"plunger 2 position at the start of the sweep = "
                                             r"0.00498 is not allowed: expected start_m = "
                                             r"0.005 m within 1e-05 m"):
        sweep.reset(control_input(0.0, 0.0, plungers=(START, START - 2e-5)))


# ============================================================ N actuators: position levels

from bellowpair.firmware_host.controllers import ControlInput  # noqa: E402
from bellowpair.firmware_host.sweep import (area_signs, check_pair_model,  # noqa: E402
                                            default_level_kind)
from bellowpair.model.modelfile import PAPER_MODEL, load_model  # noqa: E402
from bellowpair.model.params import ModelParams  # noqa: E402

EXAMPLES = PAPER_MODEL.parent / "examples"


def _params(name, **changes):
    return ModelParams(load_model(EXAMPLES / f"{name}.toml"), **changes)


def _input_n(t, dt_s, n, plungers=None):
    plungers = tuple(plungers or (START,) * n)
    return ControlInput(t, dt_s, 0.0, 0.0, P_pa=(0.0,) * n, x_star_m=0.0, plunger_m=plungers,
                        plunger_target_m=plungers)


def test_each_model_gets_its_level_kind_and_its_signs():
    expect = {"cylinders": ("displacement", (-1, 1)), "quadratic_pair": ("displacement", (-1, 1)),
              "piston_pair": ("position", (1, -1)),
              "three_on_one_axis": ("position", (1, 1, -1)), "single_piston": ("position", (1,))}
    for name, (kind, signs) in expect.items():
        model = load_model(EXAMPLES / f"{name}.toml")
        assert (default_level_kind(model), area_signs(model)) == (kind, signs), name
    paper = load_model(PAPER_MODEL)
    assert default_level_kind(paper) == default_level_kind(None) == "displacement"
    assert area_signs(paper) == area_signs(None) == (-1, 1)


def test_position_levels_move_three_plungers_along_the_consistent_path():
    phys = _params("three_on_one_axis")
    levels = staircase_levels(0.8e-3, 2)
    sweep = SweepController(levels, 1.0, start_m=START, syringe_area_m2=S, phys=phys,
                            ramp_s=0.5)
    assert (sweep.kind, sweep.symbol, sweep.n_actuators) == ("position", "dx", 3)
    assert sweep.x_ref_m == 0.0 and sweep.directions == (1, 1, -1)
    assert sweep.model is phys.model and sweep.model_record()["actuators"] == ["AAA", "BBB",
                                                                              "CCC"]
    # The file's volumes, written out here: S_j (L/2 +- x) + V0, so q_j = +-S_j dx / S.
    areas = (math.pi * 0.012 ** 2 / 4, math.pi * 0.016 ** 2 / 4, -math.pi * 0.020 ** 2 / 4)
    for dx, p, x in zip(sweep.levels_m, sweep.targets_m, sweep.x_model_m):
        assert x == dx and len(p) == 3
        for pj, a in zip(p, areas):
            assert pj - START == pytest.approx(a * dx / S, rel=1e-12, abs=1e-18)
    # Along a rising level the +x pistons' plungers advance, the -x piston's retracts.
    order = sorted(set(zip(sweep.levels_m, sweep.targets_m)))
    for (_, a), (_, b) in zip(order, order[1:]):
        assert b[0] > a[0] and b[1] > a[1] and b[2] < a[2]
    # The loop's cycle: three flows, the targets of the level during its dwell, and back to
    # the start at the end.
    period = 1 / RATE_HZ
    sweep.reset(_input_n(0.0, 0.0, 3))
    moved, k, last = [0.0] * 3, 0, (START,) * 3
    while k * period < sweep.duration_s + 0.5:
        out = sweep.step(_input_n(k * period, period if k else 0.0, 3))
        assert out.n_actuators == 3 and out.plunger_target_m == sweep.targets_at(k * period)
        phase = sweep.level_at(k * period)
        if phase is not None and phase.steady:
            assert phase.p_m == sweep.targets_m[phase.index] and phase.p3_m == phase.p_m[2]
            assert phase.level_m == phase.d_m == sweep.levels_m[phase.index]
        moved = [m + u * (period if k else 0.0) / S for m, u in zip(moved, out.U_m3ps)]
        last = out.plunger_target_m
        k += 1
    assert moved == pytest.approx([p - START for p in last], abs=1e-15)
    assert last == (START,) * 3
    with pytest.raises(ParameterError, match=r"plunger 3 position at the start of the sweep"):
        sweep.reset(_input_n(0.0, 0.0, 3, plungers=(START, START, START + 1e-4)))
    describe = sweep.describe()
    assert describe["kind"] == "position" and describe["n_actuators"] == 3
    assert describe["model"] == "three_pistons" and describe["x_ref_m"] == 0.0


def test_the_piston_pairs_opposite_signs_sweep_in_position():
    phys = _params("piston_pair")
    sweep = SweepController([0.5e-3, -0.5e-3], 1.0, start_m=START, syringe_area_m2=S,
                            phys=phys)
    assert sweep.kind == "position" and sweep.directions == (1, -1)
    (up1, up2), (down1, down2) = sweep.targets_m
    assert up1 > START > down1 and up2 < START < down2     # the paper's pair's opposite
    assert up1 - START == pytest.approx(math.pi * 0.016 ** 2 / 4 * 0.5e-3 / S, rel=1e-12)
    refused = (r"model = 'piston_pair' is not allowed: expected a pair whose actuator 2 "
               r"fills towards \+x and actuator 1 towards -x \(A1 < 0 < A2\) for the "
               r"calibration sweep's displacement levels \(d = p2 - p1\); piston_pair "
               r"\(PSH, PUL\) has A = \+1, -1: use kind = 'position'")
    with pytest.raises(ParameterError, match=refused):
        SweepController([0.5e-3, -0.5e-3], 1.0, start_m=START, syringe_area_m2=S,
                        phys=phys, kind="displacement")
    with pytest.raises(ParameterError, match=r"the calibration sweep's symmetric split"):
        SweepController([0.5e-3, -0.5e-3], 1.0, start_m=START, syringe_area_m2=S,
                        split="symmetric", model=phys.model)
    with pytest.raises(ParameterError, match=r"kind = 'position' is not allowed: expected "
                                             r"'displacement' with split = 'symmetric'"):
        SweepController([0.5e-3, -0.5e-3], 1.0, start_m=START, syringe_area_m2=S,
                        split="symmetric", kind="position")
    three = load_model(EXAMPLES / "three_on_one_axis.toml")
    with pytest.raises(ParameterError, match=r"^model = 'three_pistons' is not allowed: "
                                             r"expected an antagonistic pair \(2 actuators\) "
                                             r"for displacement levels; the model "
                                             r"three_pistons has 3 \(AAA, BBB, CCC\): use kind "
                                             r"= 'position'"):
        check_pair_model(three)


def test_position_levels_drive_one_piston_against_its_spring():
    phys = _params("single_piston")
    sweep = SweepController([1e-3, -1e-3], 1.0, start_m=START, syringe_area_m2=S, phys=phys)
    # The axis is (0, 10 mm): the nominal start is its middle.
    assert sweep.n_actuators == 1 and sweep.x_ref_m == 0.005 and sweep.directions == (1,)
    assert sweep.x_model_m == (0.006, 0.004)
    (up,), (down,) = sweep.targets_m
    assert up - START == pytest.approx(2e-4 * 1e-3 / S, rel=1e-12)
    assert down - START == pytest.approx(-2e-4 * 1e-3 / S, rel=1e-12)
    out = sweep.step(_input_n(0.0, 0.0, 1))
    assert out.n_actuators == 1 and out.plunger_target_m == (START,)
    with pytest.raises(ParameterError, match=r"levels_m\[0\] = 0.006 is not allowed: expected "
                                             r"in \(-0.00499.*, 0.00499.*\) m: a displacement "
                                             r"from x_ref_m = 0.005 m that keeps the nominal "
                                             r"model's payload inside its stroke"):
        SweepController([6e-3, -1e-3], 1.0, start_m=START, syringe_area_m2=S, phys=phys)
    with pytest.raises(ParameterError, match=r"x_ref_m = 0.0 is not allowed: expected a "
                                             r"position inside the nominal model's stroke "
                                             r"\(0.0, 0.01\) m"):
        SweepController([1e-3, -1e-3], 1.0, start_m=START, syringe_area_m2=S, phys=phys,
                        x_ref_m=0.0)
    with pytest.raises(ParameterError, match=r"levels_m = \[0.001\] is not allowed: expected "
                                             r"levels covering both signs of dx"):
        SweepController([1e-3], 1.0, start_m=START, syringe_area_m2=S, phys=phys)
    with pytest.raises(ParameterError, match=r"kind = 'sideways' is not allowed: expected one "
                                             r"of 'displacement', 'position'"):
        SweepController([1e-3, -1e-3], 1.0, start_m=START, syringe_area_m2=S, phys=phys,
                        kind="sideways")


def test_position_levels_on_the_paper_pair_follow_the_same_path_as_its_displacement():
    position = SweepController(staircase_levels(1.5e-3, 3), 1.0, start_m=START,
                               syringe_area_m2=S, kind="position")
    assert position.n_actuators == 2 and position.directions == (-1, 1)
    displacement = SweepController([p2 - p1 for p1, p2 in position.targets_m], 1.0,
                                   start_m=START, syringe_area_m2=S)
    for x, pos, xd, disp in zip(position.x_model_m, position.targets_m,
                                displacement.x_model_m, displacement.targets_m):
        assert xd == pytest.approx(x, abs=1e-12)
        assert disp == pytest.approx(pos, abs=1e-15)


@pytest.mark.slow  # the first RigConfig checks the tuning
def test_sweep_for_the_three_pistons_rig_takes_its_model_and_its_step_range():
    from bellowpair.firmware_host.config import EMULATED_THREE_CONFIG

    config = load_config(EMULATED_THREE_CONFIG)
    start = config.syringe.start_steps / config.steps_per_m
    sweep = SweepController.for_rig(config, [0.8e-3, -0.8e-3], 1.0, start_m=start)
    assert sweep.kind == "position" and sweep.model is config.model
    assert sweep.phys == config.phys and sweep.n_actuators == 3
    # 1 mm towards +x asks the 20 mm piston (it pulls -x) to give back 0.55 mm of plunger:
    # more than its 200 pre-filled steps (less min_steps) hold; 0.8 mm leaves it 24 steps.
    assert sweep.targets_m[0][2] * config.steps_per_m == pytest.approx(24.4, abs=0.1)
    with pytest.raises(ParameterError, match=r"levels_m\[0\] = 0.001 is not allowed: "
                                             r"expected a level whose plunger 3 target .* "
                                             r"lies in plunger_range_m"):
        SweepController.for_rig(config, [1e-3, -1e-3], 1.0, start_m=start)
    with pytest.raises(ParameterError, match=r"for the calibration sweep's displacement "
                                             r"levels"):
        SweepController.for_rig(config, [1e-4, -1e-4], 1.0, start_m=start,
                                kind="displacement")
