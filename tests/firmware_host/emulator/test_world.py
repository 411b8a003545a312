"""firmware_host.emulator.world: the rig in one process and in simulated time, driven
through the real SerialTransport, FrameParser and LegacyAsciiProtocol (pyserial's URL
mechanism), the real firmware state machine and the real compiled physics.  Only the
pseudo-terminals and real time are replaced; the pty emulator is the reference the frames
are compared with."""

import math
import time

import numpy as np
import pytest
import serial

from bellowpair.firmware_host.clock import Clock
from bellowpair.firmware_host.errors import (HandshakeError, MalformedFrame, PortError,
                                             PumpFault, PumpTimeout)
from bellowpair.firmware_host.emulator.firmware import (EARLIER, NEWER, TICK_HZ, LegacyFirmware,
                                                      LegacyFirmwareEmulator)
from bellowpair.firmware_host.emulator.physics import RigPhysics
from bellowpair.firmware_host.position import CallablePosition
from bellowpair.firmware_host.protocol import (BAUDRATE, CalibrationDone, LegacyAsciiProtocol,
                                               StepReply, encode_frame,
                                               wrap_pressure_field)
from bellowpair.firmware_host.emulator.world import RX_BUFFER_BYTES, InProcessRig, SimClock
from bellowpair.firmware_host.discovery import discover
from bellowpair.firmware_host.transport import SerialTransport
from bellowpair.model import ParameterError, PhysicalParams

MAX_STEPS = 16_000
PROTO = LegacyAsciiProtocol(max_steps=MAX_STEPS)
BYTE_S = 10.0 / BAUDRATE  # 8N1
PERIOD_S = 1.0 / TICK_HZ
# A compliant rig (tubing, bellows, air: an effective bulk modulus of 2e7 Pa, ~0.18 bar a
# plunger step into a blocked actuator), whose hydraulic mode (1.6e3 rad/s) a 0.1 ms RK4
# step resolves (omega_h dt = 0.16 <= 0.2).
COMPLIANT = PhysicalParams().replace(Gamma0=2e7)
SHORT = dict(boot_s=0.02, stable_ms=250)
# The newer firmware's calibration moves the plunger until 830 < P < 840 mbar.  A step of
# this rig is ~0.1-0.2 bar, far more than that band: these rigs start in it, at 835 mbar, and
# calibrate in place (the motion is tested on a softer rig in test_legacy_firmware).
IN_BAND_PA = 835e2 - 1.01325e5
REST = 8350  # the sensors' reading there [0.1 mbar]


def in_band(**kwargs) -> dict:
    kwargs.setdefault("state", [0.0, 0.0, IN_BAND_PA, IN_BAND_PA])
    return kwargs


def compliant_physics(**kwargs) -> RigPhysics:
    return RigPhysics(phys=COMPLIANT, dt_s=1e-4, **in_band(**kwargs))


@pytest.fixture
def rigs():
    """Make rigs; unplug them at the end."""
    made = []

    def make(physics=None, **kwargs):
        rig = InProcessRig(physics if physics is not None else compliant_physics(), **kwargs)
        made.append(rig)
        return rig

    yield make
    for rig in made:
        rig.close()


@pytest.fixture
def transports():
    opened = []
    yield opened
    for t in opened:
        t.close(timeout_s=0.3, check=False)


def active_pumps(rig, transports, **discovery):
    pumps = discover(list(rig.ports.values())[::-1], list(rig.keys), PROTO, clock=rig.clock,
                     **discovery)
    transports.extend(pumps.values())
    for pump in pumps.values():
        pump.wait_calibration(60.0)
    return pumps


def wire_s(data: bytes) -> float:
    return len(data) * BYTE_S


# ------------------------------------------------------------------------------ discovery

def test_discover_handshake_and_calibration_at_the_real_timings(rigs, transports):
    """The protocol's own timings (2 s reset wait, 0.5 s resend, 1 s boot, 4 s stable),
    in simulated time, through pyserial and the real transport."""
    rig = rigs()
    wall0 = time.perf_counter()
    pumps = discover(list(rig.ports.values())[::-1], ["LHS", "RHS"], PROTO, clock=rig.clock)
    transports.extend(pumps.values())
    t_found = rig.clock.now()
    assert {k: p.port for k, p in pumps.items()} == rig.ports
    assert all(p.phase == "calibrating" and p.clock is rig.clock for p in pumps.values())
    # The reset wait is slept on the rig's clock, then one probe and one key line per port,
    # each a few bytes on the wire.
    assert PROTO.reset_wait_s <= t_found < PROTO.reset_wait_s + 0.01
    for key, sim in rig.pumps.items():
        assert sim.received == [PROTO.probe_request().strip(), key.encode()]
        assert sim.state == "calibrating" and sim.firmware.discarding

    frames = {key: [] for key in pumps}
    done = {key: pump.wait_calibration(60.0, on_frame=frames[key].append)
            for key, pump in pumps.items()}
    # The firmware's rule: a frame per tick while stable time remains (4000 ms at 48 ms a
    # tick, counted from the first tick in band, after the 1 s discard), then the done frame.
    expected = math.ceil(4000 / (1000 * PERIOD_S))
    for key, pump in pumps.items():
        remaining = [f.remaining_ms for f in frames[key]]
        assert len(remaining) == expected
        assert remaining[0] == 4000 and remaining == sorted(remaining, reverse=True)
        rest = rig.physics.pressure_abs_dmbar(1 if key == "LHS" else 2)
        assert rest == REST
        assert done[key] == CalibrationDone(0, key, rest, done[key].millis_ms)
        assert pump.phase == "active" and rig.pumps[key].state == "active"
    simulated = rig.clock.now()
    assert simulated > PROTO.reset_wait_s + NEWER.handshake_discard_s + expected * PERIOD_S
    wall = time.perf_counter() - wall0
    print(f"\ndiscovery + calibration: {simulated:.3f} s simulated in {wall:.3f} s wall")


