"""The co-contraction laws' claims (``cocontraction.*``, ``floor.*``): they hold for the paper's
pair without the proviso that its own global claim needs, and they are real -- a wrong law, a
wrong dissipation, a smooth "minimum" that is not one and a geometry whose coordinates are
singular each make the claims they break fail."""

import textwrap

import pytest
import sympy as sp

from bellowpair.model import GAIN_PRESETS
from bellowpair.model import controller as ctl
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.verify import cocontraction as cv
from bellowpair.verify import exact

SIM = GAIN_PRESETS["simulation"]
CYLINDERS = load_model(PAPER_MODEL.parent / "examples" / "cylinders.toml")


def by_id(claims):
    return {c.id: c for c in claims}


@pytest.fixture(scope="module")
def pair_claims():
    return {law: by_id(cv.check_law(law)) for law in cv.LAWS}


@pytest.mark.slow
@pytest.mark.parametrize("law", sorted(cv.LAWS))
def test_every_claim_holds_for_the_paper_s_pair(pair_claims, law):
    claims = pair_claims[law]
    expected = {f"{law}.{i}" for i in ("matching", "structure", "theta_pd",
                                       "lyapunov_derivative", "null_rate", "coordinates",
                                       "equilibrium", "global")}
    if law == "floor":
        expected.add("floor.below_min")
    assert set(claims) == expected
    failing = {cid: c.detail for cid, c in claims.items() if not c.holds}
    assert not failing
    assert all(c.applicable and c.subject == "shipped" for c in claims.values())
    for cid in ("matching", "structure", "theta_pd", "lyapunov_derivative", "null_rate"):
        assert claims[f"{law}.{cid}"].method == "exact"


@pytest.mark.slow
def test_the_global_claim_holds_where_the_paper_s_needs_its_proviso(pair_claims):
    """The paper's pair: prop2.global fails (the null direction) and its proviso A1 != -A2
    fails at mid-stroke; the co-contraction laws' global claims hold on the same geometry."""
    printed = {c.id: c for c in exact.check_global()}
    assert not printed["prop2.global"].holds
    assert not printed["prop2.global.proviso"].holds
    for law in cv.LAWS:
        assert pair_claims[law][f"{law}.global"].holds
        assert pair_claims[law][f"{law}.equilibrium"].holds


def test_the_shipped_law_is_not_a_co_contraction_law():
    """The paper's law checked against the co-contraction claims: the null-space coordinate
    does not decay and the Lyapunov identity with |eta|^2 fails."""
    def shipped(x, p, P, F_hat, x_star, cc, prm, be):
        return ctl.control_law(x, p, P, F_hat, x_star, prm, be)

    claims = by_id(cv.check_law("cocontraction", control_law=shipped))
    for cid in ("matching", "lyapunov_derivative", "null_rate"):
        assert not claims[f"cocontraction.{cid}"].holds, cid
    assert claims["cocontraction.lyapunov_derivative"].counterexample
    assert claims["cocontraction.structure"].holds  # the matrix itself is not the law's


@pytest.mark.slow
def test_a_wrong_dissipation_on_the_null_space_fails_the_lyapunov_identity():
    def theta_doubled(x, cc, prm, be):
        T = ctl.theta_cocontraction(x, cc, prm, be)
        T[-1][-1] = 2 * T[-1][-1]
        return T

    claims = by_id(cv.check_law("cocontraction", theta=theta_doubled, model=CYLINDERS))
    assert not claims["cocontraction.lyapunov_derivative"].holds
    assert not claims["cocontraction.theta_pd"].holds
    assert claims["cocontraction.null_rate"].holds


@pytest.mark.slow
def test_equal_shares_on_unequal_areas_fail_the_matching():
    """The paper's equal shares S_2j = (1 + k_m d_x varsigma)/(N A_j) in the co-contraction
    matrix: for the paper's bellows A1 != -A2 off mid-stroke, so the shares do not leave the
    null-space coordinate alone and the momentum row no longer matches."""
    def equal_shares(x, P, F_hat, x_star, cc, prm, be):
        S = ctl.s_matrix_cocontraction(x, P, F_hat, x_star, cc, prm, be)
        paper = ctl.s_matrix(x, P, F_hat, x_star, prm, be)
        for j in range(len(P)):
            S[1][2 + j], S[2 + j][1] = paper[1][2 + j], paper[2 + j][1]
        return S

    claims = by_id(cv.check_law("cocontraction", s_matrix=equal_shares))
    assert claims["cocontraction.structure"].holds  # skew, same dissipation
    # The law is derived from the model's matrix: the variant's matrix is not what it solves.
    s = cv.symbols()
    cc = cv._cc("cocontraction")
    S = equal_shares(s.x, s.P, s.F_hat, s.x_star, cc, s.prm, s.be)
    J = ctl.coordinate_jacobian(s.x, s.P, s.F_hat, s.x_star, cc, s.prm, s.be)
    leaks = sum(J[1][j] * S[1][2 + j] for j in range(2))  # the shares seen by eta
    assert not cv.is_zero(leaks)


