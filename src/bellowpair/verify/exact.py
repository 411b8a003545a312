"""Exact checks (sympy) of Section III's identities, from the model's own definitions, for the
declared model: ``N >= 1`` actuators on one axis (the paper's pair is ``N = 2``).

Every check takes the model functions it relies on as keyword arguments (defaulting to the
model), so that a test can feed a deliberately wrong variant and see ``holds: false``, and
``model=`` (a :class:`~bellowpair.model.modelfile.ModelFile`, default the paper's pair).
Identities are proven for unspecified volumes ``V_1(x) ... V_N(x)`` (see :mod:`.symbolic`;
a model's ``[potential]`` is kept as written) unless the claim is about the model's geometry
itself.  Printed equations that are not part of the model (steps of the paper's proofs, such
as eq. (10) or row 2 of eq. (17)) are transcribed here, each where it is checked, so that the
check compares the print with the derivation; for ``N != 2`` the pair's sums over two
actuators are read as sums over ``N`` and its factor 2 (of ``2 A_j`` in eq. (16), ``2 k_i``
in eqs. (18)-(19)) as ``N`` (as :mod:`bellowpair.model.controller` does).  A claim that means
nothing for the model is reported as not applicable (:func:`~.claims.not_applicable`).
"""

from __future__ import annotations

import mpmath
import sympy as sp

from bellowpair.model import controller as ctl
from bellowpair.model import plant, stepper
from bellowpair.model.backend import sympy_backend
from bellowpair.model.params import model_values
from bellowpair.model.plant import areas, mass, volumes
from .claims import Claim, not_applicable
from .symbolic import (exact_rationals, find_counterexample, is_paper, is_zero, resolve,
                       symbols)

__all__ = [
    "check_eq6", "check_eq10", "check_prop1", "check_eq12", "check_lemma1", "check_eq17_row2",
    "check_remark1", "check_eq19_20",
    "check_skew", "check_damping", "check_theta_pd", "check_lyapunov", "check_equilibrium",
    "check_global", "check_remark3", "check_remark2", "ALL_EXACT", "PHYS_CHECKS",
    "force_text", "pressures_text", "exact_axis",
]

LAW_FUNCTIONS = {"shipped": ctl.control_law, "matching": ctl.control_law_matching,
                 "printed": ctl.control_law_printed}


# --------------------------------------------------------------------------------------
# wording: the pair's where N = 2, the sum otherwise


def pressures_text(n: int) -> str:
    """``"P1, P2"`` for the pair, ``"P1"``, ``"P1, P2, P3"``, ``"P1, ..., P6"``."""
    if n <= 4:
        return ", ".join(f"P{j}" for j in range(1, n + 1))
    return f"P1, ..., P{n}"


def _areas_text(n: int) -> str:
    if n <= 4:
        return ", ".join(f"A{j}" for j in range(1, n + 1))
    return f"A1, ..., A{n}"


def force_text(n: int, spring: bool = False) -> str:
    """The actuators' force as the paper writes it: ``"A1 P1 + A2 P2"`` for the pair,
    ``"A1 P1"``, ``"A1 P1 + A2 P2 + A3 P3"``, ``"sum_j A_j P_j"`` for N > 4; ``" - dPhi/dx"``
    appended for a model with a ``[potential]`` (the spring acts with the actuators)."""
    text = (" + ".join(f"A{j} P{j}" for j in range(1, n + 1)) if n <= 4
            else "sum_j A_j P_j")
    return text + (" - dPhi/dx" if spring else "")


def _rows(n: int) -> str:
    """The pressure rows of eq. (7)/(13)/(17): ``"3-4"`` for the pair."""
    return "3" if n == 1 else f"3-{n + 2}"


def _nA(n: int, j) -> str:
    """``"2 A_1"`` for the pair's eq. (16), ``"A_1"`` for one actuator, ``"3 A_j"``."""
    return f"A_{j}" if n == 1 else f"{n} A_{j}"


def _rows_require(n: int) -> str:
    return "row 3 of (17) requires" if n == 1 else f"rows {_rows(n)} of (17) require"


def _over(n: int, j) -> str:
    """``"/(2 A_1)"`` for the pair, ``"/A_1"`` for one actuator."""
    return f"/A_{j}" if n == 1 else f"/({n} A_{j})"


def _has_spring(s) -> bool:
    return plant.potential(s.x, s.prm, sympy_backend()) is not None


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


def check_eq6(dynamics=plant.dynamics, pressure_dynamics=plant.pressure_dynamics, model=None):
    s = symbols(model=model)
    x, p, P = s.x, s.p, s.P
    U = s.flows()
    dyn = dynamics(x, p, P, U, s.F, s.prm, s.be)
    eq6 = pressure_dynamics(x, p / mass(x, s.prm, s.be), U, s.prm, s.be)
    res = [sp.sympify(dyn[2 + j] - eq6[j]) for j in range(s.n)]
    bad = [r for r in res if not is_zero(r)]
    ok = not bad
    claim = Claim("eq6.pressure_dynamics", "printed",
                  f"rows {_rows(s.n)} of eq. (7) equal eq. (6), with xdot = p/M",
                  "exact", ok, "identical for any volumes V_j(x)" if ok else "rows differ")
    if not ok:
        extra, cex = _fail_info(bad[0], s)
        claim.detail += f"; {cex}"
        claim.residual, claim.counterexample = extra["residual"], extra["counterexample"]
    return [claim]


