"""verify for a declared model (N actuators on one axis): the whole collection for the example
models — every shipped claim holds, no claim of the pair is missing (each checked or marked
not applicable, with its reason), the not-applicable ones are the expected ones — and wrong
variants of the N = 1 / N = 3 models' controllers make the relevant claims fail."""

import json

import pytest

from bellowpair.model import GAIN_PRESETS, ParameterError, PhysicalParams
from bellowpair.model import controller as ctl
from bellowpair.model import plant
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.model.params import ModelParams
from bellowpair.verify import exact, structural
from bellowpair.verify.claims import Claim, not_applicable
from bellowpair.verify.mass import mass_enclosure
from bellowpair.verify.report import collect, format_table, run_verify
from bellowpair.verify.symbolic import DEFAULT_STATE, default_state, is_paper, resolve
from bellowpair.verify.tuning import check_tuning

import verify_helpers

EXAMPLES = PAPER_MODEL.parent / "examples"
SINGLE = load_model(EXAMPLES / "single_piston.toml")      # N = 1, with a spring
CYLINDERS = load_model(EXAMPLES / "cylinders.toml")       # N = 2, linear volumes
THREE = load_model(EXAMPLES / "three_on_one_axis.toml")   # N = 3, two on one side
SIM = GAIN_PRESETS["simulation"]

#: The pair's claims, (id, subject), in report order: what every model reports.
PAIR_CLAIMS = [
    ("eq6.pressure_dynamics", "printed"), ("eq10.zeta_dot", "printed"),
    ("prop1.observer_error", "printed"), ("prop1.observer_error", "shipped"),
    ("eq12.upsilon", "printed"),
    ("lemma1.row1", "printed"), ("lemma1.row2", "printed"), ("lemma1.row3", "printed"),
    ("lemma1.row4", "printed"), ("lemma1.row1", "shipped"), ("lemma1.row2", "shipped"),
    ("lemma1.row3", "shipped"), ("lemma1.row4", "shipped"), ("eq17.row2", "printed"),
    ("remark1.alternative", "printed"), ("eq13.skew", "printed"),
    ("eq13.damping_psd", "printed"), ("prop2.theta_pd", "printed"),
    ("prop2.theta_pd", "shipped"), ("eq20.refactoring", "printed"),
    ("prop2.lyapunov_derivative", "printed"), ("prop2.lyapunov_derivative.eq17_law", "printed"),
    ("prop2.lyapunov_derivative", "shipped"), ("prop2.equilibrium", "printed"),
    ("prop2.varsigma_zero", "printed"), ("prop2.equilibrium", "shipped"),
    ("prop2.global", "printed"), ("prop2.global.proviso", "printed"),
    ("remark3.time_varying", "printed"), ("remark3.rearranged", "printed"),
    ("remark3.proviso", "printed"), ("remark2.min_jerk_polynomial", "printed"),
    ("remark2.stepper", "printed"), ("remark2.stepper_2dt", "printed"),
    ("remark2.stepper", "shipped"), ("eq13.skew", "shipped"),
    ("prop2.theta_pd.sampled", "shipped"), ("shipped.generated_c", "shipped"),
    ("sec4.sim_tuning", "printed"), ("sec4.exp_tuning", "printed"),
    ("sec4.sim_tuning.value", "printed"), ("tuning.stability", "shipped"),
    ("eq13.damping_psd", "shipped"), ("prop2.global", "shipped"),
]
#: The co-contraction laws' claims (beyond the paper), for a model with a null space.
_CC_IDS = ("matching", "structure", "theta_pd", "lyapunov_derivative", "null_rate",
           "coordinates", "equilibrium", "global")
CC_CLAIMS = [(f"cocontraction.{i}", "shipped") for i in _CC_IDS] + [
    ("cocontraction.generated_c", "shipped")] + [
    (f"floor.{i}", "shipped") for i in _CC_IDS + ("below_min",)] + [
    ("floor.generated_c", "shipped")]
