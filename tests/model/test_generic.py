"""model: the plant and the law for N actuators on one axis, from a model file.

The derivation is the paper's (matching with equal shares of the force error, see
``bellowpair.model.controller``); these tests check, numerically on CasADi at random states
inside each model's envelope, what it must give for every N: the pressure rows of the
matching equations solved exactly, the shares summing to one (row 2), Proposition 2's
identity ``Psi_dot = -x_bar^T Theta x_bar`` along the closed loop, and a spring's force in
the equilibrium.  ``make verify`` proves the same exactly; here it is a fast guard."""

import casadi as ca
import numpy as np
import pytest

from bellowpair.model import GAIN_PRESETS, Envelope, PhysicalParams
from bellowpair.model import controller as ctl
from bellowpair.model import plant
from bellowpair.model.backend import casadi_backend
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.model.params import (PARAM_LAYOUT, ModelParams, model_values, param_layout,
                                     param_vector, symbolic_params)

EXAMPLES = sorted((PAPER_MODEL.parent / "examples").glob("*.toml"))
MODELS = [PAPER_MODEL, *EXAMPLES]


@pytest.fixture(scope="module", params=MODELS, ids=lambda p: p.stem)
def model(request):
    return load_model(request.param)


def _symbols(model):
    be = casadi_backend()
    params = ca.SX.sym("params", len(param_layout(model)))
    prm = symbolic_params(be, params, model)
    n = model.n_actuators
    x, p, Fh, xs, F = (be.sym(k) for k in ("x", "p", "F_hat", "x_star", "F"))
    P = [be.sym(f"P{j}") for j in range(1, n + 1)]
    return be, params, prm, x, p, P, Fh, xs, F


def _points(model, rng, k):
    """``k`` rows (x, p, P_1..P_N, F_hat, x_star, F) inside the model's envelope."""
    env = Envelope.from_params(ModelParams(model))
    span = env.x.high - env.x.low
    n = model.n_actuators
    x = rng.uniform(env.x.low + 0.05 * span, env.x.high - 0.05 * span, k)
    xs = rng.uniform(env.x.low + 0.1 * span, env.x.high - 0.1 * span, k)
    return np.column_stack([x, rng.uniform(-1e-3, 1e-3, k),
                            *[rng.uniform(-2e4, 2e4, k) for _ in range(n)],
                            rng.uniform(-2, 2, k), xs, rng.uniform(-2, 2, k)])


def test_the_paper_files_layout_is_the_pairs():
    paper = load_model(PAPER_MODEL)
    assert param_layout(paper) == param_layout() == PARAM_LAYOUT
    gains = GAIN_PRESETS["simulation"]
    assert param_vector(ModelParams(paper), gains, paper) == param_vector(PhysicalParams(), gains)
    assert Envelope.from_params(ModelParams(paper)) == Envelope.from_params(PhysicalParams())


def test_model_params_are_checked_in_one_line():
    m = load_model(EXAMPLES[0])
    with pytest.raises(ParameterError, match=r"model.k_s = 1 .*a parameter of cylinder_pair"):
        ModelParams(m, k_s=1)
    with pytest.raises(ParameterError, match=r"model.Gamma0 = -1.0 .*> 0 Pa"):
        ModelParams(m, Gamma0=-1.0)
    with pytest.raises(ParameterError, match=r"rig.R = nan .*finite"):
        ModelParams(m, name="rig", R=float("nan"))
    # Values at which the file's checks fail are refused like the file would be.
    with pytest.raises(ParameterError, match=r"cylinder_pair with stroke = 0.08\).*actuator "
                                             r"'LHS'.volume = .*finite volume > 0"):
        ModelParams(m, stroke=0.08)
    with pytest.raises(ParameterError, match=r"axis = .*x_min < x_max"):
        ModelParams(m, stroke=-0.01)
    changed = ModelParams(m, R=7.0)
    assert changed.R == 7.0 and changed.replace(m=0.5).R == 7.0 and changed.P_atm == 1e5
    assert model_values(changed, m)["R"] == 7.0
    with pytest.raises(ParameterError, match=r"model parameters = .*values of"):
        model_values({"R": 1.0}, m)


def test_the_law_solves_every_pressure_row_and_row_1_and_2_hold(model):
    """Open loop (7) = the shipped closed loop: the pressure rows by construction (solved
    for U_j), row 1 structurally, row 2 because the shares sum to one."""
    be, params, prm, x, p, P, Fh, xs, F = _symbols(model)
    n = model.n_actuators
    U = ctl.control_law(x, p, P, Fh, xs, prm, be)
    assert len(U) == n
    res = ctl.matching_residuals(x, p, P, Fh, xs, list(U), F, prm, be, form="shipped")
    Vs = plant.volumes(x, prm, be)
    scale = [G / V * (ca.fabs(u) + 1e-300) for G, V, u in zip(plant.bulk_moduli(prm), Vs, U)]
    # Row 2 scaled by the size of its terms (the pressures' force).
    force = sum((ca.fabs(Pj * Aj) for Pj, Aj in zip(P, plant.areas(x, prm, be))), 0) + 1
    f = ca.Function("r", [x, p, *P, Fh, xs, F, params],
                    [res[0], res[1] / force] + [res[2 + j] / scale[j] for j in range(n)])
    vec = param_vector(ModelParams(model), GAIN_PRESETS["simulation"], model)
    rng = np.random.default_rng(12)
    for row in _points(model, rng, 100):
        r = [float(v) for v in f(*row, vec)]
        assert r[0] == 0.0
        assert abs(r[1]) < 1e-9
        assert max(abs(v) for v in r[2:]) < 1e-9


