"""firmware_host.analysis.experiments and .summary: Section IV-B on the emulator (run through
the CLI glue of bellowpair.cli.analysis).  The calibration on the real
in-process rig (and once over real pseudo-terminals in real time), the open loop's error
under load against energy shaping's, the PID and a co-contraction law beside them (the dip,
the common mode's drift), and a summary whose every figure is recomputed here from the logs
it names -- and changes when a log does."""

import argparse
import csv
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from bellowpair.cli.analysis import (add_calibrate_arguments, add_experiments_arguments,
                                    run_calibrate, run_experiments_cli)
from bellowpair.firmware_host.analysis.experiments import (ExperimentPlan, calibrate, plan_runs,
                                                           run_experiments)
from bellowpair.firmware_host.analysis.summary import ExperimentError, summarize
from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.openloop import OpenLoopTable
from bellowpair.model.errors import ParameterError

BAND_M = 0.05e-3   # segments.DEFAULT_BAND_M, restated: the tests' own settling rule
HOLD_S = 1.0       # segments.DEFAULT_HOLD_S
QUICK_LOADS_G = (50.0, 100.0)
#: A subset of the controllers (the floor law is left out to keep the fixture short).
QUICK_CONTROLLERS = ("energy_shaping", "open_loop", "pid", "cocontraction", "stiffened")
QUICK_FIG6 = ("energy_shaping", "pid", "cocontraction")
DIP_WINDOW_S = 5.0  # summary.DIP_WINDOW_S, restated


@pytest.fixture(scope="module")
def config():
    return load_config(EMULATED_CONFIG)


@pytest.fixture(scope="module")
def quick(tmp_path_factory, config):
    """`bellowpair experiments --quick` (through the CLI glue), two loads, four controllers
    (three in Fig. 6), the PID tuned first: ~20 s."""
    out = tmp_path_factory.mktemp("experiments")
    args = add_experiments_arguments(argparse.ArgumentParser()).parse_args(
        ["--out", str(out), "--quick", "--load-g", *map(str, QUICK_LOADS_G),
         "--controllers", ",".join(QUICK_CONTROLLERS),
         "--fig6-controllers", ",".join(QUICK_FIG6)])
    code = run_experiments_cli(args)
    return code, out


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _control(path: Path) -> dict:
    """t, x, x* of a log's control rows, read with the csv module (not the package's
    reader)."""
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "control"]
    return {k: np.array([float(r[k]) for r in rows]) for k in ("t", "x", "x_star")}


def _window(c: dict, after_s: float) -> np.ndarray:
    """e = x - x* from ``after_s`` after the first control sample on."""
    keep = c["t"] - c["t"][0] >= after_s
    return (c["x"] - c["x_star"])[keep]


def _settling(t: np.ndarray, e: np.ndarray, band_m: float = BAND_M):
    """The band rule, written out: the first sample after which |e| <= band to the end,
    held at least HOLD_S; its time from t[0], or None."""
    outside = np.flatnonzero(np.abs(e) > band_m)
    k = outside[-1] + 1 if outside.size else 0
    if k >= e.size or t[-1] - t[k] < HOLD_S:
        return None
    return t[k] - t[0]


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _row(summary: dict, load_g: float, controller: str) -> dict:
    (row,) = [r for r in summary["fig5b"] if r["load_g"] == load_g
              and r["controller"] == controller]
    return row


# ============================================================ the experiments


@pytest.mark.slow
def test_the_quick_experiments_complete_and_write_every_file(quick):
    code, out = quick
    assert code == 0
    s = _summary(out)
    assert s["complete"] and s["problems"] == []
    for name in ("fig5a.png", "fig5b.png", "fig6.png", "common_mode.png"):
        head = (out / name).read_bytes()[:8]
        assert head == b"\x89PNG\r\n\x1a\n", name
    assert (out / "summary.md").read_text().startswith("# Section IV-B on the emulator")
    # Every load with every controller, in the summary's order; the required keys, errors
    # after settling.
    assert [(r["load_g"], r["controller"]) for r in s["fig5b"]] == [
        (m, c) for m in QUICK_LOADS_G for c in QUICK_CONTROLLERS]
    for r in s["fig5b"]:
        assert {"load_g", "controller", "settling_s", "max_error_m", "mean_error_m",
                "std_error_m", "dip_m"} <= set(r)
    assert {"repetitions", "max_std_m", "max_error_m", "mean_error_m",
            "std_error_m"} <= set(s["fig5a"])
    assert s["fig5a"]["repetitions"] == len(ExperimentPlan.quick().seeds)
    assert [(r["load_g"], r["controller"]) for r in s["fig6"]] == [
        (m, c) for m in QUICK_LOADS_G for c in QUICK_FIG6]
    assert [(r["controller"], r["load_g"]) for r in s["common_mode"]] == [
        (c, m) for c in QUICK_FIG6 for m in QUICK_LOADS_G]
    # The logs are the plan's runs plus the calibration, all completed; the PID's relay log
    # is beside them but is not an experiment log.
    names = sorted(e["name"] for e in s["logs"])
    plan = ExperimentPlan.quick(loads_g=QUICK_LOADS_G, controllers=QUICK_CONTROLLERS,
                                fig6_controllers=QUICK_FIG6)
    assert names == sorted([r.name for r in plan_runs(plan)] + ["calibration"])
    assert "fig6_50g" in names and "fig5b_pid_100g" in names   # the old names kept
    assert all(e["end_reason"] == "completed" for e in s["logs"])
    assert (out / "logs" / "pid_relay.csv").is_file() and "pid_relay" not in names
    tuning = json.loads((out / "pid.json").read_text())
    assert s["pid_tuning"]["sha256"] == _sha256(out / "pid.json")
    assert s["pid_tuning"]["gains"] == tuning["gains"]
    for r in s["fig5b"] + s["fig6"]:
        meta = json.loads((out / r["log"]).with_suffix(".json").read_text())["metadata"]
        assert meta["controller"] == ("energy_shaping" if r["controller"] in (
            "cocontraction", "floor", "stiffened") else r["controller"])
        if r["controller"] == "pid":
            assert meta["experiment"]["pid_tuning_sha256"] == s["pid_tuning"]["sha256"]
            assert meta["controller_details"]["gains"] == tuning["gains"]


