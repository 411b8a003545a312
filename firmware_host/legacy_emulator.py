"""A protocol-level emulator of one legacy syringe-pump firmware: the firmware's state machine
(:class:`LegacyFirmware`, driven by explicit times) and its pseudo-terminal host
(:class:`LegacyFirmwareEmulator`, real time, in a thread).

:class:`LegacyFirmware` is the firmware's side of the protocol byte for byte (see
:mod:`~bellowpair.firmware_host.protocol`): the handshake, the calibration frames at the
firmware's 20.83 Hz, the ``S<target>`` exchange with the firmware's clamping, step spreading
and step-rate limit, ``SClosed`` and the ``D``/``L`` frames.  It does no I/O and reads no
clock: whoever drives it says what time it is (:meth:`~LegacyFirmware.on_open`,
:meth:`~LegacyFirmware.on_bytes`, :meth:`~LegacyFirmware.advance`, ...) and receives its output
through a sink, with the time the bytes are fully on the wire (115200 baud, 10 bits a byte:
the UART's timing is a delivery delay, not a pause of the firmware).  Two drivers use it:

- :class:`LegacyFirmwareEmulator` -- a real pseudo-terminal and a thread on the monotonic
  clock; a host opens :attr:`~LegacyFirmwareEmulator.port` with pyserial as it would open
  ``/dev/ttyACM0``;
- :mod:`~bellowpair.firmware_host.sim_world` -- simulated time, in-process ports.

There is no physics here: the pressure is whatever :attr:`~LegacyFirmware.pressure_dmbar` is
set to, and the step count moves towards its target at the firmware's rate.

The two firmware versions differ as :data:`EARLIER` and :data:`NEWER` say: step-count width,
step-rate limit, whether the serial line is serviced at once or on the 20.83 Hz tick, the
over-pressure fault, what a limit switch does, and what happens when the port closes.

What the board does on the port, as emulated:

- Opening the port resets the board (DTR): for ``boot_s`` it drops every byte (the
  bootloader and the sensor set-up), then waits for its handshake.
- In the handshake state, any non-empty line is answered with ``KEY\\n``; the line equal to
  the key starts the calibration.
- Calibration: one ``RRRRKEY,PPPP,TTTTE`` per tick; the remaining stable time counts down
  while the pressure is within ``band_dmbar`` of ``set_point_dmbar`` (it restarts from
  ``stable_ms`` when it leaves the band); then the step count is zeroed and
  ``SSSSKEY,PPPP,TTTTE`` sent.  The plunger's motion towards the set point is not emulated.
- Active: ``S<n>`` (read as Arduino's ``String.toInt``: leading integer, else 0) is clamped
  to ``[min_steps, max_steps]`` and answered with the step count at the time of the reply;
  the count then moves towards the target spread over one tick, at most the variant's step
  rate.  Other lines are ignored.  ``SClosed`` (also during calibration) is answered with
  ``D KEY,PPPP,TTTTE`` and the firmware returns to its handshake state.
- Earlier firmware: above 3500 mbar absolute, or on :meth:`~LegacyFirmware.trigger_limit`, it
  enters its fault state, sends nothing more on its own and answers every line with
  ``L KEY,...E``.  Newer firmware: no over-pressure check, and a limit switch silently
  disables the driver.  (The 2 mm back-off after a limit is not emulated.)
- Closing the port: the newer firmware sends its ``D`` frame (into the void) and returns to
  its handshake state; the earlier one carries on.  Either is reset when the port is opened
  again.

Fault injection (both drivers): ``send_raw`` (garbage), ``truncate_next_frame``,
``stop_answering``/``resume_answering`` (a hung board), ``trigger_limit``, the pressure, and
``close_port`` (the device vanishes: the firmware is ``"stopped"``).

The pty driver is POSIX only (``os.openpty``); the core is not.
"""

from __future__ import annotations

import errno
import math
import numbers
import os
import re
import select
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from ..model.errors import ParameterError, check
from .protocol import (BAUDRATE, FIRMWARE_MIN_STEPS, CalibrationDone, CalibrationFrame,
                       DisabledFrame, KeyReply, LimitFrame, StepReply, check_key,
                       encode_frame)

