"""The co-contraction laws' claims (beyond the paper): ``cocontraction.*`` (the mean pressure
held at ``P_c``) and ``floor.*`` (the pressures' smooth minimum held at ``P_floor``).

The laws are derived in :mod:`bellowpair.model.controller` (``control_law_cocontraction``);
here every step the stability argument rests on is checked for the declared model, the
identities exactly (sympy, unspecified volumes ``V_1(x) ... V_N(x)``; for the floor law an
unspecified common-mode function ``L_min(P_1, ..., P_N)``, so they hold for any smooth one),
the conditions on the model's geometry over its axis:

- ``LAW.matching`` (exact): open loop (7) under the law *is* the designed closed loop, every
  row (row 2 only through the shares ``J S_2 = b``, the pressure rows by construction);
- ``LAW.structure`` (exact): the closed-loop matrix is skew-symmetric but for its
  dissipation ``diag(0, k_m (R - alpha M)) + J^-1 K J^-T`` with ``J (J^-1 K J^-T) J^T =
  K = diag(N k_i, k_c, ..., k_c)``: positive semi-definite under Remark 3's bound;
- ``LAW.theta_pd`` (exact): ``Theta_c > 0`` iff the shipped conditions hold and ``k_c > 0``;
- ``LAW.lyapunov_derivative`` (exact): ``Psi_c dot = -x_bar_c^T Theta_c x_bar_c`` along the
  full closed loop (observer included), ``x_bar_c = (p, zeta, varsigma, eta)``;
- ``LAW.null_rate`` (exact): each null-space coordinate obeys ``eta dot = -k_c eta``;
- ``LAW.coordinates``: ``det J != 0`` over the axis, so ``(varsigma, eta)`` are coordinates
  of the pressures (this is what replaces the paper's proviso ``A1 != -A2``);
- ``LAW.equilibrium``: ``x_bar_c = 0`` is one point;
- ``LAW.global``: ``Psi_c`` is radially unbounded in ``(x - x*, p, zeta, P)``, without the
  proviso;
- ``floor.below_min`` (exact): the smooth minimum is never above ``min_j P_j`` (so
  ``P_floor`` is a floor of every pressure at the equilibrium);
- ``LAW.generated_c`` (numeric-sampled): the compiled law equals the model's at 40 digits.

For one actuator there is no null space: the claims are not applicable, and
``LAW.reduces_to_shipped`` checks that the law is then the shipped law.
"""

from __future__ import annotations

import math

import mpmath
import numpy as np
import sympy as sp

from bellowpair.model import controller as ctl
from bellowpair.model import plant
from bellowpair.model.backend import determinant
from bellowpair.model.controller import LAW_INPUT_DEFAULTS, CoContraction
from bellowpair.model.params import param_layout, param_vector
from .claims import Claim, not_applicable
from .symbolic import find_counterexample, is_paper, resolve, symbols
from .symbolic import is_zero as _is_zero


def is_zero(expr) -> bool:
    """:func:`~.symbolic.is_zero` over one denominator first: these identities carry the
    coordinates' inverse Jacobian."""
    return _is_zero(expr, together_first=True)

__all__ = ["LAWS", "check_law", "check_generated_c_law", "ALL_LAWS"]

#: The co-contraction laws and their common-mode function.
LAWS = {"cocontraction": "mean", "floor": "floor"}


def _cc(law: str, generic: bool = True) -> CoContraction:
    k_c = sp.Symbol("k_c", positive=True)
    if LAWS[law] == "mean":
        return CoContraction(sp.Symbol("P_c", real=True), k_c, "mean")
    return CoContraction(sp.Symbol("P_floor", real=True), k_c, "floor",
                         sp.Symbol("w", positive=True))


def _level_text(law: str) -> str:
    return ("the mean pressure held at P_c" if LAWS[law] == "mean"
            else "the pressures' smooth minimum held at P_floor")


