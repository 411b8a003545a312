"""The rig in one process and in simulated time: minutes of rig time in seconds.

:class:`InProcessRig` is the pty rig emulator (:class:`~.pty_rig.RigEmulator`) with the
pseudo-terminals and real time replaced, and nothing else: the same firmware state machine
(:class:`~.firmware.LegacyFirmware`), the same plunger -> fluid -> sensor coupling
(:class:`~.pty_rig.PlungerCoupling`) and physics (:class:`~.physics.RigPhysics`), and on
the host side the same :class:`~bellowpair.firmware_host.transport.SerialTransport`, parser
and protocol, and the same host loop, given :attr:`InProcessRig.clock` instead of a
:class:`~bellowpair.firmware_host.clock.MonotonicClock`::

    rig = make_in_process_rig(load_config(EMULATED_CONFIG))  # (emulator/plant.py)
    pumps = discover(rig.ports.values(), ["LHS", "RHS"], LegacyAsciiProtocol(2526),
                     clock=rig.clock)
    for pump in pumps.values():
        pump.wait_calibration(60.0)  # the 1 s discard, the motion, 4 s stable: at once
    position = CallablePosition(rig.position_m, rig.clock.now)

How time passes.  Nothing happens on its own: simulated time advances only when the host
waits, i.e. in :meth:`SimClock.sleep_until` and in a port's blocking :meth:`SimSerial.read`
(which advances the rig until its bytes have arrived or its timeout has passed).  The rig
then runs every event up to that time in order: scheduled actions (:meth:`InProcessRig.at`),
bytes arriving at a firmware, the firmwares' events (boot ends, the end of the post-handshake
discard, the 20.83 Hz ticks, the replies written 15 ms after them, the end of a limit
freeze), the physics update every ``physics_period_s``, and bytes arriving at the host.  A
write takes no time for the host; its bytes arrive at the firmware after their wire time
(115200 baud, 10 bits a byte), as the firmware's replies arrive at the host after theirs.
Everything is single-threaded and deterministic: the same host calls on a rig with the same
seed give the same run (the seed sets the sensor noise and, per pump, the firmwares' slipped
ticks).

The ports.  An in-process pump's port is the pyserial URL ``bpsim://<rig-id>/<KEY>``
(:attr:`InProcessRig.ports`); importing this module registers its handler with pyserial's
``serial.protocol_handler_packages``, so :func:`serial.serial_for_url` -- and therefore
:class:`~bellowpair.firmware_host.transport.SerialTransport` and
:func:`~bellowpair.firmware_host.discovery.discover`, unchanged -- open it
like any port: the URL mechanism keeps every caller as it is, where injecting port objects
would have changed ``discover``'s signature.  :class:`SimSerial` is a pyserial ``SerialBase``:
``write``, ``read(size)`` (blocking in simulated time up to ``timeout``; a ``timeout`` of None
is refused: it could wait forever), ``in_waiting``, ``timeout``, ``close``, ``is_open``;
opening it resets the board (DTR; with the firmware option ``reset_on_open=False`` it finds
the board as it is, live), closing it is not noticed by the firmware, only one host may have
it open, and its input buffer holds 4096 bytes (more is dropped, as a tty's).  Bytes the
firmware sent during an earlier opening are never delivered to a later one.

Faults.  :attr:`InProcessRig.pumps` gives each pump's :class:`SimPump`, with the pty
emulator's fault injection (``send_raw``, ``truncate_next_frame``, ``stop_answering``,
``resume_answering``, ``close_port``, ``trigger_limit``) and a pressure override, acting at
the rig's current time; :meth:`InProcessRig.at` schedules any of them (or any callable) at a
later simulated time.  If the physics leaves its validity envelope, :attr:`InProcessRig.fault`
says why and the pumps go on answering with their last readings, as with the pty rig.
"""

from __future__ import annotations

import heapq
import itertools
import math
import sys
import types
import weakref
from collections import deque
from collections.abc import Callable, Iterable
from urllib.parse import urlsplit

