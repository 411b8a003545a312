"""Exact checks (sympy) of Section III's identities, from the model's own definitions.

Every check takes the model functions it relies on as keyword arguments (defaulting to the
model), so that a test can feed a deliberately wrong variant and see ``holds: false``.
Identities are proven for unspecified volumes ``V_j(x)`` (see :mod:`.symbolic`) unless the
claim is about eq. (3) itself.  Printed equations that are not part of the model (steps of
the paper's proofs, such as eq. (10) or row 2 of eq. (17)) are transcribed here, each where
it is checked, so that the check compares the print with the derivation.
"""

from __future__ import annotations

import dataclasses

import mpmath
import sympy as sp

from bellowpair.model import PhysicalParams
from bellowpair.model import controller as ctl
from bellowpair.model import plant, stepper
from bellowpair.model.plant import areas, mass, volumes
from .claims import Claim
from .symbolic import exact_rationals, find_counterexample, is_zero, symbols

__all__ = [
    "check_eq6", "check_eq10", "check_prop1", "check_eq12", "check_lemma1", "check_eq17_row2",
    "check_remark1", "check_eq19_20",
    "check_skew", "check_damping", "check_theta_pd", "check_lyapunov", "check_equilibrium",
    "check_global", "check_remark3", "check_remark2", "ALL_EXACT", "PHYS_CHECKS",
]

LAW_FUNCTIONS = {"shipped": ctl.control_law, "matching": ctl.control_law_matching,
                 "printed": ctl.control_law_printed}


def _fail_info(residual, s):
    cex = find_counterexample(residual, s)
    return {"residual": _short(residual), "counterexample": cex.as_dict()}, cex


def _short(expr, limit: int = 400) -> str:
    text = str(sp.factor_terms(sp.expand(expr)))
    return text if len(text) <= limit else text[:limit] + " ..."


def _identity(cid, subject, statement, residual, s, ok_detail, fail_detail, correction=None):
    """A claim that ``residual == 0`` identically."""
    if is_zero(residual):
        return Claim(cid, subject, statement, "exact", True, ok_detail)
    extra, cex = _fail_info(residual, s)
    return Claim(cid, subject, statement, "exact", False, f"{fail_detail}; {cex}",
                 correction=correction, **extra)


# --------------------------------------------------------------------------------------
# eq. (6), eq. (10), Proposition 1


def check_eq6(dynamics=plant.dynamics, pressure_dynamics=plant.pressure_dynamics):
    s = symbols()
    x, p, P1, P2 = s.x, s.p, s.P1, s.P2
    U1, U2 = s.be.sym("U1"), s.be.sym("U2")
    dyn = dynamics(x, p, P1, P2, U1, U2, s.F, s.prm, s.be)
    eq6 = pressure_dynamics(x, p / mass(x, s.prm, s.be), U1, U2, s.prm, s.be)
    res = [sp.sympify(dyn[2] - eq6[0]), sp.sympify(dyn[3] - eq6[1])]
    ok = all(is_zero(r) for r in res)
    claim = Claim("eq6.pressure_dynamics", "printed",
                  "rows 3-4 of eq. (7) equal eq. (6), with xdot = p/M",
                  "exact", ok, "identical for any volumes V_j(x)" if ok else "rows differ")
    if not ok:
        extra, cex = _fail_info(res[0] if not is_zero(res[0]) else res[1], s)
        claim.detail += f"; {cex}"
        claim.residual, claim.counterexample = extra["residual"], extra["counterexample"]
    return [claim]


def _zeta_dot(s, observer_rate, dynamics, estimation_error, law=None):
    """d zeta/dt along (7) and (9) with F constant (U only matters if zeta depends on P)."""
    x, p, P1, P2, F_hat = s.x, s.p, s.P1, s.P2, s.F_hat
    U1, U2 = (s.be.sym("U1"), s.be.sym("U2")) if law is None else law
    dyn = dynamics(x, p, P1, P2, U1, U2, s.F, s.prm, s.be)
    zeta = estimation_error(F_hat, p, s.F, s.prm)
    rates = list(dyn) + [observer_rate(x, p, P1, P2, F_hat, s.prm, s.be)]
    return sum(sp.diff(zeta, v) * r for v, r in zip((x, p, P1, P2, F_hat), rates)), zeta


def check_prop1(observer_rate=ctl.observer_rate, dynamics=plant.dynamics,
                estimation_error=ctl.estimation_error):
    s = symbols()
    zdot, zeta = _zeta_dot(s, observer_rate, dynamics, estimation_error)
    out = []
    for subject, what in (("printed", "eq. (9)"), ("shipped", "the generated observer")):
        out.append(_identity(
            "prop1.observer_error", subject,
            f"with {what}, zeta_dot = -alpha zeta exactly, for every alpha > 0 (F constant)",
            zdot + s.prm.alpha * zeta, s,
            "zeta_dot + alpha zeta = 0 identically (alpha symbolic, any V_j(x))",
            "zeta_dot + alpha zeta is not identically zero"))
    return out


