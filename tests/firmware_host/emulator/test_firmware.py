"""The newer legacy firmware as measured (version 2 of the protocol reference): the 1 s
discard after the handshake, the calibration's motion, band and countdown, the byte-a-tick
and line-a-tick serial service, the reply delay and slipped ticks, the step rate, maxSteps,
the 16-bit pressure field, a port close that is not noticed, a board found live, and the
limit switch's freeze and back-off.

Driven three ways: the state machine (:class:`LegacyFirmware`) by hand in simulated time;
the in-process world (``bpsim://`` ports) with raw pyserial; and, for a representative
subset, real pseudo-terminals with pyserial.  The host's transport is not used here.  Byte
examples quoted from the reference are the expected values where it gives them."""

import math
import re
import time

import numpy as np
import pytest
import serial

from bellowpair.firmware_host.emulator.firmware import (EARLIER, FIRMWARE_OPTIONS, NEWER,
                                                      SENSOR_MAX_DMBAR, TICK_HZ, TIMING_RECORDS,
                                                      LegacyFirmware, LegacyFirmwareEmulator)
from bellowpair.firmware_host.emulator.physics import RigPhysics
from bellowpair.firmware_host.protocol import BAUDRATE, wrap_pressure_field
from bellowpair.firmware_host.emulator.pty_rig import PlungerCoupling
from bellowpair.firmware_host.emulator.world import InProcessRig
from bellowpair.model import ParameterError, PhysicalParams
from serial_helpers import read_until

PERIOD_S = 1.0 / TICK_HZ  # 48 ms
DELAY_S = 0.015  # the reply comes ~15 ms after the tick
BYTE_S = 10.0 / BAUDRATE
STEP_REPLY = re.compile(rb"(-?\d{4,6}),(-?\d+),(\d+)E")


class Bench:
    """A LegacyFirmware driven by hand in simulated time; ``writes`` are ``(t_s, bytes)``
    with ``t_s`` the time each write starts on the wire."""

    def __init__(self, key="LHS", *, open_at=0.0, **options):
        options.setdefault("boot_s", 0.0)
        self.writes = []
        self.fw = LegacyFirmware(key, sink=self._sink, **options)
        self.now = 0.0
        if open_at is not None:
            self.run(open_at)
            self.fw.on_open(open_at)

    def _sink(self, data, done_s):
        self.writes.append((done_s - len(data) * self.fw.byte_time_s, data))

    def run(self, t):
        for _ in range(1_000_000):
            event = self.fw.next_event_s()
            if event > t:
                break
            self.now = max(self.now, event)
            self.fw.advance(self.now)
        else:
            raise AssertionError("the firmware makes no progress")
        self.now = max(self.now, t)

    def send(self, data, t=None):
        if t is not None:
            self.run(t)
        self.fw.on_bytes(data, self.now)
        self.run(self.now)

    def since(self, t):
        return [(tw, data) for tw, data in self.writes if tw >= t]

    def next_tick(self):
        return self.fw._next_tick


def active(**options):
    """A newer firmware in its active phase at t = 1.0 s (key at 0, the 1 s discard, then a
    calibration done on its first tick); its ticks are at 1.0 + k * 48 ms."""
    options = {"stable_ms": 0, "slip_probability": 0.0, **options}
    b = Bench(**options)
    b.send(b"LHS\n", 0.0)
    b.run(1.0 + DELAY_S)
    assert b.fw.state == "active" and b.writes[-1][1].startswith(b"000000LHS,")
    return b


def request(b, line, at=None, ticks=3):
    """Send ``line``; return ``(write time, bytes)`` of the next write."""
    n = len(b.writes)
    b.send(line, at)
    b.run(b.now + ticks * PERIOD_S)
    assert len(b.writes) > n, f"no answer to {line!r}"
    return b.writes[n]


def steps_of(reply: bytes) -> int:
    return int(STEP_REPLY.fullmatch(reply).group(1))


def field_of(reply: bytes) -> int:
    return int(STEP_REPLY.fullmatch(reply).group(2))


# ------------------------------------------------------------------------ 1. the discard

def test_with_nothing_sent_the_first_frame_comes_1_015_s_after_the_key_echo():
    b = Bench(stable_ms=4000)
    b.send(b"LHS\n", 5.286)  # the reference's echo at 5.286 s
    assert b.writes == [(pytest.approx(5.286, abs=1e-12), b"LHS\n")]
    fw = b.fw
    assert fw.state == "calibrating" and fw.discarding and fw.driver_enabled
    b.run(5.286 + 1.0 + DELAY_S - 1e-6)
    assert len(b.writes) == 1  # a second of silence: the firmware waits for a line
    b.run(5.286 + 1.0 + DELAY_S + 10 * PERIOD_S)
    frames = b.writes[1:]
    times = np.array([t for t, _ in frames])
    assert times[0] - 5.286 == pytest.approx(1.0 + DELAY_S, abs=1e-9)
    assert abs((times[0] - 5.286) - 1.014) < 0.002  # measured: 5.286 s -> 6.300 s
    assert np.diff(times) == pytest.approx(PERIOD_S, abs=1e-9)
    # In band at 835 mbar: the countdown starts on the first tick and falls 48 ms a tick.
    remaining = [int(data[:4]) for _, data in frames]
    assert remaining[0] == 4000
    assert np.diff(remaining) == pytest.approx(-48, abs=1)
    assert all(re.fullmatch(rb"\d{4}LHS,8350,\d+E", data) for _, data in frames)


