"""The rig emulator: one legacy firmware emulator per actuator of the model (two for the
paper's pair), on real pseudo-terminals, driven by the physics of eq. (7) in real time.

Each pump is a :class:`~bellowpair.firmware_host.emulator.firmware.LegacyFirmwareEmulator`
(the protocol byte for byte, the step spreading and step-rate limit), its key the name of
its actuator in the model file.  A physics thread reads every plunger's position every
``period_s`` (:meth:`plunger_steps`, so the motion
between the firmware's wake-ups is seen as the smooth flow it is), turns their velocities into
flows ``U_j = S v_j`` and advances
:class:`~bellowpair.firmware_host.emulator.physics.RigPhysics`; the sensors' readings (absolute
pressure in tenths of a mbar, quantised, with noise) go back to the firmware emulators, which
put them into their frames.  The payload position is
:meth:`position_m` (the position channel).

That coupling is :class:`PlungerCoupling`, which the in-process emulator
(:mod:`~bellowpair.firmware_host.emulator.world`) drives in simulated time: one implementation.

A plunger moves the fluid whenever it moves physically, in every phase: the newer firmware's
calibration motion (41.7 steps/s until the pressure is in its 830-840 mbar stop band, as
measured) is seen by the physics, and so is a limit switch's 2 mm back-off.  The coupling
reads each firmware's physical plunger position (:meth:`plunger_steps`), not its printed
step count: the count's reset to 0 at the end of calibration (or at a board reset) is a
change of origin, not a motion, and the count's catch-up after a limit switch (pulses sent
with the driver off) moves nothing.  The earlier firmware calibrates in place (its set point
is the emulated pressure at rest).

If the physics leaves the validity envelope (a stroke end, over-pressure beyond the model),
the physics stops and :attr:`fault` says why; the pumps go on answering, with the last
readings, as a rig whose payload has hit its stop.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping

import numpy as np

from bellowpair.firmware_host.protocol import check_key
from bellowpair.model import EnvelopeError
from bellowpair.model.validate import real
from .firmware import LegacyFirmwareEmulator, resolve_variant
from .physics import RigPhysics

__all__ = ["PlungerCoupling", "RigEmulator", "firmware_seed", "check_pump_keys"]


_NUMBERS = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}


def check_pump_keys(keys, n: int) -> tuple:
    """``keys`` as a tuple: one distinct pump key per actuator of a physics of ``n``
    actuators, in actuator order, or a ValueError."""
    keys = tuple(keys)
    word = _NUMBERS.get(n, str(n))
    if len(keys) != n:
        raise ValueError(f"keys = {keys!r}: expected {word} pump key{'s' if n > 1 else ''}, "
                         f"one per actuator (1 .. {n}) of the physics")
    for key in keys:
        check_key(key)
    if len(set(keys)) != len(keys):
        raise ValueError(f"keys = {keys!r}: the {word} pumps need distinct keys")
    return keys


def firmware_seed(seed: int, j: int) -> int:
    """The firmware seed (slips) of actuator ``j``'s pump on a rig seeded ``seed``: distinct
    per pump, the same for the same rig seed."""
    return int(np.random.SeedSequence([int(seed), int(j)]).generate_state(1)[0])


class PlungerCoupling:
    """The plungers -> the fluid -> the sensors: how a rig emulator couples its firmwares (one
    per actuator) to :class:`~bellowpair.firmware_host.emulator.physics.RigPhysics`.

    Each :meth:`update` reads every plunger's physical position, turns their displacement
    since the previous update into a constant velocity over that interval (``steps /
    steps_per_m / dt``, whatever the firmware's phase: calibration motion moves fluid too),
    advances the physics by the interval with ``U_j = S v_j``, and returns the sensors'
    readings for the firmwares' frames.

    Parameters
    ----------
    physics : RigPhysics
    pumps : mapping
        ``{1: pump, ..., N: pump}`` (the physics' actuators, in order): objects with
        ``plunger_steps(now) -> float``, the plunger's physical position [steps] on a fixed
        axis (continuous across the step count's resets).
    steps_per_m : float
        Plunger steps per metre [1/m].
    noise_std_mbar, position_noise_m : float
        Standard deviations of the sensors' Gaussian noise [mbar] and [m].
    rng : numpy.random.Generator
        The noise source (seeded by the caller: same seed, same noise).

    Attributes
    ----------
    fault : str or None
        Why the physics stopped (it left the validity envelope), once it has.
    lock : threading.Lock
        Held while the physics state changes (for readers on other threads).
    """

    def __init__(self, physics: RigPhysics, pumps: Mapping, *, steps_per_m: float,
                 noise_std_mbar: float = 0.0, position_noise_m: float = 0.0,
                 rng: np.random.Generator | None = None):
        if not isinstance(physics, RigPhysics):
            raise TypeError(f"physics must be a RigPhysics, got {physics!r}")
        sides = list(range(1, physics.n_actuators + 1))
        if sorted(pumps) != sides:
            wanted = (", ".join(map(str, sides[:-1])) + " and " + str(sides[-1])
                      if len(sides) > 1 else "1")
            raise ValueError(f"pumps must be given for actuators {wanted}, got "
                             f"{sorted(pumps)} (one per actuator of the physics)")
        real("steps_per_m", steps_per_m, lambda v: v > 0, "> 0 steps/m")
        real("noise_std_mbar", noise_std_mbar, lambda v: v >= 0, ">= 0 mbar")
        real("position_noise_m", position_noise_m, lambda v: v >= 0, ">= 0 m")
        self.physics = physics
        self.pumps = {j: pumps[j] for j in sides}
        self.steps_per_m = float(steps_per_m)
        self.noise_std_mbar = float(noise_std_mbar)
        self.position_noise_m = float(position_noise_m)
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.lock = threading.Lock()
        self.fault: str | None = None
        self._last: float | None = None
        self._origin = {j: 0.0 for j in sides}

    def start(self, now: float) -> None:
        """Take the plungers' positions at ``now`` [s] as the origin of the first interval."""
        self._last = now
        for j, pump in self.pumps.items():
            self._origin[j] = pump.plunger_steps(now)

    def update(self, now: float) -> dict | None:
        """Advance the physics over ``[previous update, now]`` [s].

        Returns
        -------
        dict or None
            ``{j: pressure_dmbar}``, the sensors' readings (absolute, 0.1 mbar, quantised,
            noisy); None when nothing was computed (no time passed, or the physics has
            stopped: the firmwares keep their last readings).
        """
        if self._last is None:
            raise RuntimeError("PlungerCoupling.update() before start()")
        dt, self._last = now - self._last, now
        velocity = {}
        for j, pump in self.pumps.items():
            steps = pump.plunger_steps(now)
            velocity[j] = (steps - self._origin[j]) / self.steps_per_m / dt if dt > 0 else 0.0
            self._origin[j] = steps
        if self.fault is not None or dt <= 0:
            return None
        with self.lock:
            try:
                self.physics.advance(dt, *(velocity[j] for j in self.pumps))
            except EnvelopeError as exc:
                self.fault = f"physics stopped at t = {self.physics.t_s:.4f} s: {exc}"
                return None
            return {j: self.physics.pressure_abs_dmbar(j, self.rng, self.noise_std_mbar)
                    for j in self.pumps}

    def position_m(self) -> float:
        """The tracker's reading of the payload position [m] (with its noise)."""
        with self.lock:
            return self.physics.position_m(self.rng, self.position_noise_m)

    def snapshot(self) -> dict:
        """The physics state (SI): ``t_s`` (physics time), ``x`` [m], ``p`` [kg m/s],
        ``P1 .. PN`` [Pa relative] and ``fault``."""
        with self.lock:
            x, p, *P = self.physics.state
            snap = {"t_s": self.physics.t_s, "x": x, "p": p}
            snap.update({f"P{j}": v for j, v in enumerate(P, 1)})
            snap["fault"] = self.fault
            return snap


class RigEmulator:
    """The pumps (one per actuator of the physics' model) on ptys plus the physics, in one
    object.

    Parameters
    ----------
    physics : RigPhysics
        The plant (its parameters may differ from the controller's: model mismatch).  The
        default, water at rest at the atmosphere, suits the earlier firmware only: the newer
        one's calibration (2 steps a tick into its 10 mbar band) needs a plant that starts
        in the band (:func:`~.plant.make_physics`, :data:`~.plant.CALIBRATED_ABS_PA`).
    keys : tuple of str
        Handshake keys of the pumps on actuators 1 .. N, in order (the model's actuator
        names); one per actuator of ``physics``.
    steps_per_m : float
        Plunger steps per metre (newer firmware: 400 steps/mm).
    period_s : float
        Physics update period in real time, s.
    noise_std_mbar, position_noise_m : float
        Sensor noise (Gaussian), mbar and m.
    seed : int
        Noise seed, and (derived per pump) the firmwares' slip seed.
    **emulator_options
        Passed to every :class:`LegacyFirmwareEmulator` (variant, max_steps, boot_s, ...; not
        ``seed``).  The initial reading defaults to each sensor's reading at the physics'
        initial state; the earlier firmware's set point too (the newer one calibrates by
        moving its plunger, which the physics sees).
    """

    def __init__(self, physics: RigPhysics | None = None, keys=("LHS", "RHS"), *,
                 steps_per_m: float = 400e3, period_s: float = 1e-3,
                 noise_std_mbar: float = 0.0, position_noise_m: float = 0.0, seed: int = 0,
                 **emulator_options):
        self.physics = physics if physics is not None else RigPhysics()
        real("RigEmulator.period_s", period_s, lambda v: v > 0, "> 0 s")
        self.period_s = float(period_s)
        keys = check_pump_keys(keys, self.physics.n_actuators)
        self.keys = keys
        self.pumps = {}
        for j, key in enumerate(keys, 1):
            rest = self.physics.pressure_abs_dmbar(j)
            options = dict(emulator_options)
            if resolve_variant(options.get("variant", "newer")).calibration_band_dmbar is None:
                options.setdefault("set_point_dmbar", rest)
            options.setdefault("pressure_dmbar", rest)
            options["seed"] = firmware_seed(seed, j)
            self.pumps[j] = LegacyFirmwareEmulator(key, **options)
        self._coupling = PlungerCoupling(self.physics, self.pumps, steps_per_m=steps_per_m,
                                         noise_std_mbar=noise_std_mbar,
                                         position_noise_m=position_noise_m,
                                         rng=np.random.default_rng(seed))
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name="rig-physics", daemon=True)

    @property
    def steps_per_m(self) -> float:
        return self._coupling.steps_per_m

    @property
    def noise_std_mbar(self) -> float:
        return self._coupling.noise_std_mbar

    @property
    def position_noise_m(self) -> float:
        return self._coupling.position_noise_m

    @property
    def fault(self) -> str | None:
        """Why the physics stopped, once it has (the pumps go on answering)."""
        return self._coupling.fault

    @property
    def ports(self) -> dict:
        """``{key: pty path}`` of the pumps, in actuator order."""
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

    def set_load(self, load) -> None:
        """Change the external force now (a :class:`~.physics.Load`), e.g. hang a mass."""
        with self._coupling.lock:
            self.physics.load = load

    def position_m(self) -> tuple:
        """``(t_s, x_m)``: monotonic time of the reading and the tracker's position."""
        return time.monotonic(), self._coupling.position_m()

    def snapshot(self) -> dict:
        """The physics state now (SI), for tests and logs."""
        return self._coupling.snapshot()

    def timing(self) -> dict:
        """``{key: [record, ...]}``: each pump's reads and writes on its pty
        (:attr:`LegacyFirmwareEmulator.timing`), oldest first.  Call it once the emulator
        has stopped: while it runs its threads append to them."""
        return {emu.key: list(emu.timing) for emu in self.pumps.values()}

    def _run(self) -> None:
        coupling = self._coupling
        next_t = time.monotonic() + self.period_s
        coupling.start(time.monotonic())
        while not self._stopping:
            time.sleep(max(0.0, next_t - time.monotonic()))
            now = time.monotonic()
            next_t = max(next_t + self.period_s, now)  # keep the rate, never race to catch up
            readings = coupling.update(now)
            if readings is not None:
                for j, emu in self.pumps.items():
                    emu.pressure_dmbar = readings[j]
