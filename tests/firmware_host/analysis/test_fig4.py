"""firmware_host.analysis.fig4: the paper's Fig. 4 panels of a logged synthetic run carry
the logged series in their units, and the PNG is drawn."""


import numpy as np
import pytest

from bellowpair.firmware_host.analysis.fig4 import (FIG4_DPI, FIG4_SIZE_IN, fig4_series,
                                                    plot_fig4)
from bellowpair.firmware_host.analysis.segments import error_statistics
from bellowpair.firmware_host.runlog import read_log
from bellowpair.model.errors import ParameterError
from runlog_helpers import _step_run, png_size, step_log  # noqa: F401 (fixtures)


def test_fig4_panels_carry_the_logged_series_in_their_units(step_log, rng):
    path, t, x, x_star, _ = step_log
    data = read_log(path)
    stats = error_statistics(data)
    series = fig4_series(data, stats)
    assert np.array_equal(series.t_s, t) and series.xlabel == "time $t$ [s]"
    assert [p.letter for p in series.panels] == list("abcdef")
    units = [p.ylabel.split("[")[1] for p in series.panels]
    assert units == ["mm]", "N]", "kPa]", "kPa]", "steps]", "steps]"]
    a, b, c, d, e, f = series.panels
    np.testing.assert_allclose(a.lines[0].y, x * 1e3, rtol=1e-15)
    np.testing.assert_allclose(a.lines[1].y, x_star * 1e3, rtol=1e-15)
    assert [ln.role for ln in a.lines] == ["measured", "target"]
    assert np.array_equal(b.lines[0].y, data["F_tilde"]) and "estimate" in b.lines[0].label
    assert np.array_equal(b.lines[1].y, data["F_hat"])
    np.testing.assert_allclose(c.lines[0].y, data["P1"] / 1000, rtol=1e-15)
    np.testing.assert_allclose(d.lines[0].y, data["P2"] / 1000, rtol=1e-15)
    # cross-check against the raw frames: 0.1 mbar absolute, truncated (0.01 kPa steps)
    raw_kPa = (data["p1_raw_dmbar"] - 10132) / 100
    assert np.all((c.lines[0].y - raw_kPa >= 0) & (c.lines[0].y - raw_kPa < 0.01))
    assert np.array_equal(e.lines[0].y, data["steps1"])
    assert np.array_equal(e.lines[1].y, data["steps1_target"])
    assert np.array_equal(f.lines[1].y, data["steps2_target"])
    assert series.band_mm == pytest.approx(0.05, rel=1e-15)
    assert series.settled_at_s == (stats.segments[0].settled_at_s,)
    bare = fig4_series(data)
    assert bare.band_mm is None and bare.settled_at_s == ()


def test_plot_fig4_writes_a_png_of_the_expected_size(step_log, tmp_path):
    data = read_log(step_log[0])
    out = plot_fig4(data, tmp_path / "figs" / "fig4.png", stats=error_statistics(data),
                    title="1 mm step, 50 g")
    assert out == tmp_path / "figs" / "fig4.png"
    assert png_size(out) == (round(FIG4_SIZE_IN[0] * FIG4_DPI),
                              round(FIG4_SIZE_IN[1] * FIG4_DPI)) == (1000, 900)
    assert out.stat().st_size > 20_000  # six panels of curves, not a blank canvas
    with pytest.raises(ParameterError, match=r"plot output path = '.*fig4.pdf' .*ending in "
                                             r"\.png"):
        plot_fig4(data, tmp_path / "fig4.pdf")


def _log_of(path, n, t, x, x_star, rng):
    """The synthetic run as a log of ``n`` pumps: pump j's columns are pump 1's, scaled."""
    from bellowpair.firmware_host.runlog import RunLog
    from runlog_helpers import log_rows

    log = RunLog(path, n_actuators=n)
    for row in log_rows(t, x, x_star, rng):
        for j in range(1, n + 1):
            for name, base in ((f"P{j}", "P1"), (f"U{j}", "U1"), (f"steps{j}", "steps1"),
                               (f"steps{j}_target", "steps1_target"),
                               (f"p{j}_raw_dmbar", "p1_raw_dmbar"),
                               (f"millis{j}_ms", "millis1_ms")):
                row[name] = row[base] * j if name.startswith("P") else row[base]
        log.write({c: row[c] for c in log.columns})
    log.close("completed")
    return path


@pytest.mark.parametrize("n, size", [(3, (1000, 1200)), (1, (1000, 600))])
def test_fig4_of_n_pumps_has_a_pressure_and_a_stepper_panel_per_pump(step_log, tmp_path, rng,
                                                                      n, size):
    _, t, x, x_star, _ = step_log
    data = read_log(_log_of(tmp_path / "n.csv", n, t, x, x_star, rng))
    assert data.n_actuators == n
    series = fig4_series(data)
    assert [p.letter for p in series.panels] == list("abcdefgh"[:2 + 2 * n])
    pressures, steppers = series.panels[2:2 + n], series.panels[2 + n:]
    assert [p.title for p in pressures] == [f"pressure $P_{j}$" for j in range(1, n + 1)]
    for j, (p, s) in enumerate(zip(pressures, steppers), 1):
        np.testing.assert_allclose(p.lines[0].y, data[f"P{j}"] / 1000, rtol=1e-15)
        assert np.array_equal(s.lines[0].y, data[f"steps{j}"])
        assert np.array_equal(s.lines[1].y, data[f"steps{j}_target"])
    out = plot_fig4(data, tmp_path / "n.png")
    assert png_size(out) == size