@pytest.mark.parametrize("line", [b"LHS\n", b"SClosed\n"])
def test_a_line_sent_in_the_second_after_the_echo_is_swallowed(line):
    b = Bench(pressure_dmbar=9893)
    b.send(b"LHS\n", 1.0)
    b.send(line, 1.4)
    assert len(b.writes) == 1  # unanswered: neither an echo nor a D frame
    fw = b.fw
    assert not fw.discarding and fw.state == "calibrating" and fw.driver_enabled
    # The read returned with the line: the calibration loop starts, a frame per tick.
    b.run(1.4 + 5 * PERIOD_S)
    frames = b.writes[1:]
    assert frames[0][0] == pytest.approx(1.4 + DELAY_S, abs=1e-9)
    assert len(frames) == 5 and all(d.startswith(b"4000LHS,9893,") for _, d in frames)
    assert fw.received == [b"LHS", line.strip()]


def test_the_discard_waits_a_second_after_each_byte():
    b = Bench()
    b.send(b"LHS\n", 1.0)
    b.send(b"X", 1.9)  # Arduino's Stream timeout restarts on every byte
    b.run(2.5)
    assert b.fw.discarding and len(b.writes) == 1
    b.run(1.9 + 1.0 + DELAY_S + 1e-6)  # the read times out a second after the last byte
    assert not b.fw.discarding
    assert b.writes[1][0] == pytest.approx(2.9 + DELAY_S, abs=1e-9)
    assert b.fw.received == [b"LHS"]  # nothing complete was discarded


def test_only_the_first_line_is_discarded_the_rest_is_read_a_byte_a_tick():
    b = Bench(pressure_dmbar=9893)  # 989.3 mbar: the plunger moves, the countdown waits
    b.send(b"LHS\n", 1.0)
    b.send(b"XY\nSClosed\n", 1.5)  # XY discarded at once; SClosed's 8 bytes one a tick
    b.run(1.5 + 12 * PERIOD_S)
    frames = b.writes[1:]
    # Ticks 0..7 each read a byte; the 8th (the newline) completes SClosed: its calibration
    # frame, then the D frame (reference: 4000LHS,9893,3681ED LHS,9893,3682E).
    assert len(frames) == 9
    (t_cal, cal), (t_d, d) = frames[-2:]
    assert re.fullmatch(rb"4000LHS,9893,\d+ED LHS,9893,\d+E", cal + d)
    assert t_cal == pytest.approx(1.5 + 7 * PERIOD_S + DELAY_S, abs=1e-9)
    assert t_d == pytest.approx(t_cal + len(cal) * BYTE_S, abs=1e-9)  # right behind it
    assert b.fw.state == "handshake" and not b.fw.driver_enabled
    assert b.fw.received == [b"LHS", b"XY", b"SClosed"]


# ------------------------------------------------------------------------ 2-3. calibration

@pytest.mark.parametrize("pressure, direction", [
    (9000, -1), (8400, -1),  # P >= 840 mbar: the count decreases (fluid out)
    (8000, +1), (8300, +1),  # P <= 830 mbar: it increases
    (8301, 0), (8350, 0), (8399, 0),  # 830 < P < 840: the motion stops
])
def test_calibration_moves_2_steps_a_tick_towards_the_stop_band(pressure, direction):
    b = Bench(pressure_dmbar=pressure, discard_s=0, stable_ms=4000)
    b.send(b"LHS\n", 0.0)  # without the discard the first tick is a period later
    for k in range(1, 31):
        b.run(k * PERIOD_S + 0.001)
        # 125/3 steps/s is 2 steps in a 48 ms tick.
        assert b.fw.steps == direction * 2 * (k - 1)
    fw = b.fw
    # The plunger is where the count says (between the steps: on its way to the next).
    assert fw.plunger_steps(b.now) == pytest.approx(fw.steps + direction * 41.667 * 0.001,
                                                    abs=1e-3)
    assert fw.calibration_rate_steps_per_s == pytest.approx(41.667, abs=1e-3)
    prefix = b"4000" if direction else b""  # out of band: the countdown has not started
    assert all(d.startswith(prefix) for _, d in b.writes[1:])


def test_the_countdown_starts_in_the_stop_band_runs_up_to_860_mbar_and_never_restarts():
    b = Bench(pressure_dmbar=8500, discard_s=0, stable_ms=500)
    b.send(b"LHS\n", 0.0)
    fw = b.fw
    schedule = [8500, 8500,  # below 860 but never in the band yet: not started
                8350,  # in the band: starts (prints the full 500 ms)
                8500, 8500,  # out of the stop band, <= 860: counts (and moves)
                8700, 8700,  # above 860: paused
                8600,  # <= 860 again: counts on from where it was
                8200, 8350, 8350, 8350, 8350, 8350, 8350, 8350]  # out, back: no restart
    remaining, steps = [], []
    for k, pressure in enumerate(schedule, start=1):
        fw.pressure_dmbar = pressure
        b.run(k * PERIOD_S + DELAY_S + 1e-6)
        remaining.append(b.writes[-1][1])
        steps.append(fw.steps)
    ms = [int(d[:4]) if not d.startswith(b"000000") else 0 for d in remaining]
    assert ms[:3] == [500, 500, 500]
    assert ms[3:5] == pytest.approx([452, 404], abs=1)
    assert ms[5:7] == [ms[4], ms[4]]  # paused above 860 mbar
    assert ms[7:9] == pytest.approx([356, 308], abs=1)  # 820 mbar counts: below 860
    assert ms[9:15] == pytest.approx([260, 212, 164, 116, 68, 20], abs=1)
    # 500 ms of counted ticks: done on the 11th counting tick, the count set to 0.
    assert remaining[-1].startswith(b"000000LHS,8350,") and fw.state == "active"
    assert fw.steps == 0 and fw.target == 0
    # The motion meanwhile: down 2 a tick at >= 840, still in the band, up at 820 mbar.
    assert steps[:4] == [0, -2, -4, -4] and steps[7:10] == [-12, -14, -12]


