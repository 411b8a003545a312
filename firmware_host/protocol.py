"""The legacy syringe-pump serial protocol, as pure functions on bytes (no I/O).

The firmware of the paper's rig (one Arduino per syringe pump) speaks a small ASCII protocol
at 115200 baud, 8N1.  This module turns its byte stream into frames and host commands into
bytes; :mod:`~bellowpair.firmware_host.transport` moves the bytes.

Frames from the firmware (``E`` ends every frame except the key line; no newline):

=========================  ==============================================================
``KEY\\n``                 :class:`KeyReply` -- the firmware's answer to any non-empty line
                           in its handshake state
``RRRRKEY,PPPP,TTTTE``     :class:`CalibrationFrame` -- remaining stable time [ms] (> 0)
``SSSSKEY,PPPP,TTTTE``     :class:`CalibrationDone` -- calibration over; ``SSSS`` is the step
                           count, which the firmware has just set to 0
``SSSS,PPPP,TTTTE``        :class:`StepReply` -- the reply to ``S<target>\\n``
``D KEY,PPPP,TTTTE``       :class:`DisabledFrame` -- driver disabled (reply to ``SClosed``)
``L KEY,PPPP,TTTTE``       :class:`LimitFrame` -- fault state (limit switch, over-pressure)
=========================  ==============================================================

``KEY`` is three ASCII letters, ``PPPP`` the absolute pressure in tenths of a mbar
(``pressure_dmbar``), ``TTTT`` the firmware's ``millis()`` (``millis_ms``).  Numbers may have
any width (``%04d`` in the earlier firmware, ``%06d`` in the newer one) and step counts a sign.

The pressure field is a signed 16-bit integer: it wraps at 3276.8 mbar (measured on the
running firmware).  A negative field is therefore never a low pressure but an over-range one
(at least 3276.8 mbar absolute: :attr:`~_Sample.wrapped`), and 6553.6-9830.3 mbar alias into
plausible-looking readings (a history check, the caller's).  The parser's bounds are the
field's, ``[MIN_PRESSURE_FIELD, MAX_PRESSURE_DMBAR] = [-32768, 32767]``, not the sensor's
range (it reads up to 14 bar, which the field cannot carry).

``RRRRKEY...`` and ``SSSSKEY...`` have the same syntax.  They are told apart by value: the
firmware zeroes its step count before it sends the done frame, and a calibration frame is only
sent while stable time remains, so a leading 0 means :class:`CalibrationDone` and a leading
positive number :class:`CalibrationFrame`.  A negative leading number is malformed.

Raw firmware units live only in the frames' fields, named with their unit; the properties
give SI values: ``pressure_abs_pa`` (absolute, Pa = dmbar x 10) and ``time_s``.  Note that
the rest of bellowpair uses pressures *relative to the atmosphere*: the host subtracts each
sensor's value at the start position, which is not the parser's business.

Errors: :class:`FrameParser` resynchronises after malformed bytes and reports them as
:class:`~bellowpair.firmware_host.errors.FrameError` -- it never skips them silently and never
substitutes previous values (the original host did).  :meth:`FrameParser.feed` raises the
error; :meth:`FrameParser.feed_items` returns it in stream order instead.

The :class:`PumpProtocol` seam: a transport (and later the host loop) talks to a pump only
through a :class:`PumpProtocol` -- the requests it encodes and the parser it makes -- and
through the frame classes above, which are the message model shared by every protocol.
:class:`LegacyAsciiProtocol` is the legacy firmware; a binary, CRC-framed protocol for a
firmware of our own implements the same methods and decodes its packets into the same frame
classes, and the loop does not change.
"""

from __future__ import annotations

import abc
import operator
from collections import deque
from dataclasses import dataclass
from typing import ClassVar, Protocol as _TypingProtocol, Union, runtime_checkable

from bellowpair.model.validate import integer, real

from .errors import FrameError

