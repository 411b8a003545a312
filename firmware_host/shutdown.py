"""Everything that stops the rig: the pumps' confirmed stop at the end of whatever happened
(:func:`stop_all`, :func:`unconfirmed_stops`), SIGTERM raised as a KeyboardInterrupt
(:class:`Terminated`, :func:`install_sigterm`), and interrupts deferred where a stop or a log
row must not be split (:func:`interrupts_deferred`).

Its own module so that the transport's discovery, the rig and the host loop share one set of
shutdown helpers.  The stop itself -- ``SClosed`` to every pump, re-sent until each ``D``
frame, bounded -- is the transport's :func:`~bellowpair.firmware_host.transport.stop_pumps`.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading

from .errors import StopUnconfirmed
from .transport import stop_pumps

__all__ = ["Terminated", "install_sigterm", "sigterm_raises", "interrupts_deferred", "stop_all",
           "unconfirmed_stops"]

log = logging.getLogger(__name__)


@contextlib.contextmanager
def interrupts_deferred(*, reraise: bool = False):
    """Ctrl-C and SIGTERM are noted, not raised, inside the block.

    While the pumps are being stopped (``reraise=False``) the stop is what they ask for, and
    an exception in the middle of it would leave a pump running: they are dropped, with a
    warning.  Around a step that must not be split -- a log row written and counted --
    ``reraise=True`` raises the first of them (KeyboardInterrupt, or :class:`Terminated`)
    once the block is done.  Signal handlers can only be changed in the main thread;
    elsewhere this does nothing.

    Parameters
    ----------
    reraise : bool
        Raise the first interrupt noted once the block is done (else log a warning).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted = []
    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        previous[signum] = signal.signal(signum, lambda n, f: noted.append(n))
    try:
        yield
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if noted and reraise:
            if noted[0] == signal.SIGTERM:
                raise Terminated("SIGTERM")
            raise KeyboardInterrupt
        if noted:
            log.warning("%d interrupt(s) during the stop: the pumps were being stopped "
                        "already", len(noted))


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread by :func:`install_sigterm` (a KeyboardInterrupt,
    so everything that stops the pumps on Ctrl-C does so on SIGTERM too)."""


def install_sigterm():
    """Make SIGTERM raise :class:`Terminated` in the main thread.

    Returns
    -------
    handler
        The previous handler (restore it with ``signal.signal(signal.SIGTERM, previous)``).
    """
    def _raise(signum, frame):
        raise Terminated("SIGTERM")

    return signal.signal(signal.SIGTERM, _raise)


@contextlib.contextmanager
def sigterm_raises():
    """A block in which SIGTERM raises :class:`Terminated` in the main thread (as Ctrl-C
    raises KeyboardInterrupt), the previous handler restored on exit."""
    previous = install_sigterm()
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def stop_all(pumps, timeout_s: float | None = None) -> dict:
    """Stop every pump, confirmed, then close the ports; never raises.

    ``SClosed`` goes to every pump first (however many the rig has: one per actuator) and is
    re-sent until each ``D`` frame, bounded
    (:func:`~bellowpair.firmware_host.transport.stop_pumps`): one silent pump does not delay
    the others' stops.

    Parameters
    ----------
    pumps : iterable of SerialTransport
    timeout_s : float, optional
        Bound on each pump's stop [s] (default: its protocol's ``stop_timeout_s``).

    Returns
    -------
    dict
        ``"KEY on PORT"`` -> the confirmation frame, or None for a pump that was never
        started or did not confirm (then its ``stop_error`` says so, logged at CRITICAL).
    """
    pumps = list(pumps)
    try:
        stop_pumps(pumps, timeout_s=timeout_s)
    except StopUnconfirmed:
        pass  # each one is logged, and kept in its transport's stop_error
    except Exception as exc:  # noqa: BLE001 -- the ports must still be closed
        log.critical("stopping the pumps failed: %s", exc)
    stopped = {}
    for pump in pumps:
        name = f"{pump.key} on {pump.port}"
        try:
            stopped[name] = pump.close(check=False, stop=False)  # tried its bound above
        except Exception as exc:  # noqa: BLE001 -- go on closing the other pumps
            log.critical("stopping pump %s failed: %s", name, exc)
            stopped[name] = None
        if pump.stop_error is not None:
            stopped[name] = None
    return stopped


def unconfirmed_stops(pumps) -> list:
    """The :class:`~bellowpair.firmware_host.errors.StopUnconfirmed` of every pump whose stop
    was not confirmed.

    Parameters
    ----------
    pumps : iterable of SerialTransport
    """
    return [p.stop_error for p in pumps if p.stop_error is not None]
