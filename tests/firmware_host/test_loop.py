"""The host loop against the rig emulator: through real pseudo-terminals and pyserial in real
time (a few smoke tests), and the fault suite once over both backends -- the ptys and the
in-process ``bpsim://`` world in simulated time: the phases, the log, and every fault ending
with the pumps commanded to stop and the log complete."""

import csv
import json
import re
import threading

import pytest

from bellowpair.firmware_host.clock import MonotonicClock
from bellowpair.firmware_host.config import load_config
from bellowpair.firmware_host.controllers import ControlOutput, LoopController
from bellowpair.firmware_host.loop import CycleRecord, HostLoop
import bellowpair.firmware_host as fh
from bellowpair.firmware_host.emulator.plant import make_rig_emulator
from bellowpair.firmware_host.position import CallablePosition
from bellowpair.firmware_host.rig import Rig
from bellowpair.firmware_host.runlog import COLUMNS, RAW_COLUMNS, sidecar_path
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import ParameterError
from pathlib import Path

# The emulated rig of `make rig-demo` (firmware_host/rig_emulated.toml): a compliant rig
# whose controller model has its effective bulk modulus and dead volume.
EMULATED = Path(fh.__file__).with_name("rig_emulated.toml")
DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)


def _config(tmp_path, start_steps=200, limit=3000.0):
    return load_config(EMULATED, {"syringe.start_steps": start_steps,
                                  "safety.pressure_limit_abs_mbar": limit,
                                  "safety.watchdog_s": 0.3, "control.start_hold_s": 0.3,
                                  "setpoint.schedule": "0"})


_CACHE = {}


def _config_cache():
    if "config" not in _CACHE:
        _CACHE["config"] = load_config(EMULATED)
    return _CACHE["config"]


@pytest.fixture
def emulator():
    def make(variant="newer"):
        emu = make_rig_emulator(_config_cache(), boot_s=0.02, stable_ms=150, variant=variant)
        made.append(emu.start())
        return emu

    made = []
    yield make
    for emu in made:
        emu.stop()


def _run(config, emu, tmp_path, *, duration_s=1.5, inject=None, at_s=None, variant=None):
    clock = MonotonicClock()
    position = CallablePosition(emu.position_m, clock.now)
    log_path = tmp_path / "run.csv"
    with Rig(config, position=position, ports=list(emu.ports.values()),
             discovery=DISCOVERY, calibration_timeout_s=5.0) as rig:
        loop = rig.loop(log_path, duration_s=duration_s)
        timer = None
        if inject is not None:
            timer = threading.Timer(at_s, inject)
            timer.start()
        result = loop.run()
        if timer is not None:
            timer.join()
    return result, log_path


def _rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _stopped_pump(pump):
    """The pump's stop was confirmed: it sent its D frame and is back in its handshake state
    with its driver off (every pump reads SClosed at discovery: that alone says nothing)."""
    return (pump.state == "handshake" and not pump.driver_enabled
            and any(b"D " + pump.key.encode() in s for s in pump.sent))


def _stopped(emu, side):
    return _stopped_pump(emu.pumps[side])


def test_a_run_goes_through_prefill_hold_and_control_and_logs_every_cycle(tmp_path,
                                                                          emulator):
    emu = emulator()
    config = _config(tmp_path)
    result, path = _run(config, emu, tmp_path, duration_s=1.0)
    assert result.status == "completed", result.message
    rows = _rows(path)
    assert len(rows) == result.cycles > 20
    assert list(rows[0]) == list(COLUMNS + RAW_COLUMNS) + [
        "phase", "overrun", "io", "clamped", "slipped", "received1_s",
        "received2_s"] == list(CycleRecord.columns())
    phases = [r["phase"] for r in rows]
    # The phases come in order, each at least once.
    assert phases == sorted(phases, key=("prefill", "hold", "control").index)
    assert {"prefill", "hold", "control"} <= set(phases)
    # Pre-fill ramps both plungers to start_steps; the step counts follow.
    control = [r for r in rows if r["phase"] == "control"]
    assert int(control[0]["steps1"]) == 200 and int(control[0]["steps2"]) == 200
    hold = [r for r in rows if r["phase"] == "hold"]
    assert all(int(r["steps1_target"]) == 200 == int(r["steps2_target"]) for r in hold)
    # Time is 0 at the first control cycle (a grid point; the rate itself is checked in
    # simulated time below: real time here depends on the machine's load).
    assert 0 <= float(control[0]["t"]) < 1 / 20.84
    assert float(rows[0]["t"]) < 0
    assert all(float(r["period"]) > 0 for r in rows[1:])
    # The pre-fill brought the emptied actuators (850 mbar absolute) back to about the
    # atmosphere, which the pressures are relative to (pressure_reference = "atmosphere").
    assert float(rows[0]["P1"]) == 0.0  # before the hold: relative to calibration's end
    assert abs(float(control[0]["P1"])) < 3000 and abs(float(control[0]["P2"])) < 3000
    # The raw fields are the firmware's, in its units.
    assert 9000 < int(control[0]["p1_raw_dmbar"]) < 15000
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["end_reason"] == "completed" and meta["rows"] == len(rows)
    assert meta["metadata"]["loop"]["controller"] == "energy_shaping"
    assert meta["metadata"]["config"]["control"]["sample_rate_hz"] == 20.84
    assert _stopped(emu, 1) and _stopped(emu, 2)


