"""Observer and energy-shaping controller: eqs. (8)-(17) of Section III, written once.

Conventions as in :mod:`bellowpair.model.plant`; ``prm`` additionally carries the gains
``k_p, k_m, k_i, alpha`` (see :data:`~bellowpair.model.params.PARAM_LAYOUT`).  ``F_hat`` is
the observer state (N) and ``x_star`` the setpoint (m).  Functions that differentiate need
``x, p, P1, P2`` (and ``U1, U2`` for the matching equations) to be symbols of ``be``.

The shipped control law is :func:`control_law`: rows 3 and 4 of the matching equations (17)
(open loop (7) = closed loop (13)) solved for ``U1, U2``.  The law as printed in eq. (16) is
:func:`control_law_printed`, kept for reproduction and for the verifier to compare.
"""

from __future__ import annotations

from .backend import matvec, solve_linear
from .plant import areas, dynamics, gradient, hamiltonian, mass, volumes

__all__ = [
    "LAWS",
    "beta",
    "estimation_error",
    "force_estimate",
    "observer_rate",
    "varsigma",
    "desired_hamiltonian",
    "s_matrix",
    "closed_loop",
    "matching_residuals",
    "control_law",
    "control_law_printed",
]

#: The selectable control laws: name -> one-line description.
LAWS = {
    "matching": "rows 3-4 of the matching equations (17) solved for U1, U2 (shipped)",
    "printed": "eq. (16) exactly as printed in the paper (for reproduction)",
}


def beta(p, prm):
    """Eq. (9): the state-dependent part of the force estimate, ``beta = -alpha p``, N."""
    return -prm.alpha * p


def estimation_error(F_hat, p, F, prm):
    """Eq. (8): ``zeta = F_hat + beta - F``, N."""
    return F_hat + beta(p, prm) - F


def force_estimate(F_hat, p, prm):
    """The force estimate ``F_tilde = F_hat + beta`` (Section III-A), N."""
    return F_hat + beta(p, prm)


def observer_rate(x, p, P1, P2, F_hat, prm, be):
    """Eq. (9): ``dF_hat/dt``, N/s.  ``x, p, P1, P2`` must be symbols."""
    dxH, dpH, dP1H, dP2H = gradient(hamiltonian(x, p, P1, P2, prm, be), [x, p, P1, P2], be)
    V1, V2 = volumes(x, prm, be)
    A1, A2 = areas(x, prm, be)
    b = beta(p, prm)
    return (prm.alpha * (-dxH - prm.R * dpH + prm.Gamma0 * A1 / V1 * dP1H)
            + prm.alpha * (prm.Gamma0 * A2 / V2 * dP2H - F_hat - b))


def varsigma(x, P1, P2, F_hat, x_star, prm, be):
    """Eq. (14): ``varsigma = P1 A1 + P2 A2 - F_hat + k_p k_m (x - x*)``, N."""
    A1, A2 = areas(x, prm, be)
    return P1 * A1 + P2 * A2 - F_hat + prm.k_p * prm.k_m * (x - x_star)


def desired_hamiltonian(x, p, P1, P2, F_hat, x_star, prm, be):
    """``H_d = p^2/(2 M_d) + Omega_d + varsigma^2/2`` with ``M_d = k_m M`` (Section III-B), J."""
    M_d = prm.k_m * mass(x, prm, be)
    Omega_d = prm.k_p * (x_star - x) ** 2 / 2
    s = varsigma(x, P1, P2, F_hat, x_star, prm, be)
    return p ** 2 / (2 * M_d) + Omega_d + s ** 2 / 2


def s_matrix(x, P1, P2, F_hat, x_star, prm, be):
    """Eq. (15) placed in the matrix of eq. (13) (4 x 4 nested lists, order x, p, P1, P2).

    ``x, P1, P2`` must be symbols.
    """
    s = varsigma(x, P1, P2, F_hat, x_star, prm, be)
    ds_dx, ds_dP1, ds_dP2 = gradient(s, [x, P1, P2], be)
    M = mass(x, prm, be)
    S12 = prm.k_m
    S13 = S14 = 0
    S22 = prm.k_m * prm.R - prm.alpha * prm.k_m * M
    S23 = (1 + prm.k_m * ds_dx) / (2 * ds_dP1)
    S24 = (1 + prm.k_m * ds_dx) / (2 * ds_dP2)
    S33 = prm.k_i / ds_dP1 ** 2
    S44 = prm.k_i / ds_dP2 ** 2
    return [
        [0, S12, S13, S14],
        [-S12, -S22, S23, S24],
        [-S13, -S23, -S33, 0],
        [-S14, -S24, 0, -S44],
    ]


def closed_loop(x, p, P1, P2, F_hat, x_star, zeta, prm, be):
    """Eq. (13) as printed: ``S grad H_d - (0, zeta, 0, 0)``.

    ``x, p, P1, P2`` must be symbols; ``F_hat`` is held fixed in the gradient, as in (13).
    """
    H_d = desired_hamiltonian(x, p, P1, P2, F_hat, x_star, prm, be)
    flow = matvec(s_matrix(x, P1, P2, F_hat, x_star, prm, be),
                  gradient(H_d, [x, p, P1, P2], be))
    return [f - z for f, z in zip(flow, [0, zeta, 0, 0])]


def matching_residuals(x, p, P1, P2, F_hat, x_star, U1, U2, F, prm, be):
    """Eq. (17) as residuals: open loop (7) minus closed loop (13), row by row.

    The estimation error in (13) is eq. (8), ``zeta = F_hat + beta - F``.
    """
    open_loop = dynamics(x, p, P1, P2, U1, U2, F, prm, be)
    closed = closed_loop(x, p, P1, P2, F_hat, x_star, estimation_error(F_hat, p, F, prm),
                         prm, be)
    return [o - c for o, c in zip(open_loop, closed)]


def control_law(x, p, P1, P2, F_hat, x_star, prm, be):
    """The shipped law: rows 3 and 4 of eq. (17) solved for ``(U1, U2)``, m^3/s.

    Each row is affine in its own flow rate and free of the other one and of the unknown
    force ``F``; :func:`~bellowpair.model.backend.solve_linear` checks the affinity.
    """
    U1, U2, F = be.sym("U1"), be.sym("U2"), be.sym("F")
    res = matching_residuals(x, p, P1, P2, F_hat, x_star, U1, U2, F, prm, be)
    for row, other in ((res[2], U2), (res[3], U1)):
        if be.depends_on(row, other) or be.depends_on(row, F):
            raise ValueError("matching rows 3-4 must involve only their own flow rate")
    return solve_linear(res[2], U1, be), solve_linear(res[3], U2, be)


def control_law_printed(x, p, P1, P2, F_hat, x_star, prm, be):
    """Eq. (16) exactly as printed, m^3/s.  ``x`` must be a symbol."""
    V1, V2 = volumes(x, prm, be)
    A1, A2 = areas(x, prm, be)
    M = mass(x, prm, be)
    s = varsigma(x, P1, P2, F_hat, x_star, prm, be)
    ds_dx = be.diff(s, x)
    U1 = A1 * p / M - V1 / prm.Gamma0 * ((1 + prm.k_m * ds_dx) / (2 * A1) * p / M
                                         + prm.k_i / A1 * s)
    U2 = A2 * p / M - V2 / prm.Gamma0 * ((1 + prm.k_m * ds_dx) / (2 * A2) * p / M
                                         + prm.k_i / A2 * s)
    return U1, U2
