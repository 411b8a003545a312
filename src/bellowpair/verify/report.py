"""``make verify``: run every claim, print the table, write ``verify.json`` and ``verify.md``.

Exit status: non-zero if and only if a *shipped* claim fails.  A printed claim that fails is
a finding about the paper, reported with its residual, a concrete failing state and the
smallest correction found.

The claims are checked for the declared model (``model=``, a
:class:`~bellowpair.model.modelfile.ModelFile`, or the model of ``phys``, a
:class:`~bellowpair.model.params.ModelParams`; default the paper's pair).  A claim that means
nothing for the model is reported as not applicable (``"applicable": false``, ``n/a`` in the
tables), never dropped: the same claim ids for every model (plus ``lemma1.row5`` ... for
``N > 2`` actuators; see docs/verify.md for the rule).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from bellowpair.model import GAIN_PRESETS, Gains
from bellowpair.files import write_atomic
from bellowpair.model.errors import EnvelopeError, ModelError, ParameterError
from . import cocontraction, exact, structural, tuning
from .claims import Claim, not_applicable
from .symbolic import is_paper, resolve

__all__ = ["collect", "run_verify", "write_json", "write_markdown", "format_table"]

#: The paper's printed value of (R - alpha M) alpha k_m for the simulation tuning (Sec. IV-A).
PRINTED_SIM_MARGIN = 80.0


def _paper_tuning_claims(phys, model):
    """Section IV's printed claims about the paper's tunings on the paper's pair."""
    statements = {
        "sec4.sim_tuning": "the paper's simulation tuning satisfies Proposition 2 and Remark 3 "
                           "over the envelope (M varies with x)",
        "sec4.exp_tuning": "the paper's experiment tuning satisfies Proposition 2 and Remark 3 "
                           "over the envelope (M varies with x)",
        "sec4.sim_tuning.value": f"(R - alpha M) alpha k_m = {PRINTED_SIM_MARGIN:g} for the "
                                 "simulation tuning",
    }
    if not is_paper(model):
        reason = (f"Section IV's tunings and numbers are printed for the paper's pair, not "
                  f"for {model.name} (check a tuning of it with tuning.stability)")
        return [not_applicable(cid, "printed", statement, "interval", reason)
                for cid, statement in statements.items()]
    out = []
    for cid, preset in (("sec4.sim_tuning", "simulation"), ("sec4.exp_tuning", "experiment")):
        rep = tuning.check_tuning(GAIN_PRESETS[preset], phys)
        out.append(Claim(cid, "printed", statements[cid], "interval", rep.holds,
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
    out.append(Claim("sec4.sim_tuning.value", "printed", statements["sec4.sim_tuning.value"],
                     "interval", attained,
                     f"computed [{lo:.6g}, {hi:.6g}] over the envelope (M in "
                     f"[{sim.mass_range[0]:.7g}, {sim.mass_range[1]:.7g}] kg, R = "
                     f"{phys.R:g} N*s/m); {verdict}",
                     correction=None if attained else f"(R - alpha M) alpha k_m ~ {lo:.4g}"))
    return out


def _tuning_claims(gains: Gains, phys=None, model=None):
    phys, model = resolve(phys, model)
    n = model.n_actuators
    out = _paper_tuning_claims(phys, model)
    rep = tuning.check_tuning(gains, phys)
    out.append(Claim("tuning.stability", "shipped",
                     f"the tuning under test (k_p={gains.k_p:g}, k_m={gains.k_m:g}, "
                     f"k_i={gains.k_i:g}, alpha={gains.alpha:g}) satisfies every shipped "
                     "stability condition over the envelope", "interval", rep.holds,
                     rep.summary()))
    damping = next(c for c in rep.conditions if "R/M" in c.name or "alpha <" in c.name)
    pressures = (", ".join(f"k_i/A_{j}^2" for j in range(1, n + 1)) if n <= 4
                 else "k_i/A_j^2 (j = 1..N)")
    out.append(Claim("eq13.damping_psd", "shipped",
                     f"the shipped closed loop's dissipation diag(0, k_m(R - alpha M), "
                     f"{pressures}) is PSD for the tuning under test over the envelope",
                     "interval", damping.holds and gains.k_i > 0, damping.describe()))
    M_lo, M_hi = rep.mass_range
    if n == 1:
        where = ("N = 1: varsigma determines P1 (A1 != 0), so Psi is radially unbounded in "
                 "the whole state and the pressure converges to the equilibrium point "
                 "(prop2.equilibrium)")
    else:
        where = (f"the pressures converge to the equilibrium "
                 f"{exact._set_name(n)}, not to a point (prop2.equilibrium)")
    out.append(Claim("prop2.global", "shipped",
                     "Psi is positive definite and radially unbounded in (x - x*, p, varsigma, "
                     "zeta): Psi >= p^2/(2 k_m M_max) + k_p (x - x*)^2/2 + (varsigma^2 + "
                     "zeta^2)/2", "interval", 0 < M_lo <= M_hi < float("inf"),
                     f"M in [{M_lo:.7g}, {M_hi:.7g}] kg over the envelope (rigorous "
                     f"enclosure), so the bound holds; {where}"))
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


def collect(gains: Gains, phys=None, *, model=None):
    """Every claim, in report order, and the tuning report of ``gains``.

    Parameters
    ----------
    gains : Gains
    phys : PhysicalParams or ModelParams, optional
        The parameter values (default: the model's own; :class:`PhysicalParams` for the
        paper's pair).  A ``ModelParams`` brings its model.
    model : ModelFile, optional, keyword only
        The model (default: ``phys``' model, else the paper's pair).

    Raises
    ------
    ModelError
        If a check cannot evaluate the model as written in ``model/``.
    ParameterError
        ``phys`` and ``model`` disagree.
    """
    phys, model = resolve(phys, model)
    claims = []
    for check in exact.ALL_EXACT:
        if check in exact.PHYS_CHECKS:
            claims.extend(_run(check, phys=phys, model=model))
        else:
            claims.extend(_run(check, model=model))
    claims.extend(_run(structural.check_skew_structural, model=model))
    claims.extend(_run(structural.check_theta_minors, gains, phys, model=model))
    claims.extend(_run(structural.check_generated_c, gains, phys, model=model))
    for law in cocontraction.ALL_LAWS:  # beyond the paper: the null space regulated
        claims.extend(_run(cocontraction.check_law, law, phys, model=model))
        claims.extend(_run(cocontraction.check_generated_c_law, law, gains, phys,
                           model=model))
    tuning_claims, rep = _run(_tuning_claims, gains, phys, model)
    claims.extend(tuning_claims)
    return claims, rep


def format_table(claims) -> str:
    """The claims as a text table; ``holds`` is ``yes``, ``NO`` or ``n/a`` (not applicable
    to the model, the reason in the detail)."""
    rows = [("id", "subject", "method", "holds", "detail")]
    for c in claims:
        detail = c.detail if len(c.detail) <= 90 else c.detail[:87] + "..."
        rows.append((c.id, c.subject, c.method, c.verdict, detail))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = []
    for r in rows:
        lines.append("  ".join(r[i].ljust(widths[i]) for i in range(4)) + "  " + r[4])
    return "\n".join(lines)


def _model_record(model) -> dict:
    return {"name": model.name, "file": model.source.name, "file_sha256": model.sha256,
            "n_actuators": model.n_actuators, "actuators": list(model.actuator_names),
            "paper": is_paper(model)}


def write_json(path: Path, claims, rep, elapsed_s: float, model=None) -> None:
    """``verify.json``: every claim (``"applicable": false`` for a claim that means nothing
    for the model), the tuning report, and the model checked."""
    doc = {
        "claims": [c.as_dict() for c in claims],
        "tuning": rep.as_dict(),
        "margin": rep.margin,
        "elapsed_s": round(elapsed_s, 3),
        "model": _model_record(resolve(None, model)[1]),
        "not_applicable": [{"id": c.id, "subject": c.subject} for c in claims
                           if not c.applicable],
    }
    write_atomic(path, json.dumps(doc, indent=2, sort_keys=True) + "\n")


def write_markdown(path: Path, claims, rep, gains: Gains, elapsed_s: float,
                   model=None) -> None:
    from bellowpair import compiled

    model = resolve(None, model)[1]
    printed_fail = [c for c in claims if c.subject == "printed" and c.fails]
    shipped_fail = [c for c in claims if c.subject == "shipped" and c.fails]
    n_printed = sum(c.subject == "printed" and c.applicable for c in claims)
    n_shipped = sum(c.subject == "shipped" and c.applicable for c in claims)
    skipped = [c for c in claims if not c.applicable]
    what = ("the paper's pair" if is_paper(model) else
            f"N = {model.n_actuators} actuator{'s' if model.n_actuators > 1 else ''} "
            f"({', '.join(model.actuator_names)})")
    lines = [
        "# bellowpair verification report",
        "",
        f"Model {model.name} ({model.source.name}, {what}); model source "
        f"{compiled.MODEL_HASH[:12]}, generated C from CasADi "
        f"{compiled.CASADI_VERSION}; gains under test k_p = {gains.k_p:g}, "
        f"k_m = {gains.k_m:g}, k_i = {gains.k_i:g}, alpha = {gains.alpha:g}; "
        f"{elapsed_s:.1f} s.",
        "",
        f"- **shipped**: {n_shipped - len(shipped_fail)} of {n_shipped} claims hold"
        + ("." if not shipped_fail else
           f"; FAILING: {', '.join(c.id for c in shipped_fail)}."),
        f"- **printed** (the paper as printed): {n_printed - len(printed_fail)} of {n_printed} "
        f"hold; {len(printed_fail)} findings below.",
    ]
    if skipped:
        lines.append(f"- **not applicable** to this model ({len(skipped)}, marked n/a; each "
                     f"with its reason): " + ", ".join(f"`{c.id}` ({c.subject})"
                                                      for c in skipped) + ".")
    lines += [
        "",
        "Methods: `exact` = sympy identity from the model's own definitions (for unspecified "
        "V_j(x) unless the claim is about the model's geometry, eq. (3) for the paper's "
        "pair); `structural` = structural zeros of the "
        "CasADi expression graph; `numeric-sampled` = evaluation over sampled states (a check, "
        "never a proof); `interval` = rigorous interval enclosure over the envelope.",
        "",
        "| id | subject | method | holds | detail |",
        "|---|---|---|---|---|",
    ]
    for c in claims:
        verdict = {"yes": "yes", "NO": "**no**", "n/a": "n/a"}[c.verdict]
        lines.append(f"| `{c.id}` | {c.subject} | {c.method} | {verdict}"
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


def run_verify(gains: Gains | None = None, phys=None, out_dir: Path = Path("build"), *,
               model=None) -> tuple:
    """Check every claim and write ``verify.json``, ``verify.md`` and the tuning region plot
    into ``out_dir``.

    ``phys``: a :class:`PhysicalParams` (the paper's pair) or a :class:`ModelParams` (its
    model); ``model``: a ``ModelFile`` (default: ``phys``' model, else the paper's pair);
    with ``phys`` ``None`` the model's own parameter values are used.

    Returns
    -------
    claims : list of Claim
    elapsed_s : float
        How long the checks took [s].
    written : list of Path
        The files written.
    """
    gains = gains if gains is not None else GAIN_PRESETS["simulation"]
    phys, model = resolve(phys, model)
    out_dir = Path(out_dir)
    t0 = time.perf_counter()
    claims, rep = collect(gains, phys, model=model)
    plot = tuning.admissible_region_plot(phys, out_dir / "verify" / "tuning_region.png",
                                         gains_marks={"under test": gains})
    elapsed = time.perf_counter() - t0
    write_json(out_dir / "verify.json", claims, rep, elapsed, model=model)
    write_markdown(out_dir / "verify.md", claims, rep, gains, elapsed, model=model)
    return claims, elapsed, [out_dir / "verify.json", out_dir / "verify.md", Path(plot)]
