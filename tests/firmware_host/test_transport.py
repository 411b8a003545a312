"""firmware_host.transport against the emulated firmware: discovery by handshake key,
calibration, the step exchange and closing, the stops, the quiet window after the key echo,
live boards, and the fault suite (silence, L frame, garbage, truncation, the port vanishing,
a pump reset).  Every test that the in-process world can express runs once, parametrized
over both backends (the ``backend`` fixture): real pseudo-terminals and pyserial in real
time, and the in-process ``bpsim://`` world in simulated time.  A few tests stay on real
pseudo-terminals only (see "real pseudo-terminals only" below: why each does)."""

import re
import threading
import time

import pytest
import serial

from bellowpair.firmware_host.clock import MonotonicClock
from bellowpair.firmware_host.errors import (FrameError, HandshakeError, MalformedFrame,
                                             PortError, PumpError, PumpFault, PumpTimeout,
                                             StopUnconfirmed, UnexpectedFrame)
from bellowpair.firmware_host.emulator.firmware import (EARLIER, NEWER, LegacyFirmwareEmulator,
                                                        resolve_variant)
from bellowpair.firmware_host.protocol import (CalibrationDone, CalibrationFrame,
                                               DisabledFrame, LegacyAsciiProtocol,
                                               LimitFrame, StepReply)
from bellowpair.firmware_host.discovery import discover
from bellowpair.firmware_host.transport import Deadline, SerialTransport, stop_pumps

MAX_STEPS = 400
PROTO = LegacyAsciiProtocol(max_steps=MAX_STEPS)
# Fast but real: the firmware's 20.83 Hz tick and 115200-baud timing, a short boot and a
# short calibration.
FAST = dict(boot_s=0.02, stable_ms=250, max_steps=MAX_STEPS)
DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)
SLACK_S = 0.5  # for bounds on timeouts: generous, the machine may be loaded


@pytest.fixture
def emulators():
    """Make pty emulators; at the end, stop them and check that no thread is left."""
    made = []

    def make(key, **kwargs):
        emu = LegacyFirmwareEmulator(key, **{**FAST, **kwargs}).start()
        made.append(emu)
        return emu

    yield make
    for emu in made:
        emu.stop()
    assert not any(emu.is_alive() for emu in made)
    assert not [t for t in threading.enumerate() if t.name.startswith("legacy-emulator")]


@pytest.fixture
def transports():
    """Transports to close at the end, whatever the test did."""
    opened = []
    yield opened
    for t in opened:
        t.close(check=False)  # the protocol's bound: the firmware may need seconds


def _exchange_until(pump, target, *, send=None, limit_s=5.0):
    """Exchange until the reply's step count is ``target``; return the replies.  At the host
    loop's pace, on the pump's clock (real or simulated)."""
    replies = []
    clock = pump.clock
    deadline = Deadline(limit_s, clock=clock.now)
    while not replies or replies[-1].steps != target:
        assert not replies or not deadline.expired, \
            f"step count stuck at {[r.steps for r in replies]}"
        if send is None:
            replies.append(pump.exchange(target, timeout_s=1.0))
        else:
            pump.send(send)
            replies.append(pump.read_frame(1.0))
        clock.sleep_until(clock.now() + 1 / 20.84)
    return replies


# ------------------------------------------------------------------- the two backends

class _PtyPump:
    """A pump emulator on a pseudo-terminal, in real time."""

    def __init__(self, emu):
        self.emu = emu
        self.port, self.key = emu.port, emu.key

    def __getattr__(self, name):  # state, steps, target, driver_enabled, received, sent,
        return getattr(self.emu, name)  # variant, the fault injection

    def set_pressure(self, dmbar):
        self.emu.pressure_dmbar = dmbar

    def wait_for_state(self, state):
        return self.emu.wait_for_state(state)


class _SimPump:
    """A pump of an in-process rig (``bpsim://``), in simulated time."""

    def __init__(self, rig, key):
        self.rig, self.sim = rig, rig.pumps[key]
        self.port, self.key = rig.ports[key], key

    def __getattr__(self, name):
        return getattr(self.sim, name)

    def set_pressure(self, dmbar):
        self.sim.override_pressure(dmbar)

    def wait_for_state(self, state, timeout_s=2.0):
        """Let the rig run (simulated time) until the pump is in ``state``."""
        end = self.rig.now_s + timeout_s
        while self.sim.state != state and self.rig.now_s < end:
            self.rig.clock.sleep_until(self.rig.now_s + 0.01)
        return self.sim.state == state

    def plunger_steps(self):
        return self.sim.plunger_steps()


def _soft_rig(keys, **options):
    """An in-process rig whose plant starts in the newer firmware's calibration band
    (835 mbar) and is soft enough (an effective bulk modulus of 2e6 Pa, ~0.02 bar a step)
    for a few hundred steps into the closed pair."""
    from bellowpair.firmware_host.emulator.physics import RigPhysics
    from bellowpair.firmware_host.emulator.world import InProcessRig
    from bellowpair.model import PhysicalParams

    in_band = 835e2 - 1.01325e5
    physics = RigPhysics(phys=PhysicalParams().replace(Gamma0=2e6), dt_s=1e-4,
                         state=[0.0, 0.0, in_band, in_band])
    return InProcessRig(physics, keys, **{**FAST, **options})