def test_the_count_reset_at_the_end_of_calibration_does_not_move_the_plunger():
    b = Bench(pressure_dmbar=9000, discard_s=0, stable_ms=100)
    b.send(b"LHS\n", 0.0)
    b.run(20 * PERIOD_S + 0.01)
    fw = b.fw
    assert fw.steps == -38  # negative during calibration (printed -00038 if it were)
    fw.pressure_dmbar = 8350
    b.run(21 * PERIOD_S + 0.03)  # stops, starts the countdown
    before = fw.plunger_steps(b.now)
    b.run(25 * PERIOD_S + 0.03)
    assert fw.state == "active" and fw.steps == 0
    assert fw.plunger_steps(b.now) == before == -40.0  # a new origin, not a motion


def test_sclosed_during_calibration_is_read_a_byte_a_tick_other_lines_are_ignored():
    b = Bench(pressure_dmbar=9893)
    b.send(b"LHS\n", 1.0)
    b.run(2.0 + DELAY_S + 1e-6)  # the discard timed out: first frame
    t_first = b.writes[1][0] - DELAY_S
    b.send(b"XY\nSClosed\n", t_first + 0.01)
    b.run(t_first + 14 * PERIOD_S)
    frames = b.since(t_first + 0.02)
    # 11 bytes, one a tick: ticks 1..11 after the first; the 11th completes SClosed.
    assert [d[:4] for _, d in frames[:-1]] == [b"4000"] * 11 and len(frames) == 12
    assert re.fullmatch(rb"4000LHS,9893,\d+ED LHS,9893,\d+E", frames[-2][1] + frames[-1][1])
    assert frames[-2][0] == pytest.approx(t_first + 11 * PERIOD_S + DELAY_S, abs=1e-9)
    assert b.fw.received == [b"LHS", b"XY", b"SClosed"]  # XY read, and ignored
    assert b.fw.state == "handshake" and not b.fw.driver_enabled


# ------------------------------------------------------------------------ 4. active phase

def test_two_lines_sent_together_are_answered_on_two_consecutive_ticks():
    b = active()
    b.send(b"S0100\nS0200\n", 1.1)
    b.run(1.1 + 4 * PERIOD_S)
    (t1, r1), (t2, r2) = b.since(1.1)
    assert t2 - t1 == pytest.approx(PERIOD_S, abs=1e-9)
    assert t1 == pytest.approx(1.0 + 3 * PERIOD_S + DELAY_S, abs=1e-9)  # the next tick
    # Each reply is the count before the move it starts: 62 steps in one tick.
    assert steps_of(r1) == 0 and steps_of(r2) == 62
    assert b.fw.target == 200


@pytest.mark.parametrize("line, target", [
    (b"S0003\n", 10), (b"S9999\n", 2526), (b"S-50\n", 10), (b"Sxyz\n", 10),
    (b"M\n", 10),  # any line is a step request: toInt("") = 0, clamped
    (b"X1200\n", 1200), (b"S 0150\n", 150),
])
def test_any_line_is_a_step_request_clamped_to_10_2526(line, target):
    b = active()
    _, reply = request(b, b"S0500\n", 1.1)
    assert steps_of(reply) == 0
    b.run(2.0)
    _, reply = request(b, line)
    assert steps_of(reply) == 500  # the count before the new move
    assert b.fw.target == target and b.fw.max_steps == NEWER.max_steps == 2526


def test_sclosed_in_the_active_phase_is_a_d_frame_then_a_step_reply():
    b = active()
    b.fw.pressure_dmbar = 9398
    request(b, b"S0400\n", 1.1)
    b.run(2.0)
    assert b.fw.steps == 400
    n = len(b.writes)
    b.send(b"SClosed\nLHS\n", 2.0)  # the key right behind it: read once the answer is out
    b.run(2.0 + 3 * PERIOD_S)
    out = b.writes[n:]
    # Reference: D LHS,9398,48220E000400,9398,48220E
    d, reply, echo = [data for _, data in out[:3]]
    match = re.fullmatch(rb"D LHS,9398,(\d+)E000400,9398,(\d+)E", d + reply)
    assert match and match.group(1) == match.group(2)
    assert echo == b"LHS\n" and out[2][0] >= out[1][0]
    fw = b.fw
    assert fw.state == "calibrating" and fw.discarding  # the key started it over
    assert fw.received[-2:] == [b"SClosed", b"LHS"]


def test_an_empty_line_is_answered_and_makes_the_next_line_lost():
    b = active()
    request(b, b"S0100\n", 1.1)
    b.run(2.0)
    b.send(b"\nS0200\n", 2.0)
    b.run(2.0 + 6 * PERIOD_S)
    replies = [d for _, d in b.since(2.0)]
    assert len(replies) == 1 and steps_of(replies[0]) == 100  # one reply, the count
    assert b.fw.target == 100 and b.fw.steps == 100  # and the 200 was never taken
    assert b.fw.received[-2:] == [b"", b"S0200"]
    _, reply = request(b, b"S0300\n")  # the next line is served again
    assert steps_of(reply) == 100 and b.fw.target == 300


def test_the_reply_comes_15_ms_after_the_tick():
    b = active()
    latencies = []
    for i in range(48):
        t_sent = 1.1 + 0.2 * i + 0.001 * i  # phases spread over the tick
        t_reply, reply = request(b, b"S0010\n", t_sent)
        # The first tick after the line (one at its very instant has run already).
        k = math.floor((t_sent - 1.0) / PERIOD_S + 1e-9) + 1
        assert t_reply == pytest.approx(1.0 + k * PERIOD_S + DELAY_S, abs=1e-9)
        latencies.append(t_reply - t_sent)
    # Reference: from the request's newline to the first reply byte, at most ~62 ms.
    assert DELAY_S <= min(latencies) and max(latencies) <= PERIOD_S + DELAY_S + 1e-9
    assert max(latencies) > 0.055 and min(latencies) < 0.022
    assert b.fw.slipped_ticks == 0