@pytest.mark.slow
def test_open_loop_error_under_100g_is_larger_than_energy_shaping(quick):
    """Fig. 5b's claim, from the logs: with 100 g the open loop settles away from x* (the
    load pulls towards -x), energy shaping on it."""
    _, out = quick
    s = _summary(out)
    es, ol = _row(s, 100.0, "energy_shaping"), _row(s, 100.0, "open_loop")
    e_es = _window(_control(out / es["log"]), es["after_s"])
    e_ol = _window(_control(out / ol["log"]), ol["after_s"])
    assert e_es.size > 100 and e_ol.size > 100
    assert abs(e_ol.mean()) > np.abs(e_es).max()     # steady-state error: larger, always
    assert e_ol.mean() < 0                           # towards the load
    assert np.abs(e_es).max() <= BAND_M              # energy shaping stays in the band
    assert es["settling_s"] is not None and ol["settling_s"] is None
    # ... and the open loop is faster to stop moving (the paper's other point).
    assert ol["settling_final_s"] < es["settling_s"]
    # Without the load the table is accurate: the error is the load's.
    (check,) = s["table_check"]
    e_0 = _window(_control(out / check["log"]), check["after_s"])
    assert abs(e_0.mean()) < abs(e_ol.mean()) / 5
    assert s["claims"]["fig5b_open_loop_error_exceeds_energy_shaping_max_error"] is True


@pytest.mark.slow
def test_summary_figures_equal_statistics_recomputed_from_the_logs(quick):
    _, out = quick
    s = _summary(out)
    for entry in s["logs"]:
        assert _sha256(out / entry["path"]) == entry["sha256"], entry["path"]
    named = {e["path"] for e in s["logs"]}

    rows = s["fig5b"] + s["table_check"]
    for r in rows:
        assert r["log"] in named
        c = _control(out / r["log"])
        e = _window(c, r["after_s"])
        assert r["n_after"] == e.size
        assert r["max_error_m"] == pytest.approx(np.abs(e).max(), rel=1e-12)
        assert r["mean_error_m"] == pytest.approx(e.mean(), rel=1e-9, abs=1e-15)
        assert r["std_error_m"] == pytest.approx(e.std(), rel=1e-9)
        expected = _settling(c["t"], c["x"] - c["x_star"])
        assert r["settling_s"] == (None if expected is None else pytest.approx(expected))
        wide = _settling(c["t"], c["x"] - c["x_star"], 0.055e-3)
        assert r["settling_wide_s"] == (None if wide is None else pytest.approx(wide))
        # Settling to its own final value: the band around the window's mean position.
        final = c["x"][c["t"] - c["t"][0] >= r["after_s"]].mean()
        assert r["final_position_m"] == pytest.approx(final, rel=1e-12)
        assert r["settling_final_s"] == pytest.approx(_settling(c["t"], c["x"] - final))

    a = s["fig5a"]
    runs = [_control(out / path) for path in a["logs"]]
    assert len(runs) == a["repetitions"] >= 2
    # The firmware misses a tick now and then (measured: 13 of 2665 cycles), and each
    # repetition's loop re-anchors its grid at its own slips: the std across repetitions is
    # taken on the first one's grid, interpolated, over the span they all cover.
    t_ref = runs[0]["t"]
    lo, hi = max(c["t"][0] for c in runs), min(c["t"][-1] for c in runs)
    grid = t_ref[(t_ref >= lo) & (t_ref <= hi)]
    assert grid.size > 0.9 * t_ref.size
    xs = np.vstack([np.interp(grid, c["t"], c["x"]) for c in runs])
    # The repetitions differ (their noise seeds do), around one setpoint.
    assert not np.array_equal(xs[0], xs[1])
    keep = grid - t_ref[0] >= a["after_s"]
    std_t = xs.std(axis=0)[keep]
    assert a["max_std_m"] == pytest.approx(std_t.max(), rel=1e-9)
    pooled = np.concatenate([_window(c, a["after_s"]) for c in runs])
    assert a["max_error_m"] == pytest.approx(np.abs(pooled).max(), rel=1e-12)
    assert a["mean_error_m"] == pytest.approx(pooled.mean(), rel=1e-9, abs=1e-15)
    assert a["std_error_m"] == pytest.approx(pooled.std(), rel=1e-9)
    assert a["max_run_std_m"] == pytest.approx(
        max(_window(c, a["after_s"]).std() for c in runs), rel=1e-9)

    for r in s["fig6"]:
        c = _control(out / r["log"])
        change = np.flatnonzero(np.diff(c["x_star"]) != 0) + 1
        bounds = [0, *change.tolist(), c["t"].size]
        assert len(r["segments"]) == len(bounds) - 1 >= 2
        assert {np.sign(seg["x_star_m"]) for seg in r["segments"]} >= {-1.0, 1.0}
        for seg, lo, hi in zip(r["segments"], bounds, bounds[1:]):
            t, e = c["t"][lo:hi], (c["x"] - c["x_star"])[lo:hi]
            assert seg["x_star_m"] == c["x_star"][lo]
            expected = _settling(t, e)
            assert seg["settling_s"] == (None if expected is None else pytest.approx(expected))
            if expected is not None:                # the window: from the settling instant
                win = e[t - t[0] >= expected - 1e-12]
                assert seg["max_error_m"] == pytest.approx(np.abs(win).max(), rel=1e-12)
                assert seg["mean_error_m"] == pytest.approx(win.mean(), rel=1e-9, abs=1e-15)
                assert seg["std_error_m"] == pytest.approx(win.std(), rel=1e-9)

    # The markdown shows the same figures (mm, four decimals).
    md = (out / "summary.md").read_text()
    assert f"| max std across repetitions | 0.022 | {a['max_std_m'] * 1e3:.4f} |" in md
    ol = _row(s, 100.0, "open_loop")
    assert f"{ol['mean_error_m'] * 1e3:.4f}" in md
    for entry in s["logs"]:
        assert entry["sha256"] in md


