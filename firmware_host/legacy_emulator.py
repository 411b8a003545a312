"""A protocol-level emulator of one legacy syringe-pump firmware, on a real pseudo-terminal.

:class:`LegacyFirmwareEmulator` opens a pseudo-terminal and runs, in a thread, the firmware's
side of the protocol byte for byte (see :mod:`~bellowpair.firmware_host.protocol`): the
handshake, the calibration frames at the firmware's 20.83 Hz, the ``S<target>`` exchange with
the firmware's clamping, step spreading and step-rate limit, ``SClosed`` and the ``D``/``L``
frames.  A host opens :attr:`~LegacyFirmwareEmulator.port` with pyserial as it would open
``/dev/ttyACM0``.  There is no physics: the pressure is whatever :attr:`pressure_dmbar` is set
to, and the step count moves towards its target at the firmware's rate.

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
- Earlier firmware: above 3500 mbar absolute, or on :meth:`trigger_limit`, it enters its
  fault state, sends nothing more on its own and answers every line with ``L KEY,...E``.
  Newer firmware: no over-pressure check, and a limit switch silently disables the driver.
- Closing the port: the newer firmware sends its ``D`` frame (into the void) and returns to
  its handshake state; the earlier one carries on.  Either is reset when the port is opened
  again.

Fault injection: :meth:`send_raw` (garbage), :meth:`truncate_next_frame`,
:meth:`stop_answering`/:meth:`resume_answering` (a hung board), :meth:`close_port` (the
device vanishes), :meth:`trigger_limit`, and the pressure.

POSIX only (``os.openpty``).
"""

from __future__ import annotations

import errno
import fcntl
import math
import os
import re
import select
import threading
import time
from dataclasses import dataclass

from .protocol import (BAUDRATE, FIRMWARE_MIN_STEPS, CalibrationDone, CalibrationFrame,
                       DisabledFrame, KeyReply, LimitFrame, StepReply, check_key,
                       encode_frame)

__all__ = ["FirmwareVariant", "EARLIER", "NEWER", "VARIANTS", "TICK_HZ",
           "LegacyFirmwareEmulator"]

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

_RUNNING = ("calibrating", "active")
_TOINT = re.compile(rb"\s*([+-]?[0-9]+)")


def _to_int(text: bytes) -> int:
    """Arduino ``String.toInt()``: the leading integer, or 0 if there is none."""
    match = _TOINT.match(text)
    return int(match.group(1)) if match else 0