def check_eq10(observer_rate=ctl.observer_rate, dynamics=plant.dynamics):
    s = symbols()
    x, p, P1, P2, F_hat, prm, be = s.x, s.p, s.P1, s.P2, s.F_hat, s.prm, s.be
    zdot, zeta = _zeta_dot(s, observer_rate, dynamics, ctl.estimation_error)
    H = plant.hamiltonian(x, p, P1, P2, prm, be)
    dxH, dpH, dP1H, dP2H = (sp.diff(H, v) for v in (x, p, P1, P2))
    V1, V2 = volumes(x, prm, be)
    A1, A2 = areas(x, prm, be)
    beta = ctl.beta(p, prm)
    # Eq. (10) as printed.
    printed = (observer_rate(x, p, P1, P2, F_hat, prm, be)
               + sp.diff(beta, x) * p / mass(x, prm, be)
               + sp.diff(beta, p) * (-dxH - F_hat - beta + zeta)
               + sp.diff(beta, p) * (prm.Gamma0 * A1 / V1 * dP1H + prm.Gamma0 * A2 / V2 * dP2H
                                     - prm.R * dpH))
    return [_identity("eq10.zeta_dot", "printed",
                      "eq. (10) is the time derivative of eq. (8) along (7)",
                      zdot - printed, s, "eq. (10) equals d zeta/dt identically",
                      "eq. (10) differs from d zeta/dt")]


# --------------------------------------------------------------------------------------
# Lemma 1 and the matching equations


def _residual_rows(s, law, form, matching_residuals):
    U1, U2 = law(s.x, s.p, s.P1, s.P2, s.F_hat, s.x_star, s.prm, s.be)
    return matching_residuals(s.x, s.p, s.P1, s.P2, s.F_hat, s.x_star, U1, U2, s.F, s.prm,
                              s.be, form=form)


def check_lemma1(printed_law=ctl.control_law_printed, shipped_law=ctl.control_law,
                 matching_residuals=ctl.matching_residuals):
    s = symbols()
    prm, be = s.prm, s.be
    zeta = ctl.estimation_error(s.F_hat, s.p, s.F, prm)
    varsig = ctl.varsigma(s.x, s.P1, s.P2, s.F_hat, s.x_star, prm, be)
    ds_dx = sp.diff(varsig, s.x)
    A = areas(s.x, prm, be)
    M = mass(s.x, prm, be)
    # Candidate residuals of the printed subject, each verified before it is reported.
    candidates = {
        2: (2 * zeta, "2 zeta", "eq. (13) row 2: the estimation error enters as +zeta, not -zeta "
                      "(with zeta = F_hat + beta - F of eq. (8))"),
        3: (-(1 - 1 / prm.k_m) * (1 + prm.k_m * ds_dx) * s.p / (2 * A[0] * M),
            "-(1 - 1/k_m)(1 + k_m d_x varsigma) p/(2 A_1 M)",
            "eq. (16): use p/M_d = p/(k_m M), not p/M, in the term (1 + k_m d_x varsigma)"
            "/(2 A_1) p/M, as rows 3-4 of (17) require"),
        4: (-(1 - 1 / prm.k_m) * (1 + prm.k_m * ds_dx) * s.p / (2 * A[1] * M),
            "-(1 - 1/k_m)(1 + k_m d_x varsigma) p/(2 A_2 M)",
            "eq. (16): use p/M_d = p/(k_m M) in the term (1 + k_m d_x varsigma)/(2 A_2) p/M"),
    }
    out = []
    for subject, law, form, what in (
            ("printed", printed_law, "printed", "(7) with law (16) equals (13) as printed"),
            ("shipped", shipped_law, "shipped", "(7) with the shipped law equals the shipped "
                                                "closed loop (13 corrected)")):
        rows = _residual_rows(s, law, form, matching_residuals)
        for i, res in enumerate(rows, start=1):
            res = sp.sympify(res)
            cid = f"lemma1.row{i}"
            stmt = f"row {i}: {what}"
            if is_zero(res):
                out.append(Claim(cid, subject, stmt, "exact", True,
                                 "open and closed loop agree identically (any V_j(x))"))
                continue
            extra, cex = _fail_info(res, s)
            correction = None
            detail = f"residual open - closed != 0; {cex}"
            if subject == "printed" and i in candidates and is_zero(res - candidates[i][0]):
                expr, shown, correction = candidates[i]
                extra["residual"] = str(expr)
                detail = f"residual = {shown} (verified exactly); {cex}"
            out.append(Claim(cid, subject, stmt, "exact", False, detail, correction=correction,
                             **extra))
    return out