class _Backend:
    """Emulated pumps and the transports to them, on one backend.

    ``pumps(keys, **firmware_options)`` -> the emulated pumps (a :class:`_PtyPump` or a
    :class:`_SimPump` each: the same attributes and fault injection); ``discover(ports,
    keys, ...)`` is :func:`discover` on the backend's clock with the fast discovery timings;
    ``start(pump)`` -> an active transport to it; ``active(key, **firmware_options)`` ->
    (an active transport, its emulated pump); ``clock``, ``sleep(s)``.

    On the in-process backend the pumps' sensors read a fixed pressure, as the pty
    emulator's do (its default: the variant's calibrated pressure; ``set_pressure`` to
    change it), whatever the physics does: these tests are about the link, not the plant.
    The world holds two pumps with distinct keys a rig and has one clock a rig: the keys
    asked for share one rig, a spare pump fills it (its port is never opened).
    """

    def __init__(self, kind, emulators, transports):
        self.kind = kind
        self._emulators = emulators
        self._transports = transports
        self.rigs = []
        self.clock = MonotonicClock() if kind == "pty" else None

    def pumps(self, keys=("LHS",), **options):
        keys = tuple(keys)
        if self.kind == "pty":
            return [_PtyPump(self._emulators(key, **options)) for key in keys]
        assert not self.rigs, "one rig a test: one simulated clock"
        assert len(set(keys)) == len(keys) <= 2, "a rig holds two pumps with distinct keys"
        spare = [k for k in ("LHS", "RHS", "TOP") if k not in keys]
        variant = resolve_variant(options.get("variant", "newer"))
        pressure = options.pop("pressure_dmbar", variant.calibrated_pressure_dmbar)
        if variant.calibration_band_dmbar is None:  # the pty emulator's default set point
            options.setdefault("set_point_dmbar", variant.calibrated_pressure_dmbar)
        rig = _soft_rig(keys + tuple(spare[:2 - len(keys)]), **options)
        self.rigs.append(rig)
        self.clock = rig.clock
        for sim in rig.pumps.values():
            sim.override_pressure(pressure)
        return [_SimPump(rig, key) for key in keys]

    def discover(self, ports, keys, protocol=PROTO, **kwargs):
        pumps = discover(ports, keys, protocol, clock=self.clock, **{**DISCOVERY, **kwargs})
        self._transports.extend(pumps.values())
        return pumps

    def start(self, pump):
        transport = self.discover([pump.port], [pump.key])[pump.key]
        transport.wait_calibration(5.0)
        assert transport.phase == "active"
        return transport

    def active(self, key="LHS", **options):
        pump, = self.pumps((key,), **options)
        return self.start(pump), pump

    def sleep(self, seconds):
        self.clock.sleep_until(self.clock.now() + seconds)

    def close(self):
        for t in self._transports:  # before the rigs are unplugged
            t.close(check=False)
        for rig in self.rigs:
            rig.close()


@pytest.fixture(params=["pty", "bpsim"])
def backend(request, emulators, transports):
    """A :class:`_Backend`: pseudo-terminals in real time, or the in-process world."""
    made = _Backend(request.param, emulators, transports)
    yield made
    made.close()


# ------------------------------------------------------------------------------ discovery

@pytest.mark.parametrize("reverse", [False, True], ids=["LHS-first", "RHS-first"])
def test_discovery_learns_which_port_holds_which_pump(backend, reverse):
    lhs, rhs = backend.pumps(("LHS", "RHS"))
    ports = [lhs.port, rhs.port][::-1] if reverse else [lhs.port, rhs.port]
    pumps = backend.discover(ports, ["LHS", "RHS"])
    assert list(pumps) == ["LHS", "RHS"]
    assert (pumps["LHS"].port, pumps["RHS"].port) == (lhs.port, rhs.port)
    assert all(p.phase == "calibrating" for p in pumps.values())
    assert lhs.wait_for_state("calibrating") and rhs.wait_for_state("calibrating")
    # Each pump saw probes (the stop request: in the handshake state it starts nothing) and
    # then its own key, nothing else.
    for emu in (lhs, rhs):
        assert set(emu.received) == {b"SClosed", emu.key.encode()}
        assert emu.received[-1] == emu.key.encode()


def test_discovery_without_activation_starts_nothing(backend):
    lhs, rhs = backend.pumps(("LHS", "RHS"))
    per_key = {"LHS": PROTO, "RHS": LegacyAsciiProtocol(max_steps=200)}  # per-rig limits
    pumps = backend.discover([rhs.port, lhs.port], ["LHS", "RHS"], per_key, activate=False)
    assert {k: p.key for k, p in pumps.items()} == {"LHS": "LHS", "RHS": "RHS"}
    assert {k: p.protocol.max_steps for k, p in pumps.items()} == {"LHS": 400, "RHS": 200}
    assert all(p.phase == "identified" for p in pumps.values())
    assert lhs.state == rhs.state == "handshake"
    assert set(lhs.received) == set(rhs.received) == {b"SClosed"}


