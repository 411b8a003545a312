"""Host-side code for the live rig: the pumps' serial protocol and its transport.

- :mod:`.protocol` -- the legacy firmware's frames, parser and encoders (pure, no I/O), and
  the :class:`~.protocol.PumpProtocol` seam a second protocol plugs into;
- :mod:`.transport` -- :class:`~.transport.SerialTransport` (pyserial, bounded waits) and
  :func:`~.transport.discover` (which port holds which pump);
- :mod:`.errors` -- :class:`~.errors.FrameError` and the :class:`~.errors.PumpError` family;
- :mod:`.legacy_emulator` -- one legacy firmware on a pseudo-terminal, for tests (POSIX
  only, so not imported here).

The host loop and the physical rig emulator are not built yet.
"""

from .errors import (FrameError, HandshakeError, MalformedFrame, PortError, PumpError,
                     PumpFault, PumpTimeout, UnexpectedFrame)
from .protocol import (CalibrationDone, CalibrationFrame, DisabledFrame, FrameParser,
                       KeyReply, LegacyAsciiProtocol, LimitFrame, PumpProtocol, StepReply,
                       parse_frame)
from .transport import Deadline, SerialTransport, discover

__all__ = ["FrameError", "HandshakeError", "MalformedFrame", "PortError", "PumpError",
           "PumpFault", "PumpTimeout", "UnexpectedFrame", "CalibrationDone",
           "CalibrationFrame", "DisabledFrame", "FrameParser", "KeyReply",
           "LegacyAsciiProtocol", "LimitFrame", "PumpProtocol", "StepReply", "parse_frame",
           "Deadline", "SerialTransport", "discover"]