def check_eq17_row2(dynamics=plant.dynamics, s_matrix=ctl.s_matrix):
    """Row 2 of eq. (17) as printed, with the parameters (15)."""
    s = symbols()
    x, p, P1, P2, F_hat, x_star, prm, be = (s.x, s.p, s.P1, s.P2, s.F_hat, s.x_star, s.prm,
                                            s.be)
    open_row = dynamics(x, p, P1, P2, 0, 0, s.F, prm, be)[1]
    S = s_matrix(x, P1, P2, F_hat, x_star, prm, be)
    M_d = prm.k_m * mass(x, prm, be)
    varsig = ctl.varsigma(x, P1, P2, F_hat, x_star, prm, be)
    Omega_d = prm.k_p * (x_star - x) ** 2 / 2
    zeta = ctl.estimation_error(F_hat, p, s.F, prm)
    A1, A2 = areas(x, prm, be)
    common = (-S[0][1] * (sp.diff(Omega_d, x) + sp.diff(p ** 2 / M_d, x) / 2
                          + varsig * sp.diff(varsig, x))
              - (-S[1][1]) * p / M_d + S[1][2] * varsig * A1 + S[1][3] * varsig * A2)
    printed_rhs = common - zeta - prm.alpha * p
    corrected_rhs = common + zeta
    res = open_row - printed_rhs
    shown = "row 2 of (17) fails"
    if is_zero(res - (2 * (F_hat - s.F) - prm.alpha * p)):
        shown += ": LHS - RHS = 2 (F_hat - F) - alpha p (verified exactly)"
    claim = _identity("eq17.row2", "printed",
                      "row 2 of the matching equations (17), as printed, holds with (15)",
                      res, s, "row 2 of (17) holds identically", shown,
                      correction="end row 2 of (17) with '+ zeta' instead of "
                                 "'- zeta - alpha p' (S_22 already carries the alpha p term)")
    if not claim.holds and not is_zero(open_row - corrected_rhs):
        claim.correction = None
    return [claim]


# --------------------------------------------------------------------------------------
# eq. (13): skew symmetry and damping


def check_skew(s_matrix=ctl.s_matrix):
    s = symbols()
    S = s_matrix(s.x, s.P1, s.P2, s.F_hat, s.x_star, s.prm, s.be)
    bad = [(i, j) for i in range(4) for j in range(4)
           if i != j and not is_zero(S[i][j] + S[j][i])]
    detail = ("S + S^T has zero off-diagonal entries: J = (S - S^T)/2 is skew, the damping "
              "is diagonal" if not bad else f"S + S^T is not zero at entries {bad}")
    return [Claim("eq13.skew", "printed",
                  "the interconnection part of the closed-loop matrix of (13) is skew-symmetric",
                  "exact", not bad, detail)]


def check_damping(s_matrix=ctl.s_matrix):
    s = symbols()
    prm = s.prm
    S = s_matrix(s.x, s.P1, s.P2, s.F_hat, s.x_star, prm, s.be)
    R_d = [[-(S[i][j] + S[j][i]) * sp.Rational(1, 2) for j in range(4)] for i in range(4)]
    M = mass(s.x, prm, s.be)
    A1, A2 = areas(s.x, prm, s.be)
    expected = [0, prm.k_m * (prm.R - prm.alpha * M), prm.k_i / A1 ** 2, prm.k_i / A2 ** 2]
    diagonal = all(is_zero(R_d[i][j]) for i in range(4) for j in range(4) if i != j)
    entries = all(is_zero(R_d[i][i] - expected[i]) for i in range(4))
    ok = diagonal and entries
    detail = ("dissipation = diag(0, k_m (R - alpha M), k_i/A_1^2, k_i/A_2^2): PSD <=> "
              "alpha <= R/M (k_m > 0) and k_i >= 0, matching Remark 3's 0 < alpha < R/M "
              "(strict for positive damping); M varies with x, so it must hold for M_max"
              if ok else "the dissipation part is not diag(0, S22, S33, S44) as (15) states")
    return [Claim("eq13.damping_psd", "printed",
                  "the dissipation part of (13) is positive semi-definite; the condition it "
                  "reduces to is Remark 3's bound on alpha", "exact", ok, detail)]


# --------------------------------------------------------------------------------------
# Proposition 2


def _minors(T):
    m1 = T[0][0]
    m2 = T[0][0] * T[1][1] - T[0][1] * T[1][0]
    m3 = sp.Matrix(T).det()
    return m1, m2, m3


def check_theta_pd(theta_printed=ctl.theta_printed, theta_shipped=ctl.theta_shipped):
    s = symbols()
    prm = s.prm
    M = mass(s.x, prm, s.be)
    W = (prm.R - prm.alpha * M) * prm.alpha * prm.k_m
    out = []
    for subject, theta in (("printed", theta_printed), ("shipped", theta_shipped)):
        m1, m2, m3 = _minors(theta(s.x, prm, s.be))
        # Sylvester: Theta > 0 <=> m1, m2, m3 > 0.  With M, k_m, alpha > 0:
        # m1 = (R - alpha M)/(k_m M^2), m2 = (W - 1/4)/(k_m M)^2, m3 = 2 k_i m2, and
        # W > 1/4 implies R - alpha M > 0, so the condition is k_i > 0 and W > 1/4.
        ok = (is_zero(m1 - (prm.R - prm.alpha * M) / (prm.k_m * M ** 2))
              and is_zero(m2 * (prm.k_m * M) ** 2 - (W - sp.Rational(1, 4)))
              and is_zero(m3 - 2 * prm.k_i * m2))
        detail = ("leading minors: (R - alpha M)/(k_m M^2), ((R - alpha M) alpha k_m - 1/4)"
                  "/(k_m M)^2, 2 k_i times that; with alpha, k_m, M > 0 the first follows "
                  "from the second" if ok else "the minors do not reduce to the stated "
                                               "conditions")
        out.append(Claim("prop2.theta_pd", subject,
                         "Theta > 0 <=> k_i > 0 and (R - alpha M) alpha k_m > 1/4 (Sylvester)",
                         "exact", ok, detail))
    return out