class _Backend:
    """The emulated rig on one backend: ``"pty"`` (two pseudo-terminals, real time) or
    ``"bpsim"`` (the in-process world, simulated time); the same Rig and HostLoop on both."""

    def __init__(self, kind):
        self.kind = kind
        self.made = []

    def make(self, variant="newer"):
        from bellowpair.firmware_host.emulator.plant import make_in_process_rig

        if self.kind == "pty":
            self.rig = make_rig_emulator(_config_cache(), boot_s=0.02, stable_ms=150,
                                         variant=variant).start()
            self.made.append(self.rig)
            self.clock = MonotonicClock()
        else:
            self.rig = make_in_process_rig(_config_cache(), boot_s=0.05, stable_ms=200,
                                           variant=variant)
            self.clock = self.rig.clock
        return self

    def pump(self, side):
        """The emulated pump on actuator ``side``."""
        return list(self.rig.pumps.values())[side - 1]

    def run(self, config, tmp_path, *, duration_s, inject=None, at_s=None):
        """One run of the loop; ``inject`` is called ``at_s`` after the loop was made."""
        position = CallablePosition(self.rig.position_m, self.clock.now)
        log_path = tmp_path / "run.csv"
        with Rig(config, clock=self.clock, position=position,
                 ports=list(self.rig.ports.values()), discovery=DISCOVERY,
                 calibration_timeout_s=5.0) as rig:
            loop = rig.loop(log_path, duration_s=duration_s)
            timer = None
            if inject is not None and self.kind == "pty":
                timer = threading.Timer(at_s, inject)
                timer.start()
            elif inject is not None:
                self.rig.at(self.rig.now_s + at_s, inject)
            result = loop.run()
            if timer is not None:
                timer.join()
        return result, log_path

    def stopped(self, side):
        """The pump's stop was confirmed: it sent its D frame and is back in its handshake
        state with its driver off."""
        return _stopped_pump(self.pump(side))

    def close(self):
        for emu in self.made:
            emu.stop()


@pytest.fixture(params=["pty", "bpsim"])
def backend(request):
    made = _Backend(request.param)
    yield made
    made.close()


@pytest.mark.parametrize("fault, kind, side", [
    ("close_port", "port", 1),
    ("garbage", "malformed", 2),
    ("truncate", "watchdog", 1),
    ("silence", "watchdog", 2),
])
def test_a_pump_fault_stops_every_pump_and_the_log_is_complete(tmp_path, backend, fault,
                                                               kind, side):
    backend.make()
    pump = backend.pump(side)
    inject = {"close_port": pump.close_port,
              "garbage": lambda: pump.send_raw(b"\x00#garbage!"),
              "truncate": pump.truncate_next_frame,
              "silence": pump.stop_answering}[fault]
    port = backend.rig.ports[pump.key]
    result, path = backend.run(_config(tmp_path), tmp_path, duration_s=5.0, inject=inject,
                               at_s=1.2)
    assert result.status == "fault"
    assert result.fault.kind == kind
    reason = _end_reason(path)
    if fault in ("close_port", "silence"):
        # A vanished or hung board cannot confirm its stop: said loudly, exit status 3.
        assert [(e.key, e.port) for e in result.unconfirmed] == [(pump.key, port)]
        assert result.exit_code == 3 and "STOP NOT CONFIRMED" in result.message
        assert f"pump {pump.key} on {port}" in reason and "STOP NOT CONFIRMED" in reason
        assert "its driver may still be enabled -- cut its power" in reason
        meta = json.loads(sidecar_path(path).read_text())
        assert meta["metadata"]["loop"]["unconfirmed_stops"][0]["key"] == pump.key
        if fault == "silence":
            assert pump.driver_enabled  # as the message says
    else:
        assert result.exit_code == 1 and not result.unconfirmed
    assert result.fault.key == pump.key and result.fault.port == port
    assert pump.key in result.message and port in result.message
    other = backend.pump(3 - side)
    assert backend.stopped(3 - side), other.received[-3:]
    if fault in ("garbage", "truncate"):  # a vanished or hung port cannot be told anything
        assert backend.stopped(side)
    rows = _rows(path)
    assert len(rows) == result.cycles
    meta = json.loads(sidecar_path(path).read_text())
    assert meta["rows"] == len(rows) and kind in meta["end_reason"]
    assert meta["metadata"]["loop"]["fault"]["kind"] == kind


def test_an_L_frame_stops_every_pump(tmp_path, backend):
    backend.make("earlier")
    result, path = backend.run(_config(tmp_path), tmp_path, duration_s=5.0,
                               inject=backend.pump(1).trigger_limit, at_s=1.2)
    assert result.status == "fault" and result.fault.kind == "limit_frame"
    assert result.fault.key == "LHS"
    assert backend.stopped(2)
    names = {f"{p.key} on {backend.rig.ports[p.key]}": p for p in backend.rig.pumps.values()}
    assert set(result.stopped) == set(names)
    rhs = next(n for n in names if n.startswith("RHS"))
    assert result.stopped[rhs] is not None  # the D frame confirmed it
    assert json.loads(sidecar_path(path).read_text())["rows"] == len(_rows(path))


