"""Observer and energy-shaping controller: eqs. (8)-(17) of Section III, written once.

Conventions as in :mod:`bellowpair.model.plant`; ``prm`` additionally carries the gains
``k_p, k_m, k_i, alpha`` (see :data:`~bellowpair.model.params.PARAM_LAYOUT`).  ``F_hat`` is
the observer state (N) and ``x_star`` the setpoint (m).  Functions that differentiate need
``x, p, P1, P2`` (and ``U1, U2`` for the matching equations) to be symbols of ``be``.

Three control laws, all derived here except the printed one (see :data:`LAWS`):

- :func:`control_law_matching`: rows 3 and 4 of the matching equations (17) (open loop (7) =
  closed loop (13) as printed) solved for ``U1, U2``;
- :func:`control_law` (shipped): the same rows solved against :func:`closed_loop`, eq. (13)
  with the corrections the verifier finds necessary for Lemma 1 and Proposition 2;
- :func:`control_law_printed`: eq. (16) exactly as printed, kept for reproduction.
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
    "closed_loop_printed",
    "matching_residuals",
    "control_law",
    "control_law_matching",
    "control_law_printed",
    "lyapunov_function",
    "lyapunov_state",
    "theta_printed",
    "theta_shipped",
    "theta_time_varying",
]

#: The selectable control laws: name -> one-line description.
LAWS = {
    "shipped": "solved from the corrected closed loop (observer feed-forward); default",
    "matching": "rows 3-4 of the matching equations (17) as printed, solved for U1, U2",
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


def closed_loop_printed(x, p, P1, P2, F_hat, x_star, zeta, prm, be):
    """Eq. (13) exactly as printed: ``S grad H_d - (0, zeta, 0, 0)``.

    ``x, p, P1, P2`` must be symbols; ``F_hat`` is held fixed in the gradient, as in (13).
    """
    H_d = desired_hamiltonian(x, p, P1, P2, F_hat, x_star, prm, be)
    flow = matvec(s_matrix(x, P1, P2, F_hat, x_star, prm, be),
                  gradient(H_d, [x, p, P1, P2], be))
    return [f - z for f, z in zip(flow, [0, zeta, 0, 0])]


def closed_loop(x, p, P1, P2, F_hat, x_star, zeta, F_hat_dot, prm, be):
    """The closed loop the shipped law produces: eq. (13) with two corrections.

    - ``+zeta`` in row 2: with ``zeta = F_hat + beta - F`` (eq. 8) the open loop's ``-F`` is
      ``-F_hat - beta + zeta``, so (13)'s ``-zeta`` has the wrong sign.
    - ``+F_hat_dot / (2 dvarsigma/dP_j)`` in rows 3-4: ``H_d`` depends on the observer state
      through ``varsigma``, so ``dH_d/dt`` contains ``-varsigma dF_hat/dt``, which (13) leaves
      out; these terms cancel it, so that Proposition 2's Lyapunov identity holds with
      ``F_hat`` evolving.
    """
    H_d = desired_hamiltonian(x, p, P1, P2, F_hat, x_star, prm, be)
    s = varsigma(x, P1, P2, F_hat, x_star, prm, be)
    ds_dP1, ds_dP2 = gradient(s, [P1, P2], be)
    flow = matvec(s_matrix(x, P1, P2, F_hat, x_star, prm, be),
                  gradient(H_d, [x, p, P1, P2], be))
    extra = [0, zeta, F_hat_dot / (2 * ds_dP1), F_hat_dot / (2 * ds_dP2)]
    return [f + e for f, e in zip(flow, extra)]


def matching_residuals(x, p, P1, P2, F_hat, x_star, U1, U2, F, prm, be, form="printed"):
    """Open loop (7) minus closed loop, row by row: eq. (17) as residuals.

    ``form="printed"`` compares with eq. (13) as printed (that is eq. (17));
    ``form="shipped"`` with :func:`closed_loop`.  The estimation error is eq. (8),
    ``zeta = F_hat + beta - F``.
    """
    open_loop = dynamics(x, p, P1, P2, U1, U2, F, prm, be)
    zeta = estimation_error(F_hat, p, F, prm)
    if form == "printed":
        closed = closed_loop_printed(x, p, P1, P2, F_hat, x_star, zeta, prm, be)
    elif form == "shipped":
        closed = closed_loop(x, p, P1, P2, F_hat, x_star, zeta,
                             observer_rate(x, p, P1, P2, F_hat, prm, be), prm, be)
    else:
        raise ValueError(f"form = {form!r} is not known: expected 'printed' or 'shipped'")
    return [o - c for o, c in zip(open_loop, closed)]


def _solve_rows_3_4(x, p, P1, P2, F_hat, x_star, prm, be, form):
    U1, U2, F = be.sym("U1"), be.sym("U2"), be.sym("F")
    res = matching_residuals(x, p, P1, P2, F_hat, x_star, U1, U2, F, prm, be, form)
    for row, other in ((res[2], U2), (res[3], U1)):
        if be.depends_on(row, other) or be.depends_on(row, F):
            raise ValueError("matching rows 3-4 must involve only their own flow rate")
    return solve_linear(res[2], U1, be), solve_linear(res[3], U2, be)


def control_law(x, p, P1, P2, F_hat, x_star, prm, be):
    """The shipped law: rows 3-4 of open loop (7) = :func:`closed_loop`, solved for U1, U2.

    It is the law of :func:`control_law_matching` plus ``V_j/Gamma0 * dF_hat/dt / (2 A_j)``:
    feed-forward of the observer, so the pressures follow the force estimate.  m^3/s.
    """
    return _solve_rows_3_4(x, p, P1, P2, F_hat, x_star, prm, be, "shipped")


def control_law_matching(x, p, P1, P2, F_hat, x_star, prm, be):
    """Rows 3-4 of the matching equations (17), as printed, solved for ``(U1, U2)``, m^3/s.

    Each row is affine in its own flow rate and free of the other one and of the unknown
    force ``F``; :func:`~bellowpair.model.backend.solve_linear` checks the affinity.
    """
    return _solve_rows_3_4(x, p, P1, P2, F_hat, x_star, prm, be, "printed")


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


def lyapunov_function(x, p, P1, P2, F_hat, x_star, F, prm, be):
    """Proposition 2's ``Psi = H_d + Upsilon`` with ``Upsilon = zeta^2/2`` (eq. (12)), J."""
    zeta = estimation_error(F_hat, p, F, prm)
    return desired_hamiltonian(x, p, P1, P2, F_hat, x_star, prm, be) + zeta ** 2 / 2


