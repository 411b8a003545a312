"""verify: every exact check can fail — a deliberately wrong variant gives holds: false —
and `bellowpair verify` writes the report and exits non-zero only for shipped failures."""

import json
import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from bellowpair.model import GAIN_PRESETS, PhysicalParams
from bellowpair.model import controller as ctl
from bellowpair.model import plant, stepper
from bellowpair.verify import exact, structural


def by_key(claims):
    return {(c.id, c.subject): c for c in claims}


# --- wrong variants -------------------------------------------------------------------

def flipped_pressure_dynamics(x, xdot, U, prm, be):
    rates = list(plant.pressure_dynamics(x, xdot, U, prm, be))
    A1 = plant.areas(x, prm, be)[0]
    V1 = plant.volumes(x, prm, be)[0]
    rates[0] = rates[0] + 2 * prm.Gamma0 * A1 * xdot / V1  # sign of A_1 xdot flipped
    return tuple(rates)


def observer_missing_alpha(x, p, P, F_hat, prm, be):
    return ctl.observer_rate(x, p, P, F_hat, prm, be) + prm.alpha * F_hat - F_hat


def dynamics_wrong_damping_sign(x, p, P, U, F, prm, be):
    rows = plant.dynamics(x, p, P, U, F, prm, be)
    return [rows[0], rows[1] + 2 * prm.R * p / plant.mass(x, prm, be), *rows[2:]]


def dynamics_extra_force(x, p, P, U, F, prm, be):
    rows = plant.dynamics(x, p, P, U, F, prm, be)
    return [rows[0], rows[1] + prm.k_p * prm.x0, *rows[2:]]


def s_matrix_broken_skew(x, P, F_hat, x_star, prm, be):
    S = ctl.s_matrix(x, P, F_hat, x_star, prm, be)
    S[2][1] = -S[2][1]
    return S


def s_matrix_missing_square(x, P, F_hat, x_star, prm, be):
    S = ctl.s_matrix(x, P, F_hat, x_star, prm, be)
    A1 = plant.areas(x, prm, be)[0]
    S[2][2] = -prm.k_i / A1
    return S


def theta_wrong_diagonal(x, prm, be):
    T = ctl.theta_printed(x, prm, be)
    T[1][1] = 2 * prm.alpha
    return T


def theta_tv_wrong_factor(x, epsilon, prm, be):
    T = ctl.theta_time_varying(x, epsilon, prm, be)
    extra = epsilon / (2 * plant.mass(x, prm, be))
    T[0][1] = T[1][0] = T[0][1] + extra
    return T


def shipped_law_without_feed_forward(*args):
    return ctl.control_law_matching(*args)


# --- the model as it is: the verdicts the report relies on ------------------------------

@pytest.fixture(scope="module")
def verdicts():
    claims = []
    for check in exact.ALL_EXACT:
        claims.extend(check())
    return by_key(claims)


def test_every_shipped_exact_claim_holds(verdicts):
    shipped = {k: c for k, c in verdicts.items() if k[1] == "shipped"}
    assert len(shipped) >= 8
    assert all(c.holds for c in shipped.values()), [c.id for c in shipped.values() if not c.holds]


@pytest.mark.parametrize("cid, holds", [
    ("eq6.pressure_dynamics", True), ("eq10.zeta_dot", True), ("prop1.observer_error", True),
    ("lemma1.row1", True), ("lemma1.row2", False), ("lemma1.row3", False),
    ("lemma1.row4", False), ("eq17.row2", False), ("eq13.skew", True),
    ("eq13.damping_psd", True), ("prop2.theta_pd", True), ("prop2.lyapunov_derivative", False),
    ("prop2.equilibrium", False), ("prop2.varsigma_zero", False), ("prop2.global", False),
    ("prop2.global.proviso", False), ("remark3.time_varying", True),
    ("remark3.rearranged", True), ("remark3.proviso", False),
    ("remark2.min_jerk_polynomial", False), ("remark2.stepper", False),
    ("remark2.stepper_2dt", True), ("eq12.upsilon", True), ("eq20.refactoring", True),
    ("remark1.alternative", True),
])
def test_printed_verdicts(verdicts, cid, holds):
    assert verdicts[(cid, "printed")].holds is holds


