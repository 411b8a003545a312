"""The rig: the host loop that runs the generated controller on two syringe pumps, the pumps'
serial protocol, position sources, and emulators to test all of it without hardware.

- :mod:`.loop` -- :class:`~.loop.HostLoop`, the fixed-rate cycle (clock, transports, position
  source and controller are parameters); :mod:`.rig` -- :class:`~.rig.Rig`, discovery and
  calibration, every pump stopped on exit;
- :mod:`.protocol`, :mod:`.transport`, :mod:`.errors` -- the legacy firmware's frames (pure
  functions on bytes), the pyserial transport with bounded waits, port discovery by key;
- :mod:`.controllers`, :mod:`.openloop` -- the energy-shaping controller (generated C) and the
  open-loop lookup table with its calibration sweep;
- :mod:`.position`, :mod:`.natnet_source`, :mod:`.udp_position` -- OptiTrack over NatNet and
  the emulator's position stream;
- :mod:`.config`, :mod:`.filters`, :mod:`.steps`, :mod:`.schedule`, :mod:`.runlog`,
  :mod:`.report` -- the rig's TOML, filters, whole-step targets, setpoint schedules, the
  crash-safe log and its statistics and plots;
- emulators (POSIX; not imported here): :mod:`.legacy_emulator` (one firmware),
  :mod:`.rig_emulator` (two on pseudo-terminals with :mod:`.physics`, real time),
  :mod:`.sim_world` (the same in simulated time), :mod:`.emulated` (the emulated rig's plant);
- :mod:`.commands` -- ``bellowpair rig``, ``emulate``, ``rig-demo``.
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