import numpy as np
import serial
from serial.serialutil import PortNotOpenError, SerialBase, SerialException, to_bytes

from bellowpair.model.validate import integer, real
from .firmware import (FIRMWARE_OPTIONS, FirmwareVariant, FirmwareView, LegacyFirmware,
                              resolve_variant)
from .physics import RigPhysics
from .pty_rig import PlungerCoupling, check_pump_keys, firmware_seed

__all__ = ["SimClock", "SimSerial", "SimPump", "InProcessRig", "SCHEME", "RX_BUFFER_BYTES"]

#: The URL scheme of in-process ports: ``bpsim://<rig-id>/<KEY>``.
SCHEME = "bpsim"
#: A port's input buffer [bytes] (Linux's tty buffer): what the host does not read in time
#: beyond this is dropped.
RX_BUFFER_BYTES = 4096

# The rigs whose ports can be opened, by id.  Weak: a rig nobody holds is gone, and so are
# its ports.
_RIGS: weakref.WeakValueDictionary = weakref.WeakValueDictionary()
_IDS = itertools.count(1)


class SimClock:
    """The simulated time of one :class:`InProcessRig` (the
    :class:`~bellowpair.firmware_host.clock.Clock` protocol).

    :meth:`now` is the rig's time [s] (0 when the rig is made); :meth:`sleep_until` runs the
    whole rig -- firmwares, wires, physics, scheduled actions -- up to ``t_s`` and returns at
    once in real time.
    """

    def __init__(self, rig: InProcessRig):
        self._rig = rig

    def __repr__(self) -> str:
        return f"SimClock({self._rig.id}, now={self._rig.now_s:.6f} s)"

    def now(self) -> float:
        """The rig's simulated time [s]."""
        return self._rig.now_s

    def sleep_until(self, t_s: float) -> None:
        """Advance the rig to ``t_s`` [s]; at once if ``t_s`` has passed.

        Raises
        ------
        ValueError
            ``t_s`` is not finite.
        """
        try:
            finite = math.isfinite(t_s)
        except TypeError:
            finite = False
        if not finite:
            raise ValueError(f"sleep_until t_s = {t_s!r}: expected a finite time in s")
        self._rig._run(float(t_s))


class _Link:
    """One pump's serial link: its firmware, the wire both ways, and the host's open port."""

    def __init__(self, rig: InProcessRig, key: str, url: str, options: dict):
        self.rig = rig
        self.url = url
        self.firmware = LegacyFirmware(key, **options, sink=self._from_firmware,
                                       t0_s=rig.now_s)
        self.port: SimSerial | None = None
        self.session = 0  # one per opening: bytes sent in an earlier one are not delivered
        self.vanished = False
        self.to_firmware: deque = deque()  # (arrival s, bytes), in arrival order
        self.to_host: deque = deque()  # (arrival s, session, bytes), in arrival order
        self.host_tx_free_s = -math.inf
        self.rx = bytearray()
        self.dropped_bytes = 0
        self.override_dmbar: int | None = None

    def _from_firmware(self, data: bytes, done_s: float) -> None:
        self.to_host.append((done_s, self.session, data))

    def next_event_s(self) -> float:
        t = self.firmware.next_event_s()
        if self.to_firmware and self.to_firmware[0][0] < t:
            t = self.to_firmware[0][0]
        if self.to_host and self.to_host[0][0] < t:
            t = self.to_host[0][0]
        return t

    def deliver_to_firmware(self, now: float) -> None:
        while self.to_firmware and self.to_firmware[0][0] <= now:
            self.firmware.on_bytes(self.to_firmware.popleft()[1], now)

    def deliver_to_host(self, now: float) -> None:
        while self.to_host and self.to_host[0][0] <= now:
            _, session, data = self.to_host.popleft()
            if self.port is None or session != self.session:
                continue  # the port is shut (or was reopened since): nobody reads it
            room = RX_BUFFER_BYTES - len(self.rx)
            if len(data) > room:
                self.dropped_bytes += len(data) - room
                data = data[:room]
            self.rx += data

    def host_write(self, data: bytes) -> None:
        now = self.rig.now_s
        arrival = max(now, self.host_tx_free_s) + len(data) * self.firmware.byte_time_s
        self.host_tx_free_s = arrival
        self.to_firmware.append((arrival, data))

    def attach(self, port: SimSerial) -> None:
        if self.vanished:
            raise SerialException(f"could not open port {self.url}: the device has vanished "
                                  "(its USB link was cut: close_port)")
        if self.port is not None:
            raise SerialException(f"could not open port {self.url}: it is already open "
                                  "(exclusive access)")
        self.port = port
        self.session += 1
        self.rx.clear()
        self.firmware.on_open(self.rig.now_s)  # DTR resets the board (if reset_on_open)

    def detach(self, port: SimSerial) -> None:
        if self.port is not port:
            return
        self.port = None
        self.rx.clear()
        if not self.vanished:
            self.firmware.on_close(self.rig.now_s)  # which the firmware does not notice

    def vanish(self) -> None:
        self.vanished = True
        self.firmware.power_off(self.rig.now_s)
        self.to_firmware.clear()
        self.to_host.clear()
        self.rx.clear()


