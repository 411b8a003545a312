"""Observer and energy-shaping controller: eqs. (8)-(17) of Section III, written once, for
``N >= 1`` actuators on one axis (the paper's pair is ``N = 2``).

Conventions as in :mod:`bellowpair.model.plant` (``P``, ``U``: sequences of ``N``); ``prm``
additionally carries the gains ``k_p, k_m, k_i, alpha`` (see
:func:`~bellowpair.model.params.param_layout`).  ``F_hat`` is the observer state (N) and
``x_star`` the setpoint (m).  Functions that differentiate need ``x, p`` and the ``P_j`` (and
the ``U_j`` for the matching equations) to be symbols of ``be``.

**How N actuators share the force error.**  Row 2 of the matching equations (the momentum)
asks of the interconnection only ``sum_j S_2j dvarsigma/dP_j = 1 + k_m dvarsigma/dx``.  With
``N`` actuators that is one equation for ``N`` entries; the law takes ``S_2j = w_j (1 + k_m
dvarsigma/dx) / dvarsigma/dP_j`` with **equal shares** ``w_j = 1/N`` (the paper's factor 1/2
is ``N = 2``): each actuator delivers the same part of the force correction, ``A_j dP_j/dt``,
whatever its size (a small actuator moves its pressure more).  Why equal: it is the paper's
choice for ``N = 2`` (so the paper's law is reproduced exactly), the shares are constants (no
new terms in the law or in the checks), and any shares with ``sum_j w_j = 1`` keep ``S``
skew-symmetric in its interconnection part, so Proposition 2's identity holds unchanged; the
verifier checks it for the declared model.  What the law leaves free is the pressures'
``(N-1)``-dimensional null space (the directions with ``sum_j A_j dP_j = 0``): the equilibrium
is the set ``{x = x*, sum_j A_j P_j - dPhi/dx = F}``, which ``make verify`` reports.  The
dissipation is injected per actuator, ``S_jj = k_i / (dvarsigma/dP_j)^2``, so ``Theta``'s
last entry is ``N k_i``.

Three control laws, all derived here except the printed one (see :data:`LAWS`):

- :func:`control_law_matching`: the pressure rows of the matching equations (17) (open loop
  (7) = closed loop (13) as printed) solved for ``U_1 ... U_N``;
- :func:`control_law` (shipped): the same rows solved against :func:`closed_loop`, eq. (13)
  with the corrections the verifier finds necessary for Lemma 1 and Proposition 2;
- :func:`control_law_printed`: eq. (16) exactly as printed, kept for reproduction.
"""

from __future__ import annotations

from .backend import matvec, solve_linear
from .plant import (areas, dynamics, gradient, hamiltonian, mass, n_actuators, potential,
                    volumes)

