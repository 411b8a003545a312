"""Where the payload is: the position sources the host loop reads once per cycle.

A source has ``read() -> PositionSample`` and ``close()``.  The sample carries two times:
the source's own timestamp ``t_s`` (a NatNet frame's time, the emulator's physics time),
used for the velocity estimate, and ``received_s``, when the host received it on the loop's
clock, used to detect a stale source.  A source never makes up a value: if it has nothing
(yet), :meth:`read` raises :class:`PositionUnavailable`.

Sources here: :class:`CallablePosition` (wraps a function, e.g. the rig emulator's
position channel).  The OptiTrack/NatNet source is in :mod:`.natnet_source`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol, runtime_checkable

from bellowpair.model.validate import real

__all__ = ["PositionSample", "PositionSource", "PositionError", "PositionUnavailable",
           "CallablePosition"]


class PositionError(RuntimeError):
    """The position source failed (no data, stale data, a malformed frame).

    Parameters
    ----------
    message : str
    source : str
        Which source, e.g. ``"natnet 127.0.0.1:1511"`` or ``"emulator"``.
    """

    def __init__(self, message: str, *, source: str):
        self.source = source
        self.detail = message
        super().__init__(f"position source {source}: {message}")


class PositionUnavailable(PositionError):
    """No position sample has arrived (yet), or the latest is unusable."""


@dataclass(frozen=True)
class PositionSample:
    """One position reading.

    Attributes
    ----------
    t_s : float
        The source's timestamp of the reading [s] (its own origin; strictly increasing from
        frame to frame; a repeated value means the same frame was read again).
    x_m : float
        The payload position x [m] (the model's coordinate: 0 at the start position).
    received_s : float
        When the host received it, on the loop's clock [s].
    frame : int or None
        The source's frame number, if it has one.
    """

    t_s: float
    x_m: float
    received_s: float
    frame: int | None = None

    def __post_init__(self):
        for name in ("t_s", "x_m", "received_s"):
            value = getattr(self, name)
            if type(value) is not float or not math.isfinite(value):  # (the common case:
                object.__setattr__(self, name, real(f"PositionSample.{name}", value))  # fast)


@runtime_checkable
class PositionSource(Protocol):
    """What the host loop needs of a position source."""

    name: str

    def read(self) -> PositionSample:
        """The latest sample, without waiting for a new one (raise PositionUnavailable if
        there is none)."""
        ...

    def close(self) -> None: ...


class CallablePosition:
    """A position source from a function returning ``(t_s, x_m)``.

    Parameters
    ----------
    read_fn : callable
        Returns the source timestamp [s] and the position [m].
    clock : callable
        The loop clock's ``now`` (for ``received_s``).
    name : str
    """

    def __init__(self, read_fn: Callable[[], tuple], clock: Callable[[], float], *,
                 name: str = "emulator"):
        self._read = read_fn
        self._clock = clock
        self.name = name
        self._frame = 0

    def __repr__(self) -> str:
        return f"CallablePosition(name={self.name!r})"

    def read(self) -> PositionSample:
        t_s, x_m = self._read()
        if not (math.isfinite(t_s) and math.isfinite(x_m)):
            raise PositionUnavailable(f"non-finite reading t_s = {t_s!r} s, x = {x_m!r} m",
                                      source=self.name)
        self._frame += 1
        return PositionSample(float(t_s), float(x_m), self._clock(), self._frame)

    def close(self) -> None:
        pass
