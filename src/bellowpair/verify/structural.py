"""Checks in CasADi (so a model changed in CasADi is checked without sympy) and the proof
that the generated C evaluates the shipped law.

- ``eq13.skew`` (structural): the off-diagonal entries of ``S + S^T`` are structural zeros
  of the CasADi expression graph;
- ``prop2.theta_pd`` (numeric-sampled): the leading principal minors of Theta as CasADi
  expressions, evaluated over the envelope for the tuning under test;
- ``shipped.generated_c`` (numeric-sampled): the compiled extension (the generated C) against
  the shipped law's sympy expressions evaluated at 40 digits, over sampled states.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import sympy as sp

from bellowpair.model import Envelope, param_vector
from bellowpair.model import controller as ctl
from bellowpair.model.backend import casadi_backend
from bellowpair.model.params import PARAM_LAYOUT, symbolic_params
from bellowpair.model.plant import mass
from .claims import Claim

__all__ = ["check_skew_structural", "check_theta_minors", "check_generated_c"]


def check_skew_structural(s_matrix=ctl.s_matrix):
    import casadi as ca

    be = casadi_backend()
    prm = symbolic_params(be, ca.SX.sym("params", len(PARAM_LAYOUT)))
    x, P1, P2, F_hat, x_star = (be.sym(n) for n in ("x", "P1", "P2", "F_hat", "x_star"))
    S = s_matrix(x, P1, P2, F_hat, x_star, prm, be)
    bad = [(i, j) for i in range(4) for j in range(4)
           if i != j and not ca.SX(S[i][j] + S[j][i]).is_zero()]
    return [Claim("eq13.skew", "shipped",
                  "off the diagonal, S + S^T is structurally zero (CasADi expression graph)",
                  "structural", not bad,
                  "all 12 off-diagonal entries of S + S^T are structural zeros" if not bad
                  else f"entries {bad} of S + S^T are not structural zeros")]


def check_theta_minors(gains, phys, theta=ctl.theta_shipped, n: int = 2001):
    import casadi as ca

    be = casadi_backend()
    params = ca.SX.sym("params", len(PARAM_LAYOUT))
    prm = symbolic_params(be, params)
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
    values = np.array(f.map(n)(xs.reshape(1, -1), param_vector(phys, gains))).reshape(3, n)
    lowest = values.min(axis=1)
    ok = bool(np.all(lowest > 0))
    return [Claim("prop2.theta_pd.sampled", "shipped",
                  "the leading minors of Theta (CasADi expressions) are positive over the "
                  f"envelope for k_p={gains.k_p:g}, k_m={gains.k_m:g}, k_i={gains.k_i:g}, "
                  f"alpha={gains.alpha:g}", "numeric-sampled", ok,
                  f"min over {n} positions: {lowest[0]:.4g}, {lowest[1]:.4g}, {lowest[2]:.4g}")]


def _shipped_exprs(s):
    U1, U2 = ctl.control_law(s.x, s.p, s.P1, s.P2, s.F_hat, s.x_star, s.prm, s.be)
    return [U1, U2, ctl.observer_rate(s.x, s.p, s.P1, s.P2, s.F_hat, s.prm, s.be),
            ctl.force_estimate(s.F_hat, s.p, s.prm)]


def check_generated_c(gains, phys, n: int = 150, seed: int = 3):
    """The compiled controller (generated C) equals the shipped law evaluated exactly."""
    from bellowpair import compiled
    from .symbolic import symbols

    s = symbols(generic=False)
    xdot = sp.Symbol("xdot", real=True)
    M = mass(s.x, s.prm, s.be)
    exprs = [sp.sympify(e).subs(s.p, M * xdot) for e in _shipped_exprs(s)]
    args = [s.x, xdot, s.P1, s.P2, s.F_hat, s.x_star] + [getattr(s.prm, name)
                                                         for name, _, _ in PARAM_LAYOUT]
    exact = sp.lambdify(args, exprs, modules="mpmath")
    ctl_c = compiled.Controller(phys, gains, law="shipped")
    env = ctl_c.envelope
    rng = np.random.default_rng(seed)
    states = env.sample(n, rng)
    params = param_vector(phys, gains)
    worst = 0.0
    worst_at = None
    with mpmath.workdps(40):
        for x, v, P1, P2 in states:
            F_hat = rng.uniform(-0.5, 0.5)
            x_star = rng.uniform(env.x.low * 0.99, env.x.high * 0.99)
            got = ctl_c.eval(x, v, P1, P2, F_hat, x_star)
            want = exact(*(mpmath.mpf(float(a)) for a in (x, v, P1, P2, F_hat, x_star,
                                                          *params)))
            for g, w in zip(got, want):
                w = float(w)
                err = abs(g - w) / max(abs(w), 1e-300)
                if err > worst:
                    worst, worst_at = err, (x, v, P1, P2, F_hat, x_star)
    # Double precision against 40 digits: the law contains V (exp(P/Gamma0) - 1) terms whose
    # cancellation costs ~6 digits at P/Gamma0 ~ 1e-6: 1e-9 relative is an honest bound
    # (measured: ~2e-11).
    ok = worst < 1e-9 and math.isfinite(worst)
    return [Claim("shipped.generated_c", "shipped",
                  "the generated C (compiled extension) evaluates the shipped law, observer "
                  "and force estimate", "numeric-sampled", ok,
                  f"{n} states x 4 outputs against sympy at 40 digits: worst relative error "
                  f"{worst:.2e} (bound 1e-9)" + ("" if ok else f" at {worst_at}"))]