def test_a_slipped_tick_delays_the_reply_a_whole_tick_deterministically():
    def run(seed, p=0.2):
        b = active(slip_probability=p, seed=seed)
        delays = []
        for i in range(60):
            t_sent = b.now + 0.10023 + 0.0010137 * i  # never on a tick
            t_reply, _ = request(b, b"S0010\n", t_sent, ticks=20)
            k = math.floor((t_sent - 1.0) / PERIOD_S + 1e-9) + 1
            delays.append(round((t_reply - (1.0 + k * PERIOD_S + DELAY_S)) / PERIOD_S))
        return delays, b.fw.slipped_ticks

    delays, slipped = run(3)
    assert set(delays) <= {0, 1, 2, 3} and sum(delays) == slipped > 0
    assert run(3) == (delays, slipped)  # the same seed, the same slips
    assert run(4)[0] != delays
    assert run(3, p=0.0) == ([0] * 60, 0)
    assert NEWER.slip_probability == 13 / 2665 and EARLIER.slip_probability == 0


def test_the_step_rate_is_62_steps_a_tick():
    b = active()
    request(b, b"S0500\n", 1.1)
    b.run(2.0)
    assert b.fw.steps == 500
    b.send(b"S1000\n", 2.0)
    t_tick = 1.0 + 21 * PERIOD_S  # the next tick
    b.run(t_tick + DELAY_S + 1e-6)
    t_reply, reply = b.writes[-1]
    assert t_reply == pytest.approx(t_tick + DELAY_S) and steps_of(reply) == 500
    # Reference: S1000 from 500 had reached 810 after 5 ticks.
    b.send(b"S1000\n", t_tick + 4 * PERIOD_S + 0.001)  # serviced on the 5th tick after
    b.run(t_tick + 5 * PERIOD_S + DELAY_S + 1e-6)
    t5, reply = b.since(t_tick + 4 * PERIOD_S)[0]
    assert t5 == pytest.approx(t_tick + 5 * PERIOD_S + DELAY_S, abs=1e-9)
    assert steps_of(reply) == 810
    assert NEWER.max_step_rate_hz == pytest.approx(62 * TICK_HZ)
    # Spread over the tick: the plunger is between whole steps in the middle of one.
    mid = t_tick + 5.5 * PERIOD_S
    b.run(mid)
    assert b.fw.plunger_steps(mid) == pytest.approx(810 + 31, abs=1.0)


# ------------------------------------------------------------------------ 8. the 16-bit field

@pytest.mark.parametrize("variant", ["newer", "earlier"])
def test_the_pressure_field_is_a_signed_16_bit_wrap_of_the_sensor_value(variant):
    b = active(variant=variant) if variant == "newer" else _earlier_active()
    table = [(32767, 32767), (32768, -32768), (33000, -32536), (70000, 4464),
             (130000, -1072), (10133, 10133), (-50, 0),  # the sensor value is clamped at 0
             (150_000, wrap_pressure_field(SENSOR_MAX_DMBAR))]  # and saturates at 14 bar
    if variant == "earlier":  # above 3500 mbar it is in its fault state: see below
        table = [(s, f) for s, f in table if s <= 35_000]
    for sensor, field in table:
        b.fw.pressure_dmbar = sensor
        _, reply = request(b, b"S0010\n", b.now + 0.2)
        assert field_of(reply) == field, sensor
    assert wrap_pressure_field(SENSOR_MAX_DMBAR) == 8928  # 14 bar reads as 892.8 mbar


def _earlier_active():
    b = Bench(variant="earlier", stable_ms=0)
    b.send(b"LHS\n", 0.0)
    b.run(0.1)
    assert b.fw.state == "active"
    return b


@pytest.mark.parametrize("sensor", [35_010, 70_000])
def test_the_earlier_over_pressure_check_uses_the_sensor_value_not_the_field(sensor):
    b = _earlier_active()
    b.fw.pressure_dmbar = sensor  # 7000 mbar prints as 446.4 mbar: still a fault
    b.run(b.now + PERIOD_S)
    assert b.fw.state == "fault"
    b.send(b"S0100\n", b.now + 0.01)
    assert b.writes[-1][1] == b"L LHS,%d,%dE" % (wrap_pressure_field(sensor),
                                                 b.fw.millis(b.now))


# ------------------------------------------------------------------------ 9. the port

def test_closing_the_port_is_not_noticed_the_board_finishes_its_move():
    b = active()
    t_reply, _ = request(b, b"S1000\n", 1.1)
    n = len(b.writes)
    b.fw.on_close(t_reply)
    b.run(t_reply + 2.0)
    fw = b.fw
    assert fw.state == "active" and fw.driver_enabled and fw.target == 1000
    assert fw.steps == 1000 and fw.plunger_steps(b.now) == 1000.0
    b.fw.on_bytes(b"S0500\n", b.now)  # (nobody to send it; but had there been:)
    b.run(b.now + 1.0)
    assert len(b.writes) == n  # its replies go nowhere
    # Opening the port again resets the board (DTR): the count restarts, the plunger stays.
    fw.on_open(b.now)
    assert fw.state == "handshake" and fw.steps == 0 and not fw.driver_enabled
    assert fw.plunger_steps(b.now) == 500.0


