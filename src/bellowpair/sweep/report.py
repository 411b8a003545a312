"""``bellowpair sweep-report``: the figures and the summary of a sweep's results folder.

:func:`write_report` reads ``DIR/sweep.json`` (the spec the rows belong to) and the rows
(:func:`~bellowpair.sweep.engine.read_results`) and writes, into ``DIR/report`` by default:

``settling_map.png``
    Over two numeric axes of the spec (``--axes X,Y``; default the first two, in the spec's
    order): one marker per point, coloured by its settling time [s]; a point that ran to
    the end without settling is a grey ``x``, one that left the plant's envelope a red
    triangle, one whose integration stalled a purple square.  A grid is drawn on the
    indices of its values (ticks labelled with the values), the points of one cell (the
    other axes' values) spread over the cell so that none hides another; random sampling
    is drawn on the values themselves (a log scale where an axis spans a decade or more).
    Above :data:`MAX_SCATTER` points, an image of the settled fraction [1] per bin (a grid's
    cells, or :data:`BINS_2D` bins a side) replaces the markers.
``verified_region.png``
    Over the same axes: the simulated region (settled points, filled) and the verified
    region (points whose gains the tuning tool verifies, outlined) over it, the legend
    counting the four classes (verified & settled, verified & not settled, settled & not
    verified, neither).  Above :data:`MAX_SCATTER` points: the settled and the verified
    fraction per bin, side by side.
``error_distribution.png``
    (a) histograms of the final error ``|x - x*|`` [m] of the settled and of the
    not-settled points (a log axis where the positive values span more than two decades);
    (b) the histogram of the settling time [s] of the settled points.

With only one numeric axis (or one name given) the maps are 1-D, in bins of that axis
(a grid's values, or up to :data:`BINS_1D` bins of a random range): the settled fraction
and the median settling time per bin, and the four classes' fractions per bin as stacked
bars.  A spec without a numeric axis gets no maps.

``summary.md`` holds the spec's essentials, the counts and fractions, the percentiles
(:func:`bellowpair.stats.percentiles`, the package's one definition), the peak pressures,
the spec's and the model's hashes, and the figures as image links.

Points whose ``error`` is not empty did not run: they are counted, and left out of every
figure and percentile.  Every quantity is SI inside; the labels carry the units.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bellowpair.files import read_json, write_atomic
from bellowpair.model.errors import ParameterError

__all__ = ["write_report", "REPORT_DIR", "FIGURES", "MAX_SCATTER", "BINS_2D", "BINS_1D",
           "PERCENTILES"]

#: The report's folder inside the sweep folder, by default.
REPORT_DIR = "report"
#: The figures' file names, in the order :func:`write_report` returns them.
FIGURES = ("settling_map.png", "verified_region.png", "error_distribution.png")
#: Above this many points (that ran) the maps are binned images, not markers.
MAX_SCATTER = 20_000
#: Bins a side of a binned map of random sampling.
BINS_2D = 40
#: The most bins of a 1-D map of random sampling.
BINS_1D = 20
#: The percentiles the summary reports.
PERCENTILES = (0, 10, 50, 90, 100)
_AXES_OPTION = "sweep-report --axes"
_DPI = 120
_CELL = 0.7  # the share of a grid cell (in index units) that its points spread over
_OUTCOMES = ("settled", "not settled", "left envelope", "stalled")
_CLASSES = ("verified & settled", "verified & not settled", "settled & not verified",
            "neither")


# --- reading ----------------------------------------------------------------------------

def _read_record(sweep_dir: Path) -> dict:
    """``DIR/sweep.json`` as a dict with a ``spec`` holding ``axes``.

    Raises
    ------
    ParameterError
        Naming the folder: no readable, well-formed ``sweep.json`` in it.
    """
    from .engine import SPEC_FILE

    def refuse(allowed: str):
        return ParameterError("sweep-report DIR", str(sweep_dir),
                              f"a sweep folder (bellowpair sweep --out) with a readable "
                              f"{SPEC_FILE} ({allowed})")

    path = sweep_dir / SPEC_FILE
    if not path.is_file():
        raise refuse(f"{path} does not exist")
    record = read_json(path, SPEC_FILE, lambda _n, _v, allowed: refuse(f"expected {allowed}"))
    spec = record.get("spec") if isinstance(record, dict) else None
    axes = spec.get("axes") if isinstance(spec, dict) else None
    if not isinstance(axes, list) or not all(isinstance(a, dict) and "name" in a
                                             for a in axes):
        raise refuse("a JSON object with spec.axes, as bellowpair sweep writes it")
    return record


@dataclass(frozen=True)
class _Rows:
    """The columns a report needs, as numpy arrays (one entry per point in the folder).

    Attributes
    ----------
    axes : dict
        Axis name -> the points' values (float, or str for a choice axis).
    ok : ndarray of bool
        The point ran (its ``error`` is empty).
    settled, left, stalled, verified : ndarray of bool
    settling_s : ndarray of float
        [s], NaN where not settled.
    final_error_m : ndarray of float
        [m], NaN where the run stopped.
    peaks : dict
        Actuator number ``j`` -> ``peak_pressure_j_pa`` [Pa].
    verified_sampled : list
        True, False or None per point.
    model_hashes : tuple of str
        The distinct ``model_hash`` values.
    """

    axes: dict
    ok: np.ndarray
    settled: np.ndarray
    left: np.ndarray
    stalled: np.ndarray
    verified: np.ndarray
    settling_s: np.ndarray
    final_error_m: np.ndarray
    peaks: dict
    verified_sampled: list
    model_hashes: tuple

    @property
    def n(self) -> int:
        return int(self.ok.size)


def _rows(table, axis_names) -> _Rows:
    """:class:`_Rows` of a :func:`~bellowpair.sweep.engine.read_results` table."""
    def col(name, dtype=None):
        a = table.column(name).to_numpy(zero_copy_only=False)
        return a if dtype is None else np.asarray(a, dtype=dtype)

    def flag(name):
        return np.array([bool(v) for v in table.column(name).to_pylist()], dtype=bool)

    peak = re.compile(r"peak_pressure_(\d+)_pa\Z")
    peaks = {int(m.group(1)): col(name, float) for name in table.column_names
             if (m := peak.match(name))}
    errors = table.column("error").to_pylist()
    return _Rows(axes={name: col(name) for name in axis_names},
                 ok=np.array([not e for e in errors], dtype=bool),
                 settled=flag("settled"), left=flag("left_envelope"),
                 stalled=flag("stalled"), verified=flag("verified"),
                 settling_s=col("settling_s", float), final_error_m=col("final_error_m", float),
                 peaks=dict(sorted(peaks.items())),
                 verified_sampled=table.column("verified_sampled").to_pylist(),
                 model_hashes=tuple(sorted(set(table.column("model_hash").to_pylist()))))


def _outcomes(rows: _Rows) -> dict:
    """Outcome name (:data:`_OUTCOMES`) -> mask over the points that ran; one outcome each
    (leaving the envelope and stalling come before settling)."""
    left = rows.ok & rows.left
    stalled = rows.ok & rows.stalled & ~rows.left
    settled = rows.ok & rows.settled & ~rows.left & ~rows.stalled
    return {"settled": settled, "not settled": rows.ok & ~settled & ~left & ~stalled,
            "left envelope": left, "stalled": stalled}


def _classes(rows: _Rows) -> dict:
    """Class name (:data:`_CLASSES`) -> mask over the points that ran."""
    s, v = rows.settled & rows.ok, rows.verified & rows.ok
    return {"verified & settled": v & s, "verified & not settled": v & ~s & rows.ok,
            "settled & not verified": s & ~v, "neither": rows.ok & ~s & ~v}


# --- the axes of the maps ---------------------------------------------------------------

def _numeric_axes(spec: dict) -> list:
    """The spec's numeric axes (every kind but ``"choice"``), as dicts, in its order."""
    return [a for a in spec["axes"] if a.get("kind") != "choice"]


