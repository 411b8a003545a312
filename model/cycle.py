"""The host loop's discrete cycle around the law, written once on the backend so that it is
generated into C with the rest (``codegen`` builds ``bp_cycle*`` from these).

One control cycle of the host loop (``firmware_host.loop``), for ``N`` actuators, is:

1. the velocity estimate: the filtered differentiator's update from the position source's
   newest sample (:func:`differentiator_step`; a repeated sample keeps the estimate);
2. each pressure: its reading minus its zero offset, low-passed with the first-order hold
   for the measured period (:func:`lowpass_step`), or passed through;
3. the observer's state advanced over the measured period with the derivative of the
   previous cycle (:func:`observer_step`, forward Euler), then the law;
4. Remark 2's stepper mapping of each flow (the experiments' ``k_U`` form or the
   minimum-jerk ``2 dt`` form, :mod:`.stepper`) to a plunger target;
5. each target rounded to whole steps with the fractional remainder carried
   (:func:`round_to_steps`) and clamped to the board's move per cycle and the firmware's
   limits (:func:`clamp_steps`);
6. the checks: every quantity the law reads inside the validity envelope and every output
   finite (:func:`finite`, :func:`inside`).

Each function here is the same arithmetic, in the same order, as the host's Python
reference (``firmware_host.filters``, ``firmware_host.steps``,
``firmware_host.controllers.EnergyShapingController``), so that the generated cycle gives
the Python path's doubles (the tests compare them on recorded runs).  Positions in m, times
in s, steps as whole numbers held in doubles.
"""

from __future__ import annotations

__all__ = ["LIMITS", "DOUBLE_MAX", "lowpass_step", "differentiator_step", "observer_step",
           "round_to_steps", "clamp_steps", "finite", "inside"]

#: The clamp codes of :func:`clamp_steps`, in order: ``LIMITS[code]`` is the name
#: :class:`firmware_host.steps.StepCommand` gives the limit (None: not clamped).
LIMITS = (None, "max_move", "min_steps", "max_steps")

#: The largest finite double: ``|v| <= DOUBLE_MAX`` is false for an infinity and a NaN.
DOUBLE_MAX = 1.7976931348623157e308


def finite(v, be):
    """1 where ``v`` is finite, else 0 (a NaN compares false)."""
    return be.fabs(v) <= DOUBLE_MAX


def inside(v, low, high, closed: bool, be):
    """1 where ``low < v < high`` (``closed``: ``low <= v <= high``), else 0; NaN is
    outside (:meth:`model.envelope.Bound.contains`)."""
    if closed:
        return (v >= low) * (v <= high)
    return (v > low) * (v < high)


def lowpass_step(u, y, u_prev, dt, tau, be):
    """One step of the first-order low-pass ``tau dy/dt = u - y`` with the first-order hold
    (the input linear between samples), exact for the interval ``dt`` [s]::

        a = exp(-dt / tau),  b = 1 - a = -expm1(-dt / tau)
        y_k = a y_{k-1} + b u_k + (a - b tau / dt) (u_k - u_{k-1})

    (:class:`firmware_host.filters.LowPass`, ``hold="linear"``.)"""
    a = be.exp(-dt / tau)
    b = -be.expm1(-dt / tau)
    y_new = a * y + b * u
    return y_new + (a - b * tau / dt) * (u - u_prev)


def differentiator_step(t, x, t_prev, x_prev, v_prev, tau, be):
    """The velocity estimate after the sample ``(t, x)`` [s, m] that follows ``(t_prev,
    x_prev)``: the difference quotient low-passed with the step hold::

        v = (x - x_prev) / (t - t_prev),  a = exp(-(t - t_prev) / tau)
        xdot_k = a xdot_{k-1} - expm1(-(t - t_prev) / tau) v

    (:class:`firmware_host.filters.FilteredDifferentiator`.)"""
    dt = t - t_prev
    v = (x - x_prev) / dt
    a = be.exp(-dt / tau)
    return a * v_prev - be.expm1(-dt / tau) * v


def observer_step(F_hat, dt, F_hat_dot):
    """Eq. (9) integrated over the measured period ``dt`` [s] by forward Euler, with the
    derivative computed in the previous cycle: ``F_hat_k = F_hat_{k-1} + dt F_hat_dot``."""
    return F_hat + dt * F_hat_dot


def round_to_steps(target_m, steps, steps_per_m, be):
    """The plunger target ``target_m`` [m from step zero] as whole steps from the last
    whole-step target ``steps``, the remainder carried::

        total = target_m steps_per_m - steps,  whole = floor(total + 1/2)
        -> (steps + whole, total - whole in [-1/2, 1/2), steps + total)

    the new target, the remainder and the exact target requested [steps]
    (:meth:`firmware_host.steps.StepAccumulator.to_target`, ``rounding="remainder"``)."""
    total = target_m * steps_per_m - steps
    whole = be.floor(total + 0.5)
    return steps + whole, total - whole, steps + total


def clamp_steps(new, remainder, steps, min_steps, max_steps, max_move, be):
    """``new`` clamped to ``max_move`` steps from ``steps``, then to ``[min_steps,
    max_steps]``; a clamp drops the remainder.  Returns ``(steps, remainder, code)``, the
    code an index of :data:`LIMITS` (the firmware's limits win over the move's)."""
    over = be.fabs(new - steps) > max_move
    moved = be.if_else(over, steps + be.if_else(new > steps, max_move, -max_move), new)
    remainder = be.if_else(over, 0.0, remainder)
    below = moved < min_steps
    above = (1 - below) * (moved > max_steps)
    out = be.if_else(below, min_steps, be.if_else(above, max_steps, moved))
    remainder = be.if_else(below + above, 0.0, remainder)
    code = be.if_else(below, 2.0, be.if_else(above, 3.0, be.if_else(over, 1.0, 0.0)))
    return out, remainder, code