def _zeta_dot(s, observer_rate, dynamics, estimation_error, law=None):
    """d zeta/dt along (7) and (9) with F constant (U only matters if zeta depends on P)."""
    x, p, P, F_hat = s.x, s.p, s.P, s.F_hat
    U = s.flows() if law is None else law
    dyn = dynamics(x, p, P, U, s.F, s.prm, s.be)
    zeta = estimation_error(F_hat, p, s.F, s.prm)
    rates = list(dyn) + [observer_rate(x, p, P, F_hat, s.prm, s.be)]
    return sum(sp.diff(zeta, v) * r for v, r in zip(s.rates_of, rates)), zeta


def check_prop1(observer_rate=ctl.observer_rate, dynamics=plant.dynamics,
                estimation_error=ctl.estimation_error, model=None):
    s = symbols(model=model)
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


def check_eq10(observer_rate=ctl.observer_rate, dynamics=plant.dynamics, model=None):
    s = symbols(model=model)
    x, p, P, F_hat, prm, be = s.x, s.p, s.P, s.F_hat, s.prm, s.be
    zdot, zeta = _zeta_dot(s, observer_rate, dynamics, ctl.estimation_error)
    H = plant.hamiltonian(x, p, P, prm, be)
    dxH, dpH = sp.diff(H, x), sp.diff(H, p)
    V = volumes(x, prm, be)
    A = areas(x, prm, be)
    beta = ctl.beta(p, prm)
    # Eq. (10) as printed (the pair's two pressure terms: one per actuator).
    pressure_terms = sum(Gj * Aj / Vj * sp.diff(H, Pj)
                         for Gj, Aj, Vj, Pj in zip(plant.bulk_moduli(prm), A, V, P))
    printed = (observer_rate(x, p, P, F_hat, prm, be)
               + sp.diff(beta, x) * p / mass(x, prm, be)
               + sp.diff(beta, p) * (-dxH - F_hat - beta + zeta)
               + sp.diff(beta, p) * (pressure_terms - prm.R * dpH))
    return [_identity("eq10.zeta_dot", "printed",
                      "eq. (10) is the time derivative of eq. (8) along (7)",
                      zdot - printed, s, "eq. (10) equals d zeta/dt identically",
                      "eq. (10) differs from d zeta/dt")]


# --------------------------------------------------------------------------------------
# Lemma 1 and the matching equations


def _residual_rows(s, law, form, matching_residuals):
    U = law(s.x, s.p, s.P, s.F_hat, s.x_star, s.prm, s.be)
    return matching_residuals(s.x, s.p, s.P, s.F_hat, s.x_star, U, s.F, s.prm, s.be,
                              form=form)


#: The rows of eq. (13) the pair has: lemma1.row1 ... row4 are always reported (a row the
#: model does not have, row 4 for N = 1, as not applicable); a model with more actuators
#: adds lemma1.row5 ... row{N+2}.
PAIR_ROWS = 4


def check_lemma1(printed_law=ctl.control_law_printed, shipped_law=ctl.control_law,
                 matching_residuals=ctl.matching_residuals, model=None):
    s = symbols(model=model)
    prm, be, n = s.prm, s.be, s.n
    zeta = ctl.estimation_error(s.F_hat, s.p, s.F, prm)
    varsig = ctl.varsigma(s.x, s.P, s.F_hat, s.x_star, prm, be)
    ds_dx = sp.diff(varsig, s.x)
    A = areas(s.x, prm, be)
    M = mass(s.x, prm, be)
    # Candidate residuals of the printed subject, each verified before it is reported.
    candidates = {
        2: (2 * zeta, "2 zeta", "eq. (13) row 2: the estimation error enters as +zeta, not -zeta "
                      "(with zeta = F_hat + beta - F of eq. (8))"),
    }
    for j in range(1, n + 1):
        shown = f"-(1 - 1/k_m)(1 + k_m d_x varsigma) p/({_nA(n, j)} M)"
        if j == 1:
            corr = (f"eq. (16): use p/M_d = p/(k_m M), not p/M, in the term (1 + k_m d_x "
                    f"varsigma){_over(n, 1)} p/M, as {_rows_require(n)}")
        else:
            corr = (f"eq. (16): use p/M_d = p/(k_m M) in the term (1 + k_m d_x varsigma)"
                    f"{_over(n, j)} p/M")
        candidates[2 + j] = (-(1 - 1 / prm.k_m) * (1 + prm.k_m * ds_dx) * s.p / (n * A[j - 1] * M),
                             shown, corr)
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
        for i in range(len(rows) + 1, PAIR_ROWS + 1):
            out.append(not_applicable(
                f"lemma1.row{i}", subject, f"row {i}: {what}", "exact",
                f"N = {n}: eq. (13) has {n + 2} rows (x, p and one pressure per actuator)"))
    return out


