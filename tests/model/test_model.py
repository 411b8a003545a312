"""model: each equation written once evaluates identically on CasADi and on sympy, and the
derived quantities (A_j, the control law, the stepper target) are what they claim to be."""

import casadi as ca
import mpmath
import numpy as np
import pytest
import sympy as sp

from bellowpair.model import controller as ctl
from bellowpair.model import param_vector, plant, stepper
from bellowpair.model.backend import casadi_backend, solve_linear, sympy_backend
from bellowpair.model.params import PARAM_LAYOUT, symbolic_params

STATE = ("x", "p", "P1", "P2", "F_hat", "x_star", "U1", "U2", "F")


def _exprs(be):
    """The model's main expressions on backend ``be``, as {name: expr}, with their symbols."""
    syms = {n: be.sym(n) for n in STATE}
    if be.name == "casadi":
        syms["params"] = ca.SX.sym("params", len(PARAM_LAYOUT))
        prm = symbolic_params(be, syms["params"])
    else:
        prm = symbolic_params(be)
    x, p, P1, P2, Fh, xs, U1, U2, F = (syms[n] for n in STATE)
    V1, V2 = plant.volumes(x, prm, be)
    A1, A2 = plant.areas(x, prm, be)
    dyn = plant.dynamics(x, p, (P1, P2), (U1, U2), F, prm, be)
    law = ctl.control_law(x, p, (P1, P2), Fh, xs, prm, be)
    law_p = ctl.control_law_printed(x, p, (P1, P2), Fh, xs, prm, be)
    law_m = ctl.control_law_matching(x, p, (P1, P2), Fh, xs, prm, be)
    exprs = {
        "V1": V1, "V2": V2, "A1": A1, "A2": A2, "M": plant.mass(x, prm, be),
        "H": plant.hamiltonian(x, p, (P1, P2), prm, be),
        "xdot": dyn[0], "pdot": dyn[1], "P1dot": dyn[2], "P2dot": dyn[3],
        "F_hat_dot": ctl.observer_rate(x, p, (P1, P2), Fh, prm, be),
        "varsigma": ctl.varsigma(x, (P1, P2), Fh, xs, prm, be),
        "H_d": ctl.desired_hamiltonian(x, p, (P1, P2), Fh, xs, prm, be),
        "U1": law[0], "U2": law[1], "U1_printed": law_p[0], "U2_printed": law_p[1],
        "U1_matching": law_m[0], "U2_matching": law_m[1],
    }
    return syms, prm, exprs


@pytest.fixture(scope="module")
def casadi_f():
    be = casadi_backend()
    syms, prm, exprs = _exprs(be)
    f = ca.Function("model", [syms[n] for n in STATE] + [syms["params"]],
                    [ca.SX(e) for e in exprs.values()])
    return f, list(exprs)


@pytest.fixture(scope="module")
def sympy_f():
    be = sympy_backend()
    syms, prm, exprs = _exprs(be)
    args = [syms[n] for n in STATE] + [getattr(prm, n) for n, _, _ in PARAM_LAYOUT]
    return sp.lambdify(args, list(exprs.values()), modules="mpmath"), list(exprs)


def _points(envelope, rng, n):
    s = envelope.sample(n, rng)
    M_typ = 0.2532
    cols = [s[:, 0], s[:, 1] * M_typ, s[:, 2], s[:, 3], rng.uniform(-0.5, 0.5, n),
            rng.uniform(envelope.x.low * 0.99, envelope.x.high * 0.99, n),
            rng.uniform(-1e-6, 1e-6, n), rng.uniform(-1e-6, 1e-6, n), rng.uniform(-1, 1, n)]
    return np.column_stack(cols)