def test_discovery_reports_a_silent_in_process_pump(rigs):
    rig = rigs()
    rig.pumps["RHS"].stop_answering()
    with pytest.raises(HandshakeError, match=r"no port answered key\(s\) RHS") as info:
        discover(rig.ports.values(), ["LHS", "RHS"], PROTO, clock=rig.clock,
                 handshake_timeout_s=3.0)
    assert info.value.outcomes[rig.ports["RHS"]] == \
        f"no key line within 3 s (probe {PROTO.probe_request()!r} sent every 0.5 s)"
    # Nothing was started, and the waits were simulated: 2 s reset + 3 s of probing RHS.
    assert rig.pumps["LHS"].state == "handshake"
    assert rig.clock.now() == pytest.approx(PROTO.reset_wait_s + 3.0, abs=0.01)


# ------------------------------------------------------------------------------ same firmware

def _normal(frame):
    """A frame without its timing: (type, key, steps, pressure)."""
    return (type(frame).__name__, getattr(frame, "key", None), getattr(frame, "steps", None),
            getattr(frame, "pressure_dmbar", None))


def _script(pumps, emu, wait):
    """The same command sequence on a pty emulator or an in-process pump: the frames it
    gives back, without timings."""
    pump = pumps["LHS"]
    frames = []
    calibration = []
    frames.append(_normal(pump.wait_calibration(10.0, on_frame=calibration.append)))
    pressure = emu.variant.calibrated_pressure_dmbar
    assert calibration and {(f.key, f.pressure_dmbar) for f in calibration} == {("LHS", pressure)}
    for target in (50, 200, 120):
        frames.append(_normal(pump.exchange(target, timeout_s=1.0)))
        wait(0.4)  # enough for the count to reach the target, at either step rate
        frames.append(_normal(pump.exchange(target, timeout_s=1.0)))
    for raw in (b"S0003\n", b"S99999\n", b"Sxyz\n"):  # clamped by the firmware
        pump.send(raw)
        frames.append(_normal(pump.read_frame(1.0)))
        wait(0.4)
    if emu.variant.limit_faults:
        emu.trigger_limit()
        with pytest.raises(PumpFault) as info:
            pump.exchange(100, timeout_s=1.0)
        frames.append(_normal(info.value.frame))
    frames.append(_normal(pump.close(timeout_s=1.0)))
    return frames


@pytest.mark.parametrize("variant", [EARLIER, NEWER], ids=lambda v: v.name)
def test_a_command_sequence_gives_the_same_frames_on_the_pty_and_in_process(
        rigs, transports, variant):
    pressure = variant.calibrated_pressure_dmbar  # earlier 850, newer 835 mbar: in band
    options = dict(SHORT, variant=variant, max_steps=400)
    if variant.calibration_band_dmbar is None:
        options["set_point_dmbar"] = pressure
    protocol = LegacyAsciiProtocol(max_steps=400)
    discovery = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)

    with LegacyFirmwareEmulator("LHS", pressure_dmbar=pressure, **options) as emu:
        pumps = discover([emu.port], ["LHS"], protocol, **discovery)
        transports.extend(pumps.values())
        on_pty = _script(pumps, emu, time.sleep)
        pty_received = emu.received

    rig = rigs(**options)
    sim = rig.pumps["LHS"]
    sim.override_pressure(pressure)  # the pty emulator's fixed reading, whatever the physics
    pumps = discover([rig.ports["LHS"]], ["LHS"], protocol, clock=rig.clock, **discovery)
    transports.extend(pumps.values())
    in_process = _script(pumps, sim, lambda s: rig.clock.sleep_until(rig.clock.now() + s))

    assert in_process == on_pty
    assert sim.received == pty_received
    # And the frames are what the firmware's rules say, not merely equal.
    replies = [f for f in on_pty if f[0] == "StepReply"]
    assert [r[2] for r in replies] == [0, 50, 50, 200, 200, 120, 120, 10, 400]
    assert on_pty[-1] == (("LimitFrame" if variant.limit_faults else "DisabledFrame"),
                          "LHS", None, pressure)


# ------------------------------------------------------------------------------ timing

@pytest.mark.parametrize("variant", [EARLIER, NEWER], ids=lambda v: v.name)
def test_reply_latency_in_simulated_time(rigs, transports, variant):
    """The earlier firmware answers as soon as the command is in; the newer one 15 ms after
    its next tick, so its reply comes 15 ms to one tick period + 15 ms (plus the wires)
    after the command (slips off: see test_legacy_firmware)."""
    rig = rigs(variant=variant, slip_probability=0.0, **SHORT)
    pump = active_pumps(rig, transports)["LHS"]
    fw = rig.pumps["LHS"].firmware
    rig.clock.sleep_until(rig.clock.now() + 1.0)  # past any quiet time the host keeps
    latencies = []
    for i in range(24):
        # Commands at phases spread over the tick: 2 ms apart modulo the period.
        rig.clock.sleep_until(rig.clock.now() + 0.1 + 0.002 * i)
        t_sent = rig.clock.now()
        target = 10 + i % 4  # a few steps: no over-pressure in the blocked pair
        reply = pump.exchange(target, timeout_s=0.5)
        latency = rig.clock.now() - t_sent
        wires = wire_s(PROTO.step_request(target)) + \
            wire_s(encode_frame(reply, step_width=variant.step_width))
        if variant.serial_on_tick:
            delay = variant.reply_delay_s
            assert wires + delay < latency <= PERIOD_S + delay + wires + 1e-9
            # The reply left 15 ms after a tick: the next tick is one period after that tick.
            assert fw.next_event_s() - PERIOD_S == pytest.approx(
                rig.clock.now() - wire_s(encode_frame(reply, step_width=6)) - delay, abs=1e-9)
        else:
            assert latency == pytest.approx(wires, rel=1e-9)
        latencies.append(latency)
    if variant.serial_on_tick:
        assert max(latencies) - min(latencies) > PERIOD_S / 2  # it waited for the tick