@pytest.mark.slow
def test_the_summary_changes_when_a_log_changes(quick, tmp_path):
    """Shift one sample of one log by 0.2 mm: the summary made again from the logs reports
    it (and the log's new sha256), and the claim it breaks."""
    _, src = quick
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    before = _summary(out)
    es = _row(before, 100.0, "energy_shaping")
    path = out / es["log"]
    lines = path.read_text().splitlines(keepends=True)
    header = next(csv.reader([lines[0]]))
    ix, ixs, iphase = header.index("x"), header.index("x_star"), header.index("phase")
    fields = next(csv.reader([lines[-1]]))
    assert fields[iphase] == "control"
    fields[ix] = repr(float(fields[ixs]) + 0.2e-3)
    lines[-1] = ",".join(fields) + "\n"
    path.write_text("".join(lines))

    after = summarize(out)
    changed = _row(after, 100.0, "energy_shaping")
    assert changed["max_error_m"] == pytest.approx(0.2e-3, rel=1e-9)
    assert changed["max_error_m"] != es["max_error_m"]
    assert changed["mean_error_m"] != es["mean_error_m"]
    assert changed["settling_s"] is None            # the last sample left the band
    assert after["claims"]["fig4_reaches_setpoint_regardless_of_load"] is False
    (entry,) = [e for e in after["logs"] if e["path"] == es["log"]]
    assert entry["sha256"] == _sha256(path) != next(
        e["sha256"] for e in before["logs"] if e["path"] == es["log"])
    # Written out, not only returned; the other rows are untouched.
    assert _summary(out)["fig5b"] == after["fig5b"]
    assert _row(after, 50.0, "energy_shaping") == _row(before, 50.0, "energy_shaping")
    assert "0.2000" in (out / "summary.md").read_text()


@pytest.mark.slow
def test_a_planned_run_without_a_log_is_a_problem(quick, tmp_path):
    _, src = quick
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    (out / "logs" / "fig6_100g.csv").unlink()
    (out / "logs" / "fig6_100g.json").unlink()
    s = summarize(out)
    assert not s["complete"]
    assert s["problems"] == ["no log for the planned run fig6_100g (it failed to start; see "
                             "run_experiments' output)"]
    assert [r["load_g"] for r in s["fig6"] if r["controller"] == "energy_shaping"] == [50.0]
    assert "no log for the planned run fig6_100g" in (out / "summary.md").read_text()


def _columns(path: Path, names) -> dict:
    """Columns of a log's control rows, read with the csv module."""
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["phase"] == "control"]
    return {k: np.array([float(r[k]) for r in rows]) for k in names}


def _dip(c: dict) -> float:
    """The dip, written out: x at the first control sample less the lowest x within 5 s."""
    early = c["t"] - c["t"][0] <= DIP_WINDOW_S
    return c["x"][0] - c["x"][early].min()


def _mean_pressure_drift(path: Path, setpoint_pa):
    """The common mode's drift, written out for the mean pressure: a centred 1 s moving
    average inside each setpoint segment, over its settled part (the band rule), against
    the setpoint or the first settled value."""
    c = _columns(path, ("t", "x", "x_star", "P1", "P2"))
    mean = 0.5 * (c["P1"] + c["P2"])
    change = np.flatnonzero(np.diff(c["x_star"]) != 0) + 1
    bounds = [0, *change.tolist(), c["t"].size]
    reference, worst = setpoint_pa, None
    for lo, hi in zip(bounds, bounds[1:]):
        t, v, e = c["t"][lo:hi], mean[lo:hi], (c["x"] - c["x_star"])[lo:hi]
        settle = _settling(t, e)
        if settle is None:
            continue
        avg = np.array([v[(t >= tk - 0.5) & (t <= tk + 0.5)].mean() for tk in t])
        part = avg[t - t[0] >= settle - 1e-12]
        if reference is None:
            reference = part[0]
        d = np.abs(part - reference).max()
        worst = d if worst is None else max(worst, d)
    return worst


