"""sweep.points: a chunk's rows are the closed loop that ``bellowpair.sim`` computes and the
tuning tool's verdict, point by point."""

import math

import numpy as np
import pytest

from bellowpair.model import GAIN_PRESETS, EnvelopeError, PhysicalParams
from bellowpair.sim import SimConfig, settling_time, simulate
from bellowpair.sweep.points import result_columns, run_chunk
from bellowpair.sweep.spec import load_spec
from bellowpair.verify.tuning import check_tuning

SPEC = ('[sweep]\nsampling = "grid"\nduration_s = 20.0\nx_star_m = 0.001\nforce = "F2"\n'
        '{extra}[axes]\nk_p = [0.5, 4.0]\nalpha = [10.0, 30.0]\n{more}')


def _spec(tmp_path, extra="", more=""):
    path = tmp_path / "spec.toml"
    path.write_text(SPEC.format(extra=extra, more=more))
    return load_spec(path)


def _rows(spec, chunk=0):
    rows = run_chunk(spec, chunk)
    n = len(rows["point"])
    return [{k: v[i] for k, v in rows.items()} for i in range(n)]


def test_a_point_is_the_simulation_and_the_verdict_of_its_gains(tmp_path):
    spec = _spec(tmp_path)
    rows = _rows(spec)
    assert list(rows[0]) == ["k_p", "alpha"] + list(result_columns(2))
    assert [r["point"] for r in rows] == [0, 1, 2, 3]
    for r in rows:
        gains = GAIN_PRESETS["simulation"].replace(k_p=r["k_p"], alpha=r["alpha"])
        assert r["verified"] == check_tuning(gains, PhysicalParams()).holds
        assert r["verified_sampled"] is None and r["model_hash"] == spec.model.sha256
        try:
            res = simulate("F2", SimConfig(engine="c", gains=gains, duration=20.0,
                                           output_dt=0.01, x_star=1e-3))
        except EnvelopeError:
            assert r["left_envelope"] and not r["settled"] and math.isnan(r["final_error_m"])
            continue
        t, x = res.columns["t"], res.columns["x"]
        settle = settling_time(t, x, 1e-3)
        assert r["settled"] == math.isfinite(settle)
        if r["settled"]:
            assert r["settling_s"] == settle
        assert r["final_error_m"] == abs(x[-1] - 1e-3)  # the same integration
        assert r["peak_pressure_2_pa"] == pytest.approx(np.max(np.abs(res.columns["P2"])),
                                                        rel=1e-12)
        assert r["error"] == "" and not r["left_envelope"] and not r["stalled"]
    # alpha = 30 > R/M ~ 19.7 1/s breaks Remark 3: not verified, and here it leaves the
    # envelope (a pressure below the vacuum).
    assert [r["verified"] for r in rows] == [True, False, True, False]
    assert [r["left_envelope"] for r in rows] == [False, True, False, True]


def test_a_mismatched_plant_is_the_simulation_with_its_plant(tmp_path):
    """Not informed: the controller keeps the nominal model and the plant has the factors
    (SimConfig.plant_phys); informed: the controller is given the plant."""
    more = "Gamma0_factor = [1.1]\nR_factor = [0.8]\n"
    rows = _rows(_spec(tmp_path, more=more))
    informed = _rows(_spec(tmp_path, extra="informed = true\n", more=more))
    plant = PhysicalParams(Gamma0=2.2e9, R=4.0)
    for r, ri in zip(rows, informed):
        gains = GAIN_PRESETS["simulation"].replace(k_p=r["k_p"], alpha=r["alpha"])
        for row, config in ((r, SimConfig(engine="c", gains=gains, plant_phys=plant)),
                            (ri, SimConfig(engine="c", gains=gains, phys=plant))):
            try:
                res = simulate("F2", config)
            except Exception:  # noqa: BLE001 -- the envelope or the integrator stopped it
                assert row["left_envelope"] or row["stalled"]
                continue
            x = res.columns["x"]
            assert row["final_error_m"] == abs(x[-1] - 1e-3)
            assert row["settled"] == math.isfinite(settling_time(res.columns["t"], x, 1e-3))
        # The verdict is the controller's model's: nominal, or the plant when informed.
        assert r["verified"] == check_tuning(gains, PhysicalParams()).holds
        assert ri["verified"] == check_tuning(gains, plant).holds
    assert [r["final_error_m"] for r in rows] != [r["final_error_m"] for r in informed]


def test_factors_at_which_the_model_is_not_valid_are_a_rows_error_not_a_crash(tmp_path):
    spec = _spec(tmp_path, more="x0_factor = [1.0, 2.5]\n")
    rows = _rows(spec)
    bad = [r for r in rows if r["x0_factor"] == 2.5]
    good = [r for r in rows if r["x0_factor"] == 1.0]
    assert bad and all("x0" in r["error"] and not r["settled"] for r in bad)
    assert all(r["error"] == "" for r in good)
    assert all(math.isnan(r["settling_s"]) for r in bad)


@pytest.mark.slow
def test_a_rig_run_is_the_host_loop_on_the_emulated_rig_with_both_verdicts(tmp_path):
    """k_U = 0.7 (the emulated rig's own) settles within 2 % of 1 mm; k_U = 4 over-delivers
    and does not, and the sampled loop's verdict says so beforehand; the continuous verdict
    (Proposition 2, which knows no sampling) holds for both."""
    path = tmp_path / "rig.toml"
    path.write_text('[sweep]\nrun = "rig"\nsampling = "grid"\nduration_s = 20.0\n'
                    'x_star_m = 0.001\nforce = "50g"\n[axes]\nk_U = [0.7, 4.0]\n'
                    'law = ["shipped", "floor"]\n')
    spec = load_spec(path)
    rows = {(r["k_U"], r["law"]): r for r in _rows(spec)}
    assert set(rows) == {(0.7, "shipped"), (0.7, "floor"), (4.0, "shipped"), (4.0, "floor")}
    for (k_u, law), r in rows.items():
        assert r["error"] == "" and not r["left_envelope"] and not r["stalled"], r
        assert r["verified"] is True
        assert r["verified_sampled"] is (k_u == 0.7)
        assert r["peak_pressure_1_pa"] > 1000 and r["peak_pressure_2_pa"] > 1000
    assert rows[(0.7, "shipped")]["settled"] and rows[(0.7, "shipped")]["settling_s"] < 20
    assert rows[(0.7, "shipped")]["final_error_m"] < 20e-6
    for law in ("shipped", "floor"):
        assert not rows[(4.0, law)]["settled"]
        assert rows[(4.0, law)]["final_error_m"] > 100e-6