def _psi_dot(s, law, observer_rate=ctl.observer_rate, dynamics=plant.dynamics,
             lyapunov_function=ctl.lyapunov_function):
    x, p, P1, P2, F_hat, prm, be = s.x, s.p, s.P1, s.P2, s.F_hat, s.prm, s.be
    U1, U2 = law(x, p, P1, P2, F_hat, s.x_star, prm, be)
    rates = list(dynamics(x, p, P1, P2, U1, U2, s.F, prm, be))
    rates.append(observer_rate(x, p, P1, P2, F_hat, prm, be))
    Psi = lyapunov_function(x, p, P1, P2, F_hat, s.x_star, s.F, prm, be)
    return sum(sp.diff(Psi, v) * r for v, r in zip((x, p, P1, P2, F_hat), rates))


def _quadratic(s, theta):
    xb = ctl.lyapunov_state(s.x, s.p, s.P1, s.P2, s.F_hat, s.x_star, s.F, s.prm, s.be)
    T = theta(s.x, s.prm, s.be)
    return sum(xb[i] * T[i][j] * xb[j] for i in range(3) for j in range(3))


def check_lyapunov(printed_law=ctl.control_law_printed, shipped_law=ctl.control_law,
                   matching_law=ctl.control_law_matching, observer_rate=ctl.observer_rate,
                   theta_printed=ctl.theta_printed, theta_shipped=ctl.theta_shipped):
    s = symbols()
    prm = s.prm
    zeta = ctl.estimation_error(s.F_hat, s.p, s.F, prm)
    varsig = ctl.varsigma(s.x, s.P1, s.P2, s.F_hat, s.x_star, prm, s.be)
    F_hat_dot = observer_rate(s.x, s.p, s.P1, s.P2, s.F_hat, prm, s.be)
    M = mass(s.x, prm, s.be)
    ds_dx = sp.diff(varsig, s.x)
    cross = 2 * s.p * zeta / (prm.k_m * M)
    drop = -varsig * F_hat_dot
    law16 = -(1 - 1 / prm.k_m) * (1 + prm.k_m * ds_dx) * varsig * s.p / M
    statement = ("Psi_dot = -x_bar^T Theta x_bar along the full closed loop (x, p, P1, P2 and "
                 "F_hat evolving, F constant), no term dropped")
    out = []
    cases = (
        ("printed", "prop2.lyapunov_derivative", printed_law, theta_printed,
         cross + drop + law16,
         "Psi_dot + x_bar^T Theta x_bar = 2 p zeta/M_d - varsigma dF_hat/dt - (1 - 1/k_m)"
         "(1 + k_m d_x varsigma) varsigma p/M (verified exactly): the sign of the p zeta "
         "cross term comes from (13)'s -zeta; the proof drops -varsigma dF_hat/dt (H_d "
         "depends on F_hat through varsigma); and (16) is not the law (17) yields",
         "ship the law solved from the corrected closed loop: (13) with +zeta in row 2 and "
         "the observer feed-forward dF_hat/dt/(2 A_j) in rows 3-4; Theta's off-diagonal "
         "changes sign, its minors do not"),
        ("printed", "prop2.lyapunov_derivative.eq17_law", matching_law, theta_printed,
         cross + drop,
         "with the law solved from (17) as printed: residual = 2 p zeta/M_d - varsigma "
         "dF_hat/dt (verified exactly)", None),
        ("shipped", "prop2.lyapunov_derivative", shipped_law, theta_shipped, None, None, None),
    )
    for subject, cid, law, theta, candidate, cand_detail, correction in cases:
        res = _psi_dot(s, law, observer_rate=observer_rate) + _quadratic(s, theta)
        stmt = statement if cid == "prop2.lyapunov_derivative" else \
            statement + ", for the law solved from (17) as printed"
        if is_zero(res):
            out.append(Claim(cid, subject, stmt, "exact", True,
                             "Psi_dot + x_bar^T Theta x_bar = 0 identically (any V_j(x)); "
                             "Theta has -1/(2 k_m M) off the diagonal"
                             if subject == "shipped" else "identity holds"))
            continue
        extra, cex = _fail_info(res, s)
        detail = f"residual != 0; {cex}"
        if candidate is not None and is_zero(res - candidate):
            detail = f"{cand_detail}; {cex}"
            extra["residual"] = str(candidate)
        out.append(Claim(cid, subject, stmt, "exact", False, detail, correction=correction,
                         **extra))
    return out