def _cycle_times(rig, pumps, pipelined, n=40):
    """Simulated time of each cycle of a loop that exchanges with both pumps."""
    starts = []
    for k in range(n):
        starts.append(rig.clock.now())
        if pipelined:  # both commands first, then both replies
            for pump in pumps.values():
                pump.send(PROTO.step_request(100))
            for pump in pumps.values():
                assert isinstance(pump.read_frame(0.5), StepReply)
        else:
            for pump in pumps.values():
                pump.exchange(100, timeout_s=0.5)
    return np.diff(starts)


def test_two_newer_pumps_exchanged_one_after_the_other_take_two_ticks_a_cycle(
        rigs, transports):
    """discover starts the pumps one start-echo apart (< 1 ms), so their ticks are nearly
    in phase: the second command misses the second pump's tick by the first reply's wire
    time, and a loop of exchange(LHS); exchange(RHS) runs at half the tick rate.  Sending
    both commands before reading both replies keeps the 20.83 Hz.  (Slips off: a slipped
    tick makes a cycle a tick longer.)"""
    rig = rigs(slip_probability=0.0, **SHORT)
    pumps = active_pumps(rig, transports)
    ticks = {k: rig.pumps[k].firmware.next_event_s() for k in pumps}
    phase = (ticks["RHS"] - ticks["LHS"]) % PERIOD_S
    assert 0 < phase < 1e-3
    sequential = _cycle_times(rig, pumps, pipelined=False)
    pipelined = _cycle_times(rig, pumps, pipelined=True)
    assert np.mean(sequential[2:]) == pytest.approx(2 * PERIOD_S, abs=1e-6)
    assert np.mean(pipelined[2:]) == pytest.approx(PERIOD_S, abs=1e-6)


# ------------------------------------------------------------------------------ faults
# The transport's behaviour -- discovery, calibration, the exchange, the stops, the link
# faults (L frames, garbage, truncated replies, silence, a vanished port, the newer
# firmware's wrapped over-pressure) -- is tested once on both backends
# (tests/firmware_host/test_transport.py, the ``backend`` fixture); here: what only the
# in-process world has (simulated time, an unplugged device, overrides, scheduled faults).

def test_a_vanished_device_is_a_port_error_and_cannot_be_reopened(rigs, transports):
    """Unplugged (close_port): the port error says the device is gone, and the URL cannot be
    opened again.  (The port error itself, and the firmware stopped: test_transport's
    test_the_port_closed_mid_run_is_a_port_error, on both backends.)"""
    rig = rigs(**SHORT)
    pump = active_pumps(rig, transports)["LHS"]
    pump.exchange(100)
    rig.pumps["LHS"].close_port()
    with pytest.raises(PortError, match=r"pump LHS on bpsim://rig\d+/LHS: (read|write).* "
                                        r"failed: device disconnected"):
        pump.exchange(100)
    pump.close(check=False)
    with pytest.raises(PortError, match=r"cannot open the port: could not open port "
                                        r"bpsim://rig\d+/LHS: the device has vanished"):
        SerialTransport(rig.ports["LHS"], PROTO, clock=rig.clock)


def test_a_hung_pump_times_out_after_the_deadline_in_simulated_time(rigs, transports):
    rig = rigs(**SHORT)
    pump = active_pumps(rig, transports)["LHS"]
    rig.pumps["LHS"].stop_answering()
    t0, wall0 = rig.clock.now(), time.perf_counter()
    with pytest.raises(PumpTimeout, match=r"pump LHS on bpsim://rig\d+/LHS: no step reply to "
                                          r"b'S0100\\n' within 20 s \(waited 20.000 s\)") as info:
        pump.exchange(100, timeout_s=20.0)
    wall = time.perf_counter() - wall0
    assert rig.clock.now() - t0 == pytest.approx(20.0, abs=1e-9)
    assert info.value.elapsed_s == pytest.approx(20.0, abs=1e-9)
    assert wall < 20.0  # simulated: 20 s of rig time passed, far less real time
    rig.pumps["LHS"].resume_answering()
    assert isinstance(pump.exchange(100, timeout_s=0.5), StepReply)


def test_a_pressure_override_holds_over_the_physics_until_released(rigs, transports):
    """override_pressure: the sensor reads the given value whatever the physics says, until
    released.  (What the newer firmware then sends, a wrapped 16-bit field and no fault:
    test_transport's test_the_newer_firmware_sends_no_l_frame_and_a_limit_is_silent, on
    both backends.)"""
    rig = rigs(**SHORT)
    pump = active_pumps(rig, transports)["LHS"]
    rig.pumps["LHS"].override_pressure(40_000)
    rig.clock.sleep_until(rig.clock.now() + 0.2)  # physics updates do not undo an override
    assert rig.pumps["LHS"].pressure_dmbar == 40_000
    assert rig.pumps["LHS"].pressure_override_dmbar == 40_000
    reply = pump.exchange(10)  # the floor: 10 steps, ~2 bar in the closed pair
    # The override on the wire: the 16-bit field wraps, 4000 mbar is sent as -25536.
    assert reply.pressure_dmbar == wrap_pressure_field(40_000) == -25536
    assert reply.pressure_abs_pa == 400_000.0
    rig.pumps["LHS"].override_pressure(None)
    assert rig.pumps["LHS"].pressure_override_dmbar is None
    rig.clock.sleep_until(rig.clock.now() + 0.01)
    # The physics' reading again, from the same (last) physics state.
    assert rig.pumps["LHS"].pressure_dmbar == rig.physics.pressure_abs_dmbar(1) != 40_000
    assert pump.exchange(10).pressure_dmbar < 40_000