#: ... and for one actuator: not applicable, beside the check that the law is the shipped one.
CC_SINGLE_NA = {k for k in CC_CLAIMS if not k[0].endswith("generated_c")}
CC_SINGLE_EXTRA = {("cocontraction.reduces_to_shipped", "shipped"),
                   ("floor.reduces_to_shipped", "shipped")}
#: Not applicable to any model but the paper's: Section IV's numbers.  (The compiled C is
#: checked for every model: its own extension, built on demand.)
PAPER_ONLY = {("sec4.sim_tuning", "printed"), ("sec4.exp_tuning", "printed"),
              ("sec4.sim_tuning.value", "printed")}
#: model -> (not applicable, claims beyond the pair's).
EXPECTED = {
    "single_piston": (PAPER_ONLY | CC_SINGLE_NA | {
        ("lemma1.row4", "printed"), ("lemma1.row4", "shipped"),
        ("prop2.global.proviso", "printed")}, set(CC_CLAIMS) | CC_SINGLE_EXTRA),
    "cylinder_pair": (PAPER_ONLY, set(CC_CLAIMS)),
    "three_pistons": (PAPER_ONLY, {("lemma1.row5", "printed"), ("lemma1.row5", "shipped")}
                      | set(CC_CLAIMS)),
}


def by_key(claims):
    return {(c.id, c.subject): c for c in claims}


# --- the whole collection for each model ------------------------------------------------
# One test per model (each collection is computed once, whichever xdist worker runs it); the
# helpers below are its parts.

@pytest.mark.slow
@pytest.mark.parametrize("model", [SINGLE, CYLINDERS,
                                   pytest.param(THREE, marks=verify_helpers.mark)],
                         ids=["N=1 single_piston", "N=2 cylinders", "N=3 three_on_one_axis"])
def test_the_whole_collection(model):
    claims, rep = verify_helpers.collected(SIM, model)
    assert rep.holds
    every_shipped_claim_holds(model, claims)
    no_claim_is_missing_and_the_not_applicable_ones_are_expected(model, claims)
    the_n_a_reasons_name_the_cause(model, claims)
    printed_verdicts(model, claims)
    counterexamples_are_in_the_model_s_axis(model, claims)


def every_shipped_claim_holds(model, claims):
    failing = [(c.id, c.detail) for c in claims if c.subject == "shipped" and not c.holds]
    assert not failing
    # ... and the shipped claims that are applicable are checked, not waved through.
    checked = {(c.id, c.subject) for c in claims if c.subject == "shipped" and c.applicable}
    skipped, extra = EXPECTED[model.name]
    assert checked == {k for k in set(PAIR_CLAIMS) | extra if k[1] == "shipped"} - skipped
    assert len(checked) >= 13


def no_claim_is_missing_and_the_not_applicable_ones_are_expected(model, claims):
    keys = [(c.id, c.subject) for c in claims]
    assert len(keys) == len(set(keys)), "a claim reported twice"
    skipped, extra = EXPECTED[model.name]
    assert set(keys) == set(PAIR_CLAIMS) | extra
    assert [k for k in keys if k in set(PAIR_CLAIMS)] == PAIR_CLAIMS  # the pair's order
    assert {(c.id, c.subject) for c in claims if not c.applicable} == skipped
    for c in claims:
        if not c.applicable:
            assert c.holds and c.detail.startswith("not applicable: ") and len(c.detail) > 40
            assert c.as_dict()["applicable"] is False
        else:
            assert c.as_dict()["applicable"] is True


def the_n_a_reasons_name_the_cause(model, claims):
    v = by_key(claims)
    assert v[("shipped.generated_c", "shipped")].applicable
    assert "paper's pair" in v[("sec4.sim_tuning.value", "printed")].detail
    if model.n_actuators == 1:
        assert "N = 1" in v[("lemma1.row4", "shipped")].detail
        assert "N = 1" in v[("prop2.global.proviso", "printed")].detail