def test_over_pressure_during_the_prefill_stops_the_pumps(tmp_path, emulator):
    emu = emulator()
    # 600 steps: ~0.35 bar above the atmosphere; the limit is 100 mbar above it.
    config = _config(tmp_path, start_steps=600, limit=1113.0)
    result, path = _run(config, emu, tmp_path, duration_s=1.0)
    assert result.status == "fault" and result.fault.kind == "over_pressure"
    assert "above the limit 1113 mbar" in result.message
    assert _stopped(emu, 1) and _stopped(emu, 2)
    rows = _rows(path)
    assert rows and all(r["phase"] == "prefill" for r in rows)
    # The last logged pressure is below the limit; the faulted reply is not used.
    assert max(int(r["p1_raw_dmbar"]) for r in rows) <= 11130


def test_a_setpoint_outside_the_stroke_is_refused_before_anything_moves(tmp_path,
                                                                         emulator):
    emu = emulator()
    config = _config(tmp_path)
    clock = MonotonicClock()
    with Rig(config, position=CallablePosition(emu.position_m, clock.now),
             ports=list(emu.ports.values()), discovery=DISCOVERY,
             calibration_timeout_s=5.0) as rig:
        with pytest.raises(ValueError, match=r"setpoint.*0\.004.*allowed"):
            rig.loop(tmp_path / "run.csv", schedule=SetpointSchedule.parse("0:0.004"))
        steps_before = {j: e.steps for j, e in emu.pumps.items()}
    assert steps_before == {1: 0, 2: 0}


def test_the_loop_refuses_a_log_without_its_columns(tmp_path, emulator):
    from bellowpair.firmware_host.runlog import RunLog

    config = _config(tmp_path)
    with pytest.raises(ValueError, match="lacks the loop's columns"):
        HostLoop(config, {1: None, 2: None}, None, clock=MonotonicClock(),
                 log=RunLog(tmp_path / "x.csv"), initial={1: None, 2: None})


@pytest.mark.slow
def test_the_closed_loop_settles_at_the_setpoint_with_50_g_through_the_ptys(tmp_path):
    """The issue's acceptance run, in real time: the shipped law from the generated C, the
    emulated rig with model mismatch, 50 g hung when control starts."""
    from bellowpair.firmware_host.emulator.plant import LoadSwitch
    from bellowpair.firmware_host.analysis.segments import error_statistics
    from bellowpair.firmware_host.runlog import read_log

    config = load_config(EMULATED, {"setpoint.schedule": "0:0.001",
                                    "control.start_hold_s": 0.5})
    emu = make_rig_emulator(config, boot_s=0.05, stable_ms=200, seed=3,
                            position_noise_m=5e-6).start()
    try:
        clock = MonotonicClock()
        with Rig(config, position=CallablePosition(emu.position_m, clock.now),
                 ports=list(emu.ports.values()), discovery=DISCOVERY,
                 calibration_timeout_s=5.0) as rig:
            result = rig.run(tmp_path / "run.csv", duration_s=22.0,
                             on_phase=LoadSwitch(emu, 0.050))
    finally:
        emu.stop()
    assert result.status == "completed", result.message
    data = read_log(tmp_path / "run.csv")
    stats = error_statistics(data, band_m=0.05e-3)
    (seg,) = stats.segments
    assert seg.settled, seg
    assert seg.max_abs_error_m <= 0.05e-3
    control = data.control_only()
    assert abs(control["x"][-1] - 1e-3) <= 0.05e-3
    # The observer has found the hanging weight, m g = 0.49 N (its sign: F acts in -x).
    assert control["F_hat"][-1] == pytest.approx(0.050 * 9.80665, abs=0.05)


# ----------------------------------------------------------------- the same loop, simulated time

def _in_process(config, *, seed=0, mass_kg=0.0, controller=None, duration_s=10.0,
                inject=None, schedule=None, position=None, log_path):
    from bellowpair.firmware_host.emulator.plant import LoadSwitch, make_in_process_rig

    sim = make_in_process_rig(config, seed=seed, boot_s=0.05, stable_ms=200)
    if inject is not None:
        inject(sim)
    source = position(sim) if position else CallablePosition(sim.position_m, sim.clock.now)
    with Rig(config, clock=sim.clock, position=source, ports=list(sim.ports.values()),
             discovery=DISCOVERY, calibration_timeout_s=5.0) as rig:
        result = rig.run(log_path, duration_s=duration_s, controller=controller,
                         schedule=schedule, on_phase=LoadSwitch(sim, mass_kg))
    return sim, result


def test_the_same_loop_runs_in_simulated_time_and_settles(tmp_path):
    from bellowpair.firmware_host.analysis.segments import error_statistics
    from bellowpair.firmware_host.runlog import read_log

    config = load_config(EMULATED, {"setpoint.schedule": "0:0.001"})
    sim, result = _in_process(config, mass_kg=0.1, duration_s=25.0,
                              log_path=tmp_path / "run.csv")
    assert result.status == "completed", result.message
    assert sim.clock.now() > 25.0  # simulated seconds, whatever the wall time
    (seg,) = error_statistics(read_log(tmp_path / "run.csv")).segments
    assert seg.settled and seg.max_abs_error_m <= 0.05e-3
    # Periods are the simulated clock's: exactly the loop's grid but for overruns.
    periods = [p for p in result.period_s[1:]]
    assert sum(periods) / len(periods) == pytest.approx(1 / 20.84, rel=0.02)