class LegacyFirmwareEmulator:
    """One legacy pump firmware on a pseudo-terminal.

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
        Delay every write by its duration at ``baudrate`` (10 bits per byte).
    max_step_rate_hz : float, optional
        Override the variant's step-rate limit [steps/s].

    Attributes
    ----------
    port : str
        The pseudo-terminal's path, to open with pyserial.
    key : str
    variant : FirmwareVariant
    """

    def __init__(self, key: str, *, variant: str | FirmwareVariant = "newer",
                 max_steps: int = 16_000, min_steps: int = FIRMWARE_MIN_STEPS,
                 tick_hz: float = TICK_HZ, stable_ms: int = 4000, set_point_dmbar: int = 8500,
                 band_dmbar: int = 100, pressure_dmbar: int = 8500, boot_s: float = 1.0,
                 baud_timing: bool = True, baudrate: int = BAUDRATE,
                 max_step_rate_hz: float | None = None, closed_poll_s: float = 0.01):
        self.key = check_key(key)
        self.variant = VARIANTS[variant] if isinstance(variant, str) else variant
        if not min_steps <= max_steps:
            raise ValueError(f"max_steps = {max_steps} is below min_steps = {min_steps}")
        if not (tick_hz > 0 and stable_ms >= 0 and boot_s >= 0 and closed_poll_s > 0):
            raise ValueError("tick_hz and closed_poll_s must be > 0, stable_ms and boot_s >= 0")
        self.max_steps, self.min_steps = int(max_steps), int(min_steps)
        self.period_s = 1.0 / float(tick_hz)
        self.stable_ms = int(stable_ms)
        self.set_point_dmbar, self.band_dmbar = int(set_point_dmbar), int(band_dmbar)
        self.pressure_dmbar = int(pressure_dmbar)
        self.boot_s = float(boot_s)
        self.byte_time_s = 10.0 / baudrate if baud_timing else 0.0  # 8N1: 10 bits a byte
        self.max_step_rate_hz = float(max_step_rate_hz or self.variant.max_step_rate_hz)
        self.closed_poll_s = float(closed_poll_s)

        master, slave = os.openpty()
        self.port = os.ttyname(slave)
        # Only the host holds the slave side: when it closes the port, reads on the master
        # fail with EIO, which is how the board "sees" the port close (and open: EAGAIN).
        os.close(slave)
        fcntl.fcntl(master, fcntl.F_SETFL, fcntl.fcntl(master, fcntl.F_GETFL) | os.O_NONBLOCK)
        self._master: int | None = master
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)

        self._cond = threading.Condition()
        # Guards the plunger's motion state, so another thread (the rig physics) can read
        # the position *now* (plunger_steps) between this thread's wake-ups.
        self._motion = threading.Lock()
        self._state = "closed"  # until a host opens the port
        self._host_open = False
        self._t0 = time.monotonic()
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
        self._received: list[bytes] = []
        self._sent: list[bytes] = []
        self.dropped_bytes = 0  # bytes not written because the host did not read them
        self._actions: list = []
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name=f"legacy-emulator-{self.key}",
                                        daemon=True)

    # ------------------------------------------------------------------ life cycle

    def __repr__(self) -> str:
        return (f"LegacyFirmwareEmulator({self.key!r}, variant={self.variant.name!r}, "
                f"port={self.port!r}, state={self._state!r})")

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
        ``"active"``, ``"fault"`` or ``"stopped"``."""
        return self._state

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def target(self) -> int:
        return self._target

    @property
    def driver_enabled(self) -> bool:
        return self._driver

    @property
    def received(self) -> list[bytes]:
        """The lines the firmware has read and processed, without their newline."""
        with self._cond:
            return list(self._received)

    @property
    def sent(self) -> list[bytes]:
        """Every write to the port, in order."""
        with self._cond:
            return list(self._sent)

    def wait_for_state(self, state: str, timeout_s: float = 2.0) -> bool:
        """Block until the firmware is in ``state``; False at the timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._state == state, timeout_s)

    # ------------------------------------------------------------------ fault injection

    def send_raw(self, data: bytes) -> None:
        """Write ``data`` as is (garbage, a hand-made frame); returns once written."""
        self._do(lambda: self._write(bytes(data), raw=True))

    def truncate_next_frame(self, keep: int | None = None) -> None:
        """Cut the next frame to its first ``keep`` bytes (default: half of it)."""
        def act():
            self._truncate = -1 if keep is None else int(keep)
        self._do(act)

    def stop_answering(self) -> None:
        """Hang: read and drop everything, send nothing, move nothing."""
        self._do(lambda: setattr(self, "_silent", True))

    def resume_answering(self) -> None:
        self._do(lambda: setattr(self, "_silent", False))

    def close_port(self) -> None:
        """Close the pseudo-terminal under the host (a device unplugged); the thread ends."""
        self._do(self._close_master)

    def trigger_limit(self) -> None:
        """A limit switch: the fault state (earlier) or a silent driver disable (newer)."""
        def act():
            if self.variant.limit_faults:
                if self._state in _RUNNING:
                    self._enter_fault()
            else:
                self._driver = False
        self._do(act)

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

    def _wake(self) -> None:
        fd = self._wake_w
        if fd is not None:
            try:
                os.write(fd, b"x")
            except BlockingIOError:  # already full of wake-ups
                pass

    def _set_state(self, state: str) -> None:
        with self._cond:
            self._state = state
            self._cond.notify_all()

    def _millis(self, now: float) -> int:
        return int((now - self._t0) * 1000.0) & 0xFFFFFFFF

    def _run(self) -> None:
        try:
            while not self._stopping and self._master is not None:
                self._run_actions()
                if self._master is None:
                    break
                now = time.monotonic()
                timeout = None
                if self._state in _RUNNING:
                    timeout = max(0.0, self._next_tick - now)
                elif self._state == "booting":
                    timeout = max(0.0, self._boot_end - now)
                if self._host_open:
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
                self._advance(now)
                self._read_master(now)
                if self._state == "booting" and now >= self._boot_end:
                    self._set_state("handshake")
                if self._state in _RUNNING and now >= self._next_tick:
                    self._next_tick += self.period_s
                    if self._next_tick <= now:  # fell behind: keep the rate, not the phase
                        self._next_tick = now + self.period_s
                    self._tick(now)
        finally:
            self._close_master()  # the wake pipe stays until stop(): hooks may still poke it
            self._set_state("stopped")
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
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:  # the host side is open, with nothing to read
            if not self._host_open:
                self._on_host_open(now)
            return
        except OSError as exc:
            if exc.errno != errno.EIO:
                raise
            if self._host_open:  # the host closed the port
                self._on_host_close(now)
            return
        if not self._host_open:
            self._on_host_open(now)
        self._on_bytes(data, now)

    def _on_host_open(self, now: float) -> None:
        # DTR resets the board: everything starts over.
        self._host_open = True
        with self._motion:
            self._t0 = self._last_advance = now
            self._steps = self._target = 0
        self._line.clear()
        self._queued.clear()
        self._driver = False
        self._next_tick = math.inf
        self._boot_end = now + self.boot_s
        self._set_state("booting" if self.boot_s > 0 else "handshake")

    def _on_host_close(self, now: float) -> None:
        if self.variant.d_frame_on_port_close and self._state in _RUNNING:
            self._write(self._frame(DisabledFrame, now))  # nobody reads it: the port is shut
            self._disable()
        self._host_open = False

    def _on_bytes(self, data: bytes, now: float) -> None:
        if self._state == "booting" or self._silent:
            return  # the bootloader (or a hung board) swallows it
        self._line += data
        while (end := self._line.find(b"\n")) >= 0:
            line = bytes(self._line[:end])
            del self._line[:end + 1]
            if self.variant.serial_on_tick and self._state in _RUNNING:
                self._queued.append(line)
            else:
                self._handle(line, now)

    def _frame(self, kind, now: float, **fields) -> bytes:
        # The firmware clamps a negative reading to 0.
        sample = dict(pressure_dmbar=max(0, int(self.pressure_dmbar)),
                      millis_ms=self._millis(now))
        if kind in (DisabledFrame, LimitFrame, CalibrationFrame, CalibrationDone):
            sample["key"] = self.key
        return encode_frame(kind(**fields, **sample), step_width=self.variant.step_width)

    def _handle(self, line: bytes, now: float) -> None:
        with self._cond:
            self._received.append(line)
        state = self._state
        if state == "handshake":
            if line:
                self._write(encode_frame(KeyReply(self.key)))
                if line == self.key.encode("ascii"):
                    self._start_calibration(now)
        elif state == "fault":
            if line:
                self._write(self._frame(LimitFrame, now))
        elif line == b"SClosed":
            self._write(self._frame(DisabledFrame, now))
            self._disable()
        elif state == "active" and line[:1] == b"S":
            self._advance(now)
            target = min(max(_to_int(line[1:]), self.min_steps), self.max_steps)
            with self._motion:
                self._target = target
                # Spread the steps over one sample period, never faster than the limit.
                self._rate = min(abs(target - self._steps) / self.period_s,
                                 self.max_step_rate_hz)
                self._acc = 0.0
            self._write(self._frame(StepReply, now, steps=self._steps))
        # Anything else is ignored, as the firmware does.

    def _start_calibration(self, now: float) -> None:
        self._driver = True
        self._stable_since = None
        self._next_tick = now + self.period_s
        self._set_state("calibrating")

    def _disable(self) -> None:
        self._driver = False
        self._queued.clear()
        self._next_tick = math.inf
        self._set_state("handshake")

    def _enter_fault(self) -> None:
        # Driver off and plunger backed off 2 mm (not emulated: the L frames carry no steps).
        self._driver = False
        self._queued.clear()
        self._next_tick = math.inf
        self._set_state("fault")

    def _advance(self, now: float) -> None:
        with self._motion:
            dt, self._last_advance = now - self._last_advance, now
            if not self._driver or self._silent or self._steps == self._target:
                self._acc = 0.0
                return
            self._acc += self._rate * dt
            n = int(self._acc)
            if n:
                self._acc -= n
                delta = self._target - self._steps
                self._steps += int(math.copysign(min(n, abs(delta)), delta))

    def plunger_steps(self, now: float | None = None) -> float:
        """The plunger position in steps at ``now`` (monotonic s), between this thread's
        wake-ups: the whole steps done plus the motion since, at the current rate, never past
        the target.  What a physics model of the syringe needs (a float)."""
        now = time.monotonic() if now is None else now
        with self._motion:
            steps, target = self._steps, self._target
            if not self._driver or self._silent or steps == target:
                return float(steps)
            moved = self._acc + self._rate * max(0.0, now - self._last_advance)
            return float(steps) + math.copysign(min(moved, abs(target - steps)),
                                                target - steps)

    def _tick(self, now: float) -> None:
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
            self._enter_fault()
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
                with self._motion:
                    self._steps = self._target = 0
                self._write(self._frame(CalibrationDone, now, steps=0))
                self._set_state("active")
            else:
                self._write(self._frame(CalibrationFrame, now,
                                        remaining_ms=math.ceil(remaining_ms)))

    def _write(self, data: bytes, raw: bool = False) -> None:
        if self._silent and not raw:
            return
        if not self._host_open or self._master is None:
            return  # nobody is listening; a USB-serial link drops it too
        if self._truncate is not None and not raw:
            keep = len(data) // 2 if self._truncate < 0 else self._truncate
            data, self._truncate = data[:keep], None
        if self.byte_time_s:
            time.sleep(len(data) * self.byte_time_s)  # the UART takes this long to send it
        with self._cond:
            self._sent.append(data)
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
