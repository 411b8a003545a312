"""``make identify-demo`` (bellowpair.identify.demo): the truths' factors, the goals'
evaluation on hand-made rows, the command's refusals, and one real truth end to end."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from bellowpair.cli.identify_demo import add_identify_demo_arguments, run_identify_demo
from bellowpair.firmware_host.analysis.segments import error_statistics
from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config
from bellowpair.firmware_host.runlog import read_log
from bellowpair.identify.demo import (FACTOR_RANGES, GOALS, MODELS, draw_factors,
                                      evaluate_goals, run_demo)

PARAMS = ("Gamma0", "V0", "R", "m")


# ---------------------------------------------------------------------------- factors


def test_factors_are_drawn_in_their_ranges_and_per_seed():
    draws = {seed: draw_factors(seed) for seed in range(200)}
    for f in draws.values():
        assert list(f) == list(PARAMS)
        for name, (low, high, _scale) in FACTOR_RANGES.items():
            assert low <= f[name] <= high
    assert FACTOR_RANGES == {"Gamma0": (0.3, 3.0, "log"), "V0": (0.5, 2.0, "log"),
                             "R": (0.5, 2.0, "log"), "m": (0.8, 1.2, "linear")}
    # the same seed, the same truth; different seeds, different truths
    assert draw_factors(7) == draw_factors(7) == draws[7]
    assert draw_factors(1) != draw_factors(2)
    # log-uniform: the logarithm's mean is the range's middle (200 draws: loosely)
    g = np.log([f["Gamma0"] for f in draws.values()])
    assert abs(g.mean() - 0.5 * (math.log(0.3) + math.log(3.0))) < 0.15
    m = np.array([f["m"] for f in draws.values()])
    assert abs(m.mean() - 1.0) < 0.03


def test_factors_come_from_numpy_default_rng_of_the_seed():
    rng = np.random.default_rng(3)
    expected = [math.exp(rng.uniform(math.log(0.3), math.log(3))),
                math.exp(rng.uniform(math.log(0.5), math.log(2))),
                math.exp(rng.uniform(math.log(0.5), math.log(2))), rng.uniform(0.8, 1.2)]
    assert list(draw_factors(3).values()) == pytest.approx(expected, rel=1e-15)


def test_each_actuators_modulus_and_dead_volume_are_drawn_in_their_roles_range():
    from bellowpair.firmware_host.config import EMULATED_PER_ACTUATOR_CONFIG, load_config
    from bellowpair.identify.demo import goals_of

    model = load_config(EMULATED_PER_ACTUATOR_CONFIG).model
    draws = [draw_factors(seed, model) for seed in range(100)]
    for f in draws:
        assert list(f) == ["Gamma0_LHS", "Gamma0_RHS", "V0_LHS", "V0_RHS", "R", "m"]
        for name, value in f.items():
            low, high, _scale = FACTOR_RANGES[model.role(name)]
            assert low <= value <= high
    # The sides are drawn independently, not one factor for both.
    assert all(f["Gamma0_LHS"] != f["Gamma0_RHS"] for f in draws)
    assert goals_of(model) == {"Gamma0_LHS": 0.1, "Gamma0_RHS": 0.1, "V0_LHS": 0.1,
                               "V0_RHS": 0.1, "R": 0.2, "m": 0.1}
    assert goals_of() == GOALS
    # The goals follow the model: the paper's names are not asked of it.
    rows = [{"seed": 1, "parameter": n, "true": 1.0, "estimate": 1.01, "rel_error": 0.01,
             "ci_low": 0.9, "ci_high": 1.1} for n in draws[0]]
    loops = [{"seed": 1, "model": "identified", "settled": True, "settling_s": 1.0,
              "status": "completed"}]
    g = evaluate_goals(rows, loops, [1], model=model)
    assert g["overall"]["held"], g["overall"]["failed"]
    g = evaluate_goals(rows[1:], loops, [1], model=model)
    assert g["overall"]["failed"] == ["truth 1: no estimate of Gamma0_LHS"]


def test_a_bad_seed_is_refused():
    with pytest.raises(ValueError, match="seed"):
        draw_factors(-1)


# ---------------------------------------------------------------------------- goals


def _rows(seed, rel=None, outside=()):
    """A truth's parameter rows: relative errors ``rel`` (default 1 %), intervals holding
    the estimate and the true value with 5 % to spare (for the names in ``outside``: +-0.1 %
    around the estimate, the true value outside)."""
    rel = {n: 0.01 for n in PARAMS} | (rel or {})
    rows = []
    for name in PARAMS:
        true = {"Gamma0": 1e6, "V0": 2e-5, "R": 5.0, "m": 0.25}[name]
        est = true * (1 + rel[name])
        if name in outside:
            lo, hi = est * 0.999, est * 1.001
        else:
            lo, hi = min(est, true) * 0.95, max(est, true) * 1.05
        rows.append({"seed": seed, "parameter": name, "true": true, "estimate": est,
                     "rel_error": (est - true) / true, "ci_low": lo, "ci_high": hi,
                     "inside": lo <= true <= hi})
    return rows


def _loop(seed, model, settled=True, settling_s=10.0, status="completed"):
    return {"seed": seed, "model": model, "settled": settled,
            "settling_s": settling_s if settled else None,
            "max_error_m": 3e-5 if settled else None, "k_U": 0.7, "status": status,
            "message": status}


def _loops(seed, **nominal):
    return [_loop(seed, "identified"), _loop(seed, "nominal", **nominal)]


def test_goals_hold_on_a_good_truth():
    g = evaluate_goals(_rows(1, rel={"R": -0.19}), _loops(1, settling_s=9.0), [1])
    t = g["per_truth"]["1"]
    assert t["held"] and t["identified_settled"] and not t["failed"]
    assert all(t["within"].values()) and all(t["inside"].values())
    o = g["overall"]
    assert o["held"] and o["failed"] == [] and o["truths"] == o["truths_held"] == 1
    assert o["nominal_failed"] == o["nominal_slower"] == 0
    assert g["tolerances"] == GOALS == {"Gamma0": 0.1, "V0": 0.1, "R": 0.2, "m": 0.1}
    assert g["band_m"] == pytest.approx(5e-5)


@pytest.mark.parametrize("name, rel", [("Gamma0", 0.11), ("Gamma0", -0.101), ("V0", -0.12),
                                       ("V0", 0.1001), ("R", 0.21), ("R", -0.25),
                                       ("m", 0.11), ("m", -0.2)])
def test_each_accuracy_goal_fails_beyond_its_band(name, rel):
    g = evaluate_goals(_rows(4, rel={name: rel}), _loops(4), [4])
    t = g["per_truth"]["4"]
    assert not t["within"][name] and not t["held"]
    assert [k for k, v in t["within"].items() if not v] == [name]
    assert len(t["failed"]) == 1 and name in t["failed"][0] and "truth 4" in t["failed"][0]
    assert not g["overall"]["held"] and g["overall"]["truths_held"] == 0


@pytest.mark.parametrize("name", PARAMS)
def test_each_interval_goal_fails_when_the_truth_is_outside(name):
    g = evaluate_goals(_rows(2, outside=(name,)), _loops(2), [2])
    t = g["per_truth"]["2"]
    assert [k for k, v in t["inside"].items() if not v] == [name]
    assert all(t["within"].values()) and not t["held"]
    assert len(t["failed"]) == 1 and "outside its interval" in t["failed"][0]


@pytest.mark.parametrize("status", ["completed", "fault"])
def test_the_settling_goal_fails_when_the_identified_model_does_not_settle(status):
    loops = [_loop(3, "identified", settled=False, status=status), _loop(3, "nominal")]
    g = evaluate_goals(_rows(3), loops, [3])
    t = g["per_truth"]["3"]
    assert not t["identified_settled"] and not t["held"]
    assert len(t["failed"]) == 1 and "did not settle" in t["failed"][0]
    assert status in t["failed"][0]


def test_missing_estimates_and_runs_fail_their_goals():
    g = evaluate_goals([], [], [5], errors={5: "RuntimeError: the excitation did not "
                                               "complete"})
    t = g["per_truth"]["5"]
    assert not any(t["within"].values()) and not any(t["inside"].values())
    assert not t["identified_settled"] and not t["held"]
    assert len(t["failed"]) == 2  # no estimates (with why), and no identified run
    assert "excitation did not complete" in t["failed"][0]
    assert "did not settle" in t["failed"][1]


def test_a_missing_estimate_fails_its_goals():
    rows = [r for r in _rows(6) if r["parameter"] != "R"]
    t = evaluate_goals(rows, _loops(6), [6])["per_truth"]["6"]
    assert not t["within"]["R"] and not t["inside"]["R"] and not t["held"]
    assert t["failed"] == ["truth 6: no estimate of R"]


def test_the_nominal_counts_are_not_goals():
    seeds = [1, 2, 3]
    loops = (_loops(1, settled=False, status="fault") + _loops(2, settling_s=14.0)
             + _loops(3, settling_s=6.0))
    rows = _rows(1) + _rows(2) + _rows(3)
    o = evaluate_goals(rows, loops, seeds)["overall"]
    assert o["held"] and o["truths_held"] == 3
    assert (o["nominal_failed"], o["nominal_failed_seeds"]) == (1, [1])
    assert (o["nominal_slower"], o["nominal_slower_seeds"]) == (1, [2])


def test_one_failed_truth_fails_the_whole():
    rows = _rows(1) + _rows(2, rel={"V0": 0.3})
    o = evaluate_goals(rows, _loops(1) + _loops(2), [1, 2])["overall"]
    assert not o["held"] and o["truths_held"] == 1 and len(o["failed"]) == 1


# ---------------------------------------------------------------------------- command line


def _args(*argv):
    return add_identify_demo_arguments(argparse.ArgumentParser()).parse_args(list(argv))


def test_the_options_default_as_documented():
    a = _args()
    assert (a.out, a.truths, a.first_seed, a.workers) == ("build/identify", 5, 1, None)
    assert a.config == str(EMULATED_CONFIG)


@pytest.mark.parametrize("argv, option", [
    (["--truths", "0"], "--truths"), (["--truths", "-3"], "--truths"),
    (["--first-seed", "-1"], "--first-seed"), (["--workers", "0"], "--workers"),
    (["--config", "/nonexistent/rig.toml"], "--config"),
])
def test_bad_input_is_refused_in_one_line_before_anything_runs(argv, option, tmp_path,
                                                                capsys):
    out = tmp_path / "demo"
    assert run_identify_demo(_args("--out", str(out), *argv)) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and option in err and "bellowpair identify-demo" in err
    assert not out.exists()


def test_an_out_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert run_identify_demo(_args("--out", str(f))) == 2
    assert "--out" in capsys.readouterr().err


# ---------------------------------------------------------------------------- one real truth


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("identify_demo")
    lines = []
    # A shorter excitation and closed loop than the demo's (the structure is what is
    # tested here; the goals on the full demo are test_fit's and make identify-demo's).
    summary = run_demo(out, truths=1, workers=1, progress=lines.append, duration_s=45.0,
                       excitation={"dynamic_s": 6.0, "hold_s": 1.0})
    return out, summary, lines


@pytest.mark.slow
def test_the_demo_writes_its_summary_figure_and_files(demo):
    out, summary, lines = demo
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    text = (out / "summary.json").read_text()
    assert text == json.dumps(on_disk, indent=2, sort_keys=True) + "\n"
    for key in ("parameters", "closed_loop", "factors", "timing", "goals"):
        assert key in on_disk
    assert (out / "estimates.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "summary.md").read_text()
    assert "| seed |" in md and "identified" in md and "nominal" in md
    folder = out / "truth1"
    for name in ("excite.csv", "fit.toml", "closed_identified.csv", "closed_nominal.csv"):
        assert (folder / name).is_file()
    assert len(lines) == 1 and lines[0].startswith("truth 1")
    t = on_disk["timing"]["1"]
    assert all(t[k] > 0 for k in ("excite_s", "identify_s", "closed_loop_s"))


@pytest.mark.slow
def test_the_parameter_rows_are_the_truth_and_the_fit(demo):
    _out, summary, _ = demo
    assert summary["seeds"] == [1]
    factors = summary["factors"]["1"]
    assert factors == draw_factors(1)
    phys = load_config(EMULATED_CONFIG).phys
    rows = summary["parameters"]
    assert [r["parameter"] for r in rows] == list(PARAMS)
    for r in rows:
        assert r["seed"] == 1
        assert r["true"] == pytest.approx(getattr(phys, r["parameter"])
                                          * factors[r["parameter"]], rel=1e-12)
        assert r["rel_error"] == pytest.approx((r["estimate"] - r["true"]) / r["true"],
                                               rel=1e-12, abs=1e-15)
        assert r["inside"] == (r["ci_low"] <= r["true"] <= r["ci_high"])
        assert r["ci_low"] <= r["estimate"] <= r["ci_high"]


@pytest.mark.slow
def test_the_closed_loop_rows_are_their_logs(demo):
    _out, summary, _ = demo
    rows = summary["closed_loop"]
    assert [r["model"] for r in rows] == list(MODELS)
    assert rows[1]["k_U"] == load_config(EMULATED_CONFIG).control.k_U
    assert rows[0]["k_U"] == summary["tuning"]["1"]["k_U"] > 0
    for r in rows:
        assert r["seed"] == 1 and isinstance(r["settled"], bool)
        if r["status"] != "completed":
            assert not r["settled"]
            continue
        stats = error_statistics(read_log(r["log"]))
        assert r["settled"] == stats.settled
        assert r["settling_s"] == stats.settling_time_s
        assert r["max_error_m"] == stats.max_abs_error_m
        if r["settled"]:
            assert r["max_error_m"] <= 0.05e-3


@pytest.mark.slow
def test_the_goals_are_those_of_the_rows(demo):
    _out, summary, _ = demo
    goals = summary["goals"]
    errors = {int(k): v for k, v in summary["errors"].items()}
    again = evaluate_goals(summary["parameters"], summary["closed_loop"], summary["seeds"],
                           errors=errors)
    assert json.loads(json.dumps(again)) == json.loads(json.dumps(goals))
    t = goals["per_truth"]["1"]
    rows = {r["parameter"]: r for r in summary["parameters"]}
    for name, tol in GOALS.items():
        assert t["within"][name] == (abs(rows[name]["rel_error"]) <= tol)
        assert t["inside"][name] == rows[name]["inside"]
    ident = summary["closed_loop"][0]
    assert t["identified_settled"] == ident["settled"]
    assert t["held"] == (all(t["within"].values()) and all(t["inside"].values())
                         and ident["settled"])
    assert goals["overall"]["held"] == t["held"]