def _concrete(expr, cc):
    """``expr`` with the law's inputs at their defaults (:data:`~bellowpair.model.
    controller.LAW_INPUT_DEFAULTS`) and the generic ``L_min`` replaced by the smooth minimum
    itself: what a counterexample evaluates."""
    from bellowpair.model.backend import sympy_backend

    expr = sp.sympify(expr)
    if cc.width is not None:
        softmin = sympy_backend().softmin
        expr = expr.replace(sp.Function("L_min"),
                            lambda *args: softmin(list(args), cc.width)).doit()
    level = "P_c" if cc.mode == "mean" else "P_floor"
    values = {cc.level: LAW_INPUT_DEFAULTS[level], cc.k_c: LAW_INPUT_DEFAULTS["k_c"]}
    if cc.width is not None:
        values[cc.width] = LAW_INPUT_DEFAULTS["w"]
    return expr.xreplace({k: sp.Float(v) for k, v in values.items()})


def _fail(cid, statement, residual, s, detail, cc=None, **kw):
    cex = find_counterexample(residual if cc is None else _concrete(residual, cc), s)
    detail = f"{detail}; {cex}" + ("" if cc is None else " (the law's inputs at their "
                                                          "defaults)")
    return Claim(cid, "shipped", statement, "exact", False, detail,
                 residual=str(residual)[:400], counterexample=cex.as_dict(), **kw)


def _closed(s, cc):
    x, p, P, F_hat, prm, be = s.x, s.p, s.P, s.F_hat, s.prm, s.be
    zeta = ctl.estimation_error(F_hat, p, s.F, prm)
    F_hat_dot = ctl.observer_rate(x, p, P, F_hat, prm, be)
    return ctl.closed_loop_cocontraction(x, p, P, F_hat, s.x_star, zeta, F_hat_dot, cc,
                                         prm, be)


def _rates(s, cc, law_fn):
    x, p, P, F_hat, prm, be = s.x, s.p, s.P, s.F_hat, s.prm, s.be
    U = law_fn(x, p, P, F_hat, s.x_star, cc, prm, be)
    rates = list(plant.dynamics(x, p, P, U, s.F, prm, be))
    rates.append(ctl.observer_rate(x, p, P, F_hat, prm, be))
    return rates


def _axis_points(phys, model, n: int = 401):
    from .exact import exact_axis

    lo, hi = exact_axis(phys, model)
    return lo, hi, [lo + (hi - lo) * sp.Rational(k, n + 1) for k in range(1, n + 1)]


def _det_text(n: int, law: str) -> str:
    common = "1/N, ..., 1/N" if LAWS[law] == "mean" else "the softmax weights w_j"
    return f"det J, J = (A1..A{n}; {common}; e_k - e_(k+1))" if n > 2 else (
        "det J = (A1 - A2)/2" if LAWS[law] == "mean" else "det J = A1 w2 - A2 w1")


