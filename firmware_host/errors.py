"""The errors of the pump link: each says what happened, on which port, to which pump.

Two families:

- :class:`FrameError` (a ``ValueError``) -- bytes that are not a frame of the protocol.  The
  parser raises it; it knows bytes and offsets, not ports.
- :class:`PumpError` -- something went wrong talking to one pump.  It carries the ``port``
  and the pump ``key`` (``None`` until the handshake has learnt it), so that a host can stop
  every pump and then say what happened where.  Its subclasses also derive from the matching
  built-in (``TimeoutError``, ``RuntimeError``, ``OSError``) so that generic handlers work.

:class:`MalformedFrame` is both: a :class:`FrameError` seen on a port.
"""

from __future__ import annotations

__all__ = ["FrameError", "PumpError", "PumpTimeout", "PumpFault", "HandshakeError",
           "PortError", "UnexpectedFrame", "MalformedFrame", "StopUnconfirmed",
           "PressureFault", "EXIT_STOP_UNCONFIRMED"]

#: The exit status of a command that could not confirm a pump's stop (0 done, 1 fault,
#: 2 bad input, 130 interrupted).
EXIT_STOP_UNCONFIRMED = 3


class FrameError(ValueError):
    """Bytes on the serial line that are not a well-formed, plausible frame.

    Parameters
    ----------
    reason : str
        What is wrong, e.g. ``"expected a digit in the pressure field, got b'x'"``.
    data : bytes
        The offending bytes (the whole malformed frame, or the run of garbage).
    offset : int
        Offset of ``data[0]`` in the byte stream the parser has been fed since it was
        created (for :func:`~bellowpair.firmware_host.protocol.parse_frame`, in its argument).

    Attributes
    ----------
    reason, data, offset
        As given.
    frames : tuple
        Set by :meth:`FrameParser.feed <bellowpair.firmware_host.protocol.FrameParser.feed>`
        when it raises: the well-formed frames that came *before* the malformed bytes in the
        same call, so that raising loses nothing.
    """

    def __init__(self, reason: str, data: bytes, offset: int):
        self.reason = reason
        self.data = bytes(data)
        self.offset = int(offset)
        self.frames: tuple = ()
        super().__init__(f"malformed frame at byte {self.offset}: {reason} "
                         f"(bytes {self.data!r})")


def _where(port: str | None, key: str | None) -> str:
    if port is None and key is None:
        return "pump"
    if key is None:
        return f"pump on {port}"
    if port is None:
        return f"pump {key}"
    return f"pump {key} on {port}"


class PumpError(Exception):
    """A failure talking to one pump.

    Parameters
    ----------
    message : str
        What happened; the port and key are prefixed to it.
    port : str, optional
        The serial port (device path or URL).
    key : str, optional
        The pump's three-letter key, if known.
    """

    def __init__(self, message: str, *, port: str | None = None, key: str | None = None):
        self.port = port
        self.key = key
        self.detail = message
        super().__init__(f"{_where(port, key)}: {message}")


class PumpTimeout(PumpError, TimeoutError):
    """A reply did not come within its bound.

    Attributes
    ----------
    waited_for : str
        What was awaited, e.g. ``"the step reply to b'S0100\\n'"``.
    timeout_s : float
        The bound [s].
    elapsed_s : float
        How long was actually waited [s].
    pending : bytes
        Bytes received but not (yet) a complete frame: a truncated frame shows up here.
    """

    def __init__(self, waited_for: str, timeout_s: float, elapsed_s: float, *,
                 port: str | None = None, key: str | None = None, pending: bytes = b""):
        self.waited_for = waited_for
        self.timeout_s = float(timeout_s)
        self.elapsed_s = float(elapsed_s)
        self.pending = bytes(pending)
        msg = (f"no {waited_for} within {self.timeout_s:g} s "
               f"(waited {self.elapsed_s:.3f} s)")
        if self.pending:
            msg += f"; {len(self.pending)} bytes of an incomplete frame pending: {self.pending!r}"
        super().__init__(msg, port=port, key=key)