__all__ = ["FirmwareView", "FirmwareVariant", "EARLIER", "NEWER", "VARIANTS", "TICK_HZ", "FIRMWARE_OPTIONS",
           "LegacyFirmware", "LegacyFirmwareEmulator"]

#: The firmware's sample rate: a 125 Hz timer divided by 6.
TICK_HZ = 125.0 / 6.0


@dataclass(frozen=True)
class FirmwareVariant:
    """What distinguishes one firmware version from the other.

    Attributes
    ----------
    name : str
    step_width : int
        Zero-padded width of printed step counts (``%04d`` / ``%06d``).
    max_step_rate_hz : float
        Step-rate limit [steps/s].
    serial_on_tick : bool
        Once started, serial lines are serviced only on the tick (the reply comes at the
        next tick) rather than as soon as they are read.
    over_pressure_dmbar : int or None
        Fault above this absolute pressure [0.1 mbar]; None: the check is disabled.
    limit_faults : bool
        A limit switch enters the fault state (``L`` frames); else it silently disables the
        driver.
    d_frame_on_port_close : bool
        Closing the port sends the ``D`` frame and returns to the handshake state.
    """

    name: str
    step_width: int
    max_step_rate_hz: float
    serial_on_tick: bool
    over_pressure_dmbar: int | None
    limit_faults: bool
    d_frame_on_port_close: bool


EARLIER = FirmwareVariant("earlier", step_width=4, max_step_rate_hz=1500.0,
                          serial_on_tick=False, over_pressure_dmbar=35_000, limit_faults=True,
                          d_frame_on_port_close=False)
NEWER = FirmwareVariant("newer", step_width=6, max_step_rate_hz=2000.0, serial_on_tick=True,
                        over_pressure_dmbar=None, limit_faults=False,
                        d_frame_on_port_close=True)
VARIANTS = {v.name: v for v in (EARLIER, NEWER)}

#: The firmware settings a driver may pass on to :class:`LegacyFirmware`.
FIRMWARE_OPTIONS = ("variant", "max_steps", "min_steps", "tick_hz", "stable_ms",
                    "set_point_dmbar", "band_dmbar", "pressure_dmbar", "boot_s", "baud_timing",
                    "baudrate", "max_step_rate_hz")

_RUNNING = ("calibrating", "active")
_TOINT = re.compile(rb"\s*([+-]?[0-9]+)")


def _to_int(text: bytes) -> int:
    """Arduino ``String.toInt()``: the leading integer, or 0 if there is none."""
    match = _TOINT.match(text)
    return int(match.group(1)) if match else 0


def _integer(name: str, value, ok, allowed: str) -> int:
    """``value`` as an int if it is a whole number that ``ok`` accepts, else ParameterError."""
    whole = (isinstance(value, numbers.Integral) and not isinstance(value, bool)) or \
        (isinstance(value, float) and value.is_integer())
    if not (whole and ok(int(value))):
        raise ParameterError(name, value, allowed)
    return int(value)