def test_without_reset_on_open_the_board_is_powered_from_t0_and_found_as_it_was():
    b = Bench(reset_on_open=False, boot_s=0.5, open_at=None, stable_ms=0)
    assert b.fw.state == "booting"  # powered at t0 = 0, no host needed
    b.run(0.6)
    assert b.fw.state == "handshake"
    b.fw.on_open(0.7)  # no DTR pulse: no boot
    assert b.fw.state == "handshake"
    b.send(b"LHS\n", 0.7)
    b.run(2.0)
    request(b, b"S0100\n", 2.0)
    b.fw.on_close(b.now)
    b.run(3.0)
    b.fw.on_open(3.0)
    assert b.fw.state == "active" and b.fw.steps == 100  # live
    _, reply = request(b, b"S0200\n", 3.0)
    assert steps_of(reply) == 100


# ------------------------------------------------------------------------ 10. limit switch

def test_a_limit_switch_freezes_the_board_and_leaves_the_plunger_2_mm_back():
    b = active()
    request(b, b"S0400\n", 1.1)
    b.run(2.01)
    fw = b.fw
    assert fw.steps == 400 and fw.plunger_steps(b.now) == 400.0
    t_limit = b.now
    fw.trigger_limit(t_limit)
    assert fw.frozen
    n = len(b.writes)
    b.send(b"S0400\n", t_limit + 0.01)  # queued: no service while frozen
    b.run(t_limit + 0.43 - 1e-6)
    assert len(b.writes) == n and fw.frozen
    # The plunger backs off 2 mm (800 steps at 400 steps/mm) over the freeze.
    assert fw.plunger_steps(t_limit + 0.215) == pytest.approx(0.0, abs=2.0)
    b.run(t_limit + 0.43 + DELAY_S + 1e-6)
    assert not fw.frozen and not fw.driver_enabled and fw.state == "active"
    (t_reply, reply), = b.writes[n:]
    # The queued line is serviced on the tick that was due: the count then is 400 - 800.
    assert t_reply == pytest.approx(t_limit + 0.43 + DELAY_S, abs=1e-9)
    assert reply.startswith(b"-00400,")
    # millis() stood still: the board's clock is 410 ms behind.
    millis = int(STEP_REPLY.fullmatch(reply).group(3))
    assert millis == pytest.approx((t_reply - 0.0) * 1000 - 410, abs=1)
    # The count catches up with the target (pulses with the driver off); the plunger does not.
    b.run(t_reply + 0.7)
    assert fw.steps == 400 and fw.plunger_steps(b.now) == -400.0
    _, reply = request(b, b"S0500\n", b.now)
    assert steps_of(reply) == 400
    b.run(b.now + 0.5)
    assert fw.steps == 500 and fw.plunger_steps(b.now) == -400.0
    assert fw.limit_backoff_steps == 800 and fw.limit_freeze_s == 0.43


def test_a_limit_switch_during_a_tick_lets_its_reply_out_first_then_the_clock_stalls():
    """The loop looks at its switches between jobs: a reply on its way goes out (with the
    clock still running); the next one shows the board's clock 410 ms behind the host's."""
    b = active()
    request(b, b"S0400\n", 1.1)
    b.run(2.0)
    b.send(b"S0400\n", 2.0)
    t_tick = 1.0 + 21 * PERIOD_S
    b.run(t_tick + 0.005)  # serviced; its reply is 10 ms away
    n = len(b.writes)
    b.fw.trigger_limit(b.now)
    assert not b.fw.frozen
    b.run(t_tick + DELAY_S + 1e-6)
    (t1, r1), = b.writes[n:]
    millis = lambda reply: int(STEP_REPLY.fullmatch(reply).group(3))  # noqa: E731
    assert t1 == pytest.approx(t_tick + DELAY_S) and steps_of(r1) == 400
    assert millis(r1) == pytest.approx(t1 * 1000, abs=1)
    assert b.fw.frozen
    b.send(b"S0400\n", b.now + 0.01)
    b.run(t1 + 0.43 + PERIOD_S)
    (t2, r2), = b.writes[n + 1:]
    assert t2 == pytest.approx(t1 + 0.43 + DELAY_S) and steps_of(r2) == -400
    assert (t2 - t1) - (millis(r2) - millis(r1)) / 1000 == pytest.approx(0.41, abs=0.002)


def test_the_earlier_limit_switch_is_the_fault_state():
    b = _earlier_active()
    b.fw.trigger_limit(b.now)
    assert b.fw.state == "fault" and not b.fw.driver_enabled
    b.send(b"S0100\n", b.now + 0.01)
    assert b.writes[-1][1].startswith(b"L LHS,")


# ------------------------------------------------------------------------ validation

@pytest.mark.parametrize("options, message", [
    (dict(discard_s=-1.0), r"discard_s = -1.0 is not allowed: expected >= 0 s"),
    (dict(reply_delay_s=-0.01), r"reply_delay_s = -0.01 is not allowed: expected >= 0 s"),
    (dict(slip_probability=1.0), r"slip_probability = 1.0 is not allowed: expected a "
                                 r"probability in \[0, 1\)"),
    (dict(seed=-1), r"seed = -1 is not allowed: expected an integer >= 0"),
    (dict(reset_on_open="no"), r"reset_on_open = 'no' is not allowed: expected true or "
                               r"false"),
    (dict(limit_freeze_s=-0.1), r"limit_freeze_s = -0.1 is not allowed"),
    (dict(limit_clock_loss_s=0.5), r"limit_clock_loss_s = 0.5 is not allowed: expected in "
                                   r"\[0, limit_freeze_s = 0.43\] s"),
    (dict(limit_backoff_steps=-800), r"limit_backoff_steps = -800 is not allowed"),
    (dict(calibration_rate_steps_per_s=-1), r"calibration_rate_steps_per_s = -1 is not "
                                            r"allowed: expected >= 0 steps/s"),
    (dict(variant="earlier", calibration_rate_steps_per_s=40.0),
     r"calibration_rate_steps_per_s = 40.0 is not allowed: expected 0 \(the earlier "
     r"firmware's calibration does not move the plunger\)"),
    (dict(set_point_dmbar=8500), r"set_point_dmbar = 8500 is not allowed: expected None "
                                 r"\(the newer firmware's calibration band is fixed: 8300 < "
                                 r"P < 8400 dmbar\)"),
])
def test_bad_firmware_options_are_refused(options, message):
    with pytest.raises(ParameterError, match=message):
        LegacyFirmware("LHS", **options)


