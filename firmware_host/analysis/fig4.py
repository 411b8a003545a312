"""The paper's Fig. 4 for one run log: the six panels (position, force estimate, the two
pressures, the two stepper positions) as data (:func:`fig4_series`) and as a PNG
(:func:`plot_fig4`), in mm, N, kPa and steps; optionally with the settling band and instants
of :func:`~.segments.error_statistics`.  A log of N pumps (:attr:`RunLogData.n_actuators`)
has one pressure panel and one stepper panel per actuator, ``2 + 2 N`` in all (the pair's
six, as in the paper).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bellowpair.firmware_host.runlog import RunLogData
from bellowpair.model.errors import ParameterError

from .segments import RunStatistics

__all__ = ["Fig4Line", "Fig4Panel", "Fig4Series", "fig4_series", "plot_fig4", "FIG4_SIZE_IN",
           "FIG4_DPI"]

#: Figure size [in] and resolution [dots/in] of :func:`plot_fig4`: a 1000 x 900 px PNG (for
#: the pair's three rows of panels; each further row adds a third of the height).
FIG4_SIZE_IN = (10.0, 9.0)
FIG4_DPI = 100

_M_TO_MM = 1e3
_PA_TO_KPA = 1e-3


@dataclass(frozen=True)
class Fig4Line:
    """One curve of a panel: ``label``, values ``y`` (shape ``(n,)``, in the panel's unit)
    and its ``role``: ``"measured"``, ``"target"`` (setpoint or commanded) or
    ``"secondary"``."""

    label: str
    y: np.ndarray
    role: str


@dataclass(frozen=True)
class Fig4Panel:
    """One panel: ``letter`` (``"a"``..``"f"``, the paper's, for the pair; on for more
    actuators), ``title``, ``ylabel`` (with the unit) and its ``lines``."""

    letter: str
    title: str
    ylabel: str
    lines: tuple


@dataclass(frozen=True)
class Fig4Series:
    """What :func:`plot_fig4` draws.

    Attributes
    ----------
    t_s : ndarray, shape (n,)
        The shared time axis [s].
    xlabel : str
    panels : tuple of Fig4Panel
        The paper's (a)-(f), in order.
    band_mm : float or None
        With statistics: the band drawn around ``x*`` in panel (a) [mm].
    settled_at_s : tuple of float
        With statistics: the segments' settling instants, marked in panel (a) [s].
    """

    t_s: np.ndarray
    xlabel: str
    panels: tuple
    band_mm: float | None
    settled_at_s: tuple


def _reference(data, column: str) -> str:
    """What the log says ``column`` (a pressure) is relative to: its unit's parenthesis
    (``"Pa (relative to the atmosphere, ...)"`` -> ``"relative to the atmosphere, ..."``)."""
    unit = data.units.get(column, "")
    inside = unit[unit.find("(") + 1:unit.rfind(")")] if "(" in unit else ""
    return inside or "relative"


def fig4_series(data: RunLogData, stats: RunStatistics | None = None) -> Fig4Series:
    """The data of the paper's Fig. 4 panels, in the units they are drawn in.

    Parameters
    ----------
    data : RunLogData
    stats : RunStatistics, optional
        Adds the settling band and instants to panel (a).

    Returns
    -------
    Fig4Series
        (a) ``x`` and ``x*`` [mm]; (b) the force estimate ``F_tilde`` (the paper's
        :math:`\\tilde F = \\hat F + \\beta`) and the observer state ``F_hat`` [N]; (c) ``P1``,
        (d) ``P2`` [kPa, relative to the reference the log's units name]; (e) ``steps1`` and
        ``steps1_target``, (f) ``steps2`` and ``steps2_target`` [steps].  For N pumps: the
        pressures ``P1 .. PN``, then the stepper positions ``steps1 .. stepsN``.
    """
    if not isinstance(data, RunLogData):
        raise ParameterError("fig4_series data", type(data).__name__,
                             "a RunLogData from read_log")
    if stats is not None and not isinstance(stats, RunStatistics):
        raise ParameterError("fig4_series stats", type(stats).__name__,
                             "a RunStatistics from error_statistics, or None")
    c = data.columns
    sides = range(1, data.n_actuators + 1)
    panels = [
        Fig4Panel("a", "position $x$", "$x$ [mm]", (
            Fig4Line("$x$ (measured)", c["x"] * _M_TO_MM, "measured"),
            Fig4Line("$x^*$ (setpoint)", c["x_star"] * _M_TO_MM, "target"))),
        Fig4Panel("b", r"force estimate $\tilde F$", "force [N]", (
            Fig4Line(r"$\tilde F = \hat F + \beta$ (estimate)", c["F_tilde"], "measured"),
            Fig4Line(r"$\hat F$ (observer state)", c["F_hat"], "secondary")))]
    for j in sides:
        panels.append(Fig4Panel("", f"pressure $P_{j}$", f"$P_{j}$ [kPa]", (
            Fig4Line(f"$P_{j}$ ({_reference(data, f'P{j}')})", c[f"P{j}"] * _PA_TO_KPA,
                     "measured"),)))
    for j in sides:
        panels.append(Fig4Panel("", f"stepper position $x_{{s{j}}}$",
                                f"$x_{{s{j}}}$ [steps]", (
            Fig4Line(f"steps{j} (position)", c[f"steps{j}"], "measured"),
            Fig4Line(f"steps{j}_target (command)", c[f"steps{j}_target"], "target"))))
    letters = "abcdefghijklmnopqrstuvwxyz"
    panels = tuple(Fig4Panel(letters[k] if k < len(letters) else str(k + 1), p.title,
                             p.ylabel, p.lines) for k, p in enumerate(panels))
    band_mm, settled = None, ()
    if stats is not None:
        band_mm = stats.band_m * _M_TO_MM
        settled = tuple(s.settled_at_s for s in stats.segments if s.settled)
    return Fig4Series(t_s=c["t"], xlabel="time $t$ [s]", panels=panels, band_mm=band_mm,
                      settled_at_s=settled)


_STYLE = {"measured": {"lw": 1.0}, "target": {"lw": 1.0, "ls": "--", "color": "k"},
          "secondary": {"lw": 0.8, "alpha": 0.6}}


def plot_fig4(data: RunLogData, out_png, *, stats: RunStatistics | None = None,
              title: str | None = None) -> Path:
    """Draw the paper's Fig. 4 panels of one run to a PNG (Agg, no screen).

    Parameters
    ----------
    data : RunLogData
    out_png : str or Path
        The PNG to write (suffix ``.png``); its folder is created.
    stats : RunStatistics, optional
        Draws ``x* +- band`` and the settling instants in panel (a).
    title : str, optional
        Default: the log's name and end reason.

    Returns
    -------
    Path
        ``out_png``: a :data:`FIG4_SIZE_IN` x :data:`FIG4_DPI` PNG (1000 x 900 px for the
        pair; ``1 + N`` rows of 300 px for N pumps).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out = Path(out_png)
    if out.suffix.lower() != ".png":
        raise ParameterError("plot output path", str(out_png), "a file name ending in .png")
    series = fig4_series(data, stats)
    rows = (len(series.panels) + 1) // 2
    width, height = FIG4_SIZE_IN
    fig = Figure(figsize=(width, height * rows / 3), dpi=FIG4_DPI)
    FigureCanvasAgg(fig)  # explicit Agg canvas: no pyplot, no global backend switch
    axes = fig.subplots(rows, 2, sharex=True, squeeze=False)
    t = series.t_s
    for ax in list(axes.flat)[len(series.panels):]:
        ax.set_visible(False)
    for ax, panel in zip(axes.flat, series.panels):
        for line in panel.lines:
            ax.plot(t, line.y, label=line.label, **_STYLE[line.role])
        ax.set_title(f"({panel.letter}) {panel.title}", fontsize=10)
        ax.set_ylabel(panel.ylabel)
        ax.grid(True, alpha=0.3)
        if len(panel.lines) > 1:
            ax.legend(fontsize=7, loc="best")
    if series.band_mm is not None:
        ax = axes[0, 0]
        x_star_mm = series.panels[0].lines[1].y
        ax.fill_between(t, x_star_mm - series.band_mm, x_star_mm + series.band_mm,
                        color="tab:green", alpha=0.2, lw=0,
                        label=f"$x^* \\pm$ {series.band_mm:g} mm")
        for k, at in enumerate(series.settled_at_s):
            ax.axvline(at, color="tab:green", ls=":", lw=1.0,
                       label="settled" if k == 0 else None)
        ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel(series.xlabel)
    fig.suptitle(title if title is not None else
                 f"{data.path.name}: run {data.end_reason or 'not closed'} "
                 f"({data.n_rows} rows)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=FIG4_DPI)
    return out