class LegacyFirmware:
    """One legacy pump firmware as a state machine driven by explicit times.

    Every entry point takes ``now`` [s] on the driver's time base (monotonic or simulated;
    calls must come with non-decreasing ``now``).  A driver

    - calls :meth:`on_open` / :meth:`on_close` when the host opens / closes the port,
    - hands the bytes the host sent to :meth:`on_bytes` when they have arrived,
    - calls :meth:`advance` at :meth:`next_event_s` (the end of the boot, the next tick) or
      later, after :meth:`on_bytes` for bytes that arrived by then,
    - delivers what the firmware sends: ``sink(data, t_s)`` with ``t_s`` the time the last
      byte is on the wire.

    Parameters
    ----------
    key : str
        The pump's three-letter key.
    variant : {"newer", "earlier"} or FirmwareVariant
    max_steps : int
        The firmware's ``maxSteps``; targets are clamped to ``[min_steps, max_steps]``.
    min_steps : int
        The firmware's floor (10).
    tick_hz : float
        Sample rate [Hz] (20.83); faster in tests if wanted.
    stable_ms : int
        Stable time calibration waits for [ms] (4000; less in tests).
    set_point_dmbar, band_dmbar : int
        Calibration set point and band [0.1 mbar] (850 mbar, +-10 mbar).
    pressure_dmbar : int
        Initial sensor reading [0.1 mbar absolute]; a settable attribute.
    boot_s : float
        Time after the port is opened during which the board drops input [s].
    baud_timing : bool
        Give every write its duration at ``baudrate`` (10 bits per byte) before it is
        delivered.
    baudrate : int
        [bit/s]
    max_step_rate_hz : float, optional
        Override the variant's step-rate limit [steps/s].
    sink : callable, optional
        ``sink(data: bytes, t_s: float)``: what the firmware sends, with the time [s] it is
        fully on the wire.  Without one the output is only recorded (:attr:`sent`).
    on_state : callable, optional
        ``on_state(state: str)``, called on every state change (a driver's waiters).
    t0_s : float
        Time origin of ``millis()`` until the first :meth:`on_open` [s].

    Notes
    -----
    :meth:`plunger_steps` and :attr:`pressure_dmbar` may be used from another thread than
    the driver's (a physics thread): the motion state is read under a lock.
    """

    def __init__(self, key: str, *, variant: str | FirmwareVariant = "newer",
                 max_steps: int = 16_000, min_steps: int = FIRMWARE_MIN_STEPS,
                 tick_hz: float = TICK_HZ, stable_ms: int = 4000, set_point_dmbar: int = 8500,
                 band_dmbar: int = 100, pressure_dmbar: int = 8500, boot_s: float = 1.0,
                 baud_timing: bool = True, baudrate: int = BAUDRATE,
                 max_step_rate_hz: float | None = None,
                 sink: Callable[[bytes, float], None] | None = None,
                 on_state: Callable[[str], None] | None = None, t0_s: float = 0.0):
        self.key = check_key(key)
        if isinstance(variant, str):
            if variant not in VARIANTS:
                raise ValueError(f"firmware variant = {variant!r} is not allowed: expected "
                                 f"one of {sorted(VARIANTS)}")
            variant = VARIANTS[variant]
        elif not isinstance(variant, FirmwareVariant):
            raise TypeError(f"firmware variant must be a name or a FirmwareVariant, got "
                            f"{variant!r}")
        self.variant = variant
        self.min_steps = _integer("min_steps", min_steps, lambda v: v >= 0, "an integer >= 0")
        self.max_steps = _integer("max_steps", max_steps, lambda v: v >= self.min_steps,
                                  f"an integer >= min_steps = {self.min_steps}")
        check("tick_hz", tick_hz, tick_hz > 0, "> 0 Hz")
        self.period_s = 1.0 / float(tick_hz)
        self.stable_ms = _integer("stable_ms", stable_ms, lambda v: v >= 0, "an integer >= 0 ms")
        self.set_point_dmbar = _integer("set_point_dmbar", set_point_dmbar, lambda v: v >= 0,
                                        "an integer >= 0 (0.1 mbar absolute)")
        self.band_dmbar = _integer("band_dmbar", band_dmbar, lambda v: v >= 0,
                                   "an integer >= 0 (0.1 mbar)")
        self.pressure_dmbar = _integer("pressure_dmbar", pressure_dmbar, lambda v: True,
                                       "an integer (0.1 mbar absolute)")
        check("boot_s", boot_s, boot_s >= 0, ">= 0 s")
        self.boot_s = float(boot_s)
        check("baudrate", baudrate, baudrate > 0, "> 0 bit/s")
        self.byte_time_s = 10.0 / baudrate if baud_timing else 0.0  # 8N1: 10 bits a byte
        rate = self.variant.max_step_rate_hz if max_step_rate_hz is None else max_step_rate_hz
        check("max_step_rate_hz", rate, rate > 0, "> 0 steps/s")
        self.max_step_rate_hz = float(rate)
        check("t0_s", t0_s, True, "a finite time in s")
        self.sink = sink
        self._on_state = on_state

        # Guards the plunger's motion state and the logs, so that another thread (the rig
        # physics, a test) can read them between the driver's calls.
        self._lock = threading.Lock()
        self._state = "closed"  # until a host opens the port
        self._host_open = False
        self._t0 = float(t0_s)
        self._boot_end = 0.0
        self._next_tick = math.inf
        self._line = bytearray()
        self._queued: list[bytes] = []  # lines waiting for the tick (newer firmware)
        self._steps = 0
        self._target = 0
        self._rate = 0.0
        self._acc = 0.0
        self._last_advance = self._t0
        self._driver = False
        self._stable_since: float | None = None
        self._silent = False
        self._truncate: int | None = None
        self._tx_free_s = -math.inf  # when the UART has sent everything so far
        self._received: list[bytes] = []
        self._sent: list[bytes] = []

    def __repr__(self) -> str:
        return (f"LegacyFirmware({self.key!r}, variant={self.variant.name!r}, "
                f"state={self._state!r})")

    # ------------------------------------------------------------------ observation

    @property
    def state(self) -> str:
        """``"closed"`` (no host yet), ``"booting"``, ``"handshake"``, ``"calibrating"``,
        ``"active"``, ``"fault"`` or ``"stopped"`` (powered off: :meth:`power_off`)."""
        return self._state

    @property
    def host_open(self) -> bool:
        """Whether the host has the port open (as far as the firmware knows)."""
        return self._host_open

    @property
    def steps(self) -> int:
        """The step count [steps]."""
        return self._steps

    @property
    def target(self) -> int:
        """The (clamped) step target [steps]."""
        return self._target

    @property
    def driver_enabled(self) -> bool:
        return self._driver

    @property
    def silent(self) -> bool:
        """Whether the board is hung (:meth:`stop_answering`)."""
        return self._silent

    @property
    def received(self) -> list[bytes]:
        """The lines the firmware has read and processed, without their newline."""
        with self._lock:
            return list(self._received)

    @property
    def sent(self) -> list[bytes]:
        """Every write to the port, in order."""
        with self._lock:
            return list(self._sent)

    def next_event_s(self) -> float:
        """When :meth:`advance` has something to do: the end of the boot or the next tick
        [s]; ``inf`` if nothing happens until the host does something."""
        if self._state in _RUNNING:
            return self._next_tick
        if self._state == "booting":
            return self._boot_end
        return math.inf

    def millis(self, now: float) -> int:
        """The firmware's ``millis()`` at ``now`` [ms] (32-bit, from the last reset)."""
        return int((now - self._t0) * 1000.0) & 0xFFFFFFFF

    def plunger_steps(self, now: float) -> float:
        """The plunger position in steps at ``now`` [s]: the whole steps done plus the motion
        since, at the current rate, never past the target.  What a physics model of the
        syringe needs (a float, continuous between the driver's calls)."""
        with self._lock:
            steps, target = self._steps, self._target
            if not self._driver or self._silent or steps == target:
                return float(steps)
            moved = self._acc + self._rate * max(0.0, now - self._last_advance)
            return float(steps) + math.copysign(min(moved, abs(target - steps)),
                                                target - steps)

    # ------------------------------------------------------------------ the port

    def on_open(self, now: float) -> None:
        """The host opened the port: DTR resets the board, everything starts over."""
        if self._state == "stopped":
            return
        self._host_open = True
        with self._lock:
            self._t0 = self._last_advance = now
            self._steps = self._target = 0
        self._line.clear()
        self._queued.clear()
        self._driver = False
        self._next_tick = math.inf
        self._boot_end = now + self.boot_s
        self._set_state("booting" if self.boot_s > 0 else "handshake")

    def on_close(self, now: float) -> None:
        """The host closed the port."""
        if self._state == "stopped":
            return
        if self.variant.d_frame_on_port_close and self._state in _RUNNING:
            self._write(self._frame(DisabledFrame, now), now)  # nobody reads it: it is shut
            self._disable(now)
        self._host_open = False

    def on_bytes(self, data: bytes, now: float) -> None:
        """Bytes from the host, arrived by ``now``: read lines and handle them (the newer
        firmware, once started, queues them for its next tick)."""
        if self._state in ("booting", "stopped") or self._silent:
            return  # the bootloader (or a hung board) swallows it
        self._line += data
        while (end := self._line.find(b"\n")) >= 0:
            line = bytes(self._line[:end])
            del self._line[:end + 1]
            if self.variant.serial_on_tick and self._state in _RUNNING:
                self._queued.append(line)
            else:
                self._handle(line, now)

    def advance(self, now: float) -> None:
        """Bring the firmware to ``now``: the plunger's motion, the end of the boot, and the
        tick if one is due.

        One tick per call: a driver that calls late (a loaded machine) gets one tick at
        ``now`` and the next one a period later: the firmware keeps its rate, not its phase.
        """
        if self._state == "stopped":
            return
        self._move(now)
        if self._state == "booting" and now >= self._boot_end:
            self._set_state("handshake")
        if self._state in _RUNNING and now >= self._next_tick:
            self._next_tick += self.period_s
            if self._next_tick <= now:  # fell behind: keep the rate, not the phase
                self._next_tick = now + self.period_s
            self.tick(now)

    def tick(self, now: float) -> None:
        """The firmware's 20.83 Hz service at ``now`` (the queued serial lines of the newer
        firmware, the over-pressure check, the calibration); :meth:`advance` calls it when a
        tick is due."""
        if self._silent:
            return
        for line in self._queued:  # the newer firmware services its serial line here
            self._handle(line, now)
            if self._state not in _RUNNING:
                break
        self._queued.clear()
        if self._state not in _RUNNING:
            return
        limit = self.variant.over_pressure_dmbar
        if limit is not None and self.pressure_dmbar > limit:
            self._enter_fault(now)
            return
        if self._state == "calibrating":
            if abs(self.pressure_dmbar - self.set_point_dmbar) > self.band_dmbar:
                self._stable_since = None
                remaining_ms = float(self.stable_ms)
            else:
                if self._stable_since is None:
                    self._stable_since = now
                remaining_ms = self.stable_ms - (now - self._stable_since) * 1000.0
            if remaining_ms <= 0:
                with self._lock:
                    self._steps = self._target = 0
                self._write(self._frame(CalibrationDone, now, steps=0), now)
                self._set_state("active")
            else:
                self._write(self._frame(CalibrationFrame, now,
                                        remaining_ms=math.ceil(remaining_ms)), now)

    # ------------------------------------------------------------------ fault injection

    def send_raw(self, data: bytes, now: float) -> None:
        """Write ``data`` as is (garbage, a hand-made frame): neither truncated nor silenced."""
        self._write(bytes(data), now, raw=True)

    def truncate_next_frame(self, keep: int | None = None) -> None:
        """Cut the next frame to its first ``keep`` bytes (default: half of it)."""
        if keep is not None:
            keep = _integer("keep", keep, lambda v: v >= 0, "an integer >= 0 bytes or None")
        self._truncate = -1 if keep is None else keep

    def stop_answering(self, now: float) -> None:
        """Hang: read and drop everything, send nothing, move nothing."""
        self._move(now)
        self._silent = True

    def resume_answering(self, now: float) -> None:
        self._move(now)
        self._silent = False

    def trigger_limit(self, now: float) -> None:
        """A limit switch: the fault state (earlier) or a silent driver disable (newer)."""
        if self._state == "stopped":
            return
        if self.variant.limit_faults:
            if self._state in _RUNNING:
                self._enter_fault(now)
        else:
            self._move(now)
            self._driver = False

    def power_off(self, now: float) -> None:
        """The board loses power (its USB link vanished): nothing moves or answers again."""
        self._move(now)
        self._driver = False
        self._queued.clear()
        self._next_tick = math.inf
        self._host_open = False
        self._set_state("stopped")

    # ------------------------------------------------------------------ internals

    def _set_state(self, state: str) -> None:
        self._state = state
        if self._on_state is not None:
            self._on_state(state)

    def _frame(self, kind, now: float, **fields) -> bytes:
        # The firmware clamps a negative reading to 0.
        sample = dict(pressure_dmbar=max(0, int(self.pressure_dmbar)),
                      millis_ms=self.millis(now))
        if kind in (DisabledFrame, LimitFrame, CalibrationFrame, CalibrationDone):
            sample["key"] = self.key
        return encode_frame(kind(**fields, **sample), step_width=self.variant.step_width)

    def _handle(self, line: bytes, now: float) -> None:
        with self._lock:
            self._received.append(line)
        state = self._state
        if state == "handshake":
            if line:
                self._write(encode_frame(KeyReply(self.key)), now)
                if line == self.key.encode("ascii"):
                    self._start_calibration(now)
        elif state == "fault":
            if line:
                self._write(self._frame(LimitFrame, now), now)
        elif line == b"SClosed":
            self._write(self._frame(DisabledFrame, now), now)
            self._disable(now)
        elif state == "active" and line[:1] == b"S":
            self._move(now)
            target = min(max(_to_int(line[1:]), self.min_steps), self.max_steps)
            with self._lock:
                self._target = target
                # Spread the steps over one sample period, never faster than the limit.
                self._rate = min(abs(target - self._steps) / self.period_s,
                                 self.max_step_rate_hz)
                self._acc = 0.0
            self._write(self._frame(StepReply, now, steps=self._steps), now)
        # Anything else is ignored, as the firmware does.

    def _start_calibration(self, now: float) -> None:
        self._driver = True
        self._stable_since = None
        self._next_tick = now + self.period_s
        self._set_state("calibrating")

    def _disable(self, now: float) -> None:
        self._move(now)
        self._driver = False
        self._queued.clear()
        self._next_tick = math.inf
        self._set_state("handshake")

    def _enter_fault(self, now: float) -> None:
        # Driver off and plunger backed off 2 mm (not emulated: the L frames carry no steps).
        self._move(now)
        self._driver = False
        self._queued.clear()
        self._next_tick = math.inf
        self._set_state("fault")

    def _move(self, now: float) -> None:
        """The whole steps done by ``now``, at the current rate (the fraction is kept)."""
        with self._lock:
            dt, self._last_advance = now - self._last_advance, now
            if not self._driver or self._silent or self._steps == self._target:
                self._acc = 0.0
                return
            self._acc += self._rate * dt
            # The tick's time is a sum of float periods: rate * dt lands a hair below the
            # whole step the spreading owes at the tick's end, which int() would drop.
            n = int(self._acc + 1e-9)
            if n:
                self._acc -= n
                delta = self._target - self._steps
                self._steps += int(math.copysign(min(n, abs(delta)), delta))

    def _write(self, data: bytes, now: float, raw: bool = False) -> None:
        if self._silent and not raw:
            return
        if not self._host_open:
            return  # nobody is listening; a USB-serial link drops it too
        if self._truncate is not None and not raw:
            keep = len(data) // 2 if self._truncate < 0 else self._truncate
            data, self._truncate = data[:keep], None
        # The UART sends one write after the other: this one is on the wire when the
        # previous ones are, plus its own bytes.
        done_s = max(now, self._tx_free_s) + len(data) * self.byte_time_s
        self._tx_free_s = done_s
        with self._lock:
            self._sent.append(data)
        if self.sink is not None:
            self.sink(data, done_s)