def test_the_options_and_their_defaults():
    fw = LegacyFirmware("LHS")
    assert (fw.max_steps, fw.discard_s, fw.reply_delay_s, fw.reset_on_open) == \
        (2526, 1.0, 0.015, True)
    assert fw.pressure_dmbar == 8350 and fw.set_point_dmbar is None
    assert (fw.limit_freeze_s, fw.limit_clock_loss_s, fw.limit_backoff_steps) == \
        (0.43, 0.41, 800)
    early = LegacyFirmware("LHS", variant="earlier")
    assert (early.max_steps, early.discard_s, early.reply_delay_s, early.slip_probability,
            early.set_point_dmbar, early.band_dmbar, early.pressure_dmbar) == \
        (16_000, 0.0, 0.0, 0.0, 8500, 100, 8500)
    for name in ("discard_s", "calibration_rate_steps_per_s", "reply_delay_s",
                 "slip_probability", "seed", "reset_on_open", "limit_freeze_s",
                 "limit_clock_loss_s", "limit_backoff_steps"):
        assert name in FIRMWARE_OPTIONS


# ------------------------------------------------------------------------ in process, pyserial

def _read(rig, port, until_s):
    rig.run_until(until_s)
    return port.read(port.in_waiting)


def _emulated_rig(start_abs_pa=None, **options):
    """The emulated rig of the experiments (their boot_s and stable_ms), in process."""
    from bellowpair.firmware_host.config import load_config
    from bellowpair.firmware_host.emulator.plant import make_in_process_rig, make_physics
    from bellowpair.firmware_host.config import EMULATED_CONFIG

    config = load_config(EMULATED_CONFIG, {})
    options = {"boot_s": 0.05, "stable_ms": 300, **options}
    if start_abs_pa is None:
        return config, make_in_process_rig(config, **options)
    return config, InProcessRig(make_physics(config, start_abs_pa=start_abs_pa),
                                tuple(config.pump(j).key for j in (1, 2)),
                                steps_per_m=config.steps_per_m,
                                max_steps=config.syringe.max_steps,
                                min_steps=config.syringe.min_steps, **options)


def _calibrate(rig, stagger_s, until_s):
    """Hand-shake LHS at 0.1 s and RHS ``stagger_s`` later (raw pyserial); return what each
    sent and when each sent its done frame."""
    ports = {k: serial.serial_for_url(u, timeout=0) for k, u in rig.ports.items()}
    out = {key: b"" for key in ports}
    done_at = {}
    starts = {"LHS": 0.1, "RHS": 0.1 + stagger_s}
    try:
        while rig.now_s < until_s:
            rig.run_until(rig.now_s + 0.004)
            for key, port in ports.items():
                if starts[key] is not None and rig.now_s >= starts[key]:
                    port.write(key.encode() + b"\n")
                    starts[key] = None
                out[key] += port.read(port.in_waiting)
                if key not in done_at and re.search(rb"000000%s," % key.encode(), out[key]):
                    done_at[key] = rig.now_s
    finally:
        for port in ports.values():
            port.close()
    return out, done_at


def test_the_emulated_rig_calibrates_in_place_whatever_the_order_of_the_keys():
    config, rig = _emulated_rig()
    try:
        out, done_at = _calibrate(rig, stagger_s=0.5, until_s=3.0)
        snap = rig.snapshot()
        assert snap["fault"] is None
        for j, key in ((1, "LHS"), (2, "RHS")):
            # It starts in the stop band (835 mbar): no motion, the 1 s discard, 300 ms.
            assert rig.pumps[key].firmware.max_steps == config.syringe.max_steps
            assert rig.pumps[key].plunger_steps() == 0.0 and rig.pumps[key].state == "active"
            start = 0.1 + (0.5 if key == "RHS" else 0.0)
            assert start + 1.0 + 0.3 < done_at[key] < start + 1.0 + 0.3 + 2 * PERIOD_S
            assert re.match(rb"%s\n0300%s,83\d\d," % (key.encode(), key.encode()), out[key])
            assert (snap[f"P{j}"] + rig.physics.P_atm_pa) == pytest.approx(83500, abs=1)
    finally:
        rig.close()


def test_from_850_mbar_the_calibration_motion_moves_fluid_into_the_band_in_lockstep():
    """From an emptied actuator's 850 mbar both pumps move fluid out (the physics sees it)
    into 830-840 mbar: ~1 s discard, a short motion, 300 ms stable.  In lockstep only: both
    keys in the same instant."""
    _, rig = _emulated_rig(start_abs_pa=850e2, noise_std_mbar=0.0)
    try:
        out, done_at = _calibrate(rig, stagger_s=0.0, until_s=5.0)
        plunger = {key: rig.pumps[key].plunger_steps() for key in out}
        for key in out:
            frames = re.findall(rb"(\d{4,6})%s,(\d+),\d+E" % key.encode(), out[key])
            assert frames[0] == (b"0300", b"8500")  # 850 mbar: outside the stop band
            assert int(frames[-1][1]) in range(8301, 8400)  # done in the band
            # It moved fluid out and the count was zeroed at the end (the plunger stays).
            assert plunger[key] < -3 and rig.pumps[key].steps == 0
            assert 0.1 + 1.0 + 0.3 < done_at[key] < 3.0
        end = rig.snapshot()
        assert end["fault"] is None
        for j in (1, 2):
            assert 829.0 < (end[f"P{j}"] + rig.physics.P_atm_pa) / 100 < 841.0
    finally:
        rig.close()