def test_discovery_fails_when_a_pump_is_missing_and_starts_none(backend):
    lhs, = backend.pumps(("LHS",))
    with pytest.raises(HandshakeError, match=r"no port answered key\(s\) RHS") as info:
        backend.discover([lhs.port], ["LHS", "RHS"])
    assert info.value.outcomes == {lhs.port: "answered key LHS"}
    assert b"LHS" not in lhs.received  # nothing was started: nothing moves


def test_discovery_reports_a_silent_port_within_its_bound(backend):
    lhs, rhs = backend.pumps(("LHS", "RHS"))
    rhs.stop_answering()
    t0 = backend.clock.now()
    with pytest.raises(HandshakeError) as info:
        backend.discover([lhs.port, rhs.port], ["LHS", "RHS"], handshake_timeout_s=0.4)
    elapsed = backend.clock.now() - t0
    assert 0.4 <= elapsed < 0.4 + DISCOVERY["reset_wait_s"] + SLACK_S
    assert info.value.outcomes[rhs.port] == \
        "no key line within 0.4 s (probe b'SClosed\\n' sent every 0.1 s)"
    assert rhs.port in str(info.value) and "no port answered key(s) RHS" in str(info.value)
    assert lhs.state == "handshake"


def test_discovery_ignores_other_pumps(backend):
    top, lhs = backend.pumps(("TOP", "LHS"))
    pumps = backend.discover([top.port, lhs.port], ["LHS"])
    assert list(pumps) == ["LHS"] and pumps["LHS"].port == lhs.port
    assert top.received == [b"SClosed"] and top.state == "handshake"


def test_discovery_re_sends_probes_lost_while_the_board_boots(backend):
    # The host does not wait long enough for the reset: its first probes fall into the
    # bootloader, and re-sending them every 0.1 s gets the answer.
    lhs, = backend.pumps(("LHS",), boot_s=0.3)
    pumps = backend.discover([lhs.port], ["LHS"], reset_wait_s=0.0)
    assert pumps["LHS"].phase == "calibrating"


def test_an_unopenable_port_is_a_port_error(tmp_path):
    missing = str(tmp_path / "ttyACM9")
    with pytest.raises(PortError, match=rf"pump on {missing}: cannot open the port") as info:
        SerialTransport(missing, PROTO)
    assert isinstance(info.value, OSError)
    with pytest.raises(HandshakeError, match=r"cannot open the port"):
        discover([missing], ["LHS"], PROTO, **DISCOVERY)


# ------------------------------------------------------------------------------ calibration

@pytest.mark.parametrize("variant", [EARLIER, NEWER], ids=lambda v: v.name)
def test_calibration_frames_then_done(backend, variant):
    emu, = backend.pumps(("LHS",), variant=variant)
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    frames = []
    done = pump.wait_calibration(5.0, on_frame=frames.append)
    assert len(frames) >= 3
    assert all(isinstance(f, CalibrationFrame) and f.key == "LHS" for f in frames)
    remaining = [f.remaining_ms for f in frames]
    assert remaining == sorted(remaining, reverse=True) and len(set(remaining)) == len(frames)
    assert remaining[0] <= 250
    if variant is NEWER:  # it stops once 830 < P < 840 mbar
        assert done.key == "LHS" and done.steps == 0 and 8300 < done.pressure_dmbar < 8400
    else:
        assert done == CalibrationDone(0, "LHS", 8500, done.millis_ms)
    assert done.millis_ms >= frames[-1].millis_ms
    assert pump.phase == "active" and emu.wait_for_state("active")
    # The done frame's step count has the variant's width on the wire.
    width = variant.step_width
    assert any(w.startswith(b"0" * width + b"LHS,") for w in emu.sent)


def test_calibration_waits_while_the_pressure_is_out_of_band(backend):
    # 900 mbar: above the newer firmware's 830-840 mbar stop band (a fixed reading: the
    # plunger moves, the reading stays).
    emu, = backend.pumps(("LHS",), pressure_dmbar=9000)
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    frames = []
    with pytest.raises(PumpTimeout, match=r"no end of calibration \(CalibrationDone frame\) "
                                          r"within 1.6 s"):
        pump.wait_calibration(1.6, on_frame=frames.append)
    assert frames and {f.remaining_ms for f in frames} == {250}
    assert emu.steps < 0  # it withdrew the plunger, ~2 steps a tick
    emu.set_pressure(8350)
    assert isinstance(pump.wait_calibration(5.0), CalibrationDone)


def test_a_calibration_that_stops_sending_frames_times_out(backend):
    emu, = backend.pumps(("LHS",), stable_ms=10_000)
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    pump.read_frame(2.0)  # the first frame comes a second after the echo
    emu.stop_answering()
    t0 = backend.clock.now()
    with pytest.raises(PumpTimeout, match=r"pump LHS on .*: no calibration frame within 0.2 s"):
        pump.wait_calibration(5.0, frame_timeout_s=0.2)
    assert backend.clock.now() - t0 < 0.2 + SLACK_S
    # It answers again: the stop is confirmed (a hung pump could only be reported after the
    # whole stop bound: test_a_pump_that_never_confirms_is_reported_loudly).
    emu.resume_answering()
    assert isinstance(pump.close(), DisabledFrame) and not emu.driver_enabled