def _coordinates_claim(law, phys, model):
    """``det J != 0`` over the axis (and the equilibrium / global claims that rest on it)."""
    from .exact import _zeros

    s = symbols(generic=False, model=model)
    n = s.n
    x = s.x
    from .exact import _numeric_areas

    A = list(_numeric_areas(s, phys))
    lo, hi, points = _axis_points(phys, model)
    rest = [[(1 if j == k - 1 else -1 if j == k else 0) for j in range(n)]
            for k in range(1, n - 1)]
    if LAWS[law] == "mean":
        J = [A, [sp.Rational(1, n)] * n] + rest
        det = sp.expand(determinant(J))
        zeros, exact_mid, identically, _pts = _zeros(det, x, lo, hi)
        ok = not zeros
        constant = x not in det.free_symbols
        method = "exact" if constant or identically else "numeric-sampled"
        where = (f"{det} (a non-zero constant)" if constant and ok else
                 "keeps its sign at 400 points of the axis" if ok else
                 f"vanishes at x = {', '.join(f'{z:.6g}' for z in zeros)} m")
        detail = f"{_det_text(n, law)} {where}" + ("" if ok else ": (varsigma, eta) are "
                                                   "not coordinates of the pressures there")
        return ok, method, detail
    # floor: J = (A; w; e_k - e_{k+1}) with w_j > 0, sum w_j = 1.  det J is linear in w:
    # det J = sum_j w_j c_j(x) with c_j the cofactors; it keeps one sign for every
    # admissible w iff all c_j(x) share a strict sign (then det J is a positive combination).
    wsym = [sp.Symbol(f"w{j}", positive=True) for j in range(1, n + 1)]
    J = [A, wsym] + rest
    det = sp.expand(determinant(J))
    cof = [sp.expand(sp.diff(det, w)) for w in wsym]
    f = [sp.lambdify(x, c, modules="mpmath") for c in cof]
    with mpmath.workdps(30):
        values = [[float(fj(mpmath.mpf(pt))) for fj in f] for pt in points]
    pos = all(all(v > 0 for v in row) for row in values)
    neg = all(all(v < 0 for v in row) for row in values)
    ok = pos or neg
    cof_text = ", ".join(f"c{j}" for j in range(1, n + 1))
    detail = (f"det J = sum_j w_j c_j(x) with the softmax weights w_j > 0 "
              f"(sum 1); the cofactors ({cof_text}) "
              + ("share one strict sign at 400 points of the axis, so det J != 0 for every "
                 "pressure" if ok else "do not share a strict sign on the axis: det J can "
                 "vanish, (varsigma, eta) are not coordinates of the pressures there"))
    return ok, "numeric-sampled", detail


