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

from dataclasses import dataclass

from .backend import inverse, matvec, solve_linear
from .plant import (areas, bulk_moduli, dynamics, gradient, hamiltonian, mass, n_actuators,
                    potential, volumes)

__all__ = [
    "LAWS",
    "LAW_INPUTS",
    "LAW_INPUT_DEFAULTS",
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
    "COCONTRACTION_MODES",
    "CoContraction",
    "common_mode",
    "null_coordinates",
    "coordinate_jacobian",
    "desired_hamiltonian_cocontraction",
    "s_matrix_cocontraction",
    "closed_loop_cocontraction",
    "control_law_cocontraction",
    "lyapunov_function_cocontraction",
    "lyapunov_state_cocontraction",
    "theta_cocontraction",
]

#: The selectable control laws: name -> one-line description.
LAWS = {
    "shipped": "solved from the corrected closed loop (observer feed-forward); default",
    "matching": "the pressure rows of the matching equations (17) as printed, solved for the "
                "flows",
    "printed": "eq. (16) exactly as printed in the paper (for reproduction)",
    "cocontraction": "the shipped law plus the pressures' null space driven to a point: the "
                     "mean pressure to a common-mode level P_c (Pa)",
    "floor": "the shipped law plus the pressures' null space driven to a point: the smooth "
             "minimum of the pressures to a floor P_floor (Pa), every pressure above it",
}

#: Each law's inputs after ``x_star`` in the generated controller, ``(name, unit)``.
LAW_INPUTS = {"shipped": (), "matching": (), "printed": (),
              "cocontraction": (("P_c", "Pa"), ("k_c", "1/s")),
              "floor": (("P_floor", "Pa"), ("k_c", "1/s"), ("w", "Pa"))}

#: The default value of each law input (SI): the rig config's and the CLI's defaults.
LAW_INPUT_DEFAULTS = {"P_c": 1000.0, "P_floor": 200.0, "k_c": 1.0, "w": 50.0}

#: The co-contraction laws' common-mode functions, by law name.
COCONTRACTION_MODES = {"cocontraction": "mean", "floor": "floor"}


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
    G0 = [G * A / V for G, A, V in zip(bulk_moduli(prm), areas(x, prm, be),
                                        volumes(x, prm, be))]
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

    It is the law of :func:`control_law_matching` plus ``V_j/Gamma0_j * dF_hat/dt / (N A_j)``:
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
    return tuple(A * p / M - V / G * ((1 + prm.k_m * ds_dx) / (n * A) * p / M
                                      + prm.k_i / A * s)
                 for V, A, G in zip(volumes(x, prm, be), areas(x, prm, be), bulk_moduli(prm)))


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


# --------------------------------------------------------------------------------------
# Co-contraction: the null space of the pressures regulated (beyond the paper)


@dataclass(frozen=True)
class CoContraction:
    """What the co-contraction laws drive the pressures' null space to.

    Attributes
    ----------
    level : scalar
        ``P_c`` [Pa]: the common-mode pressure's setpoint (mode ``"mean"``), or the floor
        ``P_floor`` [Pa] of the smooth minimum (mode ``"floor"``); a number or a symbol.
    k_c : scalar
        The null-space coordinates' decay rate [1/s], > 0.
    mode : {"mean", "floor"}
        The common-mode function :func:`common_mode`.
    width : scalar or None
        The smooth minimum's width ``w`` [Pa] (mode ``"floor"`` only).
    """

    level: object
    k_c: object
    mode: str = "mean"
    width: object = None

    def __post_init__(self):
        if self.mode not in ("mean", "floor"):
            raise ValueError(f"mode = {self.mode!r} is not known: expected 'mean' or 'floor'")
        if (self.mode == "floor") != (self.width is not None):
            raise ValueError("width: the floor mode needs the smooth minimum's width (Pa), "
                             "the mean mode takes none")


