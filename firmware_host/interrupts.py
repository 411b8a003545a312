"""Ctrl-C and SIGTERM around the pumps' stop: SIGTERM raised as a KeyboardInterrupt
(:class:`Terminated`), and interrupts deferred where a stop or a log row must not be split.

Its own module so that the transport's discovery and the host loop share it (the loop
re-exports these names)."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading

__all__ = ["Terminated", "install_sigterm", "interrupts_deferred"]

log = logging.getLogger("bellowpair.firmware_host.loop")


@contextlib.contextmanager
def interrupts_deferred(*, reraise: bool = False):
    """Ctrl-C and SIGTERM are noted, not raised, inside the block.

    While the pumps are being stopped (``reraise=False``) the stop is what they ask for, and
    an exception in the middle of it would leave a pump running: they are dropped, with a
    warning.  Around a step that must not be split -- a log row written and counted --
    ``reraise=True`` raises the first of them (KeyboardInterrupt, or :class:`Terminated`)
    once the block is done.  Signal handlers can only be changed in the main thread;
    elsewhere this does nothing."""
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
    """Make SIGTERM raise :class:`Terminated` in the main thread; returns the previous
    handler (restore it with ``signal.signal(signal.SIGTERM, previous)``)."""
    def _raise(signum, frame):
        raise Terminated("SIGTERM")

    return signal.signal(signal.SIGTERM, _raise)