__all__ = [
    "KeyReply", "CalibrationFrame", "CalibrationDone", "StepReply", "DisabledFrame",
    "LimitFrame", "Frame", "FrameError", "FrameParser", "parse_frame", "encode_frame",
    "encode_key", "encode_step_target", "encode_close", "check_key", "StreamParser",
    "PumpProtocol", "LegacyAsciiProtocol",
    "BAUDRATE", "FIRMWARE_MIN_STEPS", "MAX_FRAME_LEN", "MAX_PRESSURE_DMBAR",
    "MIN_PRESSURE_FIELD", "PRESSURE_WRAP_DMBAR", "wrap_pressure_field", "MAX_MILLIS_MS",
    "MAX_NUMBER_DIGITS", "CLOSE_COMMAND",
]

BAUDRATE = 115200
#: The firmware clamps every step target to ``[FIRMWARE_MIN_STEPS, maxSteps]``.
FIRMWARE_MIN_STEPS = 10
#: The longest well-formed frame is about 34 bytes; anything longer without a terminator is
#: garbage.
MAX_FRAME_LEN = 64
#: The pressure field is pressure x 10 in a signed 16-bit integer: 3276.7 mbar is the highest
#: pressure a frame can show, a larger field is not the firmware's.
MAX_PRESSURE_DMBAR = 2**15 - 1
#: The lowest field: a negative one is a wrapped over-range reading (>= 3276.8 mbar).
MIN_PRESSURE_FIELD = -2**15
#: One turn of the 16-bit field [0.1 mbar].
PRESSURE_WRAP_DMBAR = 2**16
#: ``millis()`` is a 32-bit unsigned long on the Arduino.
MAX_MILLIS_MS = 2**32 - 1
#: Enough for every 32-bit value the firmware prints; a longer run of digits is garbage.
MAX_NUMBER_DIGITS = 10
#: The host's shutdown line.
CLOSE_COMMAND = b"SClosed\n"

def wrap_pressure_field(pressure_dmbar: int) -> int:
    """What the firmware prints for a sensor reading of ``pressure_dmbar`` [0.1 mbar absolute,
    >= 0]: its signed 16-bit wrap (3300.0 mbar -> -32536, 7000.0 mbar -> 4464)."""
    return (int(pressure_dmbar) - MIN_PRESSURE_FIELD) % PRESSURE_WRAP_DMBAR + MIN_PRESSURE_FIELD


_DIGITS = frozenset(b"0123456789")
#: The bytes inside a frame's numeric fields: a frame cut by malformed bytes goes on with
#: these up to its ``E`` (:class:`FrameParser`'s resynchronisation).
_FIELD_BYTES = _DIGITS | frozenset(b",-")
_LETTERS = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz")
_SIGNS = frozenset(b"+-")
_KEY_LEN = 3


def check_key(key: str) -> str:
    """Return ``key`` if it is a valid pump key (three ASCII letters), else raise ValueError.

    Letters only: the calibration frames write the key right after a number (``0012LHS``),
    so a digit in a key would make them ambiguous.
    """
    if (not isinstance(key, str) or len(key) != _KEY_LEN
            or not all(ch.isascii() and ch.isalpha() for ch in key)):
        raise ValueError(f"pump key {key!r} is not three ASCII letters")
    return key


# ---------------------------------------------------------------------------------- frames

class _Sample:
    """SI views of the pressure and time fields shared by the data frames."""

    pressure_dmbar: int
    millis_ms: int

    @property
    def wrapped(self) -> bool:
        """The pressure field is negative: the 16-bit field wrapped, the true pressure is at
        least 3276.8 mbar absolute (an over-pressure, never a low reading)."""
        return self.pressure_dmbar < 0

    @property
    def pressure_abs_pa(self) -> float:
        """Absolute pressure [Pa] (field x 10); for a :attr:`wrapped` field, the least
        pressure consistent with it (field + 65536, x 10: >= 327680 Pa), so that every limit
        below the field's range sees it as above."""
        field = self.pressure_dmbar
        if field < 0:
            field += PRESSURE_WRAP_DMBAR
        return field * 10.0

    @property
    def time_s(self) -> float:
        """The firmware's ``millis()`` [s]."""
        return self.millis_ms / 1000.0

    def _check_sample(self) -> None:
        if hasattr(self, "key"):
            check_key(self.key)
        if (isinstance(self.pressure_dmbar, bool)
                or not MIN_PRESSURE_FIELD <= self.pressure_dmbar <= MAX_PRESSURE_DMBAR):
            raise ValueError(f"pressure_dmbar = {self.pressure_dmbar!r} is outside the signed "
                             f"16-bit field [{MIN_PRESSURE_FIELD}, {MAX_PRESSURE_DMBAR}]")
        if not 0 <= self.millis_ms <= MAX_MILLIS_MS:
            raise ValueError(f"millis_ms = {self.millis_ms!r} is outside [0, {MAX_MILLIS_MS}]")


