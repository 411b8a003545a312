"""bellowpair.cli.analysis: ``bellowpair plot`` on logged synthetic runs (statistics printed,
Fig. 4 written, a torn log noted, bad input refused with exit 2), and the ``calibrate`` and
``experiments`` glue (in tests/firmware_host/analysis/test_experiments.py, which runs them
on the emulator)."""

import argparse
import re

import pytest

from bellowpair.cli.analysis import add_plot_arguments, default_plot_path, run_plot
from bellowpair.firmware_host.schedule import SetpointSchedule
from runlog_helpers import _step_run, make_run, png_size, step_log, write_log  # noqa: F401


def _args(*argv):
    return add_plot_arguments(argparse.ArgumentParser(prog="bellowpair plot")).parse_args(
        [str(a) for a in argv])


def test_run_plot_prints_the_statistics_and_writes_the_png(step_log, capsys):
    path = step_log[0]
    args = _args(path)
    assert (args.band_mm, args.hold_s, args.after_s, args.out) == (0.05, 1.0, None, None)
    assert run_plot(args) == 0
    out = capsys.readouterr()
    png = default_plot_path(path)
    assert png == path.with_name("step_fig4.png") and png_size(png) == (1000, 900)
    assert out.err == ""
    lines = out.out.splitlines()
    t = step_log[1]
    assert lines[0] == (f"{path}: {t.size} rows, {t[-1] - t[0]:.3f} s, 1 setpoint "
                        "segment(s), end reason: completed")
    assert lines[1].startswith("error e = x - x* in mm")
    assert lines[-1] == f"wrote {png}"
    # the paper's fixed-instant rule, another band, an explicit output
    assert run_plot(_args(path, "--after-s", 20, "--band-mm", 0.1, "--out",
                          path.parent / "p.png")) == 0
    out = capsys.readouterr().out
    assert "|e| <= 0.1000 mm" in out and "statistics from 20 s after each segment's start" \
        in out
    assert png_size(path.parent / "p.png") == (1000, 900)


def test_run_plot_notes_a_torn_log(tmp_path, rng, capsys):
    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 3.0, rng)
    path = tmp_path / "torn.csv"
    write_log(path, t, x, x_star, rng, close=None)
    with open(path, "a") as f:
        f.write("3.1,0.00099")
    assert run_plot(_args(path)) == 0
    err = capsys.readouterr().err
    assert f"bellowpair plot: note: line {t.size + 2} is incomplete (11 characters" in err
    assert default_plot_path(path).is_file()


@pytest.mark.parametrize("argv, message", [
    (["{missing}"], r"^bellowpair plot: run log .*missing.csv: no such file"),
    (["{log}", "--band-mm", "0"], r"^bellowpair plot: --band-mm = 0.0 is not allowed: "
                                  r"expected > 0 mm"),
    (["{log}", "--band-mm", "nan"], r"^bellowpair plot: --band-mm = nan"),
    (["{log}", "--hold-s", "-1"], r"^bellowpair plot: --hold-s = -1.0"),
    (["{log}", "--after-s", "-2"], r"^bellowpair plot: --after-s = -2.0"),
    (["{log}", "--out", "{log}/x.png"], r"^bellowpair plot: cannot write the PNG: "),
    (["{log}", "--out", "fig.svg"], r"^bellowpair plot: plot output path = 'fig.svg'"),
])
def test_run_plot_bad_input_exits_2_with_a_message(step_log, capsys, argv, message):
    path = step_log[0]
    argv = [a.format(log=path, missing=path.parent / "missing.csv") for a in argv]
    assert run_plot(_args(*argv)) == 2
    out = capsys.readouterr()
    assert re.search(message, out.err), out.err
    assert not default_plot_path(path).exists()


def test_run_plot_reads_a_log_of_three_pumps(tmp_path, rng, capsys):
    from bellowpair.firmware_host.runlog import RunLog
    from runlog_helpers import log_rows

    t, x, x_star, _ = make_run(SetpointSchedule.constant(1e-3), 20.0, rng)
    path = tmp_path / "three.csv"
    log = RunLog(path, n_actuators=3)
    for row in log_rows(t, x, x_star, rng):
        row.update(P3=row["P2"], U3=row["U2"], steps3=row["steps2"],
                   steps3_target=row["steps2_target"], p3_raw_dmbar=row["p2_raw_dmbar"],
                   millis3_ms=row["millis2_ms"])
        log.write(row)
    log.close("completed")
    assert run_plot(_args(path)) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].startswith(f"{path}: {t.size} rows")
    assert png_size(default_plot_path(path)) == (1000, 1200)  # 8 panels: 3 P's, 3 steppers


# ---------------------------------------------------------------- calibrate: any model


def _calibrate_args(*argv):
    from bellowpair.cli.analysis import add_calibrate_arguments

    return add_calibrate_arguments(argparse.ArgumentParser(prog="bellowpair calibrate")) \
        .parse_args([str(a) for a in argv])


@pytest.mark.subprocess  # the three pistons' extension is built on demand (the C compiler)
def test_calibrate_cli_on_the_three_pistons_rig(tmp_path, capsys):
    from bellowpair.cli.analysis import run_calibrate
    from bellowpair.firmware_host.config import EMULATED_THREE_CONFIG, load_config
    from bellowpair.firmware_host.openloop import OpenLoopTable

    out = tmp_path / "three.json"
    assert run_calibrate(_calibrate_args(
        "--config", EMULATED_THREE_CONFIG, "--out", out, "--dx-max-mm", 0.6,
        "--levels-per-side", 2, "--dwell-s", 2, "--ramp-s", 0.5, "--seed", 3)) == 0
    printed = capsys.readouterr().out
    assert ("calibration sweep: 9 position levels (dx up to 0.6 mm) on three_pistons (3 "
            "pumps: AAA, BBB, CCC)") in printed
    assert f"wrote {out}" in printed
    config = load_config(EMULATED_THREE_CONFIG)
    table = OpenLoopTable.load(out, model=config.model)
    assert table.n_actuators == 3 and table.model["name"] == "three_pistons"
    assert max(abs(v["dx_m"]) for v in table.provenance["visits"]) == 0.6e-3


def test_calibrate_cli_refuses_the_other_kinds_maximum(tmp_path, capsys):
    from bellowpair.cli.analysis import run_calibrate
    from bellowpair.firmware_host.config import EMULATED_THREE_CONFIG

    out = tmp_path / "t.json"
    assert run_calibrate(_calibrate_args("--config", EMULATED_THREE_CONFIG, "--out", out,
                                         "--d-max-mm", 0.5)) == 2
    err = capsys.readouterr().err
    assert err == ("bellowpair calibrate: --d-max-mm = 0.5 is not allowed: expected no "
                   "--d-max-mm with position levels (the sweep of the model three_pistons: "
                   "pass --dx-max-mm, or --level displacement)\n")
    assert run_calibrate(_calibrate_args("--out", out, "--dx-max-mm", 0.5)) == 2
    assert "--dx-max-mm = 0.5 is not allowed: expected no --dx-max-mm with displacement " \
        "levels" in capsys.readouterr().err
    assert run_calibrate(_calibrate_args("--config", EMULATED_THREE_CONFIG, "--out", out,
                                         "--dx-max-mm", -1)) == 2
    assert "--dx-max-mm = -1.0 is not allowed: expected > 0 mm" in capsys.readouterr().err
    assert not out.exists()