def check_eq17_row2(dynamics=plant.dynamics, s_matrix=ctl.s_matrix, model=None):
    """Row 2 of eq. (17) as printed, with the parameters (15)."""
    s = symbols(model=model)
    x, p, P, F_hat, x_star, prm, be = s.x, s.p, s.P, s.F_hat, s.x_star, s.prm, s.be
    open_row = dynamics(x, p, P, [0] * s.n, s.F, prm, be)[1]
    S = s_matrix(x, P, F_hat, x_star, prm, be)
    M_d = prm.k_m * mass(x, prm, be)
    varsig = ctl.varsigma(x, P, F_hat, x_star, prm, be)
    Omega_d = prm.k_p * (x_star - x) ** 2 / 2
    zeta = ctl.estimation_error(F_hat, p, s.F, prm)
    A = areas(x, prm, be)
    common = (-S[0][1] * (sp.diff(Omega_d, x) + sp.diff(p ** 2 / M_d, x) / 2
                          + varsig * sp.diff(varsig, x))
              - (-S[1][1]) * p / M_d + sum(S[1][2 + j] * varsig * A[j] for j in range(s.n)))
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


def check_skew(s_matrix=ctl.s_matrix, model=None):
    s = symbols(model=model)
    S = s_matrix(s.x, s.P, s.F_hat, s.x_star, s.prm, s.be)
    size = s.n + 2
    bad = [(i, j) for i in range(size) for j in range(size)
           if i != j and not is_zero(S[i][j] + S[j][i])]
    detail = ("S + S^T has zero off-diagonal entries: J = (S - S^T)/2 is skew, the damping "
              "is diagonal" if not bad else f"S + S^T is not zero at entries {bad}")
    if not bad and s.n != 2:
        share = "" if s.n == 1 else f"{s.n} "
        detail += (f" ({size} x {size}; the force error shared equally, S_2j = (1 + k_m d_x "
                   f"varsigma)/({share}d_Pj varsigma))")
    return [Claim("eq13.skew", "printed",
                  "the interconnection part of the closed-loop matrix of (13) is skew-symmetric",
                  "exact", not bad, detail)]


def check_damping(s_matrix=ctl.s_matrix, model=None):
    s = symbols(model=model)
    prm, size = s.prm, s.n + 2
    S = s_matrix(s.x, s.P, s.F_hat, s.x_star, prm, s.be)
    R_d = [[-(S[i][j] + S[j][i]) * sp.Rational(1, 2) for j in range(size)] for i in range(size)]
    M = mass(s.x, prm, s.be)
    A = areas(s.x, prm, s.be)
    expected = [0, prm.k_m * (prm.R - prm.alpha * M)] + [prm.k_i / Aj ** 2 for Aj in A]
    diagonal = all(is_zero(R_d[i][j]) for i in range(size) for j in range(size) if i != j)
    entries = all(is_zero(R_d[i][i] - expected[i]) for i in range(size))
    ok = diagonal and entries
    pressures = ", ".join(f"k_i/A_{j}^2" for j in range(1, s.n + 1)) if s.n <= 4 else \
        "k_i/A_j^2 (j = 1..N)"
    detail = (f"dissipation = diag(0, k_m (R - alpha M), {pressures}): PSD <=> "
              "alpha <= R/M (k_m > 0) and k_i >= 0, matching Remark 3's 0 < alpha < R/M "
              "(strict for positive damping); M varies with x, so it must hold for M_max"
              if ok else "the dissipation part is not diag(0, S22, S33, ...) as (15) states")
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


def check_theta_pd(theta_printed=ctl.theta_printed, theta_shipped=ctl.theta_shipped,
                   model=None):
    s = symbols(model=model)
    prm, n = s.prm, s.n
    M = mass(s.x, prm, s.be)
    W = (prm.R - prm.alpha * M) * prm.alpha * prm.k_m
    out = []
    for subject, theta in (("printed", theta_printed), ("shipped", theta_shipped)):
        m1, m2, m3 = _minors(theta(s.x, prm, s.be))
        # Sylvester: Theta > 0 <=> m1, m2, m3 > 0.  With M, k_m, alpha > 0:
        # m1 = (R - alpha M)/(k_m M^2), m2 = (W - 1/4)/(k_m M)^2, m3 = N k_i m2, and
        # W > 1/4 implies R - alpha M > 0, so the condition is k_i > 0 and W > 1/4.
        ok = (is_zero(m1 - (prm.R - prm.alpha * M) / (prm.k_m * M ** 2))
              and is_zero(m2 * (prm.k_m * M) ** 2 - (W - sp.Rational(1, 4)))
              and is_zero(m3 - n * prm.k_i * m2))
        times = "k_i" if n == 1 else f"{n} k_i"
        detail = ("leading minors: (R - alpha M)/(k_m M^2), ((R - alpha M) alpha k_m - 1/4)"
                  f"/(k_m M)^2, {times} times that; with alpha, k_m, M > 0 the first follows "
                  "from the second" if ok else "the minors do not reduce to the stated "
                                               "conditions")
        out.append(Claim("prop2.theta_pd", subject,
                         "Theta > 0 <=> k_i > 0 and (R - alpha M) alpha k_m > 1/4 (Sylvester)",
                         "exact", ok, detail))
    return out


