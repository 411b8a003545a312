"""Emulators of the rig, to test the host without hardware (POSIX).

- :mod:`.firmware` -- the legacy SyringeControl firmware's state machine, as measured
  (``../shared/reference/legacy-syringe-protocol.md``): handshake, calibration, active phase,
  faults and quirks, for both firmware variants;
- :mod:`.physics` -- the plant of eq. (7) of the rig's model (N plungers) on its compiled
  extension, with loads and slips;
- :mod:`.pty_rig` -- one firmware per actuator of the model (two for the paper's pair), each
  keyed by its actuator's name, on real pseudo-terminals, driven by the physics in real
  time, and the payload position as a UDP stream (``bellowpair emulate``, ``rig-demo``);
- :mod:`.world` -- the same rig in simulated time behind ``bpsim://`` pyserial URLs, in
  process (the experiments run faster than real time on it);
- :mod:`.plant` -- the emulated rig's plant: the configuration's model with a mismatch, the
  load switched on at the start of control, and the factories of both emulators;
- :mod:`.rigs` -- :class:`~.rigs.EmulatedRig`, a rig factory with the hardware
  :class:`~bellowpair.firmware_host.rig.Rig`'s interface on either emulator (calibration,
  the experiments).
"""
