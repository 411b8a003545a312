"""verify.tuning: Proposition 2 / Remark 3 over the envelope (on the mass enclosure of
verify.mass, fixtures in tests/verify/conftest.py), and the `tuning` / `generate` commands
that use them."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import sympy

from bellowpair.model import GAIN_PRESETS, ParameterError, PhysicalParams
from bellowpair.verify import tuning
from bellowpair.verify.mass import mass_enclosure
from bellowpair.verify.tuning import (ALPHA_BELOW_R_OVER_M, K_I_POSITIVE, SYLVESTER,
                                      SYLVESTER_TIME_VARYING, check_tuning)

EXE = Path(sys.executable).parent / "bellowpair"
REPO = Path(__file__).resolve().parents[2]
PHYS = PhysicalParams()
SIM, EXP = GAIN_PRESETS["simulation"], GAIN_PRESETS["experiment"]
DIGITS = 50


def _run(*args, cwd=None):
    return subprocess.run([str(EXE), *args], capture_output=True, text=True, timeout=300,
                          cwd=cwd)


# --------------------------------------------------------------------------------------
# 2. the conditions


@pytest.mark.parametrize("gains", [SIM, EXP], ids=["simulation", "experiment"])
def test_paper_presets_pass(gains, enclosure):
    rep = check_tuning(gains, PHYS)
    assert rep.holds and rep.failures == ()
    assert [c.name for c in rep.conditions] == [K_I_POSITIVE, ALPHA_BELOW_R_OVER_M, SYLVESTER]
    assert all(c.holds for c in rep.conditions)
    # alpha = 10 against R/M_max = 19.75 is the nearest of the three.
    assert rep.binding == ALPHA_BELOW_R_OVER_M
    assert rep.margin == pytest.approx(1 - gains.alpha * enclosure.hi / PHYS.R, rel=1e-12)
    # (R - alpha M) alpha k_m over the envelope: computed, not the paper's printed value.
    R, a, k = PHYS.R, gains.alpha, gains.k_m
    assert rep.product_lo == pytest.approx((R - a * enclosure.hi) * a * k, rel=1e-12)
    assert rep.product_hi == pytest.approx((R - a * enclosure.lo) * a * k, rel=1e-12)
    assert rep.product_range == (rep.product_lo, rep.product_hi)
    assert rep.mass_range == (enclosure.lo, enclosure.hi)
    syl = rep.condition(SYLVESTER)
    assert (syl.value_lo, syl.value_hi, syl.required) == (rep.product_lo, rep.product_hi, 0.25)
    assert syl.slack == pytest.approx(rep.product_lo - 0.25)


def test_simulation_preset_value():
    """Sec. IV-A prints (R - alpha M) alpha k_m = 80; with M(x) in [0.25208, 0.25317] kg it is
    49.37 to 49.58 (still far above 1/4)."""
    lo, hi = check_tuning(SIM, PHYS).product_range
    assert 49.36 < lo < hi < 49.59


@pytest.mark.parametrize("changes, failing, binding", [
    # alpha beyond R/M: both the damping bound and the Sylvester minor fail; the Sylvester
    # minor (the product is negative) is the most violated.
    (dict(alpha=25.0), {ALPHA_BELOW_R_OVER_M, SYLVESTER}, SYLVESTER),
    # k_m so small that (R - alpha M) alpha k_m = 0.12 < 1/4; alpha is fine.
    (dict(k_m=0.005), {SYLVESTER}, SYLVESTER),
], ids=["alpha=25", "k_m=0.005"])
def test_failing_tunings(changes, failing, binding):
    rep = check_tuning(SIM.replace(**changes), PHYS)
    assert not rep.holds
    assert {c.name for c in rep.failures} == failing
    assert rep.binding == binding
    assert rep.margin < 0 and rep.margin == rep.condition(binding).relative_slack
    for c in rep.failures:
        assert c.slack < 0 and not c.holds
    assert rep.as_dict()["failures"] == [c.name for c in rep.failures]


def test_binding_case_is_the_largest_mass(enclosure):
    """alpha = 19.79 lies between R/M_max and R/M_min: with k_m = 10 the conditions hold at
    the stroke's ends (M_min) but not at x = 0 (M_max), so the tuning fails."""
    gains = SIM.replace(alpha=19.79, k_m=10.0)
    R, a, k = PHYS.R, gains.alpha, gains.k_m
    assert a < R / enclosure.lo and (R - a * enclosure.lo) * a * k > 0.25  # fine at M_min
    rep = check_tuning(gains, PHYS)
    assert not rep.holds
    c = rep.condition(ALPHA_BELOW_R_OVER_M)
    assert c.value_lo < a < c.value_hi  # R/M(x) straddles alpha over the stroke


def test_k_i_condition_is_reported():
    rep = check_tuning(SIM.replace(k_i=1e-9), PHYS)
    c = rep.condition(K_I_POSITIVE)
    assert c.holds and c.value_lo == c.value_hi == 1e-9 and c.required == 0.0
    assert c.relative_slack == 1.0


