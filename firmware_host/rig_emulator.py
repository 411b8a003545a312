"""The rig emulator: two legacy firmware emulators on real pseudo-terminals, driven by the
physics of eq. (7) in real time.

Each pump is a :class:`~bellowpair.firmware_host.legacy_emulator.LegacyFirmwareEmulator`
(the protocol byte for byte, the step spreading and step-rate limit).  A physics thread
reads both plungers' positions every ``period_s`` (:meth:`plunger_steps`, so the motion
between the firmware's wake-ups is seen as the smooth flow it is), turns their velocities into
flows ``U_j = S v_j`` and advances :class:`~bellowpair.firmware_host.physics.RigPhysics`; the
sensors' readings (absolute pressure in tenths of a mbar, quantised, with noise) go back to
the firmware emulators, which put them into their frames.  The payload position is
:meth:`position_m` (the position channel).

A plunger moves the fluid only while its firmware is active: the firmware's calibration
phase does not move the plunger in this emulator (its set point is the emulated pressure at
rest, so calibration completes after its stable time).  The step count's reset to 0 at the
end of calibration is a change of origin, not a motion.

If the physics leaves the validity envelope (a stroke end, over-pressure beyond the model),
the physics stops and :attr:`fault` says why; the pumps go on answering, with the last
readings, as a rig whose payload has hit its stop.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from ..model import EnvelopeError
from .legacy_emulator import LegacyFirmwareEmulator
from .physics import RigPhysics

__all__ = ["RigEmulator"]


class RigEmulator:
    """Two pumps on ptys plus the physics, in one object.

    Parameters
    ----------
    physics : RigPhysics
        The plant (its parameters may differ from the controller's: model mismatch).
    keys : tuple of str
        Handshake keys of the pumps on actuator 1 and actuator 2.
    steps_per_m : float
        Plunger steps per metre (newer firmware: 400 steps/mm).
    period_s : float
        Physics update period in real time, s.
    noise_std_mbar, position_noise_m : float
        Sensor noise (Gaussian), mbar and m.
    seed : int
        Noise seed.
    **emulator_options
        Passed to both :class:`LegacyFirmwareEmulator` (variant, max_steps, boot_s, ...).
    """

    def __init__(self, physics: RigPhysics | None = None, keys=("LHS", "RHS"), *,
                 steps_per_m: float = 400e3, period_s: float = 1e-3,
                 noise_std_mbar: float = 0.0, position_noise_m: float = 0.0, seed: int = 0,
                 **emulator_options):
        self.physics = physics if physics is not None else RigPhysics()
        self.steps_per_m = float(steps_per_m)
        self.period_s = float(period_s)
        self.noise_std_mbar = float(noise_std_mbar)
        self.position_noise_m = float(position_noise_m)
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self.pumps = {}
        for j, key in zip((1, 2), keys):
            rest = self.physics.pressure_abs_dmbar(j)
            options = dict(emulator_options)
            options.setdefault("set_point_dmbar", rest)
            options.setdefault("pressure_dmbar", rest)
            self.pumps[j] = LegacyFirmwareEmulator(key, **options)
        self.fault: str | None = None
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="rig-physics", daemon=True)

    @property
    def ports(self) -> dict:
        """``{key: pty path}`` of the two pumps."""
        return {emu.key: emu.port for emu in self.pumps.values()}

    def start(self) -> "RigEmulator":
        for emu in self.pumps.values():
            emu.start()
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stopping = True
        self._thread.join(timeout_s)
        for emu in self.pumps.values():
            emu.stop(timeout_s)

    def __enter__(self) -> "RigEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def is_alive(self) -> bool:
        return self._thread.is_alive() or any(e.is_alive() for e in self.pumps.values())

    def position_m(self) -> tuple:
        """``(t_s, x_m)``: monotonic time of the reading and the tracker's position."""
        with self._lock:
            return time.monotonic(), self.physics.position_m(self._rng, self.position_noise_m)

    def snapshot(self) -> dict:
        """The physics state now (SI), for tests and logs."""
        with self._lock:
            x, p, P1, P2 = self.physics.state
            return {"t_s": self.physics.t_s, "x": x, "p": p, "P1": P1, "P2": P2,
                    "fault": self.fault}

    def _run(self) -> None:
        last = time.monotonic()
        origin = {j: emu.plunger_steps(last) for j, emu in self.pumps.items()}
        was_active = {j: False for j in self.pumps}
        next_t = last + self.period_s
        while not self._stopping:
            time.sleep(max(0.0, next_t - time.monotonic()))
            now = time.monotonic()
            next_t = max(next_t + self.period_s, now)  # keep the rate, never race to catch up
            dt = now - last
            last = now
            velocity = {}
            for j, emu in self.pumps.items():
                steps = emu.plunger_steps(now)
                active = emu.state == "active"
                if active and was_active[j]:
                    velocity[j] = (steps - origin[j]) / self.steps_per_m / dt
                else:  # calibration, handshake or the count's reset: no fluid moves
                    velocity[j] = 0.0
                origin[j], was_active[j] = steps, active
            if self.fault is not None or dt <= 0:
                continue
            with self._lock:
                try:
                    self.physics.advance(dt, velocity[1], velocity[2])
                except EnvelopeError as exc:
                    self.fault = f"physics stopped at t = {self.physics.t_s:.4f} s: {exc}"
                    continue
                readings = {j: self.physics.pressure_abs_dmbar(j, self._rng,
                                                               self.noise_std_mbar)
                            for j in self.pumps}
            for j, emu in self.pumps.items():
                emu.pressure_dmbar = readings[j]