@dataclass(frozen=True)
class KeyReply:
    """``KEY\\n``: the firmware's identity, its answer to any non-empty line while in the
    handshake state."""

    key: str

    def __post_init__(self):
        check_key(self.key)


@dataclass(frozen=True)
class CalibrationFrame(_Sample):
    """``RRRRKEY,PPPP,TTTTE``: calibrating; ``remaining_ms`` of stable time still needed."""

    remaining_ms: int
    key: str
    pressure_dmbar: int
    millis_ms: int

    def __post_init__(self):
        self._check_sample()
        if self.remaining_ms <= 0:
            raise ValueError(f"remaining_ms = {self.remaining_ms!r}: a calibration frame has "
                             "stable time left (> 0); a leading 0 is the done frame")

    @property
    def remaining_s(self) -> float:
        """Remaining stable time [s]."""
        return self.remaining_ms / 1000.0


@dataclass(frozen=True)
class CalibrationDone(_Sample):
    """``SSSSKEY,PPPP,TTTTE``: calibration over, the active phase begins; ``steps`` is the
    step count, which the firmware sets to 0 first."""

    steps: int
    key: str
    pressure_dmbar: int
    millis_ms: int

    def __post_init__(self):
        self._check_sample()
        if self.steps != 0:
            raise ValueError(f"steps = {self.steps!r}: the firmware zeroes its step count "
                             "before it sends the done frame")


@dataclass(frozen=True)
class StepReply(_Sample):
    """``SSSS,PPPP,TTTTE``: the reply to ``S<target>\\n``: current step count, pressure,
    time."""

    steps: int
    pressure_dmbar: int
    millis_ms: int

    def __post_init__(self):
        self._check_sample()


@dataclass(frozen=True)
class DisabledFrame(_Sample):
    """``D KEY,PPPP,TTTTE``: the driver is disabled (the reply to ``SClosed``); the firmware
    is back in its handshake state."""

    key: str
    pressure_dmbar: int
    millis_ms: int

    def __post_init__(self):
        self._check_sample()


@dataclass(frozen=True)
class LimitFrame(_Sample):
    """``L KEY,PPPP,TTTTE``: the fault state (earlier firmware): a limit switch or
    over-pressure disabled the driver; every line is answered with this frame from then on."""

    key: str
    pressure_dmbar: int
    millis_ms: int

    def __post_init__(self):
        self._check_sample()


Frame = Union[KeyReply, CalibrationFrame, CalibrationDone, StepReply, DisabledFrame, LimitFrame]


# ---------------------------------------------------------------------------------- encoders

def encode_frame(frame: Frame, *, step_width: int = 4) -> bytes:
    """The firmware's bytes for ``frame`` (what the emulator sends).

    Parameters
    ----------
    frame : Frame
        Any frame type.
    step_width : int
        Zero-padded width of step counts: 4 (``%04d``, earlier firmware) or 6 (``%06d``,
        newer).  The remaining time is always ``%04d``; pressure and time are unpadded.
    """
    if isinstance(frame, KeyReply):
        return f"{frame.key}\n".encode("ascii")
    tail = f"{frame.pressure_dmbar:d},{frame.millis_ms:d}E"
    if isinstance(frame, CalibrationFrame):
        text = f"{frame.remaining_ms:04d}{frame.key},{tail}"
    elif isinstance(frame, CalibrationDone):
        text = f"{frame.steps:0{step_width}d}{frame.key},{tail}"
    elif isinstance(frame, StepReply):
        text = f"{frame.steps:0{step_width}d},{tail}"
    elif isinstance(frame, DisabledFrame):
        text = f"D {frame.key},{tail}"
    elif isinstance(frame, LimitFrame):
        text = f"L {frame.key},{tail}"
    else:
        raise TypeError(f"not a frame: {frame!r}")
    return text.encode("ascii")


