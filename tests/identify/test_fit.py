"""Identification end to end and its pieces: an emulated truth recovered by ``bellowpair
identify --rig in-process`` (estimates, intervals, the model file every command reads, the
tuning verdict), and the fit's building blocks on hand-made data (the firmware's plunger
motion, the board's tick grid, the residuals' correlation inflation)."""

import json
import math

import numpy as np
import pytest

from bellowpair.cli import main
from bellowpair.identify.data import PumpSamples, _tick_grid, plunger_path
from bellowpair.identify.fit import block_inflation, correlation_inflation, interval_z
from bellowpair.model.modelfile import load_model

#: The goals of the issue: the largest relative error of each parameter.
GOALS = {"Gamma0": 0.10, "V0": 0.10, "R": 0.20, "m": 0.10}


@pytest.fixture(scope="module")
def identified(tmp_path_factory):
    """One truth far from the configured model (stiffer fluid, smaller dead volume, more
    damping, a lighter payload), identified from a short excitation."""
    out = tmp_path_factory.mktemp("identify") / "fit.toml"
    code = main(["identify", "--rig", "in-process", "--mismatch",
                 "Gamma0=2.2,V0=0.6,R=1.6,m=0.9", "--seed", "11", "--dynamic-s", "10",
                 "--out", str(out)])
    return code, out