def test_faults_scheduled_mid_run(rigs, transports):
    """at(): the pump hangs at a chosen simulated time; the loop's first exchange after it
    times out, every one before it was answered."""
    rig = rigs(**SHORT)
    pumps = active_pumps(rig, transports)
    t_hang = rig.clock.now() + 1.0
    rig.at(t_hang, rig.pumps["RHS"].stop_answering)
    answered = []
    with pytest.raises(PumpTimeout, match=r"pump RHS .*no step reply") as info:
        for k in range(100):
            rig.clock.sleep_until(t_hang - 1.0 + k / 20.84)
            pumps["LHS"].exchange(100, timeout_s=0.25)
            t_sent = rig.clock.now()
            pumps["RHS"].exchange(100, timeout_s=0.25)
            answered.append(t_sent)
    assert answered and max(answered) < t_hang <= t_sent + 0.25
    assert info.value.timeout_s == 0.25
    with pytest.raises(ParameterError, match=r"InProcessRig.at t_s = 1.0 is not allowed: "
                                             r"expected >= the rig's time now"):
        rig.at(1.0, rig.pumps["RHS"].resume_answering)


# ------------------------------------------------------------------------------ physics

def test_filling_actuator_1_raises_P1_and_moves_the_payload_to_minus_x(rigs, transports):
    rig = rigs(**SHORT)
    pumps = active_pumps(rig, transports)
    start = rig.snapshot()
    target = 10
    for _ in range(6):  # 3 steps (7.5 um of plunger) an exchange, actuator 2 held
        target += 3
        pumps["LHS"].exchange(target, timeout_s=1.0)
        pumps["RHS"].exchange(10, timeout_s=1.0)
    rig.clock.sleep_until(rig.clock.now() + 0.2)
    end = rig.snapshot()
    assert end["fault"] is None
    assert end["P1"] > start["P1"] + 100.0  # Pa
    assert end["x"] < start["x"] - 1e-6  # m
    # The firmware reports the physics' reading (absolute, 0.1 mbar) of the last update.
    assert rig.pumps["LHS"].pressure_dmbar == rig.physics.pressure_abs_dmbar(1) > REST + 1
    reply = pumps["LHS"].exchange(target, timeout_s=1.0)
    # 18 steps: ~4.3 bar, above 3276.7 mbar, where the 16-bit field wraps to a negative one.
    assert reply.steps == target
    assert rig.pumps["LHS"].pressure_dmbar > 32767 and reply.pressure_dmbar < 0
    assert reply.pressure_abs_pa > (REST + 1) * 10
    # The position channel: the physics' state at its own (simulated) time.
    position = CallablePosition(rig.position_m, rig.clock.now)
    sample = position.read()
    assert sample.x_m == rig.snapshot()["x"]
    assert rig.clock.now() - rig.physics_period_s < sample.t_s <= sample.received_s


def _fill_then_wait(rigs, transports, reopen):
    rig = rigs(**SHORT)
    pumps = active_pumps(rig, transports)
    pumps["LHS"].exchange(40)
    rig.clock.sleep_until(rig.clock.now() + 0.3)
    assert pumps["LHS"].exchange(40).steps == 40
    t_filled = rig.clock.now()
    port = None
    if reopen:
        # Stopped (SClosed: the driver off), the port closed and opened again: the board
        # resets (DTR) and its count restarts at 0 -- a change of the count's origin, not a
        # motion.  Nothing is sent: it waits in its handshake state.
        pumps["LHS"].close()
        port = serial.serial_for_url(rig.ports["LHS"], timeout=0)
    rig.clock.sleep_until(t_filled + 5.0)
    return rig, port, rig.snapshot()


def test_the_count_reset_moves_no_fluid_the_calibration_motion_does(rigs, transports):
    _, _, kept = _fill_then_wait(rigs, transports, reopen=False)
    rig, port, reset = _fill_then_wait(rigs, transports, reopen=True)
    assert kept["pumps"]["LHS"]["steps"] == 40
    assert reset["pumps"]["LHS"]["steps"] == 0
    assert reset["pumps"]["LHS"]["state"] == "handshake"
    # The plunger is where it was: 40 steps in, on the fixed axis.
    assert kept["pumps"]["LHS"]["plunger_steps"] == reset["pumps"]["LHS"]["plunger_steps"] \
        == 40.0
    # 40 steps (57 mm^3) into the closed pair, shared by both sides: ~3.6 bar each.
    assert kept["P1"] > 2e5 and kept["P2"] > 2e5
    # The physics did not see the count jump 40 -> 0: the same state to the last bit.
    assert [reset[k] for k in ("t_s", "x", "p", "P1", "P2")] == \
        [kept[k] for k in ("t_s", "x", "p", "P1", "P2")]
    # A new handshake starts a calibration: at ~1.2 bar absolute it moves the plunger out
    # (after the 1 s discard, 41.7 steps/s), and the fluid with it, back to the band.
    try:
        port.write(b"LHS\n")
        rig.clock.sleep_until(rig.clock.now() + 3.0)
        after = rig.snapshot()
    finally:
        port.close()
    assert after["fault"] is None and after["pumps"]["LHS"]["state"] == "active"
    assert after["pumps"]["LHS"]["steps"] == 0  # calibrated again, the count zeroed again
    assert after["pumps"]["LHS"]["plunger_steps"] < 10.0
    assert after["P1"] < kept["P1"] - 1.5e5