def encode_key(key: str) -> bytes:
    """``KEY\\n``: the handshake line that starts the pump whose key it is."""
    return f"{check_key(key)}\n".encode("ascii")


def encode_step_target(steps: int, *, max_steps: int,
                       min_steps: int = FIRMWARE_MIN_STEPS) -> bytes:
    """``S<steps>\\n`` with ``%04d`` formatting, as the original host sent it.

    A target outside ``[min_steps, max_steps]`` is refused instead of sent: the firmware would
    clamp it silently, and then its step count would stop following the host's target.

    Raises
    ------
    TypeError
        ``steps`` is not an integer (a float must be rounded by the caller, who owns the
        fractional remainder).
    ValueError
        ``steps`` is outside the range.
    """
    if isinstance(steps, bool):
        raise TypeError(f"step target {steps!r} is not an integer")
    try:
        steps = operator.index(steps)
    except TypeError:
        raise TypeError(f"step target {steps!r} is not an integer") from None
    if not min_steps <= steps <= max_steps:
        raise ValueError(f"step target {steps} is outside [{min_steps}, {max_steps}] steps "
                         "(the firmware would clamp it)")
    return b"S%04d\n" % steps


def encode_close() -> bytes:
    """``SClosed\\n``: disable the driver; the firmware answers ``D KEY,PPPP,TTTTE``."""
    return CLOSE_COMMAND


# ---------------------------------------------------------------------------------- parser

class _Incomplete(Exception):
    """The bytes so far are a prefix of a frame: wait for more."""


class _Malformed(Exception):
    """The candidate frame is malformed; the error covers the bytes up to ``end``, where
    parsing resumes."""

    def __init__(self, end: int, reason: str):
        self.end = end
        self.reason = reason


def _show(byte: int) -> str:
    return repr(bytes([byte]))


class _Cursor:
    """Walks one candidate frame; raises _Incomplete at the end of the data and _Malformed at
    the first byte that cannot continue a frame (or past the length limit)."""

    __slots__ = ("buf", "start", "i", "limit")

    def __init__(self, buf: bytearray, start: int, max_len: int):
        self.buf = buf
        self.start = start
        self.i = start
        self.limit = start + max_len

    def peek(self, ahead: int = 0) -> int:
        j = self.i + ahead
        if j >= self.limit:
            raise _Malformed(self.limit, f"frame longer than {self.limit - self.start} bytes "
                                         "without a terminator")
        if j >= len(self.buf):
            raise _Incomplete
        return self.buf[j]

    def fail(self, reason: str):
        # A failure at the first byte covers that byte; later ones cover the bytes before
        # the failing byte, which may itself start the next frame (resynchronisation).
        raise _Malformed(self.i if self.i > self.start else self.start + 1, reason)

    def expect(self, byte: bytes, what: str) -> None:
        c = self.peek()
        if c != byte[0]:
            self.fail(f"expected {byte!r} {what}, got {_show(c)}")
        self.i += 1

    def end_field(self, field: str, sep: bytes) -> None:
        """Consume the separator ``sep`` that ends a number field."""
        c = self.peek()
        if c == sep[0]:
            self.i += 1
            return
        if sep == b"E" and c == ord(","):
            self.fail(f"too many fields: expected b'E' after the {field} field, got b','")
        if sep == b"," and c == ord("E"):
            self.fail(f"too few fields: expected b',' after the {field} field, got b'E'")
        self.fail(f"expected a digit or {sep!r} in the {field} field, got {_show(c)}")

    def key(self, where: str) -> str:
        begin = self.i
        for _ in range(_KEY_LEN):
            c = self.peek()
            if c not in _LETTERS:
                self.fail(f"expected a letter of the three-letter key {where}, got {_show(c)}")
            self.i += 1
        return self.buf[begin:self.i].decode("ascii")

    def number(self, field: str, *, signed: bool) -> int:
        begin = self.i
        c = self.peek()
        if signed and c in _SIGNS:
            self.i += 1
            c = self.peek()
        elif c == ord("-"):
            self.fail(f"negative {field} (a '-' in the {field} field)")
        if c not in _DIGITS:
            self.fail(f"expected a digit in the {field} field, got {_show(c)}")
        first = self.i
        while True:
            c = self.peek()
            if c not in _DIGITS:
                break
            if self.i - first >= MAX_NUMBER_DIGITS:
                self.fail(f"{field} field longer than {MAX_NUMBER_DIGITS} digits")
            self.i += 1
        return int(self.buf[begin:self.i])