def _link_for(url: str) -> _Link:
    parts = urlsplit(url)
    if parts.scheme != SCHEME or not parts.netloc or not parts.path.strip("/"):
        raise SerialException(f"could not open port {url!r}: expected a URL "
                              f"{SCHEME}://<rig-id>/<KEY>")
    rig_id, key = parts.netloc, parts.path.strip("/")
    rig = _RIGS.get(rig_id)
    if rig is None:
        known = ", ".join(sorted(_RIGS)) or "none"
        raise SerialException(f"could not open port {url}: no in-process rig {rig_id!r} "
                              f"(open rigs: {known})")
    link = rig._links.get(key)
    if link is None:
        raise SerialException(f"could not open port {url}: rig {rig_id} has no pump {key!r} "
                              f"(its pumps: {', '.join(rig._links)})")
    return link


class SimSerial(SerialBase):
    """The host's end of an in-process pump's serial link: a pyserial port for
    ``bpsim://<rig-id>/<KEY>`` URLs (open it with :func:`serial.serial_for_url`).

    Reads block in the rig's simulated time; writes never block (their bytes reach the
    firmware after their wire time).  Settings (baud rate, parity, ...) are accepted and not
    checked against the firmware's.
    """

    def __init__(self, *args, **kwargs):
        self._link: _Link | None = None
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        """Attach to the pump named by :attr:`port`; resets its board (DTR), unless its
        firmware has ``reset_on_open=False``.

        Raises
        ------
        SerialException
            No such rig or pump, the device has vanished, or another host has it open.
        """
        if self.is_open:
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        link = _link_for(self._port)
        link.attach(self)
        self._link = link
        self.is_open = True

    def close(self) -> None:
        """Detach (the firmware sees the port close); idempotent."""
        if self.is_open:
            self.is_open = False
            link, self._link = self._link, None
            if link is not None:
                link.detach(self)

    def _reconfigure_port(self, *args) -> None:
        pass  # a simulated wire has no line settings

    def _update_dtr_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True

    def _live(self) -> _Link:
        if not self.is_open:
            raise PortNotOpenError()
        link = self._link
        if link.vanished:
            raise SerialException(f"device disconnected: the in-process pump "
                                  f"{link.firmware.key} ({link.url}) has vanished")
        return link

    @property
    def in_waiting(self) -> int:
        """Bytes received and not yet read."""
        return len(self._live().rx)

    @property
    def out_waiting(self) -> int:
        """Bytes written and still on the wire to the firmware."""
        return sum(len(data) for _, data in self._live().to_firmware)

    def _read(self, size: int, timeout: float | None) -> bytes:
        link = self._live()
        size = int(size)
        if size <= 0:
            return b""
        if len(link.rx) < size:
            if timeout is None:
                raise SerialException(f"{link.url}: a read with timeout=None would wait "
                                      "forever in simulated time: set a finite timeout")
            if timeout > 0:
                rig = link.rig
                until = rig.now_s + timeout
                if until <= rig.now_s:  # a timeout below the clock's resolution
                    until = math.nextafter(rig.now_s, math.inf)
                rig._run(until, stop=lambda: (len(link.rx) >= size or not self.is_open
                                              or link.vanished))
            link = self._live()
        data = bytes(link.rx[:size])
        del link.rx[:size]
        return data

    def read(self, size: int = 1) -> bytes:
        """Up to ``size`` bytes: those there, or, waiting at most :attr:`timeout` seconds of
        simulated time, as many as arrive (0: do not wait).

        Raises
        ------
        SerialException
            The device has vanished, or ``timeout`` is None.
        """
        return self._read(size, self._timeout)

    def read_until(self, expected: bytes = b"\n", size: int | None = None) -> bytes:
        """Read until ``expected``, ``size`` bytes, or :attr:`timeout` (simulated) passes."""
        line = bytearray()
        rig = self._live().rig
        end = None if self._timeout is None else rig.now_s + self._timeout
        while size is None or len(line) < size:
            left = None if end is None else max(0.0, end - rig.now_s)
            c = self._read(1, left)
            if not c:
                break
            line += c
            if line.endswith(expected):
                break
        return bytes(line)

    def write(self, data) -> int:
        """Put ``data`` on the wire to the firmware; returns ``len(data)`` at once.

        Raises
        ------
        SerialException
            The device has vanished.
        """
        link = self._live()
        data = to_bytes(data)
        if data:
            link.host_write(data)
        return len(data)

    def flush(self) -> None:
        """Wait (in simulated time) until everything written is on the wire."""
        link = self._live()
        if link.host_tx_free_s > link.rig.now_s:
            link.rig._run(link.host_tx_free_s)

    def reset_input_buffer(self) -> None:
        self._live().rx.clear()

    def reset_output_buffer(self) -> None:
        self._live()  # what is written is on the wire already: nothing to discard