def common_mode(P, cc, be):
    """The pressures' common mode [Pa]: their mean (``cc.mode == "mean"``) or their smooth
    minimum ``-w log(sum_j exp(-P_j/w))`` (``"floor"``, :meth:`Backend.softmin`: never above
    ``min_j P_j`` and at most ``w log N`` below it, so driving it to ``P_floor`` keeps every
    pressure at or above the floor, the lowest within ``w log N`` of it)."""
    if cc.mode == "mean":
        total = P[0]
        for Pj in P[1:]:
            total = total + Pj
        return total / len(P)
    return be.softmin(list(P), cc.width)


def null_coordinates(P, cc, be):
    """The ``N - 1`` coordinates ``eta`` the co-contraction laws drive to zero, Pa:
    ``eta_1 = common_mode(P) - level`` and, for ``N >= 3``, ``eta_k = P_{k-1} - P_k``
    (``k = 2 .. N-1``: consecutive actuators at equal pressure).  With ``varsigma`` they are
    coordinates of the pressures wherever :func:`coordinate_jacobian` is non-singular (the
    verifier checks where); ``[]`` for one actuator (no null space)."""
    n = len(P)
    if n == 1:
        return []
    eta = [common_mode(P, cc, be) - cc.level]
    eta += [P[k - 1] - P[k] for k in range(1, n - 1)]
    return eta


def coordinate_jacobian(x, P, F_hat, x_star, cc, prm, be):
    """``J = d(varsigma, eta_1, ..., eta_{N-1}) / d(P_1, ..., P_N)``: ``N x N`` nested
    lists (row 1 the areas, ``d varsigma/dP_j = A_j``).  The ``P_j`` must be symbols."""
    s = varsigma(x, P, F_hat, x_star, prm, be)
    rows = [gradient(s, list(P), be)]
    for e in null_coordinates(P, cc, be):
        rows.append(gradient(e, list(P), be))
    return rows


def desired_hamiltonian_cocontraction(x, p, P, F_hat, x_star, cc, prm, be):
    """``H_d + |eta|^2 / 2``: the shipped law's desired energy plus the null-space
    coordinates' (the pressures' share of ``H_d`` is then a function of all ``N``
    coordinates ``(varsigma, eta)``, so its minimum is a point)."""
    H = desired_hamiltonian(x, p, P, F_hat, x_star, prm, be)
    for e in null_coordinates(P, cc, be):
        H = H + e ** 2 / 2
    return H


def _cc_parts(x, P, F_hat, x_star, cc, prm, be):
    """``(J^-1, b)``: the coordinates' inverse Jacobian and the momentum row's requirement
    ``b = (1 + k_m d_x varsigma, k_m d_x eta_1, ...)`` that ``J S_2 = b`` expresses."""
    J = coordinate_jacobian(x, P, F_hat, x_star, cc, prm, be)
    J_inv, _det = inverse(J)
    s = varsigma(x, P, F_hat, x_star, prm, be)
    b = [1 + prm.k_m * be.diff(s, x)]
    b += [prm.k_m * be.diff(e, x) for e in null_coordinates(P, cc, be)]
    return J_inv, b


def s_matrix_cocontraction(x, P, F_hat, x_star, cc, prm, be):
    """The closed-loop matrix of the co-contraction laws, ``(N+2) x (N+2)``, order ``(x, p,
    P_1, ..., P_N)``.

    Rows ``x, p`` are eq. (15)'s but for the shares: row 2 of the matching equations now
    asks ``sum_j S_2j dz_k/dP_j = k_m dz_k/dx`` of every coordinate ``z = (varsigma, eta)``
    (``1 +`` for ``varsigma``), ``N`` equations for the ``N`` shares: ``S_2 = J^-1 b`` (for
    the pair with ``A1 = -A2`` these are the paper's equal shares).  The pressure block is
    ``-J^-1 K J^-T`` with ``K = diag(N k_i, k_c, ..., k_c)``: the same dissipation on
    ``varsigma`` as the shipped law (``N k_i``), and ``k_c`` on each null-space coordinate.
    ``x`` and the ``P_j`` must be symbols."""
    n = len(P)
    J_inv, b = _cc_parts(x, P, F_hat, x_star, cc, prm, be)
    S2 = matvec(J_inv, b)
    K = [n * prm.k_i] + [cc.k_c] * (n - 1)
    M = mass(x, prm, be)
    S22 = prm.k_m * prm.R - prm.alpha * prm.k_m * M
    rows = [[0, prm.k_m] + [0] * n, [-prm.k_m, -S22] + S2]
    for j in range(n):
        row = [0, -S2[j]]
        for ell in range(n):
            row.append(-sum((J_inv[j][k] * K[k] * J_inv[ell][k] for k in range(n)), 0))
        rows.append(row)
    return rows