def test_from_850_mbar_two_calibrations_out_of_step_drive_the_pair_apart():
    """Why the emulated rig starts in the band: in this plant, emptying one actuator raises
    its own pressure once the payload moves (the other one pulls it), so a calibration out of
    step with the other one never reaches the band: one side done low, the other high and
    still pumping out."""
    _, rig = _emulated_rig(start_abs_pa=850e2, noise_std_mbar=0.0)
    try:
        _, done_at = _calibrate(rig, stagger_s=0.1, until_s=8.0)
        snap = rig.snapshot()
        P1, P2 = ((snap[f"P{j}"] + rig.physics.P_atm_pa) / 100 for j in (1, 2))
        assert set(done_at) == {"RHS"} and P2 < 830.0  # done below the band
        assert rig.pumps["LHS"].state == "calibrating" and P1 > 870.0
        assert rig.pumps["LHS"].plunger_steps() < -200  # emptying, and its pressure rising
    finally:
        rig.close()


def _compliant_at(mbar):
    P = mbar * 100 - 1.01325e5
    return RigPhysics(phys=PhysicalParams().replace(Gamma0=2e7), dt_s=1e-4,
                      state=[0.0, 0.0, P, P])


def test_in_process_a_live_board_keeps_its_state_and_an_earlier_opening_s_bytes_are_lost():
    rig = InProcessRig(_compliant_at(835), boot_s=0.05, stable_ms=100,
                       reset_on_open=False, slip_probability=0.0)
    try:
        url = rig.ports["LHS"]
        sim = rig.pumps["LHS"]
        port = serial.serial_for_url(url, timeout=0)
        rig.run_until(0.1)  # powered at 0: booted by now
        port.write(b"LHS\n")
        rig.run_until(0.2)
        assert port.read(100) == b"LHS\n"
        rig.run_until(1.5)
        assert sim.state == "active"
        port.read(10_000)
        port.write(b"S0020\n")
        rig.run_until(rig.now_s + 0.1)
        assert steps_of(port.read(100)) == 0
        port.write(b"S0030\n")
        rig.run_until(rig.now_s + PERIOD_S + 0.005)  # serviced, the reply not out yet
        port.close()
        rig.run_until(rig.now_s + 1.0)
        assert sim.state == "active" and sim.driver_enabled and sim.steps == 30
        port = serial.serial_for_url(url, timeout=0.5)  # no reset: the board is live
        assert sim.state == "active"
        assert port.in_waiting == 0  # the reply sent to the first opening is not here
        port.write(b"S0040\n")
        assert steps_of(port.read_until(b"E")) == 30
        port.close()
    finally:
        rig.close()


def test_in_process_a_board_found_calibrating_goes_on_calibrating():
    rig = InProcessRig(_compliant_at(900), boot_s=0.05, reset_on_open=False,
                       calibration_rate_steps_per_s=0.0)  # a plunger that does not get there
    try:
        port = serial.serial_for_url(rig.ports["LHS"], timeout=0)
        rig.run_until(0.1)
        port.write(b"LHS\n")
        rig.run_until(2.0)
        port.close()
        rig.run_until(5.0)
        port = serial.serial_for_url(rig.ports["LHS"], timeout=0)
        rig.run_until(5.0 + 10 * PERIOD_S)
        frames = re.findall(rb"4000LHS,9000,\d+E", port.read(10_000))
        assert len(frames) == 10  # a frame a tick, as before the close
        port.close()
    finally:
        rig.close()


def test_the_coupling_moves_fluid_whatever_the_phase():
    """PlungerCoupling follows the physical plunger: the calibration's motion fills or
    empties the actuator, and the count's reset to 0 is no flow."""
    soft = PhysicalParams().replace(Gamma0=1e6, V0=2e-5)  # ~1 mbar a step
    P = 820e2 - 1.01325e5
    physics = RigPhysics(phys=soft, dt_s=1e-4, pressure_max_pa=5e5, state=[0.0, 0.0, P, P])
    pumps = {j: LegacyFirmware(k, boot_s=0.0, discard_s=0.0, stable_ms=100)
             for j, k in ((1, "LHS"), (2, "RHS"))}
    coupling = PlungerCoupling(physics, pumps, steps_per_m=400e3)
    coupling.start(0.0)
    for fw in pumps.values():
        fw.on_open(0.0)
        fw.on_bytes(fw.key.encode() + b"\n", 0.0)
    pressures = []
    t = 0.0
    while t < 3.0:
        t = round(t + 1e-3, 9)
        for fw in pumps.values():
            if fw.next_event_s() <= t:
                fw.advance(t)
        readings = coupling.update(t)
        for j, fw in pumps.items():
            fw.pressure_dmbar = readings[j]
        pressures.append(readings[1])
    assert pressures[0] == 8200 and all(fw.state == "active" for fw in pumps.values())
    assert 8300 < pressures[-1] < 8400  # filled into the band by the calibration's motion
    assert all(fw.steps == 0 and fw.plunger_steps(t) > 0 for fw in pumps.values())


# ------------------------------------------------------------------------ real ptys