# pyserial finds the handler of ``<scheme>://`` as ``<package>.protocol_<scheme>`` in one of
# serial.protocol_handler_packages; this module *is* that handler (its class ``Serial``),
# registered under the name pyserial looks for.
_HANDLER = types.ModuleType(f"{__package__}.protocol_{SCHEME}",
                            f"pyserial URL handler for {SCHEME}:// (see {__name__}).")
_HANDLER.Serial = SimSerial
sys.modules[_HANDLER.__name__] = _HANDLER  # (a reload replaces it: one set of rigs)
if __package__ not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append(__package__)


class SimPump(FirmwareView):
    """One pump of an :class:`InProcessRig`: its firmware's state and the fault injection of
    the pty emulator, acting at the rig's current simulated time.

    Attributes
    ----------
    key : str
    port : str
        Its URL, ``bpsim://<rig-id>/<KEY>``.
    firmware : LegacyFirmware
        The state machine (settings, ``next_event_s()``, ...).
    """

    def __init__(self, rig: InProcessRig, link: _Link):
        self._rig = rig
        self._link = link
        self.firmware = link.firmware
        self.key = link.firmware.key
        self.port = link.url

    def __repr__(self) -> str:
        return f"SimPump({self.port!r}, state={self.state!r})"

    @property
    def variant(self) -> FirmwareVariant:
        return self.firmware.variant

    @property
    def state(self) -> str:
        """The firmware's state (``"stopped"`` once its device has vanished)."""
        return self.firmware.state

    @property
    def pressure_dmbar(self) -> int:
        """The reading the firmware reports now [0.1 mbar absolute]."""
        return self.firmware.pressure_dmbar

    @property
    def dropped_bytes(self) -> int:
        """Bytes dropped because the host's input buffer was full."""
        return self._link.dropped_bytes

    @property
    def pressure_override_dmbar(self) -> int | None:
        return self._link.override_dmbar

    def plunger_steps(self, now: float | None = None) -> float:
        """The plunger's physical position [steps] at ``now`` (default: the rig's time); see
        :meth:`~.firmware.LegacyFirmware.plunger_steps`."""
        return self.firmware.plunger_steps(self._rig.now_s if now is None else now)

    def override_pressure(self, pressure_dmbar: int | None) -> None:
        """Make the sensor read ``pressure_dmbar`` [0.1 mbar absolute] from now on, whatever
        the physics says (a stuck or failed sensor, an over-pressure); None: the physics'
        readings again, from its next update."""
        if pressure_dmbar is not None:
            pressure_dmbar = integer(f"{self.key} pressure override", pressure_dmbar,
                                     allowed="in 0.1 mbar absolute, or None")
            self.firmware.pressure_dmbar = pressure_dmbar
        self._link.override_dmbar = pressure_dmbar

    def send_raw(self, data: bytes) -> None:
        """Send ``data`` as is (garbage, a hand-made frame), now."""
        self.firmware.send_raw(bytes(data), self._rig.now_s)

    def truncate_next_frame(self, keep: int | None = None) -> None:
        """Cut the next frame to its first ``keep`` bytes (default: half of it)."""
        self.firmware.truncate_next_frame(keep)

    def stop_answering(self) -> None:
        """Hang: read and drop everything, send nothing, move nothing."""
        self.firmware.stop_answering(self._rig.now_s)

    def resume_answering(self) -> None:
        self.firmware.resume_answering(self._rig.now_s)

    def close_port(self) -> None:
        """The device vanishes (USB unplugged): the host's reads and writes fail, the port
        cannot be opened again, the firmware stops."""
        self._link.vanish()

    def trigger_limit(self) -> None:
        """A limit switch: the fault state (earlier) or a freeze, a 2 mm back-off and the
        driver off (newer); see :meth:`~.firmware.LegacyFirmware.trigger_limit`."""
        self.firmware.trigger_limit(self._rig.now_s)