def test_leaving_the_envelope_stops_the_physics_and_the_pumps_go_on_answering(
        rigs, transports):
    rig = rigs(RigPhysics(**in_band()), **SHORT)  # water: one blocked step is ~18 bar
    pumps = active_pumps(rig, transports)
    pumps["LHS"].exchange(60, timeout_s=1.0)
    pumps["RHS"].exchange(10, timeout_s=1.0)
    rig.clock.sleep_until(rig.clock.now() + 0.1)
    assert rig.fault is not None
    assert rig.fault.startswith("physics stopped at t = ")
    assert "is outside the validity envelope" in rig.fault
    t_state, _ = rig.position_m()
    rig.clock.sleep_until(rig.clock.now() + 0.5)
    assert rig.position_m()[0] == t_state  # a stale source: its time no longer advances
    replies = [pumps[k].exchange(60, timeout_s=1.0) for k in ("LHS", "RHS")]
    assert all(isinstance(r, StepReply) for r in replies)


# ------------------------------------------------------------------------------ determinism

def _noisy_run(rigs, transports, seed):
    rig = rigs(compliant_physics(), noise_std_mbar=0.5, position_noise_m=1e-5, seed=seed,
               slip_probability=0.0, **SHORT)
    pumps = active_pumps(rig, transports)
    replies, positions = [], []
    t0 = rig.clock.now()
    for k in range(40):
        rig.clock.sleep_until(t0 + k / 20.84)
        s = math.sin(2 * math.pi * 0.5 * k / 20.84)
        replies.append(pumps["LHS"].exchange(int(round(30 + 20 * s)), timeout_s=0.25))
        replies.append(pumps["RHS"].exchange(int(round(30 - 20 * s)), timeout_s=0.25))
        positions.append(rig.position_m())
    for pump in pumps.values():
        replies.append(pump.close())
    return replies, positions, rig.snapshot()


def test_same_seed_same_run(rigs, transports):
    a = _noisy_run(rigs, transports, seed=7)
    b = _noisy_run(rigs, transports, seed=7)
    c = _noisy_run(rigs, transports, seed=8)
    assert a == b
    assert a[2]["fault"] is None and a[2]["P1"] > 1e5  # the run did fill the actuators
    pressures = lambda run: [r.pressure_dmbar for r in run[0]]  # noqa: E731
    assert pressures(a) != pressures(c)
    steps = lambda run: [r.steps for r in run[0] if isinstance(r, StepReply)]  # noqa: E731
    assert steps(a) == steps(c)  # the noise reaches the sensors only (slips are off)


def _slipping_run(rigs, seed):
    rig = rigs(seed=seed, slip_probability=0.25, **SHORT)
    port = serial.serial_for_url(rig.ports["LHS"], timeout=0)
    try:
        rig.run_until(0.05)
        port.write(b"LHS\n")
        rig.run_until(1.5)
        port.read(10_000)
        times = []
        for k in range(30):
            port.write(b"S0010\n")
            t_sent = rig.now_s
            port.timeout = 1.0
            assert port.read_until(b"E").endswith(b"E")
            times.append(round(rig.now_s - t_sent, 9))
            rig.run_until(rig.now_s + 0.0313)  # phases spread over the tick
        return times, rig.pumps["LHS"].slipped_ticks, rig.pumps["RHS"].firmware.seed
    finally:
        port.close()


def test_the_rig_seed_sets_the_firmwares_slips(rigs):
    a, b, c = (_slipping_run(rigs, seed) for seed in (7, 7, 8))
    assert a == b and a[1] > 0  # the same seed, the same slipped ticks
    assert a[0] != c[0] and a[2] != c[2]
    assert max(a[0]) > PERIOD_S + NEWER.reply_delay_s  # a slipped reply waits a tick more
    lhs, rhs = (rigs(seed=7).pumps[k].firmware.seed for k in ("LHS", "RHS"))
    assert lhs != rhs  # each pump its own


# ------------------------------------------------------------------------------ the long loop

@pytest.mark.slow
def test_a_60_s_exchange_loop_at_20_84_hz(rigs, transports):
    """One minute of rig time: the host's plain loop, exchange with each pump every period
    of 20.84 Hz, antagonistic targets, with sensor noise; report the wall time."""
    rig = rigs(noise_std_mbar=0.5, **SHORT)
    pumps = active_pumps(rig, transports)
    period = 1 / 20.84
    t0 = rig.clock.now()
    wall0 = time.perf_counter()
    k = 0
    followed = 0
    while rig.clock.now() < t0 + 60.0:
        rig.clock.sleep_until(t0 + k * period)
        s = math.sin(2 * math.pi * 0.25 * (rig.clock.now() - t0))
        targets = {"LHS": int(round(30 + 20 * s)), "RHS": int(round(30 - 20 * s))}
        for key, pump in pumps.items():
            reply = pump.exchange(targets[key], timeout_s=0.25)
            assert isinstance(reply, StepReply)
            followed += abs(reply.steps - targets[key]) <= 3
        k += 1
    wall = time.perf_counter() - wall0
    simulated = rig.clock.now() - t0
    snap = rig.snapshot()
    print(f"\n60 s loop: {simulated:.2f} s simulated in {wall:.2f} s wall "
          f"({simulated / wall:.0f}x real time), {k} cycles = {k / simulated:.2f} Hz, "
          f"x = {snap['x'] * 1e3:.4f} mm, P1 = {snap['P1'] / 1e5:.3f} bar")
    assert snap["fault"] is None
    assert k > 60.0 * 20.84 / 2 - 2  # at least every other period (see the two-tick test)
    assert followed > 0.9 * 2 * k  # the counts follow the slowly moving targets
    assert snap["P1"] > 1e5 and snap["P2"] > 1e5