def _choose_axes(spec: dict, axes) -> tuple:
    """The names of the maps' axes: ``axes`` checked (one or two distinct numeric axes),
    or the spec's first two numeric axes (fewer if it has fewer).

    Raises
    ------
    ParameterError
        Naming ``sweep-report --axes``, the value and the numeric axes.
    """
    numeric = [a["name"] for a in _numeric_axes(spec)]
    if axes is None:
        return tuple(numeric[:2])
    names = tuple(a.strip() for a in axes.split(",")) if isinstance(axes, str) else tuple(axes)
    text = ",".join(str(n) for n in names)
    available = ", ".join(numeric) if numeric else "none"

    def refuse(why: str):
        return ParameterError(_AXES_OPTION, text, f"two different numeric axes of the sweep "
                              f"X,Y (its numeric axes: {available}); {why}")

    if not 1 <= len(names) <= 2:
        raise refuse(f"{len(names)} names given")
    for name in names:
        if name not in numeric:
            raise refuse(f"{name!r} is not one of them")
    if len(set(names)) != len(names):
        raise refuse(f"{names[0]!r} is named twice")
    return names


def _unit(axis: dict) -> str:
    """The unit of an axis' values, as a label writes it (``"1"`` for a pure number)."""
    from bellowpair.model.params import GAIN_UNITS

    from .spec import POINT_AXES

    if axis.get("kind") == "gain":
        return GAIN_UNITS.get(axis["name"], "1")
    if axis.get("kind") == "factor":
        return "1"
    return POINT_AXES.get(axis["name"], ((), "", ""))[2] or "1"