def _psi_dot(s, law, observer_rate=ctl.observer_rate, dynamics=plant.dynamics,
             lyapunov_function=ctl.lyapunov_function):
    x, p, P, F_hat, prm, be = s.x, s.p, s.P, s.F_hat, s.prm, s.be
    U = law(x, p, P, F_hat, s.x_star, prm, be)
    rates = list(dynamics(x, p, P, U, s.F, prm, be))
    rates.append(observer_rate(x, p, P, F_hat, prm, be))
    Psi = lyapunov_function(x, p, P, F_hat, s.x_star, s.F, prm, be)
    return sum(sp.diff(Psi, v) * r for v, r in zip(s.rates_of, rates))


def _quadratic(s, theta):
    xb = ctl.lyapunov_state(s.x, s.p, s.P, s.F_hat, s.x_star, s.F, s.prm, s.be)
    T = theta(s.x, s.prm, s.be)
    return sum(xb[i] * T[i][j] * xb[j] for i in range(3) for j in range(3))


def check_lyapunov(printed_law=ctl.control_law_printed, shipped_law=ctl.control_law,
                   matching_law=ctl.control_law_matching, observer_rate=ctl.observer_rate,
                   theta_printed=ctl.theta_printed, theta_shipped=ctl.theta_shipped,
                   model=None):
    s = symbols(model=model)
    prm, n = s.prm, s.n
    zeta = ctl.estimation_error(s.F_hat, s.p, s.F, prm)
    varsig = ctl.varsigma(s.x, s.P, s.F_hat, s.x_star, prm, s.be)
    F_hat_dot = observer_rate(s.x, s.p, s.P, s.F_hat, prm, s.be)
    M = mass(s.x, prm, s.be)
    ds_dx = sp.diff(varsig, s.x)
    cross = 2 * s.p * zeta / (prm.k_m * M)
    drop = -varsig * F_hat_dot
    law16 = -(1 - 1 / prm.k_m) * (1 + prm.k_m * ds_dx) * varsig * s.p / M
    statement = (f"Psi_dot = -x_bar^T Theta x_bar along the full closed loop (x, p, "
                 f"{pressures_text(n)} and F_hat evolving, F constant), no term dropped")
    rows = {1: "row 3", 2: "rows 3-4"}.get(n, f"the pressure rows {_rows(n)}")
    out = []
    cases = (
        ("printed", "prop2.lyapunov_derivative", printed_law, theta_printed,
         cross + drop + law16,
         "Psi_dot + x_bar^T Theta x_bar = 2 p zeta/M_d - varsigma dF_hat/dt - (1 - 1/k_m)"
         "(1 + k_m d_x varsigma) varsigma p/M (verified exactly): the sign of the p zeta "
         "cross term comes from (13)'s -zeta; the proof drops -varsigma dF_hat/dt (H_d "
         "depends on F_hat through varsigma); and (16) is not the law (17) yields",
         "ship the law solved from the corrected closed loop: (13) with +zeta in row 2 and "
         f"the observer feed-forward dF_hat/dt{_over(n, 'j')} in {rows}; Theta's off-diagonal "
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


def _set_name(n: int) -> str:
    return {1: "point", 2: "line", 3: "plane"}.get(n, f"{n - 1}-dimensional set")


def check_equilibrium(shipped_law=ctl.control_law, dynamics=plant.dynamics,
                      observer_rate=ctl.observer_rate, model=None):
    s = symbols(model=model)
    x, P, F_hat, x_star, prm, be, n = s.x, s.P, s.F_hat, s.x_star, s.prm, s.be, s.n
    force = force_text(n, _has_spring(s))
    A = areas(x, prm, be)
    last = P[-1]
    varsig = ctl.varsigma(x, P, F_hat, x_star, prm, be)
    # x_bar = 0: p = 0, zeta = 0 (so F = F_hat), varsigma = 0 (solved for the last pressure;
    # varsigma is affine in it with slope A_N != 0, so the solution is unique).
    solutions = sp.solve(sp.Eq(varsig, 0), last)
    unique = len(solutions) == 1 and is_zero(sp.diff(varsig, last, 2))
    last_on = solutions[0]
    at = {s.p: 0, s.F: F_hat}
    U = shipped_law(x, s.p, P, F_hat, x_star, prm, be)
    rates = list(dynamics(x, s.p, P, U, s.F, prm, be))
    rates.append(observer_rate(x, s.p, P, F_hat, prm, be))
    on = [sp.sympify(r).subs(at).subs(last, last_on) for r in rates]
    pdot_ok = is_zero(on[1] + prm.k_p * prm.k_m * (x - x_star))
    at_star = [sp.sympify(r).subs(x, x_star) for r in on]
    set_ok = all(is_zero(r) for r in at_star)
    # Paper: "varsigma = 0 implies A1 P1 + A2 P2 = k_p (x* - x) + F_hat" (the actuators'
    # force; with a [potential] the spring's -dPhi/dx is part of it, as in varsigma).
    spring = ctl.conservative_force(x, prm, be)
    actuated = sum(Aj * Pj for Aj, Pj in zip(A, P)) + (0 if spring is None else spring)
    actuated = actuated.subs(last, last_on)
    paper_line = actuated - (prm.k_p * (x_star - x) + F_hat)
    corrected = actuated - (prm.k_p * prm.k_m * (x_star - x) + F_hat)
    free = pressures_text(n - 1) if n > 1 else ""
    shape = _set_name(n)
    if n == 1:
        printed = Claim(
            "prop2.equilibrium", "printed",
            "the equilibrium (x, xdot, P1) = (x*, 0, P1*) is a point",
            "exact", set_ok and unique and pdot_ok,
            "x_bar = 0 forces x = x* (pdot = -k_p k_m (x - x*)) and varsigma = 0 fixes P1 "
            f"(varsigma is affine in P1 with slope A1 != 0): the one point {{x = x*, p = 0, "
            f"F_hat = F, {force} = F}} is the equilibrium (verified exactly; N = 1, the "
            "pressure has no null space)" if set_ok and unique and pdot_ok
            else "the equilibrium is not the point the analysis gives")
    else:
        stars = (", ".join(f"P{j}*" for j in range(1, n + 1)) if n <= 4
                 else f"P1*, ..., P{n}*")
        printed = Claim(
            "prop2.equilibrium", "printed",
            f"the equilibrium (x, xdot, {pressures_text(n)}) = (x*, 0, {stars}) is a point",
            "exact", not set_ok,
            f"x_bar = 0 forces x = x* (pdot = -k_p k_m (x - x*)), but then every "
            f"({pressures_text(n)}) on the {shape} {force} = F_hat = F (areas at x = x*) is an "
            f"equilibrium (verified exactly): a {n - 1}-dimensional set, so no single point "
            "of it is asymptotically stable"
            if set_ok else f"the equilibria are not the {shape} the analysis gives",
            correction=f"state the result for the set {{x = x*, p = 0, F_hat = F, "
                       f"{force} = F}}")
        if n == 2 and set_ok and not _has_spring(s):
            # The pair's wording, as the report has always printed it.
            printed.detail = (
                "x_bar = 0 forces x = x* (pdot = -k_p k_m (x - x*)), but then every (P1, P2) "
                "on the line A1(x*) P1 + A2(x*) P2 = F_hat = F is an equilibrium (verified "
                "exactly): a one-dimensional set, so no single point of it is asymptotically "
                "stable")
    varsigma_zero = _identity(
        "prop2.varsigma_zero", "printed",
        "varsigma = 0 implies A1 P1 + A2 P2 = k_p (x* - x) + F_hat" if n == 2 and
        not _has_spring(s) else f"varsigma = 0 implies {force} = k_p (x* - x) + F_hat",
        paper_line, s, "holds", "eq. (14) gives k_p k_m (x* - x) + F_hat: the printed line "
                                "misses k_m",
        correction=f"{force} = k_p k_m (x* - x) + F_hat" if is_zero(corrected) else None)
    if n == 1:
        shipped_stmt = (f"x_bar = 0 implies x = x*, and the equilibrium is the point "
                        f"{{x = x*, p = 0, F_hat = F, {force} = F}}")
        shipped_ok_detail = ("on x_bar = 0, pdot = -k_p k_m (x - x*); at x = x* every rate "
                             "vanishes at the one point varsigma = 0 leaves (N = 1): the "
                             "closed loop converges to this point")
    else:
        shipped_stmt = (f"x_bar = 0 implies x = x*, and the equilibria form the {shape} "
                        f"{{x = x*, p = 0, F_hat = F, {force} = F}}")
        shipped_ok_detail = (f"on x_bar = 0, pdot = -k_p k_m (x - x*); at x = x* every rate "
                             f"vanishes on the {shape} ({free} free): the closed loop "
                             "converges to this set")
    shipped = Claim("prop2.equilibrium", "shipped", shipped_stmt, "exact",
                    pdot_ok and set_ok and unique,
                    shipped_ok_detail if pdot_ok and set_ok and unique
                    else "the equilibrium set is not as stated")
    return [printed, varsigma_zero, shipped]


def exact_axis(phys, model=None) -> tuple:
    """The axis ``(x_min, x_max)`` of ``phys`` (its model's), as exact sympy numbers: the
    model file's axis expressions with the parameters at the exact values of their doubles
    (the paper's: ``(-x0, x_M - x0)``)."""
    phys, model = resolve(phys, model)
    values = {k: sp.Rational(v) for k, v in model_values(phys, model).items()}
    be = sympy_backend()
    env = model.environment(sp.Symbol("x", real=True), be, values)
    ends = []
    for expr, fixed in zip(model.axis_exprs, (model.x_min, model.x_max)):
        ends.append(sp.Rational(fixed) if expr is None else sp.sympify(expr.emit(env, be)))
    return tuple(ends)


def _numeric_areas(s, phys):
    """``(A_1, ..., A_N)`` of the model's volumes for the parameters ``phys``, as exact sympy
    expressions in ``s.x`` (float constants at their exact values)."""
    A = areas(s.x, s.prm, s.be)
    values = {getattr(s.prm, name): sp.Rational(v)
              for name, v in model_values(phys, s.model).items()}
    return tuple(exact_rationals(a).xreplace(values) for a in A)


def _sampled(expr, x, points, dps: int = 40):
    f = sp.lambdify(x, expr, modules="mpmath")
    with mpmath.workdps(dps):
        return [f(mpmath.mpf(p)) for p in points]


def _zeros(total, x, lo, hi, n: int = 400):
    """Where ``total(x) = 0`` on the open axis ``(lo, hi)`` (exact sympy ends).

    Returns ``(zeros, exact_mid, identically, points)``: the zeros found (the middle of the
    axis tested exactly, and every sign change over ``n`` interior points, refined by
    bisection), whether the middle is an exact zero, whether ``total`` is identically zero,
    and the sample points.
    """
    mid = (lo + hi) / 2
    points = [lo + (hi - lo) * sp.Rational(k, n + 1) for k in range(1, n + 1)]
    if is_zero(total):
        return [float(mid)], True, True, points
    exact_mid = is_zero(total.xreplace({x: mid}))
    if x not in total.free_symbols:
        return ([float(mid)] if exact_mid else []), exact_mid, False, points
    values = _sampled(total, x, points)
    zeros = [float(mid)] if exact_mid else []
    f = sp.lambdify(x, total, modules="mpmath")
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
    return sorted(zeros), exact_mid, False, points


def _ranges(A, x, points) -> list:
    out = []
    for a in A:
        v = [float(t) for t in _sampled(a, x, points)] if x in a.free_symbols else [float(a)]
        out.append((min(v), max(v)))
    return out


def _ranges_text(ranges) -> str:
    parts = [f"A{j} = {a:.4g} m^2" if a == b else f"A{j} in [{a:.4g}, {b:.4g}] m^2"
             for j, (a, b) in enumerate(ranges, 1)]
    return ", ".join(parts) + " over the stroke (sampled)"


def check_global(varsigma=ctl.varsigma, phys=None, model=None):
    """Proposition 2's radial unboundedness, and its proviso ``A1 != -A2`` (for N actuators:
    ``A1 + ... + AN != 0``; not applicable for N = 1) for the parameters at hand (``phys``:
    a :class:`PhysicalParams` or :class:`ModelParams`; default the model's own)."""
    phys, model = resolve(phys, model)
    s = symbols(generic=False, model=model)
    x, P, prm, be, n = s.x, s.P, s.prm, s.be, s.n
    A = areas(x, prm, be)
    t = sp.Symbol("t", positive=True)
    varsig = varsigma(x, P, s.F_hat, s.x_star, prm, be)
    A_num = _numeric_areas(s, phys)
    lo, hi = exact_axis(phys, model)
    paper = is_paper(model)
    if paper:
        stroke = f"(-x0, x_M - x0) = ({-phys.x0:.6g}, {phys.x_M - phys.x0:.6g}) m"
    else:
        stroke = f"(x_min, x_max) = ({float(lo):.6g}, {float(hi):.6g}) m"
    points = [lo + (hi - lo) * sp.Rational(k, 401) for k in range(1, 401)]
    ranges = _ranges(A_num, x, points)
    areas_text = _ranges_text(ranges)
    if n == 1:
        # One actuator: varsigma is affine in P1 with slope A1, which keeps one sign on the
        # axis: P1 -> infinity does drive varsigma to infinity.
        slope_ok = is_zero(sp.diff(varsig, P[0]) - A[0]) and is_zero(sp.diff(varsig, P[0], 2))
        zeros, exact_mid, identically, _pts = _zeros(A_num[0], x, lo, hi)
        constant = x not in A_num[0].free_symbols
        holds = slope_ok and not zeros
        method = "exact" if constant or identically or exact_mid else "numeric-sampled"
        if holds:
            detail = ("N = 1: varsigma = A1 P1 + (terms free of P1) (verified exactly) and "
                      + (f"A1 = {float(A_num[0]):.4g} m^2, a non-zero constant (exact)"
                         if constant else
                         f"{areas_text}: A1 keeps its sign at 400 points (sampled, not proven)")
                      + ", so |P1| -> infinity drives |varsigma| to infinity and Psi is "
                        "radially unbounded (no proviso needed)")
        else:
            detail = ("varsigma is not affine in P1 with slope A1" if not slope_ok else
                      f"A1 = 0 at x = {', '.join(f'{z:.6g}' for z in zeros)} m inside the "
                      f"stroke {stroke}")
        return [
            Claim("prop2.global", "printed",
                  "P1 -> infinity implies varsigma -> infinity (A1 != 0), so Psi is radially "
                  "unbounded", method, holds, detail),
            not_applicable("prop2.global.proviso", "printed",
                           "A1 != -A2 holds on the validity envelope", "exact",
                           "N = 1: the proviso A1 != -A2 is the pair's (there is no A2); the "
                           "one actuator's A1 != 0 is prop2.global's"),
        ]
    # N >= 2: along (A2, -A1, 0, ..., 0) (a null direction of the areas) varsigma is constant.
    shift = {P[0]: P[0] + t * A[1], P[1]: P[1] - t * A[0]}
    along = varsig.subs(shift, simultaneous=True) - varsig
    unbounded_fails = is_zero(along)
    if n == 2 and ranges[0][1] < 0 < ranges[1][0]:
        growth = f"{areas_text}: both pressures grow without bound"
    else:
        growth = f"{areas_text}: the pressures leave every bounded set"
    direction = ("(P1, P2) + t (A2, -A1)" if n == 2 else
                 f"({pressures_text(n)}) + t (A2, -A1" + ", 0" * (n - 2) + ")")
    total = sum(A_num)
    zeros, exact_mid, identically, _pts = _zeros(total, x, lo, hi)
    sum_text = "A1 + A2" if n == 2 else " + ".join(f"A{j}" for j in range(1, n + 1)) \
        if n <= 4 else "sum_j A_j"
    proviso_stmt = ("A1 != -A2 holds on the validity envelope" if n == 2 else
                    f"{sum_text} != 0 holds on the validity envelope (the pair's A1 != -A2)")
    mid = float((lo + hi) / 2)
    if identically:
        proviso_detail = (f"{sum_text} = 0 identically, for every x (verified exactly): the "
                          f"proviso fails on the whole stroke {stroke}")
        proviso_method = "exact"
    elif zeros:
        others = [z for z in zeros if not (exact_mid and z == mid)]
        parts = []
        if exact_mid:
            if paper:
                parts.append(f"exactly at the mid-stroke x = x_M/2 - x0 = {mid:.6g} m, where "
                             f"both actuators are contracted by x_M/2 = {phys.x_M / 2:.6g} m "
                             f"(x0 = {phys.x0:.6g} m, x_M = {phys.x_M:.6g} m)"
                             + (", i.e. at the start position x = 0" if mid == 0 else ""))
            else:
                parts.append(f"exactly at the middle of the axis x = (x_min + x_max)/2 = "
                             f"{mid:.6g} m")
        if others:
            parts.append("at " + ", ".join(f"x = {z:.6g} m" for z in others)
                         + " (sign changes, refined by bisection)")
        proviso_detail = (f"{sum_text} = 0 {'; and '.join(parts)}: the proviso fails inside "
                          f"the stroke {stroke}")
        proviso_method = "exact" if exact_mid else "numeric-sampled"
    elif x not in total.free_symbols:
        proviso_detail = (f"{sum_text} = {float(total):.6g} m^2, a non-zero constant (verified "
                          f"exactly) on the stroke {stroke}")
        proviso_method = "exact"
    else:
        where = (f"the mid-stroke x = {mid:.6g} m" if paper
                 else f"the middle of the axis x = {mid:.6g} m")
        proviso_detail = (f"{sum_text} keeps its sign at 400 points of the stroke {stroke} "
                          f"and is not 0 at {where} (sampled, not proven)")
        proviso_method = "numeric-sampled"
    pressures = pressures_text(n)
    proviso = "A1 != -A2" if n == 2 else f"{sum_text} != 0 (the pair's A1 != -A2)"
    statement = (f"{pressures} -> infinity implies varsigma -> infinity provided {proviso}, "
                 "so Psi is radially unbounded")
    return [
        Claim("prop2.global", "printed", statement, "exact", not unbounded_fails,
              f"false for every x: along {direction}, t -> infinity, varsigma is "
              f"constant (verified exactly); with {growth}, so Psi is not radially unbounded "
              f"in ({pressures})" if unbounded_fails else "varsigma grows along every direction",
              correction="claim radial unboundedness in (x - x*, p, varsigma, zeta) and "
                         "convergence to the equilibrium set, not to a point"),
        Claim("prop2.global.proviso", "printed", proviso_stmt, proviso_method, not zeros,
              proviso_detail),
    ]


def check_remark3(theta_time_varying=ctl.theta_time_varying, model=None):
    s = symbols(model=model)
    prm = s.prm
    eps = sp.Symbol("epsilon", positive=True)
    M = mass(s.x, prm, s.be)
    T = theta_time_varying(s.x, eps, prm, s.be)
    m1, m2, m3 = _minors(T)
    W = (prm.R - prm.alpha * M) * prm.alpha
    condition = W * prm.k_m - (1 + eps * prm.k_m) ** 2 / 4
    cond_ok = (is_zero(m2 * (prm.k_m * M) ** 2 - condition)
               and is_zero(m3 - s.n * prm.k_i * m2))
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
                  target=stepper.stepper_target, model=None):
    """Remark 2 (the stepper mapping of a flow rate): independent of the model."""
    be = sympy_backend()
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


def check_eq12(observer_rate=ctl.observer_rate, dynamics=plant.dynamics, model=None):
    s = symbols(model=model)
    zdot, zeta = _zeta_dot(s, observer_rate, dynamics, ctl.estimation_error)
    upsilon = zeta ** 2 / 2
    res = zeta * zdot + 2 * s.prm.alpha * upsilon
    return [_identity("eq12.upsilon", "printed",
                      "Upsilon = zeta^2/2 has Upsilon_dot = -alpha zeta^2 = -2 alpha Upsilon",
                      res, s, "identity holds; the printed '< 0' is '<= 0' (it is 0 at "
                              "zeta = 0), which Proposition 1 needs anyway",
                      "Upsilon_dot differs from -2 alpha Upsilon")]


def check_eq19_20(theta_printed=ctl.theta_printed, s_matrix=ctl.s_matrix, model=None):
    """Eq. (19) as printed (its ``2 k_i`` read as ``N k_i``), refactored as eq. (20) with
    Theta of (18)."""
    s = symbols(model=model)
    prm = s.prm
    S = s_matrix(s.x, s.P, s.F_hat, s.x_star, prm, s.be)
    zeta = ctl.estimation_error(s.F_hat, s.p, s.F, prm)
    varsig = ctl.varsigma(s.x, s.P, s.F_hat, s.x_star, prm, s.be)
    dpHd = sp.diff(ctl.desired_hamiltonian(s.x, s.p, s.P, s.F_hat, s.x_star, prm, s.be), s.p)
    S22 = -S[1][1]
    eq19 = (-S22 * dpHd ** 2 - dpHd * zeta - prm.alpha * zeta ** 2
            - s.n * prm.k_i * varsig ** 2)
    return [_identity("eq20.refactoring", "printed",
                      "eq. (19) equals -x_bar^T Theta x_bar with Theta of (18)",
                      eq19 + _quadratic(s, theta_printed), s,
                      "(19) = -x_bar^T Theta x_bar identically (whether (19) is Psi_dot is "
                      "prop2.lyapunov_derivative)", "(19) and (20) differ")]


def check_remark1(s_matrix=ctl.s_matrix, model=None):
    """Remark 1: with varsigma' = varsigma + alpha p, row 1 of (13) needs S13 != 0."""
    s = symbols(model=model)
    x, p, prm, be = s.x, s.p, s.prm, s.be
    varsig_alt = ctl.varsigma(x, s.P, s.F_hat, s.x_star, prm, be) + prm.alpha * p
    M = mass(x, prm, be)
    H_d_alt = (p ** 2 / (2 * prm.k_m * M) + prm.k_p * (s.x_star - x) ** 2 / 2
               + varsig_alt ** 2 / 2)
    S = s_matrix(x, s.P, s.F_hat, s.x_star, prm, be)  # S13 = S14 = 0 (S_1j = 0, j > 2)
    row1 = sum(S[0][j] * sp.diff(H_d_alt, v) for j, v in enumerate((x, p, *s.P)))
    residual = p / M - row1  # open-loop xdot minus closed-loop row 1
    # The printed modified first equation: M^-1 p = S12 M_d^-1 p + S12 varsigma d_p varsigma
    # + S13 ... (S13 = S14 = 0 here): its extra term is exactly the residual's negative.
    extra = S[0][1] * varsig_alt * sp.diff(varsig_alt, p)
    needs_s13 = not is_zero(residual) and is_zero(residual + extra)
    zeros = " = ".join(f"S1{j}" for j in range(3, s.n + 3)) if s.n <= 4 else "S_1j (j > 2)"
    return [Claim("remark1.alternative", "printed",
                  "with varsigma + alpha p in (14), d_p varsigma != 0 and the first matching "
                  "equation gains S12 varsigma d_p varsigma, so S13 != 0 is required",
                  "exact", needs_s13,
                  f"row 1 then misses -k_m alpha varsigma' (verified exactly): {zeros} = 0 "
                  "no longer matches, as the remark says" if needs_s13 else
                  "the alternative varsigma does not behave as Remark 1 states")]


#: The exact checks whose details are computed for the physical parameters at hand: they
#: take ``phys=`` (a :class:`PhysicalParams` or a :class:`ModelParams`).  Every check takes
#: ``model=`` (a ``ModelFile``; default the paper's pair).
PHYS_CHECKS = (check_global,)

#: Every exact check, in report order.
ALL_EXACT = (check_eq6, check_eq10, check_prop1, check_eq12, check_lemma1, check_eq17_row2,
             check_remark1, check_skew, check_damping, check_theta_pd, check_eq19_20,
             check_lyapunov, check_equilibrium, check_global, check_remark3, check_remark2)