# ------------------------------------------------------------------------------ active phase

@pytest.mark.parametrize("variant", [EARLIER, NEWER], ids=lambda v: v.name)
def test_exchange_follows_the_clamped_target(backend, variant):
    pump, emu = backend.active(variant=variant)
    up = _exchange_until(pump, 300)
    steps = [r.steps for r in up]
    assert steps[0] == 0 and steps == sorted(steps) and len(set(steps)) >= 3
    # Never faster than the firmware's step-rate limit, by the firmware's own clock.
    for a, b in zip(up, up[1:]):
        assert b.steps - a.steps <= variant.max_step_rate_hz * (b.millis_ms - a.millis_ms + 1) \
            / 1000 + 1
    # Targets the host would refuse, sent raw: the firmware clamps them to [10, maxSteps].
    down = _exchange_until(pump, 10, send=b"S0003\n")
    assert [r.steps for r in down] == sorted((r.steps for r in down), reverse=True)
    assert emu.target == 10
    held = _exchange_until(pump, 10, send=b"S0003\n", limit_s=0.0) + \
        [pump.exchange(10) for _ in range(2)]
    assert {r.steps for r in held} == {10}  # it stays at the floor
    top = _exchange_until(pump, MAX_STEPS, send=b"S99999\n")
    assert [r.steps for r in top] == sorted(r.steps for r in top)
    assert emu.target == MAX_STEPS


def test_the_host_refuses_targets_the_firmware_would_clamp(backend):
    pump, emu = backend.active()
    before = emu.received
    with pytest.raises(ValueError, match=r"step target 9 is outside \[10, 400\] steps"):
        pump.exchange(9)
    with pytest.raises(ValueError, match=r"step target 401 is outside \[10, 400\] steps"):
        pump.exchange(401)
    assert pump.exchange(10).steps == 0  # still in step, nothing sent for the refused ones
    assert emu.received == before + [b"S0010"]


def test_exchange_needs_the_active_phase(backend):
    emu, = backend.pumps(("LHS",))
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    with pytest.raises(RuntimeError, match=r"a step request \(send_step, exchange\) needs the active phase, not "
                                           r"'calibrating'"):
        pump.exchange(100)


# ------------------------------------------------------------------------------ closing

@pytest.mark.parametrize("variant", [EARLIER, NEWER], ids=lambda v: v.name)
def test_close_gets_the_d_frame(backend, variant):
    pump, emu = backend.active("RHS", variant=variant)
    pump.exchange(200)
    final = pump.close()
    assert isinstance(final, DisabledFrame) and final.key == "RHS"
    assert pump.phase == "closed" and not pump.is_open
    assert pump.close() is final  # idempotent: the stop's confirmation
    assert emu.received[-1] == b"SClosed"
    assert not emu.driver_enabled


def test_close_during_calibration_stops_it(backend):
    emu, = backend.pumps(("LHS",), stable_ms=10_000)
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    assert isinstance(pump.read_frame(2.0), CalibrationFrame)
    assert isinstance(pump.close(), DisabledFrame)
    assert not emu.driver_enabled


def test_close_before_start_sends_nothing(backend):
    emu, = backend.pumps(("LHS",))
    pump = backend.discover([emu.port], ["LHS"], activate=False)["LHS"]
    assert pump.close() is None
    assert emu.received == [b"SClosed"]  # the probe: in the handshake state, only the key


def test_after_close_the_pump_can_be_discovered_again(backend):
    emu, = backend.pumps(("LHS",), variant="newer")
    backend.start(emu).close()
    again = backend.start(emu)  # reopening resets the board: handshake, calibration
    assert again.exchange(50).steps == 0


# ------------------------------------------------------------------------------ faults

def test_a_truncated_calibration_frame_is_surfaced(backend):
    emu, = backend.pumps(("LHS",), stable_ms=10_000)
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    pump.read_frame(2.0)  # the first frame comes a second after the echo
    emu.truncate_next_frame()
    with pytest.raises(MalformedFrame, match=rf"pump LHS on {re.escape(emu.port)}: "
                                             r"malformed frame"):
        pump.wait_calibration(2.0)


def test_send_step_then_receive_step_is_one_exchange(backend):
    """The transport owns the step exchange: send both targets first, read both replies
    after (the host loop's way), each reply validated within its own deadline."""
    pump, emu = backend.active()
    sent = pump.send_step(120, timeout_s=1.0)
    assert (sent.steps, sent.request) == (120, b"S0120\n")
    assert sent.deadline.seconds == 1.0
    reply = pump.receive_step(sent)
    assert isinstance(reply, StepReply) and reply.steps == 0  # the count before the move
    assert emu.received[-1] == b"S0120"
    assert 0 < sent.deadline.elapsed() < 1.0
    with pytest.raises(ValueError, match=r"step target 9 is outside \[10, 400\] steps"):
        pump.send_step(9)
    assert emu.received[-1] == b"S0120"  # nothing sent for the refused one