@pytest.mark.slow
def test_a_smooth_minimum_above_the_minimum_fails_below_min():
    """With the 1/N inside the log the function is the pressures' value when they are equal
    but lies *above* the minimum when they are not: no floor."""
    def mean_inside(values, width):
        return -width * sp.log(sum(sp.exp(-v / width) for v in values) / len(values))

    claims = by_id(cv.check_law("floor", softmin=mean_inside, model=CYLINDERS))
    assert not claims["floor.below_min"].holds
    assert by_id(cv.check_law("floor", model=CYLINDERS))["floor.below_min"].holds


@pytest.fixture(scope="module")
def same_side(tmp_path_factory):
    """Two equal pistons pushing the same way: A1 = A2, no antagonist."""
    path = tmp_path_factory.mktemp("models") / "same_side.toml"
    path.write_text(textwrap.dedent("""\
        [model]
        name = "same_side"
        [parameters]
        Gamma0 = 2e9
        rho = 1000.0
        R = 5.0
        m = 0.25
        L = 0.030
        V0 = 2e-7
        stroke = 0.010
        [definitions]
        S = "pi*0.012**2/4"
        [axis]
        x_min = "-stroke/2"
        x_max = "stroke/2"
        [[actuator]]
        name = "AAA"
        volume = "S*(L/2 + x) + V0"
        [[actuator]]
        name = "BBB"
        volume = "S*(L/2 + x) + V0"
        """))
    return load_model(path)


@pytest.mark.slow
def test_singular_coordinates_are_found(same_side):
    """mean(P) and A1 P1 + A2 P2 are the same direction when A1 = A2: det J = 0 for every x,
    so the equilibrium is not a point and Psi_c is not radially unbounded."""
    claims = by_id(cv.check_law("cocontraction", model=same_side))
    for cid in ("coordinates", "equilibrium", "global"):
        assert not claims[f"cocontraction.{cid}"].holds, cid
    assert "vanishes" in claims["cocontraction.coordinates"].detail
    # The identities do not depend on the geometry: they still hold.
    assert claims["cocontraction.lyapunov_derivative"].holds
    floor = by_id(cv.check_law("floor", model=same_side))
    assert not floor["floor.coordinates"].holds


def test_generated_c_of_both_laws_matches_the_model():
    for law in cv.LAWS:
        (c,) = cv.check_generated_c_law(law, SIM, n=20)
        assert c.holds, c.detail
        assert c.id == f"{law}.generated_c"


def test_generated_c_of_both_laws_matches_the_model_of_a_compliant_fluid():
    """An identified rig's fluid (Gamma0 ~ 1.5e6 Pa): the flows pass through zero where the
    law's terms cancel, and the check is normwise (a pointwise relative error there was
    3e-8 of a tiny flow; the C is right to 6e-12 of each output's range)."""
    from bellowpair.model import PhysicalParams

    soft = PhysicalParams().replace(Gamma0=1.49e6, V0=1.59e-5, R=6.97, m=0.2757)
    for law in cv.LAWS:
        (c,) = cv.check_generated_c_law(law, SIM, soft, n=30)
        assert c.holds, c.detail
        assert "normwise" in c.detail
        worst = float(c.detail.split("normwise relative error ")[1].split()[0])
        assert worst < 1e-10


def test_a_wrong_compiled_law_fails_the_generated_c_check(monkeypatch):
    """The normwise check still catches a C law that is off by a part in 1e6."""
    from bellowpair import compiled

    real_init = compiled.Controller.__init__

    def init(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        right = self.eval

        def off(*inputs):
            out = list(right(*inputs))
            out[0] *= 1.0 + 1e-6
            return tuple(out)

        self.eval = off

    monkeypatch.setattr(compiled.Controller, "__init__", init)
    (c,) = cv.check_generated_c_law("cocontraction", SIM, n=10)
    assert not c.holds and "output 0" in c.detail


def test_an_unknown_law_is_refused():
    with pytest.raises(ValueError, match="law = 'pid' is not known"):
        cv.check_law("pid")
