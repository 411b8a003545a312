"""The rig as one object whose exit stops every pump: ``with Rig(config) as rig: ...``.

:class:`Rig` finds which port holds which pump (by handshake key, which is the name of the
pump's actuator in the rig's model file; a board found live is
stopped first, confirmed), starts them, follows their calibration (bounded by the longest
travel at the firmware's ~0.10 mm/s, with a progress line), and hands the calibrated
transports to the host loop.  Leaving the ``with`` block -- normally, on an exception, on
Ctrl-C or SIGTERM -- stops every pump, confirmed by its ``D`` frame
(:func:`~.shutdown.stop_all`), and closes the ports and the position source.  A pump that
does not confirm is in :attr:`Rig.unconfirmed`, logged at CRITICAL, and a failed start
raises :class:`~.errors.StopUnconfirmed` instead of its own error (chained).  Safety lives
here and in :class:`~.loop.HostLoop` (which stops the pumps itself on a fault); nothing else
starts a pump.
"""

from __future__ import annotations

import logging
from typing import Iterable

from bellowpair.model.validate import real

from .clock import Clock, MonotonicClock
from bellowpair.firmware_host.config import CALIBRATION_STOP_BAND_MBAR, RigConfig
from .errors import PressureFault, StopUnconfirmed
from .loop import HostLoop, LoopResult
from .position import PositionSource
from .protocol import CalibrationDone, LegacyAsciiProtocol, PumpProtocol
from .safety import PressureGuard
from .shutdown import interrupts_deferred, stop_all, unconfirmed_stops
from .discovery import discover
from .transport import SerialTransport

__all__ = ["Rig", "candidate_ports"]

log = logging.getLogger(__name__)


def candidate_ports() -> list[str]:
    """The serial ports of this machine (pyserial's list), for ``port = "auto"``."""
    from serial.tools import list_ports

    return sorted(p.device for p in list_ports.comports())


