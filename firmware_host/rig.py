"""The rig as one object whose exit stops every pump: ``with Rig(config) as rig: ...``.

:class:`Rig` finds which port holds which pump (by handshake key), starts them, follows
their calibration, and hands the calibrated transports to the host loop.  Leaving the
``with`` block -- normally, on an exception, on Ctrl-C or SIGTERM -- commands every pump to
stop (``SClosed``) and closes the ports and the position source.  Safety lives here and in
:class:`~.loop.HostLoop` (which stops the pumps itself on a fault); nothing else starts a
pump.
"""

from __future__ import annotations

import logging
from typing import Iterable

from .clock import Clock, MonotonicClock
from .config import RigConfig
from bellowpair.model.errors import ParameterError

from .errors import PumpError
from .loop import HostLoop, LoopResult, interrupts_deferred, stop_all
from .position import PositionSource
from .protocol import LegacyAsciiProtocol, PumpProtocol
from .transport import SerialTransport, discover

__all__ = ["Rig", "candidate_ports"]

log = logging.getLogger(__name__)


def candidate_ports() -> list[str]:
    """The serial ports of this machine (pyserial's list), for ``port = "auto"``."""
    from serial.tools import list_ports

    return sorted(p.device for p in list_ports.comports())


class Rig:
    """Two calibrated pumps and a position source, stopped on exit.

    Parameters
    ----------
    config : RigConfig
    position : PositionSource
        Where ``x`` comes from; default from the configuration: a
        :class:`~.natnet_source.NatNetPosition` (``"natnet"``) or the emulator's UDP stream,
        :class:`~.udp_position.UdpPosition` (``"emulator"``).
    clock : Clock
        Default: real time.
    ports : iterable of str, optional
        Candidate ports for pumps whose ``port`` is ``"auto"`` (default: every serial port
        of the machine); ports named in the configuration are always tried.
    protocol : PumpProtocol, optional
        Default: the legacy ASCII protocol with the configuration's step limits.
    calibration_timeout_s : float
        Bound on each pump's calibration [s].
    discovery : dict
        Passed to :func:`~.transport.discover` (``reset_wait_s``, ``resend_interval_s``,
        ``handshake_timeout_s``, ...).

    Attributes
    ----------
    pumps : dict
        Side -> the started transport (after :meth:`connect`).
    initial : dict
        Side -> its calibration's ``CalibrationDone`` frame.
    """

    def __init__(self, config: RigConfig, *, position: PositionSource | None = None,
                 clock: Clock | None = None, ports: Iterable[str] | None = None,
                 protocol: PumpProtocol | None = None, calibration_timeout_s: float = 60.0,
                 discovery: dict | None = None):
        self.config = config
        self.clock = clock if clock is not None else MonotonicClock()
        self.protocol = protocol if protocol is not None else LegacyAsciiProtocol(
            config.syringe.max_steps, min_steps=config.syringe.min_steps)
        self._ports = None if ports is None else [str(p) for p in ports]
        if not (isinstance(calibration_timeout_s, (int, float))
                and 0 < calibration_timeout_s < float("inf")):
            raise ParameterError("calibration_timeout_s", calibration_timeout_s,
                                 "a finite time > 0 s")
        self.calibration_timeout_s = float(calibration_timeout_s)
        self.discovery = dict(discovery or {})
        self._position = position
        self.position: PositionSource | None = None
        self.pumps: dict = {}
        self.initial: dict = {}

    def __repr__(self) -> str:
        state = "connected" if self.pumps else "not connected"
        return f"Rig({self.config.source!r}, {state})"

    def __enter__(self) -> "Rig":
        try:
            self.connect()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self.stop()
        return False

    # ------------------------------------------------------------------

    def _candidates(self) -> list[str]:
        named = [p.port for p in self.config.pumps if not p.auto]
        auto = any(p.auto for p in self.config.pumps)
        extra = (self._ports if self._ports is not None else candidate_ports()) if auto else []
        return list(dict.fromkeys(named + extra))

    def _make_position(self) -> PositionSource:
        if self._position is not None:
            return self._position
        if self.config.position.source == "natnet":
            from .natnet_source import NatNetPosition

            return NatNetPosition(self.config.position, clock=self.clock)  # started
        from .udp_position import UdpPosition

        pos = self.config.position
        return UdpPosition(pos.local_address or "127.0.0.1", pos.emulator_port,
                           stale_after_s=pos.stale_after_s, clock=self.clock,
                           sender=pos.server_address)

    def connect(self) -> None:
        """Find, start and calibrate both pumps; open the position source."""
        self.position = self._make_position()
        keys = [p.key for p in self.config.pumps]
        found = discover(self._candidates(), keys, self.protocol, clock=self.clock,
                         **self.discovery)
        by_key = dict(found)
        self.pumps = {p.side: by_key[p.key] for p in self.config.pumps}
        for p in self.config.pumps:
            if not p.auto and by_key[p.key].port != p.port:
                log.warning("pump %s answered on %s, not on %s as configured", p.key,
                            by_key[p.key].port, p.port)
        limit = self.config.pressure_limit_abs_pa

        def check(frame):
            # The newer firmware has no over-pressure check: the host's limit holds in
            # calibration too (the plunger moves then).
            if frame.pressure_abs_pa > limit:
                pump = next(p for p in self.pumps.values() if p.key == frame.key)
                raise PumpError(f"{frame.pressure_abs_pa / 100:.1f} mbar absolute during "
                                f"calibration, above the limit {limit / 100:g} mbar "
                                "(safety.pressure_limit_abs_mbar)", port=pump.port,
                                key=pump.key)

        sides = sorted(self.pumps)
        # Both pumps calibrate at once: follow both, in turn.
        frames = SerialTransport.wait_calibrations([self.pumps[j] for j in sides],
                                                   self.calibration_timeout_s, on_frame=check)
        for side, done in zip(sides, frames):
            check(done)
            self.initial[side] = done
            log.info("pump %s on %s calibrated: %s", done.key, self.pumps[side].port, done)

    def loop(self, log_path, *, overwrite: bool = False, metadata: dict | None = None,
             **options) -> HostLoop:
        """A :class:`HostLoop` on this rig, logging to ``log_path``."""
        if not self.pumps:
            raise RuntimeError("Rig.loop() needs a connected rig: use `with Rig(...) as rig`")
        log_ = HostLoop.open_log(log_path, self.config, controller=options.get("controller"),
                                 metadata=metadata, overwrite=overwrite)
        try:
            return HostLoop(self.config, self.pumps, self.position, clock=self.clock,
                            log=log_, initial=self.initial, **options)
        except BaseException:
            # Refused before anything moved: no run, no log (a retry may use the name).
            log_.close("refused")
            for path in (log_.path, log_.sidecar):
                path.unlink(missing_ok=True)
            raise

    def run(self, log_path, **options) -> LoopResult:
        """Run the host loop once (see :meth:`loop`)."""
        return self.loop(log_path, **options).run()

    def stop(self) -> dict:
        """Stop every pump and close the ports and the position source; idempotent, bounded,
        never raises.  Returns "KEY on PORT" -> stop confirmation frame or None."""
        with interrupts_deferred():
            stopped = stop_all(self.pumps.values())
            if self.position is not None:
                try:
                    self.position.close()
                except Exception as exc:  # noqa: BLE001 -- closing must not mask the cause
                    log.error("closing the position source failed: %s", exc)
        return stopped

