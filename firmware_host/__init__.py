"""The rig: the host loop that runs the generated controller on the syringe pumps (one per
actuator of the rig's model file, each found by its actuator's name; the paper's pair: two),
the pumps' serial protocol, position sources, and (in subpackages) the emulators and the
analysis.

The host runtime, at the top of this package:

- :mod:`.loop` -- :class:`~.loop.HostLoop`, the fixed-rate cycle (clock, transports, position
  source and controller are parameters) and its :class:`~.loop.CycleRecord`; :mod:`.rig` --
  :class:`~.rig.Rig`, discovery and calibration; :mod:`.shutdown` -- every pump stopped,
  confirmed, on every way out (faults, Ctrl-C, SIGTERM);
- :mod:`.protocol`, :mod:`.transport`, :mod:`.discovery`, :mod:`.errors` -- the legacy
  firmware's frames (pure functions on bytes), the pyserial transport with bounded waits,
  port discovery by key;
- :mod:`.controllers` (the controller contract and the energy-shaping controller on the
  generated C), :mod:`.sweep` (the calibration sweep), :mod:`.openloop` (the open-loop table
  and its controller);
- :mod:`.position`, :mod:`.natnet_source`, :mod:`.udp_position` -- OptiTrack over NatNet and
  the emulator's position stream;
- :mod:`.config` (the rig's TOML), :mod:`.filters`, :mod:`.steps` (whole-step targets),
  :mod:`.schedule` (setpoint schedules), :mod:`.safety` (pressure and limit checks),
  :mod:`.runlog` (the crash-safe log, its writer and its one reader), :mod:`.clock`.

Subpackages (not imported here):

- :mod:`.emulator` -- the firmware state machine (``firmware``), one per actuator on
  pseudo-terminals in real time (``pty_rig``) or in simulated time behind ``bpsim://`` URLs
  (``world``), the physics of eq. (7) (``physics``), the emulated plant (``plant``) and rigs
  (``rigs``); POSIX;
- :mod:`.analysis` -- segment statistics, Fig. 4, the open-loop table builder, the
  experiments of Section IV-B and their summaries and figures.

The command line for all of it is :mod:`bellowpair.cli`.
"""

from .errors import (FrameError, HandshakeError, MalformedFrame, PortError, PumpError,
                     PumpFault, PumpTimeout, UnexpectedFrame)
from .protocol import (CalibrationDone, CalibrationFrame, DisabledFrame, FrameParser,
                       KeyReply, LegacyAsciiProtocol, LimitFrame, PumpProtocol, StepReply,
                       parse_frame)
from .discovery import discover
from .transport import Deadline, SerialTransport

__all__ = ["FrameError", "HandshakeError", "MalformedFrame", "PortError", "PumpError",
           "PumpFault", "PumpTimeout", "UnexpectedFrame", "CalibrationDone",
           "CalibrationFrame", "DisabledFrame", "FrameParser", "KeyReply",
           "LegacyAsciiProtocol", "LimitFrame", "PumpProtocol", "StepReply", "parse_frame",
           "Deadline", "SerialTransport", "discover"]