@dataclass(frozen=True)
class _MapAxis:
    """One axis of a map.

    Attributes
    ----------
    name, label : str
        The axis' name, and its label with the unit.
    grid : bool
        Drawn on the indices of ``levels`` (a grid), else on the values.
    values : ndarray of float
        The points' values [the axis' unit].
    levels : ndarray of float
        A grid's distinct values, sorted; random: ``(low, high)``.
    log : bool
        A log scale (random only: a positive range spanning a decade or more).
    """

    name: str
    label: str
    grid: bool
    values: np.ndarray
    levels: np.ndarray
    log: bool

    def positions(self) -> np.ndarray:
        """Where the points go on the axis: a grid's indices, or the values."""
        if self.grid:
            return np.searchsorted(self.levels, self.values).astype(float)
        return self.values

    def edges(self, n_bins: int) -> np.ndarray:
        """The bins' edges, in :meth:`positions`' space."""
        if self.grid:
            return np.arange(self.levels.size + 1) - 0.5
        low, high = self.levels
        return np.geomspace(low, high, n_bins + 1) if self.log else np.linspace(low, high,
                                                                                n_bins + 1)

    def style(self, ax, which: str) -> None:
        """Label the axis ``which`` (``"x"`` or ``"y"``) of ``ax``; a grid's ticks name its
        values."""
        getattr(ax, f"set_{which}label")(self.label)
        if self.grid:
            ticks = np.arange(self.levels.size)
            getattr(ax, f"set_{which}ticks")(ticks, [f"{v:g}" for v in self.levels])
            getattr(ax, f"set_{which}lim")(-0.5, self.levels.size - 0.5)
        elif self.log:
            from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

            getattr(ax, f"set_{which}scale")("log")
            axis = ax.xaxis if which == "x" else ax.yaxis
            axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            axis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
            axis.set_minor_formatter(NullFormatter())


def _map_axis(axis: dict, sampling: str, values) -> _MapAxis:
    """The :class:`_MapAxis` of a spec's axis and the points' values on it."""
    values = np.asarray(values, dtype=float)
    grid = sampling == "grid"
    levels = np.unique(np.asarray(axis["values"], dtype=float))
    low, high = float(levels[0]), float(levels[-1])
    log = not grid and low > 0 and high / low >= 10
    return _MapAxis(name=axis["name"], label=f"{axis['name']} [{_unit(axis)}]", grid=grid,
                    values=values, levels=levels if grid else np.array([low, high]), log=log)


