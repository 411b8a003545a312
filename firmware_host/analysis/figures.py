"""The figures of the experiments' summary (Figs. 5a, 5b and 6 on the emulator), drawn from
the summary :func:`~.summary.summarize` computes and the logs' control rows it read.

Each ``plot_*(s, control, path)`` takes the summary ``s``, ``control`` (log stem -> the
control-phase :class:`~bellowpair.firmware_host.runlog.RunLogData`) and the PNG to write
(Agg, no screen).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["plot_fig5a", "plot_fig5b", "plot_fig6"]

_M_TO_MM = 1e3
#: Fig. 5b's panels: the controller and its title.
_FIG5B_PANELS = (("energy_shaping", "(a) energy shaping"),
                 ("open_loop", "(b) open loop (lookup table)"))


def _figure(rows: int, cols: int, size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)  # explicit Agg canvas: no pyplot, no global backend switch
    return fig, fig.subplots(rows, cols, squeeze=False)


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=100)


def _stem(log_rel: str) -> str:
    return Path(log_rel).stem


def plot_fig5b(s: dict, control: dict, path: Path) -> None:
    """Fig. 5b: each controller's runs under every load, one panel per controller."""
    fig, axes = _figure(1, 2, (11.0, 4.5))
    for ax, (ctl, title) in zip(axes[0], _FIG5B_PANELS):
        drawn = False
        for r in s["fig5b"]:
            data = control.get(_stem(r["log"]))
            if r["controller"] != ctl or data is None:
                continue
            ax.plot(data["t"], np.asarray(data["x"]) * _M_TO_MM, lw=0.9,
                    label=f"{r['load_g']:g} g")
            if not drawn:
                ax.plot(data["t"], np.asarray(data["x_star"]) * _M_TO_MM, "k--", lw=1.0,
                        label="$x^*$")
                drawn = True
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel("position $x$ [mm]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.suptitle("Fig. 5b on the emulator: loads on the pulley from t = 0")
    _save(fig, path)


def plot_fig5a(s: dict, control: dict, path: Path) -> None:
    """Fig. 5a: the repetitions, and their standard deviation across runs over time."""
    a = s["fig5a"]
    fig, axes = _figure(2, 1, (8.0, 7.0))
    top, bottom = axes[0, 0], axes[1, 0]
    runs = [(r, control.get(_stem(r["log"]))) for r in a["per_run"]]
    runs = [(r, d) for r, d in runs if d is not None]
    for r, d in runs:
        top.plot(d["t"], np.asarray(d["x"]) * _M_TO_MM, lw=0.8, label=f"seed {r['seed']}")
    if runs:
        d0 = runs[0][1]
        top.plot(d0["t"], np.asarray(d0["x_star"]) * _M_TO_MM, "k--", lw=1.0, label="$x^*$")
    if len(runs) >= 2:
        t0 = np.asarray(runs[0][1]["t"])
        xs = np.vstack([np.interp(t0, np.asarray(d["t"]), np.asarray(d["x"]))
                        for _, d in runs])
        bottom.plot(t0, np.std(xs, axis=0) * _M_TO_MM, lw=0.8,
                    label="std across repetitions")
    if a.get("max_std_m") is not None:
        bottom.plot([a["max_std_at_s"]], [a["max_std_m"] * _M_TO_MM], "rv",
                    label=f"max after {a['after_s']:g} s: {a['max_std_m'] * _M_TO_MM:.4f} mm")
    for ax in (top, bottom):
        if a.get("after_s") is not None:
            ax.axvline(a["after_s"], color="tab:green", ls=":", lw=1.0,
                       label="statistics from")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        ax.set_xlabel("time $t$ [s]")
    top.set_ylabel("position $x$ [mm]")
    bottom.set_ylabel("std of $x$ across repetitions [mm]")
    top.set_title(f"(a) {a['repetitions']} repetitions, energy shaping, "
                  f"{a['load_g'] if a['load_g'] is not None else '-'} g", fontsize=10)
    fig.suptitle("Fig. 5a on the emulator: repeatability")
    _save(fig, path)


def plot_fig6(s: dict, control: dict, path: Path) -> None:
    """Fig. 6: the runs on setpoints on both sides of the start, every load."""
    fig, axes = _figure(1, 1, (9.0, 4.5))
    ax = axes[0, 0]
    drawn = False
    for r in s["fig6"]:
        d = control.get(_stem(r["log"]))
        if d is None:
            continue
        ax.plot(d["t"], np.asarray(d["x"]) * _M_TO_MM, lw=0.9, label=f"{r['load_g']:g} g")
        if not drawn:
            ax.plot(d["t"], np.asarray(d["x_star"]) * _M_TO_MM, "k--", lw=1.0, label="$x^*$")
            drawn = True
    ax.set_xlabel("time $t$ [s]")
    ax.set_ylabel("position $x$ [mm]")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    ax.set_title("Fig. 6 on the emulator: energy shaping, setpoints on both sides of the "
                 "start", fontsize=10)
    _save(fig, path)
