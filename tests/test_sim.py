"""sim: the closed loop of Section IV-A reproduces Fig. 2's equilibria; `bellowpair simulate`
writes the CSVs, their metadata and the figure."""

import csv
import dataclasses
import json
import math
import shutil
from pathlib import Path
import subprocess
import sys

import numpy as np
import pytest

from bellowpair import sim
from bellowpair.model import EnvelopeError, ParameterError

X_STAR = 1e-3
EXPECTED_F_TILDE = {"F1": 0.0, "F2": 0.01, "F3": -0.01}  # Section IV-A, at equilibrium


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    exe = shutil.which("bellowpair", path=str(__import__("pathlib").Path(sys.executable).parent))
    proc = subprocess.run([exe, "simulate", "--out", str(out)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr
    return out, proc.stdout


def _read(path):
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], np.array(rows[1:], dtype=float)


@pytest.mark.parametrize("force", ["F1", "F2", "F3"])
def test_equilibrium_matches_paper(sim_dir, force):
    out, _ = sim_dir
    header, data = _read(out / f"{force}.csv")
    col = {name: data[:, i] for i, name in enumerate(header)}
    assert data[-1, 0] == pytest.approx(20.0)
    assert abs(col["x"][-1] - X_STAR) < 1e-6
    assert abs(col["F_tilde"][-1] - EXPECTED_F_TILDE[force]) < 2e-4
    # It really moved there from x = 0, and stayed inside the stroke.
    assert col["x"][0] == 0.0 and np.all(np.abs(col["x"]) < 3.75e-3)


@pytest.mark.parametrize("force", ["F1", "F2", "F3"])
def test_csv_layout_and_metadata(sim_dir, force):
    out, _ = sim_dir
    header, data = _read(out / f"{force}.csv")
    assert header == ["t", "x", "xdot", "P1", "P2", "F_hat", "F_tilde", "U1", "U2"]
    assert np.all(np.isfinite(data))
    assert np.max(np.diff(data[:, 0])) <= 0.010 + 1e-12
    meta = json.loads((out / f"{force}.json").read_text())
    solver = meta["solver"]
    assert solver["method"] == "DOP853" and solver["rtol"] == 1e-10
    assert set(solver["atol"]) == {"x", "p", "P1", "P2", "F_hat"}
    assert meta["x_star_m"] == X_STAR and meta["law"] == "shipped"
    assert meta["gains"] == {"k_p": 1.0, "k_m": 2.0, "k_i": 10.0, "alpha": 10.0}
    assert meta["units"]["P1"] == "Pa" and meta["csv"] == f"{force}.csv"


def test_figure_and_table(sim_dir):
    out, stdout = sim_dir
    png = (out / "fig2.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    lines = [l.split() for l in stdout.splitlines()]
    table = {l[0]: l for l in lines if l and l[0] in EXPECTED_F_TILDE}
    assert set(table) == {"F1", "F2", "F3"}
    for force, row in table.items():
        assert abs(float(row[1]) - X_STAR) < 1e-6            # final x
        assert abs(float(row[3]) - EXPECTED_F_TILDE[force]) < 2e-4
        assert 0 < float(row[4]) < 20                         # settled within the run


def test_solution_independent_of_solver():
    """Two different integrators at the stated tolerances agree: the result is the model's."""
    cfg = dict(duration=5.0)
    a = sim.simulate("F3", sim.SimConfig(method="DOP853", **cfg))
    b = sim.simulate("F3", sim.SimConfig(method="Radau", rtol=1e-9, **cfg))
    assert np.max(np.abs(a.columns["x"] - b.columns["x"])) < 1e-9
    assert np.max(np.abs(a.columns["F_tilde"] - b.columns["F_tilde"])) < 1e-7


def test_printed_law_is_selectable_and_different():
    a = sim.simulate("F2", sim.SimConfig(duration=3.0))
    b = sim.simulate("F2", sim.SimConfig(duration=3.0, law="printed"))
    assert b.metadata["law"] == "printed"
    assert np.max(np.abs(a.columns["U1"] - b.columns["U1"])) > 1e-3 * np.max(np.abs(a.columns["U1"]))


def test_settling_time():
    t = np.linspace(0, 10, 101)
    x = 1e-3 * (1 - np.exp(-t))
    ts = sim.settling_time(t, x, 1e-3)
    assert ts == pytest.approx(-math.log(0.02), abs=0.1)
    assert math.isnan(sim.settling_time(t, np.zeros_like(t), 1e-3))


def test_bad_inputs_are_named():
    with pytest.raises(EnvelopeError, match=r"x_star = 0.005 m is outside the validity envelope"):
        sim.simulate("F1", sim.SimConfig(x_star=5e-3))
    with pytest.raises(ValueError, match=r"force = 'F4' is not known"):
        sim.simulate("F4")
    with pytest.raises(ParameterError, match=r"SimConfig.duration = -1.0 .* > 0 s"):
        sim.SimConfig(duration=-1.0)


def test_simulate_warns_about_an_unstable_tuning(tmp_path):
    exe = Path(sys.executable).parent / "bellowpair"
    proc = subprocess.run([str(exe), "simulate", "--alpha", "25", "--forces", "F3",
                           "--duration", "2", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert "warning: the tuning k_p=1.0, k_m=2.0, k_i=10.0, alpha=25.0 fails 2" in proc.stderr
    assert "simulating anyway" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("force", ["F1", "F2", "F3"])
def test_c_engine_agrees_with_scipy_at_the_same_tolerances(force):
    """The generated closed loop integrated in C is the same trajectory as solve_ivp's RK45
    on the compiled plant/controller/geometry (independently assembled in Python)."""
    fast = sim.simulate(force, sim.SimConfig(engine="c"))
    ref = sim.simulate(force, sim.SimConfig(method="RK45"))
    assert np.max(np.abs(fast.columns["x"] - ref.columns["x"])) < 1e-10
    assert np.max(np.abs(fast.columns["F_tilde"] - ref.columns["F_tilde"])) < 1e-9
    assert abs(fast.final("x") - X_STAR) < 1e-6
    assert abs(fast.final("F_tilde") - EXPECTED_F_TILDE[force]) < 2e-4
    s = fast.metadata["solver"]
    assert s["engine"] == "c" and s["method"] == "RK45" and s["naccept"] > 0
    # Same error control as SciPy's RK45: about the same number of evaluations.
    assert 0.8 < s["nfev"] / ref.metadata["solver"]["nfev"] < 1.25


def test_c_engine_custom_force_is_a_constant_load():
    load = sim.ForceLaw(F_0=0.02, doc="2 g on a pulley")
    res = sim.simulate(load, sim.SimConfig(engine="c", duration=20.0))
    assert abs(res.final("x") - X_STAR) < 1e-6
    assert res.final("F_tilde") == pytest.approx(0.02, rel=1e-4)
    assert res.metadata["force_coefficients"]["F_0"] == 0.02


def test_c_engine_explains_where_it_stopped():
    """50 g applied as a step at t = 0 drives x into the stroke end before the observer has
    caught up (simulation gains): the integrator must stop and say where, not hang."""
    with pytest.raises((RuntimeError, EnvelopeError), match=r"(stopped at t = .*x=-0.003|"
                                                             r"^x = -0.0037)"):
        sim.simulate(sim.ForceLaw(F_0=0.05 * 9.81), sim.SimConfig(engine="c", duration=2.0))


def test_c_engine_reports_leaving_the_envelope():
    with pytest.raises(EnvelopeError, match=r"^(x|P1|P2) = .* is outside the validity envelope"):
        sim.simulate("F1", sim.SimConfig(engine="c", gains=sim.GAIN_PRESETS["simulation"]
                                         .replace(alpha=25.0), duration=5.0))


def test_c_engine_runs_the_shipped_law_only():
    with pytest.raises(ParameterError, match=r"SimConfig.law = 'printed' .* engine 'c'"):
        sim.SimConfig(engine="c", law="printed")
    with pytest.raises(ParameterError, match=r"SimConfig.engine = 'julia'"):
        sim.SimConfig(engine="julia")


def test_mismatch_path_with_identical_plant_is_the_matched_path():
    """bp_geometry + bp_controller + bp_plant assembled in C = the fused bp_closed_loop."""
    from bellowpair.model import PhysicalParams

    fused = sim.simulate("F2", sim.SimConfig(engine="c", duration=5.0))
    split = sim.simulate("F2", sim.SimConfig(engine="c", duration=5.0,
                                             plant_phys=PhysicalParams()))
    assert np.max(np.abs(fused.columns["x"] - split.columns["x"])) < 1e-10
    assert split.metadata["plant_physical_params"]["R"] == 5.0


def test_mismatched_plant_still_settles_and_the_observer_absorbs_it():
    from bellowpair.model import PhysicalParams

    plant = PhysicalParams().replace(R=4.5, m=0.27, Gamma0=1.8e9)
    res = sim.simulate("F2", sim.SimConfig(engine="c", plant_phys=plant))
    assert abs(res.final("x") - X_STAR) < 1e-6
    assert res.final("F_tilde") == pytest.approx(0.01, abs=2e-4)
    with pytest.raises(ParameterError, match=r"SimConfig.plant_phys .* engine 'c'"):
        sim.SimConfig(plant_phys=plant)


# --- the C integrator's step control is SciPy's RK45 ------------------------------------

_DOPRI5_HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "_dopri5.h"
static double mu;
/* Van der Pol: its relaxation fronts make the step control reject steps. */
static int vdp(double t, const double *y, double *dydt, void *ctx) {
    (void)ctx;
    printf("f %.17g\n", t);
    dydt[0] = y[1];
    dydt[1] = mu * (1.0 - y[0] * y[0]) * y[1] - y[0];
    return 0;
}
int main(int argc, char **argv) {
    if (argc != 4) return 2;
    mu = atof(argv[1]);
    double rtol = atof(argv[2]), y[2] = {2.0, 0.0}, atol[2] = {1e-6, 1e-6};
    double t_out[2] = {0.0, atof(argv[3])}, y_out[4];
    bp_dopri5_stats st;
    int rc = bp_dopri5(2, vdp, NULL, y, t_out, 2, y_out, rtol, atol, 1000000, &st);
    printf("rc %d nfev %ld naccept %ld nreject %ld y %.17g %.17g\n", rc, st.nfev, st.naccept,
           st.nreject, y_out[2], y_out[3]);
    return 0;
}
"""


@pytest.fixture(scope="module")
def dopri5_harness(tmp_path_factory):
    """``_dopri5.h`` (as the extension compiles it) driving a plain-C van der Pol."""
    src_dir = Path(sim.__file__).resolve().parent
    out = tmp_path_factory.mktemp("dopri5")
    (out / "harness.c").write_text(_DOPRI5_HARNESS)
    gcc = shutil.which("gcc") or pytest.fail("gcc not found")
    proc = subprocess.run([gcc, "-std=c99", "-O2", "-Wall", "-Wextra", "-Wpedantic", "-Werror",
                           f"-I{src_dir}", str(out / "harness.c"), "-lm", "-o",
                           str(out / "harness")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return out / "harness"


@pytest.mark.parametrize("mu, rtol, t_end", [(5.0, 1e-6, 10.0), (50.0, 1e-4, 20.0),
                                             (1.0, 1e-9, 30.0)])
def test_c_integrator_takes_scipy_rk45s_steps(dopri5_harness, mu, rtol, t_end):
    """Same problem, same tolerances: the C Dormand-Prince takes the steps SciPy's RK45 takes
    (every right-hand-side evaluation at the same time), rejections included.  The cases
    reject 11, 106 and 77 steps: a step control that grows the step right after a rejection,
    or accepts an error norm of 1, takes other steps (the earlier one made 710, 4712 and 1898
    evaluations here instead of 704, 5108 and 1904)."""
    from scipy.integrate import solve_ivp

    calls = []

    def f(t, y):
        calls.append(t)
        return [y[1], mu * (1.0 - y[0] * y[0]) * y[1] - y[0]]

    ref = solve_ivp(f, (0.0, t_end), [2.0, 0.0], method="RK45", rtol=rtol, atol=[1e-6, 1e-6])
    assert ref.success
    proc = subprocess.run([str(dopri5_harness), repr(mu), repr(rtol), repr(t_end)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    c_calls = [float(line.split()[1]) for line in lines if line.startswith("f ")]
    summary = lines[-1].split()
    assert summary[:2] == ["rc", "0"]
    nfev, naccept, nreject = int(summary[3]), int(summary[5]), int(summary[7])
    assert nfev == ref.nfev == len(c_calls)
    assert nreject > 0 and naccept + nreject == (nfev - 2) // 6
    assert c_calls == pytest.approx(calls, rel=1e-9, abs=1e-12)
    assert [float(v) for v in summary[9:11]] == pytest.approx(ref.y[:, -1], rel=1e-8,
                                                              abs=1e-10)


# --- the co-contraction laws ------------------------------------------------------------

def test_the_co_contraction_law_holds_the_mean_pressure_where_the_paper_s_does_not():
    """Fig. 2's F2 run: with the co-contraction law the mean pressure ends at P_c (its
    null-space coordinate decays as exp(-k_c t)), the position as with the paper's law."""
    base = sim.SimConfig(duration=20.0)
    shipped = sim.simulate("F2", base)
    cc = sim.simulate("F2", dataclasses.replace(base, law="cocontraction",
                                                law_inputs=(2000.0, 2.0)))
    mean = (cc.columns["P1"] + cc.columns["P2"]) / 2
    assert mean[-1] == pytest.approx(2000.0, rel=1e-6)
    # eta = mean - P_c decays at k_c = 2 /s from the rest state's -2000 Pa.
    t = cc.columns["t"]
    k = np.searchsorted(t, 1.0)
    assert mean[k] - 2000.0 == pytest.approx(-2000.0 * np.exp(-2.0 * t[k]), rel=1e-4)
    assert cc.final("x") == pytest.approx(shipped.final("x"), abs=1e-8)
    shipped_mean = (shipped.final("P1") + shipped.final("P2")) / 2
    assert abs(shipped_mean - 2000.0) > 1900.0


def test_the_floor_law_keeps_every_pressure_above_the_floor_at_the_end():
    cfg = sim.SimConfig(duration=20.0, law="floor", law_inputs=(500.0, 2.0, 20.0))
    res = sim.simulate("F2", cfg)
    low = min(res.final("P1"), res.final("P2"))
    assert 500.0 <= low <= 500.0 + 20.0 * np.log(2) + 1e-6


@pytest.mark.parametrize("law, inputs, message", [
    ("cocontraction", (), r"law_inputs = \(\) is not allowed: expected 2 numbers for law "
                          r"'cocontraction' \(P_c, k_c\)"),
    ("shipped", (1.0,), r"expected 0 numbers for law 'shipped' \(none\)"),
    ("floor", (500.0, 2.0, float("nan")), r"law_inputs\[w\] = nan"),
])
def test_bad_law_inputs_are_refused(law, inputs, message):
    with pytest.raises(ParameterError, match=message):
        sim.SimConfig(law=law, law_inputs=inputs)
