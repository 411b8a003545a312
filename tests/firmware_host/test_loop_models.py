"""The host loop for N pumps, one per actuator of the rig's model file: the record and the log
for N, the in-process rig of three pistons on one axis (N = 3) and of one piston against a
spring (N = 1) settling at their setpoints, every pump stopped when one faults, and the
open-loop baseline (the paper's pair's) refused for N != 2 before anything moves.  The models other than
the paper's run on their own extensions, built on demand under ``build/models/``."""

import json

import numpy as np
import pytest

from bellowpair.firmware_host.config import (EMULATED_SINGLE_CONFIG, EMULATED_THREE_CONFIG,
                                             load_config)
from bellowpair.firmware_host.controllers import ControlInput, ControlOutput
from bellowpair.firmware_host.loop import CycleRecord, HostLoop
from bellowpair.firmware_host.position import CallablePosition
from bellowpair.firmware_host.rig import Rig
from bellowpair.firmware_host.runlog import read_log, sidecar_path
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import ParameterError

#: The run builds the model's own extension on demand (the C compiler: a subprocess) the
#: first time, so it is not part of --fast.
ON_DEMAND = pytest.mark.subprocess

DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)
BAND_M = 0.05e-3
LOOP_COLUMNS = ["phase", "overrun", "io", "clamped", "slipped"]
THREE = ("t x xdot x_star P1 P2 P3 F_hat F_tilde U1 U2 U3 steps1_target steps2_target "
         "steps3_target steps1 steps2 steps3 period compute p1_raw_dmbar p2_raw_dmbar "
         "p3_raw_dmbar millis1_ms millis2_ms millis3_ms").split()


def _in_process(config, log_path, *, seed=0, mass_kg=0.0, duration_s=30.0, inject=None,
                controller=None):
    from bellowpair.firmware_host.emulator.plant import LoadSwitch, make_in_process_rig

    sim = make_in_process_rig(config, seed=seed, boot_s=0.05, stable_ms=200)
    if inject is not None:
        inject(sim)
    with Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
             ports=list(sim.ports.values()), discovery=DISCOVERY,
             calibration_timeout_s=5.0) as rig:
        result = rig.run(log_path, duration_s=duration_s, controller=controller,
                         on_phase=LoadSwitch(sim, mass_kg))
    return sim, result


def _stopped_confirmed(sim):
    """Every emulated pump is back in its handshake state, its driver off, after its D
    frame: a confirmed stop."""
    return all(p.state == "handshake" and not p.driver_enabled
               and any(b"D " + key.encode() in s for s in p.sent)
               for key, p in sim.pumps.items())


# ---------------------------------------------------------------------- the record

def test_the_record_gives_the_columns_of_n_pumps_in_the_logs_order():
    assert list(CycleRecord.columns(None, 3)) == (THREE + LOOP_COLUMNS
                                                   + ["received1_s", "received2_s",
                                                      "received3_s"])
    one = CycleRecord(t=0.5, x=1e-3, xdot=0.0, x_star=2e-3, P=(120.0,), F_hat=0.1,
                      F_tilde=0.2, U=(1e-9,), steps_target=(801,), steps=(800,), period=0.048,
                      compute=1e-4, p_raw_dmbar=(10145,), millis_ms=(5000,), phase="control",
                      overrun=0, io=0.02, clamped=0, slipped=1, received=(0.49,))
    row = one.row()
    assert list(row) == list(CycleRecord.columns(None, 1))
    assert (row["P1"], row["U1"], row["steps1_target"], row["steps1"], row["p1_raw_dmbar"],
            row["millis1_ms"], row["slipped"], row["received1_s"]) == (
        120.0, 1e-9, 801, 800, 10145, 5000, 1, 0.49)
    assert "P2" not in row