def check_equilibrium(shipped_law=ctl.control_law, dynamics=plant.dynamics,
                      observer_rate=ctl.observer_rate):
    s = symbols()
    x, P1, P2, F_hat, x_star, prm, be = s.x, s.P1, s.P2, s.F_hat, s.x_star, s.prm, s.be
    A1, A2 = areas(x, prm, be)
    # x_bar = 0: p = 0, zeta = 0 (so F = F_hat), varsigma = 0 (solved for P2).
    P2_on = sp.solve(sp.Eq(ctl.varsigma(x, P1, P2, F_hat, x_star, prm, be), 0), P2)[0]
    at = {s.p: 0, s.F: F_hat}
    U1, U2 = shipped_law(x, s.p, P1, P2, F_hat, x_star, prm, be)
    rates = list(dynamics(x, s.p, P1, P2, U1, U2, s.F, prm, be))
    rates.append(observer_rate(x, s.p, P1, P2, F_hat, prm, be))
    on = [sp.sympify(r).subs(at).subs(P2, P2_on) for r in rates]
    pdot_ok = is_zero(on[1] + prm.k_p * prm.k_m * (x - x_star))
    at_star = [sp.sympify(r).subs(x, x_star) for r in on]
    line_ok = all(is_zero(r) for r in at_star)
    # Paper: "varsigma = 0 implies A1 P1 + A2 P2 = k_p (x* - x) + F_hat".
    paper_line = A1 * P1 + A2 * P2_on - (prm.k_p * (x_star - x) + F_hat)
    out = [
        Claim("prop2.equilibrium", "printed",
              "the equilibrium (x, xdot, P1, P2) = (x*, 0, P1*, P2*) is a point",
              "exact", not line_ok,
              "x_bar = 0 forces x = x* (pdot = -k_p k_m (x - x*)), but then every (P1, P2) on "
              "the line A1(x*) P1 + A2(x*) P2 = F_hat = F is an equilibrium (verified "
              "exactly): a one-dimensional set, so no single point of it is asymptotically "
              "stable" if line_ok else "the equilibria are not the line the analysis gives",
              correction="state the result for the set {x = x*, p = 0, F_hat = F, "
                         "A1 P1 + A2 P2 = F}"),
        _identity("prop2.varsigma_zero", "printed",
                  "varsigma = 0 implies A1 P1 + A2 P2 = k_p (x* - x) + F_hat",
                  paper_line, s, "holds", "eq. (14) gives k_p k_m (x* - x) + F_hat: the "
                                          "printed line misses k_m",
                  correction="A1 P1 + A2 P2 = k_p k_m (x* - x) + F_hat"),
        Claim("prop2.equilibrium", "shipped",
              "x_bar = 0 implies x = x*, and the equilibria form the line "
              "{x = x*, p = 0, F_hat = F, A1 P1 + A2 P2 = F}",
              "exact", pdot_ok and line_ok,
              "on x_bar = 0, pdot = -k_p k_m (x - x*); at x = x* every rate vanishes on the "
              "line (P1 free): the closed loop converges to this set"
              if pdot_ok and line_ok else "the equilibrium set is not as stated"),
    ]
    return out


def _numeric_areas(s, phys):
    """``A1(x) + A2(x)`` and ``(A1, A2)`` of eq. (3) for the physical parameters ``phys``,
    as exact sympy expressions in ``s.x`` (float constants at their exact values)."""
    A1, A2 = areas(s.x, s.prm, s.be)
    values = {getattr(s.prm, f.name): sp.Rational(getattr(phys, f.name))
              for f in dataclasses.fields(phys) if hasattr(s.prm, f.name)}
    A1, A2 = (exact_rationals(a).xreplace(values) for a in (A1, A2))
    return A1, A2


def _sampled(expr, x, points, dps: int = 40):
    f = sp.lambdify(x, expr, modules="mpmath")
    with mpmath.workdps(dps):
        return [f(mpmath.mpf(p)) for p in points]