class InProcessRig:
    """The legacy pumps (one per actuator of the physics' model), their serial links and the
    physics, in one process and in simulated time.

    Parameters
    ----------
    physics : RigPhysics
        The plant (its parameters may differ from the controller's: model mismatch).  Its
        ``dt_s`` sets the cost: a compliant ``Gamma0`` (e.g. 2e7 Pa) allows ``dt_s`` ~ 1e-4 s.
        The newer firmware's calibration moves the plungers 2 steps a tick until the reading
        is in its 830-840 mbar band: start the plant in it (:func:`~.plant.make_physics`:
        835 mbar; see :data:`~.plant.CALIBRATED_ABS_PA` for why), or near it and soft
        enough for that.
    keys : tuple of str
        Handshake keys of the pumps on actuators 1 .. N, in order (the model's actuator
        names); one per actuator of ``physics``.
    steps_per_m : float
        Plunger steps per metre [1/m] (newer firmware: 400 steps/mm).
    noise_std_mbar, position_noise_m : float
        Sensor noise (Gaussian) [mbar] and [m].
    seed : int
        Noise seed, and (derived per pump) the firmwares' slip seed: the same seed and the
        same host calls give the same run.
    physics_period_s : float
        Physics update period in simulated time [s]: the plungers' positions are sampled and
        the sensors read this often.
    **firmware_options
        Passed to every :class:`~.firmware.LegacyFirmware` (``variant``, ``max_steps``,
        ``min_steps``, ``stable_ms``, ``boot_s``, ``discard_s``, ``reply_delay_s``,
        ``slip_probability``, ``reset_on_open``, ...; not ``seed``: see above).  The initial
        reading defaults to each sensor's reading at the physics' initial state.  The newer
        firmware calibrates by moving its plunger (the physics sees it) until the pressure is
        in its stop band; the earlier one's set point defaults to that reading (it
        calibrates in place).

    Attributes
    ----------
    id : str
        The rig's id in its ports' URLs.
    clock : SimClock
        Its time: give it to :func:`~bellowpair.firmware_host.discovery.discover`, the
        transports and the host loop.
    ports : dict
        ``{key: "bpsim://<id>/<key>"}``.
    pumps : dict
        ``{key: SimPump}``, in actuator order.
    physics : RigPhysics
    """

    def __init__(self, physics: RigPhysics, keys: Iterable[str] = ("LHS", "RHS"), *,
                 steps_per_m: float = 400e3, noise_std_mbar: float = 0.0,
                 position_noise_m: float = 0.0, seed: int = 0, physics_period_s: float = 1e-3,
                 **firmware_options):
        if not isinstance(physics, RigPhysics):
            raise TypeError(f"physics must be a RigPhysics, got {physics!r}")
        keys = check_pump_keys(keys, physics.n_actuators)
        unknown = set(firmware_options) - set(FIRMWARE_OPTIONS)
        if unknown:
            raise TypeError(f"unknown firmware option(s) {sorted(unknown)}: expected some of "
                            f"{', '.join(FIRMWARE_OPTIONS)}")
        real("InProcessRig.physics_period_s", physics_period_s, lambda v: v > 0, "> 0 s")
        self.physics = physics
        self.physics_period_s = float(physics_period_s)
        self.id = f"rig{next(_IDS)}"
        self.keys = keys
        self._now = 0.0
        self.clock = SimClock(self)
        self._links: dict[str, _Link] = {}
        for j, key in enumerate(keys, 1):
            rest = physics.pressure_abs_dmbar(j)
            options = dict(firmware_options)
            if resolve_variant(options.get("variant", "newer")).calibration_band_dmbar is None:
                options.setdefault("set_point_dmbar", rest)
            options.setdefault("pressure_dmbar", rest)
            options["seed"] = firmware_seed(seed, j)
            self._links[key] = _Link(self, key, f"{SCHEME}://{self.id}/{key}", options)
        self._link_list = list(self._links.values())
        self.pumps = {key: SimPump(self, link) for key, link in self._links.items()}
        self._coupling = PlungerCoupling(
            physics, {j: link.firmware for j, link in enumerate(self._link_list, 1)},
            steps_per_m=steps_per_m, noise_std_mbar=noise_std_mbar,
            position_noise_m=position_noise_m, rng=np.random.default_rng(seed))
        self._coupling.start(self.now_s)
        self._physics_k = 1  # the next physics update is at k * physics_period_s
        self._state_time_s = self.now_s  # when the physics state was last updated
        self._actions: list = []  # heap of (t_s, order, action)
        self._order = itertools.count()
        self._running = False
        _RIGS[self.id] = self

    def __repr__(self) -> str:
        return (f"InProcessRig({self.id!r}, keys={self.keys!r}, now={self.now_s:.6f} s, "
                f"fault={self.fault!r})")

    def __enter__(self) -> InProcessRig:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Unplug every pump (their ports fail) and forget the rig's URLs; idempotent."""
        for link in self._link_list:
            if not link.vanished:
                link.vanish()
        if _RIGS.get(self.id) is self:
            del _RIGS[self.id]

    # ------------------------------------------------------------------ observation

    @property
    def now_s(self) -> float:
        """The rig's simulated time [s] (0 when it was made)."""
        return self._now

    @property
    def ports(self) -> dict:
        """``{key: URL}`` of the pumps (in actuator order), for
        :func:`~bellowpair.firmware_host.discovery.discover`."""
        return {key: link.url for key, link in self._links.items()}

    @property
    def fault(self) -> str | None:
        """Why the physics stopped (it left the validity envelope), once it has; the pumps
        go on answering with their last readings."""
        return self._coupling.fault

    def set_load(self, load) -> None:
        """Change the external force from the current simulated time on (a
        :class:`~.physics.Load`)."""
        self.physics.load = load

    def position_m(self) -> tuple:
        """``(t_s, x_m)``: the simulated time of the physics state [s] and the tracker's
        reading of the payload position [m] (with its noise).  For
        :class:`~bellowpair.firmware_host.position.CallablePosition` with :attr:`clock`'s
        ``now``.  Once the physics has stopped (:attr:`fault`) the time no longer advances: a
        stale source."""
        return self._state_time_s, self._coupling.position_m()

    def snapshot(self) -> dict:
        """The rig's state, SI: ``t_s`` (physics time), ``x``, ``p``, ``P1 .. PN`` (Pa
        relative), ``fault``, ``now_s`` (the clock) and ``pumps`` (per key: ``state``,
        ``steps``, ``target``, ``plunger_steps``, ``driver_enabled``, ``pressure_dmbar``)."""
        snap = self._coupling.snapshot()
        snap["now_s"] = self.now_s
        snap["pumps"] = {
            key: {"state": link.firmware.state, "steps": link.firmware.steps,
                  "target": link.firmware.target,
                  "plunger_steps": link.firmware.plunger_steps(self.now_s),
                  "driver_enabled": link.firmware.driver_enabled,
                  "pressure_dmbar": link.firmware.pressure_dmbar}
            for key, link in self._links.items()}
        return snap

    # ------------------------------------------------------------------ time

    def at(self, t_s: float, action: Callable[[], object]) -> None:
        """Run ``action()`` when the rig's time reaches ``t_s`` [s] (before the other events
        of that instant), e.g. ``rig.at(30.0, rig.pumps["LHS"].stop_answering)``.

        The action runs inside whatever call advanced the rig (a port's read, the clock's
        ``sleep_until``); it must not wait itself, and what it raises comes out of that call.
        """
        real("InProcessRig.at t_s", t_s, lambda v: v >= self.now_s,
             f">= the rig's time now, {self.now_s!r} s")
        if not callable(action):
            raise TypeError(f"action must be callable, got {action!r}")
        heapq.heappush(self._actions, (float(t_s), next(self._order), action))

    def run_until(self, t_s: float) -> None:
        """Advance the rig to ``t_s`` [s] (the clock's ``sleep_until``)."""
        self.clock.sleep_until(t_s)

    def _next_event_s(self) -> float:
        t = math.inf
        if self._coupling.fault is None:
            t = self._physics_k * self.physics_period_s
        if self._actions and self._actions[0][0] < t:
            t = self._actions[0][0]
        for link in self._link_list:
            t_link = link.next_event_s()
            if t_link < t:
                t = t_link
        return t

    def _run(self, until_s: float, stop: Callable[[], bool] | None = None) -> None:
        """Run every event up to ``until_s``, in time order, and set the time to it; or stop
        at the first instant after which ``stop()`` is true."""
        if self._running:
            raise RuntimeError(f"{self!r}: the rig was asked to advance while it is advancing "
                               "(a scheduled action must not wait, and the rig is "
                               "single-threaded)")
        self._running = True
        try:
            while True:
                t = self._next_event_s()
                if t > until_s:
                    break
                self._now = max(self._now, t)
                self._process(self._now)
                if stop is not None and stop():
                    return
            if until_s > self._now:
                self._now = until_s  # nothing more happens until then
        finally:
            self._running = False

    def _process(self, now: float) -> None:
        """Everything due at ``now``, in a fixed order."""
        while self._actions and self._actions[0][0] <= now:
            heapq.heappop(self._actions)[2]()
        links = self._link_list
        for link in links:
            link.deliver_to_firmware(now)
        for link in links:
            if link.firmware.next_event_s() <= now:
                link.firmware.advance(now)
        if self._coupling.fault is None and now >= self._physics_k * self.physics_period_s:
            self._physics_k += 1
            readings = self._coupling.update(now)
            if readings is not None:
                self._state_time_s = now
                for j, link in enumerate(links, 1):
                    if link.override_dmbar is None:
                        link.firmware.pressure_dmbar = readings[j]
        for link in links:
            link.deliver_to_host(now)