__all__ = [
    "LAWS",
    "beta",
    "estimation_error",
    "force_estimate",
    "observer_rate",
    "conservative_force",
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
    "matching": "the pressure rows of the matching equations (17) as printed, solved for the "
                "flows",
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


def observer_rate(x, p, P, F_hat, prm, be):
    """Eq. (9): ``dF_hat/dt``, N/s.  ``x, p`` and the ``P_j`` must be symbols."""
    grad = gradient(hamiltonian(x, p, P, prm, be), [x, p, *P], be)
    dxH, dpH, dPH = grad[0], grad[1], grad[2:]
    G0 = [prm.Gamma0 * A / V for A, V in zip(areas(x, prm, be), volumes(x, prm, be))]
    b = beta(p, prm)
    if len(P) == 2:
        # The pair, grouped as it always was (so the generated C stays byte-identical).
        return (prm.alpha * (-dxH - prm.R * dpH + G0[0] * dPH[0])
                + prm.alpha * (G0[1] * dPH[1] - F_hat - b))
    total = -dxH - prm.R * dpH
    for G, dH in zip(G0, dPH):
        total = total + G * dH
    return prm.alpha * (total - F_hat - b)


def conservative_force(x, prm, be):
    """``-dPhi/dx`` of the model file's ``[potential]`` (a spring's force), N, or ``None``.
    ``x`` must be a symbol."""
    Phi = potential(x, prm, be)
    return None if Phi is None else -be.diff(Phi, x)


def varsigma(x, P, F_hat, x_star, prm, be):
    """Eq. (14): ``varsigma = sum_j P_j A_j (- dPhi/dx) - F_hat + k_p k_m (x - x*)``, N.

    ``-dPhi/dx`` is there only with a ``[potential]`` (the spring's force acts with the
    actuators'; without it row 2 of the matching equations fails)."""
    As = areas(x, prm, be)
    if len(P) != len(As):
        raise ValueError(f"P: {len(P)} values for a model of {len(As)} actuators")
    force = P[0] * As[0]
    for Pj, Aj in zip(P[1:], As[1:]):
        force = force + Pj * Aj
    spring = conservative_force(x, prm, be)
    if spring is not None:
        force = force + spring
    return force - F_hat + prm.k_p * prm.k_m * (x - x_star)


def desired_hamiltonian(x, p, P, F_hat, x_star, prm, be):
    """``H_d = p^2/(2 M_d) + Omega_d + varsigma^2/2`` with ``M_d = k_m M`` (Section III-B), J."""
    M_d = prm.k_m * mass(x, prm, be)
    Omega_d = prm.k_p * (x_star - x) ** 2 / 2
    s = varsigma(x, P, F_hat, x_star, prm, be)
    return p ** 2 / (2 * M_d) + Omega_d + s ** 2 / 2


def s_matrix(x, P, F_hat, x_star, prm, be):
    """Eq. (15) placed in the matrix of eq. (13): ``(N+2) x (N+2)`` nested lists, order
    ``(x, p, P_1, ..., P_N)``; the force error shared equally, ``S_2j = (1 + k_m dvarsigma/dx)
    / (N dvarsigma/dP_j)`` (see the module).  ``x`` and the ``P_j`` must be symbols."""
    n = len(P)
    s = varsigma(x, P, F_hat, x_star, prm, be)
    ds = gradient(s, [x, *P], be)
    ds_dx, ds_dP = ds[0], ds[1:]
    M = mass(x, prm, be)
    S12 = prm.k_m
    S22 = prm.k_m * prm.R - prm.alpha * prm.k_m * M
    S2 = [(1 + prm.k_m * ds_dx) / (n * d) for d in ds_dP]
    rows = [[0, S12] + [0] * n, [-S12, -S22] + S2]
    for j in range(n):
        row = [0, -S2[j]] + [0] * n
        row[2 + j] = -(prm.k_i / ds_dP[j] ** 2)
        rows.append(row)
    return rows


def closed_loop_printed(x, p, P, F_hat, x_star, zeta, prm, be):
    """Eq. (13) exactly as printed: ``S grad H_d - (0, zeta, 0, ..., 0)``.

    ``x, p`` and the ``P_j`` must be symbols; ``F_hat`` is held fixed in the gradient, as
    in (13).
    """
    H_d = desired_hamiltonian(x, p, P, F_hat, x_star, prm, be)
    flow = matvec(s_matrix(x, P, F_hat, x_star, prm, be), gradient(H_d, [x, p, *P], be))
    return [f - z for f, z in zip(flow, [0, zeta] + [0] * len(P))]


def closed_loop(x, p, P, F_hat, x_star, zeta, F_hat_dot, prm, be):
    """The closed loop the shipped law produces: eq. (13) with two corrections.

    - ``+zeta`` in row 2: with ``zeta = F_hat + beta - F`` (eq. 8) the open loop's ``-F`` is
      ``-F_hat - beta + zeta``, so (13)'s ``-zeta`` has the wrong sign.
    - ``+F_hat_dot / (N dvarsigma/dP_j)`` in the pressure rows: ``H_d`` depends on the
      observer state through ``varsigma``, so ``dH_d/dt`` contains ``-varsigma dF_hat/dt``,
      which (13) leaves out; these terms (shared equally, as the force error) cancel it, so
      that Proposition 2's Lyapunov identity holds with ``F_hat`` evolving.
    """
    n = len(P)
    H_d = desired_hamiltonian(x, p, P, F_hat, x_star, prm, be)
    s = varsigma(x, P, F_hat, x_star, prm, be)
    ds_dP = gradient(s, list(P), be)
    flow = matvec(s_matrix(x, P, F_hat, x_star, prm, be), gradient(H_d, [x, p, *P], be))
    extra = [0, zeta] + [F_hat_dot / (n * d) for d in ds_dP]
    return [f + e for f, e in zip(flow, extra)]


def matching_residuals(x, p, P, F_hat, x_star, U, F, prm, be, form="printed"):
    """Open loop (7) minus closed loop, row by row: eq. (17) as residuals.

    ``form="printed"`` compares with eq. (13) as printed (that is eq. (17));
    ``form="shipped"`` with :func:`closed_loop`.  The estimation error is eq. (8),
    ``zeta = F_hat + beta - F``.
    """
    open_loop = dynamics(x, p, P, U, F, prm, be)
    zeta = estimation_error(F_hat, p, F, prm)
    if form == "printed":
        closed = closed_loop_printed(x, p, P, F_hat, x_star, zeta, prm, be)
    elif form == "shipped":
        closed = closed_loop(x, p, P, F_hat, x_star, zeta,
                             observer_rate(x, p, P, F_hat, prm, be), prm, be)
    else:
        raise ValueError(f"form = {form!r} is not known: expected 'printed' or 'shipped'")
    return [o - c for o, c in zip(open_loop, closed)]


def _solve_pressure_rows(x, p, P, F_hat, x_star, prm, be, form):
    n = len(P)
    U = [be.sym(f"U{j}") for j in range(1, n + 1)]
    F = be.sym("F")
    res = matching_residuals(x, p, P, F_hat, x_star, U, F, prm, be, form)
    for j in range(n):
        row = res[2 + j]
        others = [u for k, u in enumerate(U) if k != j] + [F]
        if any(be.depends_on(row, o) for o in others):
            raise ValueError("each pressure row of the matching equations must involve only "
                             "its own flow rate")
    return tuple(solve_linear(res[2 + j], U[j], be) for j in range(n))


def control_law(x, p, P, F_hat, x_star, prm, be):
    """The shipped law: the pressure rows of open loop (7) = :func:`closed_loop`, solved for
    ``U_1 ... U_N``.

    It is the law of :func:`control_law_matching` plus ``V_j/Gamma0 * dF_hat/dt / (N A_j)``:
    feed-forward of the observer, so the pressures follow the force estimate.  m^3/s.
    """
    return _solve_pressure_rows(x, p, P, F_hat, x_star, prm, be, "shipped")


def control_law_matching(x, p, P, F_hat, x_star, prm, be):
    """The pressure rows of the matching equations (17), as printed, solved for the
    ``U_j``, m^3/s.

    Each row is affine in its own flow rate and free of the others and of the unknown
    force ``F``; :func:`~bellowpair.model.backend.solve_linear` checks the affinity.
    """
    return _solve_pressure_rows(x, p, P, F_hat, x_star, prm, be, "printed")


def control_law_printed(x, p, P, F_hat, x_star, prm, be):
    """Eq. (16) exactly as printed (the pair's ``2`` read as ``N``), m^3/s.  ``x`` must be a
    symbol."""
    n = len(P)
    M = mass(x, prm, be)
    s = varsigma(x, P, F_hat, x_star, prm, be)
    ds_dx = be.diff(s, x)
    return tuple(A * p / M - V / prm.Gamma0 * ((1 + prm.k_m * ds_dx) / (n * A) * p / M
                                               + prm.k_i / A * s)
                 for V, A in zip(volumes(x, prm, be), areas(x, prm, be)))


def lyapunov_function(x, p, P, F_hat, x_star, F, prm, be):
    """Proposition 2's ``Psi = H_d + Upsilon`` with ``Upsilon = zeta^2/2`` (eq. (12)), J."""
    zeta = estimation_error(F_hat, p, F, prm)
    return desired_hamiltonian(x, p, P, F_hat, x_star, prm, be) + zeta ** 2 / 2


def lyapunov_state(x, p, P, F_hat, x_star, F, prm, be):
    """``x_bar = (p, zeta, varsigma)`` of eq. (20)."""
    return [p, estimation_error(F_hat, p, F, prm), varsigma(x, P, F_hat, x_star, prm, be)]


def _theta(x, prm, be, cross):
    M = mass(x, prm, be)
    return [
        [(prm.R - prm.alpha * M) / (prm.k_m * M ** 2), cross, 0],
        [cross, prm.alpha, 0],
        [0, 0, n_actuators(prm) * prm.k_i],
    ]


def theta_printed(x, prm, be):
    """Eq. (18): the matrix ``Theta`` of ``Psi dot = -x_bar^T Theta x_bar`` as printed (its
    last entry ``N k_i``: ``2 k_i`` for the pair)."""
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