class _Broken(LoopController):
    """A controller that returns a non-finite flow after a few cycles (a numerical fault)."""

    name = "broken"

    def __init__(self):
        self.cycles = 0

    def step(self, inp):
        self.cycles += 1
        return ControlOutput(float("nan") if self.cycles > 5 else 0.0, 0.0)


def test_a_non_finite_estimate_stops_the_pumps(tmp_path):
    config = _config(tmp_path)
    sim, result = _in_process(config, controller=_Broken(), log_path=tmp_path / "run.csv")
    assert result.status == "fault" and result.fault.kind == "non_finite"
    assert "U1 = nan" in result.message
    assert all(b"SClosed" in p.received for p in sim.pumps.values())
    assert json.loads(sidecar_path(tmp_path / "run.csv").read_text())["rows"] == \
        result.cycles


def test_a_stale_position_source_stops_the_pumps(tmp_path):
    """The tracker freezes (its samples stop arriving) mid-run."""
    from bellowpair.firmware_host.position import PositionSample

    class Freezing:
        name = "tracker"

        def __init__(self, sim):
            self.sim, self.last = sim, None

        def read(self):
            t, x = self.sim.position_m()
            if self.last is None or self.sim.clock.now() < 5.0:
                self.last = PositionSample(t, x, self.sim.clock.now())
            return self.last

        def close(self):
            pass

    config = _config(tmp_path)
    sim, result = _in_process(config, position=Freezing, log_path=tmp_path / "run.csv")
    assert result.status == "fault" and result.fault.kind == "position"
    assert "tracker is" in result.message and "s old" in result.message
    assert all(b"SClosed" in p.received for p in sim.pumps.values())


def test_overruns_are_logged_and_warned(tmp_path, caplog):
    """A loop asked for more than the pumps can answer: the newer firmware replies only on its
    20.83 Hz tick, so at 40 Hz most cycles overrun; each is in the log, the warnings thin
    out, and the loop does not race to catch up (periods stay >= the nominal one)."""
    import logging

    config = load_config(EMULATED, {"control.sample_rate_hz": 40.0, "safety.watchdog_s": 0.3,
                                    "control.start_hold_s": 0.3, "setpoint.schedule": "0"})
    with caplog.at_level(logging.WARNING, logger="bellowpair.firmware_host.loop"):
        sim, result = _in_process(config, duration_s=20.0, log_path=tmp_path / "run.csv")
    assert result.status == "completed", result.message
    from bellowpair.firmware_host.runlog import read_log

    data = read_log(tmp_path / "run.csv")
    # A row's flag says the cycle before it overran; the last cycle has no row after it.
    assert int(data["overrun"].sum()) in (result.overruns, result.overruns - 1)
    assert result.overruns > 100
    warned = [r for r in caplog.records if "after the next cycle was due" in r.getMessage()]
    assert 10 <= len(warned) <= 10 + result.overruns // 100
    assert min(result.period_s[1:]) >= 1 / 40.0 - 1e-9


class _Buggy(_Broken):
    """A controller with a bug (it raises something that is not a rig fault)."""

    def step(self, inp):
        self.cycles += 1
        if self.cycles > 3:
            raise ZeroDivisionError("a bug")
        return super().step(inp)


def test_a_host_bug_stops_the_pumps_closes_the_log_and_propagates(tmp_path):
    config = _config(tmp_path)
    sims = []
    with pytest.raises(ZeroDivisionError, match="a bug"):
        _in_process(config, controller=_Buggy(), log_path=tmp_path / "run.csv",
                    inject=sims.append)
    assert all(b"SClosed" in p.received for p in sims[0].pumps.values())
    meta = json.loads(sidecar_path(tmp_path / "run.csv").read_text())
    assert meta["end_reason"] == "host error: ZeroDivisionError: a bug"
    assert meta["metadata"]["loop"]["status"] == "error"


def test_the_loop_absorbs_a_geometry_mismatch_on_the_compliant_rig(tmp_path):
    """The simulation's mismatch study (water, 1.6 mL) found geometry errors fatal: the law
    leaves a damping term ~Gamma0 A dA / V.  On the compliant rig Gamma0 / V is ~3e4 times
    smaller, and a plant whose bellows are 5 % larger (K0 via k0), 3 % longer and whose
    diameter is 5 % smaller (on top of the Gamma0/V0/R mismatch) still settles, 100 g."""
    from bellowpair.firmware_host.emulator.plant import LoadSwitch, MISMATCH, make_physics
    from bellowpair.firmware_host.analysis.segments import error_statistics
    from bellowpair.firmware_host.runlog import read_log
    from bellowpair.firmware_host.emulator.world import InProcessRig

    config = load_config(EMULATED, {"setpoint.schedule": "0:0.001,20:-0.001"})
    factors = dict(MISMATCH, k0=1.05, L0=1.03, D_s=0.95)
    sim = InProcessRig(make_physics(config, factors=factors), ("LHS", "RHS"),
                       steps_per_m=config.steps_per_m, noise_std_mbar=0.5,
                       position_noise_m=1e-5, max_steps=16000, boot_s=0.05, stable_ms=200)
    assert sim.physics.phys.k0 == pytest.approx(config.phys.k0 * 1.05)
    with Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
             ports=list(sim.ports.values()), discovery=DISCOVERY) as rig:
        result = rig.run(tmp_path / "run.csv", duration_s=40.0,
                         on_phase=LoadSwitch(sim, 0.1))
    assert result.status == "completed", result.message
    segments = error_statistics(read_log(tmp_path / "run.csv")).segments
    assert [s.settled for s in segments] == [True, True]
    assert all(abs(s.final_error_m) <= 0.05e-3 for s in segments)