class Rig:
    """The calibrated pumps (one per actuator of the configuration's model, each found by its
    actuator's name) and a position source, stopped on exit.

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
        Default: the legacy ASCII protocol with the configuration's step limits and its
        ``[firmware]`` timing (the quiet window after the key echo, the stop's bound and
        re-send interval).
    calibration_timeout_s : float, optional
        Bound on the pumps' calibration [s]; default ``config.calibration_timeout_s`` (the
        longest travel at the firmware's calibration speed, the stable time, a margin).
    progress : callable, optional
        Called with a one-line progress report during calibration (every 5 s); default: the
        module's logger at INFO.
    discovery : dict
        Passed to :func:`~.discovery.discover` (``reset_wait_s``, ``resend_interval_s``,
        ``handshake_timeout_s``, ...).

    Attributes
    ----------
    pumps : dict
        Side (``1 .. N``, the actuator's index) -> the started transport (after
        :meth:`connect`).
    initial : dict
        Side -> its calibration's ``CalibrationDone`` frame.
    unconfirmed : list of StopUnconfirmed
        The pumps whose last stop was not confirmed (their drivers may still be enabled).
    """

    def __init__(self, config: RigConfig, *, position: PositionSource | None = None,
                 clock: Clock | None = None, ports: Iterable[str] | None = None,
                 protocol: PumpProtocol | None = None,
                 calibration_timeout_s: float | None = None,
                 discovery: dict | None = None, progress=None):
        self.config = config
        self.clock = clock if clock is not None else MonotonicClock()
        fw = config.firmware
        self.protocol = protocol if protocol is not None else LegacyAsciiProtocol(
            config.syringe.max_steps, min_steps=config.syringe.min_steps,
            quiet_after_key_s=fw.quiet_after_key_s, stop_timeout_s=fw.stop_timeout_s,
            stop_resend_s=fw.stop_resend_s)
        self._ports = None if ports is None else [str(p) for p in ports]
        if calibration_timeout_s is None:
            calibration_timeout_s = config.calibration_timeout_s
        shortest = fw.quiet_after_key_s + fw.calibration_stable_s
        self.calibration_timeout_s = real(
            "calibration_timeout_s", calibration_timeout_s, lambda v: v >= shortest,
            f">= {shortest:g} s (the firmware's discard window and stable time: a shorter "
            "bound is sure to time out after the plungers moved)")
        self.discovery = dict(discovery or {})
        self.progress = progress if progress is not None else log.info
        self.unconfirmed: list = []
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
        except BaseException as exc:
            with interrupts_deferred():
                self.stop()
            if self.unconfirmed and exc is not self.unconfirmed[0]:
                # Louder than the failure that led to the stop.
                raise self.unconfirmed[0] from exc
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
        """Find (each by its actuator's name, the firmware's key), start and calibrate every
        pump; open the position source."""
        self.position = self._make_position()
        # Each pump is found by its actuator's name (the firmware's key), in actuator order.
        keys = list(self.config.actuator_names)
        try:
            found = discover(self._candidates(), keys, self.protocol, clock=self.clock,
                             **self.discovery)
        except StopUnconfirmed as exc:
            self.unconfirmed.append(exc)
            raise
        by_key = dict(found)
        self.pumps = {p.side: by_key[p.key] for p in self.config.pumps}
        for transport in self.pumps.values():
            if transport.found_live:
                self.progress(f"pump {transport.key} on {transport.port} was found live (its "
                              f"{transport.found_live} phase: the port was opened without a "
                              "reset, or an earlier host left it running); it was stopped, "
                              "confirmed, before the handshake")
        for p in self.config.pumps:
            if not p.auto and by_key[p.key].port != p.port:
                log.warning("pump %s answered on %s, not on %s as configured", p.key,
                            by_key[p.key].port, p.port)
        cfg = self.config
        # The newer firmware has no over-pressure check: the host's checks hold in
        # calibration too (the plunger moves then).
        guards = {t.key: PressureGuard.for_pump(cfg, t) for t in self.pumps.values()}

        def check(frame):
            guards[frame.key].check(frame, "pressure during calibration")

        hold_max = cfg.firmware.calibration_hold_max_mbar
        low, high = CALIBRATION_STOP_BAND_MBAR

        def report(elapsed_s, bound_s, latest):
            def state(frame):
                if frame is None:
                    return "no frame yet"
                p = frame.pressure_abs_pa / 100
                if isinstance(frame, CalibrationDone):
                    return f"{p:.1f} mbar, done"
                return f"{p:.1f} mbar, {frame.remaining_s:.1f} s of stable time to go"
            self.progress(f"calibrating ({elapsed_s:.0f} s of at most {bound_s:.0f} s): "
                          + "; ".join(f"{k} {state(f)}" for k, f in latest.items()))

        sides = sorted(self.pumps)
        self.progress(f"calibrating pumps {', '.join(self.pumps[j].key for j in sides)} "
                      f"(at most {self.calibration_timeout_s:.0f} s: up to "
                      f"{cfg.firmware.calibration_travel(cfg.syringe.max_steps)} steps at "
                      f"{cfg.firmware.calibration_rate_steps_per_s:g} steps/s into "
                      f"{low:g}-{high:g} mbar, then {cfg.firmware.calibration_stable_s:g} s "
                      f"stable at <= {hold_max:g} mbar)")
        # The pumps calibrate at once: follow them all, in turn.
        frames = SerialTransport.wait_calibrations(
            [self.pumps[j] for j in sides], self.calibration_timeout_s, on_frame=check,
            on_progress=report, frame_timeout_s=cfg.firmware.calibration_frame_gap_s)
        for side, done in zip(sides, frames):
            check(done)
            if done.pressure_abs_pa > hold_max * 100:
                raise PressureFault("over_pressure", f"calibration ended at "
                                    f"{done.pressure_abs_pa / 100:.1f} mbar absolute, above "
                                    f"the {hold_max:g} mbar the firmware holds it at "
                                    "(firmware.calibration_hold_max_mbar): a sensor fault or "
                                    "an aliased reading", done, port=self.pumps[side].port,
                                    key=done.key)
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
        """Stop every pump, confirmed, and close the ports and the position source;
        idempotent, bounded, never raises.  Returns "KEY on PORT" -> stop confirmation frame
        or None; the pumps that did not confirm are in :attr:`unconfirmed`."""
        with interrupts_deferred():
            stopped = stop_all(self.pumps.values())
            for exc in unconfirmed_stops(self.pumps.values()):
                if exc not in self.unconfirmed:
                    self.unconfirmed.append(exc)
            if self.position is not None:
                try:
                    self.position.close()
                except Exception as exc:  # noqa: BLE001 -- closing must not mask the cause
                    log.error("closing the position source failed: %s", exc)
        return stopped