@pytest.mark.slow
def test_an_emulated_truth_is_recovered_within_the_goals_and_inside_its_intervals(identified):
    code, out = identified
    assert code == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    rows = {r["parameter"]: r for r in summary["truth"]}
    assert set(rows) == set(GOALS)
    for name, goal in GOALS.items():
        r = rows[name]
        assert abs(r["rel_error"]) <= goal, r
        assert r["ci_low"] <= r["true"] <= r["ci_high"], r
        assert math.isclose(r["rel_error"], (r["estimate"] - r["true"]) / r["true"])
    # The truth: the emulated rig's model (Gamma0 = 1e6, V0 = 2e-5, R = 5, m = 0.25) times
    # the factors.
    assert math.isclose(rows["Gamma0"]["true"], 2.2e6) and math.isclose(rows["m"]["true"],
                                                                          0.225)
    # The residuals are the sensors' noise, not a model error.
    for channel, rms in summary["residual_rms"].items():
        assert rms < 1.5 * summary["noise"][channel], (channel, rms)
    assert out.with_suffix(".png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_the_identified_model_file_is_what_the_other_commands_read(identified, capsys):
    from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config

    code, out = identified
    assert code == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    model = load_model(out)
    assert set(model.identified_parameters) == set(GOALS)
    for name in GOALS:
        assert model.parameters[name] == summary["estimates"][name]["value"]
    # In the rig's configuration the identified values supersede rig_emulated.toml's own.
    config = load_config(EMULATED_CONFIG, model=out)
    assert config.phys.Gamma0 == summary["estimates"]["Gamma0"]["value"]
    assert any("model.Gamma0" in s for s in config.superseded)
    capsys.readouterr()
    assert main(["tuning", "--config", str(EMULATED_CONFIG), "--model", str(out)]) == 0
    text = capsys.readouterr().out
    assert f"R = {summary['estimates']['R']['value']:g}" in text
    assert ("the sampled loop is stable" in text) == summary["tuning"]["sampled"]


@pytest.mark.slow
def test_each_actuators_bulk_modulus_and_dead_volume_are_identified(tmp_path):
    """A model file that gives each bellows its own Gamma0_j and V0_j
    (``paper_pair_per_actuator.toml``), on a truth whose two sides differ (one side 4x the
    other's stiffness): every one of them within the goals and inside its interval."""
    from bellowpair.firmware_host.config import EMULATED_PER_ACTUATOR_CONFIG, load_config

    out = tmp_path / "fit.toml"
    code = main(["identify", "--config", str(EMULATED_PER_ACTUATOR_CONFIG), "--rig",
                 "in-process", "--mismatch",
                 "Gamma0_LHS=2,Gamma0_RHS=0.5,V0_LHS=1.5,V0_RHS=0.7,R=1.3", "--seed", "3",
                 "--dynamic-s", "10", "--out", str(out)])
    assert code == 0
    summary = json.loads(out.with_suffix(".json").read_text())
    rows = {r["parameter"]: r for r in summary["truth"]}
    goals = {"Gamma0_LHS": 0.10, "Gamma0_RHS": 0.10, "V0_LHS": 0.10, "V0_RHS": 0.10,
             "R": 0.20, "m": 0.10}
    assert set(rows) == set(goals)
    for name, goal in goals.items():
        assert abs(rows[name]["rel_error"]) <= goal, rows[name]
        assert rows[name]["ci_low"] <= rows[name]["true"] <= rows[name]["ci_high"], rows[name]
    assert math.isclose(rows["Gamma0_LHS"]["true"], 2e6)
    assert math.isclose(rows["V0_RHS"]["true"], 1.4e-5)
    # The estimates tell the sides apart: the intervals of the two moduli do not overlap.
    lhs, rhs = rows["Gamma0_LHS"], rows["Gamma0_RHS"]
    assert rhs["ci_high"] < lhs["ci_low"]
    model = load_model(out)
    assert set(model.identified_parameters) == set(goals)
    assert model.bulk_moduli == ("Gamma0_LHS", "Gamma0_RHS")
    config = load_config(EMULATED_PER_ACTUATOR_CONFIG, model=out)
    for name in ("Gamma0_LHS", "Gamma0_RHS", "V0_LHS", "V0_RHS"):
        assert getattr(config.phys, name) == summary["estimates"][name]["value"]
        assert any(f"model.{name}" in s for s in config.superseded)


def test_an_emulated_truth_that_cannot_rest_is_one_line_not_a_traceback(tmp_path, capsys):
    """A truth this soft (both sides' stiffness a quarter of the configured, in the
    calibration's suction) has no stable rest: the payload runs to the end of the axis
    before calibration ends, the emulated plant stops there, and the pumps' calibration never
    ends.  identify says so in one line, exit 1, and writes no model."""
    from bellowpair.firmware_host.config import EMULATED_PER_ACTUATOR_CONFIG

    out = tmp_path / "fit.toml"
    code = main(["identify", "--config", str(EMULATED_PER_ACTUATOR_CONFIG), "--rig",
                 "in-process", "--mismatch", "Gamma0_LHS=0.365,Gamma0_RHS=0.518,V0_LHS=1.52,"
                 "V0_RHS=1.12,R=0.57", "--seed", "3", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert len(err) == 1 and "Traceback" not in err[0]
    assert "no end of calibration" in err[0]
    assert "the emulated plant had stopped" in err[0] and "outside" in err[0]
    assert not out.exists()


def _pump(ticks, steps, targets):
    n = len(ticks)
    return PumpSamples(tick_s=np.asarray(ticks, float), steps=np.asarray(steps, float),
                       target=np.asarray(targets, float), pressure_pa=np.zeros(n),
                       clock_offset_s=0.0, tick_period_s=0.048)


def test_the_plunger_moves_as_the_firmware_does():
    T, rate = 0.048, 62 / 0.048
    # A move within one tick ends at its target one tick later; a tick without a reply
    # (no line) leaves it there; a move larger than a tick's steps runs at the board's rate
    # until the next tick supersedes it.
    p = _pump([0.0, T, 3 * T, 4 * T], [100, 140, 140, 140 + 62], [140, 140, 400, 400])
    t, q = plunger_path(p, rate, T)
    assert list(q[:2]) == [100, 140] and math.isclose(t[1], T)
    assert np.interp(2 * T, t, q) == 140  # still, with no line serviced
    assert math.isclose(np.interp(3.5 * T, t, q), 140 + 31, rel_tol=1e-9)
    assert np.all(np.diff(t) >= 0)


@pytest.mark.parametrize("period", [0.048, 0.0480077])
def test_the_board_tick_grid_recovers_sub_millisecond_spacing_from_whole_millis(period):
    rng = np.random.default_rng(1)
    index = np.cumsum(rng.integers(1, 3, 400))  # some ticks without a reply
    true = 5.0123456 + index * period
    millis = np.floor(true * 1000.0)
    fit, fitted_period = _tick_grid(millis, 0.048)
    # A line through 400 replies over ~600 ticks, each floored to 1 ms (a uniform error of
    # 0.29 ms rms): the period to ~0.1 us (one standard error; 3 allowed).
    assert abs(fitted_period - period) < 3e-7
    error = fit - true
    # The spacing to well under millis()' 1 ms; what is left is one constant (a 48 ms tick
    # samples the same fraction of a ms every time), within half a ms, which the host
    # clock's offset (taken against the same grid) cancels.
    assert np.ptp(error) < 1e-4 and np.max(np.abs(error)) <= 5e-4 + 1e-9


def test_the_correlation_inflation_of_white_and_correlated_residuals():
    rng = np.random.default_rng(2)
    white = rng.normal(size=20000)
    assert correlation_inflation(white) == pytest.approx(1.0, abs=0.05)
    rho, e = 0.8, rng.normal(size=20000)
    ar = np.empty_like(e)
    ar[0] = e[0]
    for k in range(1, len(e)):
        ar[k] = rho * ar[k - 1] + e[k]
    # (1 + rho) / (1 - rho) = 9 for an AR(1) (summed while rho^k >= 0.05: ~8.4).
    assert 7.0 < correlation_inflation(ar, max_lag=200) < 9.5


def test_block_inflation_finds_a_weak_correlated_part_under_white_noise():
    rng = np.random.default_rng(3)
    white = rng.normal(size=4000)
    assert 1.0 <= block_inflation(white) < 1.5  # ~1, its own scatter on the safe side
    # A slow error at 30 % of the noise's amplitude: no single lag reaches 0.05 (the
    # correlation inflation misses it), the block means see it.
    slow = 0.3 * np.sin(np.arange(4000) / 40.0)
    weak = white + slow
    assert correlation_inflation(weak) < 1.2
    assert block_inflation(weak) > 2.0


def test_joint_intervals_widen_with_the_parameters_they_cover():
    assert interval_z(1) == pytest.approx(1.959964, abs=1e-6)
    assert interval_z(4) == pytest.approx(2.497705, abs=1e-6)  # 1 - 0.05/8
    assert interval_z(4) < interval_z(5)
