"""The plant: eqs. (1)-(7) of Section II, each written once over a backend ``be``.

Arguments named ``x, p, P1, P2, ...`` are scalars of the backend (CasADi ``SX`` or sympy).
Where a function differentiates with respect to an argument, that argument must be a *symbol*
of the backend (not a compound expression); the docstring says which.  ``prm`` is a namespace
with the fields of :class:`~bellowpair.model.params.PhysicalParams` (floats or symbols, see
:func:`~bellowpair.model.params.symbolic_params`).

State of eq. (7): position ``x`` (m), momentum ``p = M xdot`` (kg*m/s), relative pressures
``P1, P2`` (Pa).  Inputs: flow rates ``U1, U2`` (m^3/s), external force ``F`` (N).
"""

from __future__ import annotations

import functools

from .backend import matvec
from .modelfile import PAPER_MODEL, load_model
from .params import K0_of

__all__ = [
    "length",
    "volume_of_angle",
    "volumes",
    "areas",
    "mass",
    "internal_energy",
    "hamiltonian",
    "gradient",
    "structure_matrix",
    "input_vector",
    "dynamics",
    "pressure_dynamics",
]


def length(theta, prm, be):
    """Eq. (1): actuator length ``L(theta) = L0 sin(theta)/theta``, m."""
    return prm.L0 * be.sin(theta) / theta


def volume_of_angle(theta, prm, be):
    """Eq. (2): actuator volume as a function of the half central angle ``theta``, m^3."""
    # k0 L0^2/n_L (d_c/3 + D_s/2) is the K0 that Section IV-A defines.
    return K0_of(prm) * (theta - be.cos(theta) * be.sin(theta)) / theta ** 2


#: The model file the volumes come from (the paper's pair, ``model/paper_bellows.toml``).
MODEL_FILE = PAPER_MODEL


@functools.lru_cache(maxsize=8)
def _model(path):
    return load_model(path)


def volumes(x, prm, be):
    """Eq. (3): volumes ``(V1, V2)`` of the pair at position ``x``, m^3, as the model file
    :data:`MODEL_FILE` writes them (the paper's: actuator 2 is contracted by ``x + x0`` and
    actuator 1 by ``x_M - x - x0``; both square roots need ``-x0 < x < x_M - x0``, the
    validity envelope).

    The file's parameters that :class:`~bellowpair.model.params.PhysicalParams` also has are
    taken from ``prm`` (so they stay run-time inputs of the generated functions, or symbols
    of the exact checks); any other is the file's constant.
    """
    generic = be.generic_volumes(x)
    if generic is not None:
        return generic
    model = _model(MODEL_FILE)
    if model.n_actuators != 2:
        raise ValueError(f"{model.source}: {model.n_actuators} actuator(s); the pipeline "
                         "takes a pair so far (issue 12)")
    given = {name: getattr(prm, name) for name in model.parameters if hasattr(prm, name)}
    return model.volumes(x, be, given)


def areas(x, prm, be):
    """``A_j = dV_j/dx`` (below eq. (6)), m^2, by differentiation of eq. (3).

    ``x`` must be a symbol of ``be``.
    """
    V1, V2 = volumes(x, prm, be)
    return be.diff(V1, x), be.diff(V2, x)


def mass(x, prm, be):
    """Eq. (5): total moving mass ``M = m + rho (V1 + V2)``, kg."""
    V1, V2 = volumes(x, prm, be)
    return prm.m + V1 * prm.rho + V2 * prm.rho


def internal_energy(P, V, prm, be):
    """Eq. (4): internal energy of fluid at relative pressure ``P`` in volume ``V``, J."""
    return (-P + prm.Gamma0 * be.expm1(P / prm.Gamma0)) * V


def hamiltonian(x, p, P1, P2, prm, be):
    """``H = p^2/(2M) + Phi_1 + Phi_2`` (Section II), J.  (``M xdot^2/2 = p^2/(2M)``.)"""
    V1, V2 = volumes(x, prm, be)
    M = mass(x, prm, be)
    return (p ** 2 / (2 * M) + internal_energy(P1, V1, prm, be)
            + internal_energy(P2, V2, prm, be))


def gradient(H, variables, be):
    """The gradient of scalar ``H`` with respect to a list of symbols."""
    return [be.diff(H, v) for v in variables]


def structure_matrix(x, prm, be):
    """Eq. (7): the interconnection-minus-damping matrix ``J - R`` (4 x 4, nested lists).

    Rows and columns are ordered ``(x, p, P1, P2)``.  ``x`` must be a symbol.
    """
    V1, V2 = volumes(x, prm, be)
    A1, A2 = areas(x, prm, be)
    G01 = prm.Gamma0 * A1 / V1
    G02 = prm.Gamma0 * A2 / V2
    return [
        [0, 1, 0, 0],
        [-1, -prm.R, G01, G02],
        [0, -G01, 0, 0],
        [0, -G02, 0, 0],
    ]


def input_vector(x, U1, U2, F, prm, be):
    """Eq. (7): the input term ``(0, -F, Gamma0 U1/V1, Gamma0 U2/V2)``."""
    V1, V2 = volumes(x, prm, be)
    return [0, -F, prm.Gamma0 * U1 / V1, prm.Gamma0 * U2 / V2]


def dynamics(x, p, P1, P2, U1, U2, F, prm, be):
    """Eq. (7): ``d/dt (x, p, P1, P2) = (J - R) grad H + g(U, F)``.

    ``x, p, P1, P2`` must be symbols (the gradient of ``H`` is taken with respect to them).

    Returns
    -------
    list of 4 scalars
        ``(xdot, pdot, P1dot, P2dot)`` in m/s, N, Pa/s, Pa/s.
    """
    H = hamiltonian(x, p, P1, P2, prm, be)
    flow = matvec(structure_matrix(x, prm, be), gradient(H, [x, p, P1, P2], be))
    return [f + g for f, g in zip(flow, input_vector(x, U1, U2, F, prm, be))]


def pressure_dynamics(x, xdot, U1, U2, prm, be):
    """Eq. (6): ``P_j dot = Gamma0 (U_j - A_j xdot)/V_j``, Pa/s.  ``x`` must be a symbol."""
    V1, V2 = volumes(x, prm, be)
    A1, A2 = areas(x, prm, be)
    return (prm.Gamma0 * (U1 - A1 * xdot) / V1, prm.Gamma0 * (U2 - A2 * xdot) / V2)