def test_one_definition_two_backends_same_numbers(casadi_f, sympy_f, envelope, rng, phys,
                                                  sim_gains):
    f, names = casadi_f
    g, names_sp = sympy_f
    assert names == names_sp
    params = param_vector(phys, sim_gains)
    mpmath.mp.dps = 40
    worst = {}
    for row in _points(envelope, rng, 40):
        got = [float(v) for v in f(*row, params)]
        exact = [float(v) for v in g(*[mpmath.mpf(float(v)) for v in (*row, *params)])]
        for name, a, b in zip(names, got, exact):
            worst[name] = max(worst.get(name, 0.0), abs(a - b) / max(abs(b), 1e-300))
    # Sympy at 40 digits is the reference.  Double precision loses digits only where the
    # model itself is ill-conditioned: dH/dP = V (exp(P/Gamma0) - 1) with P/Gamma0 ~ 1e-6
    # cancels ~6 digits, and it feeds pdot, F_hat_dot and the law.
    assert max(worst.values()) < 1e-8, worst
    assert worst["V1"] < 1e-14 and worst["A2"] < 1e-13 and worst["M"] < 1e-15, worst


def test_area_is_derivative_of_volume(envelope, rng, phys):
    be = casadi_backend()
    x = be.sym("x")
    A1, A2 = plant.areas(x, phys, be)
    f = ca.Function("A", [x], [A1, A2])
    # Independent closed form of dV/ds for eq. (3): K0/L0 (2 - 9u/2)/sqrt(6u), u = s/L0.
    def dV_ds(s):
        u = s / phys.L0
        return phys.K0 / phys.L0 * (2 - 4.5 * u) / np.sqrt(6 * u)
    for x_val in np.linspace(envelope.x.low * 0.999, envelope.x.high * 0.999, 25):
        a1, a2 = (float(v) for v in f(x_val))
        assert a1 == pytest.approx(-dV_ds(phys.x_M - x_val - phys.x0), rel=1e-13)
        assert a2 == pytest.approx(dV_ds(x_val + phys.x0), rel=1e-13)
        assert a1 < 0 < a2


def test_eq3_approximates_eq1_eq2(phys):
    """Eq. (3) is eq. (2) with the Taylor series of Section II: close for small angles."""
    be = casadi_backend()
    theta = ca.SX.sym("theta")
    L = ca.Function("L", [theta], [plant.length(theta, phys, be)])
    V = ca.Function("V", [theta], [plant.volume_of_angle(theta, phys, be)])
    x = ca.SX.sym("x")
    V2 = ca.Function("V2", [x], [plant.volumes(x, phys, be)[1]])
    for th in (0.05, 0.1, 0.2):
        contraction = phys.L0 - float(L(th))
        approx = float(V2(contraction - phys.x0)) - phys.V0
        assert approx == pytest.approx(float(V(th)), rel=th ** 2)


@pytest.mark.parametrize("law, form", [(ctl.control_law_matching, "printed"),
                                       (ctl.control_law, "shipped")])
def test_law_satisfies_its_matching_rows_3_and_4(envelope, rng, phys, sim_gains, law, form):
    be = casadi_backend()
    params = ca.SX.sym("params", len(PARAM_LAYOUT))
    prm = symbolic_params(be, params)
    x, p, P1, P2, Fh, xs, F = (be.sym(n) for n in ("x", "p", "P1", "P2", "F_hat", "x_star", "F"))
    U1, U2 = law(x, p, (P1, P2), Fh, xs, prm, be)
    res = ctl.matching_residuals(x, p, (P1, P2), Fh, xs, (U1, U2), F, prm, be, form=form)
    V1, V2 = plant.volumes(x, prm, be)
    # Scale each residual (Pa/s) by Gamma0/V_j times the flow: the size of its terms.
    scale = [prm.Gamma0 / V1 * (ca.fabs(U1) + 1e-300), prm.Gamma0 / V2 * (ca.fabs(U2) + 1e-300)]
    f = ca.Function("r", [x, p, P1, P2, Fh, xs, F, params],
                    [res[2] / scale[0], res[3] / scale[1], res[0]])
    vec = param_vector(phys, sim_gains)
    for row in _points(envelope, rng, 200):
        r3, r4, r1 = (float(v) for v in f(*row[:6], row[8], vec))
        assert abs(r3) < 1e-9 and abs(r4) < 1e-9
        assert r1 == 0.0  # row 1 holds structurally: S12 = k_m, M_d = k_m M


