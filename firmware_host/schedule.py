"""The setpoint ``x*`` over time: a constant, or a schedule of breakpoints.

A :class:`SetpointSchedule` is a list of breakpoints ``(t_s, x_star_m)`` -- from ``t_s`` on,
the setpoint is ``x_star_m`` -- starting at ``t_s = 0`` (the start of the run), piecewise
constant, or with a linear ramp of ``ramp_s`` seconds from the previous value at each
breakpoint.  The paper's Fig. 6 moves ``x*`` to both sides of the start, e.g.
``"0:0.001,30:-0.001,60:0"`` (seconds:metres).

:meth:`SetpointSchedule.validate` checks every breakpoint against the actuator stroke (the
model's open interval ``-x0 < x < x_M - x0``, optionally less a margin from each end) so that
a bad schedule is refused before anything moves.  Ramps interpolate between breakpoints, so
checking the breakpoints checks every value the schedule takes.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import InitVar, KW_ONLY, dataclass

from bellowpair.model.envelope import Bound, Envelope
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import is_real, real

__all__ = ["SetpointSchedule", "SYNTAX"]

#: The text form, for messages and help.
SYNTAX = ("a number of metres (a constant x*), or comma-separated t_s:x_star_m breakpoints "
          "in seconds:metres starting at t_s = 0, e.g. '0:0.001,30:-0.001,60:0'")


def _number(text: str) -> float:
    value = float(text)  # ValueError for bad syntax
    if not math.isfinite(value):
        raise ValueError("not a finite number")
    return value


@dataclass(frozen=True)
class SetpointSchedule:
    """Setpoint breakpoints ``(t_s, x_star_m)``, piecewise constant or with linear ramps.

    Parameters
    ----------
    breakpoints : sequence of (float, float)
        ``(t_s, x_star_m)`` pairs [s, m]: finite, the first at ``t_s = 0``, times strictly
        increasing.  Stored as a tuple of float pairs.
    ramp_s : float
        Duration of the linear ramp that starts at each breakpoint after the first, from the
        previous value to the breakpoint's [s]; 0 (default): steps.  At most the shortest
        gap between two breakpoints, so every ramp ends before the next one starts.
    name, ramp_name : str, keyword only
        What errors call the schedule and its ramp (not stored): ``"setpoint schedule"``
        (a breakpoint is ``"setpoint schedule, breakpoint 2 t_s"``) and ``"setpoint
        ramp_s"``; a rig file's loader passes its keys.

    Raises
    ------
    ParameterError
        An empty schedule, a non-finite value, a first breakpoint not at 0, times that do not
        increase, or a ramp that is negative or longer than a gap; the message names the
        breakpoint (counted from 1).
    """

    breakpoints: tuple
    ramp_s: float = 0.0
    _: KW_ONLY
    name: InitVar[str] = "setpoint schedule"
    ramp_name: InitVar[str] = "setpoint ramp_s"

    def __post_init__(self, name: str, ramp_name: str):
        try:
            points = tuple(tuple(p) for p in self.breakpoints)
        except TypeError:
            raise ParameterError(name, self.breakpoints,
                                 "a sequence of (t_s, x_star_m) pairs") from None
        if not points:
            raise ParameterError(name, self.breakpoints, "at least one (t_s, x_star_m) pair")
        clean = []
        for i, p in enumerate(points, 1):
            if len(p) != 2:
                raise ParameterError(f"{name}, breakpoint {i}", p, "a (t_s, x_star_m) pair")
            t = real(f"{name}, breakpoint {i} t_s", p[0], allowed="[s]")
            x = real(f"{name}, breakpoint {i} x_star_m", p[1], allowed="[m]")
            if i == 1 and t != 0:
                raise ParameterError(f"{name}, breakpoint 1 t_s", p[0],
                                     "0 s (the schedule must say x* from the start of the run)")
            if clean and not t > clean[-1][0]:
                raise ParameterError(f"{name}, breakpoint {i} t_s", p[0],
                                     f"a time after breakpoint {i - 1}'s t_s = "
                                     f"{clean[-1][0]!r} s (times must increase strictly)")
            clean.append((t, x))
        object.__setattr__(self, "breakpoints", tuple(clean))
        object.__setattr__(self, "ramp_s", real(ramp_name, self.ramp_s, lambda v: v >= 0,
                                                ">= 0 s"))
        for i in range(1, len(clean)):
            gap = clean[i][0] - clean[i - 1][0]
            if self.ramp_s > gap:
                raise ParameterError(ramp_name, self.ramp_s,
                                     f"<= {gap!r} s, the gap between breakpoints {i} and "
                                     f"{i + 1} (a ramp must end before the next begins)")
        object.__setattr__(self, "_times", tuple(t for t, _ in clean))

    # ---------------------------------------------------------------- construction

    @classmethod
    def constant(cls, x_star_m: float) -> "SetpointSchedule":
        """The constant setpoint ``x_star_m`` [m]."""
        return cls(((0.0, x_star_m),))

    @classmethod
    def parse(cls, text: str, *, ramp_s: float = 0.0, name: str = "setpoint schedule",
              ramp_name: str = "setpoint ramp_s") -> "SetpointSchedule":
        """From text: ``"0.001"`` (a constant, m) or ``"0:0.001,30:-0.001,60:0"``
        (``t_s:x_star_m`` breakpoints, seconds:metres; spaces allowed around items).

        Raises
        ------
        ParameterError
            Bad syntax (the message names the item and says the syntax), or a schedule
            :class:`SetpointSchedule` refuses (``name`` and ``ramp_name`` as there).
        """
        names = dict(ramp_s=ramp_s, name=name, ramp_name=ramp_name)
        if not isinstance(text, str):
            raise ParameterError(name, text, f"a string: {SYNTAX}")
        stripped = text.strip()
        if not stripped:
            raise ParameterError(name, text, f"{SYNTAX} (got an empty string)")
        if ":" not in stripped and "," not in stripped:
            try:
                constant = _number(stripped)
            except ValueError:
                raise ParameterError(name, text,
                                     f"{SYNTAX} ({stripped!r} is not a finite number)") from None
            return cls(((0.0, constant),), **names)
        points = []
        for i, item in enumerate(stripped.split(","), 1):
            fields = item.split(":")
            if len(fields) != 2:
                problem = ("is empty" if not item.strip()
                           else "is not one t_s:x_star_m pair")
                raise ParameterError(name, text,
                                     f"{SYNTAX} (item {i}, {item.strip()!r}, {problem})")
            try:
                t = _number(fields[0])
            except ValueError:
                raise ParameterError(name, text,
                                     f"{SYNTAX} (item {i}, {item.strip()!r}: the time "
                                     f"{fields[0].strip()!r} is not a finite number of "
                                     "seconds)") from None
            try:
                x = _number(fields[1])
            except ValueError:
                raise ParameterError(name, text,
                                     f"{SYNTAX} (item {i}, {item.strip()!r}: the setpoint "
                                     f"{fields[1].strip()!r} is not a finite number of "
                                     "metres)") from None
            points.append((t, x))
        return cls(tuple(points), **names)

    @classmethod
    def from_value(cls, value, *, ramp_s: float = 0.0, name: str = "setpoint schedule",
                   ramp_name: str = "setpoint ramp_s") -> "SetpointSchedule":
        """From a TOML value: a number (constant, m), a string (:meth:`parse`) or an array of
        ``[t_s, x_star_m]`` pairs (``name`` and ``ramp_name`` as for the class)."""
        names = dict(ramp_s=ramp_s, name=name, ramp_name=ramp_name)
        if is_real(value):
            return cls(((0.0, value),), **names)
        if isinstance(value, str):
            return cls.parse(value, **names)
        if isinstance(value, (list, tuple)):
            return cls(tuple(value), **names)
        raise ParameterError(name, value,
                             f"{SYNTAX}, or an array of [t_s, x_star_m] pairs")

    # ---------------------------------------------------------------- use

    def __str__(self) -> str:
        """The text form (:meth:`parse` reads it back to an equal schedule)."""
        return ",".join(f"{t!r}:{x!r}" for t, x in self.breakpoints)

    @property
    def is_constant(self) -> bool:
        return len(self.breakpoints) == 1

    @property
    def times_s(self) -> tuple:
        """The breakpoints' times [s]."""
        return self._times

    @property
    def values_m(self) -> tuple:
        """The breakpoints' setpoints [m]."""
        return tuple(x for _, x in self.breakpoints)

    @property
    def end_s(self) -> float:
        """When the setpoint last changes [s] (the last breakpoint plus its ramp)."""
        return self._times[-1] + (self.ramp_s if len(self._times) > 1 else 0.0)

    def at(self, t_s: float) -> float:
        """The setpoint at ``t_s`` [s] since the start of the run, in m.

        Raises
        ------
        ParameterError
            ``t_s`` negative or not finite.
        """
        if not (type(t_s) is float and 0.0 <= t_s < math.inf):  # (the loop's: a float)
            t_s = real("setpoint time t_s", t_s, lambda t: t >= 0, ">= 0 s since the start")
        i = bisect.bisect_right(self._times, t_s) - 1
        t_i, x_i = self.breakpoints[i]
        if i > 0 and t_s < t_i + self.ramp_s:
            x_prev = self.breakpoints[i - 1][1]
            return x_prev + (x_i - x_prev) * (t_s - t_i) / self.ramp_s
        return x_i

    def validate(self, stroke: Envelope | Bound, margin_m: float = 0.0, *,
                 name: str = "setpoint schedule",
                 margin_name: str = "setpoint margin_m") -> "SetpointSchedule":
        """Check every breakpoint against the stroke; return ``self``.

        Parameters
        ----------
        stroke : Envelope or Bound
            The model's validity envelope (its ``x`` bound is used) or a position bound [m].
        margin_m : float
            Distance to keep from each end [m], >= 0.  With 0 the allowed interval is the
            stroke itself (open, as the envelope); with a margin ``m`` it is
            ``[low + m, high - m]``.
        name, margin_name : str
            What errors call the schedule and the margin.

        Raises
        ------
        ParameterError
            A breakpoint outside the allowed interval: the message names the breakpoint, its
            value and the interval (and the stroke and margin it comes from).
        """
        bound = stroke.x if isinstance(stroke, Envelope) else stroke
        if not isinstance(bound, Bound):
            raise ParameterError("setpoint stroke", stroke,
                                 "a bellowpair.model.Envelope or Bound [m]")
        margin_m = real(margin_name, margin_m, lambda m: m >= 0, ">= 0 m")
        low, high = bound.low + margin_m, bound.high - margin_m
        if margin_m > 0:
            allowed = Bound(low, high, bound.unit, True, True)
            where = (f"the stroke ({bound.low!r}, {bound.high!r}) {bound.unit} less a margin "
                     f"of {margin_m!r} m at each end")
        else:
            allowed, where = bound, "the stroke"
        if not low < high:
            raise ParameterError(margin_name, margin_m,
                                 f"< {(bound.high - bound.low) / 2!r} m, half of the stroke "
                                 f"({bound.low!r}, {bound.high!r}) {bound.unit}")
        lo_br = "[" if allowed.low_closed else "("
        hi_br = "]" if allowed.high_closed else ")"
        for i, (t, x) in enumerate(self.breakpoints, 1):
            if not allowed.contains(x):
                raise ParameterError(
                    f"{name}, breakpoint {i} (t_s = {t!r} s) x_star_m", x,
                    f"a setpoint in {lo_br}{allowed.low!r}, {allowed.high!r}{hi_br} "
                    f"{allowed.unit} ({where})")
        return self