def test_a_refused_loop_leaves_no_log_behind(tmp_path):
    config = _config(tmp_path)
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig

    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=200)
    with Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
             ports=list(sim.ports.values()), discovery=DISCOVERY) as rig:
        with pytest.raises(ValueError, match=r"duration_s = nan is not allowed: expected a "
                                             r"finite real number > 0 s"):
            rig.loop(tmp_path / "run.csv", duration_s=float("nan"))
        assert not (tmp_path / "run.csv").exists() and not (tmp_path / "run.json").exists()
        assert rig.run(tmp_path / "run.csv", duration_s=0.5).status == "completed"


def test_a_start_refused_after_the_handshake_is_a_confirmed_stop(tmp_path):
    """The pumps are calibrated (and live) when the loop is refused: leaving the rig stops
    them, each confirmed by its D frame."""
    config = _config(tmp_path)
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig

    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=200)
    with Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
             ports=list(sim.ports.values()), discovery=DISCOVERY) as rig:
        assert all(p.state == "active" for p in sim.pumps.values())
        with pytest.raises(ValueError, match=r"duration_s = -1"):
            rig.loop(tmp_path / "run.csv", duration_s=-1)
    assert _stopped_confirmed(sim) and rig.unconfirmed == []


def test_a_failed_calibration_is_a_confirmed_stop_or_a_loud_one(tmp_path):
    """A calibration that times out stops both pumps, confirmed; if one cannot confirm, the
    rig raises StopUnconfirmed (chained to the timeout) instead of the timeout."""
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig
    from bellowpair.firmware_host.errors import PumpTimeout, StopUnconfirmed

    config = _config(tmp_path)
    for hang in (False, True):
        sim = make_in_process_rig(config, boot_s=0.05, stable_ms=60_000)
        if hang:
            sim.at(3.0, sim.pumps["RHS"].stop_answering)
        rig = Rig(config, clock=sim.clock,
                  position=CallablePosition(sim.position_m, sim.clock.now),
                  ports=list(sim.ports.values()), discovery=DISCOVERY,
                  calibration_timeout_s=10.0)
        with pytest.raises(StopUnconfirmed if hang else PumpTimeout) as err:
            rig.__enter__()
        if hang:
            assert err.value.key == "RHS" and isinstance(err.value.__cause__, PumpTimeout)
            assert sim.pumps["LHS"].state == "handshake"
            assert not sim.pumps["LHS"].driver_enabled
            assert [e.key for e in rig.unconfirmed] == ["RHS"]
        else:
            assert _stopped_confirmed(sim) and rig.unconfirmed == []


@pytest.mark.parametrize("gap_s", [0.5, 2.0])
def test_a_pump_silent_in_calibration_is_hung_after_the_configured_gap(tmp_path, gap_s):
    """firmware.calibration_frame_gap_s bounds the silence the rig waits through in
    calibration (measured in simulated time from the last frame)."""
    import dataclasses

    from bellowpair.firmware_host.emulator.plant import make_in_process_rig
    from bellowpair.firmware_host.errors import PumpTimeout, StopUnconfirmed

    config = _config(tmp_path)
    config = dataclasses.replace(config, firmware=dataclasses.replace(
        config.firmware, calibration_frame_gap_s=gap_s))
    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=60_000)
    sim.at(3.0, sim.pumps["RHS"].stop_answering)
    rig = Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
              ports=list(sim.ports.values()), discovery=DISCOVERY, calibration_timeout_s=30.0)
    with pytest.raises(StopUnconfirmed) as err:  # the hung pump cannot confirm its stop
        rig.__enter__()
    timeout = err.value.__cause__
    assert isinstance(timeout, PumpTimeout) and "calibration frame" in str(timeout)
    assert timeout.key == "RHS" and timeout.elapsed_s == pytest.approx(gap_s, abs=0.1)


def test_the_faulting_cycle_has_its_row(tmp_path):
    """Over-pressure in the control phase: the row of the cycle whose reply was refused is
    there, with the targets that were sent."""
    config = _config(tmp_path, limit=1100.0)

    def inject(sim):
        sim.at(6.0, lambda: sim.pumps["RHS"].override_pressure(11500))  # 1150 mbar

    sim, result = _in_process(config, inject=inject, log_path=tmp_path / "run.csv")
    assert result.status == "fault" and result.fault.kind == "over_pressure"
    assert result.fault.key == "RHS"
    rows = _rows(tmp_path / "run.csv")
    assert len(rows) == result.cycles and int(rows[-1]["p2_raw_dmbar"]) < 11500
    assert rows[-1]["phase"] == "control"
    last_sent = [line for line in sim.pumps["RHS"].received if line.startswith(b"S")
                 and line != b"SClosed"][-1]
    assert int(last_sent[1:]) == int(rows[-1]["steps2_target"])


