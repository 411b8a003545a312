"""firmware_host.analysis.openloop_table: the open-loop table built from real run logs
(written by the real RunLog) of a calibration sweep on a synthetic plant with a known
``x(d)``: recovered within the tracker's noise, with its provenance; hysteresis, non-monotone
data, a swapped sign, another sweep's log and a truncated log refused by name; saturated ends
dropped with the reason."""

import datetime as dt
import hashlib
import math

import numpy as np
import pytest

import bellowpair
from bellowpair.firmware_host.analysis.openloop_table import table_from_log
from bellowpair.firmware_host.controllers import ControlInput
from bellowpair.firmware_host.openloop import OpenLoopTable
from bellowpair.firmware_host.sweep import SweepController, model_record, staircase_levels
from bellowpair.firmware_host.runlog import RunLog, RunLogError, RunLogMissing
from bellowpair.firmware_host.steps import StepAccumulator
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.model.params import ModelParams
from runlog_helpers import zero_row

S = math.pi * (27e-3 / 2) ** 2     # the paper's syringes, ID 27 mm [m^2]
SPM = 400e3                        # newer firmware: 400 steps/mm
START = 5e-3                       # 2000 steps from step zero
RATE_HZ = 20.84                    # the experiments' loop rate


def _input(t, dt_s, *, x=0.0, plungers=(START, START)):
    return ControlInput(t, dt_s, x, 0.0, 0.0, 0.0, 0.0, tuple(plungers), tuple(plungers))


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
        row = zero_row(log, t=t, x=x, U1=out.U1_m3ps, U2=out.U2_m3ps, period=period,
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


def test_a_damaged_log_is_refused_by_the_run_log_reader(tmp_path, sweep, rng):
    """The table is built from the package's one run-log reader: a value that is not a
    number is named with its line and column, a missing file as such."""
    path = tmp_path / "cal.csv"
    write_sweep_log(path, sweep, rng=rng)
    lines = path.read_text().split("\n")
    fields = lines[5].split(",")
    fields[1] = "0.5mm"                                   # column x of line 6
    lines[5] = ",".join(fields)
    path.write_text("\n".join(lines))
    with pytest.raises(RunLogError, match=r"cal.csv line 6, column x: '0.5mm' is not a "
                                          r"number") as err:
        table_from_log(path, sweep)
    assert isinstance(err.value, ParameterError)
    with pytest.raises(RunLogMissing, match=r"nowhere.csv: no such file"):
        table_from_log(tmp_path / "nowhere.csv", sweep)


# ============================================================ N plungers: position levels


THREE = load_model(PAPER_MODEL.parent / "examples" / "three_on_one_axis.toml")
#: AAA's area (12 mm bore): the synthetic plant reads its plunger's volume as ``dx``.
A1_THREE = math.pi * 0.012 ** 2 / 4


def write_sweep_log_n(path, sweep, *, rng, plant=None, noise_m=NOISE_M):
    """``write_sweep_log`` for a sweep of ``N`` plungers: the synthetic plant puts the payload
    at ``x = plant(dx)``, ``dx`` the nominal displacement that plunger 1's (lagging) travel
    delivers (``S q1 / A1``)."""
    plant = plant or g
    n = sweep.n_actuators
    period = 1 / RATE_HZ
    log = RunLog(path, sweep.log_columns, metadata={"syringe": {"steps_per_mm": SPM / 1e3}},
                 n_actuators=n)
    acc = [StepAccumulator(SPM, 10, 16000, initial_steps=round(START * SPM)) for _ in range(n)]
    position = [START * SPM] * n
    sweep.reset(ControlInput(0.0, 0.0, 0.0, 0.0, P_pa=(0.0,) * n, x_star_m=0.0,
                             plunger_m=(START,) * n, plunger_target_m=(START,) * n))
    k = 0
    while k * period < sweep.duration_s:
        t = k * period
        dx = (position[0] / SPM - START) * S / A1_THREE
        x = plant(dx) + rng.normal(0.0, noise_m)
        plungers = tuple(p / SPM for p in position)
        out = sweep.step(ControlInput(t, period if k else 0.0, x, 0.0, P_pa=(0.0,) * n,
                                      x_star_m=0.0, plunger_m=plungers,
                                      plunger_target_m=plungers))
        cmds = [a.to_target(p) for a, p in zip(acc, out.plunger_target_m)]
        row = zero_row(log, t=t, x=x, period=period, **sweep.log_values(t))
        for j, (c, p) in enumerate(zip(cmds, position), 1):
            row.update({f"U{j}": out.U_m3ps[j - 1], f"steps{j}_target": c.steps,
                        f"steps{j}": round(p)})
        log.write(row)
        decay = math.exp(-period / LAG_S)
        position = [c.steps + (p - c.steps) * decay for c, p in zip(cmds, position)]
        k += 1
    log.close("completed")
    return log


@pytest.fixture
def sweep_three():
    return SweepController(staircase_levels(1.2e-3, 3), 2.0, start_m=START, syringe_area_m2=S,
                           ramp_s=1.0, phys=ModelParams(THREE))


def test_table_from_log_of_three_plungers_recovers_the_plant(tmp_path, sweep_three, rng):
    path = tmp_path / "cal3.csv"
    write_sweep_log_n(path, sweep_three, rng=rng)
    table = table_from_log(path, sweep_three, load="no load")
    distinct = sorted(set(sweep_three.levels_m))
    assert len(table.x_m) == 7 and table.n_actuators == 3
    assert table.model == model_record(THREE) and table.directions == (1, 1, -1)
    n_min = min(v["rows"] for v in table.provenance["visits"])
    tol = 6 * math.sqrt(math.pi / 2) * NOISE_M / math.sqrt(n_min)
    for i, dx in enumerate(distinct):
        level = sweep_three.levels_m.index(dx)
        targets = sweep_three.targets_m[level]
        assert tuple(col[i] for col in table.p_m) == targets
        # The plant reads plunger 1, which settles on its whole-step target.
        held = (round(targets[0] * SPM) / SPM - START) * S / A1_THREE
        assert abs(held - dx) < 0.5 / SPM * S / A1_THREE
        assert abs(table.x_m[i] - g(held)) < tol
    # The provenance names the levels by dx; the table round-trips with its model.
    assert {"level", "dx_m", "x_median_m"} <= set(table.provenance["visits"][0])
    assert "d_m" not in table.provenance["visits"][0]
    assert table.provenance["sweep"]["kind"] == "position"
    assert OpenLoopTable.load(table.save(tmp_path / "t3.json"), model=THREE) == table


def test_three_plunger_refusals_name_the_level_by_dx(tmp_path, sweep_three, rng):
    path = tmp_path / "cal3.csv"
    write_sweep_log_n(path, sweep_three, rng=rng, plant=lambda dx: -g(dx))
    with pytest.raises(ParameterError, match=r"calibration level 3 \(dx = 0.0012 m\) = .* "
                                             r"expected a position above .* x falls as the "
                                             r"sweep's nominal position rises"):
        table_from_log(path, sweep_three)
    path = tmp_path / "pair.csv"                     # the log of a pair's sweep
    write_sweep_log(path, SweepController(sweep_three.levels_m, 2.0, start_m=START,
                                          syringe_area_m2=S, ramp_s=1.0), rng=rng)
    with pytest.raises(ParameterError, match=r"calibration log .*pair.csv = 'no column steps3' "
                                             r"is not allowed: expected a log with steps1, "
                                             r"steps2, steps3: the sweep drives 3 plunger"):
        table_from_log(path, sweep_three)