def _area_sum_zeros(s, phys, n: int = 400):
    """Where ``A1 + A2 = 0`` on the open stroke ``(-x0, x_M - x0)`` of ``phys``.

    Returns ``(zeros, exact_mid, ranges)``: the zeros found (the mid-stroke point
    ``x_M/2 - x0``, where both actuators are contracted by ``x_M/2``, tested exactly, and
    every sign change over ``n`` interior points, refined by bisection), whether the mid-stroke
    zero is exact, and the sampled ranges of ``A1`` and ``A2``, m^2.
    """
    A1, A2 = _numeric_areas(s, phys)
    total = A1 + A2
    lo, hi = sp.Rational(-phys.x0), sp.Rational(phys.x_M) - sp.Rational(phys.x0)
    mid = sp.Rational(phys.x_M) / 2 - sp.Rational(phys.x0)
    exact_mid = is_zero(total.xreplace({s.x: mid}))
    points = [lo + (hi - lo) * sp.Rational(k, n + 1) for k in range(1, n + 1)]
    values = _sampled(total, s.x, points)
    zeros = [float(mid)] if exact_mid else []
    f = sp.lambdify(s.x, total, modules="mpmath")
    with mpmath.workdps(40):
        for a, b, fa, fb in zip(points, points[1:], values, values[1:]):
            if fa == 0 and not exact_mid:
                zeros.append(float(a))
            if fa * fb >= 0:
                continue
            a, b = mpmath.mpf(a), mpmath.mpf(b)
            for _ in range(80):
                m = (a + b) / 2
                if (f(m) > 0) == (fa > 0):
                    a = m
                else:
                    b = m
            z = float((a + b) / 2)
            if not (exact_mid and abs(z - float(mid)) <= 1e-9 * float(hi - lo)):
                zeros.append(z)
    a1 = [float(v) for v in _sampled(A1, s.x, points)]
    a2 = [float(v) for v in _sampled(A2, s.x, points)]
    return sorted(zeros), exact_mid, ((min(a1), max(a1)), (min(a2), max(a2)))


def check_global(varsigma=ctl.varsigma, phys=None):
    """Proposition 2's radial unboundedness, and its proviso ``A1 != -A2`` for the physical
    parameters at hand (``phys``, default :class:`PhysicalParams`)."""
    phys = PhysicalParams() if phys is None else phys
    s = symbols(generic=False)
    x, P1, P2, prm, be = s.x, s.P1, s.P2, s.prm, s.be
    A1, A2 = areas(x, prm, be)
    t = sp.Symbol("t", positive=True)
    varsig = varsigma(x, P1, P2, s.F_hat, s.x_star, prm, be)
    along = varsig.subs({P1: P1 + t * A2, P2: P2 - t * A1}, simultaneous=True) - varsig
    unbounded_fails = is_zero(along)
    zeros, exact_mid, ((a1_lo, a1_hi), (a2_lo, a2_hi)) = _area_sum_zeros(s, phys)
    stroke = f"(-x0, x_M - x0) = ({-phys.x0:.6g}, {phys.x_M - phys.x0:.6g}) m"
    areas_text = (f"A1 in [{a1_lo:.4g}, {a1_hi:.4g}] m^2, A2 in [{a2_lo:.4g}, {a2_hi:.4g}] "
                  f"m^2 over the stroke (sampled)")
    if a1_hi < 0 < a2_lo:
        growth = f"{areas_text}: both pressures grow without bound"
    else:
        growth = f"{areas_text}: the pressures leave every bounded set"
    if zeros:
        mid = phys.x_M / 2 - phys.x0
        others = [z for z in zeros if not (exact_mid and z == float(sp.Rational(phys.x_M) / 2
                                                                   - sp.Rational(phys.x0)))]
        parts = []
        if exact_mid:
            parts.append(f"exactly at the mid-stroke x = x_M/2 - x0 = {mid:.6g} m, where both "
                         f"actuators are contracted by x_M/2 = {phys.x_M / 2:.6g} m (x0 = "
                         f"{phys.x0:.6g} m, x_M = {phys.x_M:.6g} m)"
                         + (", i.e. at the start position x = 0" if mid == 0 else ""))
        if others:
            parts.append("at " + ", ".join(f"x = {z:.6g} m" for z in others)
                         + " (sign changes, refined by bisection)")
        proviso_detail = (f"A1 + A2 = 0 {'; and '.join(parts)}: the proviso fails inside the "
                          f"stroke {stroke}")
        proviso_method = "exact" if exact_mid else "numeric-sampled"
    else:
        proviso_detail = (f"A1 + A2 keeps its sign at 400 points of the stroke {stroke} and "
                          f"is not 0 at the mid-stroke x = {phys.x_M / 2 - phys.x0:.6g} m "
                          f"(sampled, not proven)")
        proviso_method = "numeric-sampled"
    return [
        Claim("prop2.global", "printed",
              "P1, P2 -> infinity implies varsigma -> infinity provided A1 != -A2, so Psi is "
              "radially unbounded", "exact", not unbounded_fails,
              "false for every x: along (P1, P2) + t (A2, -A1), t -> infinity, varsigma is "
              f"constant (verified exactly); with {growth}, so Psi is not radially unbounded "
              "in (P1, P2)" if unbounded_fails else "varsigma grows along every direction",
              correction="claim radial unboundedness in (x - x*, p, varsigma, zeta) and "
                         "convergence to the equilibrium set, not to a point"),
        Claim("prop2.global.proviso", "printed",
              "A1 != -A2 holds on the validity envelope", proviso_method, not zeros,
              proviso_detail),
    ]