def _scan(buf: bytearray, start: int, max_len: int, max_pressure_dmbar: int):
    """Parse the frame beginning at ``buf[start]``: return ``(frame, end)``, or raise
    _Incomplete or _Malformed."""
    cur = _Cursor(buf, start, max_len)
    c = cur.peek()
    if c in b"DL" and cur.peek(1) == ord(" "):
        cur.i += 2
        key = cur.key(f"after {chr(c)!r}")
        kind = DisabledFrame if c == ord("D") else LimitFrame
        lead = 0
    elif c in _LETTERS:
        key = cur.key("of the key line")
        if cur.peek() == ord("\r"):  # tolerate a CRLF key line (Arduino println)
            cur.i += 1
        cur.expect(b"\n", "ending the key line")
        return KeyReply(key), cur.i
    elif c in _DIGITS or c in _SIGNS:
        lead = cur.number("step count", signed=True)
        c = cur.peek()
        if c == ord(","):
            kind, key = StepReply, None
        elif c in _LETTERS:
            key = cur.key("after the leading number")
            kind = CalibrationFrame if lead > 0 else CalibrationDone
        else:
            cur.fail(f"expected a digit, b',' or a key after the leading number, got "
                     f"{_show(c)}")
    else:
        cur.fail(f"byte {_show(c)} cannot start a frame")
    if kind is StepReply:
        cur.end_field("step count", b",")
    else:
        cur.expect(b",", "after the key")
    pressure = cur.number("pressure", signed=True)  # 16-bit: a wrapped reading is negative
    cur.end_field("pressure", b",")
    millis = cur.number("millis", signed=False)
    cur.end_field("millis", b"E")
    end = cur.i
    # Well-formed; now plausible?  The whole frame is the offending bytes.
    if not MIN_PRESSURE_FIELD <= pressure <= max_pressure_dmbar:
        raise _Malformed(end, f"implausible pressure field {pressure}: outside the signed "
                              f"16-bit field [{MIN_PRESSURE_FIELD}, {max_pressure_dmbar}]")
    if millis > MAX_MILLIS_MS:
        raise _Malformed(end, f"implausible millis {millis} ms: above the 32-bit millis() "
                              f"maximum {MAX_MILLIS_MS}")
    if kind is StepReply:
        return StepReply(lead, pressure, millis), end
    if kind is CalibrationFrame:
        return CalibrationFrame(lead, key, pressure, millis), end
    if kind is CalibrationDone:
        if lead < 0:
            raise _Malformed(end, f"negative number {lead} before the key (neither a "
                                  "remaining time nor the zeroed step count)")
        return CalibrationDone(0, key, pressure, millis), end
    return kind(key, pressure, millis), end


