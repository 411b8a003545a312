"""The plant: eqs. (1)-(7) of Section II, each written once over a backend ``be``, for
``N >= 1`` actuators on one axis (the paper's pair is ``N = 2``).

Arguments named ``x, p`` are scalars of the backend (CasADi ``SX`` or sympy); ``P`` and ``U``
are sequences of ``N`` scalars, one per actuator in the model file's order.  Where a function
differentiates with respect to an argument, that argument must be a *symbol* of the backend
(not a compound expression); the docstring says which.  ``prm`` is a namespace with the
model's parameters (floats or symbols, see :func:`~bellowpair.model.params.symbolic_params`)
and, as ``prm.model``, the :class:`~bellowpair.model.modelfile.ModelFile` whose volumes it
uses; a :class:`~bellowpair.model.params.PhysicalParams` (no ``model``) means the paper's
file, :data:`MODEL_FILE`.

State of eq. (7): position ``x`` (m), momentum ``p = M xdot`` (kg*m/s), relative pressures
``P_1 ... P_N`` (Pa); actuator ``j``'s fluid has the bulk modulus ``Gamma0_j``
(:func:`bulk_moduli`: the paper's one ``Gamma0`` unless the model file names one per
actuator).  Inputs: flow rates ``U_1 ... U_N`` (m^3/s), external force ``F`` (N,
acting in ``-x``).  A model file's ``[potential]`` energy ``Phi(x)`` (a spring) joins ``H``.
"""

from __future__ import annotations

import functools

from .backend import matvec
from .modelfile import PAPER_MODEL, load_model
from .params import K0_of