def test_failing_printed_identities_come_with_state_and_correction(verdicts):
    row2 = verdicts[("lemma1.row2", "printed")]
    assert "2 zeta" in row2.detail and row2.correction and "+zeta" in row2.correction
    assert row2.counterexample["residual"] == pytest.approx(2 * (0.02 - 10 * 2e-4 - 0.05))
    lyap = verdicts[("prop2.lyapunov_derivative", "printed")]
    assert "varsigma dF_hat/dt" in lyap.detail and lyap.correction
    assert verdicts[("eq17.row2", "printed")].correction  # the correction itself verified


def test_remark3_proviso_is_eps_not_half_eps(verdicts):
    c = verdicts[("remark3.proviso", "printed")]
    assert c.correction == "(R - alpha M) alpha > eps"


# --- each exact check fed a wrong variant -------------------------------------------

def test_eq6_detects_flipped_sign():
    (c,) = exact.check_eq6(pressure_dynamics=flipped_pressure_dynamics)
    assert not c.holds and c.counterexample


def test_prop1_detects_missing_factor():
    claims = exact.check_prop1(observer_rate=observer_missing_alpha)
    assert claims and not any(c.holds for c in claims)


def test_eq10_detects_wrong_dynamics():
    (c,) = exact.check_eq10(dynamics=dynamics_wrong_damping_sign)
    assert not c.holds


def test_lemma1_detects_missing_feed_forward():
    v = by_key(exact.check_lemma1(shipped_law=shipped_law_without_feed_forward))
    assert not v[("lemma1.row3", "shipped")].holds and not v[("lemma1.row4", "shipped")].holds
    assert v[("lemma1.row1", "shipped")].holds  # a row the variant does not touch


def test_lemma1_printed_rows_hold_for_the_law_from_17():
    v = by_key(exact.check_lemma1(printed_law=ctl.control_law_matching))
    assert v[("lemma1.row3", "printed")].holds and v[("lemma1.row4", "printed")].holds


def test_eq17_row2_detects_wrong_dynamics():
    (c,) = exact.check_eq17_row2(dynamics=dynamics_wrong_damping_sign)
    assert not c.holds and c.correction is None  # the usual correction no longer repairs it


def test_skew_detects_broken_entry():
    (c,) = exact.check_skew(s_matrix=s_matrix_broken_skew)
    assert not c.holds and "(1, 2)" in c.detail


def test_damping_detects_missing_square():
    (c,) = exact.check_damping(s_matrix=s_matrix_missing_square)
    assert not c.holds


def test_theta_pd_detects_wrong_entry():
    v = by_key(exact.check_theta_pd(theta_printed=theta_wrong_diagonal))
    assert not v[("prop2.theta_pd", "printed")].holds
    assert v[("prop2.theta_pd", "shipped")].holds


@pytest.mark.parametrize("kwargs", [
    {"shipped_law": shipped_law_without_feed_forward},
    {"theta_shipped": ctl.theta_printed},
    {"observer_rate": observer_missing_alpha},
])
def test_lyapunov_detects_wrong_variants(kwargs):
    v = by_key(exact.check_lyapunov(**kwargs))
    assert not v[("prop2.lyapunov_derivative", "shipped")].holds


def test_equilibrium_detects_wrong_dynamics():
    v = by_key(exact.check_equilibrium(dynamics=dynamics_extra_force))
    assert not v[("prop2.equilibrium", "shipped")].holds


def test_global_can_hold_for_a_strictly_monotone_varsigma():
    def varsigma_cubic(x, P, F_hat, x_star, prm, be):
        A1, A2 = plant.areas(x, prm, be)
        P1, P2 = P
        return P1 * A1 + P2 * A2 + P1 ** 3 - F_hat + prm.k_p * prm.k_m * (x - x_star)
    v = by_key(exact.check_global(varsigma=varsigma_cubic))
    assert v[("prop2.global", "printed")].holds