def test_control_input_and_output_for_n_actuators():
    inp = ControlInput(0.0, 0.0, 1e-3, 0.0, P_pa=(1.0, 2.0, 3.0), x_star_m=0.0,
                       plunger_m=(0.0,) * 3, plunger_target_m=(0.0,) * 3)
    assert inp.n_actuators == 3 and (inp.P1_pa, inp.P3_pa) == (1.0, 3.0)
    with pytest.raises(AttributeError):
        inp.P4_pa
    out = ControlOutput(U_m3ps=(1e-9, 2e-9, float("nan")))
    assert out.U3_m3ps != out.U3_m3ps and out.non_finite() == "U3 = nan"
    # The pair's forms are the pair's.
    assert ControlOutput(1e-9, -1e-9) == ControlOutput(U_m3ps=(1e-9, -1e-9))
    assert ControlInput(0.0, 0.0, 0.0, 0.0, 5.0, 6.0, 0.0, (0, 0), (0, 0)).P_pa == (5.0, 6.0)


# ---------------------------------------------------------------------- N = 3

@ON_DEMAND
def test_three_pumps_settle_within_0_05_mm_in_simulated_time(tmp_path):
    from bellowpair.firmware_host.analysis.segments import error_statistics

    config = load_config(EMULATED_THREE_CONFIG, {"setpoint.schedule": "0:0.001"})
    sim, result = _in_process(config, tmp_path / "run.csv", mass_kg=0.05)
    assert result.status == "completed", result.message
    assert list(sim.pumps) == ["AAA", "BBB", "CCC"] and _stopped_confirmed(sim)
    data = read_log(tmp_path / "run.csv")
    assert data.n_actuators == 3 and list(data.names) == (
        THREE + LOOP_COLUMNS + ["received1_s", "received2_s", "received3_s"])
    # The replies were read after the board made them: received - millis is the board's
    # clock offset plus a latency, the same to within a few ms on every row.
    control = data.control_only()
    for j in (1, 2, 3):
        lag = (control[f"received{j}_s"].astype(float)
               - control[f"millis{j}_ms"].astype(float) / 1000.0)
        assert np.all(np.isfinite(lag)) and np.ptp(lag) < 0.06
    (seg,) = error_statistics(data).segments
    assert seg.settled and seg.max_abs_error_m <= BAND_M, seg
    control = data.control_only()
    # Every pump took part: each plunger moved from the pre-filled start.
    for j in (1, 2, 3):
        assert max(abs(control[f"steps{j}"] - 200)) > 20, j
    # The log says which model it ran (name and file hash) and which pumps.
    meta = json.loads(sidecar_path(tmp_path / "run.csv").read_text())
    assert meta["n_actuators"] == 3
    assert meta["metadata"]["model"]["name"] == "three_pistons"
    assert meta["metadata"]["model"]["sha256"] == config.model.sha256
    assert [p["key"] for p in meta["metadata"]["config"]["pumps"]] == ["AAA", "BBB", "CCC"]
    assert set(meta["metadata"]["loop"]["zero_offsets_pa"]) == {"1", "2", "3"}


@ON_DEMAND
def test_a_fault_on_one_of_three_pumps_stops_all_three(tmp_path):
    config = load_config(EMULATED_THREE_CONFIG, {"setpoint.schedule": "0",
                                                 "control.start_hold_s": 0.3,
                                                 "safety.watchdog_s": 0.3})

    def inject(sim):
        sim.at(4.0, sim.pumps["CCC"].stop_answering)

    sim, result = _in_process(config, tmp_path / "run.csv", duration_s=10.0, inject=inject)
    assert result.status == "fault" and result.fault.kind == "watchdog", result.message
    assert result.fault.key == "CCC" and result.exit_code in (1, 3)
    others = {k: p for k, p in sim.pumps.items() if k != "CCC"}
    assert all(p.state == "handshake" and not p.driver_enabled
               and any(b"D " + k.encode() in s for s in p.sent) for k, p in others.items())
    assert all(b"SClosed" in p.received for p in sim.pumps.values())
    assert read_log(tmp_path / "run.csv").n_rows == result.cycles


# ---------------------------------------------------------------------- N = 1