def printed_verdicts(model, claims):
    """The paper's findings carry over to every model (they are about the law, not the
    geometry); what depends on N does: for one actuator the equilibrium is a point and
    varsigma grows with P1, so those printed claims hold."""
    v = by_key(claims)
    n = model.n_actuators
    for cid in ("lemma1.row2", "lemma1.row3", "eq17.row2", "prop2.lyapunov_derivative",
                "prop2.varsigma_zero", "remark3.proviso", "remark2.stepper"):
        assert not v[(cid, "printed")].holds, cid
    for cid in ("eq6.pressure_dynamics", "eq10.zeta_dot", "prop1.observer_error",
                "eq12.upsilon", "lemma1.row1", "eq13.skew", "eq13.damping_psd",
                "prop2.theta_pd", "eq20.refactoring", "remark1.alternative",
                "remark3.time_varying"):
        assert v[(cid, "printed")].holds, cid
    for j in range(3, n + 3):  # every pressure row: the (16) term p/M instead of p/M_d
        row = v[(f"lemma1.row{j}", "printed")]
        assert not row.holds and f"A_{j - 2} M)" in row.detail and row.correction
    equilibrium = v[("prop2.equilibrium", "printed")]
    globally = v[("prop2.global", "printed")]
    if n == 1:
        assert equilibrium.holds and "the one point" in equilibrium.detail
        assert globally.holds and globally.method == "exact"
        assert "dPhi/dx" in v[("prop2.varsigma_zero", "printed")].correction
    else:
        assert not equilibrium.holds
        assert ("one-dimensional set" if n == 2 else f"{n - 1}-dimensional set") in \
            equilibrium.detail
        assert not globally.holds
        proviso = v[("prop2.global.proviso", "printed")]
        # Both examples' areas sum to zero for every x (12^2 + 16^2 = 20^2 for the three).
        assert not proviso.holds and "identically" in proviso.detail
        assert proviso.method == "exact"


def counterexamples_are_in_the_model_s_axis(model, claims):
    for c in claims:
        if c.counterexample:
            state = c.counterexample["state"]
            assert model.x_min < state["x"] < model.x_max
            assert set(state) >= {f"P{j}" for j in range(1, model.n_actuators + 1)}
            assert f"P{model.n_actuators + 1}" not in state


# --- wrong variants: the checks are real for N = 1 and N = 3 ------------------------------

_S_MATRIX = ctl.s_matrix
_VARSIGMA = ctl.varsigma


def s_matrix_pair_shares(x, P, F_hat, x_star, prm, be):
    """The pair's 1/2 kept for N actuators: the force-error shares sum to N/2, not 1."""
    S = _S_MATRIX(x, P, F_hat, x_star, prm, be)
    n = len(P)
    for j in range(n):
        S[1][2 + j] = S[1][2 + j] * n / 2
        S[2 + j][1] = S[2 + j][1] * n / 2
    return S


def varsigma_without_spring(x, P, F_hat, x_star, prm, be):
    """Eq. (14) as printed, the model's spring force -dPhi/dx left out."""
    A = plant.areas(x, prm, be)
    return sum(Pj * Aj for Pj, Aj in zip(P, A)) - F_hat + prm.k_p * prm.k_m * (x - x_star)


def observer_two_actuators(x, p, P, F_hat, prm, be):
    """Eq. (9) with only the first two pressure terms (the pair's formula kept for N = 3)."""
    H = plant.hamiltonian(x, p, P, prm, be)
    A, V = plant.areas(x, prm, be), plant.volumes(x, prm, be)
    total = -be.diff(H, x) - prm.R * be.diff(H, p)
    for j in range(2):
        total = total + prm.Gamma0 * A[j] / V[j] * be.diff(H, P[j])
    return prm.alpha * (total - F_hat + prm.alpha * p)


def s_matrix_unsquared_last(x, P, F_hat, x_star, prm, be):
    S = _S_MATRIX(x, P, F_hat, x_star, prm, be)
    A = plant.areas(x, prm, be)
    S[-1][-1] = -prm.k_i / A[-1]
    return S