def test_the_shares_of_the_force_error_sum_to_one(model):
    be, params, prm, x, p, P, Fh, xs, F = _symbols(model)
    S = ctl.s_matrix(x, P, Fh, xs, prm, be)
    s = ctl.varsigma(x, P, Fh, xs, prm, be)
    n = len(P)
    assert len(S) == len(S[0]) == n + 2
    lhs = sum((S[1][2 + j] * be.diff(s, P[j]) for j in range(n)), 0)
    rhs = 1 + prm.k_m * be.diff(s, x)
    shares = [S[1][2 + j] * be.diff(s, P[j]) / rhs for j in range(n)]
    f = ca.Function("s", [x, *P, Fh, xs, params], [lhs - rhs, *shares])
    vec = param_vector(ModelParams(model), GAIN_PRESETS["simulation"], model)
    for row in _points(model, np.random.default_rng(3), 20):
        out = [float(v) for v in f(row[0], *row[2:2 + n], row[2 + n], row[3 + n], vec)]
        assert abs(out[0]) < 1e-9 * (1 + abs(out[0]))
        assert out[1:] == pytest.approx([1 / n] * n, rel=1e-12)
        # Skew: S_j2 = -S_2j.
    assert all(ca.is_equal(ca.simplify(S[2 + j][1] + S[1][2 + j]), ca.SX(0))
               for j in range(n))


def test_psi_dot_is_minus_the_quadratic_form_along_the_closed_loop(model):
    """Proposition 2 for N actuators, numerically: Psi_dot = -x_bar^T Theta x_bar."""
    be, params, prm, x, p, P, Fh, xs, F = _symbols(model)
    U = ctl.control_law(x, p, P, Fh, xs, prm, be)
    rates = plant.dynamics(x, p, P, list(U), F, prm, be) + [ctl.observer_rate(x, p, P, Fh,
                                                                               prm, be)]
    Psi = ctl.lyapunov_function(x, p, P, Fh, xs, F, prm, be)
    psi_dot = sum((be.diff(Psi, v) * r for v, r in zip([x, p, *P, Fh], rates)), 0)
    xb = ctl.lyapunov_state(x, p, P, Fh, xs, F, prm, be)
    T = ctl.theta_shipped(x, prm, be)
    quad = sum((xb[i] * T[i][j] * xb[j] for i in range(3) for j in range(3)), 0)
    f = ca.Function("psi", [x, p, *P, Fh, xs, F, params], [psi_dot + quad, quad])
    vec = param_vector(ModelParams(model), GAIN_PRESETS["simulation"], model)
    for row in _points(model, np.random.default_rng(5), 50):
        diff, q = (float(v) for v in f(*row, vec))
        assert abs(diff) <= 1e-7 * (abs(q) + 1e-9)
    assert float(ca.Function("t", [x, params], [T[2][2]])(0.0, vec)) == \
        pytest.approx(model.n_actuators * GAIN_PRESETS["simulation"].k_i)


def test_a_spring_holds_the_equilibrium_and_enters_varsigma():
    """One piston against a spring: at x = x*, p = 0, F_hat = F and P A = k_s (x - x_s) + F
    every rate vanishes, so the spring's force is part of the equilibrium the law holds."""
    m = load_model(PAPER_MODEL.parent / "examples" / "single_piston.toml")
    be, params, prm, x, p, P, Fh, xs, F = _symbols(m)
    A = plant.areas(x, prm, be)[0]
    k_s, x_s = m.parameters["k_s"], m.parameters["x_s"]
    U = ctl.control_law(x, p, P, Fh, xs, prm, be)
    rates = plant.dynamics(x, p, P, list(U), F, prm, be) + [ctl.observer_rate(x, p, P, Fh,
                                                                               prm, be)]
    f = ca.Function("eq", [x, p, *P, Fh, xs, F, params], rates + [A])
    vec = param_vector(ModelParams(m), GAIN_PRESETS["simulation"], m)
    x_star, load = 0.004, 0.5
    area = float(f(x_star, 0, 0, load, x_star, load, vec)[-1])
    P_eq = (k_s * (x_star - x_s) + load) / area
    out = [float(v) for v in f(x_star, 0.0, P_eq, load, x_star, load, vec)]
    xdot, pdot, Pdot, F_hat_dot = out[:-1]
    # Round-off only: a force of 1e-9 N, a pressure rate of 1e-3 Pa/s (P_eq = 16.5 kPa).
    assert P_eq > 0 and xdot == 0.0 and abs(pdot) < 1e-9 and abs(Pdot) < 1e-3
    assert abs(F_hat_dot) < 1e-8
    # Without the spring in varsigma the same point is not an equilibrium.
    assert abs(float(f(x_star, 0.0, load / area, load, x_star, load, vec)[1])) > 1.0


def test_every_function_reads_its_model_from_prm():
    """Two models side by side in one process: nothing global decides which one is used."""
    three = load_model(PAPER_MODEL.parent / "examples" / "three_on_one_axis.toml")
    one = load_model(PAPER_MODEL.parent / "examples" / "single_piston.toml")
    be = casadi_backend()
    x = be.sym("x")
    assert len(plant.volumes(x, symbolic_params(be, None, three), be)) == 3
    assert len(plant.volumes(x, symbolic_params(be, None, one), be)) == 1
    assert len(plant.volumes(x, PhysicalParams(), be)) == 2
    with pytest.raises(ValueError, match="P: 2 values for a model of 3 actuators"):
        ctl.varsigma(x, [be.sym("a"), be.sym("b")], 0, 0, symbolic_params(be, None, three), be)
