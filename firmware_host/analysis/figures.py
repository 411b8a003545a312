"""The figures of the experiments' summary (Figs. 5a, 5b and 6 on the emulator, and the
pressures' common mode of the Fig. 6 runs), drawn from the summary
:func:`~.summary.summarize` computes and the logs' control rows it read.

Each ``plot_*(s, control, path)`` takes the summary ``s``, ``control`` (log stem -> the
control-phase :class:`~bellowpair.firmware_host.runlog.RunLogData`) and the PNG to write
(Agg, no screen).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .common_mode import WINDOW_S, moving_average, common_mode
from .segments import setpoint_segments

__all__ = ["plot_fig5a", "plot_fig5b", "plot_fig6", "plot_common_mode"]

_M_TO_MM = 1e3
#: The panels' titles, by controller, in the figures' order (others follow, by name).
_TITLES = {"energy_shaping": "energy shaping (the paper's law)",
           "open_loop": "open loop (lookup table)",
           "pid": "PID (relay-tuned)",
           "cocontraction": "co-contraction: mean pressure at $P_c$",
           "floor": "co-contraction: smooth minimum at $P_{floor}$"}
_QUANTITY = {"mean": "mean pressure", "smooth_min": "smooth minimum of the pressures",
             "min": "lowest pressure"}


def agg_figure(size):
    """A matplotlib Figure of ``size`` [in] on an explicit Agg canvas: no pyplot, no global
    backend switch (a library must not change its caller's backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _figure(rows: int, cols: int, size):
    fig = agg_figure(size)
    return fig, fig.subplots(rows, cols, squeeze=False)


def save_png(fig, path, dpi: int = 100) -> Path:
    """Lay ``fig`` out and write it to ``path`` (PNG; its folder made); returns the path."""
    path = Path(path)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=dpi)
    return path



def _stem(log_rel: str) -> str:
    return Path(log_rel).stem


def _controllers(rows) -> list:
    """The controllers of ``rows``, in the panels' order."""
    names = {r["controller"] for r in rows}
    order = list(_TITLES)
    return sorted(names, key=lambda c: (order.index(c) if c in order else len(order), str(c)))


def _grid(n: int, panel=(5.5, 4.0)):
    """A figure of ``n`` panels (at most 3 a row); the axes in reading order, spare ones
    hidden."""
    cols = min(3, max(1, n)) if n != 4 else 2
    rows = max(1, -(-n // cols))
    fig, axes = _figure(rows, cols, (panel[0] * cols, panel[1] * rows))
    flat = list(axes.ravel())
    for ax in flat[n:]:
        ax.set_visible(False)
    return fig, flat[:n]


def _letter(k: int) -> str:
    return f"({chr(ord('a') + k)})"


def _position_panels(rows, control, fig, axes, lw=0.9):
    for k, (ax, ctl) in enumerate(zip(axes, _controllers(rows))):
        drawn = False
        for r in rows:
            data = control.get(_stem(r["log"]))
            if r["controller"] != ctl or data is None:
                continue
            ax.plot(data["t"], np.asarray(data["x"]) * _M_TO_MM, lw=lw,
                    label=f"{r['load_g']:g} g")
            if not drawn:
                ax.plot(data["t"], np.asarray(data["x_star"]) * _M_TO_MM, "k--", lw=1.0,
                        label="$x^*$")
                drawn = True
        ax.set_title(f"{_letter(k)} {_TITLES.get(ctl, ctl)}", fontsize=10)
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel("position $x$ [mm]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")


def plot_fig5b(s: dict, control: dict, path: Path) -> None:
    """Fig. 5b: each controller's runs under every load, one panel per controller (a grid,
    the same position scale in every panel)."""
    rows = s["fig5b"]
    fig, axes = _grid(max(1, len(_controllers(rows))))
    _position_panels(rows, control, fig, axes)
    _share_y(axes)
    fig.suptitle("Fig. 5b on the emulator: loads on the pulley from t = 0")
    save_png(fig, path)


def _share_y(axes) -> None:
    shown = [ax for ax in axes if ax.lines]
    if not shown:
        return
    lo = min(ax.get_ylim()[0] for ax in shown)
    hi = max(ax.get_ylim()[1] for ax in shown)
    for ax in shown:
        ax.set_ylim(lo, hi)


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
    save_png(fig, path)


def plot_fig6(s: dict, control: dict, path: Path) -> None:
    """Fig. 6: the runs on setpoints on both sides of the start, every load, one panel per
    controller."""
    rows = s["fig6"]
    fig, axes = _grid(max(1, len(_controllers(rows))), panel=(6.0, 4.0))
    _position_panels(rows, control, fig, axes)
    _share_y(axes)
    fig.suptitle("Fig. 6 on the emulator: setpoints on both sides of the start")
    save_png(fig, path)


def _averaged(data, quantity: str, width_pa) -> np.ndarray:
    """The common mode of a control-phase log, averaged over :data:`WINDOW_S` within each
    setpoint segment (as :func:`~.common_mode.common_mode_drift` averages it) [Pa]."""
    t = np.asarray(data["t"], dtype=float)
    value = common_mode(data, quantity, width_pa)
    out = np.empty_like(value)
    for seg in setpoint_segments(t, np.asarray(data["x_star"], dtype=float)):
        rows = slice(seg.first, seg.stop)
        out[rows] = moving_average(t[rows], value[rows], WINDOW_S)
    return out


def plot_common_mode(s: dict, control: dict, path: Path) -> None:
    """The pressures' common mode over time in each Fig. 6 run (``s["common_mode"]``), one
    panel per controller, each load a line: what the law holds (the mean pressure, or the
    smooth minimum for ``floor``), averaged over 1 s within each setpoint segment; dashed
    the law's setpoint, dotted (in the line's colour) the reference of a law without one
    (its value at the first settled instant)."""
    rows = s.get("common_mode") or []
    fig, axes = _grid(max(1, len(_controllers(rows))), panel=(6.0, 4.0))
    for k, (ax, ctl) in enumerate(zip(axes, _controllers(rows))):
        quantity, setpoint, width = None, None, None
        for r in rows:
            d = control.get(_stem(r["log"]))
            if r["controller"] != ctl or d is None:
                continue
            quantity, setpoint, width = r["quantity"], r["setpoint_pa"], r.get("width_pa")
            drift = "-" if r.get("drift_pa") is None else f"{r['drift_pa']:.0f} Pa"
            (line,) = ax.plot(d["t"], _averaged(d, quantity, width), lw=0.9,
                              label=f"{r['load_g']:g} g (drift {drift})")
            if setpoint is None and r.get("reference_pa") is not None:
                ax.axhline(r["reference_pa"], color=line.get_color(), ls=":", lw=0.9)
        if setpoint is not None:
            ax.axhline(setpoint, color="k", ls="--", lw=1.0,
                       label=f"setpoint {setpoint:g} Pa")
        what = _QUANTITY.get(quantity, quantity or "common mode")
        if quantity == "smooth_min" and width is not None:
            what += f" (w = {width:g} Pa)"
        ax.set_title(f"{_letter(k)} {_TITLES.get(ctl, ctl)}", fontsize=10)
        ax.set_xlabel("time $t$ [s]")
        ax.set_ylabel(f"{what} [Pa]", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    fig.suptitle(f"The pressures' common mode in the Fig. 6 runs ({WINDOW_S:g} s average, "
                 "gauge)")
    save_png(fig, path)