def test_unequal_shares_break_lemma1_and_the_lyapunov_identity_for_three(monkeypatch):
    assert exact.check_skew(s_matrix=s_matrix_pair_shares, model=THREE)[0].holds  # still skew
    monkeypatch.setattr(ctl, "s_matrix", s_matrix_pair_shares)
    lemma = by_key(exact.check_lemma1(model=THREE))
    assert not lemma[("lemma1.row2", "shipped")].holds  # the momentum row
    assert lemma[("lemma1.row5", "shipped")].holds  # the law still solves the pressure rows
    lyap = by_key(exact.check_lyapunov(model=THREE))
    assert not lyap[("prop2.lyapunov_derivative", "shipped")].holds
    assert lyap[("prop2.lyapunov_derivative", "shipped")].counterexample["state"]["P3"] == 1100


def test_the_equal_shares_hold_for_three():
    lemma = by_key(exact.check_lemma1(model=THREE))
    assert all(lemma[(f"lemma1.row{i}", "shipped")].holds for i in range(1, 6))


def test_a_varsigma_without_the_spring_fails_for_one(monkeypatch):
    monkeypatch.setattr(ctl, "varsigma", varsigma_without_spring)
    lemma = by_key(exact.check_lemma1(model=SINGLE))
    assert not lemma[("lemma1.row2", "shipped")].holds
    lyap = by_key(exact.check_lyapunov(model=SINGLE))
    assert not lyap[("prop2.lyapunov_derivative", "shipped")].holds
    eq = by_key(exact.check_equilibrium(model=SINGLE))
    assert not eq[("prop2.equilibrium", "shipped")].holds


def test_the_spring_matters_only_where_there_is_one(monkeypatch):
    """The same variant is the shipped varsigma for a model without a [potential]."""
    monkeypatch.setattr(ctl, "varsigma", varsigma_without_spring)
    lemma = by_key(exact.check_lemma1(model=CYLINDERS))
    assert lemma[("lemma1.row2", "shipped")].holds


def test_an_observer_that_forgets_an_actuator_fails_for_three():
    claims = exact.check_prop1(observer_rate=observer_two_actuators, model=THREE)
    assert claims and not any(c.holds for c in claims)
    assert all(c.holds for c in exact.check_prop1(model=THREE))
    # For the pair the same formula is the observer.
    assert all(c.holds for c in exact.check_prop1(observer_rate=observer_two_actuators))


def test_the_third_actuator_s_damping_is_checked():
    (c,) = exact.check_damping(s_matrix=s_matrix_unsquared_last, model=THREE)
    assert not c.holds


def test_the_third_pressure_row_of_eq6_is_checked():
    def flipped_third(x, xdot, U, prm, be):
        rates = list(plant.pressure_dynamics(x, xdot, U, prm, be))
        A3, V3 = plant.areas(x, prm, be)[2], plant.volumes(x, prm, be)[2]
        rates[2] = rates[2] + 2 * prm.Gamma0 * A3 * xdot / V3  # sign of A_3 xdot flipped
        return tuple(rates)
    (c,) = exact.check_eq6(pressure_dynamics=flipped_third, model=THREE)
    assert not c.holds and c.counterexample


def test_structural_skew_for_three_and_one():
    for model, size in ((THREE, 5), (SINGLE, 3)):
        (c,) = structural.check_skew_structural(model=model)
        assert c.holds and f"all {size * (size - 1)} off-diagonal" in c.detail

    def broken(x, P, F_hat, x_star, prm, be):
        S = _S_MATRIX(x, P, F_hat, x_star, prm, be)
        S[4][1] = -S[4][1]
        return S
    assert not structural.check_skew_structural(s_matrix=broken, model=THREE)[0].holds


# --- parameters, envelope, tuning -----------------------------------------------------------

