"""The fit's figure: measured against predicted position and pressures over the excitation,
the residuals, and a table of the estimates with their intervals (jointly 95 % for the
model's parameters; and the truth, for an emulated rig)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_fit"]


def plot_fit(experiments, config, result, path, *, truth: dict | None = None) -> Path:
    """Draw :func:`~.fit.simulate` of ``result`` against the first log of ``experiments``
    (every log's residuals), and the estimates' table, into ``path`` (PNG)."""
    from bellowpair.firmware_host.analysis.figures import agg_figure, save_png

    from .fit import fitted_readings, simulate

    values = {k: e.value for k, e in result.estimates.items()}
    exp = experiments[0]
    x, P, _ok = simulate(exp, config, values)
    n = exp.n_actuators
    fig = agg_figure((12, 3.0 * (n + 2)))
    grid = fig.add_gridspec(n + 2, 3)
    ax_x = fig.add_subplot(grid[0, :2])
    ax_x.plot(exp.t_s, exp.x_m * 1e3, ".", ms=2, color="0.5", label="measured")
    ax_x.plot(exp.t_s, x * 1e3, "-", lw=1, color="C0", label="model, identified")
    ax_x.set_ylabel("x [mm]")
    ax_x.legend(loc="upper left", fontsize=8)
    ax_x.set_title(f"{exp.path.name}: measured vs predicted (the plant of the model with the "
                   "estimates)", fontsize=9)
    axes = [ax_x]
    for j, pump in enumerate(exp.pumps):
        ax = fig.add_subplot(grid[1 + j, :2], sharex=ax_x)
        off = values[f"offset_{j + 1}"]
        ax.plot(pump.tick_s, pump.pressure_pa / 1e3, ".", ms=2, color="0.5",
                label="measured")
        ax.plot(pump.tick_s - values[f"delay_p_{j + 1}"], (P[j] + off) / 1e3, "-", lw=1,
                color=f"C{j + 1}", label="model")
        ax.set_ylabel(f"P{j + 1} [kPa]")
        ax.legend(loc="upper left", fontsize=8)
        axes.append(ax)
    ax_r = fig.add_subplot(grid[n + 1, :2], sharex=ax_x)
    ax_r.plot(exp.t_s, (exp.x_m - x) / result.noise["x_m"], ".", ms=1.5, label="x")
    for j, pump in enumerate(exp.pumps):
        keep = fitted_readings(exp, pump)
        r = (pump.pressure_pa[keep] - P[j][keep] - values[f"offset_{j + 1}"])
        ax_r.plot(pump.tick_s[keep], r / result.noise[f"P{j + 1}_pa"], ".", ms=1.5,
                  label=f"P{j + 1}")
    ax_r.set_ylabel("residual / noise [1]")
    ax_r.set_xlabel("t [s]")
    ax_r.legend(loc="upper left", fontsize=8, ncol=n + 1)
    for ax in axes:
        ax.tick_params(labelbottom=False)
    ax_t = fig.add_subplot(grid[:, 2])
    ax_t.axis("off")
    header = ["parameter", "estimate", "low", "high"] + (["true"] if truth else [])
    rows = []
    for e in result.estimates.values():
        row = [f"{e.name} [{e.unit}]", f"{e.value:.4g}", f"{e.ci_low:.4g}", f"{e.ci_high:.4g}"]
        if truth:
            t = truth.get(e.name)
            row.append("" if t is None else f"{t:.4g}")
        rows.append(row)
    table = ax_t.table(cellText=rows, colLabels=header, loc="upper center", cellLoc="left")
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    table.scale(1.0, 1.3)
    rms = "\n".join(f"rms {k}: {v:.3g} (noise {result.noise.get(k, float('nan')):.3g})"
                    for k, v in result.rms.items())
    ax_t.text(0.0, 0.02, f"intervals: {result.interval}\n{result.n_samples} samples, fit "
              f"{result.seconds:.1f} s\n{rms}", wrap=True,
              fontsize=7, va="bottom", transform=ax_t.transAxes)
    return save_png(fig, path, dpi=90)