def test_remark3_detects_wrong_factor():
    v = by_key(exact.check_remark3(theta_time_varying=theta_tv_wrong_factor))
    assert not v[("remark3.time_varying", "printed")].holds


def test_remark2_detects_wrong_shape():
    v = by_key(exact.check_remark2(shape=stepper.min_jerk_shape_printed))
    assert not v[("remark2.stepper", "shipped")].holds


def test_eq12_detects_wrong_observer():
    (c,) = exact.check_eq12(observer_rate=observer_missing_alpha)
    assert not c.holds


def test_eq20_detects_wrong_theta():
    (c,) = exact.check_eq19_20(theta_printed=theta_wrong_diagonal)
    assert not c.holds and c.counterexample


def test_remark1_detects_wrong_s12():
    def s_matrix_double_s12(x, P, F_hat, x_star, prm, be):
        S = ctl.s_matrix(x, P, F_hat, x_star, prm, be)
        S[0][1], S[1][0] = 2 * S[0][1], 2 * S[1][0]
        return S
    (c,) = exact.check_remark1(s_matrix=s_matrix_double_s12)
    assert not c.holds


# --- CasADi-side checks ---------------------------------------------------------------

def test_structural_skew_holds_and_detects():
    assert structural.check_skew_structural()[0].holds
    assert not structural.check_skew_structural(s_matrix=s_matrix_broken_skew)[0].holds


def test_theta_minors_over_envelope():
    phys = PhysicalParams()
    assert structural.check_theta_minors(GAIN_PRESETS["simulation"], phys)[0].holds
    bad = GAIN_PRESETS["simulation"].replace(alpha=25.0)  # alpha > R/M: negative damping
    assert not structural.check_theta_minors(bad, phys)[0].holds


def test_generated_c_evaluates_the_shipped_law():
    (c,) = structural.check_generated_c(GAIN_PRESETS["simulation"], PhysicalParams(), n=40)
    assert c.holds, c.detail


# --- the command ----------------------------------------------------------------------

EXE = Path(sys.executable).parent / "bellowpair"


@pytest.mark.slow
def test_verify_command_writes_report(verify_report):
    proc, tmp_path = verify_report  # `bellowpair verify --out DIR`, once per session
    assert proc.returncode == 0, proc.stdout + proc.stderr
    doc = json.loads((tmp_path / "verify.json").read_text())
    assert set(doc) >= {"claims", "tuning", "margin"}
    ids = {(c["id"], c["subject"]) for c in doc["claims"]}
    for cid in ("eq6.pressure_dynamics", "prop1.observer_error", "lemma1.row1", "lemma1.row4",
                "eq13.skew", "eq13.damping_psd", "prop2.theta_pd", "prop2.lyapunov_derivative",
                "prop2.equilibrium", "prop2.global", "remark3.time_varying", "remark2.stepper",
                "sec4.sim_tuning", "sec4.exp_tuning"):
        assert any(i == cid for i, _ in ids), cid
    for c in doc["claims"]:
        assert c["subject"] in ("printed", "shipped")
        assert c["method"] in ("exact", "structural", "numeric-sampled", "interval")
        assert isinstance(c["holds"], bool) and c["statement"] and c["detail"]
    assert all(c["holds"] for c in doc["claims"] if c["subject"] == "shipped")
    md = (tmp_path / "verify.md").read_text()
    assert "## Findings" in md and "Smallest correction found" in md
    assert (tmp_path / "verify" / "tuning_region.png").read_bytes()[:4] == b"\x89PNG"
    assert "claims in" in proc.stdout and "lemma1.row2" in proc.stdout