def _spread(xa: _MapAxis, ya: _MapAxis) -> tuple:
    """The markers' positions ``(x, y)``: random sampling at the values; a grid's points
    spread over their cell in a small square lattice, so that the points of one cell (the
    other axes' values) do not hide one another."""
    x, y = xa.positions(), ya.positions()
    if not (xa.grid and ya.grid) or x.size == 0:
        return x, y
    cell = x.astype(np.int64) * (ya.levels.size + 1) + y.astype(np.int64)
    order = np.argsort(cell, kind="stable")
    _, first, count = np.unique(cell[order], return_index=True, return_counts=True)
    rank = np.empty(x.size, dtype=np.int64)
    rank[order] = np.arange(x.size) - np.repeat(first, count)
    cols = np.ceil(np.sqrt(count)).astype(np.int64)
    side, lines = np.empty(x.size, dtype=np.int64), np.empty(x.size, dtype=np.int64)
    side[order] = np.repeat(cols, count)
    lines[order] = np.repeat(-(-count // cols), count)
    dx = ((rank % side + 0.5) / side - 0.5) * _CELL
    dy = ((rank // side + 0.5) / lines - 0.5) * _CELL
    return x + np.where(side > 1, dx, 0.0), y + np.where(side > 1, dy, 0.0)


# --- the 2-D maps -----------------------------------------------------------------------

def _binned(ax, fig, xa: _MapAxis, ya: _MapAxis, mask, weight, label: str) -> None:
    """An image of ``weight``'s fraction of the points ``mask`` per bin [1] (blank bins
    without points), with a colour bar ``label``."""
    ex, ey = xa.edges(BINS_2D), ya.edges(BINS_2D)
    x, y = xa.positions()[mask], ya.positions()[mask]
    total, _, _ = np.histogram2d(x, y, bins=[ex, ey])
    hits, _, _ = np.histogram2d(x, y, bins=[ex, ey], weights=weight[mask].astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.ma.masked_where(total == 0, hits / total)
    mesh = ax.pcolormesh(ex, ey, frac.T, cmap="viridis", vmin=0.0, vmax=1.0)
    fig.colorbar(mesh, ax=ax, label=label)
    xa.style(ax, "x")
    ya.style(ax, "y")


def _settling_scatter(ax, fig, xa, ya, rows: _Rows) -> None:
    """One marker per point: settled ones coloured by the settling time, the others by
    outcome, the legend counting each outcome."""
    x, y = _spread(xa, ya)
    out = _outcomes(rows)
    s = out["settled"]
    size = 36 if rows.n <= 500 else 10
    if s.any():
        sc = ax.scatter(x[s], y[s], c=rows.settling_s[s], cmap="viridis", s=size,
                        label=f"settled ({int(s.sum())}; colour: settling time)")
        fig.colorbar(sc, ax=ax, label="settling time [s]")
    styles = {"not settled": dict(marker="x", color="0.55"),
              "left envelope": dict(marker="^", color="tab:red"),
              "stalled": dict(marker="s", color="tab:purple")}
    for name, style in styles.items():
        m = out[name]
        if m.any():
            ax.scatter(x[m], y[m], s=size, label=f"{name} ({int(m.sum())})", **style)
    xa.style(ax, "x")
    ya.style(ax, "y")
    ax.legend(fontsize=8, loc="best", framealpha=0.8)


def _verified_scatter(ax, xa, ya, rows: _Rows) -> None:
    """Settled points filled, verified points outlined over them, the legend counting the
    four classes."""
    x, y = _spread(xa, ya)
    cls = _classes(rows)
    big, small = (70, 36) if rows.n <= 500 else (22, 10)
    styles = {"neither": dict(s=small / 3, marker="o", color="0.7"),
              "settled & not verified": dict(s=small, marker="o", color="tab:blue"),
              "verified & settled": dict(s=small, marker="o", color="tab:blue"),
              "verified & not settled": dict(s=small / 3, marker="o", color="0.7")}
    for name in ("neither", "settled & not verified", "verified & settled",
                 "verified & not settled"):
        m = cls[name]
        label = f"{name} ({int(m.sum())})"
        ax.scatter(x[m], y[m], label=None if name.startswith("verified") else label,
                   **styles[name])
        if name.startswith("verified"):
            ring = "black" if name == "verified & settled" else "tab:orange"
            ax.scatter(x[m], y[m], s=big, marker="o", facecolors="none", edgecolors=ring,
                       linewidths=1.2, label=label)
    xa.style(ax, "x")
    ya.style(ax, "y")
    ax.legend(fontsize=8, loc="best", framealpha=0.8,
              title="filled: settled; ring: verified", title_fontsize=8)


def _settling_map(path: Path, xa, ya, rows: _Rows) -> Path:
    """``settling_map.png`` over two axes (module docstring)."""
    from bellowpair.firmware_host.analysis.figures import agg_figure, save_png

    fig = agg_figure((7.5, 5.5))
    ax = fig.subplots()
    if int(rows.ok.sum()) > MAX_SCATTER:
        _binned(ax, fig, xa, ya, rows.ok, _outcomes(rows)["settled"], "settled fraction [1]")
        what = "Settled fraction per bin"
    else:
        _settling_scatter(ax, fig, xa, ya, rows)
        what = "Settling time"
    ax.set_title(_title(rows, what, (xa.name, ya.name)), fontsize=10)
    return save_png(fig, path, dpi=_DPI)


def _verified_map(path: Path, xa, ya, rows: _Rows, title: str) -> Path:
    """``verified_region.png`` over two axes (module docstring)."""
    from bellowpair.firmware_host.analysis.figures import agg_figure, save_png

    if int(rows.ok.sum()) > MAX_SCATTER:
        fig = agg_figure((13.0, 5.5))
        left, right = fig.subplots(1, 2)
        cls = _classes(rows)
        _binned(left, fig, xa, ya, rows.ok, rows.settled, "settled fraction [1]")
        _binned(right, fig, xa, ya, rows.ok, rows.verified, "verified fraction [1]")
        left.set_title("(a) simulated: settled", fontsize=10)
        right.set_title("(b) verified by the tuning tool", fontsize=10)
        counts = "; ".join(f"{k} {int(m.sum())}" for k, m in cls.items())
        fig.suptitle(f"{title}\n{counts}", fontsize=10)
    else:
        fig = agg_figure((7.5, 5.5))
        ax = fig.subplots()
        _verified_scatter(ax, xa, ya, rows)
        ax.set_title(title, fontsize=10)
    return save_png(fig, path, dpi=_DPI)


# --- the 1-D maps -----------------------------------------------------------------------

def _bins_1d(xa: _MapAxis, n_points: int) -> tuple:
    """``(bin index per point, tick labels)``: a grid's values, or up to :data:`BINS_1D`
    bins of a random range (about five points a bin at least), labelled by their centres."""
    if xa.grid:
        return xa.positions().astype(np.int64), [f"{v:g}" for v in xa.levels]
    n_bins = max(1, min(BINS_1D, n_points // 5))
    edges = xa.edges(n_bins)
    index = np.clip(np.searchsorted(edges, xa.values, side="right") - 1, 0, n_bins - 1)
    centres = np.sqrt(edges[:-1] * edges[1:]) if xa.log else 0.5 * (edges[:-1] + edges[1:])
    return index, [f"{c:.3g}" for c in centres]


def _style_1d(ax, xa: _MapAxis, labels: list) -> None:
    ax.set_xticks(np.arange(len(labels)), labels, rotation=45 if len(labels) > 8 else 0,
                  fontsize=8)
    ax.set_xlim(-0.5, len(labels) - 0.5)
    ax.set_xlabel(xa.label + ("" if xa.grid else " (bin centres)"))
    ax.grid(True, alpha=0.3)


def _settling_map_1d(path: Path, xa: _MapAxis, rows: _Rows, title: str) -> Path:
    """``settling_map.png`` against one axis: the settled fraction [1] and the median
    settling time [s] of the settled points, per bin."""
    from bellowpair.firmware_host.analysis.figures import agg_figure, save_png
    from bellowpair.stats import percentile

    index, labels = _bins_1d(xa, int(rows.ok.sum()))
    settled = _outcomes(rows)["settled"]
    frac, median = [], []
    for b in range(len(labels)):
        here = rows.ok & (index == b)
        n = int(here.sum())
        frac.append(settled[here].sum() / n if n else math.nan)
        m = percentile(rows.settling_s[here & settled], 50)
        median.append(math.nan if m is None else m)
    fig = agg_figure((7.5, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True)
    pos = np.arange(len(labels))
    top.plot(pos, frac, "o-", color="tab:blue")
    top.set_ylim(-0.05, 1.05)
    top.set_ylabel("settled fraction [1]")
    bottom.plot(pos, median, "o-", color="tab:green")
    bottom.set_ylabel("median settling time [s]")
    for ax in (top, bottom):
        _style_1d(ax, xa, labels)
    top.set_xlabel("")
    top.set_title(title, fontsize=10)
    return save_png(fig, path, dpi=_DPI)


def _verified_map_1d(path: Path, xa: _MapAxis, rows: _Rows, title: str) -> Path:
    """``verified_region.png`` against one axis: the four classes' fractions [1] per bin,
    stacked."""
    from bellowpair.firmware_host.analysis.figures import agg_figure, save_png

    index, labels = _bins_1d(xa, int(rows.ok.sum()))
    cls = _classes(rows)
    colours = {"verified & settled": "tab:blue", "verified & not settled": "tab:orange",
               "settled & not verified": "lightsteelblue", "neither": "0.75"}
    total = np.array([(rows.ok & (index == b)).sum() for b in range(len(labels))], float)
    fig = agg_figure((7.5, 5.0))
    ax = fig.subplots()
    pos, bottom = np.arange(len(labels)), np.zeros(len(labels))
    for name in _CLASSES:
        counts = np.array([(cls[name] & (index == b)).sum() for b in range(len(labels))])
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = np.where(total > 0, counts / total, 0.0)
        ax.bar(pos, frac, bottom=bottom, color=colours[name], width=0.8,
               label=f"{name} ({int(cls[name].sum())})")
        bottom += frac
    ax.set_ylim(0, 1.0)
    ax.set_ylabel("fraction of the bin's points [1]")
    _style_1d(ax, xa, labels)
    ax.legend(fontsize=8, loc="best", framealpha=0.8)
    ax.set_title(title, fontsize=10)
    return save_png(fig, path, dpi=_DPI)


# --- the distributions ------------------------------------------------------------------

def _error_bins(values: np.ndarray) -> tuple:
    """``(bins, log)`` for the final errors [m]: log-spaced where the positive values span
    more than two decades, else linear."""
    positive = values[values > 0]
    if positive.size >= 2 and positive.max() / positive.min() > 100:
        return np.geomspace(positive.min(), positive.max(), 31), True
    if values.size == 0:
        return np.linspace(0.0, 1.0, 31), False
    lo, hi = float(values.min()), float(values.max())
    return np.linspace(lo, hi if hi > lo else lo + 1e-12, 31), False


def _error_distribution(path: Path, rows: _Rows) -> Path:
    """``error_distribution.png``: (a) the final errors [m] of settled and not-settled points,
    (b) the settling times [s] of the settled points."""
    from matplotlib.ticker import MaxNLocator

    from bellowpair.firmware_host.analysis.figures import agg_figure, save_png

    settled = _outcomes(rows)["settled"]
    final = rows.final_error_m
    finite = rows.ok & np.isfinite(final)
    fig = agg_figure((11.0, 4.5))
    left, right = fig.subplots(1, 2)
    bins, log = _error_bins(final[finite])
    for name, mask, colour in (("settled", settled, "tab:blue"),
                               ("not settled", ~settled, "tab:red")):
        v = final[finite & mask]
        if log:
            v = v[v > 0]
        if v.size:
            left.hist(v, bins=bins, histtype="stepfilled", alpha=0.5, color=colour,
                      label=f"{name} ({v.size})")
    stopped = int((rows.ok & ~np.isfinite(final)).sum())
    if log:
        left.set_xscale("log")
    left.set_xlabel("final error |x - x*| [m]")
    left.set_ylabel("points")
    left.set_title(f"(a) final error ({stopped} runs stopped: no final error)", fontsize=10)
    t = rows.settling_s[settled & np.isfinite(rows.settling_s)]
    if t.size:
        right.hist(t, bins=30, color="tab:green", alpha=0.8, label=f"settled ({t.size})")
    else:
        right.text(0.5, 0.5, "no settled point", ha="center", va="center",
                   transform=right.transAxes)
    right.set_xlabel("settling time [s]")
    right.set_ylabel("points")
    right.set_title("(b) settling time of the settled points", fontsize=10)
    for ax in (left, right):
        ax.grid(True, alpha=0.3)
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    return save_png(fig, path, dpi=_DPI)


# --- the summary ------------------------------------------------------------------------

def _fraction(count: int, total: int) -> str:
    return f"{count / total:.3f}" if total else "-"


def _quantiles(values: np.ndarray, fmt: str) -> str:
    """A table row's cells: :data:`PERCENTILES` of the finite ``values``, or dashes."""
    from bellowpair.stats import percentiles

    v = values[np.isfinite(values)]
    out = percentiles(v, PERCENTILES)
    cells = ["-"] * len(PERCENTILES) if out is None else [format(q, fmt) for q in out]
    return f"{v.size} | " + " | ".join(cells)


def _axis_text(axis: dict, sampling: str) -> str:
    """An axis' values as the summary lists them."""
    values = list(axis.get("values", ()))
    if axis.get("kind") == "choice":
        return "choices " + ", ".join(str(v) for v in values)
    unit = _unit(axis)
    unit = "" if unit == "1" else f" {unit}"
    if sampling == "random":
        return f"range [{values[0]:g}, {values[-1]:g}]{unit}"
    shown = ", ".join(f"{v:g}" for v in values)
    if len(values) > 8:
        shown = f"{min(values):g} .. {max(values):g}"
    return f"{len(values)} values: {shown}{unit}"


def _text(value) -> str:
    """A spec's value as its TOML spells it (``true``, not ``True``)."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def _spec_lines(record: dict, rows: _Rows) -> list:
    spec = record["spec"]
    n_spec = spec.get("points")
    sha = str(record.get("spec_sha256"))[:12]
    lines = ["## Spec", "",
             f"- source: `{record.get('source')}`; spec sha256 `{sha}`",
             f"- run: {spec.get('run')}; sampling: {spec.get('sampling')}; points: {n_spec} "
             f"({rows.n} in the folder); seed: {spec.get('seed')}",
             f"- duration: {spec.get('duration_s')} s; setpoint x*: {spec.get('x_star_m')} m; "
             f"force: {spec.get('force')}; gains: {spec.get('gains')}; informed: "
             f"{_text(spec.get('informed'))}",
             f"- model: {spec.get('model') or 'the paper pair (built in)'}; model hash "
             f"`{spec.get('model_sha256')}`"]
    other = [h for h in rows.model_hashes if h != spec.get("model_sha256")]
    if other:
        lines.append(f"- **rows with another model hash**: {', '.join(h[:12] for h in other)}")
    if isinstance(n_spec, int) and rows.n < n_spec:
        lines.append(f"- **incomplete**: {rows.n} of {n_spec} points are in the folder "
                     "(run the same `bellowpair sweep` again to resume)")
    lines += ["- axes:"] + [f"  - `{a['name']}` ({a.get('kind')}): "
                            f"{_axis_text(a, spec.get('sampling'))}" for a in spec["axes"]]
    return lines


def _count_lines(rows: _Rows) -> list:
    n = rows.n
    ran = int(rows.ok.sum())
    counts = [("points", n), ("ran", ran), ("errors (did not run)", n - ran),
              ("settled", int((rows.ok & rows.settled).sum())),
              ("verified", int((rows.ok & rows.verified).sum())),
              ("left_envelope", int((rows.ok & rows.left).sum())),
              ("stalled", int((rows.ok & rows.stalled).sum()))]
    sampled = [v for v, ok in zip(rows.verified_sampled, rows.ok) if ok and v is not None]
    if sampled:
        counts.append(("verified_sampled", int(sum(bool(v) for v in sampled))))
    lines = ["## Counts", "", "Fractions of the points in the folder; the outcomes count the "
             "points that ran.", "", "| class | points | fraction |", "|---|---:|---:|"]
    lines += [f"| {name} | {c} | {_fraction(c, n)} |" for name, c in counts]
    return lines


def _class_lines(rows: _Rows, informed) -> list:
    cls = _classes(rows)
    n = rows.n
    lines = ["## Verified and settled", "", "| class | points | fraction |", "|---|---:|---:|"]
    lines += [f"| {name} | {int(m.sum())} | {_fraction(int(m.sum()), n)} |"
              for name, m in cls.items()]
    here = ("Here the controller is given each point's plant (informed = true), so the "
            "plant equals its model everywhere: such a point deserves a look (was the run "
            "long enough to settle?)." if informed else
            "Here the controller keeps the nominal model (informed = false): the plant "
            "equals it only where every factor is 1; elsewhere such a point measures the "
            "mismatch, not an error.")
    lines += ["",
              "- *verified & not settled*: the verdict is about the controller's model; such "
              "a point contradicts the theory only if the plant equals that model and the "
              f"run was long enough to settle. {here}",
              "- *settled & not verified*: expected: the verdict is sufficient, not "
              "necessary."]
    return lines


def _stat_lines(rows: _Rows) -> list:
    settled = _outcomes(rows)["settled"]
    head = " | ".join(f"p{q}" for q in PERCENTILES)
    rule = "|---|---:|" + "---:|" * len(PERCENTILES)
    lines = ["## Percentiles", "", f"| quantity | points | {head} |", rule,
             f"| settling time [s], settled | {_quantiles(rows.settling_s[settled], '.3f')} |",
             f"| final error [m], settled | "
             f"{_quantiles(rows.final_error_m[settled], '.3e')} |",
             f"| final error [m], all that ran | "
             f"{_quantiles(rows.final_error_m[rows.ok], '.3e')} |",
             "", "## Peak pressure", "", "The largest `max |P_j|` (gauge) over the points "
             "that ran.", "", "| actuator | max peak pressure [Pa] |", "|---|---:|"]
    for j, peak in rows.peaks.items():
        v = peak[rows.ok & np.isfinite(peak)]
        lines.append(f"| {j} | {float(v.max()):.1f} |" if v.size else f"| {j} | - |")
    return lines


def _summary(record: dict, rows: _Rows, axes: tuple, figures: list) -> str:
    """The text of ``summary.md``."""
    name = Path(str(record.get("source") or "sweep")).stem
    lines = [f"# Sweep report: {name}", ""] + _spec_lines(record, rows) + [""]
    lines += _count_lines(rows) + [""]
    lines += _class_lines(rows, record["spec"].get("informed")) + [""]
    lines += _stat_lines(rows) + ["", "## Figures", ""]
    if axes:
        lines += [f"Maps over {' and '.join(f'`{a}`' for a in axes)}; points with an error "
                  "are left out.", ""]
    else:
        lines += ["No numeric axis: no maps.", ""]
    lines += [f"![{p.stem.replace('_', ' ')}]({p.name})" for p in figures]
    return "\n".join(lines) + "\n"


# --- the report -------------------------------------------------------------------------

def _title(rows: _Rows, what: str, axes: tuple) -> str:
    ran = int(rows.ok.sum())
    return (f"{what} over {' and '.join(axes)}: {ran} points"
            + (f" ({rows.n - ran} with an error left out)" if ran < rows.n else ""))


def _maps(out: Path, record: dict, rows: _Rows, axes: tuple) -> list:
    """The two maps over ``axes`` (one or two names; none: no maps)."""
    if not axes:
        return []
    spec = record["spec"]
    by_name = {a["name"]: a for a in spec["axes"]}
    mapped = [_map_axis(by_name[a], spec.get("sampling"), rows.axes[a]) for a in axes]
    settle, verify = out / FIGURES[0], out / FIGURES[1]
    both = _title(rows, "Settled and verified", axes)
    if len(mapped) == 1:
        return [_settling_map_1d(settle, mapped[0], rows, _title(rows, "Settling", axes)),
                _verified_map_1d(verify, mapped[0], rows, both)]
    return [_settling_map(settle, *mapped, rows), _verified_map(verify, *mapped, rows, both)]


def write_report(sweep_dir, *, out_dir=None, axes=None) -> list:
    """Draw and summarise a sweep's results folder (module docstring).

    Parameters
    ----------
    sweep_dir : str or Path
        The folder ``bellowpair sweep --out`` wrote (``sweep.json``, ``points/``).
    out_dir : str or Path, optional
        Where the figures and ``summary.md`` go; default ``sweep_dir/report``.
    axes : sequence of str, or str, optional
        The maps' axes: two (or one) distinct numeric axes of the spec, or ``"X,Y"``;
        default the spec's first two numeric axes (one: 1-D maps; none: no maps).

    Returns
    -------
    list of Path
        The files written: the figures (:data:`FIGURES`, the maps only where there are
        axes), then ``summary.md``.

    Raises
    ------
    ParameterError
        No readable ``sweep.json`` or no chunks in ``sweep_dir`` (naming the folder);
        ``axes`` not numeric axes of the spec (naming ``sweep-report --axes``).
    """
    from .engine import read_results

    sweep_dir = Path(sweep_dir)
    record = _read_record(sweep_dir)
    names = _choose_axes(record["spec"], axes)
    out = Path(out_dir) if out_dir is not None else sweep_dir / REPORT_DIR
    table = read_results(sweep_dir)
    rows = _rows(table, [a["name"] for a in record["spec"]["axes"]])
    figures = _maps(out, record, rows, names)
    figures.append(_error_distribution(out / FIGURES[2], rows))
    summary = write_atomic(out / "summary.md", _summary(record, rows, names, figures))
    return figures + [summary]