def check_remark3(theta_time_varying=ctl.theta_time_varying):
    s = symbols()
    prm = s.prm
    eps = sp.Symbol("epsilon", positive=True)
    M = mass(s.x, prm, s.be)
    T = theta_time_varying(s.x, eps, prm, s.be)
    m1, m2, m3 = _minors(T)
    W = (prm.R - prm.alpha * M) * prm.alpha
    condition = W * prm.k_m - (1 + eps * prm.k_m) ** 2 / 4
    cond_ok = is_zero(m2 * (prm.k_m * M) ** 2 - condition) and is_zero(m3 - 2 * prm.k_i * m2)
    k = prm.k_m
    printed_quadratic = eps ** 2 * k ** 2 - 2 * k * (-eps + 2 * W) + 1
    rearranged_ok = is_zero(printed_quadratic + 4 * condition)
    # Real roots in k_m of the quadratic need discriminant/4 = (2w - eps)^2 - eps^2 >= 0, with
    # w = (R - alpha M) alpha.  The printed proviso is w > eps/2: test it at w = 3 eps/4.
    w = sp.Symbol("w", positive=True)
    disc4 = sp.expand((2 * w - eps) ** 2 - eps ** 2)
    factored_ok = is_zero(disc4 - 4 * w * (w - eps))
    proviso_printed_ok = bool(disc4.subs(w, 3 * eps / 4) >= 0)
    return [
        Claim("remark3.time_varying", "printed",
              "Theta' of (21) > 0 <=> k_i > 0 and (R - alpha M) alpha k_m > (1 + eps k_m)^2/4",
              "exact", cond_ok,
              "the 2x2 minor of (21) is ((R - alpha M) alpha k_m - (1 + eps k_m)^2/4)/(k_m M)^2"
              if cond_ok else "the minors of (21) do not give the stated condition"),
        Claim("remark3.rearranged", "printed",
              "that inequality rearranges to eps^2 k_m^2 - 2 k_m (-eps + 2 (R - alpha M) alpha)"
              " + 1 < 0", "exact", rearranged_ok,
              "the printed quadratic is -4 times the condition's slack" if rearranged_ok
              else "the printed quadratic is not equivalent"),
        Claim("remark3.proviso", "printed",
              "the quadratic admits real solutions k_m provided (R - alpha M) alpha > eps/2",
              "exact", proviso_printed_ok and factored_ok,
              "its discriminant/4 is 4 (R - alpha M) alpha ((R - alpha M) alpha - eps) "
              "(verified exactly): real roots need (R - alpha M) alpha > eps, not eps/2; "
              "e.g. (R - alpha M) alpha = 0.75 eps satisfies the printed proviso but no k_m "
              "exists",
              correction="(R - alpha M) alpha > eps"),
    ]


def check_remark2(shape=stepper.min_jerk_shape, printed_shape=stepper.min_jerk_shape_printed,
                  target=stepper.stepper_target):
    be = symbols().be
    tau, t, T, U, x0, S, dt = sp.symbols("tau t T_f U x_s0 S dt", positive=True)

    def boundary_ok(f):
        g = f(tau, be)
        return [sp.simplify(e) for e in (g.subs(tau, 0), g.subs(tau, 1) - 1,
                                        sp.diff(g, tau).subs(tau, 0), sp.diff(g, tau).subs(tau, 1),
                                        sp.diff(g, tau, 2).subs(tau, 0),
                                        sp.diff(g, tau, 2).subs(tau, 1))] == [0] * 6

    end_velocity = sp.diff(printed_shape(tau, be), tau).subs(tau, 1)
    printed_formula = stepper.stepper_target_printed(U, x0, t, T, S)
    derived = target(U, x0, t, T, S, be)
    from_printed_shape = target(U, x0, t, T, S, be, shape=printed_shape)
    special = stepper.stepper_target_2dt_printed(U, x0, dt, S)
    return [
        Claim("remark2.min_jerk_polynomial", "printed",
              "x_s(t) = x_s0 + (x_s* - x_s0)(10 t^3/T^3 - 15 t^4/T^4 + 6 t^6/T^6) is a "
              "minimum-jerk (rest-to-rest) trajectory", "exact", boundary_ok(printed_shape),
              f"with 6 t^6/T^6 the velocity at t = T_f is {end_velocity} (x_s* - x_s0)/T_f, "
              "not 0; the minimum-jerk polynomial ends in 6 t^5/T^5"
              if not boundary_ok(printed_shape)
              else "rest-to-rest boundary conditions hold",
              correction="6 t^5/T_f^5" if boundary_ok(shape) else None),
        Claim("remark2.stepper", "printed",
              "x_s* = x_s0 + U T_f^5/(30 t^2 S (T_f - t)^2) follows from S dx_s/dt = U",
              "exact", is_zero(from_printed_shape - printed_formula),
              ("holds for the t^5 polynomial (verified exactly), not for the printed t^6 one"
               if is_zero(derived - printed_formula) else "does not follow from either "
                                                          "polynomial"),
              correction="derive it from 10 tau^3 - 15 tau^4 + 6 tau^5"
              if is_zero(derived - printed_formula) else None),
        Claim("remark2.stepper_2dt", "printed",
              "with t = dt and T_f = 2 dt: x_s* = x_s0 + 32 U dt/(30 S)", "exact",
              is_zero(printed_formula.subs({t: dt, T: 2 * dt}) - special)
              and is_zero(derived.subs({t: dt, T: 2 * dt}) - special),
              "T_f^5/(30 t^2 (T_f - t)^2) = 32 dt/30 at t = dt, T_f = 2 dt"),
        Claim("remark2.stepper", "shipped",
              "the shipped target is solved from the t^5 minimum-jerk trajectory and equals "
              "Remark 2's formula", "exact",
              boundary_ok(shape) and is_zero(derived - printed_formula),
              "rest-to-rest boundary conditions hold and the solved target equals the formula"),
    ]