def _from_firmware(name: str, doc: str) -> property:
    return property(lambda self: getattr(self.firmware, name), doc=doc)


class FirmwareView:
    """What an emulated pump shows of its :class:`LegacyFirmware` (``self.firmware``): shared
    by the pty emulator and the in-process rig's pumps."""

    firmware: LegacyFirmware

    @property
    def steps(self) -> int:
        return self.firmware.steps

    @property
    def target(self) -> int:
        return self.firmware.target

    @property
    def driver_enabled(self) -> bool:
        return self.firmware.driver_enabled

    @property
    def received(self) -> list[bytes]:
        """The lines the firmware has read and processed, without their newline."""
        return self.firmware.received

    @property
    def sent(self) -> list[bytes]:
        """Every write of the firmware, in order."""
        return self.firmware.sent


class LegacyFirmwareEmulator(FirmwareView):
    """One legacy pump firmware on a pseudo-terminal, in real time.

    A thread runs a :class:`LegacyFirmware` against the pty's master side on the monotonic
    clock.  A pty has no baud rate: the thread holds each write until the time the firmware
    says it is on the wire (``baud_timing``).

    Parameters
    ----------
    key : str
        The pump's three-letter key.
    closed_poll_s : float
        How often the thread looks for the host opening the port [s].
    **firmware_options
        :class:`LegacyFirmware`'s settings (``variant``, ``max_steps``, ``min_steps``,
        ``tick_hz``, ``stable_ms``, ``set_point_dmbar``, ``band_dmbar``, ``pressure_dmbar``,
        ``boot_s``, ``baud_timing``, ``baudrate``, ``max_step_rate_hz``).

    Attributes
    ----------
    port : str
        The pseudo-terminal's path, to open with pyserial.
    firmware : LegacyFirmware
        The state machine (its settings are also readable here: ``key``, ``variant``,
        ``max_steps``, ``period_s``, ...).
    dropped_bytes : int
        Bytes not written because the host did not read them.
    """

    def __init__(self, key: str, *, closed_poll_s: float = 0.01, **firmware_options):
        unknown = set(firmware_options) - set(FIRMWARE_OPTIONS)
        if unknown:
            raise TypeError(f"unknown firmware option(s) {sorted(unknown)}: expected some of "
                            f"{', '.join(FIRMWARE_OPTIONS)}")
        check("closed_poll_s", closed_poll_s, closed_poll_s > 0, "> 0 s")
        self._cond = threading.Condition()
        self.firmware = LegacyFirmware(key, **firmware_options, sink=self._deliver,
                                       on_state=self._state_changed, t0_s=time.monotonic())
        self.closed_poll_s = float(closed_poll_s)

        import fcntl  # POSIX only, as the pty: the core above needs neither

        master, slave = os.openpty()
        self.port = os.ttyname(slave)
        # Only the host holds the slave side: when it closes the port, reads on the master
        # fail with EIO, which is how the board "sees" the port close (and open: EAGAIN).
        os.close(slave)
        fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
        self._master: int | None = master
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self.dropped_bytes = 0
        self._actions: list = []
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"legacy-emulator-{self.key}",
                                        daemon=True)

    key = _from_firmware("key", "The pump's three-letter key.")
    variant = _from_firmware("variant", "The :class:`FirmwareVariant`.")
    max_steps = _from_firmware("max_steps", "The firmware's maxSteps [steps].")
    min_steps = _from_firmware("min_steps", "The firmware's floor [steps].")
    period_s = _from_firmware("period_s", "The tick period [s].")
    stable_ms = _from_firmware("stable_ms", "The calibration's stable time [ms].")
    set_point_dmbar = _from_firmware("set_point_dmbar", "Calibration set point [0.1 mbar].")
    band_dmbar = _from_firmware("band_dmbar", "Calibration band [0.1 mbar].")
    boot_s = _from_firmware("boot_s", "Boot time after the port is opened [s].")
    byte_time_s = _from_firmware("byte_time_s", "Wire time of one byte [s] (0: untimed).")
    max_step_rate_hz = _from_firmware("max_step_rate_hz", "Step-rate limit [steps/s].")

    @property
    def pressure_dmbar(self) -> int:
        """The sensor reading the firmware reports [0.1 mbar absolute]; settable."""
        return self.firmware.pressure_dmbar

    @pressure_dmbar.setter
    def pressure_dmbar(self, value: int) -> None:
        self.firmware.pressure_dmbar = value

    # ------------------------------------------------------------------ life cycle

    def __repr__(self) -> str:
        return (f"LegacyFirmwareEmulator({self.key!r}, variant={self.variant.name!r}, "
                f"port={self.port!r}, state={self.state!r})")

    def start(self) -> LegacyFirmwareEmulator:
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the pseudo-terminal; raise if the thread does not end."""
        self._stopping = True
        if self._thread.is_alive():
            self._wake()
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                raise RuntimeError(f"{self!r}: emulator thread did not stop within {timeout_s} s")
        self._close_fds()

    def __enter__(self) -> LegacyFirmwareEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def is_alive(self) -> bool:
        return self._thread.is_alive()

    # ------------------------------------------------------------------ observation

    @property
    def state(self) -> str:
        """``"closed"`` (no host yet), ``"booting"``, ``"handshake"``, ``"calibrating"``,
        ``"active"``, ``"fault"`` or ``"stopped"`` (the thread has ended)."""
        return self.firmware.state

    def wait_for_state(self, state: str, timeout_s: float = 2.0) -> bool:
        """Block until the firmware is in ``state``; False at the timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self.firmware.state == state, timeout_s)

    def plunger_steps(self, now: float | None = None) -> float:
        """The plunger position in steps at ``now`` (monotonic s, default: now); see
        :meth:`LegacyFirmware.plunger_steps`."""
        return self.firmware.plunger_steps(time.monotonic() if now is None else now)

    # ------------------------------------------------------------------ fault injection

    def send_raw(self, data: bytes) -> None:
        """Write ``data`` as is (garbage, a hand-made frame); returns once written."""
        data = bytes(data)
        self._do(lambda: self.firmware.send_raw(data, time.monotonic()))

    def truncate_next_frame(self, keep: int | None = None) -> None:
        """Cut the next frame to its first ``keep`` bytes (default: half of it)."""
        self._do(lambda: self.firmware.truncate_next_frame(keep))

    def stop_answering(self) -> None:
        """Hang: read and drop everything, send nothing, move nothing."""
        self._do(lambda: self.firmware.stop_answering(time.monotonic()))

    def resume_answering(self) -> None:
        self._do(lambda: self.firmware.resume_answering(time.monotonic()))

    def close_port(self) -> None:
        """Close the pseudo-terminal under the host (a device unplugged); the thread ends."""
        self._do(self._close_master)

    def trigger_limit(self) -> None:
        """A limit switch: the fault state (earlier) or a silent driver disable (newer)."""
        self._do(lambda: self.firmware.trigger_limit(time.monotonic()))

    def _do(self, action, timeout_s: float = 2.0) -> None:
        """Run ``action`` in the emulator thread, so that it is ordered with the firmware's
        own writes, and wait for it."""
        if not self._thread.is_alive():
            raise RuntimeError(f"{self!r} is not running")
        done = threading.Event()
        with self._cond:
            self._actions.append((action, done))
        self._wake()
        if not done.wait(timeout_s):
            raise RuntimeError(f"{self!r}: action not run within {timeout_s} s")

    # ------------------------------------------------------------------ the thread

    def _state_changed(self, state: str) -> None:
        with self._cond:
            self._cond.notify_all()

    def _wake(self) -> None:
        fd = self._wake_w
        if fd is not None:
            try:
                os.write(fd, b"x")
            except BlockingIOError:  # already full of wake-ups
                pass

    def _run(self) -> None:
        fw = self.firmware
        try:
            while not self._stopping and self._master is not None:
                self._run_actions()
                if self._master is None:
                    break
                now = time.monotonic()
                timeout = None
                next_event = fw.next_event_s()
                if next_event < math.inf:
                    timeout = max(0.0, next_event - now)
                if fw.host_open:
                    watch = [self._master, self._wake_r]
                else:
                    # A master whose slave is closed is always "readable" (EIO): poll it.
                    watch = [self._wake_r]
                    timeout = self.closed_poll_s if timeout is None else min(timeout,
                                                                             self.closed_poll_s)
                ready, _, _ = select.select(watch, [], [], timeout)
                if self._wake_r in ready:
                    os.read(self._wake_r, 4096)
                self._run_actions()
                if self._master is None:
                    break
                now = time.monotonic()
                self._read_master(now)
                fw.advance(now)
        finally:
            self._close_master()  # the wake pipe stays until stop(): hooks may still poke it
            fw.power_off(time.monotonic())
            with self._cond:
                for _, done in self._actions:
                    done.set()
                self._actions.clear()

    def _run_actions(self) -> None:
        with self._cond:
            actions, self._actions = self._actions, []
        for action, done in actions:
            try:
                action()
            finally:
                done.set()

    def _close_master(self) -> None:
        if self._master is not None:
            os.close(self._master)
            self._master = None

    def _close_fds(self) -> None:
        self._close_master()
        for name in ("_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)

    def _read_master(self, now: float) -> None:
        fw = self.firmware
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:  # the host side is open, with nothing to read
            if not fw.host_open:
                fw.on_open(now)
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            if fw.host_open:  # the host closed the port
                fw.on_close(now)
            return
        if not fw.host_open:
            fw.on_open(now)
        fw.on_bytes(data, now)

    def _deliver(self, data: bytes, done_s: float) -> None:
        """The firmware's sink: a pty delivers at once, so hold the bytes until the UART
        would have sent them."""
        delay = done_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if self._master is None:
            return
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:  # the host is not reading: the bytes are lost
                self.dropped_bytes += len(view)
                return
            except OSError as exc:
                if exc.errno == errno.EIO:  # the host closed the port meanwhile
                    return
                raise
            view = view[n:]