@pytest.mark.slow
def test_the_controllers_side_by_side_from_the_logs(quick):
    """The new rows: the dip and the common mode recomputed here from the logs; the
    co-contraction law holds the mean pressure within 5 % of P_c, the paper's law lets it
    drift further; the PID settles sooner and dips less (docs/pid.md)."""
    _, out = quick
    s = _summary(out)
    config = load_config(EMULATED_CONFIG)
    p_c = config.control.common_mode_pa
    for r in s["fig5b"] + s["table_check"]:
        c = _control(out / r["log"])
        assert r["dip_m"] == pytest.approx(_dip(c), rel=1e-12, abs=1e-15)
        assert r["dip_m"] >= 0 and r["dip_window_s"] == DIP_WINDOW_S
    for m in QUICK_LOADS_G:
        es, pid, co = (_row(s, m, c) for c in ("energy_shaping", "pid", "cocontraction"))
        assert es["dip_m"] > 0.5e-3                  # the load hung, before the law reacts
        assert pid["dip_m"] < es["dip_m"] / 4
        assert pid["settled"] and co["settled"]
        assert pid["settling_s"] < es["settling_s"]
        assert co["max_error_m"] <= BAND_M and pid["max_error_m"] <= BAND_M

    rows = {(r["controller"], r["load_g"]): r for r in s["common_mode"]}
    for r in s["common_mode"]:
        assert {"controller", "load_g", "setpoint_pa", "drift_pa", "quantity"} <= set(r)
        assert r["log"] in {f["log"] for f in s["fig6"]}
        assert r["quantity"] == "mean" and r["settled"]
        expected = _mean_pressure_drift(out / r["log"], r["setpoint_pa"])
        assert r["drift_pa"] == pytest.approx(expected, rel=1e-9)
    for m in QUICK_LOADS_G:
        co, es, pid = (rows[(c, m)] for c in ("cocontraction", "energy_shaping", "pid"))
        assert co["setpoint_pa"] == p_c and co["law"] == "cocontraction"
        assert es["setpoint_pa"] is None and es["law"] == "shipped"
        assert pid["setpoint_pa"] is None
        assert co["drift_pa"] <= 0.05 * p_c
        assert es["drift_pa"] > 2 * co["drift_pa"]

    # The paper's law tuned on the sampled loop (issue 13 item 3): the goals at every load.
    stiff = s["stiffened"]
    assert stiff["k_p"] > 16 * stiff["base_gains"]["k_p"] and 0 < stiff["k_U"] < 1
    assert stiff["base_k_U"] == config.control.k_U and stiff["load_g"] == max(QUICK_LOADS_G)
    for m in QUICK_LOADS_G:
        fast = _row(s, m, "stiffened")
        assert fast["settled"] and fast["settling_s"] <= 2.0
        assert fast["dip_m"] <= 0.5e-3 and fast["max_error_m"] <= BAND_M
        log = json.loads((out / fast["log"]).with_suffix(".json").read_text())
        control = log["metadata"]["config"]["control"]
        assert control["gains"]["k_p"] == stiff["k_p"] and control["k_U"] == stiff["k_U"]
    assert not s["problems"]  # one set-up: only the tuning differs, by design

    md = (out / "summary.md").read_text()
    assert "## The controllers side by side" in md
    assert "the stiffened tuning (`bellowpair tuning --stiffen`" in md
    co = _row(s, 100.0, "cocontraction")
    assert (f"| 100 | cocontraction | {co['settling_s']:.1f} ({co['settling_wide_s']:.1f}) | "
            f"{co['dip_m'] * 1e3:.3f} | "
            f"{co['max_error_m'] * 1e3:.4f} |") in md
    r = rows[("cocontraction", 50.0)]
    assert f"| cocontraction | 50 | mean | {p_c:.0f} | " in md
    assert f"| {r['drift_pa']:.0f} |" in md


@pytest.mark.slow
def test_old_logs_without_the_new_runs_still_summarise(quick, tmp_path):
    """A folder of the runs before the comparison (energy shaping and the open loop, no PID
    tuning, no law in the sidecars): the summary is complete, with the rows it has."""
    _, src = quick
    out = tmp_path / "old"
    shutil.copytree(src, out)
    old = [r.name for r in plan_runs(ExperimentPlan.quick(
        loads_g=QUICK_LOADS_G, controllers=("energy_shaping", "open_loop"),
        fig6_controllers=("energy_shaping",)))]
    for csv_path in (out / "logs").glob("*.csv"):
        if csv_path.stem not in old + ["calibration"]:
            csv_path.unlink()
            csv_path.with_suffix(".json").unlink()
            continue
        side = csv_path.with_suffix(".json")
        doc = json.loads(side.read_text())
        doc["metadata"].pop("controller_details", None)
        side.write_text(json.dumps(doc))
    (out / "pid.json").unlink()
    plan = json.loads((out / "plan.json").read_text())
    plan["runs"] = old
    (out / "plan.json").write_text(json.dumps(plan))

    s = summarize(out)
    assert s["complete"], s["problems"]
    assert s["format_version"] == 1 and s["pid_tuning"] is None
    assert {r["controller"] for r in s["fig5b"]} == {"energy_shaping", "open_loop"}
    assert [(r["controller"], r["law"], r["setpoint_pa"]) for r in s["common_mode"]] == [
        ("energy_shaping", "shipped", None)] * len(QUICK_LOADS_G)
    assert all(v is True for v in s["claims"].values()), s["claims"]
    assert _row(s, 100.0, "energy_shaping") == _row(_summary(src), 100.0, "energy_shaping")


def test_the_dip_is_the_fall_below_the_start_within_5_s(tmp_path):
    """On a synthetic log: the mass hung at t = 0 pulls the payload 0.8 mm below where it
    started, then it climbs to x* = 0.5 mm; a later fall (at 8 s) is not the dip, and
    neither is the 0.5 mm step (min(x - x*) would be -1.3 mm)."""
    from runlog_helpers import DT_S, write_log

    from bellowpair.firmware_host.analysis.summary import dip

    t = np.arange(int(12.0 / DT_S)) * DT_S
    x = np.where(t <= 1.0, 0.2e-3 - 0.8e-3 * t,                 # falls to -0.6 mm by 1 s,
                 np.where(t <= 2.0, -0.6e-3,                     # held there,
                          -0.6e-3 + 1.3e-3 * (1 - np.exp(-(t - 2.0)))))  # climbs to 0.7 mm
    x[(t > 8.0) & (t < 8.5)] = -1.5e-3
    x_star = np.full(t.size, 0.7e-3)
    write_log(tmp_path / "dip.csv", t, x, x_star, np.random.default_rng(1))
    data = read_log(tmp_path / "dip.csv")
    assert "phase" not in data.columns                     # the whole log is control
    assert dip(data) == pytest.approx(0.8e-3, rel=1e-9)
    assert np.min((x - x_star)[t <= 5.0]) == pytest.approx(-1.3e-3)   # not the dip
    assert dip(data, window_s=10.0) == pytest.approx(1.7e-3, rel=1e-9)
    # Rising from the start: no dip.
    write_log(tmp_path / "up.csv", t, 0.5e-3 * (1 - np.exp(-t)), x_star,
              np.random.default_rng(2))
    assert dip(read_log(tmp_path / "up.csv")) == 0.0