def test_printed_law_differs_by_the_factor_k_m(casadi_f, envelope, rng, phys, sim_gains):
    f, names = casadi_f
    i1, i1p = names.index("U1_matching"), names.index("U1_printed")
    pts = _points(envelope, rng, 50)
    same = param_vector(phys, sim_gains.replace(k_m=1.0))
    differ = param_vector(phys, sim_gains)
    diffs = []
    for row in pts:
        out = [float(v) for v in f(*row, same)]
        assert out[i1] == pytest.approx(out[i1p], rel=1e-12, abs=1e-22)
        out = [float(v) for v in f(*row, differ)]
        diffs.append(abs(out[i1] - out[i1p]) / max(abs(out[i1]), 1e-30))
    assert max(diffs) > 1e-3  # with k_m = 2 the printed eq. (16) is a different law


def test_shipped_law_is_matching_plus_observer_feed_forward(casadi_f, envelope, rng, phys,
                                                           sim_gains):
    f, names = casadi_f
    vec = param_vector(phys, sim_gains)
    for row in _points(envelope, rng, 50):
        out = dict(zip(names, (float(v) for v in f(*row, vec))))
        for j in "12":
            feed = out[f"V{j}"] / phys.Gamma0 * out["F_hat_dot"] / (2 * out[f"A{j}"])
            assert out[f"U{j}"] == pytest.approx(out[f"U{j}_matching"] + feed, rel=1e-9,
                                                 abs=1e-9 * abs(feed))


def test_eq6_equals_rows_3_4_of_eq7(envelope, rng, phys):
    be = casadi_backend()
    x, p, P1, P2, U1, U2, F = (be.sym(n) for n in ("x", "p", "P1", "P2", "U1", "U2", "F"))
    dyn = plant.dynamics(x, p, (P1, P2), (U1, U2), F, phys, be)
    eq6 = plant.pressure_dynamics(x, p / plant.mass(x, phys, be), (U1, U2), phys, be)
    f = ca.Function("d", [x, p, P1, P2, U1, U2], [dyn[2] - eq6[0], dyn[3] - eq6[1],
                                                  ca.fabs(eq6[0]) + ca.fabs(eq6[1])])
    for row in _points(envelope, rng, 100):
        d1, d2, size = (float(v) for v in f(row[0], row[1], row[2], row[3], row[6], row[7]))
        assert abs(d1) <= 1e-12 * size and abs(d2) <= 1e-12 * size


def test_momentum_row_reduces_to_forces(envelope, rng, phys):
    """Row 2 of eq. (7): the fluid's internal-energy terms cancel to A1 P1 + A2 P2."""
    be = casadi_backend()
    x, p, P1, P2, F = (be.sym(n) for n in ("x", "p", "P1", "P2", "F"))
    pdot = plant.dynamics(x, p, (P1, P2), (0, 0), F, phys, be)[1]
    A1, A2 = plant.areas(x, phys, be)
    M = plant.mass(x, phys, be)
    expected = p ** 2 * be.diff(M, x) / (2 * M ** 2) + A1 * P1 + A2 * P2 - phys.R * p / M - F
    f = ca.Function("r", [x, p, P1, P2, F], [pdot - expected, ca.fabs(A1 * P1) + ca.fabs(A2 * P2)])
    for row in _points(envelope, rng, 100):
        r, size = (float(v) for v in f(row[0], row[1], row[2], row[3], row[8]))
        assert abs(r) < 1e-9 * (size + 1)