@pytest.mark.slow
def test_verify_command_fails_for_unstable_tuning(tmp_path):
    proc = subprocess.run([str(EXE), "verify", "--out", str(tmp_path), "--alpha", "25"],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 1
    assert "tuning.stability" in proc.stderr


# --- float constants in the model ---------------------------------------------------------

_VOLUMES = plant.volumes


@pytest.fixture
def volume_term(monkeypatch):
    """``use(term)``: eq. (3)'s volumes plus ``term(s, be)`` of each actuator's contraction
    ``s`` for the rest of the test, as a user's edit of model/plant.py in Python would make
    it (through the real derivations; a float there is a float, unlike in a model file)."""
    from bellowpair.verify.mass import mass_enclosure

    def use(term):
        mass_enclosure.cache_clear()

        def edited(x, prm, be):
            V1, V2 = _VOLUMES(x, prm, be)
            if be.generic_volumes(x) is not None:
                return V1, V2  # the generic V_j(x) of the exact claims: no geometry to edit
            return V1 + term(prm.x_M - x - prm.x0, be), V2 + term(x + prm.x0, be)
        monkeypatch.setattr(plant, "volumes", edited)

    yield use
    mass_enclosure.cache_clear()


def test_a_float_constant_in_the_volume_generates_as_the_exact_number_would(tmp_path,
                                                                           volume_term):
    from bellowpair.codegen import generate as gen
    from bellowpair.verify.mass import mass_enclosure
    from bellowpair.verify.tuning import check_tuning

    gains, phys = GAIN_PRESETS["simulation"], PhysicalParams()
    plain = mass_enclosure(phys)
    records = {}
    for label, term in (("float", lambda s, be: 1.5e-4 * s),
                        ("rational", lambda s, be: be.rational(3, 20000) * s)):
        volume_term(term)
        report = check_tuning(gains, phys)
        records[label] = report.manifest_record()
        gen.generate(tmp_path / label, tuning=records[label])
        if label == "float":
            # V1 + V2 gains 1.5e-4 (x_M - x - x0 + x + x0) = 1.5e-4 x_M: M shifts by rho times it.
            shift = phys.rho * 1.5e-4 * phys.x_M
            assert report.mass.lo == pytest.approx(plain.lo + shift, rel=1e-12)
            assert report.mass.hi == pytest.approx(plain.hi + shift, rel=1e-12)
    assert records["float"] == records["rational"]
    c_file = "bellowpair_gen.c"
    float_c = (tmp_path / "float" / c_file).read_bytes()
    assert float_c == (tmp_path / "rational" / c_file).read_bytes()
    committed = Path(gen.__file__).resolve().parents[1] / "generated" / c_file
    assert float_c != committed.read_bytes()


@pytest.mark.slow
def test_a_float_constant_in_the_volume_verifies_as_the_exact_number_would(volume_term):
    from bellowpair.verify.report import collect

    gains, phys = GAIN_PRESETS["simulation"], PhysicalParams()
    verdicts = {}
    for label, term in (("float", lambda s, be: 1.5e-4 * s),
                        ("rational", lambda s, be: be.rational(3, 20000) * s)):
        volume_term(term)
        claims, _rep = collect(gains, phys)
        verdicts[label] = {(c.id, c.subject): c.holds for c in claims}
    assert verdicts["float"] == verdicts["rational"]
    failing = {k for k, holds in verdicts["float"].items() if k[1] == "shipped" and not holds}
    # The compiled C is the committed (unmodified) model: the shipped claims that must see
    # the difference (each law's generated C) do, so the checks really ran on the edited
    # model.
    assert failing == {("shipped.generated_c", "shipped"),
                       ("cocontraction.generated_c", "shipped"),
                       ("floor.generated_c", "shipped")}
    assert verdicts["float"][("prop2.global.proviso", "printed")] is False


def test_the_proviso_detail_is_computed_for_the_parameters_at_hand():
    paper = by_key(exact.check_global())[("prop2.global.proviso", "printed")]
    assert not paper.holds and paper.method == "exact"
    assert "mid-stroke x = x_M/2 - x0 = 0 m" in paper.detail
    assert "the start position x = 0" in paper.detail
    moved = by_key(exact.check_global(phys=PhysicalParams(x0=0.003)))
    c = moved[("prop2.global.proviso", "printed")]
    assert "x = x_M/2 - x0 = 0.00075 m" in c.detail and "x0 = 0.003 m" in c.detail
    assert "start position" not in c.detail and "L0/8" not in c.detail


def test_the_proviso_finds_the_zero_of_an_asymmetric_pair(monkeypatch):
    """With actuator 2 stiffened (V2 + 2e-5 (x + x0)), A1 + A2 = 0 moves off mid-stroke; the
    check finds it by a sign change (and it is a zero of this model's A1 + A2)."""
    import sympy

    from bellowpair.model.backend import sympy_backend

    volumes = plant.volumes

    def asymmetric(x, prm, be):
        V1, V2 = volumes(x, prm, be)
        return V1, V2 + 2e-5 * (x + prm.x0)

    monkeypatch.setattr(plant, "volumes", asymmetric)
    phys = PhysicalParams()
    c = by_key(exact.check_global(phys=phys))[("prop2.global.proviso", "printed")]
    assert not c.holds and c.method == "numeric-sampled" and "bisection" in c.detail
    z = float(c.detail.split("at x = ")[1].split(" m")[0])
    assert 0 < z < phys.x_M - phys.x0
    x = sympy.Symbol("x", real=True)
    prm = SimpleNamespace(**{f: getattr(phys, f) for f in vars(phys)})
    A1, A2 = plant.areas(x, prm, sympy_backend())
    total = sympy.lambdify(x, A1 + A2)
    assert total(z * (1 - 1e-4)) * total(z * (1 + 1e-4)) < 0


# --- failures: one line, exit 2, never a traceback ---------------------------------------

_BROKEN_MODEL = """
import math
import bellowpair.model.plant as plant
# A volume written with math.sqrt: a float function, not the backend's, so the symbolic
# derivations cannot evaluate it.
_volumes = plant.volumes
plant.volumes = lambda x, prm, be: tuple(math.sqrt(v) for v in _volumes(x, prm, be))
"""


def run_cli(*args, env=None):
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=300,
                          env=env)