# ------------------------------------- the real firmware's faults and quirks (reference v2)

def _stopped_confirmed(sim):
    """Every emulated pump is back in its handshake state with its driver off, and sent its
    D frame: a stop that was confirmed (closing the port does not stop the newer firmware)."""
    return all(p.state == "handshake" and not p.driver_enabled
               and any(b"D " + key.encode() in s for s in p.sent)
               for key, p in sim.pumps.items())


def _end_reason(path):
    return json.loads(sidecar_path(path).read_text())["end_reason"]


def test_a_wrapped_pressure_field_is_an_over_pressure(tmp_path):
    """3300 mbar is sent as -32536: an over-pressure, named as such (it used to be a
    malformed frame)."""
    config = _config(tmp_path)

    def inject(sim):
        sim.at(6.0, lambda: sim.pumps["RHS"].override_pressure(33000))

    sim, result = _in_process(config, inject=inject, log_path=tmp_path / "run.csv")
    assert result.status == "fault" and result.fault.kind == "over_pressure", result.message
    assert result.fault.key == "RHS"
    assert "field -32536 is negative" in result.message and "3276.8 mbar" in result.message
    assert _stopped_confirmed(sim) and result.exit_code == 1


def test_an_aliased_reading_is_an_implausible_jump(tmp_path):
    """6600 mbar is sent as 464 (46.4 mbar): a plausible-looking field, an impossible
    jump."""
    config = _config(tmp_path)

    def inject(sim):
        sim.at(6.0, lambda: sim.pumps["LHS"].override_pressure(66000))

    sim, result = _in_process(config, inject=inject, log_path=tmp_path / "run.csv")
    assert result.status == "fault" and result.fault.kind == "pressure_jump", result.message
    assert result.fault.key == "LHS" and "to 46.4 mbar absolute" in result.message
    assert _stopped_confirmed(sim)


def test_a_limit_switch_is_recognised_and_the_pumps_stopped(tmp_path):
    """The newer firmware's signature: the board freezes ~0.43 s, its count jumps 800 steps
    back and runs back up with the driver off; the loop names it before the count has
    caught up (no watchdog fault: the default watchdog outlasts the freeze)."""
    config = load_config(EMULATED, {"syringe.start_steps": 1200, "control.start_hold_s": 0.3,
                                    "setpoint.schedule": "0"})

    def inject(sim):
        sim.at(6.0, sim.pumps["LHS"].trigger_limit)

    sim, result = _in_process(config, inject=inject, log_path=tmp_path / "run.csv")
    assert result.status == "fault" and result.fault.kind == "limit_switch", result.message
    assert result.fault.key == "LHS" and "probable limit-switch hit" in result.message
    assert "clock stalled" in result.message
    assert _stopped_confirmed(sim)
    assert "limit_switch fault" in _end_reason(tmp_path / "run.csv")


def test_slipped_ticks_are_counted_not_faulted(tmp_path):
    config = _config(tmp_path)
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig

    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=200, slip_probability=0.05,
                              seed=4)
    with Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
             ports=list(sim.ports.values()), discovery=DISCOVERY) as rig:
        result = rig.run(tmp_path / "run.csv", duration_s=10.0)
    assert result.status == "completed", result.message
    rows = _rows(tmp_path / "run.csv")
    slipped = sum(int(r["slipped"]) for r in rows)
    assert slipped == result.slipped > 0
    assert slipped <= sum(p.slipped_ticks for p in sim.pumps.values())
    meta = json.loads(sidecar_path(tmp_path / "run.csv").read_text())
    assert meta["metadata"]["loop"]["slipped_cycles"] == slipped
    # A slip is a late reply, never a fault, and the loop's time stays on its grid.
    assert max(float(r["io"]) for r in rows) > 0.0625


def test_the_end_of_a_run_is_a_confirmed_stop(tmp_path):
    config = _config(tmp_path)
    sim, result = _in_process(config, duration_s=1.0, log_path=tmp_path / "run.csv")
    assert result.status == "completed" and result.exit_code == 0
    assert all(isinstance(f, fh.protocol.DisabledFrame) for f in result.stopped.values())
    assert _stopped_confirmed(sim)


def test_step_targets_respect_the_boards_steps_per_tick(tmp_path):
    """A controller asking for more than the board makes in one cycle is clamped to the
    firmware's ~62 steps per tick, and the clamped column says so."""
    class Jumpy(LoopController):
        name = "jumpy"

        def step(self, inp):
            return ControlOutput(0.0, 0.0, plunger_target_m=(
                inp.plunger_target_m[0] + 200 / 400e3, inp.plunger_target_m[1]))

    config = _config(tmp_path)
    sim, result = _in_process(config, controller=Jumpy(), duration_s=1.0,
                              log_path=tmp_path / "run.csv")
    rows = [r for r in _rows(tmp_path / "run.csv") if r["phase"] == "control"]
    moves = [int(b["steps1_target"]) - int(a["steps1_target"]) for a, b in zip(rows, rows[1:])]
    assert moves and all(m == 62 for m in moves)
    assert all(r["clamped"] == "1" for r in rows)