def test_summarize_refuses_a_folder_without_experiment_logs(tmp_path):
    with pytest.raises(ExperimentError, match=r"no experiment logs in .*logs \(run "
                                              r"run_experiments"):
        summarize(tmp_path)


# ============================================================ calibration


def _table_is_monotone(table: OpenLoopTable) -> None:
    xs = np.linspace(*table.range_m, 401)
    p1, p2 = np.array([table(float(x)) for x in xs]).T
    assert np.all(np.diff(table.x_m) > 0)
    assert np.all(np.diff(p1) <= 0) and np.all(np.diff(p2) >= 0)
    for x, a, b in zip(table.x_m, table.p1_m, table.p2_m):
        assert table(x) == (a, b)                   # through the measured points


SWEEP = dict(d_max_m=0.6e-3, n_per_side=2, dwell_s=2.0, ramp_s=0.5)


@pytest.fixture(scope="module")
def free(tmp_path_factory, config):
    """One unloaded in-process calibration (about 2 s)."""
    out = tmp_path_factory.mktemp("calibration") / "table.json"
    return calibrate(config, out, rig=EmulatedRig(seed=3), **SWEEP)


def test_calibrate_writes_a_table_that_loads_and_round_trips(free):
    result, out = free, free.table_path
    assert result.status == "completed" and out.name == "table.json"
    assert result.log_path == out.with_name("table_calibration.csv")
    loaded = OpenLoopTable.load(out)
    assert loaded == result.table
    assert out.read_text() == loaded.to_json()      # byte for byte
    _table_is_monotone(loaded)
    lo, hi = loaded.range_m
    assert lo < 0 < hi                              # both sides of the start
    prov = loaded.provenance
    assert prov["source_log_sha256"] == _sha256(result.log_path)
    assert prov["load"] == EmulatedRig().load_description == "no load (emulated rig)"
    assert prov["sweep"]["levels_m"] == list(result.sweep.levels_m)
    assert prov["log_metadata"]["emulator"]["seed"] == 3
    assert prov["log_metadata"]["experiment"]["figure"] == "calibration"


def test_calibration_under_a_load_hangs_it(tmp_path, config, free):
    """The load of the factory pulls during the sweep: every level sits further towards -x
    than without it."""
    loaded = calibrate(config, tmp_path / "loaded.json",
                       rig=EmulatedRig(seed=3, load_g=100.0), **SWEEP)
    assert "100 g on the pulley" in loaded.table.provenance["load"]
    free_x = {v["d_m"]: v["x_median_m"] for v in free.table.provenance["visits"]}
    for v in loaded.table.provenance["visits"]:
        assert v["x_median_m"] < free_x[v["d_m"]] - 0.1e-3, v


def test_calibrate_refuses_bad_input_before_anything_moves(tmp_path, config):
    out = tmp_path / "t.json"
    with pytest.raises(ParameterError, match=r"d_max_m = -0.001 is not allowed: expected "
                                             r"> 0 m"):
        calibrate(config, out, d_max_m=-1e-3)
    with pytest.raises(ParameterError, match=r"n_per_side = 0 is not allowed"):
        calibrate(config, out, n_per_side=0)
    with pytest.raises(ParameterError, match=r"levels_m\[2\] = 0.001 is not allowed: "
                                             r"expected a level whose plunger 1 target .* "
                                             r"lies in plunger_range_m"):
        calibrate(config, out, d_max_m=2e-3)        # beyond the pre-filled plungers
    with pytest.raises(ParameterError, match=r"out_table = '.*t.csv' is not allowed: "
                                             r"expected a file name ending in .json"):
        calibrate(config, tmp_path / "t.csv")
    with pytest.raises(ParameterError, match=r"rig = 'emulator' is not allowed: expected a "
                                             r"rig factory"):
        calibrate(config, out, rig="emulator")
    with pytest.raises(ParameterError, match=r"config = .* is not allowed: expected a "
                                             r"RigConfig"):
        calibrate({"syringe": {}}, out)
    with pytest.raises(ParameterError, match=r"load_g = -50 is not allowed: expected a "
                                             r"mass >= 0 g"):
        EmulatedRig(load_g=-50)
    assert list(tmp_path.iterdir()) == []           # nothing written
    out.write_text("an earlier table\n")
    with pytest.raises(FileExistsError, match=r"t.json exists: pass overwrite=True"):
        calibrate(config, out)
    assert out.read_text() == "an earlier table\n"


@pytest.mark.slow
@pytest.mark.realtime  # EmulatedRig(realtime=True): the pty emulator
def test_calibrate_on_the_pty_emulator_in_real_time(tmp_path, config):
    """The same calibrate() on a Rig in real time, over real pseudo-terminals and pyserial:
    its table agrees with the in-process one of the same sweep."""
    short = load_config(EMULATED_CONFIG, {"control.start_hold_s": 0.3})
    sweep = dict(d_max_m=0.4e-3, n_per_side=1, dwell_s=1.0, ramp_s=0.25)
    real = calibrate(short, tmp_path / "pty.json",
                     rig=EmulatedRig(realtime=True, seed=4, stable_ms=150, boot_s=0.02),
                     **sweep)
    sim = calibrate(short, tmp_path / "sim.json", rig=EmulatedRig(seed=4), **sweep)
    meta = real.table.provenance["log_metadata"]["emulator"]
    assert meta["kind"] == "pty, real time"
    assert OpenLoopTable.load(real.table_path) == real.table
    real_x = {v["d_m"]: v["x_median_m"] for v in real.table.provenance["visits"]}
    for v in sim.table.provenance["visits"]:
        # Same plant and levels; medians of noisy (0.01 mm) samples, a step or two apart.
        assert real_x[v["d_m"]] == pytest.approx(v["x_median_m"], abs=0.02e-3), v