@ON_DEMAND
def test_one_pump_holds_its_piston_against_the_spring(tmp_path):
    from bellowpair.firmware_host.analysis.segments import error_statistics

    config = load_config(EMULATED_SINGLE_CONFIG, {"setpoint.schedule": "0:0.007"})
    sim, result = _in_process(config, tmp_path / "run.csv")
    assert result.status == "completed", result.message
    assert list(sim.pumps) == ["PIS"] and _stopped_confirmed(sim)
    data = read_log(tmp_path / "run.csv")
    assert data.n_actuators == 1 and "P2" not in data and "steps1" in data
    (seg,) = error_statistics(data).segments
    assert seg.settled and seg.max_abs_error_m <= BAND_M, seg
    # It holds 7 mm with a positive gauge pressure: A P = k_s (x* - x_s), 5 kPa.
    last = data.control_only()["P1"][-100:]
    k_s, x_s, S = config.phys.k_s, config.phys.x_s, config.phys.S
    assert last.mean() == pytest.approx(k_s * (7e-3 - x_s) / S, rel=0.15)


# ---------------------------------------------------------------------- the pair's baseline

def test_a_pair_table_is_refused_on_three_pumps(tmp_path):
    """A two-plunger table on a three-pump rig: refused before anything moves."""
    from bellowpair.firmware_host.openloop import OpenLoopController, OpenLoopTable

    config = load_config(EMULATED_THREE_CONFIG)
    table = OpenLoopTable.from_points([-1e-3, 0.0, 1e-3], [6e-4, 5e-4, 4e-4],
                                      [4e-4, 5e-4, 6e-4], start_m=5e-4)
    controller = OpenLoopController(table, syringe_area_m2=config.syringe_area_m2)
    with pytest.raises(ParameterError) as info:
        HostLoop.check_controller(config, controller, SetpointSchedule.parse("0"))
    assert str(info.value) == ("controller open_loop actuators = 2 is not allowed: expected "
                               "3, the actuators of the rig's model three_pistons (AAA, BBB, "
                               "CCC)")
    assert not list(tmp_path.iterdir())  # refused before anything was written or moved


# ---------------------------------------------------------- the open-loop baseline, N pumps

@ON_DEMAND
def test_the_open_loop_baseline_calibrates_and_runs_on_three_pumps(tmp_path):
    """The calibration sweep (position levels) and its table for three pumps, then the host
    loop driving all three from the table: the setpoint held within 0.01 mm without a load,
    every pump stopped; the same table refused, before anything moves, on a rig of another
    number of pumps."""
    import numpy as np

    from bellowpair.firmware_host.analysis.experiments import calibrate
    from bellowpair.firmware_host.emulator.rigs import EmulatedRig
    from bellowpair.firmware_host.openloop import OpenLoopController, OpenLoopTable

    config = load_config(EMULATED_THREE_CONFIG)
    cal = calibrate(config, tmp_path / "three.json", rig=EmulatedRig(seed=3), n_per_side=2,
                    dwell_s=2.0, ramp_s=0.5)
    table = OpenLoopTable.load(cal.table_path, model=config.model)
    assert table.n_actuators == 3 and table.directions == (1, 1, -1)
    x_star = round(0.5 * (table.x_m[2] + table.x_m[3]), 6)
    run_config = load_config(EMULATED_THREE_CONFIG, {"setpoint.schedule": repr(x_star)})
    sim, result = _in_process(run_config, tmp_path / "run.csv", seed=5, duration_s=10.0,
                              controller=OpenLoopController(table))
    assert result.status == "completed", result.message
    assert _stopped_confirmed(sim)
    control = read_log(tmp_path / "run.csv").control_only()
    t, x = np.asarray(control["t"]), np.asarray(control["x"])
    assert abs(np.mean(x[t >= 4.0]) - x_star) <= 0.01e-3
    last = {j: np.asarray(control[f"steps{j}"])[-1] for j in (1, 2, 3)}
    assert last[1] > 200 and last[2] > 200 and last[3] < 200   # +x pistons in, -x out
    single = load_config(EMULATED_SINGLE_CONFIG)
    with pytest.raises(ParameterError, match=r"^controller open_loop actuators = 3 is not "
                                             r"allowed: expected 1, the actuators of the rig's "
                                             r"model single_piston \(PIS\)$"):
        HostLoop.check_controller(single, OpenLoopController(table),
                                  SetpointSchedule.parse("0.007"))