def assert_one_line_exit_2(proc, prefix):
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [line for line in proc.stderr.splitlines() if "StaleExtensionWarning" not in line
             and not line.startswith("  from ")]
    assert len(lines) == 1 and lines[0].startswith(prefix), proc.stderr


@pytest.fixture
def broken_model_env(tmp_path):
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(_BROKEN_MODEL)
    return {**os.environ, "PYTHONPATH": str(site)}


@pytest.mark.parametrize("command", ["generate", "tuning", "simulate"])
def test_a_broken_model_is_one_line_exit_2(command, broken_model_env, tmp_path):
    out = tmp_path / "out"
    args = [command, "--out", str(out)] + (["--forces", "F1", "--duration", "0.1"]
                                           if command == "simulate" else [])
    proc = run_cli(*args, env=broken_model_env)
    assert_one_line_exit_2(proc, f"bellowpair {command}: the mass M(x) of eq. (5)")
    assert "TypeError" in proc.stderr
    assert not out.exists()


@pytest.mark.slow
def test_a_broken_model_in_verify_is_one_line_exit_2(broken_model_env, tmp_path):
    proc = run_cli("verify", "--out", str(tmp_path / "v"), env=broken_model_env)
    assert_one_line_exit_2(proc, "bellowpair verify: verify: exact.check_")
    assert "cannot evaluate the model: TypeError: Cannot convert expression to float" in \
        proc.stderr


@pytest.mark.parametrize("command", ["generate", "verify", "tuning", "simulate"])
def test_an_unwritable_out_is_one_line_exit_2(command, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    proc = run_cli(command, "--out", str(blocker / "sub"))
    assert_one_line_exit_2(proc, f"bellowpair {command}: --out = '{blocker / 'sub'}' is not "
                                 f"allowed: expected a folder that can be created ({blocker} "
                                 f"is not a folder)")


def test_a_non_finite_epsilon_is_one_line_exit_2(tmp_path):
    proc = run_cli("tuning", "--epsilon", "nan", "--out", str(tmp_path))
    assert_one_line_exit_2(proc, "bellowpair tuning: epsilon = nan is not allowed")