__all__ = [
    "MODEL_FILE",
    "model_of",
    "n_actuators",
    "potential",
    "length",
    "volume_of_angle",
    "volumes",
    "areas",
    "bulk_moduli",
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


#: The default model file (the paper's pair, ``model/paper_bellows.toml``).
MODEL_FILE = PAPER_MODEL


@functools.lru_cache(maxsize=8)
def _model(path):
    return load_model(path)


def model_of(prm):
    """The :class:`~bellowpair.model.modelfile.ModelFile` of ``prm``: ``prm.model``, or the
    paper's file :data:`MODEL_FILE` when ``prm`` carries none."""
    model = getattr(prm, "model", None)
    return model if model is not None else _model(MODEL_FILE)


def n_actuators(prm) -> int:
    """``N``, the number of actuators of ``prm``'s model."""
    return model_of(prm).n_actuators


def _given(model, prm) -> dict:
    # The file's parameters that prm has (all of them for a model's own namespace; for a
    # PhysicalParams those it has fields for) stay prm's: run-time inputs of the generated
    # functions, or symbols of the exact checks.  Any other is the file's constant.
    return {name: getattr(prm, name) for name in model.parameters if hasattr(prm, name)}


def volumes(x, prm, be):
    """Eq. (3) generalised: the volumes ``(V_1, ..., V_N)`` at position ``x``, m^3, as the
    model file writes them (the paper's: actuator 2 is contracted by ``x + x0`` and actuator 1
    by ``x_M - x - x0``; both square roots need ``-x0 < x < x_M - x0``, the validity
    envelope).  A backend with generic volumes (:meth:`Backend.generic_volumes`) gives
    unspecified functions ``V_j(x)`` instead."""
    model = model_of(prm)
    generic = be.generic_volumes(x, model.n_actuators)
    if generic is not None:
        return tuple(generic)
    return model.volumes(x, be, _given(model, prm))


def potential(x, prm, be):
    """The model file's ``[potential]`` energy ``Phi(x)``, J (e.g. a spring), or ``None``."""
    model = model_of(prm)
    return model.potential(x, be, _given(model, prm))


def areas(x, prm, be):
    """``A_j = dV_j/dx`` (below eq. (6)), m^2, by differentiation of the volumes.

    ``x`` must be a symbol of ``be``.
    """
    return tuple(be.diff(V, x) for V in volumes(x, prm, be))


def bulk_moduli(prm) -> tuple:
    """Each actuator's effective bulk modulus ``Gamma0_j`` [Pa] (eqs. (4), (6), (7)), in the
    state's order: the parameter its model file names (``bulk_modulus``; by default the
    paper's one ``Gamma0`` for all)."""
    if getattr(prm, "model", None) is None and MODEL_FILE == PAPER_MODEL:
        # The paper's pair: its one Gamma0 for both, without reading its file (the compiled
        # path's envelope needs this and imports no sympy).
        return (prm.Gamma0, prm.Gamma0)
    return tuple(getattr(prm, name) for name in model_of(prm).bulk_moduli)


def mass(x, prm, be):
    """Eq. (5): total moving mass ``M = m + rho (V_1 + ... + V_N)``, kg."""
    M = prm.m
    for V in volumes(x, prm, be):
        M = M + V * prm.rho
    return M


def internal_energy(P, V, Gamma0, be):
    """Eq. (4): internal energy of fluid at relative pressure ``P`` in volume ``V`` of bulk
    modulus ``Gamma0`` (the actuator's, :func:`bulk_moduli`), J."""
    return (-P + Gamma0 * be.expm1(P / Gamma0)) * V


def hamiltonian(x, p, P, prm, be):
    """``H = p^2/(2M) + sum_j Phi_j (+ Phi(x))`` (Section II), J.  (``M xdot^2/2 =
    p^2/(2M)``; ``Phi(x)``: the model file's ``[potential]``, if any.)"""
    Vs = volumes(x, prm, be)
    _check_count("P", P, Vs)
    H = p ** 2 / (2 * mass(x, prm, be))
    for Pj, Vj, Gj in zip(P, Vs, bulk_moduli(prm)):
        H = H + internal_energy(Pj, Vj, Gj, be)
    Phi = potential(x, prm, be)
    return H if Phi is None else H + Phi


def _check_count(what, values, Vs):
    if len(values) != len(Vs):
        raise ValueError(f"{what}: {len(values)} values for a model of {len(Vs)} actuators")


def gradient(H, variables, be):
    """The gradient of scalar ``H`` with respect to a list of symbols."""
    return [be.diff(H, v) for v in variables]


def structure_matrix(x, prm, be):
    """Eq. (7): the interconnection-minus-damping matrix ``J - R``, ``(N+2) x (N+2)`` nested
    lists, rows and columns ordered ``(x, p, P_1, ..., P_N)``.  ``x`` must be a symbol."""
    Vs = volumes(x, prm, be)
    G0 = [G * A / V for G, A, V in zip(bulk_moduli(prm), areas(x, prm, be), Vs)]
    n = len(Vs)
    rows = [[0, 1] + [0] * n, [-1, -prm.R] + G0]
    for j in range(n):
        rows.append([0, -G0[j]] + [0] * n)
    return rows


def input_vector(x, U, F, prm, be):
    """Eq. (7): the input term ``(0, -F, Gamma0_1 U_1/V_1, ..., Gamma0_N U_N/V_N)``."""
    Vs = volumes(x, prm, be)
    _check_count("U", U, Vs)
    return [0, -F] + [G * Uj / Vj for G, Uj, Vj in zip(bulk_moduli(prm), U, Vs)]


def dynamics(x, p, P, U, F, prm, be):
    """Eq. (7): ``d/dt (x, p, P_1..P_N) = (J - R) grad H + g(U, F)``.

    ``x, p`` and every ``P_j`` must be symbols (the gradient of ``H`` is taken with respect
    to them).

    Returns
    -------
    list of N + 2 scalars
        ``(xdot, pdot, P_1dot, ..., P_Ndot)`` in m/s, N, Pa/s.
    """
    H = hamiltonian(x, p, P, prm, be)
    flow = matvec(structure_matrix(x, prm, be), gradient(H, [x, p, *P], be))
    return [f + g for f, g in zip(flow, input_vector(x, U, F, prm, be))]


def pressure_dynamics(x, xdot, U, prm, be):
    """Eq. (6): ``P_j dot = Gamma0_j (U_j - A_j xdot)/V_j``, Pa/s, ``j = 1..N``.  ``x`` must
    be a symbol."""
    Vs = volumes(x, prm, be)
    _check_count("U", U, Vs)
    return tuple(G * (Uj - Aj * xdot) / Vj
                 for G, Uj, Aj, Vj in zip(bulk_moduli(prm), U, areas(x, prm, be), Vs))