# ------------------------------------------------------------------------------ the port

def test_the_port_behaves_as_a_pyserial_port_in_simulated_time(rigs):
    rig = rigs(**SHORT)
    url = rig.ports["LHS"]
    port = serial.serial_for_url(url, baudrate=BAUDRATE, timeout=0)
    try:
        assert port.is_open and rig.pumps["LHS"].state == "booting"  # DTR reset the board
        t0 = rig.clock.now()
        assert port.read(1) == b"" and rig.clock.now() == t0  # timeout 0: no waiting
        port.timeout = 0.5
        assert port.read(1) == b"" and rig.clock.now() == pytest.approx(t0 + 0.5, abs=1e-12)
        assert port.write(b"?\n") == 2
        t1 = rig.clock.now()
        assert port.read(4) == b"LHS\n"  # the key line, after both wires
        assert rig.clock.now() == pytest.approx(t1 + wire_s(b"?\n") + wire_s(b"LHS\n"),
                                                rel=1e-12)
        assert port.in_waiting == 0
        port.write(b"LHS\n")
        assert port.read_until(b"\n") == b"LHS\n"
        t_echo = rig.clock.now()
        port.timeout = 1.5  # the first frame comes ~1.015 s after the echo (the discard)
        frame = port.read_until(b"E")
        assert frame.endswith(b"E") and b"LHS," in frame
        assert rig.clock.now() - t_echo == pytest.approx(1.0 + 0.015 + wire_s(frame),
                                                         abs=1e-3)
        port.timeout = None
        with pytest.raises(serial.SerialException, match=r"timeout=None would wait forever"):
            port.read(1000)
        with pytest.raises(serial.SerialException, match=r"could not open port .*: it is "
                                                         r"already open"):
            serial.serial_for_url(url)
    finally:
        port.close()
    assert not port.is_open
    # The newer firmware does not notice the port close: it calibrates on, driver enabled.
    assert rig.pumps["LHS"].state == "calibrating" and rig.pumps["LHS"].driver_enabled
    with pytest.raises(serial.PortNotOpenError):
        port.read(1)


def test_an_unread_port_drops_bytes_beyond_its_buffer(rigs):
    rig = rigs(stable_ms=60_000)
    port = serial.serial_for_url(rig.ports["LHS"], timeout=0)
    try:
        rig.clock.sleep_until(1.5)
        port.write(b"LHS\n")
        rig.clock.sleep_until(20.0)  # calibration frames pile up: ~20 bytes at 20.83 Hz
        assert port.in_waiting == RX_BUFFER_BYTES
        assert rig.pumps["LHS"].dropped_bytes > 0
    finally:
        port.close()


@pytest.mark.parametrize("url, message", [
    ("bpsim://nowhere/LHS", r"no in-process rig 'nowhere'"),
    ("bpsim://{id}/TOP", r"rig rig\d+ has no pump 'TOP' \(its pumps: LHS, RHS\)"),
    ("bpsim://{id}", r"expected a URL bpsim://<rig-id>/<KEY>"),
])
def test_a_bad_url_is_a_port_error(rigs, url, message):
    rig = rigs()
    url = url.format(id=rig.id)
    with pytest.raises(PortError, match=rf"cannot open the port: could not open port .*{message}"):
        SerialTransport(url, PROTO, clock=rig.clock)


def test_a_closed_rig_is_unplugged(rigs):
    rig = rigs()
    url = rig.ports["LHS"]
    port = serial.serial_for_url(url, timeout=0)
    rig.close()
    with pytest.raises(serial.SerialException, match=r"device disconnected"):
        port.write(b"?\n")
    port.close()
    with pytest.raises(serial.SerialException, match=r"no in-process rig"):
        serial.serial_for_url(url)


# ------------------------------------------------------------------------------ the clock

def test_sim_clock():
    rig = InProcessRig(compliant_physics())
    try:
        clock = rig.clock
        assert isinstance(clock, Clock) and isinstance(clock, SimClock)
        clock.sleep_until(1.25)
        assert clock.now() == 1.25 and rig.snapshot()["t_s"] == pytest.approx(1.25)
        clock.sleep_until(0.5)  # passed: at once
        assert clock.now() == 1.25
        clock.sleep_until(np.float32(1.5))  # any real number
        assert clock.now() == 1.5
        for bad in (float("nan"), float("inf"), "1", None):
            with pytest.raises(ValueError, match=r"sleep_until t_s = .*: expected a finite "
                                                 r"time in s"):
                clock.sleep_until(bad)
    finally:
        rig.close()


def test_a_scheduled_action_must_not_wait(rigs):
    rig = rigs()
    rig.at(0.5, lambda: rig.clock.sleep_until(1.0))
    with pytest.raises(RuntimeError, match=r"a scheduled action must not wait"):
        rig.clock.sleep_until(2.0)


# ------------------------------------------------------------------------------ validation