def test_a_pump_back_in_its_handshake_state_is_noticed(backend):
    pump, emu = backend.active(variant="earlier")
    pump.send(b"SClosed\n")  # behind the transport's back
    frame = pump.read_frame(1.0)
    assert isinstance(frame, DisabledFrame) and frame.key == "LHS"
    with pytest.raises(UnexpectedFrame, match=r"the pump is in its handshake state"):
        pump.exchange(100)
    # The host's way out: start it again (in its handshake state it never sends the D frame
    # a stop waits for).
    pump.start()
    assert pump.wait_calibration(5.0).steps == 0 and isinstance(pump.exchange(100), StepReply)
    assert isinstance(pump.close(), DisabledFrame)


def test_a_silent_pump_times_out_within_the_bound(backend):
    pump, emu = backend.active()
    emu.stop_answering()
    clock = pump.clock
    t0 = clock.now()
    with pytest.raises(PumpTimeout, match=rf"pump LHS on {re.escape(emu.port)}: no step reply "
                                          r"to b'S0100\\n' within 0.3 s") as info:
        pump.exchange(100, timeout_s=0.3)
    elapsed = clock.now() - t0
    assert 0.3 <= elapsed < 0.3 + SLACK_S
    assert isinstance(info.value, TimeoutError) and info.value.timeout_s == 0.3
    assert (info.value.port, info.value.key) == (emu.port, "LHS")
    t0 = clock.now()
    with pytest.raises(StopUnconfirmed, match=r"STOP NOT CONFIRMED: no D frame within 0.2 s "
                                              r"\(1 SClosed sent\)"):
        pump.close(timeout_s=0.2)
    assert clock.now() - t0 < 0.2 + SLACK_S
    assert not pump.is_open


def test_a_read_sets_the_ports_timeout_only_where_the_deadline_needs_it(backend):
    """pyserial's timeout setter reconfigures the port: a read leaves a timeout that can
    neither overrun its deadline nor wake before half of it, and still keeps the bound."""
    pump, emu = backend.active()
    port = pump._serial
    port.timeout = 0.9
    assert isinstance(pump.exchange(100, timeout_s=1.0), StepReply)
    assert port.timeout == 0.9  # within [0.5, 1] of the 1 s deadline: left as it was
    emu.stop_answering()
    clock = pump.clock
    for left in (5.0, 1e-4):  # would overrun the 0.3 s bound / would spin: set
        port.timeout = left
        t0 = clock.now()
        with pytest.raises(PumpTimeout, match=r"within 0.3 s"):
            pump.exchange(100, timeout_s=0.3)
        assert 0.3 <= clock.now() - t0 < 0.3 + SLACK_S
        assert port.timeout != left and port.timeout <= 0.3 + 1e-9
    emu.resume_answering()
    assert isinstance(pump.exchange(100, timeout_s=1.0), StepReply)


@pytest.mark.parametrize("cause", ["over-pressure", "limit switch"])
def test_l_frame_is_a_pump_fault_naming_port_and_key(backend, cause):
    pump, emu = backend.active(variant="earlier")
    if cause == "over-pressure":
        emu.set_pressure(35_010)  # above 3500 mbar absolute
    else:
        emu.trigger_limit()
    assert emu.wait_for_state("fault")
    with pytest.raises(PumpFault, match=rf"pump LHS on {re.escape(emu.port)}: fault frame "
                                        r".*limit switch or over-pressure") as info:
        pump.exchange(100)
    assert isinstance(info.value.frame, LimitFrame) and info.value.frame.key == "LHS"
    assert isinstance(info.value, RuntimeError)
    # In its fault state the firmware answers SClosed with L too: close() accepts it.
    assert isinstance(pump.close(), LimitFrame)


def test_the_newer_firmware_sends_no_l_frame_and_a_limit_is_silent(backend):
    pump, emu = backend.active(variant="newer")
    # No over-pressure check, and 4000 mbar does not fit the 16-bit field: it wraps.  The
    # transport hands the frame on; the host's checks (safety.py) name it.
    emu.set_pressure(40_000)
    pump.clock.sleep_until(pump.clock.now() + 0.1)  # the sensor's next reading
    reply = pump.exchange(300)
    assert isinstance(reply, StepReply) and reply.pressure_dmbar == 40_000 - 65_536
    assert reply.wrapped and reply.pressure_abs_pa == 400_000.0
    emu.set_pressure(9000)
    _exchange_until(pump, 300)
    emu.trigger_limit()
    # No L frame: the board freezes, its count jumps 2 mm (800 steps) back, then runs back
    # up to the target with the driver off, and the plunger stays back.
    jumped = pump.exchange(300, timeout_s=1.0)
    assert jumped.steps < 300 - 600
    replies = _exchange_until(pump, 300)
    assert replies[-1].steps == 300 and not emu.driver_enabled
    assert emu.plunger_steps() == pytest.approx(300 - 800, abs=2)
    assert emu.state == "active"


def test_garbage_is_surfaced_then_the_link_resynchronises(backend):
    pump, emu = backend.active(variant="earlier")
    emu.send_raw(b"\xff\x00garbage!")
    with pytest.raises(MalformedFrame, match=rf"pump LHS on {re.escape(emu.port)}: malformed "
                                             r"frame at byte \d+: byte b'\\xff' cannot start "
                                             r"a frame") as info:
        pump.exchange(100)
    assert isinstance(info.value, FrameError) and isinstance(info.value, PumpError)
    assert info.value.data == b"\xff\x00garbage!"
    # The reply that followed the garbage is still there, with its own values.
    assert isinstance(pump.read_frame(1.0), StepReply)
    assert isinstance(pump.exchange(100), StepReply)