def check_law(law: str, phys=None, model=None, *, control_law=ctl.control_law_cocontraction,
              s_matrix=ctl.s_matrix_cocontraction, theta=ctl.theta_cocontraction,
              softmin=None) -> list:
    """Every claim of the co-contraction law ``law`` (``"cocontraction"`` or ``"floor"``)
    for ``model`` (default the paper's pair) and its parameters ``phys``.

    ``control_law``, ``s_matrix``, ``theta`` (the model's by default) and ``softmin`` (a
    function ``(values, width) -> expr``; default the backend's) are the functions the
    claims rest on, so that a test can feed a wrong variant and see it fail."""
    if law not in LAWS:
        raise ValueError(f"law = {law!r} is not known: expected one of {sorted(LAWS)}")
    phys, model = resolve(phys, model)
    s = symbols(model=model)
    n = s.n
    cc = _cc(law)
    level = _level_text(law)
    ids = ("matching", "structure", "theta_pd", "lyapunov_derivative", "null_rate",
           "coordinates", "equilibrium", "global") + (("below_min",) if law == "floor"
                                                       else ())
    if n == 1:
        diff = [a - b for a, b in zip(
            control_law(s.x, s.p, s.P, s.F_hat, s.x_star, cc, s.prm, s.be),
            ctl.control_law(s.x, s.p, s.P, s.F_hat, s.x_star, s.prm, s.be))]
        ok = all(is_zero(d) for d in diff)
        out = [Claim(f"{law}.reduces_to_shipped", "shipped",
                     "with one actuator (no null space) the law is the shipped law", "exact",
                     ok, "U1 of both laws agree identically (any V1(x))" if ok else
                     "the laws differ")]
        out += [not_applicable(f"{law}.{i}", "shipped", f"{law}: {i}", "exact",
                               "N = 1: the pressure has no null space to regulate (the law "
                               "is the shipped law, see reduces_to_shipped)") for i in ids]
        return out

    out = []
    x, p, P, F_hat, prm, be = s.x, s.p, s.P, s.F_hat, s.prm, s.be
    rates = _rates(s, cc, control_law)
    closed = _closed(s, cc)
    bad = [k + 1 for k, (r, c) in enumerate(zip(rates[:-1], closed)) if not is_zero(r - c)]
    stmt = (f"open loop (7) under the {law} law is the designed closed loop S_c grad H_dc "
            f"(+zeta, observer feed-forward), every row ({level})")
    out.append(Claim(f"{law}.matching", "shipped", stmt, "exact", not bad,
                     "rows 1-2 match through the shares J S_2 = (1 + k_m d_x varsigma, 0, "
                     "...); the pressure rows by the law (verified exactly)" if not bad
                     else f"rows {bad} do not match"))

    S = s_matrix(x, P, F_hat, s.x_star, cc, prm, be)
    size = n + 2
    skew_bad = [(i, j) for i in range(size) for j in range(size) if i != j and
                not (i >= 2 and j >= 2) and not is_zero(S[i][j] + S[j][i])]
    J = ctl.coordinate_jacobian(x, P, F_hat, s.x_star, cc, prm, be)
    R_PP = [[-(S[2 + i][2 + j] + S[2 + j][2 + i]) / 2 for j in range(n)] for i in range(n)]
    K = [n * prm.k_i] + [cc.k_c] * (n - 1)
    congruent = all(is_zero(sum(J[a][i] * R_PP[i][j] * J[b][j] for i in range(n)
                                for j in range(n)) - (K[a] if a == b else 0))
                    for a in range(n) for b in range(n))
    M = plant.mass(x, prm, be)
    S22_ok = is_zero(S[1][1] + prm.k_m * (prm.R - prm.alpha * M))
    ok = not skew_bad and congruent and S22_ok
    k_text = f"diag({n} k_i" + ", k_c" * (n - 1) + ")"
    out.append(Claim(
        f"{law}.structure", "shipped",
        "the closed-loop matrix is skew-symmetric but for a positive semi-definite "
        "dissipation", "exact", ok,
        f"S_c + S_c^T vanishes off the pressure block; dissipation diag(0, k_m (R - alpha "
        f"M)) + R_PP with J R_PP J^T = {k_text} (verified exactly): PSD <=> alpha <= R/M, "
        "k_i, k_c >= 0" if ok else
        f"skew part wrong at {skew_bad}" if skew_bad else
        "J R_PP J^T is not K" if not congruent else "S_22 is not -k_m (R - alpha M)"))

    T = theta(x, cc, prm, be)
    Ts = ctl.theta_shipped(x, prm, be)
    det_ok = is_zero(sp.Matrix(T).det() - sp.Matrix(Ts).det() * cc.k_c ** (n - 1))
    block_ok = all(is_zero(T[i][j] - Ts[i][j]) for i in range(3) for j in range(3))
    diag_ok = all(T[3 + k][3 + k] == cc.k_c and all(T[3 + k][j] == 0 for j in range(size)
                                                     if j != 3 + k) for k in range(n - 1))
    ok = det_ok and block_ok and diag_ok
    out.append(Claim(f"{law}.theta_pd", "shipped",
                     "Theta_c > 0 <=> k_i > 0, (R - alpha M) alpha k_m > 1/4 and k_c > 0",
                     "exact", ok,
                     f"Theta_c = Theta (shipped) (+) k_c I_{n - 1}: its minors are the shipped "
                     "ones, then those times powers of k_c" if ok else
                     "Theta_c is not Theta (+) k_c I"))

    Psi = ctl.lyapunov_function_cocontraction(x, p, P, F_hat, s.x_star, s.F, cc, prm, be)
    psi_dot = sum(sp.diff(Psi, v) * r for v, r in zip(s.rates_of, rates))
    xb = ctl.lyapunov_state_cocontraction(x, p, P, F_hat, s.x_star, s.F, cc, prm, be)
    quad = sum(xb[i] * T[i][j] * xb[j] for i in range(size) for j in range(size))
    stmt = (f"Psi_c dot = -x_bar_c^T Theta_c x_bar_c along the full closed loop (x, p, "
            f"pressures and F_hat evolving, F constant), x_bar_c = (p, zeta, varsigma, eta)")
    res = psi_dot + quad
    if is_zero(res):
        out.append(Claim(f"{law}.lyapunov_derivative", "shipped", stmt, "exact", True,
                         "Psi_c dot + x_bar_c^T Theta_c x_bar_c = 0 identically (any V_j(x)"
                         + ("" if LAWS[law] == "mean" else ", any smooth L_min") + ")"))
    else:
        out.append(_fail(f"{law}.lyapunov_derivative", stmt, res, s, "residual != 0", cc))

    eta = ctl.null_coordinates(P, cc, be)
    bad = [k + 1 for k, e in enumerate(eta)
           if not is_zero(sum(sp.diff(e, v) * r for v, r in zip(s.rates_of, rates))
                          + cc.k_c * e)]
    out.append(Claim(f"{law}.null_rate", "shipped",
                     "every null-space coordinate decays as eta dot = -k_c eta, whatever the "
                     "position, force and observer do", "exact", not bad,
                     f"verified exactly for eta_1 .. eta_{n - 1}" if not bad
                     else f"eta_{bad} do not"))

    ok, method, detail = _coordinates_claim(law, phys, model)
    out.append(Claim(f"{law}.coordinates", "shipped",
                     "(varsigma, eta) are coordinates of the pressures at every position of "
                     "the axis (det J != 0)", method, ok, detail))
    coords_ok, coords_method = ok, method

    out.append(_equilibrium(law, s, cc, rates, coords_ok, coords_method))
    glob = ("Psi_c is radially unbounded in (x - x*, p, zeta, P) without the proviso A1 != "
            "-A2: it grows with (varsigma, eta)")
    if LAWS[law] == "mean":
        gdetail = ("(varsigma, eta) is affine in P with det J != 0 (coordinates), so |P| -> "
                   "infinity drives |(varsigma, eta)| -> infinity")
    else:
        gdetail = ("det J != 0 for every pressure (coordinates) and eta_1 = L_min - P_floor "
                   "grows without bound along every direction of constant varsigma (its "
                   "gradient, the softmax weights, is positive and the null directions of "
                   "the areas are not orthogonal to it where det J != 0)")
    out.append(Claim(f"{law}.global", "shipped", glob, coords_method, coords_ok,
                     gdetail if coords_ok else "not coordinates (see coordinates)"))
    if law == "floor":
        out.append(_below_min(s, cc, softmin))
    return out