class PumpFault(PumpError, RuntimeError):
    """The firmware reports its fault state (``L KEY,PPPP,TTTTE``): a limit switch or
    over-pressure disabled the driver and backed the plunger off.

    Attributes
    ----------
    frame : LimitFrame
        The frame received.
    """

    def __init__(self, frame, *, port: str | None = None, key: str | None = None):
        self.frame = frame
        super().__init__(
            f"fault frame {frame!r}: the firmware disabled its driver after a limit switch or "
            f"over-pressure (pressure {frame.pressure_abs_pa / 100:.1f} mbar absolute at "
            f"millis {frame.millis_ms})", port=port, key=key)


class HandshakeError(PumpError):
    """Discovery or handshake failed: no key line, a wrong or duplicate key, a missing pump.

    Attributes
    ----------
    outcomes : dict
        For :func:`~bellowpair.firmware_host.discovery.discover`: port -> what happened there.
    """

    def __init__(self, message: str, *, port: str | None = None, key: str | None = None,
                 outcomes: dict | None = None):
        self.outcomes = dict(outcomes or {})
        super().__init__(message, port=port, key=key)


class PortError(PumpError, OSError):
    """The serial port failed: it could not be opened, or it vanished (closed, unplugged).

    The serial library's exception is chained as ``__cause__``.
    """


class UnexpectedFrame(PumpError):
    """A well-formed frame that the protocol does not allow at this point, e.g. a ``D`` frame
    (driver disabled) in answer to a step command, or a frame carrying another pump's key.

    Attributes
    ----------
    frame
        The frame received.
    expected : str
        What was expected instead.
    """

    def __init__(self, frame, expected: str, *, hint: str = "", port: str | None = None,
                 key: str | None = None):
        self.frame = frame
        self.expected = expected
        msg = f"expected {expected}, got {frame!r}"
        if hint:
            msg += f" ({hint})"
        super().__init__(msg, port=port, key=key)


class MalformedFrame(FrameError, PumpError):
    """A :class:`FrameError` on a pump's port: catch it as either."""

    def __init__(self, error: FrameError, *, port: str | None = None, key: str | None = None):
        FrameError.__init__(self, error.reason, error.data, error.offset)
        self.frames = error.frames
        self.port = port
        self.key = key
        self.detail = str(error)
        # Exception.__str__ shows args[0]: put the port and key in front of the frame message.
        self.args = (f"{_where(port, key)}: {error}",)


class StopUnconfirmed(PumpError, RuntimeError):
    """A pump did not confirm its stop: no ``D`` frame came in answer to ``SClosed`` within
    the bound, so its driver may still be enabled (closing the port does not stop the
    firmware).  Commands exit with :data:`EXIT_STOP_UNCONFIRMED`.

    Attributes
    ----------
    waited_s : float
        How long the stop was tried [s].
    sent : int
        How many ``SClosed`` were sent.
    reason : str
        Why it failed, if known (e.g. the port vanished).
    """

    def __init__(self, *, port: str | None, key: str | None, waited_s: float, sent: int,
                 reason: str = ""):
        self.waited_s = float(waited_s)
        self.sent = int(sent)
        self.reason = reason
        msg = (f"STOP NOT CONFIRMED: no D frame within {self.waited_s:.3g} s ({self.sent} "
               f"SClosed sent{'; ' + reason if reason else ''}): its driver may still be "
               "enabled -- cut its power")
        super().__init__(msg, port=port, key=key)


class PressureFault(PumpError, RuntimeError):
    """A pressure reading that the host must not run on: a wrapped (negative) 16-bit field,
    a reading above the configured limit, or a jump faster than any plausible pressure
    change (an aliased reading).

    Attributes
    ----------
    kind : {"over_pressure", "pressure_jump"}
    frame
        The frame with the reading.
    """

    def __init__(self, kind: str, message: str, frame, *, port: str | None = None,
                 key: str | None = None):
        self.kind = kind
        self.frame = frame
        super().__init__(message, port=port, key=key)