@pytest.mark.parametrize("side, holds", [(+1, True), (-1, False)], ids=["above", "below"])
@pytest.mark.parametrize("alpha", [2.0, 10.0, 19.0])
def test_sylvester_boundary(exact_mass, alpha, side, holds):
    """k_m with (R - alpha M_max) alpha k_m = 1/4 (1 +- 1e-9), M_max = M(0) at 50 digits."""
    M_max = exact_mass(0.0)
    k_star = sympy.Rational(1, 4) / ((sympy.Float(PHYS.R, DIGITS) - alpha * M_max) * alpha)
    k_m = float(k_star * (1 + side * sympy.Float("1e-9", DIGITS)))
    rep = check_tuning(SIM.replace(alpha=alpha, k_m=k_m), PHYS)
    assert rep.holds is holds
    syl = rep.condition(SYLVESTER)
    assert syl.holds is holds
    assert rep.condition(ALPHA_BELOW_R_OVER_M).holds
    if not holds:
        assert rep.binding == SYLVESTER
    assert syl.slack == pytest.approx(side * 0.25e-9, rel=0.1)


def test_epsilon_tightens_the_condition():
    slacks = []
    for eps in (0.0, 0.5, 2.0, 6.0):
        rep = check_tuning(SIM, PHYS, epsilon=eps)
        c = rep.conditions[2]
        assert c.name == (SYLVESTER if eps == 0 else SYLVESTER_TIME_VARYING)
        assert c.required == pytest.approx((1 + eps * SIM.k_m) ** 2 / 4)
        assert rep.holds
        slacks.append(c.slack)
    assert slacks == sorted(slacks, reverse=True) and slacks[0] > slacks[-1] + 40
    # (1 + 7 k_m)^2/4 = 56.25 > 49.37: epsilon = 7 N/m breaks the simulation tuning.
    rep = check_tuning(SIM, PHYS, epsilon=7.0)
    assert not rep.holds and rep.binding == SYLVESTER_TIME_VARYING
    assert rep.product_range == check_tuning(SIM, PHYS).product_range


def test_remark3_needs_q_above_epsilon_not_half(enclosure):
    """Remark 3 says k_m exists "provided (R - alpha M) alpha > epsilon/2"; the discriminant
    of eps^2 k^2 - 2k(2q - eps) + 1 says q > epsilon.  With q = (R - alpha M_max) alpha in
    (epsilon/2, epsilon) no k_m passes (the best one, (2q - eps)/eps^2, included); with
    epsilon a little below q, that best k_m passes."""
    alpha = 10.0
    q = (PHYS.R - alpha * enclosure.hi) * alpha
    eps = 1.25 * q  # q = 0.8 eps: above eps/2, below eps
    best = (2 * q - eps) / eps ** 2
    for k_m in sorted(set(np.geomspace(1e-4, 1e3, 141).tolist() + [best])):
        assert not check_tuning(SIM.replace(k_m=k_m), PHYS, epsilon=eps).holds, k_m
    eps = 0.95 * q
    best = (2 * q - eps) / eps ** 2
    assert check_tuning(SIM.replace(k_m=best), PHYS, epsilon=eps).holds


@pytest.mark.parametrize("eps", [-1.0, math.nan, math.inf, True])
def test_bad_epsilon(eps):
    with pytest.raises(ParameterError, match=r"epsilon = .* is not allowed"):
        check_tuning(SIM, PHYS, epsilon=eps)


def test_bad_gains_type():
    with pytest.raises(ParameterError, match="gains = .* expected a bellowpair.model.Gains"):
        check_tuning({"k_p": 1.0}, PHYS)


def test_report_dict_is_json_and_deterministic():
    a = json.dumps(check_tuning(SIM, PHYS).as_dict(), sort_keys=True)
    mass_enclosure.cache_clear()
    b = json.dumps(check_tuning(SIM, PHYS).as_dict(), sort_keys=True)
    assert a == b
    doc = json.loads(a)
    assert doc["holds"] is True and doc["binding"] == ALPHA_BELOW_R_OVER_M
    assert doc["gains"] == {"k_p": 1.0, "k_m": 2.0, "k_i": 10.0, "alpha": 10.0}
    for c in doc["conditions"]:
        assert set(c) >= {"name", "expression", "range", "required", "slack",
                          "relative_slack", "holds"}
        for v in c["range"] + [c["required"], c["slack"], c["relative_slack"]]:
            assert float(f"{v:.12g}") == v, f"{v!r} has more than 12 significant digits"


def test_committed_manifest_records_the_simulation_tuning():
    manifest = json.loads((REPO / "generated" / "manifest.json").read_text())
    assert manifest["tuning"] == check_tuning(SIM, PHYS).manifest_record()
    assert manifest["tuning"]["verified"] is True
    assert manifest["tuning"]["gains"] == {"k_p": 1.0, "k_m": 2.0, "k_i": 10.0, "alpha": 10.0}


# --------------------------------------------------------------------------------------
# 3. the admissible-region plot