def test_stepper_target_from_min_jerk(rng):
    be = casadi_backend()
    U, x0, t, T, S, kU = (be.sym(n) for n in ("U", "x0", "t", "T", "S", "kU"))
    f = ca.Function("s", [U, x0, t, T, S, kU], [
        stepper.stepper_target(U, x0, t, T, S, be),
        stepper.stepper_target_printed(U, x0, t, T, S),
        stepper.stepper_target_2dt_printed(U, x0, t, S),
        stepper.stepper_target_gain(U, x0, kU, t, S, be),
        stepper.stepper_target(U, x0, t, T, S, be, shape=stepper.min_jerk_shape_printed),
    ])
    for _ in range(50):
        u, xs0, T_f, area, k = (rng.uniform(-1e-7, 1e-7), rng.uniform(0, 0.05),
                                rng.uniform(0.02, 1.0), rng.uniform(1e-4, 6e-4), rng.uniform(1, 10))
        tt = rng.uniform(0.05, 0.95) * T_f
        derived, printed, _, _, from_t6 = (float(v) for v in f(u, xs0, tt, T_f, area, k))
        assert derived == pytest.approx(printed, rel=1e-12)
        assert abs(from_t6 - printed) > 1e-9 * abs(printed - xs0)  # the printed t^6 shape
        dt = T_f / 2
        derived_2dt, _, special, gain, _ = (float(v) for v in f(u, xs0, dt, 2 * dt, area, k))
        assert derived_2dt == pytest.approx(special, rel=1e-12)
        assert gain - xs0 == pytest.approx(k * (special - xs0), rel=1e-10)


def test_min_jerk_shape_boundary_conditions():
    be = sympy_backend()
    tau = sp.Symbol("tau")
    for shape, ok in ((stepper.min_jerk_shape, True), (stepper.min_jerk_shape_printed, False)):
        s = shape(tau, be)
        ends = [s.subs(tau, 0), s.subs(tau, 1), sp.diff(s, tau).subs(tau, 0),
                sp.diff(s, tau).subs(tau, 1), sp.diff(s, tau, 2).subs(tau, 1)]
        assert (ends == [0, 1, 0, 0, 0]) is ok, ends


def test_solve_linear_refuses_nonaffine():
    be = sympy_backend()
    u = sp.Symbol("u")
    assert solve_linear(3 * u - 6, u, be) == 2
    with pytest.raises(ValueError, match="not affine"):
        solve_linear(u ** 2 - 1, u, be)


# --- each actuator's own bulk modulus (a model file's bulk_modulus) ------------------------

def _per_actuator():
    from bellowpair.model.modelfile import PAPER_MODEL, load_model

    return load_model(PAPER_MODEL.parent / "examples" / "paper_pair_per_actuator.toml")


def test_each_actuators_fluid_has_its_own_bulk_modulus():
    """Eqs. (4), (6), (7) with ``Gamma0_j``: actuator j's pressure rate and internal energy
    use its own bulk modulus and no other's."""
    be = sympy_backend()
    model = _per_actuator()
    prm = symbolic_params(be, model=model)
    x, xdot, p, P1, P2, U1, U2 = (be.sym(n) for n in ("x", "xdot", "p", "P1", "P2", "U1",
                                                       "U2"))
    G1, G2 = plant.bulk_moduli(prm)
    assert (G1, G2) == (prm.Gamma0_LHS, prm.Gamma0_RHS)
    V1, V2 = plant.volumes(x, prm, be)
    A1, A2 = plant.areas(x, prm, be)
    d1, d2 = plant.pressure_dynamics(x, xdot, (U1, U2), prm, be)
    assert sp.simplify(d1 - G1 * (U1 - A1 * xdot) / V1) == 0
    assert sp.simplify(d2 - G2 * (U2 - A2 * xdot) / V2) == 0
    assert sp.diff(d1, G2) == 0 and sp.diff(d2, G1) == 0
    H = plant.hamiltonian(x, p, (P1, P2), prm, be)
    assert sp.diff(H, G1, P2) == 0 and sp.diff(H, G2, P1) == 0
    assert sp.diff(H, G1, P1) != 0
    J = plant.structure_matrix(x, prm, be)
    assert sp.simplify(J[1][2] - G1 * A1 / V1) == 0 and sp.simplify(J[3][1] + G2 * A2 / V2) == 0


