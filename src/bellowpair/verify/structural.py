"""Checks in CasADi (so a model changed in CasADi is checked without sympy) and the proof
that the generated C evaluates the shipped law.

- ``eq13.skew`` (structural): the off-diagonal entries of ``S + S^T`` ((N+2) x (N+2)) are
  structural zeros of the CasADi expression graph;
- ``prop2.theta_pd`` (numeric-sampled): the leading principal minors of Theta as CasADi
  expressions, evaluated over the envelope for the tuning under test;
- ``shipped.generated_c`` (numeric-sampled): the compiled extension (the generated C) against
  the shipped law's sympy expressions evaluated at 40 digits, over sampled states.  The
  extension is built from ``generated/``, the paper's pair: for another model the claim is
  not applicable (no compiled C of that model is loaded).

Each takes ``model=`` (a ``ModelFile``; default the paper's pair); ``phys`` may be a
:class:`~bellowpair.model.params.ModelParams` (its model) or a ``PhysicalParams``.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import sympy as sp

from bellowpair.model import Envelope, param_vector
from bellowpair.model import controller as ctl
from bellowpair.model.backend import casadi_backend
from bellowpair.model.params import param_layout, symbolic_params
from bellowpair.model.plant import mass
from .claims import Claim
from .symbolic import is_paper, paper_model, pressure_names, resolve

__all__ = ["check_skew_structural", "check_theta_minors", "check_generated_c"]


def _model(model):
    return paper_model() if model is None else model


def check_skew_structural(s_matrix=ctl.s_matrix, model=None):
    import casadi as ca

    model = _model(model)
    be = casadi_backend()
    prm = symbolic_params(be, ca.SX.sym("params", len(param_layout(model))), model=model)
    x, F_hat, x_star = (be.sym(n) for n in ("x", "F_hat", "x_star"))
    P = [be.sym(n) for n in pressure_names(model.n_actuators)]
    S = s_matrix(x, P, F_hat, x_star, prm, be)
    size = len(P) + 2
    bad = [(i, j) for i in range(size) for j in range(size)
           if i != j and not ca.SX(S[i][j] + S[j][i]).is_zero()]
    return [Claim("eq13.skew", "shipped",
                  "off the diagonal, S + S^T is structurally zero (CasADi expression graph)",
                  "structural", not bad,
                  f"all {size * (size - 1)} off-diagonal entries of S + S^T are structural "
                  "zeros" if not bad else f"entries {bad} of S + S^T are not structural zeros")]


def check_theta_minors(gains, phys=None, theta=ctl.theta_shipped, n: int = 2001, model=None):
    import casadi as ca

    phys, model = resolve(phys, model)
    be = casadi_backend()
    params = ca.SX.sym("params", len(param_layout(model)))
    prm = symbolic_params(be, params, model=model)
    x = be.sym("x")
    T = ca.SX(3, 3)
    rows = theta(x, prm, be)
    for i in range(3):
        for j in range(3):
            T[i, j] = rows[i][j]
    minors = [T[0, 0], T[0, 0] * T[1, 1] - T[0, 1] * T[1, 0], ca.det(T)]
    f = ca.Function("theta_minors", [x, params], minors)
    env = Envelope.from_params(phys)
    span = env.x.high - env.x.low
    xs = np.linspace(env.x.low + 1e-9 * span, env.x.high - 1e-9 * span, n)
    values = np.array(f.map(n)(xs.reshape(1, -1),
                               param_vector(phys, gains, model))).reshape(3, n)
    lowest = values.min(axis=1)
    ok = bool(np.all(lowest > 0))
    return [Claim("prop2.theta_pd.sampled", "shipped",
                  "the leading minors of Theta (CasADi expressions) are positive over the "
                  f"envelope for k_p={gains.k_p:g}, k_m={gains.k_m:g}, k_i={gains.k_i:g}, "
                  f"alpha={gains.alpha:g}", "numeric-sampled", ok,
                  f"min over {n} positions: {lowest[0]:.4g}, {lowest[1]:.4g}, {lowest[2]:.4g}")]


def _shipped_exprs(s):
    U = ctl.control_law(s.x, s.p, s.P, s.F_hat, s.x_star, s.prm, s.be)
    return [*U, ctl.observer_rate(s.x, s.p, s.P, s.F_hat, s.prm, s.be),
            ctl.force_estimate(s.F_hat, s.p, s.prm)]


_GENERATED_C = ("the generated C (compiled extension) evaluates the shipped law, observer "
                "and force estimate")


def check_generated_c(gains, phys=None, n: int = 150, seed: int = 3, model=None):
    """The compiled controller (generated C) equals the shipped law evaluated exactly: the
    installed extension (built from ``generated/``) for the paper's pair, the model's own
    extension (generated, built and loaded on demand, :mod:`bellowpair.extensions`) for
    another model."""
    phys, model = resolve(phys, model)
    from bellowpair import compiled
    from .symbolic import symbols

    s = symbols(generic=False, model=model)
    xdot = sp.Symbol("xdot", real=True)
    M = mass(s.x, s.prm, s.be)
    exprs = [sp.sympify(e).subs(s.p, M * xdot) for e in _shipped_exprs(s)]
    args = [s.x, xdot, *s.P, s.F_hat, s.x_star] + [getattr(s.prm, name)
                                                   for name, _, _ in param_layout(model)]
    exact = sp.lambdify(args, exprs, modules="mpmath")
    ctl_c = compiled.Controller(phys, gains, law="shipped",
                                model=None if is_paper(model) else model)
    env = ctl_c.envelope
    rng = np.random.default_rng(seed)
    n_act = len(s.P)
    states = env.sample(n, rng, n_actuators=n_act)
    params = param_vector(phys, gains, model)
    worst = 0.0
    worst_at = None
    with mpmath.workdps(40):
        for x, v, *P in states:
            F_hat = rng.uniform(-0.5, 0.5)
            if is_paper(model):  # the pair's draw, as it always was (the recorded numbers)
                x_star = rng.uniform(env.x.low * 0.99, env.x.high * 0.99)
            else:  # inside any axis (0.99 of each end leaves one whose ends share a sign)
                x_star = rng.uniform(env.x.low + 0.005 * (env.x.high - env.x.low),
                                     env.x.high - 0.005 * (env.x.high - env.x.low))
            got = ctl_c.eval(x, v, *P, F_hat, x_star)
            want = exact(*(mpmath.mpf(float(a)) for a in (x, v, *P, F_hat, x_star,
                                                          *params)))
            for g, w in zip(got, want):
                w = float(w)
                err = abs(g - w) / max(abs(w), 1e-300)
                if err > worst:
                    worst, worst_at = err, (x, v, *P, F_hat, x_star)
    # Double precision against 40 digits: the law contains V (exp(P/Gamma0) - 1) terms whose
    # cancellation costs ~6 digits at P/Gamma0 ~ 1e-6: 1e-9 relative is an honest bound
    # (measured: ~2e-11).
    ok = worst < 1e-9 and math.isfinite(worst)
    return [Claim("shipped.generated_c", "shipped", _GENERATED_C, "numeric-sampled", ok,
                  f"{n} states x {len(exprs)} outputs against sympy at 40 digits: worst relative error "
                  f"{worst:.2e} (bound 1e-9)" + ("" if ok else f" at {worst_at}"))]