@pytest.mark.parametrize("variant", [EARLIER, NEWER], ids=lambda v: v.name)
def test_a_truncated_reply_times_out_then_is_surfaced(backend, variant):
    pump, emu = backend.active(variant=variant)
    emu.truncate_next_frame(keep=6)
    with pytest.raises(PumpTimeout, match=r"no step reply .* within 0.3 s .*6 bytes of an "
                                          r"incomplete frame pending") as info:
        pump.exchange(100, timeout_s=0.3)
    assert len(info.value.pending) == 6
    # The next reply completes the cut one into something malformed: an error, not a reply.
    with pytest.raises(MalformedFrame, match=rf"pump LHS on {re.escape(emu.port)}: malformed "
                                             r"frame at byte \d+: (too many fields|step count "
                                             r"field longer than 10 digits)"):
        pump.exchange(100)
    # The link resynchronises: the next request's reply comes whole, after at most an error
    # for what was left of the cut frame; then the stop is confirmed.  (Closing right away
    # would not be: the parser glues that rest, b'...E', to the D frame's first letter and
    # loses the D frame -- a parser defect, reported -- and the stop waits its whole bound.)
    pump.send(PROTO.step_request(100))
    errors = []
    while True:
        try:
            reply = pump.read_frame(1.0)
            break
        except MalformedFrame as exc:
            errors.append(exc)
            assert len(errors) == 1, errors
    assert isinstance(reply, StepReply) and reply.steps == 100
    assert isinstance(pump.close(), DisabledFrame)


def test_the_port_closed_mid_run_is_a_port_error(backend):
    pump, emu = backend.active()
    pump.exchange(100)
    emu.close_port()
    with pytest.raises(PortError, match=rf"pump LHS on {re.escape(emu.port)}: (read|write).* "
                                        r"failed") as info:
        pump.exchange(100)
    assert isinstance(info.value.__cause__, serial.SerialException)
    assert isinstance(info.value, OSError)
    assert emu.wait_for_state("stopped") and not emu.driver_enabled
    assert pump.close(check=False) is None and not pump.is_open


# ------------------------------------------------------------------------------ Deadline

def test_deadline():
    d = Deadline(0.2)
    assert 0.0 < d.remaining() <= 0.2 and not d.expired
    assert d.sooner(0.05).seconds == pytest.approx(0.05)
    assert d.sooner(5.0).seconds <= 0.2
    assert Deadline.coerce(d) is d and Deadline.coerce(0.1).seconds == 0.1
    expired = Deadline(0.0)
    assert expired.expired and expired.remaining() == 0.0
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match=r"a wait bound must be finite and >= 0 s"):
            Deadline(bad)


def test_deadline_with_a_fake_clock():
    now = [100.0]
    d = Deadline(2.0, clock=lambda: now[0])
    now[0] = 101.5
    assert d.remaining() == pytest.approx(0.5) and d.elapsed() == pytest.approx(1.5)
    now[0] = 102.0
    assert d.expired


# ------------------------------------------------------------------------------ the clock

class RecordingClock:
    """The backend's clock (real or simulated), remembering every sleep_until (what
    discover waits for, and until when) and counting the reads."""

    def __init__(self, inner):
        self.inner = inner
        self.sleeps = []
        self.reads = 0

    def now(self):
        self.reads += 1
        return self.inner.now()

    def sleep_until(self, t_s):
        self.sleeps.append((self.now(), t_s))
        self.inner.sleep_until(t_s)


def test_deadline_coerce_on_a_given_clock():
    now = [10.0]
    d = Deadline.coerce(2.0, clock=lambda: now[0])
    now[0] = 11.5
    assert d.remaining() == pytest.approx(0.5) and not d.expired
    assert d.sooner(0.2).remaining() == pytest.approx(0.2)  # on the same clock
    now[0] = 12.0
    assert d.expired
    assert Deadline.coerce(d, clock=time.monotonic) is d  # a Deadline keeps its own clock


def test_discover_and_the_transports_wait_on_the_given_clock(backend):
    emu, = backend.pumps(("LHS",))
    clock = RecordingClock(backend.clock)
    pumps = discover([emu.port], ["LHS"], PROTO, clock=clock, **DISCOVERY)
    backend._transports.extend(pumps.values())
    pump = pumps["LHS"]
    assert pump.clock is clock
    # The reset wait, once, as a sleep_until on that clock.
    assert len(clock.sleeps) == 1
    asked_at, until = clock.sleeps[0]
    assert until - asked_at == pytest.approx(DISCOVERY["reset_wait_s"], abs=1e-3)
    pump.wait_calibration(5.0)
    reads = clock.reads
    emu.stop_answering()
    with pytest.raises(PumpTimeout, match=r"within 0.2 s"):
        pump.exchange(100, timeout_s=0.2)  # a float timeout: a Deadline on the clock
    assert clock.reads > reads
    # It answers again: the stop, on the same clock, is confirmed.
    emu.resume_answering()
    reads = clock.reads
    assert isinstance(pump.close(), DisabledFrame)
    assert clock.reads > reads