def lyapunov_state(x, p, P1, P2, F_hat, x_star, F, prm, be):
    """``x_bar = (p, zeta, varsigma)`` of eq. (20)."""
    return [p, estimation_error(F_hat, p, F, prm), varsigma(x, P1, P2, F_hat, x_star, prm, be)]


def _theta(x, prm, be, cross):
    M = mass(x, prm, be)
    return [
        [(prm.R - prm.alpha * M) / (prm.k_m * M ** 2), cross, 0],
        [cross, prm.alpha, 0],
        [0, 0, 2 * prm.k_i],
    ]


def theta_printed(x, prm, be):
    """Eq. (18): the matrix ``Theta`` of ``Psi dot = -x_bar^T Theta x_bar`` as printed."""
    return _theta(x, prm, be, 1 / (2 * prm.k_m * mass(x, prm, be)))


def theta_shipped(x, prm, be):
    """``Theta`` for the shipped closed loop: eq. (18) with the off-diagonal sign flipped
    (the ``+zeta`` of :func:`closed_loop` makes the cross term ``+p zeta/M_d``).  Its leading
    principal minors, hence the stability conditions, are those of eq. (18)."""
    return _theta(x, prm, be, -1 / (2 * prm.k_m * mass(x, prm, be)))


def theta_time_varying(x, epsilon, prm, be):
    """Eq. (21): Remark 3's ``Theta'`` for ``dF/dt = c xdot``, ``0 <= c <= epsilon``."""
    M = mass(x, prm, be)
    return _theta(x, prm, be, 1 / (2 * prm.k_m * M) + epsilon / (2 * M))