def test_calibration_is_bounded_by_its_travel_and_reports_progress(tmp_path):
    """Calibration at ~0.10 mm/s can take minutes: the bound follows from the longest
    travel at that speed, and a progress line comes every 5 s."""
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig

    config = _config(tmp_path)
    assert config.calibration_timeout_s == pytest.approx(
        1.25 * (1.0 + 2526 / 41.7 + 4.0) + 5.0)
    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=12_000)
    lines = []
    with Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
             ports=list(sim.ports.values()), discovery=DISCOVERY, progress=lines.append) as rig:
        assert rig.calibration_timeout_s == config.calibration_timeout_s
        assert all(p.state == "active" for p in sim.pumps.values())
    assert lines[0] == ("calibrating pumps LHS, RHS (at most 87 s: up to 2526 steps at 41.7 "
                        "steps/s into 830-840 mbar, then 4 s stable at <= 860 mbar)")
    ticks = [line for line in lines[1:] if line.startswith("calibrating (")]
    assert [line.split(" s of")[0] for line in ticks] == ["calibrating (5", "calibrating (10"]
    # The countdown runs (the plant starts in the band): ~12 - (5 - 1) s left at 5 s.
    left = float(re.search(r"LHS 83\d\.\d mbar, ([\d.]+) s of stable time to go",
                           ticks[0]).group(1))
    assert 7.5 <= left <= 8.5
    assert _stopped_confirmed(sim)


@pytest.mark.parametrize("reference, says", [
    ("atmosphere", "relative to the atmosphere, control.atmosphere_mbar = 1013.25 mbar"),
    ("start", "relative to each sensor's mean reading over the start hold")])
def test_the_logs_pressure_unit_says_what_it_is_relative_to(tmp_path, reference, says):
    """The review's defect: the unit said 'relative to the atmosphere' whatever
    control.pressure_reference was."""
    from bellowpair.firmware_host.analysis.fig4 import fig4_series
    from bellowpair.firmware_host.runlog import read_log

    config = load_config(EMULATED, {"control.pressure_reference": reference,
                                    "control.start_hold_s": 0.3, "setpoint.schedule": "0"})
    sim, result = _in_process(config, duration_s=0.5, log_path=tmp_path / "run.csv")
    assert result.status == "completed", result.message
    units = json.loads(sidecar_path(tmp_path / "run.csv").read_text())["units"]
    assert units["P1"] == units["P2"] == f"Pa ({says})"
    series = fig4_series(read_log(tmp_path / "run.csv"))
    labels = [line.label for panel in series.panels for line in panel.lines]
    assert f"$P_1$ ({says})" in labels and f"$P_2$ ({says})" in labels


def _table(start_m):
    from bellowpair.firmware_host.openloop import OpenLoopTable

    return OpenLoopTable.from_points([-1e-3, 0.0, 2e-3], [start_m + 3e-4, start_m,
                                                          start_m - 6e-4],
                                     [start_m - 3e-4, start_m, start_m + 6e-4],
                                     start_m=start_m)


def test_an_open_loop_table_from_another_start_is_refused_before_anything_moves(tmp_path):
    """The review's defect: the table's start check ended as a host error with a traceback.
    With the pre-fill the start is known: refused at once (nothing was sent to the pumps
    after calibration); without it, a clean loop fault."""
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig
    from bellowpair.firmware_host.openloop import OpenLoopController

    config = _config(tmp_path)  # start_steps 200: 0.5 mm
    controller = OpenLoopController(_table(1e-3), syringe_area_m2=config.syringe_area_m2)
    with pytest.raises(ParameterError, match=r"plunger 1 position at the start of open-loop "
                                             r"control = 0.0005 is not allowed: expected "
                                             r"the table's start_m = 0.001 m within 1e-05 m"):
        HostLoop.check_controller(config, controller, SetpointSchedule.parse("0"))
    sim = make_in_process_rig(config, boot_s=0.05, stable_ms=200)
    with Rig(config, clock=sim.clock, position=CallablePosition(sim.position_m, sim.clock.now),
             ports=list(sim.ports.values()), discovery=DISCOVERY) as rig:
        sent = {k: len(p.received) for k, p in sim.pumps.items()}
        with pytest.raises(ParameterError, match=r"the table's start_m = 0.001 m"):
            rig.loop(tmp_path / "run.csv", controller=controller)
        assert {k: len(p.received) for k, p in sim.pumps.items()} == sent  # nothing sent
        # Without the pre-fill the plungers' start is only known when control starts.
        result = rig.run(tmp_path / "run.csv", controller=controller, prefill=False,
                         duration_s=1.0)
    assert result.status == "fault" and result.fault.kind == "refused", result.message
    assert "start of open-loop control" in result.message and result.exit_code == 1
    assert _stopped_confirmed(sim)


# ------------------------------------------------------------- the controller protocol's hooks

class _Minimal(LoopController):
    """Only what a controller must define: step."""

    def step(self, inp):
        return ControlOutput(0.0, 0.0)