def check_eq12(observer_rate=ctl.observer_rate, dynamics=plant.dynamics):
    s = symbols()
    zdot, zeta = _zeta_dot(s, observer_rate, dynamics, ctl.estimation_error)
    upsilon = zeta ** 2 / 2
    res = zeta * zdot + 2 * s.prm.alpha * upsilon
    return [_identity("eq12.upsilon", "printed",
                      "Upsilon = zeta^2/2 has Upsilon_dot = -alpha zeta^2 = -2 alpha Upsilon",
                      res, s, "identity holds; the printed '< 0' is '<= 0' (it is 0 at "
                              "zeta = 0), which Proposition 1 needs anyway",
                      "Upsilon_dot differs from -2 alpha Upsilon")]


def check_eq19_20(theta_printed=ctl.theta_printed, s_matrix=ctl.s_matrix):
    """Eq. (19) as printed, refactored as eq. (20) with Theta of (18)."""
    s = symbols()
    prm = s.prm
    S = s_matrix(s.x, s.P1, s.P2, s.F_hat, s.x_star, prm, s.be)
    zeta = ctl.estimation_error(s.F_hat, s.p, s.F, prm)
    varsig = ctl.varsigma(s.x, s.P1, s.P2, s.F_hat, s.x_star, prm, s.be)
    dpHd = sp.diff(ctl.desired_hamiltonian(s.x, s.p, s.P1, s.P2, s.F_hat, s.x_star, prm, s.be),
                   s.p)
    S22 = -S[1][1]
    eq19 = -S22 * dpHd ** 2 - dpHd * zeta - prm.alpha * zeta ** 2 - 2 * prm.k_i * varsig ** 2
    return [_identity("eq20.refactoring", "printed",
                      "eq. (19) equals -x_bar^T Theta x_bar with Theta of (18)",
                      eq19 + _quadratic(s, theta_printed), s,
                      "(19) = -x_bar^T Theta x_bar identically (whether (19) is Psi_dot is "
                      "prop2.lyapunov_derivative)", "(19) and (20) differ")]


def check_remark1(s_matrix=ctl.s_matrix):
    """Remark 1: with varsigma' = varsigma + alpha p, row 1 of (13) needs S13 != 0."""
    s = symbols()
    x, p, prm, be = s.x, s.p, s.prm, s.be
    varsig_alt = ctl.varsigma(x, s.P1, s.P2, s.F_hat, s.x_star, prm, be) + prm.alpha * p
    M = mass(x, prm, be)
    H_d_alt = (p ** 2 / (2 * prm.k_m * M) + prm.k_p * (s.x_star - x) ** 2 / 2
               + varsig_alt ** 2 / 2)
    S = s_matrix(x, s.P1, s.P2, s.F_hat, s.x_star, prm, be)  # S13 = S14 = 0
    row1 = sum(S[0][j] * sp.diff(H_d_alt, v) for j, v in enumerate((x, p, s.P1, s.P2)))
    residual = p / M - row1  # open-loop xdot minus closed-loop row 1
    # The printed modified first equation: M^-1 p = S12 M_d^-1 p + S12 varsigma d_p varsigma
    # + S13 ... (S13 = S14 = 0 here): its extra term is exactly the residual's negative.
    extra = S[0][1] * varsig_alt * sp.diff(varsig_alt, p)
    needs_s13 = not is_zero(residual) and is_zero(residual + extra)
    return [Claim("remark1.alternative", "printed",
                  "with varsigma + alpha p in (14), d_p varsigma != 0 and the first matching "
                  "equation gains S12 varsigma d_p varsigma, so S13 != 0 is required",
                  "exact", needs_s13,
                  "row 1 then misses -k_m alpha varsigma' (verified exactly): S13 = S14 = 0 "
                  "no longer matches, as the remark says" if needs_s13 else
                  "the alternative varsigma does not behave as Remark 1 states")]


#: The exact checks whose details are computed for the physical parameters at hand: they
#: take ``phys=`` (a :class:`PhysicalParams`).
PHYS_CHECKS = (check_global,)

#: Every exact check, in report order.
ALL_EXACT = (check_eq6, check_eq10, check_prop1, check_eq12, check_lemma1, check_eq17_row2,
             check_remark1, check_skew, check_damping, check_theta_pd, check_eq19_20,
             check_lyapunov, check_equilibrium, check_global, check_remark3, check_remark2)
