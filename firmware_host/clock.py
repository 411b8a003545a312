"""The host loop's clock: what "now" is and how to wait for a later time.

The loop never calls :func:`time.monotonic` or :func:`time.sleep` itself; it is given a
:class:`Clock`.  :class:`MonotonicClock` is real time (the rig, the pty emulator);
a simulated clock (the in-process emulator) advances the emulated world instead of sleeping,
so the same loop code runs faster than real time.
"""

from __future__ import annotations

import math
import time
from typing import Protocol, runtime_checkable

__all__ = ["Clock", "MonotonicClock", "as_clock"]


@runtime_checkable
class Clock(Protocol):
    """Seconds on a monotonic time base, and a bounded wait.

    Methods
    -------
    now() -> float
        The current time [s] (any origin; never decreases).
    sleep_until(t_s: float) -> None
        Return at (or just after) time ``t_s`` [s]; at once if ``t_s`` has passed.
    """

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class MonotonicClock:
    """Real time: :func:`time.monotonic` and :func:`time.sleep`."""

    def __repr__(self) -> str:
        return "MonotonicClock()"

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        if not math.isfinite(t_s):
            raise ValueError(f"sleep_until t_s = {t_s!r}: expected a finite time in s")
        delay = t_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)


def as_clock(clock: "Clock | None") -> "Clock":
    """``clock``, or real time (:class:`MonotonicClock`) for None; a ``TypeError`` for
    anything that is not a :class:`Clock`."""
    if clock is None:
        return MonotonicClock()
    if not isinstance(clock, Clock):
        raise TypeError(f"clock must be a Clock (now() and sleep_until(t_s)), got {clock!r}")
    return clock