def _equilibrium(law, s, cc, rates, coords_ok, coords_method):
    x, P, F_hat, prm, be = s.x, s.P, s.F_hat, s.prm, s.be
    n = s.n
    stmt = "x_bar_c = 0 is one point: x = x*, p = 0, F_hat = F and one pressure vector"
    on = {s.p: 0, s.F: F_hat}
    if LAWS[law] == "mean":
        # Solve varsigma = 0, eta = 0 (linear in P) exactly, then check every rate vanishes.
        eqs = [ctl.varsigma(x, P, F_hat, s.x_star, prm, be)] + list(
            ctl.null_coordinates(P, cc, be))
        sol = sp.solve(eqs, list(P), dict=True)
        if len(sol) != 1:
            return Claim(f"{law}.equilibrium", "shipped", stmt, "exact", False,
                         f"varsigma = 0, eta = 0 has {len(sol)} solutions in P")
        at = {**on, **sol[0]}
        rest = [sp.sympify(r).subs(at) for r in rates]
        pdot_ok = is_zero(rest[1] + prm.k_p * prm.k_m * (x - s.x_star))
        star = [sp.sympify(r).subs(x, s.x_star) for r in rest]
        ok = pdot_ok and all(is_zero(r) for r in star) and coords_ok
        return Claim(f"{law}.equilibrium", "shipped", stmt, "exact" if coords_method ==
                     "exact" else "numeric-sampled", ok,
                     "on x_bar_c = 0 the pressures are the unique solution of varsigma = 0, "
                     "mean(P) = P_c" + (", P_k = P_(k+1)" if n > 2 else "")
                     + "; pdot = -k_p k_m (x - x*), and at x = x* every rate vanishes "
                       "(verified exactly): the equilibrium is a point" if ok else
                     "the equilibrium is not the point the analysis gives")
    # floor: uniqueness from the coordinates (det J != 0 everywhere, and eta_1 monotone along
    # the lines of constant varsigma); that the point is an equilibrium, exactly: on
    # varsigma = 0, eta = 0 every rate vanishes at x = x*.
    sig = ctl.varsigma(x, P, F_hat, s.x_star, prm, be)
    eta = ctl.null_coordinates(P, cc, be)
    rest = [sp.sympify(r).subs(on) for r in rates]
    # At p = 0, F = F_hat the closed loop gives J Pdot = -K (varsigma, eta) + (dF_hat/dt, 0,
    # ..., 0) and pdot = -k_p k_m (x - x*) + varsigma: all vanish on x = x*, z = 0.
    J = ctl.coordinate_jacobian(x, P, F_hat, s.x_star, cc, prm, be)
    K = [n * prm.k_i] + [cc.k_c] * (n - 1)
    zs = [sig] + list(eta)
    feed = [rest[-1]] + [0] * (n - 1)
    ok_rows = all(is_zero(sum(J[a][j] * rest[2 + j] for j in range(n)) + K[a] * zs[a]
                          - feed[a]) for a in range(n))
    pdot_ok = is_zero(rest[1] - (-prm.k_p * prm.k_m * (x - s.x_star) + sig))
    fdot_ok = is_zero(rest[-1] - prm.alpha * rest[1])
    ok = ok_rows and pdot_ok and fdot_ok and coords_ok
    return Claim(f"{law}.equilibrium", "shipped", stmt, coords_method, ok,
                 "at p = 0, F = F_hat: pdot = -k_p k_m (x - x*) + varsigma, dF_hat/dt = alpha "
                 "pdot and J Pdot = -K (varsigma, eta) + (dF_hat/dt, 0, ...) (verified "
                 "exactly), so the rates vanish exactly on x = x*, "
                 "varsigma = 0, eta = 0, one pressure vector (det J != 0, coordinates)"
                 if ok else "the equilibrium is not the point the analysis gives")


