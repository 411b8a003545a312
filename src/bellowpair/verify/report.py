"""``make verify``: run every claim, print the table, write ``verify.json`` and ``verify.md``.

Exit status: non-zero if and only if a *shipped* claim fails.  A printed claim that fails is
a finding about the paper, reported with its residual, a concrete failing state and the
smallest correction found.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from bellowpair.model import GAIN_PRESETS, Gains, PhysicalParams
from bellowpair.files import write_atomic
from bellowpair.model.errors import EnvelopeError, ModelError, ParameterError
from . import exact, structural, tuning
from .claims import Claim

__all__ = ["collect", "run_verify", "write_json", "write_markdown", "format_table"]

#: The paper's printed value of (R - alpha M) alpha k_m for the simulation tuning (Sec. IV-A).
PRINTED_SIM_MARGIN = 80.0


def _tuning_claims(gains: Gains, phys: PhysicalParams):
    out = []
    for cid, preset in (("sec4.sim_tuning", "simulation"), ("sec4.exp_tuning", "experiment")):
        rep = tuning.check_tuning(GAIN_PRESETS[preset], phys)
        out.append(Claim(cid, "printed",
                         f"the paper's {preset} tuning satisfies Proposition 2 and Remark 3 "
                         "over the envelope (M varies with x)", "interval", rep.holds,
                         rep.summary()))
    sim = tuning.check_tuning(GAIN_PRESETS["simulation"], phys)
    lo, hi = sim.product_range
    attained = lo - 0.5 <= PRINTED_SIM_MARGIN <= hi + 0.5
    if attained:
        verdict = f"the printed {PRINTED_SIM_MARGIN:g} is attained (within 0.5)"
    else:
        verdict = (f"the printed {PRINTED_SIM_MARGIN:g} is not attained ("
                   + ("the computed range still clears 1/4)" if lo > 0.25
                      else "and the computed range does not clear 1/4)"))
    out.append(Claim("sec4.sim_tuning.value", "printed",
                     f"(R - alpha M) alpha k_m = {PRINTED_SIM_MARGIN:g} for the simulation "
                     "tuning", "interval", attained,
                     f"computed [{lo:.6g}, {hi:.6g}] over the envelope (M in "
                     f"[{sim.mass_range[0]:.7g}, {sim.mass_range[1]:.7g}] kg, R = "
                     f"{phys.R:g} N*s/m); {verdict}",
                     correction=None if attained else f"(R - alpha M) alpha k_m ~ {lo:.4g}"))
    rep = tuning.check_tuning(gains, phys)
    out.append(Claim("tuning.stability", "shipped",
                     f"the tuning under test (k_p={gains.k_p:g}, k_m={gains.k_m:g}, "
                     f"k_i={gains.k_i:g}, alpha={gains.alpha:g}) satisfies every shipped "
                     "stability condition over the envelope", "interval", rep.holds,
                     rep.summary()))
    damping = next(c for c in rep.conditions if "R/M" in c.name or "alpha <" in c.name)
    out.append(Claim("eq13.damping_psd", "shipped",
                     "the shipped closed loop's dissipation diag(0, k_m(R - alpha M), "
                     "k_i/A_1^2, k_i/A_2^2) is PSD for the tuning under test over the envelope",
                     "interval", damping.holds and gains.k_i > 0, damping.describe()))
    M_lo, M_hi = rep.mass_range
    out.append(Claim("prop2.global", "shipped",
                     "Psi is positive definite and radially unbounded in (x - x*, p, varsigma, "
                     "zeta): Psi >= p^2/(2 k_m M_max) + k_p (x - x*)^2/2 + (varsigma^2 + "
                     "zeta^2)/2", "interval", 0 < M_lo <= M_hi < float("inf"),
                     f"M in [{M_lo:.7g}, {M_hi:.7g}] kg over the envelope (rigorous "
                     "enclosure), so the bound holds; the pressures converge to the "
                     "equilibrium line, not to a point (prop2.equilibrium)"))
    return out, rep


def _run(check, *args, **kwargs):
    """The claims of one check; a model that the check cannot evaluate (an edit to ``model/``
    that breaks a derivation) is a :class:`ModelError` naming the check and the cause."""
    try:
        return check(*args, **kwargs)
    except (ModelError, ParameterError, EnvelopeError):
        raise
    except Exception as exc:
        raise ModelError.wrap(f"verify: {check.__module__.rsplit('.', 1)[-1]}."
                              f"{check.__name__} cannot evaluate the model", exc) from exc


def collect(gains: Gains, phys: PhysicalParams):
    """Every claim, in report order, and the tuning report of ``gains``.

    Raises
    ------
    ModelError
        If a check cannot evaluate the model as written in ``model/``.
    """
    claims = []
    for check in exact.ALL_EXACT:
        claims.extend(_run(check, phys=phys) if check in exact.PHYS_CHECKS else _run(check))
    claims.extend(_run(structural.check_skew_structural))
    claims.extend(_run(structural.check_theta_minors, gains, phys))
    claims.extend(_run(structural.check_generated_c, gains, phys))
    tuning_claims, rep = _run(_tuning_claims, gains, phys)
    claims.extend(tuning_claims)
    return claims, rep


def format_table(claims) -> str:
    rows = [("id", "subject", "method", "holds", "detail")]
    for c in claims:
        detail = c.detail if len(c.detail) <= 90 else c.detail[:87] + "..."
        rows.append((c.id, c.subject, c.method, "yes" if c.holds else "NO", detail))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = []
    for r in rows:
        lines.append("  ".join(r[i].ljust(widths[i]) for i in range(4)) + "  " + r[4])
    return "\n".join(lines)


def write_json(path: Path, claims, rep, elapsed_s: float) -> None:
    doc = {
        "claims": [c.as_dict() for c in claims],
        "tuning": rep.as_dict(),
        "margin": rep.margin,
        "elapsed_s": round(elapsed_s, 3),
    }
    write_atomic(path, json.dumps(doc, indent=2, sort_keys=True) + "\n")


def write_markdown(path: Path, claims, rep, gains: Gains, elapsed_s: float) -> None:
    from bellowpair import compiled

    printed_fail = [c for c in claims if c.subject == "printed" and not c.holds]
    shipped_fail = [c for c in claims if c.subject == "shipped" and not c.holds]
    n_printed = sum(c.subject == "printed" for c in claims)
    n_shipped = len(claims) - n_printed
    lines = [
        "# bellowpair verification report",
        "",
        f"Model source {compiled.MODEL_HASH[:12]}, generated C from CasADi "
        f"{compiled.CASADI_VERSION}; gains under test k_p = {gains.k_p:g}, "
        f"k_m = {gains.k_m:g}, k_i = {gains.k_i:g}, alpha = {gains.alpha:g}; "
        f"{elapsed_s:.1f} s.",
        "",
        f"- **shipped**: {n_shipped - len(shipped_fail)} of {n_shipped} claims hold"
        + ("." if not shipped_fail else
           f"; FAILING: {', '.join(c.id for c in shipped_fail)}."),
        f"- **printed** (the paper as printed): {n_printed - len(printed_fail)} of {n_printed} "
        f"hold; {len(printed_fail)} findings below.",
        "",
        "Methods: `exact` = sympy identity from the model's own definitions (for unspecified "
        "V_j(x) unless the claim is about eq. (3)); `structural` = structural zeros of the "
        "CasADi expression graph; `numeric-sampled` = evaluation over sampled states (a check, "
        "never a proof); `interval` = rigorous interval enclosure over the envelope.",
        "",
        "| id | subject | method | holds | detail |",
        "|---|---|---|---|---|",
    ]
    for c in claims:
        lines.append(f"| `{c.id}` | {c.subject} | {c.method} | {'yes' if c.holds else '**no**'}"
                     f" | {c.detail.replace('|', '/')} |")
    lines += ["", "## Findings: printed claims that fail", ""]
    for c in printed_fail:
        lines.append(f"### `{c.id}`")
        lines.append("")
        lines.append(f"*Claim:* {c.statement}")
        lines.append("")
        lines.append(f"*Finding:* {c.detail}")
        if c.residual:
            lines.append("")
            lines.append(f"*Residual:* `{c.residual}`")
        if c.counterexample:
            lines.append("")
            lines.append(f"*Concrete state:* `{c.counterexample}`")
        if c.correction:
            lines.append("")
            lines.append(f"*Smallest correction found:* {c.correction}")
        lines.append("")
    lines += ["## Tuning under test", "", rep.summary(), ""]
    for cond in rep.conditions:
        lines.append(f"- {cond.describe()}")
    lines.append("")
    write_atomic(path, "\n".join(lines))


def run_verify(gains: Gains | None = None, phys: PhysicalParams | None = None,
               out_dir: Path = Path("build")) -> tuple:
    """Check every claim and write ``verify.json``, ``verify.md`` and the tuning region plot
    into ``out_dir``.

    Returns
    -------
    claims : list of Claim
    elapsed_s : float
        How long the checks took [s].
    written : list of Path
        The files written.
    """
    gains = gains if gains is not None else GAIN_PRESETS["simulation"]
    phys = phys if phys is not None else PhysicalParams()
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    claims, rep = collect(gains, phys)
    plot = tuning.admissible_region_plot(phys, out_dir / "verify" / "tuning_region.png",
                                         gains_marks={"under test": gains})
    elapsed = time.perf_counter() - t0
    write_json(out_dir / "verify.json", claims, rep, elapsed)
    write_markdown(out_dir / "verify.md", claims, rep, gains, elapsed)
    return claims, elapsed, [out_dir / "verify.json", out_dir / "verify.md", Path(plot)]