class FrameParser:
    """Split the firmware's byte stream into frames.

    Bytes go in with :meth:`feed` (or :meth:`feed_items`); complete frames come out in stream
    order.  A partial frame at the end of the data is kept for the next call.

    Malformed bytes become a :class:`FrameError` carrying them, the reason and their offset in
    the stream; adjacent malformed bytes in one call are reported as one error.  The parser
    then resynchronises: it resumes at the first byte that could not belong to the malformed
    frame, since that byte may start the next frame.  One exception keeps the rest of a frame
    that was cut from being read as a frame of its own: when the malformed bytes end inside
    the numeric fields (a digit, a ``,`` or a ``-``), the field bytes that follow them belong
    to the error too, and so does the ``E`` right after those (it ends the malformed frame:
    an ``E`` after a field never starts a frame).  So a reply cut short and run into the next
    one is one error, and the frame after it (a ``D``, say) is read intact.
    A frame longer than ``max_frame_len`` without a terminator is malformed.  Frames are
    never invented and previous values are never reused: a malformed frame yields an error,
    never a frame.

    Parameters
    ----------
    max_frame_len : int
        Longest candidate frame [bytes].
    max_pressure_dmbar : int
        Largest plausible pressure field [0.1 mbar], at most the field's
        :data:`MAX_PRESSURE_DMBAR`; a frame above it, or below :data:`MIN_PRESSURE_FIELD`, is
        malformed.  (A negative field is well-formed: a wrapped over-range reading.)

    Notes
    -----
    Checks that need history (``millis`` going backwards, a step count that stops following
    its target, a pressure beyond the rig's limit) belong to the caller.
    """

    def __init__(self, *, max_frame_len: int = MAX_FRAME_LEN,
                 max_pressure_dmbar: int = MAX_PRESSURE_DMBAR):
        if max_frame_len < 2:
            raise ValueError(f"max_frame_len = {max_frame_len!r} must be >= 2 bytes")
        if not 0 <= max_pressure_dmbar <= MAX_PRESSURE_DMBAR:
            raise ValueError(f"max_pressure_dmbar = {max_pressure_dmbar!r} must be in [0, "
                             f"{MAX_PRESSURE_DMBAR}] (the 16-bit pressure field)")
        self.max_frame_len = int(max_frame_len)
        self.max_pressure_dmbar = int(max_pressure_dmbar)
        self._buf = bytearray()
        self._base = 0  # stream offset of self._buf[0]
        self._skip_digits = False  # inside the rest of the fields of a frame cut by an error
        self._ready: deque = deque()  # parsed items not yet handed out

    @property
    def pending(self) -> bytes:
        """Bytes received but not yet part of a complete frame or error."""
        return bytes(self._buf)

    @property
    def offset(self) -> int:
        """Number of bytes fed so far."""
        return self._base + len(self._buf)

    def feed(self, data: bytes = b"") -> list[Frame]:
        """Add ``data``; return the frames completed, in order.

        Raises
        ------
        FrameError
            At the first malformed bytes.  Its ``frames`` attribute holds the frames that
            came before them in this call; whatever follows them stays queued, and the next
            call (``feed(b"")`` will do) returns it.
        """
        self._drain(data)
        out: list[Frame] = []
        while self._ready:
            item = self._ready.popleft()
            if isinstance(item, FrameError):
                item.frames = tuple(out)
                raise item
            out.append(item)
        return out

    def feed_items(self, data: bytes = b"") -> list[Frame | FrameError]:
        """Add ``data``; return frames and :class:`FrameError` instances in stream order.

        Never raises for any input bytes.
        """
        self._drain(data)
        out = list(self._ready)
        self._ready.clear()
        return out

    def _drain(self, data: bytes) -> None:
        buf = self._buf
        buf += data
        pos = 0
        err_start = err_end = -1
        err_reason = ""

        def add_error(start: int, end: int, reason: str) -> None:
            nonlocal err_start, err_end, err_reason
            if err_end == start:  # contiguous with the previous malformed bytes: one error
                err_end = end
            else:
                flush_error()
                err_start, err_end, err_reason = start, end, reason

        def flush_error() -> None:
            nonlocal err_start, err_end
            if err_end > err_start >= 0:
                self._ready.append(FrameError(err_reason, bytes(buf[err_start:err_end]),
                                              self._base + err_start))
            err_start = err_end = -1

        while pos < len(buf):
            if self._skip_digits:
                # The rest of the fields cut by the error, and the 'E' that ends their frame
                # (an 'E' right after a field never starts a frame).
                j = pos
                while j < len(buf) and buf[j] in _FIELD_BYTES:
                    j += 1
                if j < len(buf):
                    self._skip_digits = False
                    if buf[j] == ord("E"):
                        j += 1
                if j > pos:
                    add_error(pos, j, "the rest of a frame cut by malformed bytes")
                pos = j
                if self._skip_digits:
                    break  # the number may go on in the next data
            try:
                frame, end = _scan(buf, pos, self.max_frame_len, self.max_pressure_dmbar)
            except _Incomplete:
                break
            except _Malformed as bad:
                add_error(pos, bad.end, bad.reason)
                self._skip_digits = buf[bad.end - 1] in _FIELD_BYTES
                pos = bad.end
                continue
            flush_error()
            self._ready.append(frame)
            pos = end
        flush_error()
        del buf[:pos]
        self._base += pos