def _casadi_model(model):
    """The plant's rates, the observer and the three laws of ``model`` as one CasADi
    Function of (x, p, P1, P2, F_hat, x_star, U1, U2, F, params)."""
    from bellowpair.model.params import param_layout

    be = casadi_backend()
    params = ca.SX.sym("params", len(param_layout(model)))
    prm = symbolic_params(be, params, model=model)
    x, p, P1, P2, Fh, xs, U1, U2, F = (be.sym(n) for n in STATE)
    out = plant.dynamics(x, p, (P1, P2), (U1, U2), F, prm, be)
    out += [ctl.observer_rate(x, p, (P1, P2), Fh, prm, be)]
    for law in (ctl.control_law, ctl.control_law_matching, ctl.control_law_printed):
        out += list(law(x, p, (P1, P2), Fh, xs, prm, be))
    return ca.Function("m", [x, p, P1, P2, Fh, xs, U1, U2, F, params], [ca.vertcat(*out)])


def test_equal_moduli_and_dead_volumes_are_the_papers_model(envelope, rng, sim_gains):
    """The per-actuator pair with both sides' Gamma0_j and V0_j equal is the paper's pair:
    the plant, the observer and the three laws agree to rounding."""
    from bellowpair.model.params import ModelParams, PhysicalParams

    model = _per_actuator()
    G, V = 1e6, 2e-5
    paper = param_vector(PhysicalParams(Gamma0=G, V0=V), sim_gains)
    each = param_vector(ModelParams(model, Gamma0_LHS=G, Gamma0_RHS=G, V0_LHS=V, V0_RHS=V),
                        sim_gains, model)
    f_paper, f_each = _casadi_model(None), _casadi_model(model)
    for row in _points(envelope, rng, 50):
        row[2:4] *= 1e-3  # the compliant fluid's pressures (|P| << Gamma0)
        a = np.array(f_paper(*row, paper)).ravel()
        b = np.array(f_each(*row, each)).ravel()
        assert np.allclose(a, b, rtol=1e-10, atol=1e-12 * np.abs(a).max())


def test_the_laws_match_with_unequal_bulk_moduli(envelope, rng, sim_gains):
    """With Gamma0_LHS = 4 Gamma0_RHS and unequal dead volumes, the shipped law still
    solves its matching rows (the pressure rows of the closed loop, eq. (17))."""
    from bellowpair.model.params import ModelParams, param_layout

    model = _per_actuator()
    be = casadi_backend()
    params = ca.SX.sym("params", len(param_layout(model)))
    prm = symbolic_params(be, params, model=model)
    x, p, P1, P2, Fh, xs, F = (be.sym(n) for n in ("x", "p", "P1", "P2", "F_hat", "x_star",
                                                   "F"))
    U = ctl.control_law(x, p, (P1, P2), Fh, xs, prm, be)
    res = ctl.matching_residuals(x, p, (P1, P2), Fh, xs, U, F, prm, be, form="shipped")
    V1, V2 = plant.volumes(x, prm, be)
    G1, G2 = plant.bulk_moduli(prm)
    scale = [G1 / V1 * (ca.fabs(U[0]) + 1e-300), G2 / V2 * (ca.fabs(U[1]) + 1e-300)]
    f = ca.Function("r", [x, p, P1, P2, Fh, xs, F, params],
                    [res[2] / scale[0], res[3] / scale[1]])
    vec = param_vector(ModelParams(model, Gamma0_LHS=4e6, Gamma0_RHS=1e6, V0_LHS=3e-5,
                                   V0_RHS=1e-5), sim_gains, model)
    for row in _points(envelope, rng, 100):
        row[2:4] *= 1e-3
        r3, r4 = (float(v) for v in f(*row[:6], row[8], vec))
        assert abs(r3) < 1e-9 and abs(r4) < 1e-9