def test_a_clock_must_be_a_clock(backend):
    emu, = backend.pumps(("LHS",))
    with pytest.raises(TypeError, match=r"clock must be a Clock \(now\(\) and "
                                        r"sleep_until\(t_s\)\), got <built-in function "
                                        r"monotonic>"):
        SerialTransport(emu.port, PROTO, clock=time.monotonic)
    with pytest.raises(TypeError, match=r"clock must be a Clock"):
        discover([emu.port], ["LHS"], PROTO, clock=time.monotonic, **DISCOVERY)
    assert emu.received == []  # refused before any port was opened


# ------------------------------------------------- the real firmware's timing (reference v2)

def test_the_first_calibration_frame_comes_a_second_after_the_echo(backend):
    """The firmware discards one line for 1 s after its key echo: the first calibration
    frame is ~1.0 s late, and the host waits for it (it used to give up after 0.5 s)."""
    emu, = backend.pumps(("LHS",))
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    echo_s = pump.key_echo_s
    assert pump.quiet_remaining() > 0.5  # nothing may be sent yet
    first = []
    pump.wait_calibration(10.0, frame_timeout_s=0.5,
                          on_frame=lambda f: first.append(pump.clock.now()) if not first
                          else None)
    assert pump.phase == "active"
    assert 0.9 <= first[0] - echo_s <= 1.0 + SLACK_S


def test_a_stop_sent_in_the_discard_window_is_swallowed_and_the_host_re_sends_it(backend):
    """The defect the real firmware showed: SClosed right after the handshake is discarded
    unanswered, and the boards went on.  The host's stop is confirmed by the D frame."""
    emu, = backend.pumps(("LHS",), stable_ms=30_000)
    pump = backend.discover([emu.port], ["LHS"])["LHS"]
    pump._serial.write(b"SClosed\n")  # behind the transport's back, in the window
    backend.sleep(1.3)
    assert emu.state == "calibrating" and emu.driver_enabled  # swallowed: it goes on
    final = pump.close()
    assert isinstance(final, DisabledFrame) and final.key == "LHS"
    assert pump.stop_confirmation is final and pump.stop_error is None
    assert emu.state == "handshake" and not emu.driver_enabled


def test_a_stop_right_after_the_start_waits_for_the_window_then_is_confirmed(backend):
    emu, = backend.pumps(("RHS",), stable_ms=30_000)
    pump = backend.discover([emu.port], ["RHS"])["RHS"]
    t0 = backend.clock.now()
    final = pump.close()  # inside the quiet window
    assert isinstance(final, DisabledFrame)
    assert backend.clock.now() - t0 >= 0.5  # it waited for the window to pass
    assert emu.state == "handshake" and not emu.driver_enabled
    # In calibration SClosed is read a byte a tick; the answer is the tick's calibration
    # frame, then the D frame.
    sent = b"".join(emu.sent)
    assert re.search(rb"\d{4}RHS,\d+,\d+ED RHS,\d+,\d+E", sent), sent[-80:]


def test_stop_pumps_confirms_each_and_consumes_the_trailing_step_reply(backend):
    lhs, rhs = backend.pumps(("LHS", "RHS"))
    pumps = backend.discover([lhs.port, rhs.port], ["LHS", "RHS"])
    SerialTransport.wait_calibrations(list(pumps.values()), 10.0)
    for p in pumps.values():
        p.exchange(100)
    stopped = stop_pumps(pumps.values())
    assert set(stopped) == {f"LHS on {lhs.port}", f"RHS on {rhs.port}"}
    assert all(isinstance(f, DisabledFrame) for f in stopped.values())
    assert all(p.phase == "identified" for p in pumps.values())
    # The step reply the firmware sends right after D was taken off the stream: nothing
    # is left to be mistaken for the next answer.
    for p in pumps.values():
        assert not p._pending and p._parser.pending == b""
    # Back in the handshake state, the pumps can be started again on the same ports.
    for p in pumps.values():
        p.start()
    SerialTransport.wait_calibrations(list(pumps.values()), 10.0)


def test_a_pump_that_never_confirms_is_reported_loudly(backend, caplog):
    emu, = backend.pumps(("LHS",))
    pump = backend.discover([emu.port], ["LHS"], LegacyAsciiProtocol(
        max_steps=MAX_STEPS, stop_timeout_s=1.5))["LHS"]
    pump.wait_calibration(10.0)
    emu.stop_answering()
    with caplog.at_level("CRITICAL"):
        with pytest.raises(StopUnconfirmed, match=rf"pump LHS on {re.escape(emu.port)}: STOP "
                           r"NOT CONFIRMED: no D frame within 1.5 s \(3 SClosed sent\): its "
                           r"driver may still be enabled -- cut its power") as err:
            pump.close()
    assert err.value.sent == 3 and err.value.key == "LHS"
    assert pump.stop_error is err.value and not pump.is_open
    assert "STOP NOT CONFIRMED" in caplog.text
    assert emu.driver_enabled  # as the message says


# ------------------------------------------------------------------------------ live boards

