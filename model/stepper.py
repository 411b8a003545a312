"""Remark 2: from a flow rate ``U`` to the next stepper (plunger) target.

A syringe of cross-section ``S`` (m^2) whose plunger follows ``x_s(t)`` delivers
``U = S dx_s/dt``.  With a minimum-jerk trajectory of duration ``T_f`` from ``x_s0`` to
``x_s*``, the target ``x_s*`` that delivers ``U`` at time ``t`` is solved from that relation
here (by differentiation of the trajectory), not transcribed.  Positions in m, times in s,
flow rates in m^3/s.
"""

from __future__ import annotations

from .backend import solve_linear

__all__ = [
    "min_jerk_shape",
    "min_jerk_shape_printed",
    "min_jerk_position",
    "stepper_target",
    "stepper_target_printed",
    "stepper_target_2dt_printed",
    "stepper_target_gain",
]


def min_jerk_shape(tau, be):
    """The minimum-jerk shape ``10 tau^3 - 15 tau^4 + 6 tau^5`` (zero velocity and
    acceleration at both ends).

    The paper prints ``6 t^6/T_f^6`` as the last term; its own ``x_s*`` formula follows from
    the ``tau^5`` form used here (see :func:`min_jerk_shape_printed`).
    """
    return 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 5


def min_jerk_shape_printed(tau, be):
    """The trajectory shape exactly as printed in Remark 2: ``10 tau^3 - 15 tau^4 + 6 tau^6``."""
    return 10 * tau ** 3 - 15 * tau ** 4 + 6 * tau ** 6


def min_jerk_position(t, x_s0, x_s_star, T_f, be, shape=min_jerk_shape):
    """Remark 2: ``x_s(t) = x_s0 + (x_s* - x_s0) shape(t/T_f)``, m."""
    return x_s0 + (x_s_star - x_s0) * shape(t / T_f, be)


def stepper_target(U, x_s0, t, T_f, S, be, shape=min_jerk_shape):
    """The target ``x_s*`` whose trajectory delivers flow ``U`` at time ``t`` (0 < t < T_f), m.

    Solved from ``S d/dt x_s(t) = U``; a digital controller uses ``t = dt`` (Remark 2).
    """
    tt, target = be.sym("t"), be.sym("x_s_star")
    velocity = be.diff(min_jerk_position(tt, x_s0, target, T_f, be, shape), tt)
    return solve_linear(S * be.substitute(velocity, tt, t) - U, target, be)


def stepper_target_printed(U, x_s0, t, T_f, S):
    """Remark 2 as printed: ``x_s* = x_s0 + U T_f^5 / (30 t^2 S (T_f - t)^2)``, m."""
    return x_s0 + U * T_f ** 5 / (30 * t ** 2 * S * (T_f - t) ** 2)


def stepper_target_2dt_printed(U, x_s0, dt, S):
    """Remark 2's special case as printed, ``T_f = 2 dt``: ``x_s0 + 32 U dt/(30 S)``, m."""
    return x_s0 + 32 * U * dt / (30 * S)


def stepper_target_gain(U, x_s0, k_U, dt, S, be):
    """The experiments' form, ``x_s* = x_s0 + U k_U`` (Section IV-B), m.

    As in the rig's host code, ``k_U`` is a dimensionless gain on Remark 2's increment for
    ``t = dt, T_f = 2 dt``; the paper's printed ``k_U`` (s/m^2) equals this ``k_U`` times
    ``32 dt/(30 S)``.
    """
    return x_s0 + k_U * stepper_target(U, 0, dt, 2 * dt, S, be)
