"""Port discovery: which port holds which pump, found by handshake key (on a rig, the name of
the pump's actuator in the model file: :class:`~bellowpair.firmware_host.rig.Rig` asks for
every actuator's).

:func:`discover` opens every port, learns each board's key (stopping, confirmed, a board it
finds live), and starts the wanted pumps only once every key has been found on a port of its
own; whatever it opened and does not hand back is stopped, confirmed, and closed, with
interrupts deferred (:mod:`.shutdown`), so a failed discovery leaves nothing moving.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping

from .clock import Clock, as_clock
from .errors import HandshakeError, PortError, PumpError, StopUnconfirmed
from .protocol import PumpProtocol, check_key
from .shutdown import interrupts_deferred
from .transport import Deadline, SerialTransport, stop_pumps

__all__ = ["discover"]

log = logging.getLogger(__name__)


def discover(ports: Iterable[str], keys: Iterable[str],
             protocol: PumpProtocol | Mapping[str, PumpProtocol], *,
             activate: bool = True, reset_wait_s: float | None = None,
             handshake_timeout_s: float = 5.0, start_timeout_s: float = 2.0,
             resend_interval_s: float | None = None,
             write_timeout_s: float = 1.0,
             clock: Clock | None = None) -> dict[str, SerialTransport]:
    """Find which port holds which pump, by handshake key.

    Opens every port (which resets the boards), waits once for the reset, then on each port
    sends the protocol's probe, re-sent every ``resend_interval_s``, until the firmware
    answers with its key.  Only when every wanted key has been found, on distinct ports, are
    the pumps started (``activate``): a failed discovery leaves nothing moving.

    Parameters
    ----------
    ports : iterable of str
        Candidate ports, in any order; ports that hold other pumps or nothing are closed.
    keys : iterable of str
        The pumps wanted: on a rig, its model's actuator names
        (:attr:`~bellowpair.firmware_host.config.RigConfig.actuator_names`), one pump each.
    protocol : PumpProtocol or mapping of key to PumpProtocol
        One protocol for all, or one per key (same wire format, e.g. different ``max_steps``).
    activate : bool
        Start each pump (it then calibrates; follow with ``wait_calibration``).  With False
        the transports are only ``"identified"``.
    reset_wait_s, resend_interval_s : float, optional
        The protocol's values by default (2 s, 0.5 s).
    handshake_timeout_s : float
        Bound on the identification of one port.
    start_timeout_s : float
        Bound on the start of one pump.
    clock : Clock, optional
        The time base of the reset wait (``clock.sleep_until``) and of every transport's
        waits; :class:`~bellowpair.firmware_host.clock.MonotonicClock` by default (in-process
        ports: their rig's clock).

    Returns
    -------
    dict
        key -> open :class:`SerialTransport`, in the order of ``keys``.

    Raises
    ------
    HandshakeError
        A key was not found, or found on two ports; ``outcomes`` says what each port did.
    ValueError
        Invalid or duplicate keys or ports.
    """
    clock = as_clock(clock)
    keys = [check_key(k) for k in keys]
    ports = [str(p) for p in ports]
    if not keys:
        raise ValueError("discover() needs at least one key")
    for what, items in (("key", keys), ("port", ports)):
        dup = {x for x in items if items.count(x) > 1}
        if dup:
            raise ValueError(f"duplicate {what}(s): {sorted(dup)}")
    if isinstance(protocol, Mapping):
        missing = [k for k in keys if k not in protocol]
        if missing:
            raise ValueError(f"no protocol given for key(s) {missing}")
        per_key = {k: protocol[k] for k in keys}
    else:
        per_key = {k: protocol for k in keys}
    probing = per_key[keys[0]]
    reset_wait = probing.reset_wait_s if reset_wait_s is None else reset_wait_s
    reset_wait_s = Deadline(reset_wait, clock=clock.now).seconds  # validated: finite, >= 0

    opened: dict[str, SerialTransport] = {}
    outcomes: dict[str, str] = {}
    result: dict[str, SerialTransport] = {}
    unconfirmed: list[StopUnconfirmed] = []  # live boards found that did not stop
    try:
        for port in ports:
            try:
                opened[port] = SerialTransport(port, probing, write_timeout_s=write_timeout_s,
                                               clock=clock)
            except PortError as exc:
                outcomes[port] = exc.detail
        if opened:  # opening the ports reset the boards: let them boot
            clock.sleep_until(clock.now() + reset_wait_s)
        found: dict[str, SerialTransport] = {}
        duplicated: set[str] = set()
        for port, transport in opened.items():
            try:
                key = transport.identify(handshake_timeout_s, resend_interval_s=resend_interval_s)
            except PumpError as exc:  # go on: the other ports may hold live boards too
                outcomes[port] = exc.detail
                if isinstance(exc, StopUnconfirmed):
                    unconfirmed.append(exc)
                continue
            if key not in keys:
                outcomes[port] = f"answered key {key}, not one of {', '.join(keys)}"
            elif key in found:
                outcomes[port] = f"answered key {key}, as {found[key].port} did"
                duplicated.add(key)
            else:
                found[key] = transport
                outcomes[port] = f"answered key {key}"
                if transport.found_live:
                    outcomes[port] += (f" (found live in its {transport.found_live} phase: "
                                       "stopped, confirmed, before the handshake)")
        if unconfirmed:
            raise unconfirmed[0]
        missing = [k for k in keys if k not in found]
        if missing or duplicated:
            problems = []
            if missing:
                problems.append(f"no port answered key(s) {', '.join(missing)}")
            if duplicated:
                problems.append(f"key(s) {', '.join(sorted(duplicated))} answered on two ports")
            detail = "; ".join(f"{p}: {o}" for p, o in outcomes.items()) or "no ports given"
            raise HandshakeError(f"discovery failed: {'; '.join(problems)} ({detail})",
                                 outcomes=outcomes)
        for key in keys:
            transport = found[key]
            transport.protocol = per_key[key]
            if activate:
                transport.start(key, start_timeout_s, resend_interval_s=resend_interval_s)
            result[key] = transport
        return dict(result)
    finally:
        succeeded = len(result) == len(keys)
        keep = set(map(id, result.values())) if succeeded else set()
        dropped = [t for t in opened.values() if id(t) not in keep]
        try:
            # A second Ctrl-C must not cut the stop short.  When discovery failed, the stop is
            # the answer to everything (an interrupt meanwhile is dropped, with a warning);
            # when it succeeded the run goes on after it, so an interrupt that came meanwhile
            # (e.g. SIGTERM right after the last key was sent) is raised once the stop is
            # done -- never lost.
            with interrupts_deferred(reraise=succeeded):
                try:
                    stop_pumps(dropped)  # those already started, confirmed
                finally:
                    for transport in dropped:
                        transport.close(check=False, stop=False)
        except KeyboardInterrupt:
            # The pumps found are started, and the caller will not get them: stop them
            # (confirmed) before the interrupt goes on.
            started = list(result.values())
            with interrupts_deferred():
                try:
                    stop_pumps(started)
                finally:
                    for transport in started:
                        transport.close(check=False, stop=False)
            raise