# ============================================================ the plan and the CLI


def test_the_plan_refuses_bad_options():
    with pytest.raises(ParameterError, match=r"seeds = \[1\] is not allowed: expected at "
                                             r"least two distinct seeds"):
        ExperimentPlan(seeds=(1,))
    with pytest.raises(ParameterError, match=r"seeds\[1\] = -2 is not allowed"):
        ExperimentPlan(seeds=(1, -2))
    with pytest.raises(ParameterError, match=r"loads_g\[0\] = -50 is not allowed: expected "
                                             r"a mass >= 0 g"):
        ExperimentPlan(loads_g=(-50,))
    with pytest.raises(ParameterError, match=r"loads_g = \[50.0, 50.0\] is not allowed"):
        ExperimentPlan(loads_g=(50, 50))
    with pytest.raises(ParameterError, match=r"after_s = 70 is not allowed: expected in "
                                             r"\[0, fig5_duration_s = 60.0\) s"):
        ExperimentPlan(after_s=70)
    with pytest.raises(ParameterError, match=r"fig6_duration_s = 30.0 is not allowed: "
                                             r"expected > the schedule's last breakpoint "
                                             r"\(40.0 s\)"):
        ExperimentPlan(fig6_duration_s=30)
    with pytest.raises(ParameterError, match=r"workers = 0 is not allowed: expected an "
                                             r"integer >= 1"):
        run_experiments("unused", quick=True, workers=0)
    with pytest.raises(ParameterError, match=r"controllers = \['energy_shaping', 'lqr'\] is "
                                             r"not allowed: expected at least one distinct"):
        ExperimentPlan(controllers=("energy_shaping", "lqr"))
    with pytest.raises(ParameterError, match=r"controllers = \[\] is not allowed"):
        ExperimentPlan(controllers=())
    with pytest.raises(ParameterError, match=r"fig6_controllers = \['pid', 'pid'\]"):
        ExperimentPlan(fig6_controllers=("pid", "pid"))
    plan = ExperimentPlan()
    runs = plan_runs(plan)
    # Fig. 5b: 3 loads x 5 controllers; the table check; 5 repetitions; Fig. 6: 3 x 4.
    assert len(runs) == 3 * 6 + 1 + 5 + 3 * 5 and len({r.name for r in runs}) == len(runs)
    assert {r.seed for r in runs if r.figure == "fig5a"} == {1, 2, 3, 4, 5}
    names = {r.name for r in runs}
    # The names of the runs before the comparison are kept (old logs still summarise).
    assert {"fig5b_energy_shaping_50g", "fig5b_open_loop_100g", "table_check_open_loop_0g",
            "fig6_50g", "fig6_100g"} <= names
    assert {"fig5b_pid_75g", "fig5b_floor_50g", "fig6_cocontraction_50g",
            "fig6_pid_100g", "fig6_floor_75g"} <= names
    assert not any(r.figure == "fig6" and r.controller == "open_loop" for r in runs)
    # A subset without the open loop has no table check.
    sub = plan_runs(ExperimentPlan(loads_g=(50,), controllers=("pid",), fig6_controllers=()))
    assert [r.name for r in sub if r.figure != "fig5a"] == ["fig5b_pid_50g"]


def test_run_experiments_refuses_other_gains(config, tmp_path):
    import dataclasses

    from bellowpair.model import GAIN_PRESETS

    other = dataclasses.replace(config, control=dataclasses.replace(
        config.control, gains=GAIN_PRESETS["simulation"], gains_preset="simulation"))
    with pytest.raises(ParameterError, match=r"control.gains = .*'k_p': 1.0.* is not "
                                             r"allowed: expected the experiment gains k_p = "
                                             r"4, k_m = 4, k_i = 10, alpha = 10"):
        run_experiments(tmp_path, quick=True, config=other)
    assert list(tmp_path.iterdir()) == []


def test_calibrate_cli_writes_a_table_and_names_bad_options(tmp_path, capsys):
    parser = add_calibrate_arguments(argparse.ArgumentParser())
    out = tmp_path / "cli.json"
    argv = ["--out", str(out), "--d-max-mm", "0.6", "--levels-per-side", "2", "--dwell-s",
            "2", "--ramp-s", "0.5", "--seed", "3"]
    assert run_calibrate(parser.parse_args(argv)) == 0
    assert f"wrote {out}" in capsys.readouterr().out
    _table_is_monotone(OpenLoopTable.load(out))

    assert run_calibrate(parser.parse_args(argv)) == 2       # no --overwrite
    assert "cli.json exists: pass overwrite=True (--overwrite)" in capsys.readouterr().err
    assert run_calibrate(parser.parse_args(argv + ["--d-max-mm", "-1"])) == 2
    assert "--d-max-mm = -1.0 is not allowed: expected > 0 mm" in capsys.readouterr().err
    assert run_calibrate(parser.parse_args(argv + ["--set", "control.k_U=-1"])) == 2
    assert "control.k_U" in capsys.readouterr().err
    # On hardware, pumps that are not there: a clear message, exit 1, no table.
    assert run_calibrate(parser.parse_args([
        "--out", str(tmp_path / "hw.json"), "--rig", "hardware",
        "--set", "pumps.LHS.port=/dev/bellowpair-no-such-port-1",
        "--set", "pumps.RHS.port=/dev/bellowpair-no-such-port-2"])) == 1
    err = capsys.readouterr().err
    assert "discovery failed: no port answered key(s) LHS, RHS" in err
    assert "bellowpair-no-such-port-1: cannot open the port" in err
    assert not (tmp_path / "hw.json").exists()