def test_bad_rig_parameters_are_refused(rigs):
    with pytest.raises(TypeError, match=r"physics must be a RigPhysics"):
        InProcessRig("water")
    with pytest.raises(ValueError, match=r"keys = \('LHS', 'LHS'\): the two pumps need "
                                         r"distinct keys"):
        InProcessRig(compliant_physics(), ("LHS", "LHS"))
    with pytest.raises(ValueError, match=r"expected two pump keys"):
        InProcessRig(compliant_physics(), ("LHS",))
    with pytest.raises(ParameterError, match=r"InProcessRig.physics_period_s = 0 is not "
                                             r"allowed: expected > 0 s"):
        InProcessRig(compliant_physics(), physics_period_s=0)
    with pytest.raises(TypeError, match=r"unknown firmware option\(s\) \['colour'\]"):
        InProcessRig(compliant_physics(), colour="red")
    with pytest.raises(ParameterError, match=r"steps_per_m = -1.0 is not allowed: "
                                             r"expected > 0 steps/m"):
        InProcessRig(compliant_physics(), steps_per_m=-1.0)
    with pytest.raises(ParameterError, match=r"max_steps = 5 is not allowed: expected an "
                                             r"integer >= min_steps = 10"):
        InProcessRig(compliant_physics(), max_steps=5)
    rig = rigs()
    with pytest.raises(ParameterError, match=r"LHS pressure override = 1.5 is not allowed: "
                                             r"expected an integer in 0.1 mbar absolute"):
        rig.pumps["LHS"].override_pressure(1.5)
    with pytest.raises(ParameterError, match=r"LHS pressure override = '9000' is not allowed"):
        rig.pumps["LHS"].override_pressure("9000")
    with pytest.raises(TypeError, match=r"action must be callable"):
        rig.at(1.0, "stop")


# ------------------------------------------------------------------------------ the core

def test_the_firmware_core_gives_its_output_the_uart_time_on_the_wire():
    out = []
    fw = LegacyFirmware("LHS", variant="earlier", boot_s=0.5, stable_ms=0,
                        sink=lambda data, t: out.append((data, t)))
    fw.on_open(10.0)
    assert fw.state == "booting" and fw.next_event_s() == 10.5
    fw.on_bytes(b"?\n", 10.2)  # the bootloader drops it
    fw.advance(10.5)
    assert fw.state == "handshake" and out == []
    fw.on_bytes(b"?\n?\n", 11.0)  # two lines at once: the second reply waits for the first
    assert [data for data, _ in out] == [b"LHS\n", b"LHS\n"]
    assert [t for _, t in out] == pytest.approx([11.0 + 4 * BYTE_S, 11.0 + 8 * BYTE_S],
                                                rel=1e-15)
    fw.on_bytes(b"LHS\n", 12.0)
    assert fw.state == "calibrating" and fw.next_event_s() == pytest.approx(12.0 + PERIOD_S)
    fw.advance(12.0 + PERIOD_S)  # stable_ms = 0: done on the first tick
    assert fw.state == "active" and out[-1][0].startswith(b"0000LHS,8500,")
    fw.on_bytes(b"S0100\n", 13.0)  # the earlier firmware answers at once
    assert out[-1] == (b"0000,8500,3000E", pytest.approx(13.0 + 15 * BYTE_S, rel=1e-15))
    dt = 1 / 64  # exact in binary: whole steps are not at the mercy of rounding
    assert fw.plunger_steps(13.0 + dt) == 1500 * dt  # the step-rate limit, 1500 steps/s
    fw.advance(13.0 + dt)
    assert fw.steps == int(1500 * dt) and fw.target == 100


def test_the_firmware_core_ticks_once_per_call_when_late():
    # (No discard and no reply delay here: the first tick a period after the key, its frame
    # written at the tick.)
    fw = LegacyFirmware("LHS", boot_s=0.0, stable_ms=10_000, discard_s=0.0, reply_delay_s=0.0)
    sent = []
    fw.sink = lambda data, t: sent.append(data)
    fw.on_open(0.0)
    fw.on_bytes(b"LHS\n", 0.0)
    fw.advance(5 * PERIOD_S + 0.001)  # five ticks late
    assert len([s for s in sent if s.endswith(b"E")]) == 1
    assert fw.next_event_s() == pytest.approx(6 * PERIOD_S + 0.001)


def test_two_calibrations_are_followed_in_turn_and_no_frame_is_lost():
    """LHS stays out of its band for 15 s (its plunger still on its way); RHS finishes after
    its 4 s and keeps nothing unread meanwhile.  Read one after the other, RHS's frames would
    have overflowed the 4 KiB input buffer (~10 s of frames)."""
    from bellowpair.firmware_host.emulator.physics import RigPhysics
    from bellowpair.firmware_host.protocol import LegacyAsciiProtocol
    from bellowpair.firmware_host.emulator.world import InProcessRig
    from bellowpair.firmware_host.discovery import discover
    from bellowpair.firmware_host.transport import SerialTransport
    from bellowpair.model import PhysicalParams

    # Both start in the newer firmware's band (835 mbar); LHS's sensor is held at 900 mbar,
    # out of it, with a plunger that does not move (calibration_rate 0: the physics stays
    # valid meanwhile), then let go after 15 s.
    sim = InProcessRig(RigPhysics(phys=PhysicalParams().replace(Gamma0=2e7), **in_band()),
                       boot_s=0.05, stable_ms=4000, calibration_rate_steps_per_s=0.0)
    found = discover(list(sim.ports.values()), ["LHS", "RHS"], LegacyAsciiProtocol(16000),
                     clock=sim.clock, reset_wait_s=0.1)
    sim.pumps["LHS"].override_pressure(9000)  # 900 mbar: 60 mbar above the band
    sim.at(sim.now_s + 15.0, lambda: sim.pumps["LHS"].override_pressure(None))
    seen = {"LHS": 0, "RHS": 0}

    def count(frame):
        seen[frame.key] += 1

    try:
        lhs, rhs = SerialTransport.wait_calibrations([found["LHS"], found["RHS"]], 30.0,
                                                     on_frame=count)
        assert lhs.key == "LHS" and rhs.key == "RHS"
        assert sim.now_s > 15.0
        assert sim.pumps["RHS"].dropped_bytes == 0 and sim.pumps["LHS"].dropped_bytes == 0
        # Every calibration frame RHS sent was read (about 4 s of them at 20.83 Hz).
        sent = sum(1 for data in sim.pumps["RHS"].sent if data[4:7] == b"RHS")
        assert seen["RHS"] == sent >= 80
        assert seen["LHS"] > 15.0 * 20.0
    finally:
        for t in found.values():
            t.close(check=False)