def parse_frame(data: bytes, *, max_pressure_dmbar: int = MAX_PRESSURE_DMBAR) -> Frame:
    """Parse exactly one complete frame.

    Raises
    ------
    FrameError
        ``data`` is malformed, implausible, incomplete, or more than one frame; ``offset`` is
        relative to ``data``.
    """
    parser = FrameParser(max_frame_len=max(len(data) + 1, MAX_FRAME_LEN),
                         max_pressure_dmbar=max_pressure_dmbar)
    frames = parser.feed(bytes(data))
    if parser.pending:
        raise FrameError("incomplete frame", parser.pending, len(data) - len(parser.pending))
    if len(frames) != 1:
        raise FrameError(f"{len(frames)} frames where one was expected", bytes(data), 0)
    return frames[0]


# ---------------------------------------------------------------------------------- the seam

@runtime_checkable
class StreamParser(_TypingProtocol):
    """What a transport needs from a protocol's parser (:class:`FrameParser` is one)."""

    def feed_items(self, data: bytes = b"") -> list: ...

    @property
    def pending(self) -> bytes: ...


class PumpProtocol(abc.ABC):
    """The seam between a transport or host loop and one firmware's wire format.

    A transport asks its protocol for the bytes of every request and for a parser of the
    replies; it interprets replies by their frame class (:class:`KeyReply`,
    :class:`CalibrationFrame`, :class:`CalibrationDone`, :class:`StepReply`,
    :class:`DisabledFrame`, :class:`LimitFrame`), which is the message model shared by all
    protocols.  A new protocol subclasses this, encodes its own packets and decodes them into
    those classes (their raw fields are in the legacy units; the SI properties are what a
    loop uses).  Nothing above the transport changes.

    Attributes
    ----------
    name : str
        Short name, for logs.
    baudrate : int
        Serial speed [bit/s] (8N1).
    reset_wait_s : float
        How long the board needs after the port is opened (DTR resets it) before it listens.
    resend_interval_s : float
        How often an unanswered handshake request is sent again.
    quiet_after_key_s : float
        Nothing is sent to a pump for this long after its key echo (the legacy firmware
        reads and discards one line for up to 1 s then).
    stop_timeout_s, stop_resend_s : float
        A stop request is re-sent every ``stop_resend_s`` until the pump confirms it, at
        most ``stop_timeout_s``.
    trailing_reply_s : float
        How long, after a stop confirmed in the active phase, the step reply that follows
        the legacy firmware's ``D`` frame is waited for (and consumed).
    min_steps, max_steps : int
        The step targets the host may send; others are refused before they are sent.
    """

    name: ClassVar[str]
    baudrate: int = BAUDRATE
    reset_wait_s: float = 2.0
    resend_interval_s: float = 0.5
    quiet_after_key_s: float = 1.0
    stop_timeout_s: float = 5.0
    stop_resend_s: float = 0.5
    trailing_reply_s: float = 0.25
    min_steps: int
    max_steps: int

    @abc.abstractmethod
    def new_parser(self) -> StreamParser:
        """A fresh parser for one port's reply stream."""

    @abc.abstractmethod
    def probe_request(self) -> bytes:
        """A request that any pump in its handshake state answers with its key, and that
        starts or moves nothing in any state (a board found live must not be moved by the
        probe)."""

    @abc.abstractmethod
    def start_request(self, key: str) -> bytes:
        """The request that starts the pump whose key is ``key`` (it then calibrates)."""

    @abc.abstractmethod
    def step_request(self, steps: int) -> bytes:
        """A step target; raise ValueError outside ``[min_steps, max_steps]``."""

    @abc.abstractmethod
    def stop_request(self) -> bytes:
        """The request that disables the driver (answered by a :class:`DisabledFrame`)."""