def test_experiments_cli_names_bad_options(tmp_path, capsys):
    parser = add_experiments_arguments(argparse.ArgumentParser())
    assert run_experiments_cli(parser.parse_args(["--out", str(tmp_path), "--seeds",
                                                  "1,x"])) == 2
    assert "--seeds = '1,x' is not allowed: expected comma-separated integers" in \
        capsys.readouterr().err
    assert run_experiments_cli(parser.parse_args(["--out", str(tmp_path), "--seeds",
                                                  "7"])) == 2
    assert "seeds = [7] is not allowed: expected at least two distinct seeds" in \
        capsys.readouterr().err
    assert run_experiments_cli(parser.parse_args(["--out", str(tmp_path), "--load-g",
                                                  "-5"])) == 2
    assert "loads_g[0] = -5.0 is not allowed" in capsys.readouterr().err
    assert run_experiments_cli(parser.parse_args(["--out", str(tmp_path), "--controllers",
                                                  "pid,lqr"])) == 2
    assert "controllers = ['pid', 'lqr'] is not allowed: expected at least one distinct " \
        "controller name(s) of energy_shaping, open_loop, pid, cocontraction, floor" in \
        capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# ============================================================ any model: N pumps, any signs

from bellowpair.firmware_host.config import (EMULATED_SINGLE_CONFIG,  # noqa: E402
                                             EMULATED_THREE_CONFIG)
from bellowpair.firmware_host.openloop import OpenLoopController  # noqa: E402
from bellowpair.firmware_host.runlog import read_log  # noqa: E402
from bellowpair.firmware_host.schedule import SetpointSchedule  # noqa: E402
from bellowpair.model.modelfile import PAPER_MODEL  # noqa: E402

#: The other models' rigs build their own extension on demand (the C compiler) the first
#: time: not part of --fast.
ON_DEMAND = pytest.mark.subprocess
POSITION_SWEEP = dict(n_per_side=2, dwell_s=2.0, ramp_s=0.5)   # dx up to 0.8 mm (default)


def piston_pair_config(tmp_path):
    """The pair's emulated rig with the piston pair's model (A1 > 0 > A2, the paper's
    opposite signs) and its pumps keyed PSH, PUL."""
    text = EMULATED_CONFIG.read_text()
    for old, new in (("LHS", "PSH"), ("RHS", "PUL")):
        text = text.replace(f'key = "{old}"', f'key = "{new}"')
    model = (PAPER_MODEL.parent / "examples" / "piston_pair.toml").resolve()
    text = text.replace("\n[model]\n", f'\n[model]\nfile = "{model}"\n')
    path = tmp_path / "rig_piston_pair.toml"
    path.write_text(text)
    return load_config(path)


def _monotone_for_its_model(table: OpenLoopTable, n: int) -> None:
    assert table.n_actuators == n and len(table.directions) == n
    xs = np.linspace(*table.range_m, 401)
    values = np.array([table(float(x)) for x in xs]).T
    assert np.all(np.diff(table.x_m) > 0)
    for column, sign in zip(values, table.directions):
        assert np.all(sign * np.diff(column) >= 0)
    for i, x in enumerate(table.x_m):
        assert table(x) == tuple(col[i] for col in table.p_m)


def _start_m(table: OpenLoopTable) -> float:
    """Where the calibration found the payload at the pre-filled start (its dx = 0 levels)."""
    return float(np.mean([v["x_median_m"] for v in table.provenance["visits"]
                          if v["dx_m"] == 0.0]))


def _open_loop(config, table_path, x_star, tmp_path, *, seed, load_g=0.0):
    """One open-loop run on the in-process rig: the mean error from 4 s to 10 s, and where
    the payload sat at the start (the hold before control)."""
    log = tmp_path / f"ol_{seed}_{load_g:g}.csv"
    controller = OpenLoopController(OpenLoopTable.load(table_path, model=config.model))
    with EmulatedRig(seed=seed, load_g=load_g)(config) as rig:
        result = rig.run(log, controller=controller, duration_s=10.0,
                         schedule=SetpointSchedule.constant(x_star))
    assert result.status == "completed", result.message
    data = read_log(log)
    phase, t, x = (np.asarray(data[c]) for c in ("phase", "t", "x"))
    window = (phase == "control") & (t >= 4.0)
    return float(np.mean(x[window] - x_star)), float(np.median(x[phase == "hold"]))


#: How far the unloaded open loop may miss (measured over 8 noise seeds in brackets):
#: three pistons 0.01 mm (<= 0.002 mm): the table's points carry the median's standard
#: error (~2 um), the start repeats within ~2 um, the plungers' whole steps are ~2 um of x,
#: the window's mean ~1 um.  The piston pair 0.1 mm (<= 0.075 mm): with unequal bores and
#: no spring its start after each run's pump calibration wanders by ~0.08 mm (the pressure
#: noise decides where in the 830-840 mbar band each pump stops, and a common pressure
#: pushes it), and an open loop cannot see that: its error is that shift, to 0.01 mm.
OPEN_LOOP_TOL_M = {"three_pistons": 0.01e-3, "piston_pair": 0.1e-3}