def test_a_live_board_is_stopped_before_the_handshake_and_said_so(backend):
    """A board opened without a reset (no DTR pulse, or a host restarted after a crash) is
    in its active phase: the probe (SClosed) stops it and does not move it; the host says
    it found it live, then hand-shakes."""
    first, emu = backend.active(reset_on_open=False)
    first.exchange(300)
    backend.sleep(0.5)
    first._serial.close()  # the host dies: the port closes, the firmware does not notice
    first._serial = None
    assert emu.state == "active" and emu.driver_enabled
    again = backend.discover([emu.port], ["LHS"], activate=False)["LHS"]
    assert again.found_live in ("running", "active")
    assert isinstance(again.stop_confirmation, DisabledFrame)
    assert emu.state == "handshake" and not emu.driver_enabled
    assert emu.target == 300  # the probe moved nothing
    assert again.phase == "identified"
    again.start()
    assert again.wait_calibration(10.0).steps == 0


def test_a_live_calibrating_board_is_stopped_before_the_handshake(backend):
    emu, = backend.pumps(("RHS",), reset_on_open=False, stable_ms=30_000)
    first = backend.discover([emu.port], ["RHS"])["RHS"]
    backend.sleep(1.5)  # past the discard: calibrating
    first._serial.close()
    first._serial = None
    assert emu.state == "calibrating"
    again = backend.discover([emu.port], ["RHS"], activate=False)["RHS"]
    assert again.found_live == "calibrating"
    assert emu.state == "handshake" and not emu.driver_enabled


# ------------------------------------------------------- real pseudo-terminals only
# Every test above also runs on real pseudo-terminals.  These stay there alone, because the
# in-process world cannot express them: its rig gives its two pumps one firmware variant
# and distinct keys, and its ports need its simulated clock.

def test_discovery_tells_apart_pumps_of_both_firmware_variants(emulators, transports):
    """Pumps of the two firmware variants on one host (a rig of two variants: the world's
    rig has one variant for both pumps)."""
    lhs, rhs = emulators("LHS"), emulators("RHS", variant="earlier")
    pumps = discover([rhs.port, lhs.port], ["LHS", "RHS"], PROTO, **DISCOVERY)
    transports.extend(pumps.values())
    assert list(pumps) == ["LHS", "RHS"]
    assert (pumps["LHS"].port, pumps["RHS"].port) == (lhs.port, rhs.port)
    assert lhs.wait_for_state("calibrating") and rhs.wait_for_state("calibrating")
    for emu in (lhs, rhs):
        assert set(emu.received) == {b"SClosed", emu.key.encode()}
        assert emu.received[-1] == emu.key.encode()
    lhs_done, rhs_done = SerialTransport.wait_calibrations([pumps["LHS"], pumps["RHS"]], 5.0)
    assert (lhs_done.key, rhs_done.key) == ("LHS", "RHS")
    assert rhs_done == CalibrationDone(0, "RHS", 8500, rhs_done.millis_ms)  # earlier


def test_discovery_refuses_two_ports_with_the_same_key(emulators):
    """Two ports answering the same key (the world's rig refuses two pumps with one key,
    and two rigs would be two clocks)."""
    a, b = emulators("LHS"), emulators("LHS")
    with pytest.raises(HandshakeError, match=r"key\(s\) LHS answered on two ports"):
        discover([a.port, b.port], ["LHS"], PROTO, **DISCOVERY)


def test_a_transport_uses_real_time_by_default(emulators, transports):
    """Without a clock a transport waits in real time (an in-process port needs its rig's
    clock)."""
    emu = emulators("LHS")
    pump = discover([emu.port], ["LHS"], PROTO, **DISCOVERY)["LHS"]
    transports.append(pump)
    assert isinstance(pump.clock, MonotonicClock)


def test_a_sigterm_during_discoverys_last_stop_is_raised_and_stops_the_pumps(backend,
                                                                             monkeypatch):
    """SIGTERM that lands while discovery stops the boards it does not keep (right after the
    last key went out: the firmwares' discard window) used to be noted and dropped, so the
    host went on to calibrate and run: it is raised once that stop is done, and the pumps
    discovery had started are stopped, confirmed, first."""
    import os
    import signal

    from bellowpair.firmware_host import discovery
    from bellowpair.firmware_host.shutdown import Terminated, sigterm_raises

    lhs, rhs = backend.pumps(("LHS", "RHS"))
    real_stop = discovery.stop_pumps
    calls = []

    def stop_and_signal(transports):
        calls.append(len(transports))
        if len(calls) == 1:  # the stop of the boards not kept (none here): SIGTERM arrives
            os.kill(os.getpid(), signal.SIGTERM)
        return real_stop(transports)

    monkeypatch.setattr(discovery, "stop_pumps", stop_and_signal)
    with sigterm_raises(), pytest.raises(Terminated):
        backend.discover([lhs.port, rhs.port], ["LHS", "RHS"])
    assert calls == [0, 2]  # then the two started pumps, stopped
    for emu in (lhs, rhs):
        assert emu.wait_for_state("handshake")
        assert emu.key.encode() in emu.received and emu.received[-1] == b"SClosed"
        assert any(b"D " + emu.key.encode() in s for s in emu.sent)