def _below_min(s, cc, softmin=None):
    """``L_min(P) <= P_j`` for every ``j``: ``L_min - P_j = -w log(1 + sum_(k != j)
    exp(-(P_k - P_j)/w))``, checked exactly on the real smooth minimum."""
    from bellowpair.model.backend import sympy_backend

    softmin = softmin or sympy_backend().softmin
    P, w = s.P, cc.width
    L = softmin(list(P), w)
    ok = True
    for j, Pj in enumerate(P):
        others = sum((sp.exp(-(Pk - Pj) / w) for k, Pk in enumerate(P) if k != j), 0)
        form = -w * sp.log(1 + others)
        ok = ok and is_zero(sp.expand(sp.exp(-L / w) - sp.exp(-form / w - Pj / w)))
    return Claim("floor.below_min", "shipped",
                 "the smooth minimum -w log(sum_j exp(-P_j/w)) is never above min_j P_j, so "
                 "at the equilibrium every pressure is >= P_floor", "exact", ok,
                 "L_min - P_j = -w log(1 + sum_(k != j) exp(-(P_k - P_j)/w)) <= 0 (verified "
                 "exactly; the log of 1 + a positive sum is positive); the lowest pressure "
                 "settles within w log N of P_floor" if ok else "the identity does not hold")