@ON_DEMAND
@pytest.mark.parametrize("case", ["three_pistons", "piston_pair"])
def test_calibrate_another_model_and_run_its_open_loop(case, tmp_path):
    """N = 3 and the piston pair's opposite signs: a position-level sweep on the in-process
    rig, its table monotone in the model's directions, and the open loop at a setpoint
    between two calibrated points (interpolated) within the tolerance above; under 50 g it
    drifts towards the load, as the pair's does."""
    config = (load_config(EMULATED_THREE_CONFIG) if case == "three_pistons"
              else piston_pair_config(tmp_path))
    result = calibrate(config, tmp_path / "table.json", rig=EmulatedRig(seed=3),
                       **POSITION_SWEEP)
    table = OpenLoopTable.load(result.table_path, model=config.model)
    assert table == result.table and result.sweep.kind == "position"
    assert table.model["name"] == case and table.model["sha256"] == config.model.sha256
    assert table.actuator_names == config.actuator_names
    _monotone_for_its_model(table, config.n_actuators)
    assert table.provenance["dropped"] == [] and len(table.x_m) == 5
    start = _start_m(table)
    lo, hi = table.range_m
    assert lo < start - 0.5e-3 and hi > start + 0.5e-3      # both sides of the start
    x_star = round(0.5 * (table.x_m[1] + table.x_m[2]), 6)
    for seed in (5, 6):                                      # not the calibration's seed
        error, held = _open_loop(config, result.table_path, x_star, tmp_path, seed=seed)
        assert abs(error - (held - start)) <= 0.01e-3, (seed, error, held, start)
        assert abs(error) <= OPEN_LOOP_TOL_M[case], (seed, error)
    loaded, held = _open_loop(config, result.table_path, x_star, tmp_path, seed=5, load_g=50.0)
    assert loaded - (held - start) < -0.04e-3                # the load's, uncorrected


@ON_DEMAND
def test_calibrate_one_piston_against_its_spring(tmp_path):
    """N = 1: the plunger's displacement sets the fluid's volume and the spring, the load and
    the fluid's compliance where the payload stops; the table records that (about two
    thirds of the nominal dx on this compliant rig), monotone, and the open loop holds a
    setpoint between its points."""
    config = load_config(EMULATED_SINGLE_CONFIG)
    result = calibrate(config, tmp_path / "one.json", rig=EmulatedRig(seed=3),
                       **POSITION_SWEEP)
    table = OpenLoopTable.load(result.table_path, model=config.model)
    _monotone_for_its_model(table, 1)
    assert table.directions == (1,) and table.actuator_names == ("PIS",)
    start = _start_m(table)
    moved = {v["dx_m"]: v["x_median_m"] - start for v in table.provenance["visits"]}
    assert 0.5 < moved[0.8e-3] / 0.8e-3 < 0.85 and 0.5 < moved[-0.8e-3] / -0.8e-3 < 0.85
    x_star = round(0.5 * (table.x_m[2] + table.x_m[3]), 6)
    error, held = _open_loop(config, result.table_path, x_star, tmp_path, seed=5)
    assert abs(error) <= 0.01e-3 and abs(error - (held - start)) <= 0.01e-3


def test_calibrate_refuses_the_other_kinds_maximum(tmp_path, config):
    with pytest.raises(ParameterError, match=r"^dx_max_m = 0.0005 is not allowed: expected "
                                             r"None with displacement levels"):
        calibrate(config, tmp_path / "t.json", dx_max_m=0.5e-3)
    three = load_config(EMULATED_THREE_CONFIG)
    with pytest.raises(ParameterError, match=r"^d_max_m = 0.0005 is not allowed: expected "
                                             r"None with position levels"):
        calibrate(three, tmp_path / "t.json", d_max_m=0.5e-3)
    with pytest.raises(ParameterError, match=r"^dx_max_m = -0.001 is not allowed: expected "
                                             r"> 0 m$"):
        calibrate(three, tmp_path / "t.json", dx_max_m=-1e-3)
    with pytest.raises(ParameterError, match=r"for the calibration sweep's displacement "
                                             r"levels \(d = p2 - p1\); the model three_pistons "
                                             r"has 3"):
        calibrate(three, tmp_path / "t.json", kind="displacement")
    assert list(tmp_path.iterdir()) == []


@ON_DEMAND
@pytest.mark.slow
def test_the_quick_experiments_run_on_three_pistons(tmp_path):
    """Section IV-B's figures on the three pistons' rig: its gains (k_p = 8), the paper's
    setpoints placed around its start; every run completes, energy shaping settles under
    both loads at Fig. 5's setpoint, and the open loop drifts with the load."""
    config = load_config(EMULATED_THREE_CONFIG)
    # The paper's two controllers only (the others' runs are the pair's fixture's; each adds
    # ~1.5 s here, in one process).
    summary = run_experiments(tmp_path, quick=True, loads_g=(50.0, 100.0), config=config,
                              controllers=("energy_shaping", "open_loop"),
                              fig6_controllers=("energy_shaping",), workers=1)
    assert summary["complete"], summary["problems"]
    placed = json.loads((tmp_path / "plan.json").read_text())["placement"]
    assert placed["model"] == "three_pistons" and placed["scale"] == 1.0
    table = OpenLoopTable.load(tmp_path / "openloop_table.json", model=config.model)
    assert placed["centre_m"] == round(_start_m(table), 4)
    assert placed["fig5_setpoint_m"] == round(placed["centre_m"] + 0.5e-3, 6)
    for m in (50.0, 100.0):
        es, ol = _row(summary, m, "energy_shaping"), _row(summary, m, "open_loop")
        assert es["x_star_m"] == ol["x_star_m"] == placed["fig5_setpoint_m"]
        assert es["settled"] and es["max_error_m"] <= BAND_M
        assert ol["mean_error_m"] < -0.04e-3 and abs(ol["mean_error_m"]) > es["max_error_m"]
    (check,) = summary["table_check"]
    assert abs(check["mean_error_m"]) <= 0.01e-3
    assert "Model three_pistons (not the paper's pair)" in (tmp_path / "summary.md").read_text()
