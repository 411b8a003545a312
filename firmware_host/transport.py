"""One pump's serial port (pyserial), with a bound on every wait.

:class:`SerialTransport` moves bytes between a serial port and a
:class:`~bellowpair.firmware_host.protocol.PumpProtocol`: it sends the protocol's requests and
hands back the frames its parser finds, raising the errors of
:mod:`~bellowpair.firmware_host.errors` with the port and the pump key in them.  Every wait
is a :class:`Deadline` on the transport's clock and every read is a blocking read whose
timeout is the deadline's remaining time: nothing spins on ``in_waiting``, and the input
buffer is never flushed (flushing would throw away frames the firmware sent).

The clock (``clock=``, a :class:`~bellowpair.firmware_host.clock.Clock`) is real time by
default (:class:`~bellowpair.firmware_host.clock.MonotonicClock`: the rig, the pty
emulator).  The in-process emulator (:mod:`~bellowpair.firmware_host.emulator.world`) passes its
simulated clock with its ports, which are pyserial URLs (``bpsim://<rig-id>/<KEY>``, a
handler registered with pyserial's ``protocol_handler_packages`` when ``emulator.world`` is
imported): its reads block in simulated time, and the same transport code runs faster than
real time.  Callers do not change, only the port names and the clock::

    rig = InProcessRig(physics)
    pumps = discover(rig.ports.values(), ["LHS", "RHS"], protocol, clock=rig.clock)

The life of a pump link (:func:`~bellowpair.firmware_host.discovery.discover` finds the pumps
by key)::

    pumps = discover(["/dev/ttyACM0", "/dev/ttyACM1"], ["LHS", "RHS"],
                     LegacyAsciiProtocol(max_steps=2526))    # identified, then started
    for pump in pumps.values():
        pump.wait_calibration(timeout_s=60)                 # -> CalibrationDone
    reply = pumps["LHS"].exchange(1200, timeout_s=0.25)     # -> StepReply
    sent = pumps["RHS"].send_step(1200, timeout_s=0.25)     # -> StepRequest, then later
    reply = pumps["RHS"].receive_step(sent)                 # -> StepReply
    stop_pumps(pumps.values())                              # SClosed until each D frame
    for pump in pumps.values():
        pump.close()

Phases (``SerialTransport.phase``): ``"opened"`` -> :meth:`~SerialTransport.identify` ->
``"identified"`` -> :meth:`~SerialTransport.start` -> ``"calibrating"`` ->
:meth:`~SerialTransport.wait_calibration` -> ``"active"`` -> :func:`stop_pumps`
-> ``"identified"`` (the board is back in its handshake state) -> :meth:`~SerialTransport.close`
-> ``"closed"``.

Stopping is confirmed, never assumed (the legacy firmware does not notice a port close, and
it swallows a line sent in the second after its key echo): :func:`stop_pumps` sends the stop
request to every running pump, re-sends it every ``protocol.stop_resend_s`` until that pump's
``D`` frame arrives, at most ``protocol.stop_timeout_s``, and consumes the step reply that
follows a ``D`` in the active phase.  A pump that never confirms raises
:class:`~.errors.StopUnconfirmed` (its driver may still be enabled).  Nothing is sent to a
pump for ``protocol.quiet_after_key_s`` after its key echo.

A board found live at discovery (a port opened without a reset: an adapter that does not
pulse DTR, a host restarted after a crash) answers the probe -- the stop request itself --
with its ``D`` frame, or with the frames of the phase it is in; :meth:`~SerialTransport.identify`
then stops it (confirmed) before it hand-shakes, and says so (:attr:`SerialTransport.found_live`).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from dataclasses import dataclass
from collections.abc import Callable, Mapping

import serial

from .clock import Clock, as_clock
from .errors import (FrameError, HandshakeError, MalformedFrame, PortError, PumpError,
                     PumpFault, PumpTimeout, StopUnconfirmed, UnexpectedFrame)
from .protocol import (CalibrationDone, CalibrationFrame, DisabledFrame, Frame, KeyReply,
                       LimitFrame, PumpProtocol, StepReply, check_key)

__all__ = ["Deadline", "SerialTransport", "StepRequest", "stop_pumps"]

log = logging.getLogger(__name__)


class Deadline:
    """A bound on a wait, as a point on a monotonic clock (in the manner of pyserial's
    ``Timeout``).

    Parameters
    ----------
    seconds : float
        The bound [s], finite and >= 0: every wait here ends.
    clock : callable, optional
        Monotonic clock returning seconds (``time.monotonic``; a ``Clock``'s ``now``).
    """

    __slots__ = ("seconds", "_start", "_end", "_clock")

    def __init__(self, seconds: float, *, clock: Callable[[], float] = time.monotonic):
        seconds = float(seconds)
        if not (0.0 <= seconds < math.inf):
            raise ValueError(f"a wait bound must be finite and >= 0 s, got {seconds!r} s")
        self.seconds = seconds
        self._clock = clock
        self._start = clock()
        self._end = self._start + seconds

    @classmethod
    def coerce(cls, value: Deadline | float, *,
               clock: Callable[[], float] = time.monotonic) -> Deadline:
        """``value`` if it is a Deadline (on its own clock), else a new one of ``value``
        seconds from now on ``clock``."""
        return value if isinstance(value, Deadline) else cls(value, clock=clock)

    def remaining(self) -> float:
        """Seconds left, >= 0."""
        return max(0.0, self._end - self._clock())

    @property
    def expired(self) -> bool:
        return self._clock() >= self._end

    def elapsed(self) -> float:
        """Seconds since the deadline was made."""
        return self._clock() - self._start

    def sooner(self, seconds: float) -> Deadline:
        """A deadline ``seconds`` from now, or this one if it comes first."""
        return Deadline(min(float(seconds), self.remaining()), clock=self._clock)

    def __repr__(self) -> str:
        return f"Deadline({self.seconds:g} s, {self.remaining():.3f} s left)"


@dataclass(frozen=True)
class StepRequest:
    """A step target sent by :meth:`SerialTransport.send_step`, its reply not yet read.

    Attributes
    ----------
    steps : int
        The target sent [steps].
    request : bytes
        The request as written (``b"S0100\\n"``).
    deadline : Deadline
        The bound on its reply, from when it was written; ``deadline.elapsed()`` is the time
        since.
    """

    steps: int
    request: bytes
    deadline: Deadline


#: The phases in which a pump may be running (and needs a confirmed stop).
_RUNNING = ("starting", "calibrating", "active")
#: Added to the firmware's discard window after a key echo [s]: the echo read may be a
#: stale one, a little before the real one.
QUIET_MARGIN_S = 0.1


class SerialTransport:
    """One pump's serial port, speaking a :class:`PumpProtocol`.

    Opening the port asserts DTR, which resets an Arduino: wait the protocol's
    ``reset_wait_s`` before the first request
    (:func:`~bellowpair.firmware_host.discovery.discover` does).

    Parameters
    ----------
    port : str
        Device path (``/dev/ttyACM0``, a pseudo-terminal) or a pyserial URL (e.g. an
        in-process pump's ``bpsim://<rig-id>/<KEY>``).
    protocol : PumpProtocol
        The firmware's wire format and step limits.
    write_timeout_s : float
        Bound on one write [s].
    clock : Clock, optional
        The time base of every wait (a float timeout is a :class:`Deadline` on it);
        :class:`~bellowpair.firmware_host.clock.MonotonicClock` by default.  An in-process
        port needs its rig's simulated clock.

    Attributes
    ----------
    port : str
    protocol : PumpProtocol
        Used for requests; may be replaced by one of the same wire format (the parser stays).
    clock : Clock
    key : str or None
        The pump's key, once :meth:`identify` or :meth:`start` has learnt it.
    phase : str
        ``"opened"``, ``"identified"``, ``"starting"`` (the key was sent, no echo yet: the
        pump may be running), ``"calibrating"``, ``"active"`` or ``"closed"``.
    key_echo_s : float or None
        When the last start's key echo was read [s, on :attr:`clock`].
    found_live : str or None
        The phase the board was found in by :meth:`identify` if it was already running
        (``"active"``, ``"calibrating"``, or ``"running"`` when the probe's ``D`` frame
        was the first answer); None if it was in its handshake state.
    stop_confirmation : Frame or None
        The ``D`` (or ``L``) frame that confirmed the last stop.
    stop_error : StopUnconfirmed or None
        Set when a stop was not confirmed.

    Raises
    ------
    PortError
        The port cannot be opened.
    """

    def __init__(self, port: str, protocol: PumpProtocol, *, write_timeout_s: float = 1.0,
                 clock: Clock | None = None):
        if not isinstance(protocol, PumpProtocol):
            raise TypeError(f"protocol must be a PumpProtocol, got {protocol!r}")
        self.clock = as_clock(clock)
        self.port = str(port)
        self.protocol = protocol
        self.key: str | None = None
        self.phase = "opened"
        self.found_live: str | None = None
        self.stop_confirmation: Frame | None = None
        self.stop_error: StopUnconfirmed | None = None
        self._quiet_until = -math.inf  # nothing is sent before this (after a key echo)
        self.key_echo_s: float | None = None
        self.write_timeout_s = float(write_timeout_s)
        self._parser = protocol.new_parser()
        self._pending: deque = deque()  # parsed frames and FrameErrors, in stream order
        try:
            # 8N1; reads block with a per-call timeout (set from the deadline) in _fill.
            self._serial = serial.serial_for_url(
                self.port, baudrate=protocol.baudrate, bytesize=serial.EIGHTBITS,
                parity=serial.PARITY_NONE, stopbits=serial.STOPBITS_ONE, timeout=0,
                write_timeout=self.write_timeout_s, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PortError(f"cannot open the port: {exc}", port=self.port) from exc

    def __repr__(self) -> str:
        return f"SerialTransport({self.port!r}, key={self.key!r}, phase={self.phase!r})"

    def __enter__(self) -> SerialTransport:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # On an error exit, stop the pump but let the original exception through.
        self.close(check=exc_type is None)

    @property
    def is_open(self) -> bool:
        return self._serial is not None

    # ------------------------------------------------------------------ bytes in and out

    def _deadline(self, value: Deadline | float) -> Deadline:
        """``value`` as a Deadline; a float is seconds from now on this transport's clock."""
        return Deadline.coerce(value, clock=self.clock.now)

    def _error(self, cls, *args, **kwargs) -> PumpError:
        return cls(*args, port=self.port, key=self.key, **kwargs)

    def quiet_remaining(self) -> float:
        """Seconds until the pump may be sent anything (0 outside the window after its key
        echo, in which the firmware discards what it reads)."""
        return max(0.0, self._quiet_until - self.clock.now())

    def send(self, data: bytes) -> None:
        """Write ``data`` to the port; in the window after the pump's key echo, first wait
        until it has passed (the firmware would swallow it).

        Raises
        ------
        PumpTimeout
            The write did not complete within ``write_timeout_s``.
        PortError
            The port is closed or failed.
        """
        if self._serial is None:
            raise self._error(PortError, f"cannot send {bytes(data)!r}: the port is closed")
        if self.clock.now() < self._quiet_until:
            self.clock.sleep_until(self._quiet_until)
        try:
            self._serial.write(data)
        except serial.SerialTimeoutException as exc:
            raise self._error(PumpTimeout, f"completed write of {bytes(data)!r}",
                              self.write_timeout_s, self.write_timeout_s) from exc
        except (serial.SerialException, OSError) as exc:
            raise self._error(PortError, f"write of {bytes(data)!r} failed: {exc}") from exc

    def _fill(self, deadline: Deadline) -> None:
        """Block until bytes arrive or the deadline passes; parse what arrived."""
        remaining = deadline.remaining()
        if remaining <= 0 or self._serial is None:
            return
        try:
            # pyserial's timeout setter reconfigures the port (tcgetattr, tcsetattr): set
            # it only where it would overrun the deadline or wake before half of it, which
            # in a loop's steady state (one deadline after another) is never.
            timeout = self._serial.timeout
            if timeout is None or not 0.5 * remaining <= timeout <= remaining:
                self._serial.timeout = remaining
            data = self._serial.read(1)  # blocks until a byte arrives or the timeout
            if data:
                waiting = self._serial.in_waiting  # the rest, without waiting
                if waiting:
                    data += self._serial.read(waiting)
        except (serial.SerialException, OSError) as exc:
            raise self._error(PortError, f"read failed: {exc}") from exc
        if data:
            self._pending.extend(self._parser.feed_items(data))

    def _poll_item(self, deadline: Deadline):
        """The next frame or FrameError, or None at the deadline."""
        while not self._pending:
            if self._serial is None:
                raise self._error(PortError, "cannot read: the port is closed")
            if deadline.expired:
                return None
            self._fill(deadline)
        return self._pending.popleft()

    def _timeout(self, waited_for: str, deadline: Deadline) -> PumpTimeout:
        return self._error(PumpTimeout, waited_for, deadline.seconds, deadline.elapsed(),
                           pending=self._parser.pending)

    def _note_past_discard(self, item) -> None:
        """A calibration frame ends the quiet window: the firmware sends them only once its
        post-handshake discard is over."""
        if isinstance(item, (CalibrationFrame, CalibrationDone)):
            self._quiet_until = -math.inf

    def _check(self, item):
        """Raise for malformed bytes and for the fault frame; pass frames through (a
        calibration frame ends the quiet window: :meth:`_note_past_discard`)."""
        self._note_past_discard(item)
        if isinstance(item, FrameError):
            raise MalformedFrame(item, port=self.port, key=self.key)
        if isinstance(item, LimitFrame):
            raise PumpFault(item, port=self.port, key=item.key)
        return item

    def read_frame(self, deadline: Deadline | float, *, waited_for: str = "frame") -> Frame:
        """The next frame.

        Parameters
        ----------
        deadline : Deadline or float
            Bound on the wait (a float is seconds from now).
        waited_for : str
            What the caller waits for, for the timeout message.

        Raises
        ------
        PumpTimeout
            No complete frame before the deadline (a truncated frame's bytes are in
            ``pending``).
        MalformedFrame
            The next bytes are malformed (a :class:`FrameError`); the frames after them can
            still be read.
        PumpFault
            The next frame is ``L KEY,...E``.
        PortError
            The port failed.
        """
        deadline = self._deadline(deadline)
        item = self._poll_item(deadline)
        if item is None:
            raise self._timeout(waited_for, deadline)
        return self._check(item)

    # ------------------------------------------------------------------ the protocol's phases

    def identify(self, timeout_s: Deadline | float = 5.0, *,
                 resend_interval_s: float | None = None) -> str:
        """Learn the pump's key without starting or moving it.

        Sends the protocol's probe (the stop request: harmless in every phase) and re-sends
        it every ``resend_interval_s`` until a key line comes back.  Malformed bytes before
        the key line are logged and skipped: the board may emit noise while it resets.

        A board that answers with anything else is live (the port was opened without a
        reset): a ``D`` frame means the probe has just stopped it; the frames of its active
        or calibrating phase mean the probe is still on its way (the calibrating firmware
        reads one byte per tick), and it is stopped with :func:`stop_pumps`, confirmed.  Then the
        probing goes on, with a new bound, until the key line comes.  :attr:`found_live`
        says what was found, and a warning is logged.

        Returns
        -------
        str
            The key.

        Raises
        ------
        HandshakeError
            No key line within ``timeout_s`` (after the stop of a live board: within
            ``timeout_s`` of its confirmation).
        StopUnconfirmed
            The board was live and did not confirm its stop.
        PumpFault
            It answered with its fault frame (it is in its fault state, driver disabled).
        """
        deadline = self._deadline(timeout_s)
        interval = resend_interval_s or self.protocol.resend_interval_s
        probe = self.protocol.probe_request()
        noise: list[FrameError] = []
        while not deadline.expired:
            self.send(probe)
            sent_s = self.clock.now()
            window = deadline.sooner(interval)
            while (item := self._poll_item(window)) is not None:
                if isinstance(item, FrameError):
                    log.warning("%s: malformed bytes before the key line: %s", self.port, item)
                    noise.append(item)
                    continue
                item = self._check(item)
                if isinstance(item, KeyReply):
                    self.key = item.key
                    self.phase = "identified"
                    return item.key
                self.key = getattr(item, "key", None) or self.key
                if isinstance(item, DisabledFrame):
                    # The probe stopped a running board: the step reply of the active
                    # phase follows.
                    self.found_live = self.found_live or "running"
                    self.stop_confirmation = item
                    self._consume_trailing_reply()
                else:
                    self.found_live = ("calibrating" if isinstance(
                        item, (CalibrationFrame, CalibrationDone)) else "active")
                    self.phase = self.found_live
                    self._pending.appendleft(item)
                    stop_pumps([self], sent_s={id(self): sent_s} if probe ==
                               self.protocol.stop_request() else None)
                    self.phase = "opened"
                log.warning("%s: pump %s was found live (%s phase: the port was opened "
                            "without a reset, or an earlier host left it running); stopped it, "
                            "confirmed by %r, before the handshake", self.port, self.key,
                            self.found_live, self.stop_confirmation)
                deadline = self._deadline(timeout_s)
                break
        msg = (f"no key line within {deadline.seconds:g} s (probe {probe!r} sent every "
               f"{interval:g} s)")
        if noise:
            msg += f"; only malformed bytes came, the first: {noise[0]}"
        raise self._error(HandshakeError, msg)

    def start(self, key: str | None = None, timeout_s: Deadline | float = 2.0, *,
              resend_interval_s: float | None = None) -> None:
        """Start the pump (it begins calibrating): send its key until it is echoed.

        Parameters
        ----------
        key : str, optional
            The pump's key; by default the one :meth:`identify` learnt.

        Raises
        ------
        HandshakeError
            ``key`` is not the key the pump answered with, or nothing came back in time.
        UnexpectedFrame, MalformedFrame, PumpFault
            Something other than its key line or its first calibration frame came back.
        """
        if key is None:
            if self.key is None:
                raise ValueError(f"{self.port}: start() needs a key: none given and none "
                                 "identified")
            key = self.key
        check_key(key)
        if self.key is not None and key != self.key:
            raise self._error(HandshakeError, f"asked to start pump {key}, but this port's "
                              f"pump answered with key {self.key}")
        deadline = self._deadline(timeout_s)
        interval = resend_interval_s or self.protocol.resend_interval_s
        request = self.protocol.start_request(key)
        # Late answers to the probes are not the echo: drop what is already here.
        while (stale := self._poll_item(self._deadline(0.0))) is not None:
            log.debug("%s: skipping %r before the start", self.port, stale)
        quiet = self.protocol.quiet_after_key_s + QUIET_MARGIN_S
        self.stop_confirmation = self.stop_error = None
        try:
            while not deadline.expired:
                # From the first key sent, the pump may be running: a failure from here on
                # leaves the transport "starting", which every stop path stops.
                self.phase = "starting"
                self.send(request)
                self._quiet_until = self.clock.now() + quiet  # until an echo says better
                window = deadline.sooner(interval)
                while (item := self._poll_item(window)) is not None:
                    item = self._check(item)
                    if isinstance(item, KeyReply) and item.key == key:
                        # Its echo (or a late echo of a probe: the start line is on its way
                        # either way, and wait_calibration skips the stale echo).  The
                        # firmware now discards one line for up to a second: send nothing
                        # meanwhile.
                        self.key, self.phase = key, "calibrating"
                        self.key_echo_s = self.clock.now()
                        self._quiet_until = self.key_echo_s + quiet
                        return
                    if isinstance(item, (CalibrationFrame, CalibrationDone)) and item.key == key:
                        self._pending.appendleft(item)  # it started: for wait_calibration
                        self.key, self.phase = key, "calibrating"
                        return
                    raise self._error(UnexpectedFrame, item, f"the key line {key!r}")
            raise self._error(HandshakeError, f"no echo of the start request {request!r} "
                              f"within {deadline.seconds:g} s")
        except BaseException:
            self.key = key  # the stop's D frame carries it
            raise

    def handshake(self, key: str, timeout_s: float = 5.0) -> None:
        """:meth:`identify`, check that the pump is ``key``, then :meth:`start` it."""
        found = self.identify(timeout_s)
        if found != check_key(key):
            raise self._error(HandshakeError, f"expected pump {key}, found {found}")
        self.start(key, timeout_s)

    def _check_key(self, frame, expected: str) -> None:
        if getattr(frame, "key", self.key) != self.key:
            raise self._error(UnexpectedFrame, frame, expected,
                              hint=f"it carries another pump's key than {self.key}")

    def wait_calibration(self, timeout_s: Deadline | float = 60.0, *,
                         frame_timeout_s: float = 0.5,
                         on_frame: Callable[[CalibrationFrame], None] | None = None
                         ) -> CalibrationDone:
        """Follow the calibration phase to its end (see :meth:`wait_calibrations`, of which
        this is the one-pump case).

        Returns
        -------
        CalibrationDone
            The done frame; the transport is then ``"active"``.
        """
        return self.wait_calibrations([self], timeout_s, frame_timeout_s=frame_timeout_s,
                                      on_frame=on_frame)[0]

    @staticmethod
    def wait_calibrations(transports, timeout_s: Deadline | float = 60.0, *,
                          frame_timeout_s: float = 0.5,
                          on_frame: Callable[[CalibrationFrame], None] | None = None,
                          on_progress: Callable[[float, float, dict], None] | None = None,
                          progress_s: float = 5.0, poll_s: float = 0.02) -> list:
        """Follow several pumps' calibrations at once, reading each in turn.

        The pumps calibrate at the same time; one whose frames are left unread while
        another is followed to its end fills its input buffer (a USB-serial bridge then drops
        bytes).

        Parameters
        ----------
        timeout_s : Deadline or float
            Bound on the whole calibration (at ~0.10 mm/s it can take minutes: see
            :meth:`~.config.FirmwareConfig.calibration_timeout_s`).
        frame_timeout_s : float
            Bound on the gap between two calibration frames (the firmware sends one every
            48 ms).  The first frame may come up to the key-echo quiet window
            (``protocol.quiet_after_key_s``, ~1 s: the firmware is discarding a line) plus
            this after the echo.
        on_frame : callable, optional
            Called with every :class:`CalibrationFrame`.
        on_progress : callable, optional
            ``on_progress(elapsed_s, bound_s, {key: latest CalibrationFrame or
            CalibrationDone or None})`` every ``progress_s`` (a progress line).
        poll_s : float
            How long each pump is waited on before the next is read [s].

        Returns
        -------
        list of CalibrationDone
            In the order of ``transports``; each transport is then ``"active"``.

        Notes
        -----
        Key lines with the pump's own key are skipped: they are late answers to handshake
        requests that were re-sent before the first one was answered.
        """
        transports = list(transports)
        for t in transports:
            if t.phase != "calibrating":
                raise RuntimeError(f"{t.port}: wait_calibration() needs the calibrating "
                                   f"phase, not {t.phase!r}")
        overall = transports[0]._deadline(timeout_s)
        gaps = {id(t): t._deadline(t.quiet_remaining() + frame_timeout_s) for t in transports}
        done: dict = {}
        latest: dict = {t.key: None for t in transports}
        next_progress = overall.elapsed() + progress_s
        while len(done) < len(transports):
            for t in transports:
                if id(t) in done:
                    continue
                item = t._poll_item(overall.sooner(min(poll_s, gaps[id(t)].remaining())))
                if item is None:
                    if overall.expired:
                        raise t._timeout("end of calibration (CalibrationDone frame)",
                                         overall)
                    if gaps[id(t)].expired:
                        raise t._timeout("calibration frame", gaps[id(t)])
                    continue
                gaps[id(t)] = t._deadline(frame_timeout_s)
                frame = t._calibration_item(item, on_frame)
                if isinstance(item, (CalibrationFrame, CalibrationDone)):
                    latest[t.key] = item
                if frame is not None:
                    done[id(t)] = frame
            if on_progress is not None and overall.elapsed() >= next_progress:
                next_progress += progress_s
                on_progress(overall.elapsed(), overall.seconds, dict(latest))
        return [done[id(t)] for t in transports]

    def _calibration_item(self, item, on_frame) -> CalibrationDone | None:
        """One item of the calibration phase: the done frame (the transport is then
        active), or None for a calibration frame or a late key line; raises otherwise."""
        frame = self._check(item)
        self._check_key(frame, "a calibration frame")
        if isinstance(frame, CalibrationFrame):
            if on_frame is not None:
                on_frame(frame)
            return None
        if isinstance(frame, CalibrationDone):
            self.phase = "active"
            return frame
        if isinstance(frame, KeyReply):
            log.debug("%s: skipping a late key line %r", self.port, frame)
            return None
        hint = ("the pump disabled its driver during calibration"
                if isinstance(frame, DisabledFrame) else "")
        raise self._error(UnexpectedFrame, frame, "a calibration frame", hint=hint)

    def exchange(self, steps: int, timeout_s: Deadline | float = 0.5) -> StepReply:
        """Send a step target and wait for the reply: one command, one reply
        (:meth:`send_step`, then :meth:`receive_step`).

        Parameters
        ----------
        steps : int
            As :meth:`send_step`.
        timeout_s : Deadline or float
            Bound on the wait for the reply (the newer firmware answers ~15 ms after its
            next tick, 15-63 ms, and a tick later when it misses one).

        Returns
        -------
        StepReply
            The firmware's step count, pressure and time.

        Raises
        ------
        RuntimeError, ValueError, PumpError
            As :meth:`send_step` and :meth:`receive_step`.
        """
        return self.receive_step(self.send_step(steps, timeout_s))

    def send_step(self, steps: int, timeout_s: Deadline | float = 0.5) -> StepRequest:
        """Send a step target; its reply is read by :meth:`receive_step`.

        Sending the targets of several pumps first and reading their replies after keeps
        the waits in parallel (the host loop does: the newer firmware answers on its own
        tick).

        Parameters
        ----------
        steps : int
            The target; outside the protocol's ``[min_steps, max_steps]`` it is refused
            (ValueError) and nothing is sent.
        timeout_s : Deadline or float
            Bound on the wait for the reply; a float is seconds from when the request was
            written.

        Returns
        -------
        StepRequest
            What was sent, and the deadline of its reply.

        Raises
        ------
        RuntimeError
            The pump is not in its active phase (nothing is sent).
        PumpTimeout, PortError
            As :meth:`send`.
        """
        if self.phase != "active":
            raise RuntimeError(f"{self.port}: a step request (send_step, exchange) needs the "
                               f"active phase, not {self.phase!r}")
        request = self.protocol.step_request(steps)
        self.send(request)
        return StepRequest(int(steps), request, self._deadline(timeout_s))

    def receive_step(self, sent: StepRequest) -> StepReply:
        """The reply to a step target sent with :meth:`send_step`, within its deadline.

        Parameters
        ----------
        sent : StepRequest

        Returns
        -------
        StepReply

        Raises
        ------
        PumpTimeout, MalformedFrame, PumpFault, PortError
            As :meth:`read_frame`.
        UnexpectedFrame
            A frame other than a step reply: e.g. its key line (the pump is back in its
            handshake state) or a ``D`` frame (driver disabled).
        """
        waited_for = f"step reply to {sent.request!r}"
        frame = self.read_frame(sent.deadline, waited_for=waited_for)
        if isinstance(frame, StepReply):
            return frame
        if isinstance(frame, KeyReply):
            hint = "the pump is in its handshake state: was it reset?"
        elif isinstance(frame, DisabledFrame):
            hint = "the pump disabled its driver"
        else:
            hint = ""
        raise self._error(UnexpectedFrame, frame, f"the step reply to {sent.request!r}",
                          hint=hint)

    @property
    def running(self) -> bool:
        """The pump may be running (started and not stopped since): it needs a stop."""
        return self.phase in _RUNNING

    def _consume_trailing_reply(self) -> None:
        """After a ``D`` frame of the active phase the legacy firmware sends a step reply at
        once: take it (and late key lines, answers to re-sent stop requests) off the
        stream, so that it is not read as the answer to the next request."""
        deadline = self._deadline(self.protocol.trailing_reply_s)
        try:
            while (item := self._poll_item(deadline)) is not None:
                if isinstance(item, StepReply):
                    log.debug("%s: consumed the step reply after the D frame: %r", self.port,
                              item)
                    return
                log.debug("%s: skipping %r after the D frame", self.port, item)
        except PumpError as exc:  # the stop is confirmed all the same
            log.warning("%s: after the D frame: %s", self.port, exc)

    def close(self, timeout_s: float | None = None, *, check: bool = True,
              stop: bool = True) -> Frame | None:
        """Stop the pump (confirmed, if it was running: :func:`stop_pumps`) and close the
        port.

        The port is closed in every case; idempotent.  Closing it does not stop the legacy
        firmware: only a confirmed stop does.

        Parameters
        ----------
        timeout_s : float, optional
            Bound on the stop (``protocol.stop_timeout_s``).
        check : bool
            Raise :class:`~.errors.StopUnconfirmed` if the pump did not confirm its stop;
            with False it is logged (and kept in :attr:`stop_error`), for shutdown paths
            that must go on.
        stop : bool
            False: only close the port (after a :func:`stop_pumps` of one's own, which
            already tried its whole bound: a pump it could not stop is not tried again).

        Returns
        -------
        DisabledFrame, LimitFrame or None
            The stop's confirmation; None if the pump was never started, or did not confirm.
        """
        if self._serial is None:
            return self.stop_confirmation
        try:
            if stop and self.running:
                stop_pumps([self], timeout_s=timeout_s)
            elif check and self.stop_error is not None:
                raise self.stop_error
        except StopUnconfirmed:
            if check:
                raise
        finally:
            try:
                self._serial.close()
            except (serial.SerialException, OSError) as exc:  # closing a vanished port
                log.debug("%s: error closing the port: %s", self.port, exc)
            self._serial = None
            self.phase = "closed"
        return self.stop_confirmation


def stop_pumps(transports, *, timeout_s: float | None = None,
               sent_s: Mapping[int, float] | None = None, poll_s: float = 0.02) -> dict:
    """Stop every running pump, each confirmed by its ``D`` frame.

    The stop request goes to every pump before any confirmation is awaited (one silent pump
    must not delay another's stop), and is re-sent to each every ``protocol.stop_resend_s``
    until that pump's ``D`` frame (or ``L`` frame: a fault state has disabled the driver)
    arrives, at most ``protocol.stop_timeout_s``.  Within the quiet window after a pump's key
    echo nothing is sent to it (the firmware would swallow it); its first request goes out
    when the window ends.  Other frames are skipped meanwhile; the step reply that follows a
    ``D`` of the active phase is consumed.  Each transport is then ``"identified"`` (its
    board in its handshake state), its port still open.

    Parameters
    ----------
    transports : iterable of SerialTransport
        Pumps that are not running are left alone, and so are those whose stop already
        failed (their ``stop_error`` stands) or whose port is closed.
    timeout_s : float, optional
        Bound on each pump's stop [s] (``protocol.stop_timeout_s``), from the end of its
        quiet window.
    sent_s : mapping, optional
        ``id(transport)`` -> when a stop request was last sent to it (e.g. as a probe).
    poll_s : float
        How long each pump is read before the next [s].

    Returns
    -------
    dict
        ``"KEY on PORT"`` -> the confirmation frame, for every pump given.

    Raises
    ------
    StopUnconfirmed
        Some pump did not confirm (the first such; each unconfirmed transport has its own in
        ``stop_error``, and each is logged at CRITICAL).  The others were stopped all the
        same.
    """
    transports = list(transports)
    # A pump that already failed its whole bound keeps its StopUnconfirmed (it is not tried
    # again, and its port may be gone); a new start clears it.
    todo = [t for t in transports if t.running and t.stop_error is None
            and t._serial is not None]
    last = {id(t): (sent_s or {}).get(id(t), -math.inf) for t in todo}
    count = {id(t): 0 if last[id(t)] == -math.inf else 1 for t in todo}
    was_active = {id(t): t.phase == "active" for t in todo}
    # The bound starts when the pump can hear the request (after its quiet window).
    bounds = {id(t): t._deadline(t.quiet_remaining() + (t.protocol.stop_timeout_s
                                                        if timeout_s is None
                                                        else float(timeout_s)))
              for t in todo}
    failed: dict = {}  # id -> reason the stop cannot be confirmed
    pending = list(todo)

    def confirmed(t, frame) -> None:
        t.stop_confirmation, t.stop_error = frame, None
        if was_active[id(t)] and isinstance(frame, DisabledFrame):
            t._consume_trailing_reply()
        t.phase = "identified"
        pending.remove(t)

    while pending:
        for t in list(pending):  # every pump is told before any is waited for
            now = t.clock.now()
            if (t._serial is not None and now >= t._quiet_until
                    and now - last[id(t)] >= t.protocol.stop_resend_s
                    and not bounds[id(t)].expired):
                try:
                    t.send(t.protocol.stop_request())
                    last[id(t)] = now
                    count[id(t)] += 1
                except PumpError as exc:
                    failed[id(t)] = exc.detail
                    pending.remove(t)
        for t in list(pending):
            bound = bounds[id(t)]
            try:
                wait = bound.sooner(min(poll_s, t.quiet_remaining() or poll_s))
                item = t._poll_item(wait)
            except PumpError as exc:
                failed[id(t)] = exc.detail
                pending.remove(t)
                continue
            while item is not None:
                if (isinstance(item, (DisabledFrame, LimitFrame))
                        and (t.key is None or item.key == t.key)):
                    confirmed(t, item)
                    break
                t._note_past_discard(item)  # then it can hear SClosed
                if isinstance(item, CalibrationDone):  # it went active meanwhile: its D
                    was_active[id(t)] = True            # will be followed by a step reply
                log.debug("%s: skipping %r while stopping", t.port, item)
                item = t._pending.popleft() if t._pending else None
            if t in pending and bound.expired:
                failed[id(t)] = ""
                pending.remove(t)
    first = None
    for t in todo:
        if id(t) in failed:
            t.stop_error = StopUnconfirmed(port=t.port, key=t.key,
                                           waited_s=bounds[id(t)].seconds,
                                           sent=count[id(t)], reason=failed[id(t)])
            log.critical("%s", t.stop_error)
            first = first or t.stop_error
    if first is not None:
        raise first
    return {f"{t.key} on {t.port}": t.stop_confirmation for t in transports}