def check_generated_c_law(law: str, gains, phys=None, n: int = 60, seed: int = 5,
                          model=None) -> list:
    """The compiled co-contraction law (generated C) against the model's, at 40 digits."""
    from bellowpair import compiled

    phys, model = resolve(phys, model)
    s = symbols(generic=False, model=model)
    cid = f"{law}.generated_c"
    stmt = f"the generated C (compiled extension) evaluates the {law} law and the observer"
    xdot = sp.Symbol("xdot", real=True)
    names = [name for name, _unit in ctl.LAW_INPUTS[law]]
    inputs = [sp.Symbol(name, real=True) if name == "P_c" or name == "P_floor" else
              sp.Symbol(name, positive=True) for name in names]
    values = dict(zip(names, inputs))
    if LAWS[law] == "mean":
        cc = CoContraction(values["P_c"], values["k_c"], "mean")
    else:
        cc = CoContraction(values["P_floor"], values["k_c"], "floor", values["w"])
    U = ctl.control_law_cocontraction(s.x, s.p, s.P, s.F_hat, s.x_star, cc, s.prm, s.be)
    M = plant.mass(s.x, s.prm, s.be)
    exprs = [sp.sympify(e).subs(s.p, M * xdot) for e in
             (*U, ctl.observer_rate(s.x, s.p, s.P, s.F_hat, s.prm, s.be),
              ctl.force_estimate(s.F_hat, s.p, s.prm))]
    args = [s.x, xdot, *s.P, s.F_hat, s.x_star, *inputs] + [
        getattr(s.prm, name) for name, _, _ in param_layout(model)]
    exact = sp.lambdify(args, exprs, modules="mpmath")
    ctl_c = compiled.Controller(phys, gains, law=law, model=None if is_paper(model) else model)
    env = ctl_c.envelope
    rng = np.random.default_rng(seed)
    states = env.sample(n, rng, n_actuators=s.n)
    params = param_vector(phys, gains, model)
    low, span = env.pressure.low, env.pressure.high - env.pressure.low
    errors, sizes, where = [], [], []
    with mpmath.workdps(40):
        for x, v, *P in states:
            F_hat = rng.uniform(-0.5, 0.5)
            x_star = rng.uniform(env.x.low + 0.005 * (env.x.high - env.x.low),
                                 env.x.high - 0.005 * (env.x.high - env.x.low))
            level = low + rng.uniform(0.05, 0.95) * span
            extra = {"P_c": level, "P_floor": level,
                     "k_c": rng.uniform(0.1, 10.0), "w": rng.uniform(0.01, 0.1) * span}
            law_in = [extra[name] for name in names]
            got = ctl_c.eval(x, v, *P, F_hat, x_star, *law_in)
            want = exact(*(mpmath.mpf(float(a)) for a in (x, v, *P, F_hat, x_star, *law_in,
                                                          *params)))
            errors.append([abs(g - float(w_)) for g, w_ in zip(got, want)])
            sizes.append([abs(float(w_)) for w_ in want])
            where.append((x, v, *P, F_hat, x_star, *law_in))
    # Normwise: each output's error against its largest magnitude over the samples.  A
    # flow passes through zero inside the envelope (where the law's terms cancel), and
    # there a pointwise relative error measures the cancellation, not the C: with a
    # compliant fluid (Gamma0 ~ 1e6 Pa) it reached 3e-8 where the normwise error is 6e-12.
    errors, sizes = np.asarray(errors), np.asarray(sizes)
    scale = np.maximum(sizes.max(axis=0), 1e-300)
    normwise = errors / scale
    k_worst = np.unravel_index(int(np.argmax(normwise)), normwise.shape)
    worst = float(normwise[k_worst])
    ok = worst < 1e-9 and math.isfinite(worst)
    return [Claim(cid, "shipped", stmt, "numeric-sampled", ok,
                  f"{n} states x {len(exprs)} outputs against sympy at 40 digits: worst "
                  f"normwise relative error {worst:.2e} (bound 1e-9; each output's error "
                  f"over its largest magnitude in the samples)"
                  + ("" if ok else f" at {where[k_worst[0]]}, output {k_worst[1]}"))]


#: The co-contraction laws whose claims ``make verify`` checks, in report order.
ALL_LAWS = tuple(LAWS)