def test_region_plot(tmp_path):
    path = tuning.admissible_region_plot(PHYS, tmp_path / "sub" / "region.png",
                                         gains_marks={"under test": SIM.replace(alpha=25.0)})
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_region_plot_refuses_non_gains(tmp_path):
    with pytest.raises(ParameterError, match=r"gains_marks\['x'\]"):
        tuning.admissible_region_plot(PHYS, tmp_path / "r.png", gains_marks={"x": (1, 2)})


# --------------------------------------------------------------------------------------
# 5. the commands


def test_tuning_command_passes(tmp_path):
    proc = _run("tuning", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    header = next(i for i, l in enumerate(lines) if l.startswith("condition"))
    for name, row in zip((K_I_POSITIVE, ALPHA_BELOW_R_OVER_M, SYLVESTER),
                         lines[header + 1:header + 4]):
        assert row.startswith(name) and row.rstrip().endswith("yes"), row
    # Each row prints the report's own range and bound for its condition.
    for c, row in zip(check_tuning(SIM, PHYS).conditions, lines[header + 1:header + 4]):
        assert row.startswith(c.name), row
        assert f"[{c.value_lo:.6g}, {c.value_hi:.6g}]" in row and f"> {c.required:.6g}" in row
    assert f"binding: {ALPHA_BELOW_R_OVER_M}" in proc.stdout
    assert "[49.3667, 49.5839]" in proc.stdout  # the product over the envelope
    png = (tmp_path / "tuning_region.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_tuning_command_fails_for_bad_tuning(tmp_path):
    proc = _run("tuning", "--out", str(tmp_path), "--k-m", "0.005")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    row = next(l for l in proc.stdout.splitlines() if l.startswith(SYLVESTER))
    assert row.rstrip().endswith("NO")
    assert f"binding: {SYLVESTER}" in proc.stdout and "FAILS" in proc.stdout
    assert (tmp_path / "tuning_region.png").is_file()


def test_tuning_command_epsilon(tmp_path):
    proc = _run("tuning", "--out", str(tmp_path), "--epsilon", "7")
    assert proc.returncode == 1
    assert SYLVESTER_TIME_VARYING in proc.stdout


def test_tuning_command_bad_gains_file(tmp_path):
    f = tmp_path / "g.toml"
    f.write_text("[gains]\nkm = 2\n")
    proc = _run("tuning", "--out", str(tmp_path), "--gains-file", str(f))
    assert proc.returncode == 2
    assert "unknown key 'km'" in proc.stderr and "Traceback" not in proc.stderr


def test_generate_refuses_unstable_tuning(tmp_path):
    out = tmp_path / "g"
    for extra in ([], ["--check"]):
        proc = _run("generate", "--out", str(out), "--alpha", "25", *extra)
        assert proc.returncode == 2, proc.stdout + proc.stderr
        err = proc.stderr
        assert "refusing to generate" in err and "--allow-unstable" in err
        assert ALPHA_BELOW_R_OVER_M in err and SYLVESTER in err
        assert "required > 25" in err  # R/M(x) against alpha
        assert "[19.7498345" in err     # the range of R/M(x) over the envelope
        assert "Traceback" not in err
        assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_generate_allow_unstable_records_it(tmp_path):
    proc = _run("generate", "--out", str(tmp_path), "--alpha", "25", "--allow-unstable")
    assert proc.returncode == 0, proc.stderr
    assert "warning" in proc.stderr
    record = json.loads((tmp_path / "manifest.json").read_text())["tuning"]
    assert record["verified"] is False
    assert record["gains"] == {"k_p": 1.0, "k_m": 2.0, "k_i": 10.0, "alpha": 25.0}
    assert record["failures"] == [ALPHA_BELOW_R_OVER_M, SYLVESTER]
    assert record["binding"] == SYLVESTER and record["margin"] < 0
    assert record == check_tuning(SIM.replace(alpha=25.0), PHYS).manifest_record()
    # The C itself does not depend on the tuning (the gains are a runtime parameter).
    for name in ("bellowpair_gen.c", "bellowpair_gen.h", "bellowpair_registry.h"):
        assert (tmp_path / name).read_bytes() == (REPO / "generated" / name).read_bytes()


def test_generate_records_a_verified_tuning(tmp_path):
    proc = _run("generate", "--out", str(tmp_path), "--gains", "experiment")
    assert proc.returncode == 0, proc.stderr
    record = json.loads((tmp_path / "manifest.json").read_text())["tuning"]
    assert record["verified"] is True and record["failures"] == []
    assert record["binding"] == ALPHA_BELOW_R_OVER_M
    assert record["gains"] == {"k_p": 4.0, "k_m": 4.0, "k_i": 10.0, "alpha": 10.0}
    assert "verified, margin 0.4937" in proc.stdout


def test_generate_function_takes_the_record(tmp_path):
    from bellowpair.codegen import generate as gen

    with pytest.raises(ValueError, match="tuning record lacks verified"):
        gen.generate(tmp_path / "x", tuning={"gains": {}, "failures": [], "margin": 0.0,
                                             "binding": ""})
    assert not (tmp_path / "x").exists()
    with pytest.raises(TypeError, match="tuning"):
        gen.generate(tmp_path / "x")  # the record is the caller's: codegen does not verify
    assert not (tmp_path / "x").exists()