PTY = dict(boot_s=0.02, stable_ms=100, slip_probability=0.0)




def _pty_active(emu):
    port = serial.Serial(emu.port, BAUDRATE, timeout=0.05)
    time.sleep(0.1)  # the boot
    port.write(b"LHS\n")
    read_until(port, rb"^LHS\n")
    return port


def test_pty_the_discard_swallows_a_repeated_key_then_calibration_and_one_line_a_tick():
    with LegacyFirmwareEmulator("LHS", **PTY) as emu:
        port = serial.Serial(emu.port, BAUDRATE, timeout=0.05)
        try:
            time.sleep(0.1)
            port.write(b"LHS\n")
            read_until(port, rb"^LHS\n")
            t_echo = time.monotonic()
            time.sleep(0.3)
            port.write(b"LHS\n")  # swallowed: no second echo
            data = read_until(port, rb"000000LHS,8350,\d+E")
            t_done = time.monotonic()
            assert b"LHS\n" not in data and emu.firmware.received == [b"LHS", b"LHS"]
            # The repeated key ended the discard: the calibration (100 ms) began then.
            assert data.startswith(b"0100LHS,8350,")
            assert t_done - t_echo > 0.3  # (a lower bound only: a loaded machine is slower)
            port.write(b"S0100\nS0200\n")
            data = read_until(port, STEP_REPLY.pattern + rb".*?" + STEP_REPLY.pattern)
            (s1, _, m1), (s2, _, m2) = STEP_REPLY.findall(data)
            assert int(s1) == 0 and 1 <= int(s2) <= 100  # the count before the second move
            assert 40 <= int(m2) - int(m1) <= 56  # the firmware's own clock: a tick apart
            time.sleep(0.3)
            port.write(b"SClosed\n")
            data = read_until(port, rb"D LHS,\d+,\d+E" + STEP_REPLY.pattern)
            assert re.fullmatch(rb"D LHS,8350,(\d+)E000200,8350,\1E", data)
            assert emu.wait_for_state("handshake") and not emu.driver_enabled
        finally:
            port.close()


def test_pty_timing_records_each_read_and_write_on_the_modelled_wire():
    """The emulator's own record of when it read the host's bytes and wrote its replies,
    beside the modelled wire's times: what ``make bench`` splits an exchange with."""
    with LegacyFirmwareEmulator("LHS", **PTY) as emu:
        port = serial.Serial(emu.port, BAUDRATE, timeout=0.05)
        try:
            time.sleep(0.1)  # the boot
            t_write = time.monotonic()
            port.write(b"LHS\n")
            read_until(port, rb"^LHS\n")
            t_read = time.monotonic()
        finally:
            port.close()
    assert emu.timing.maxlen == TIMING_RECORDS
    bt = emu.byte_time_s
    reads = [r for r in emu.timing if r[0] == "read"]
    writes = [w for w in emu.timing if w[0] == "write"]
    assert sum(n for *_, n in reads) == 4  # every byte of the key line, read once
    for _, read_s, arrives_s, n in reads:
        assert t_write <= read_s < t_read
        # On the wire one byte after another from when they were read, or later.
        assert arrives_s >= read_s + n * bt - 1e-12
    arrived_s = max(r[2] for r in reads)
    (_, due_s, write_s, n), = writes  # the echo; nothing else before the discard ends
    assert n == 4
    # The echo goes on the wire once the key has arrived; it is written once it is all
    # on it (the thread sleeps until then), before the host has read it.
    assert due_s >= arrived_s + n * bt - 1e-12
    assert due_s <= write_s < t_read


def test_pty_closing_is_not_noticed_and_a_live_board_is_found_as_it_was():
    with LegacyFirmwareEmulator("LHS", reset_on_open=False, discard_s=0.2, **PTY) as emu:
        port = _pty_active(emu)
        read_until(port, rb"000000LHS,")
        port.write(b"S0300\n")
        read_until(port, STEP_REPLY.pattern)
        port.close()
        time.sleep(0.4)
        assert emu.state == "active" and emu.driver_enabled and emu.steps == 300
        port = serial.Serial(emu.port, BAUDRATE, timeout=0.05)  # no reset
        try:
            port.write(b"S0100\n")
            data = read_until(port, STEP_REPLY.pattern)
            assert steps_of(data) == 300 and emu.state == "active"
        finally:
            port.close()


def test_pty_a_limit_switch_freezes_the_board_and_the_count_jumps_back_800_steps():
    with LegacyFirmwareEmulator("LHS", discard_s=0.2, **PTY) as emu:
        port = _pty_active(emu)
        try:
            read_until(port, rb"000000LHS,")
            port.write(b"S0300\n")
            read_until(port, STEP_REPLY.pattern)
            time.sleep(0.4)
            assert emu.steps == 300
            emu.trigger_limit()
            port.write(b"S0300\n")
            data = read_until(port, STEP_REPLY.pattern)
            # Serviced once the freeze is over: the count is back by 800 and catching up.
            assert -800 <= steps_of(data) - 300 <= -700
            assert not emu.driver_enabled and emu.state == "active"
            time.sleep(0.9)
            assert emu.steps == 300 and emu.plunger_steps() == -500.0
        finally:
            port.close()


@pytest.mark.parametrize("option, value", [("seed", 3.0), ("max_steps", 400.0),
                                           ("stable_ms", True), ("pressure_dmbar", "8500")])
def test_integer_options_refuse_floats_and_bools(option, value):
    # bellowpair.model.validate's integer: a float is not an integer, not even 3.0.
    with pytest.raises(ParameterError, match=rf"^{option} = {value!r} is not allowed: "
                                             r"expected an integer"):
        LegacyFirmware("LHS", **{option: value})