def test_mass_and_tuning_over_the_model_s_axis():
    """single_piston: M = m + rho (S (L + x) + V0) on [0, 0.01] m, exactly linear."""
    phys = ModelParams(SINGLE)
    enc = mass_enclosure(phys)
    assert (enc.x_lo, enc.x_hi) == (0.0, 0.01)
    lo = 0.25 + 1000 * (2e-4 * 0.020 + 1e-7)
    hi = 0.25 + 1000 * (2e-4 * 0.030 + 1e-7)
    assert enc.lo == pytest.approx(lo, rel=1e-12) and enc.hi == pytest.approx(hi, rel=1e-12)
    rep = check_tuning(SIM, phys)
    assert rep.mass_range == (enc.lo, enc.hi) and rep.holds
    assert check_tuning(SIM, model=SINGLE).as_dict() == rep.as_dict()
    heavy = check_tuning(SIM, phys.replace(m=0.6))  # alpha = 10 > R/M = 8.2
    assert not heavy.holds
    # three_pistons: the two +x bores' areas sum to the -x one's, so M is constant.
    enc3 = mass_enclosure(ModelParams(THREE))
    assert enc3.lo == pytest.approx(enc3.hi, rel=1e-12)


def test_theta_minors_for_a_model():
    (c,) = structural.check_theta_minors(SIM, ModelParams(SINGLE), model=SINGLE)
    assert c.holds
    (c,) = structural.check_theta_minors(SIM.replace(alpha=25.0), ModelParams(SINGLE))
    assert not c.holds


def test_resolve_the_model():
    assert is_paper(None) and is_paper(load_model(PAPER_MODEL)) and not is_paper(SINGLE)
    phys, model = resolve()
    assert isinstance(phys, PhysicalParams) and is_paper(model)
    phys, model = resolve(None, THREE)
    assert isinstance(phys, ModelParams) and model is THREE
    assert resolve(ModelParams(SINGLE))[1] is SINGLE
    with pytest.raises(ParameterError, match="ModelParams of single_piston"):
        resolve(PhysicalParams(), SINGLE)
    with pytest.raises(ParameterError, match="the model of the parameters"):
        resolve(ModelParams(SINGLE), THREE)
    with pytest.raises(ParameterError, match="PhysicalParams or ModelParams"):
        check_tuning(SIM, {"R": 5.0})


def test_default_state():
    assert default_state() == DEFAULT_STATE == default_state(load_model(PAPER_MODEL))
    x, p, *P, F_hat, x_star, F = default_state(THREE)
    assert len(P) == 3 and THREE.x_min < x < x_star < THREE.x_max
    assert (p, F_hat, F) == (DEFAULT_STATE[1], DEFAULT_STATE[4], DEFAULT_STATE[6])


def test_a_not_applicable_claim_cannot_fail():
    c = not_applicable("x.y", "printed", "a claim", "exact", "N = 1: no such thing")
    assert c.holds and not c.applicable and c.verdict == "n/a" and not c.fails
    assert c.as_dict()["applicable"] is False
    with pytest.raises(ValueError, match="cannot fail"):
        Claim("x.y", "printed", "a claim", "exact", False, "d", applicable=False)


@pytest.mark.slow
def test_run_verify_for_one_actuator(tmp_path):
    claims, _elapsed, written = run_verify(SIM, out_dir=tmp_path, model=SINGLE)
    doc = json.loads((tmp_path / "verify.json").read_text())
    assert doc["model"]["name"] == "single_piston" and doc["model"]["n_actuators"] == 1
    assert doc["model"]["paper"] is False
    skipped, _extra = EXPECTED["single_piston"]
    assert {(c["id"], c["subject"]) for c in doc["claims"] if c["applicable"] is False} == \
        skipped
    assert {(c["id"], c["subject"]) for c in doc["not_applicable"]} == skipped
    md = (tmp_path / "verify.md").read_text()
    assert "Model single_piston" in md and "**not applicable**" in md
    assert "| `prop2.global.proviso` | printed | exact | n/a | not applicable: N = 1" in md
    table = format_table(claims)
    row = next(line for line in table.splitlines() if line.startswith("prop2.global.proviso"))
    assert " n/a " in row
    assert (tmp_path / "verify" / "tuning_region.png").read_bytes()[:4] == b"\x89PNG"