# ------------------------------------- stops the host must not miss (the review's cases)

def _live(rig, keys, wait_s=0.5):
    """Start the pumps ``keys`` behind the host's back (an earlier host that died), then
    close their ports: the boards (reset_on_open=False) stay as they are."""
    for key in keys:
        port = serial.serial_for_url(rig.ports[key], timeout=0)
        rig.run_until(rig.now_s + 0.1)
        port.write(key.encode() + b"\n")
        rig.run_until(rig.now_s + wait_s)
        port.close()


def test_a_start_whose_echo_is_lost_is_still_stopped(rigs):
    """The key reached the board (it calibrates) but its echo was cut by line noise: the
    transport is 'starting', and the stop that follows is confirmed."""
    rig = rigs(boot_s=0.05, stable_ms=30_000)
    pump = discover([rig.ports["RHS"]], ["RHS"], PROTO, activate=False, clock=rig.clock,
                    reset_wait_s=0.1)["RHS"]
    rig.pumps["RHS"].truncate_next_frame(2)  # the echo "RHS\n" arrives as "RH"
    with pytest.raises((MalformedFrame, HandshakeError, PumpTimeout)):
        pump.start(timeout_s=0.4)
    assert pump.phase == "starting" and pump.running
    assert rig.pumps["RHS"].state == "calibrating"
    final = pump.close()
    assert final is not None and final.key == "RHS"
    assert rig.pumps["RHS"].state == "handshake" and not rig.pumps["RHS"].driver_enabled


def test_discovery_that_fails_on_one_start_stops_both(rigs, monkeypatch):
    rig = rigs(boot_s=0.05, stable_ms=30_000)
    start = SerialTransport.start

    def noisy_start(self, key=None, *args, **kwargs):
        if (key or self.key) == "RHS":
            rig.pumps["RHS"].truncate_next_frame(2)  # line noise cuts RHS's echo
        return start(self, key, *args, **kwargs)

    monkeypatch.setattr(SerialTransport, "start", noisy_start)
    with pytest.raises((MalformedFrame, HandshakeError, PumpTimeout)):
        discover(list(rig.ports.values()), ["LHS", "RHS"], PROTO, clock=rig.clock,
                 reset_wait_s=0.1)
    rig.run_until(rig.now_s + 5.0)
    for key, sim in rig.pumps.items():
        assert sim.state == "handshake" and not sim.driver_enabled, key


def test_discovery_goes_on_past_a_port_that_fails_and_stops_the_live_boards(rigs):
    """The earlier firmware in its fault state answers every line with L (a PumpFault in
    identify): discovery still probes the next port, whose live board it stops."""
    rig = rigs(variant="earlier", boot_s=0.05, stable_ms=250, reset_on_open=False)
    _live(rig, ["LHS", "RHS"], wait_s=0.6)
    assert all(p.state == "active" for p in rig.pumps.values())
    rig.pumps["LHS"].trigger_limit()
    assert rig.pumps["LHS"].state == "fault"
    with pytest.raises(HandshakeError, match=r"no port answered key\(s\) LHS") as err:
        discover(list(rig.ports.values()), ["LHS", "RHS"], PROTO, activate=False,
                 clock=rig.clock, reset_wait_s=0.1)
    assert "fault frame" in err.value.outcomes[rig.ports["LHS"]]
    assert "found live" in err.value.outcomes[rig.ports["RHS"]]
    assert rig.pumps["RHS"].state == "handshake" and not rig.pumps["RHS"].driver_enabled


@pytest.mark.parametrize("stable_ms", [250, 300, 350])
def test_a_live_board_that_finishes_calibrating_during_its_stop_is_confirmed(rigs,
                                                                            stable_ms):
    """Found calibrating, it completes while it reads SClosed a byte a tick: its D then
    comes with a step reply, which is consumed -- no false alarm, no second stop."""
    rig = rigs(boot_s=0.05, reset_on_open=False, stable_ms=stable_ms)
    for key, at_s in (("LHS", 0.1), ("RHS", 0.5)):  # an earlier host started them
        port = serial.serial_for_url(rig.ports[key], timeout=0)
        rig.run_until(at_s)
        port.write(key.encode() + b"\n")
        port.close()
    rig.run_until(1.0)
    pumps = discover(list(rig.ports.values()), ["LHS", "RHS"], PROTO, activate=False,
                     clock=rig.clock, reset_wait_s=0.1)
    for key, pump in pumps.items():
        assert pump.found_live in ("calibrating", "running", "active"), key
        assert pump.stop_error is None and pump.phase == "identified"
        assert rig.pumps[key].state == "handshake" and not rig.pumps[key].driver_enabled
        assert not pump._pending  # nothing left over for the next answer
        pump.close()
