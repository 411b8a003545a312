"""From plunger targets in metres to the whole step targets a pump firmware accepts.

Remark 2 gives the next plunger target ``x_s*`` as a real number of metres; the firmware takes
an integer step count (``S<n>``), clamps it to ``[min_steps, max_steps]`` and moves there.
:class:`StepAccumulator` does the conversion without losing what does not fit in a whole step:

``rounding="remainder"`` (default)
    The commanded position is kept as a whole step count plus a fractional remainder in
    ``[-0.5, 0.5)`` steps.  Each cycle the increment (in steps) is added to the remainder,
    the nearest whole number of steps is taken out of it and sent, and the rest is carried to
    the next cycle.  So the steps sent always equal the *sum* of the requested increments,
    rounded once: a constant 0.3 step per cycle gives 3 steps every 10 cycles, for ever, and
    no request is lost however small.  :attr:`StepAccumulator.position_m` is the unrounded
    commanded position, the ``x_s0`` for the next Remark 2 step.

``rounding="legacy"``
    The experiments' host: each increment on its own, ``|n| <= 0.1`` step dropped, else
    rounded away from zero to a whole number of steps (``sign(n) ceil(|n|)``, so at least
    one), nothing carried.  Increments of 0.1-1 step become a whole step (0.3 step per cycle
    runs 3.3 times too fast), and those of at most 0.1 step are lost (a deadband: a slow
    flow request is never delivered).  Kept to reproduce that host, not to use.

Clamping to ``[min_steps, max_steps]`` is reported on every command
(:attr:`StepCommand.limit`), and so is clamping to ``max_move_steps`` from the previous
target: the move the board really makes between two commands (the newer firmware: ~62 steps
per tick), so that no command plans a move the board cannot make in one cycle without saying
so.  A clamped command also discards the remainder: the commanded position is then the
limit itself, so requests beyond a stroke end, or faster than the board, do not wind up.

Positions are measured from the firmware's step zero (the end of calibration), in metres
(``steps / steps_per_m``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import choice, integer, real

__all__ = ["StepCommand", "StepAccumulator", "ROUNDINGS", "LEGACY_DEADBAND_STEPS"]

#: The rounding rules of :class:`StepAccumulator`.
ROUNDINGS = ("remainder", "legacy")
#: The experiments' host dropped increments of at most this many steps.
LEGACY_DEADBAND_STEPS = 0.1


@dataclass(frozen=True)
class StepCommand:
    """One cycle's step target.

    Attributes
    ----------
    steps : int
        The whole-step target to send, in ``[min_steps, max_steps]``.
    requested_steps : float
        The target asked for, in steps, before clamping (for ``"remainder"``: the exact
        continuous target; for ``"legacy"``: the previous target plus the rounded increment).
    remainder_steps : float
        What is carried to the next cycle [steps], in ``[-0.5, 0.5)``; 0 after clamping and
        always 0 for ``"legacy"``.
    limit : {None, "min_steps", "max_steps", "max_move"}
        Which limit clamped the target, if any.
    """

    steps: int
    requested_steps: float
    remainder_steps: float
    limit: str | None

    @property
    def clamped(self) -> bool:
        """The target was clamped to ``min_steps`` or ``max_steps``."""
        return self.limit is not None


class StepAccumulator:
    """Whole step targets from plunger targets, carrying the fractional remainder.

    Parameters
    ----------
    steps_per_m : float
        Steps per metre of plunger travel (e.g. 400 steps/mm = 4e5 steps/m), > 0.
    min_steps, max_steps : int
        The targets the firmware accepts (``0 <= min_steps <= max_steps``); others are
        clamped, and the clamping reported.
    initial_steps : int
        The step count the accumulator starts from (0: the firmware zeroes its count at the
        end of calibration).  It may lie below ``min_steps``; commands never do.
    rounding : {"remainder", "legacy"}
        See the module docstring.
    max_move_steps : int, optional
        The largest change of target from one command to the next [steps], >= 1; None:
        unlimited.

    Attributes
    ----------
    steps : int
        The last whole-step target (``initial_steps`` before the first command).
    remainder_steps : float
        The fraction carried to the next command [steps].
    clamp_count : int
        Commands clamped so far.
    """

    def __init__(self, steps_per_m: float, min_steps: int, max_steps: int, *,
                 initial_steps: int = 0, rounding: str = "remainder",
                 max_move_steps: int | None = None):
        self.steps_per_m = real("StepAccumulator.steps_per_m", steps_per_m, lambda v: v > 0,
                                "> 0 steps/m")
        self.min_steps = integer("StepAccumulator.min_steps", min_steps,
                                 allowed="(a number of steps)")
        self.max_steps = integer("StepAccumulator.max_steps", max_steps,
                                 allowed="(a number of steps)")
        if self.min_steps < 0:
            raise ParameterError("StepAccumulator.min_steps", self.min_steps, ">= 0 steps")
        if self.max_steps < self.min_steps:
            raise ParameterError("StepAccumulator.max_steps", self.max_steps,
                                 f">= min_steps = {self.min_steps} steps")
        self.rounding = choice("StepAccumulator.rounding", rounding, ROUNDINGS)
        if max_move_steps is not None:
            max_move_steps = integer("StepAccumulator.max_move_steps", max_move_steps,
                                     allowed="(a number of steps), or None")
            if max_move_steps < 1:
                raise ParameterError("StepAccumulator.max_move_steps", max_move_steps,
                                     ">= 1 step, or None")
        self.max_move_steps = max_move_steps
        self.clamp_count = 0
        self.reset(initial_steps)

    def __repr__(self) -> str:
        return (f"StepAccumulator(steps_per_m={self.steps_per_m!r}, min_steps={self.min_steps}, "
                f"max_steps={self.max_steps}, rounding={self.rounding!r}, steps={self.steps}, "
                f"remainder_steps={self.remainder_steps!r})")

    def reset(self, steps: int) -> None:
        """Start again from the whole step count ``steps`` (remainder 0), e.g. the count a
        pump reported; ``0 <= steps <= max_steps``."""
        steps = integer("StepAccumulator steps", steps, allowed="(a number of steps)")
        if not 0 <= steps <= self.max_steps:
            raise ParameterError("StepAccumulator steps", steps,
                                 f"a step count in [0, max_steps = {self.max_steps}]")
        self.steps = steps
        self.remainder_steps = 0.0

    @property
    def position_m(self) -> float:
        """The commanded plunger position, remainder included [m]: the ``x_s0`` of the next
        Remark 2 step (for ``"legacy"``, the whole-step target)."""
        return (self.steps + self.remainder_steps) / self.steps_per_m

    def advance(self, increment_m: float) -> StepCommand:
        """Move the target by ``increment_m`` [m] of plunger travel; the next command.

        Raises
        ------
        ParameterError
            A non-finite increment (nothing changes).
        """
        n = real("plunger increment_m", increment_m, allowed="(an increment in m)") \
            * self.steps_per_m
        if self.rounding == "legacy":
            return self._legacy(n)
        return self._carry(self.remainder_steps + n)

    def to_target(self, target_m: float) -> StepCommand:
        """Move the target to the plunger position ``target_m`` [m]; the next command.

        For ``"remainder"`` this is ``target_m`` rounded once to the nearest step (the
        remainder is the rounding error); for ``"legacy"`` the legacy rounding of the
        increment from the last whole-step target.

        Raises
        ------
        ParameterError
            A non-finite target (nothing changes).
        """
        exact = real("plunger target_m", target_m, allowed="(a plunger position in m)") \
            * self.steps_per_m
        if not math.isfinite(exact):
            raise ParameterError("plunger target_m", target_m, "a plunger position whose step "
                                 "count is finite")
        if self.rounding == "legacy":
            return self._legacy(exact - self.steps)
        return self._carry(exact - self.steps)

    def _carry(self, total: float) -> StepCommand:
        """``total``: the target relative to :attr:`steps`, in steps (remainder included)."""
        if not math.isfinite(total):
            raise ParameterError("plunger increment in steps", total, "a finite step count")
        whole = math.floor(total + 0.5)  # nearest, halves up: remainder in [-0.5, 0.5)
        return self._commit(self.steps + whole, total - whole, self.steps + total)

    def _legacy(self, n: float) -> StepCommand:
        if not math.isfinite(n):
            raise ParameterError("plunger increment in steps", n, "a finite step count")
        whole = 0 if abs(n) <= LEGACY_DEADBAND_STEPS else int(math.copysign(math.ceil(abs(n)), n))
        return self._commit(self.steps + whole, 0.0, float(self.steps + whole))

    def _commit(self, steps: int, remainder: float, requested: float) -> StepCommand:
        limit = None
        move = self.max_move_steps
        if move is not None and abs(steps - self.steps) > move:
            steps, remainder, limit = self.steps + (move if steps > self.steps else -move), \
                0.0, "max_move"
        if steps < self.min_steps:
            steps, remainder, limit = self.min_steps, 0.0, "min_steps"
        elif steps > self.max_steps:
            steps, remainder, limit = self.max_steps, 0.0, "max_steps"
        if limit is not None:
            self.clamp_count += 1
        self.steps, self.remainder_steps = int(steps), float(remainder)
        return StepCommand(steps=self.steps, requested_steps=requested,
                           remainder_steps=self.remainder_steps, limit=limit)