class LegacyAsciiProtocol(PumpProtocol):
    """The paper rig's firmware protocol (earlier and newer versions alike).

    Parameters
    ----------
    max_steps : int
        Largest step target the host sends: the firmware's ``maxSteps`` (from the actuator's
        full volume) or less.  A per-rig setting, so there is no default.
    min_steps : int
        Smallest step target the host sends, at least the firmware's floor of 10.
    max_pressure_dmbar, max_frame_len
        Parser limits (see :class:`FrameParser`).
    reset_wait_s, resend_interval_s : float, optional
        Override the handshake timing (2 s and 0.5 s, as the original host).
    quiet_after_key_s, stop_timeout_s, stop_resend_s, trailing_reply_s : float, optional
        Override the stop and quiet timing (see :class:`PumpProtocol`; a rig's
        ``[firmware]`` section sets them).

    Notes
    -----
    The probe is ``SClosed\\n``, the stop request itself.  In its handshake state the
    firmware answers any non-empty line with its key (and ``SClosed`` is never a key); a
    board that is already live (a port opened without a reset) reads any line in its active
    phase as a step request -- ``?\\n`` would send its plunger to step 10 -- but
    ``SClosed`` stops it (``D`` frame) in every phase.  Only ``KEY\\n`` starts a pump.
    """

    name = "legacy-ascii"

    def __init__(self, max_steps: int, *, min_steps: int = FIRMWARE_MIN_STEPS,
                 max_pressure_dmbar: int = MAX_PRESSURE_DMBAR, max_frame_len: int = MAX_FRAME_LEN,
                 reset_wait_s: float | None = None, resend_interval_s: float | None = None,
                 quiet_after_key_s: float | None = None, stop_timeout_s: float | None = None,
                 stop_resend_s: float | None = None, trailing_reply_s: float | None = None):
        min_steps = integer("min_steps", min_steps)
        max_steps = integer("max_steps", max_steps)
        if min_steps < FIRMWARE_MIN_STEPS:
            raise ValueError(f"min_steps = {min_steps} is below the firmware's floor of "
                             f"{FIRMWARE_MIN_STEPS} steps (it would clamp such targets)")
        if max_steps < min_steps:
            raise ValueError(f"max_steps = {max_steps} is below min_steps = {min_steps}")
        if max_steps > 10**MAX_NUMBER_DIGITS - 1:
            raise ValueError(f"max_steps = {max_steps} has more than {MAX_NUMBER_DIGITS} digits")
        self.min_steps = min_steps
        self.max_steps = max_steps
        self.max_pressure_dmbar = integer(
            "max_pressure_dmbar", max_pressure_dmbar, lambda p: 0 <= p <= MAX_PRESSURE_DMBAR,
            f"in [0, {MAX_PRESSURE_DMBAR}] dmbar")
        self.max_frame_len = integer("max_frame_len", max_frame_len, lambda n: n >= 2,
                                     ">= 2 bytes")
        if reset_wait_s is not None:
            self.reset_wait_s = _seconds("reset_wait_s", reset_wait_s)
        if resend_interval_s is not None:
            self.resend_interval_s = _seconds("resend_interval_s", resend_interval_s,
                                              positive=True)
        for name, value, positive in (("quiet_after_key_s", quiet_after_key_s, False),
                                      ("stop_timeout_s", stop_timeout_s, True),
                                      ("stop_resend_s", stop_resend_s, True),
                                      ("trailing_reply_s", trailing_reply_s, False)):
            if value is not None:
                setattr(self, name, _seconds(name, value, positive=positive))

    def __repr__(self) -> str:
        return (f"LegacyAsciiProtocol(max_steps={self.max_steps}, min_steps={self.min_steps}, "
                f"max_pressure_dmbar={self.max_pressure_dmbar})")

    def new_parser(self) -> FrameParser:
        return FrameParser(max_frame_len=self.max_frame_len,
                           max_pressure_dmbar=self.max_pressure_dmbar)

    def probe_request(self) -> bytes:
        return encode_close()

    def start_request(self, key: str) -> bytes:
        return encode_key(key)

    def step_request(self, steps: int) -> bytes:
        return encode_step_target(steps, min_steps=self.min_steps, max_steps=self.max_steps)

    def stop_request(self) -> bytes:
        return encode_close()


def _seconds(name: str, value, positive: bool = False) -> float:
    if positive:
        return real(name, value, lambda v: v > 0, "> 0 s")
    return real(name, value, lambda v: v >= 0, ">= 0 s")