def test_a_minimal_controller_runs_through_the_loop_on_the_hooks_defaults(tmp_path):
    config = _config(tmp_path)
    sim, result = _in_process(config, controller=_Minimal(), duration_s=0.5,
                              log_path=tmp_path / "run.csv")
    assert result.status == "completed", result.message
    assert result.control_cycles >= 10
    meta = json.loads(sidecar_path(tmp_path / "run.csv").read_text())
    assert meta["metadata"]["controller"] == meta["metadata"]["loop"]["controller"] == \
        "_Minimal"
    assert "controller_details" not in meta["metadata"]
    assert meta["columns"] == list(CycleRecord.columns())
    assert _stopped_confirmed(sim)


class _Leveled(LoopController):
    """Every optional hook overridden: its own columns, a duration, details, checks."""

    name = "leveled"
    log_columns = (("level", "index"),)
    duration_s = 0.4

    def __init__(self):
        self.checked = []

    def step(self, inp):
        return ControlOutput(0.0, 0.0)

    def log_values(self, t_s):
        return {"level": 7}

    def check_setpoints(self, schedule):
        self.checked.append(("setpoints", schedule.values_m))

    def check_start(self, plunger_m):
        self.checked.append(("start", tuple(plunger_m)))

    def describe(self):
        return {"levels": 1}


def test_the_loop_calls_every_hook_of_the_controller(tmp_path):
    config = _config(tmp_path)
    controller = _Leveled()
    sim, result = _in_process(config, controller=controller, duration_s=None,
                              log_path=tmp_path / "run.csv")
    assert result.status == "completed", result.message
    start_m = 200 / config.steps_per_m
    assert controller.checked == [("setpoints", (0.0,)), ("start", (start_m, start_m))]
    rows = _rows(tmp_path / "run.csv")
    # Its duration, 0.4 s of control (not the default: the schedule's end plus 10 s).
    t_control = [float(r["t"]) for r in rows if r["phase"] == "control"]
    assert len(t_control) == result.control_cycles
    assert max(t_control) < 0.4 <= max(t_control) + 2 / 20.84
    assert {r["level"] for r in rows if r["phase"] == "control"} == {"7"}
    assert {r["level"] for r in rows if r["phase"] != "control"} == {"-1"}
    meta = json.loads(sidecar_path(tmp_path / "run.csv").read_text())
    assert meta["units"]["level"] == "index"
    assert meta["metadata"]["controller_details"] == {"levels": 1}
    assert meta["metadata"]["controller"] == "leveled"


def test_a_controller_must_be_a_loop_controller(tmp_path):
    class Duck:
        name = "duck"

        def reset(self, first):
            pass

        def step(self, inp):
            return ControlOutput(0.0, 0.0)

    config = _config(tmp_path)
    log = HostLoop.open_log(tmp_path / "x.csv", config)
    with pytest.raises(TypeError, match=r"controller must be a LoopController"):
        HostLoop(config, {1: None, 2: None}, None, clock=MonotonicClock(), log=log,
                 initial={1: None, 2: None}, controller=Duck())
    with pytest.raises(TypeError, match=r"controller must be a LoopController"):
        HostLoop.open_log(tmp_path / "y.csv", config, controller=Duck())
    with pytest.raises(TypeError, match=r"abstract method.*step"):
        type("NoStep", (LoopController,), {})()


def test_the_summary_percentiles_are_the_packages(tmp_path):
    """compute p50/p99 in the sidecar are bellowpair.stats.percentile (linear), not a
    nearest rank."""
    from bellowpair.stats import percentile

    config = _config(tmp_path)
    sim, result = _in_process(config, duration_s=0.5, log_path=tmp_path / "run.csv")
    loop_meta = json.loads(sidecar_path(tmp_path / "run.csv").read_text())["metadata"]["loop"]
    assert loop_meta["compute_p50_s"] == percentile(result.compute_s, 50)
    assert loop_meta["compute_p99_s"] == percentile(result.compute_s, 99)
    ordered = sorted(result.compute_s)
    h = (len(ordered) - 1) * 0.99
    lo = int(h)
    expected = ordered[lo] + (h - lo) * (ordered[min(lo + 1, len(ordered) - 1)] - ordered[lo])
    assert loop_meta["compute_p99_s"] == pytest.approx(expected, rel=1e-12)


def test_a_full_disk_stops_every_pump_and_says_so(tmp_path, monkeypatch):
    """The run log's writer hits a full disk (/dev/full: ENOSPC) mid-run: the next row is
    refused, the pumps are stopped (each stop confirmed) and the end reason says why."""
    import os

    loops = []
    run = HostLoop.run
    monkeypatch.setattr(HostLoop, "run", lambda self: (loops.append(self), run(self))[1])
    full = os.open("/dev/full", os.O_WRONLY)
    config = _config(tmp_path)

    def inject(sim):
        def fill():
            loops[0].log._thread.fd = full
        sim.at(6.0, fill)

    try:
        sim, result = _in_process(config, inject=inject, log_path=tmp_path / "run.csv")
    finally:
        os.close(full)
    assert result.status == "fault" and result.fault.kind == "log", result.message
    assert "No space left on device" in result.message and result.exit_code == 1
    assert _stopped_confirmed(sim)
    reason = _end_reason(tmp_path / "run.csv")
    assert reason.startswith("log fault") and "not in the file" in reason