def closed_loop_cocontraction(x, p, P, F_hat, x_star, zeta, F_hat_dot, cc, prm, be):
    """The closed loop of the co-contraction laws: :func:`s_matrix_cocontraction` times
    the gradient of :func:`desired_hamiltonian_cocontraction`, with the shipped law's two
    corrections (``+zeta`` in row 2; the observer feed-forward, now ``J^-1 (dF_hat/dt, 0,
    ..., 0)`` in the pressure rows: it cancels ``-varsigma dF_hat/dt`` and leaves the
    null-space coordinates alone).  ``x, p`` and the ``P_j`` must be symbols."""
    n = len(P)
    H_d = desired_hamiltonian_cocontraction(x, p, P, F_hat, x_star, cc, prm, be)
    S = s_matrix_cocontraction(x, P, F_hat, x_star, cc, prm, be)
    flow = matvec(S, gradient(H_d, [x, p, *P], be))
    J_inv, _b = _cc_parts(x, P, F_hat, x_star, cc, prm, be)
    feed = [J_inv[j][0] * F_hat_dot for j in range(n)]
    extra = [0, zeta] + feed
    return [f + e for f, e in zip(flow, extra)]


def control_law_cocontraction(x, p, P, F_hat, x_star, cc, prm, be):
    """The co-contraction law: the pressure rows of open loop (7) = :func:`
    closed_loop_cocontraction`, solved for ``U_1 ... U_N`` (m^3/s).  For one actuator (no
    null space) it is the shipped law."""
    n = len(P)
    U = [be.sym(f"U{j}") for j in range(1, n + 1)]
    F = be.sym("F")
    open_loop = dynamics(x, p, P, U, F, prm, be)
    zeta = estimation_error(F_hat, p, F, prm)
    closed = closed_loop_cocontraction(x, p, P, F_hat, x_star, zeta,
                                       observer_rate(x, p, P, F_hat, prm, be), cc, prm, be)
    res = [o - c for o, c in zip(open_loop, closed)]
    for j in range(n):
        others = [u for k, u in enumerate(U) if k != j] + [F]
        if any(be.depends_on(res[2 + j], o) for o in others):
            raise ValueError("each pressure row of the co-contraction closed loop must "
                             "involve only its own flow rate")
    return tuple(solve_linear(res[2 + j], U[j], be) for j in range(n))


def lyapunov_function_cocontraction(x, p, P, F_hat, x_star, F, cc, prm, be):
    """``Psi_c = H_d + |eta|^2/2 + zeta^2/2``, J (Proposition 2's ``Psi`` with the
    null-space coordinates)."""
    zeta = estimation_error(F_hat, p, F, prm)
    return desired_hamiltonian_cocontraction(x, p, P, F_hat, x_star, cc, prm, be) + \
        zeta ** 2 / 2


def lyapunov_state_cocontraction(x, p, P, F_hat, x_star, F, cc, prm, be):
    """``x_bar_c = (p, zeta, varsigma, eta_1, ..., eta_{N-1})``."""
    return (lyapunov_state(x, p, P, F_hat, x_star, F, prm, be)
            + list(null_coordinates(P, cc, be)))


def theta_cocontraction(x, cc, prm, be):
    """``Theta_c``: the shipped ``Theta`` with ``k_c`` on the diagonal for each null-space
    coordinate (``(N+2) x (N+2)``); positive definite iff the shipped one is and
    ``k_c > 0``."""
    n = n_actuators(prm)
    T = [row + [0] * (n - 1) for row in theta_shipped(x, prm, be)]
    for k in range(n - 1):
        T.append([0] * (3 + k) + [cc.k_c] + [0] * (n - 2 - k))
    return T
