"""The open-loop baseline of Section IV-B (Fig. 5b): a lookup table from the setpoint ``x*``
to the two plunger positions, built from a calibration sweep that the tool runs itself.

The paper compares the energy-shaping controller with the authors' earlier open-loop
controller, "a lookup table from prescribed position x* to stepper positions, built by
characterising each actuator".  Here the table is made in three steps, on the rig or on the
emulator, through the same host loop (same logging, same safety) as every other controller:

1. :class:`SweepController` runs a staircase of differential plunger displacements
   ``d = p2 - p1`` (m; both plungers start at ``start_m``, so ``d = 0`` there), each reached
   along a ramp and held for a dwell, and declares which log rows are steady
   (:meth:`SweepController.level_at`, or the extra log columns
   :attr:`SweepController.log_columns`);
2. :func:`table_from_log` reads the run log, takes the median position of each level's
   steady rows, checks that ``x(d)`` is single-valued and strictly increasing, and builds an
   :class:`OpenLoopTable` with the sweep, the log's sha256 and the rig as provenance;
3. :class:`OpenLoopController` commands ``plunger_target_m = table(x*)`` every cycle.

Sign convention (Section II): filling actuator 2 (plunger 2 forward, more steps) moves the
payload towards +x, filling actuator 1 towards -x.  So along a table ``p2`` never falls and
``p1`` never rises as ``x`` increases.

Why the sweep does not split ``d`` symmetrically by default
-----------------------------------------------------------
Water is nearly incompressible and the bellows are inextensible, so each actuator's volume
is a function of ``x`` alone (eq. 3): a pair of plunger positions is consistent only if
``S (p_j - start_m) = V_j(x) - V_j(0)`` for both ``j`` at one ``x``.  ``V_1 + V_2`` is not
constant in ``x`` (it is largest at ``x = 0``), so the symmetric split ``p_{1,2} = start_m
-/+ d/2`` keeps too much fluid in the pair: with the paper's parameters (ID 27 mm syringes)
the plungers sit on average 13 steps (400 steps/mm) too far forward at ``x = 1 mm`` and 57
steps at 2 mm, and one step into a blocked actuator is about 18 bar with water.  On the
emulator's physics (``RigPhysics``), a symmetric ramp to ``d = 1 mm`` leaves 3.9 bar and
8.6 bar in the actuators even with a 100 times softer fluid (``Gamma0 = 2e7`` Pa) and lands
at ``x = 1.61 mm`` instead of 1.75 mm; with water it over-pressures (13 bar) before ``x =
0.25 mm``.  The default split ``"geometry"`` therefore moves the plungers along the nominal
model's consistent path: for a level ``d`` it solves ``D(x) = d`` with ``D(x) = (V_2(x) -
V_2(0) - V_1(x) + V_1(0)) / S`` (strictly increasing, since ``A_2 > 0 > A_1``) and sets
``p_j = start_m + (V_j(x) - V_j(0)) / S``; the same ramp then leaves a few 1e-4 bar.  The
model only chooses the path; the table records the *measured* ``x`` of each level, so a
plant that differs from the model is still characterised (the path then carries some
pressure, which the calibration log shows).  ``"symmetric"`` is kept for rigs whose tubing
is compliant enough, or for small sweeps.

Why piecewise-linear interpolation
----------------------------------
Between two calibrated points the table interpolates each plunger linearly in ``x``:

- it is monotone *in floating point*, not only in exact arithmetic (every operation of
  ``a + (b - a) t`` is a monotone function of ``x``, each segment is clipped to its end
  values and every point is returned exactly), so the loop can never see a plunger target
  step backwards, and the table passes through the measured points exactly;
- it never overshoots the measured values, which carry the tracker's noise (a cubic such as
  PCHIP is monotone too, but only in exact arithmetic, and it shapes the noise into
  curvature);
- its error is bounded, ``h^2/8 max|p''|`` for points ``h`` apart: with the paper's geometry
  (and exact points) at most 2.7 um of plunger travel (1.1 step at 400 steps/mm) within
  ``|x| <= 1 mm`` for points 0.5 mm apart, 0.7 um for 0.25 mm; out to ``|x| <= 3 mm``, where
  the volumes curve more, 13 um and 3.8 um.  The payload error that follows from the
  interpolated difference ``p2 - p1`` is at most 2.0 um and 0.6 um within 1 mm, 14 um and
  4.0 um within 3 mm, against the 0.043 mm maximum error the paper reports for the feedback
  controller.  Space the levels by 0.25 mm in ``x`` or less towards the stroke ends.

Outside the calibrated range the table does not extrapolate: ``table(x*)`` raises a
:class:`~bellowpair.model.errors.ParameterError` naming ``x*`` and the range, and
:class:`OpenLoopController` either raises the same error (default; the loop checks the
schedule up front with :meth:`OpenLoopController.check_setpoints`) or clamps to the nearest
end if asked to, counting the clamped cycles.  It never returns a NaN.

Positions are in metres from the firmware's step zero, like every plunger position the host
loop handles; the loop rounds them to steps.
"""

from __future__ import annotations

import bisect
import csv
import dataclasses
import datetime as _dt
import hashlib
import json
import math
import numbers
import os
import statistics
from dataclasses import dataclass, field
from pathlib import Path

from bellowpair.model import Envelope, PhysicalParams
from bellowpair.model.errors import ParameterError, check

from .controllers import ControlInput, ControlOutput
from .runlog import sidecar_path

__all__ = ["SweepController", "SweepPhase", "staircase_levels", "OpenLoopTable",
           "OpenLoopController", "table_from_log", "SPLITS", "OUT_OF_RANGE", "TABLE_FORMAT",
           "TABLE_FORMAT_VERSION", "TABLE_UNITS"]

#: How a differential displacement ``d`` is split between the two plungers.
SPLITS = ("geometry", "symmetric")
#: What :class:`OpenLoopController` does with a setpoint outside the table.
OUT_OF_RANGE = ("raise", "clamp")
#: The ``format`` tag and version of a saved table.
TABLE_FORMAT = "bellowpair.openloop_table"
TABLE_FORMAT_VERSION = 1
#: The units of a saved table's quantities (a file in other units is refused).
TABLE_UNITS = {
    "x_m": "m (payload position, as the host loop measures it)",
    "p1_m": "m (plunger 1 from the firmware's step zero)",
    "p2_m": "m (plunger 2 from the firmware's step zero)",
    "start_m": "m (both plungers at the pre-filled start, from the firmware's step zero)",
}
_PHASES = ("ramp", "settle", "steady")
#: Standard error of a median of n Gaussian samples: about sqrt(pi/2) sigma / sqrt(n).
_MEDIAN_SE = math.sqrt(math.pi / 2.0)


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _real(name: str, value, ok, allowed: str) -> float:
    """``value`` as a float if it is a finite real number for which ``ok`` holds."""
    if not _is_real(value):
        raise ParameterError(name, value, allowed)
    # The message shows the value as given (0, not 0.0).
    check(name, value, math.isfinite(value) and ok(float(value)), allowed)
    return float(value)


def _now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 16), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _json_normalised(name: str, value):
    """``value`` as it reads back from JSON (tuples as lists, keys as strings), so that a
    table equals its saved and loaded copy."""
    try:
        return json.loads(json.dumps(value, allow_nan=False, sort_keys=True))
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, value, f"JSON-serialisable data with finite numbers "
                             f"({exc})") from None


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


# ============================================================================ the sweep


def staircase_levels(d_max_m: float, n_per_side: int) -> list:
    """The levels of an up-and-down staircase covering both signs.

    ``0, h, 2h, ..., d_max, ..., h, 0, -h, ..., -d_max, ..., -h, 0`` with ``h = d_max_m /
    n_per_side``: every level but the extremes is visited once from below and once from
    above, so :func:`table_from_log` can measure the hysteresis.  Each value depends only on
    its integer multiple ``i`` of ``h``, so repeated visits carry the same float.

    Parameters
    ----------
    d_max_m : float
        The largest differential displacement ``|d|`` [m], > 0.
    n_per_side : int
        Levels on each side of zero, >= 1.

    Returns
    -------
    list of float, length ``4 n_per_side + 1`` [m]
    """
    d_max_m = _real("d_max_m", d_max_m, lambda v: v > 0, "> 0 m")
    if isinstance(n_per_side, bool) or not isinstance(n_per_side, numbers.Integral) \
            or n_per_side < 1:
        raise ParameterError("n_per_side", n_per_side, "an integer >= 1")
    n = int(n_per_side)
    order = list(range(0, n + 1)) + list(range(n - 1, -n - 1, -1)) + list(range(-n + 1, 1))
    # 12 significant digits (far below a step): the levels print as written, 0.0004 rather
    # than 0.00039999999999999996, and -i gives exactly the negative of i.
    return [float(f"{i * d_max_m / n:.12g}") for i in order]


class _GeometryPath:
    """The nominal model's consistent plunger path: ``d -> (x, q1, q2)`` with ``q_j =
    (V_j(x) - V_j(0)) / S`` [m] and ``q2 - q1 = d``."""

    def __init__(self, phys: PhysicalParams, area_m2: float):
        from bellowpair.compiled import Geometry

        self.geometry = Geometry(phys)
        self.area_m2 = area_m2
        stroke = Envelope.from_params(phys).x
        # The stroke is open (eq. 3's square roots vanish at its ends).
        margin = 1e-9 * (stroke.high - stroke.low)
        self.x_low, self.x_high = stroke.low + margin, stroke.high - margin
        _, self.V1_0, self.V2_0, _, _ = self.geometry.eval(0.0)
        self.d_low = self._d(self.x_low)
        self.d_high = self._d(self.x_high)

    def _q(self, x: float) -> tuple:
        _, V1, V2, _, _ = self.geometry.eval(x)
        return (V1 - self.V1_0) / self.area_m2, (V2 - self.V2_0) / self.area_m2

    def _d(self, x: float) -> float:
        q1, q2 = self._q(x)
        return q2 - q1

    def solve(self, d: float) -> tuple:
        if d == 0.0:
            return 0.0, 0.0, 0.0
        from scipy.optimize import brentq

        x = brentq(lambda s: self._d(s) - d, self.x_low, self.x_high, xtol=1e-15,
                   maxiter=200)
        q1, q2 = self._q(x)
        return x, q1, q2


@dataclass(frozen=True)
class SweepPhase:
    """Where a calibration sweep is at one time.

    Attributes
    ----------
    index : int
        The level (position in ``levels_m``).
    d_m : float
        The level's differential displacement ``p2 - p1`` relative to the start [m].
    p1_m, p2_m : float
        The level's plunger targets [m from step zero] (during the ramp the targets are on
        their way there).
    phase : {"ramp", "settle", "steady"}
        Moving to the level; holding it, not yet settled; holding it, settled (these rows
        characterise ``x(d)``).
    """

    index: int
    d_m: float
    p1_m: float
    p2_m: float
    phase: str

    @property
    def steady(self) -> bool:
        """The row belongs to the level's steady window."""
        return self.phase == "steady"


class SweepController:
    """A :class:`~.controllers.LoopController` that runs a calibration sweep.

    Level ``k`` occupies ``[k T, (k + 1) T)`` with ``T = ramp_s + dwell_s`` (time since
    control started): for ``ramp_s`` the differential displacement moves linearly from the
    previous level's (0 before level 0) to ``levels_m[k]``, then it is held for
    ``dwell_s``.  The first ``settle_fraction`` of the dwell is left to settle; the rest is
    the level's steady window.  After the last level the targets stay where they are and
    :meth:`level_at` returns None; the run should end at :attr:`duration_s`.

    Parameters
    ----------
    levels_m : sequence of float
        Differential plunger displacements ``d`` [m], in the order they are run; at least
        one negative and one positive (the table must cover both sides of the start).
        Repeated values are repeated visits (see :func:`staircase_levels`).
    dwell_s : float
        How long each level is held [s], > 0.
    start_m : float
        Where both plungers sit at the pre-filled start [m from step zero], > 0.
    syringe_area_m2 : float
        Syringe cross-section ``S`` [m^2] (``RigConfig.syringe_area_m2``).
    settle_fraction : float
        Fraction of each dwell discarded before the steady window, in [0, 1).
    ramp_s : float
        Time to move from one level to the next [s], >= 0.  Both plungers then move
        together along the split's path instead of each at the stepper's full speed (which,
        with unequal travels, would leave the pair inconsistent on the way).
    split : {"geometry", "symmetric"}
        ``"geometry"``: the nominal model's consistent path (module docstring);
        ``"symmetric"``: ``p1 = start_m - d/2``, ``p2 = start_m + d/2``.
    phys : PhysicalParams, optional
        The nominal model for ``"geometry"`` (default: the paper's); not allowed with
        ``"symmetric"``.
    plunger_range_m : (float, float), optional
        The plunger positions the pumps accept [m from step zero] (``min_steps /
        steps_per_m``, ``max_steps / steps_per_m``); every level must lie inside.
    start_tolerance_m : float
        How far each plunger may be from ``start_m`` when control starts [m], > 0.

    Attributes
    ----------
    name : str
        ``"calibration_sweep"``.
    levels_m : tuple of float
    targets_m : tuple of (float, float)
        Each level's plunger targets [m from step zero].
    x_model_m : tuple of float or None
        Each level's position in the nominal model (``"geometry"``), or None.
    log_columns : tuple of (str, str)
        Extra run-log columns (name, unit) the loop can log with :meth:`log_values`.
    """

    name = "calibration_sweep"
    log_columns = (("sweep_level", "level index (-1: after the sweep)"),
                   ("sweep_steady", "1: the row is in its level's steady window"))

    def __init__(self, levels_m, dwell_s: float, *, start_m: float, syringe_area_m2: float,
                 settle_fraction: float = 0.5, ramp_s: float = 1.0, split: str = "geometry",
                 phys: PhysicalParams | None = None, plunger_range_m=None,
                 start_tolerance_m: float = 1e-5):
        if isinstance(levels_m, (str, bytes)) or not hasattr(levels_m, "__iter__"):
            raise ParameterError("levels_m", levels_m, "a sequence of differential "
                                 "displacements in m")
        levels = tuple(levels_m)
        for i, d in enumerate(levels):
            _real(f"levels_m[{i}]", d, lambda v: True, "a finite displacement in m")
        levels = tuple(float(d) for d in levels)
        if not levels or not (min(levels) < 0.0 < max(levels)):
            raise ParameterError("levels_m", list(levels),
                                 "levels covering both signs of d (at least one < 0 m and "
                                 "one > 0 m): the table must reach both sides of the start")
        self.levels_m = levels
        self.dwell_s = _real("dwell_s", dwell_s, lambda v: v > 0, "> 0 s")
        self.ramp_s = _real("ramp_s", ramp_s, lambda v: v >= 0, ">= 0 s")
        self.settle_fraction = _real("settle_fraction", settle_fraction,
                                     lambda v: 0 <= v < 1, "in [0, 1)")
        self.start_m = _real("start_m", start_m, lambda v: v > 0, "> 0 m from step zero")
        self.syringe_area_m2 = _real("syringe_area_m2", syringe_area_m2, lambda v: v > 0,
                                     "> 0 m^2")
        self.start_tolerance_m = _real("start_tolerance_m", start_tolerance_m,
                                       lambda v: v > 0, "> 0 m")
        if split not in SPLITS:
            raise ParameterError("split", split, f"one of {', '.join(map(repr, SPLITS))}")
        self.split = split
        if split == "symmetric":
            if phys is not None:
                raise ParameterError("phys", phys, "None with split = 'symmetric' (the "
                                     "symmetric split uses no model)")
            self.phys = None
            self._path = None
        else:
            if phys is None:
                phys = PhysicalParams()
            elif not isinstance(phys, PhysicalParams):
                raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams")
            self.phys = phys
            self._path = _GeometryPath(phys, self.syringe_area_m2)

        targets, x_model = [], []
        for i, d in enumerate(levels):
            if self._path is not None and not self._path.d_low < d < self._path.d_high:
                raise ParameterError(
                    f"levels_m[{i}]", d,
                    f"in ({self._path.d_low!r}, {self._path.d_high!r}) m: the differential "
                    f"displacement that keeps the nominal model's payload inside its stroke "
                    f"({self._path.x_low!r}, {self._path.x_high!r}) m")
            x, p1, p2 = self._targets(d)
            targets.append((p1, p2))
            x_model.append(x)
        self.targets_m = tuple(targets)
        self.x_model_m = tuple(x_model) if self._path is not None else None

        if plunger_range_m is None:
            self.plunger_range_m = None
        else:
            try:
                lo, hi = plunger_range_m
            except (TypeError, ValueError):
                raise ParameterError("plunger_range_m", plunger_range_m,
                                     "(low, high) in m from step zero") from None
            lo = _real("plunger_range_m low", lo, lambda v: v >= 0, ">= 0 m")
            hi = _real("plunger_range_m high", hi, lambda v: v > lo, f"> low = {lo!r} m")
            self.plunger_range_m = (lo, hi)
            if not lo <= self.start_m <= hi:
                raise ParameterError("start_m", self.start_m,
                                     f"in plunger_range_m [{lo!r}, {hi!r}] m")
            # Both splits move each plunger monotonically in d, so ramps stay between levels.
            for i, (d, pair) in enumerate(zip(levels, targets)):
                for j, p in enumerate(pair, 1):
                    if not lo <= p <= hi:
                        raise ParameterError(
                            f"levels_m[{i}]", d,
                            f"a level whose plunger {j} target ({p!r} m) lies in "
                            f"plunger_range_m [{lo!r}, {hi!r}] m (the pumps' step range)")
        self._last = (self.start_m, self.start_m)

    @classmethod
    def for_rig(cls, config, levels_m, dwell_s: float, *, start_m: float,
                **options) -> "SweepController":
        """A sweep for one rig: ``syringe_area_m2``, ``plunger_range_m`` and (for the
        geometry split) ``phys`` from a :class:`~.config.RigConfig`."""
        syr = config.syringe
        options.setdefault("phys", None if options.get("split") == "symmetric"
                           else config.phys)
        return cls(levels_m, dwell_s, start_m=start_m, syringe_area_m2=config.syringe_area_m2,
                   plunger_range_m=(syr.min_steps / syr.steps_per_m,
                                    syr.max_steps / syr.steps_per_m), **options)

    def __repr__(self) -> str:
        return (f"SweepController({len(self.levels_m)} levels in "
                f"[{min(self.levels_m)!r}, {max(self.levels_m)!r}] m, dwell_s={self.dwell_s!r}, "
                f"ramp_s={self.ramp_s!r}, split={self.split!r}, start_m={self.start_m!r})")

    # ------------------------------------------------------------------ timing

    @property
    def period_s(self) -> float:
        """Time per level, ramp plus dwell [s]."""
        return self.ramp_s + self.dwell_s

    @property
    def duration_s(self) -> float:
        """The whole sweep [s]."""
        return len(self.levels_m) * self.period_s

    def _targets(self, d: float) -> tuple:
        if self._path is None:
            return None, self.start_m - d / 2.0, self.start_m + d / 2.0
        x, q1, q2 = self._path.solve(d)
        return x, self.start_m + q1, self.start_m + q2

    def _locate(self, t_s) -> tuple:
        """``(k, tau)``: the level and the time into it, or ``(None, None)`` after the end."""
        t = _real("t_s", t_s, lambda v: v >= 0, ">= 0 s (time since control started)")
        k = int(t // self.period_s)
        if k >= len(self.levels_m):
            return None, None
        return k, t - k * self.period_s

    def level_at(self, t_s: float) -> SweepPhase | None:
        """The level and its phase at ``t_s`` [s since control started]; None after the
        sweep."""
        k, tau = self._locate(t_s)
        if k is None:
            return None
        if tau < self.ramp_s:
            phase = "ramp"
        elif tau < self.ramp_s + self.settle_fraction * self.dwell_s:
            phase = "settle"
        else:
            phase = "steady"
        p1, p2 = self.targets_m[k]
        return SweepPhase(k, self.levels_m[k], p1, p2, phase)

    def targets_at(self, t_s: float) -> tuple:
        """The plunger targets ``(p1, p2)`` [m from step zero] at ``t_s`` [s]."""
        k, tau = self._locate(t_s)
        if k is None:
            return self.targets_m[-1]
        if tau < self.ramp_s:
            d_from = self.levels_m[k - 1] if k > 0 else 0.0
            d = d_from + (self.levels_m[k] - d_from) * (tau / self.ramp_s)
            _, p1, p2 = self._targets(d)
            return p1, p2
        return self.targets_m[k]

    def log_values(self, t_s: float) -> dict:
        """The values of :attr:`log_columns` at ``t_s``."""
        phase = self.level_at(t_s)
        if phase is None:
            return {"sweep_level": -1, "sweep_steady": 0}
        return {"sweep_level": phase.index, "sweep_steady": int(phase.steady)}

    # ------------------------------------------------------------ controller

    def check_start(self, plunger_m) -> None:
        """Refuse plungers that do not start at ``start_m`` (the sweep's d is relative to
        it); the host loop calls it with the pre-fill's start before anything moves."""
        _check_start(plunger_m, self.start_m, self.start_tolerance_m, "the sweep",
                     f"start_m = {self.start_m!r} m", "the sweep's displacements are "
                     "relative to the pre-filled start")

    def reset(self, first: ControlInput) -> None:
        """Check that both plungers start at ``start_m`` (:meth:`check_start`)."""
        self.check_start(first.plunger_m)
        self._last = (self.start_m, self.start_m)

    def step(self, inp: ControlInput) -> ControlOutput:
        """The sweep's targets at ``inp.t_s``; ``U_j = S (p_j - p_j,prev) / dt`` (0 when
        ``dt_s`` is 0), no force estimate."""
        targets = self.targets_at(inp.t_s)
        U = _implied_flow(self.syringe_area_m2, targets, self._last, inp.dt_s)
        self._last = targets
        return ControlOutput(U[0], U[1], 0.0, 0.0, plunger_target_m=targets)

    def describe(self) -> dict:
        """The sweep as JSON-ready data (a table's provenance)."""
        return {
            "name": self.name,
            "levels_m": list(self.levels_m),
            "dwell_s": self.dwell_s,
            "ramp_s": self.ramp_s,
            "settle_fraction": self.settle_fraction,
            "start_m": self.start_m,
            "syringe_area_m2": self.syringe_area_m2,
            "split": self.split,
            "phys": None if self.phys is None else dataclasses.asdict(self.phys),
            "plunger_range_m": None if self.plunger_range_m is None else
            list(self.plunger_range_m),
            "targets_m": [list(t) for t in self.targets_m],
            "x_model_m": None if self.x_model_m is None else list(self.x_model_m),
        }


def _implied_flow(area_m2: float, targets: tuple, last: tuple, dt_s) -> tuple:
    dt = _real("dt_s", dt_s, lambda v: v >= 0, ">= 0 s")
    if dt == 0.0:
        return 0.0, 0.0
    return tuple(area_m2 * (p - q) / dt for p, q in zip(targets, last))


# ============================================================================ the table


@dataclass(frozen=True)
class OpenLoopTable:
    """``x*`` [m] -> ``(p1, p2)`` [m from step zero], piecewise linear, monotone.

    Parameters
    ----------
    x_m : sequence of float, shape (n,), n >= 2
        Payload positions [m], strictly increasing.
    p1_m, p2_m : sequence of float, shape (n,)
        The plunger positions that put the payload there [m from the firmware's step zero]:
        ``p1`` never increases and ``p2`` never decreases with ``x`` (filling actuator 2
        moves the payload towards +x), and no two points share a pair.
    start_m : float
        The pre-filled start both plungers sat at when the table was measured [m from step
        zero]; the table's ``x`` and volumes are relative to it.
    provenance : dict
        JSON-ready data: where the points come from (stored as it reads back from JSON).

    Notes
    -----
    ``load(save(t)) == t``: every float is written with its shortest exact representation.
    """

    x_m: tuple
    p1_m: tuple
    p2_m: tuple
    start_m: float
    provenance: dict = field(default_factory=dict, hash=False, repr=False)

    def __post_init__(self):
        columns = {}
        for name in ("x_m", "p1_m", "p2_m"):
            values = getattr(self, name)
            if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
                raise ParameterError(f"OpenLoopTable.{name}", values,
                                     "a sequence of positions in m")
            values = tuple(values)
            for i, v in enumerate(values):
                _real(f"OpenLoopTable.{name}[{i}]", v, lambda v: True,
                      "a finite position in m")
            columns[name] = tuple(float(v) for v in values)
            object.__setattr__(self, name, columns[name])
        x, p1, p2 = columns["x_m"], columns["p1_m"], columns["p2_m"]
        if not len(x) == len(p1) == len(p2) or len(x) < 2:
            raise ParameterError("OpenLoopTable points", (len(x), len(p1), len(p2)),
                                 "x_m, p1_m and p2_m of one length >= 2")
        for i in range(1, len(x)):
            if not x[i] > x[i - 1]:
                raise ParameterError(
                    f"OpenLoopTable.x_m[{i}]", x[i],
                    f"> x_m[{i - 1}] = {x[i - 1]!r} m: the positions must strictly increase "
                    "(x(d) must be monotone to be inverted)")
            if not p1[i] <= p1[i - 1]:
                raise ParameterError(
                    f"OpenLoopTable.p1_m[{i}]", p1[i],
                    f"<= p1_m[{i - 1}] = {p1[i - 1]!r} m: plunger 1 must not advance as x "
                    "increases (filling actuator 1 moves the payload towards -x)")
            if not p2[i] >= p2[i - 1]:
                raise ParameterError(
                    f"OpenLoopTable.p2_m[{i}]", p2[i],
                    f">= p2_m[{i - 1}] = {p2[i - 1]!r} m: plunger 2 must not retract as x "
                    "increases (filling actuator 2 moves the payload towards +x)")
            if p1[i] == p1[i - 1] and p2[i] == p2[i - 1]:
                raise ParameterError(
                    f"OpenLoopTable point {i}", (p1[i], p2[i]),
                    f"a plunger pair other than point {i - 1}'s: positions {x[i - 1]!r} m "
                    f"and {x[i]!r} m cannot both come from one pair")
        object.__setattr__(self, "start_m", _real("OpenLoopTable.start_m", self.start_m,
                                                  lambda v: v > 0, "> 0 m from step zero"))
        if not isinstance(self.provenance, dict):
            raise ParameterError("OpenLoopTable.provenance", self.provenance, "a dict")
        object.__setattr__(self, "provenance",
                           _json_normalised("OpenLoopTable.provenance", self.provenance))

    @classmethod
    def from_points(cls, x_m, p1_m, p2_m, *, start_m: float,
                    provenance: dict | None = None) -> "OpenLoopTable":
        """A table from measured points (see the class for what is required of them)."""
        return cls(x_m, p1_m, p2_m, start_m, dict(provenance or {}))

    def __repr__(self) -> str:
        return (f"OpenLoopTable({len(self.x_m)} points, x in [{self.x_m[0]!r}, "
                f"{self.x_m[-1]!r}] m, start_m={self.start_m!r})")

    # ------------------------------------------------------------ evaluation

    @property
    def range_m(self) -> tuple:
        """``(x_min, x_max)``: the calibrated range [m]."""
        return self.x_m[0], self.x_m[-1]

    def contains(self, x_m: float) -> bool:
        """``x_m`` is a finite position inside the calibrated range."""
        return _is_real(x_m) and math.isfinite(x_m) and self.x_m[0] <= x_m <= self.x_m[-1]

    def clamp(self, x_m: float) -> float:
        """The nearest calibrated position to a finite ``x_m`` [m]."""
        x = _real("x*", x_m, lambda v: True, "a finite position in m")
        return min(max(x, self.x_m[0]), self.x_m[-1])

    def __call__(self, x_star_m: float) -> tuple:
        """The plunger targets ``(p1, p2)`` [m from step zero] for the setpoint ``x_star_m``
        [m].

        Raises
        ------
        ParameterError
            ``x_star_m`` is not finite or lies outside :attr:`range_m` (no extrapolation).
        """
        lo, hi = self.x_m[0], self.x_m[-1]
        x = _real("x*", x_star_m, lambda v: lo <= v <= hi,
                  f"a position in the open-loop table's calibrated range [{lo!r}, {hi!r}] m "
                  "(the table does not extrapolate beyond its calibration sweep)")
        xs = self.x_m
        i = min(bisect.bisect_right(xs, x) - 1, len(xs) - 2)
        t = (x - xs[i]) / (xs[i + 1] - xs[i])
        if t >= 1.0:
            return self.p1_m[i + 1], self.p2_m[i + 1]
        return (_lerp(self.p1_m[i], self.p1_m[i + 1], t),
                _lerp(self.p2_m[i], self.p2_m[i + 1], t))

    # ------------------------------------------------------------ the file

    def to_dict(self) -> dict:
        """The saved form (see :meth:`save`)."""
        return {
            "format": TABLE_FORMAT,
            "format_version": TABLE_FORMAT_VERSION,
            "units": dict(TABLE_UNITS),
            "start_m": self.start_m,
            "points": {"x_m": list(self.x_m), "p1_m": list(self.p1_m),
                       "p2_m": list(self.p2_m)},
            "provenance": self.provenance,
        }

    def to_json(self) -> str:
        """The file's text: sorted keys, exact floats, one trailing newline."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    def save(self, path) -> Path:
        """Write the table as JSON (atomically: a reader sees the old file or the new one).

        The file holds ``format``, ``format_version``, ``units``, ``start_m``, ``points``
        (``x_m``, ``p1_m``, ``p2_m``) and ``provenance``.

        Returns
        -------
        Path
        """
        path = Path(path)
        _write_atomic(path, self.to_json())
        return path

    @classmethod
    def load(cls, path) -> "OpenLoopTable":
        """Read and validate a table written by :meth:`save`.

        Raises
        ------
        ParameterError
            Unreadable file, not JSON, another format or version, other units, missing or
            unknown keys, or points that are not a valid table; the message names the file
            and the key.
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ParameterError("open-loop table", str(path),
                                 f"a readable UTF-8 file ({exc})") from None
        try:
            data = json.loads(text, parse_constant=_refuse_constant)
        except ValueError as exc:
            raise ParameterError("open-loop table", str(path), f"valid JSON ({exc})") from None

        def err(key, value, allowed):
            return ParameterError(f"{path}: {key}", value, allowed)

        if not isinstance(data, dict):
            raise err("(top level)", type(data).__name__, "a JSON object")
        expected = ("format", "format_version", "units", "start_m", "points", "provenance")
        for key in data:
            if key not in expected:
                raise err(key, data[key], f"one of the keys {', '.join(expected)} "
                          f"(unknown key {key!r})")
        for key in expected:
            if key not in data:
                raise err(key, None, "a value (required key missing)")
        if data["format"] != TABLE_FORMAT:
            raise err("format", data["format"], repr(TABLE_FORMAT))
        if data["format_version"] != TABLE_FORMAT_VERSION or isinstance(
                data["format_version"], bool):
            raise err("format_version", data["format_version"], str(TABLE_FORMAT_VERSION))
        if data["units"] != TABLE_UNITS:
            raise err("units", data["units"], f"exactly {TABLE_UNITS!r}")
        points = data["points"]
        if not isinstance(points, dict) or sorted(points) != ["p1_m", "p2_m", "x_m"]:
            raise err("points", points, "an object with exactly x_m, p1_m, p2_m")
        for key, values in points.items():
            if not isinstance(values, list):
                raise err(f"points.{key}", values, "a list of positions in m")
        if not isinstance(data["provenance"], dict):
            raise err("provenance", data["provenance"], "an object")
        try:
            return cls(points["x_m"], points["p1_m"], points["p2_m"], data["start_m"],
                       data["provenance"])
        except ParameterError as exc:
            name = exc.name.replace("OpenLoopTable.", "points.", 1)
            if name == "points.start_m":
                name = "start_m"
            raise err(name, exc.value, exc.allowed) from None


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a number a table may hold")


def _lerp(a: float, b: float, t: float) -> float:
    """``a + (b - a) t`` for ``t`` in [0, 1), clipped to the segment's ends, so the result is
    a monotone function of ``t`` in floating point and never leaves ``[a, b]``."""
    value = a + (b - a) * t
    return min(max(value, min(a, b)), max(a, b))


# ============================================================================ the log


def _read_log(path: Path) -> tuple:
    try:
        f = open(path, encoding="utf-8", newline="")
    except OSError as exc:
        raise ParameterError("calibration log", str(path), f"a readable run log ({exc})") \
            from None
    with f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise ParameterError("calibration log", str(path),
                                 "a run log with a header row (the file is empty)") from None
        rows = list(reader)
    return header, rows


def _steps_per_m_from(meta) -> float | None:
    """``syringe.steps_per_mm`` of a ``RigConfig.as_dict()``, at the top or one level down."""
    if not isinstance(meta, dict):
        return None
    candidates = [meta] + [v for v in meta.values() if isinstance(v, dict)]
    for c in candidates:
        syringe = c.get("syringe")
        if isinstance(syringe, dict) and _is_real(syringe.get("steps_per_mm")):
            return float(syringe["steps_per_mm"]) * 1e3
    return None


@dataclass
class _Visit:
    index: int
    d_m: float
    x_m: float
    x_std_m: float
    se_m: float
    rows: int
    rows_without_position: int
    follow_error: str | None


def table_from_log(log_path, sweep: SweepController, *, steps_per_m: float | None = None,
                   rig_config: dict | None = None, load: str | None = None,
                   hysteresis_tol_m: float = 5e-5, min_increase_sigmas: float = 3.0,
                   min_rows: int = 5, drop_saturated_ends: bool = True) -> OpenLoopTable:
    """Build the open-loop table from the run log of a calibration sweep.

    For every level the steady rows (as ``sweep`` declares them for the log's ``t``; the
    log's ``sweep_level`` / ``sweep_steady`` columns, if present, must agree) give the
    median position; the plunger positions are the level's targets, and the logged step
    counts must show that both plungers got there.  Repeated visits of one ``d`` must agree
    within ``hysteresis_tol_m`` and are averaged.  Sorted by ``d``, the positions must
    increase by more than ``min_increase_sigmas`` standard errors from level to level.

    A level at either end of the sweep whose plunger did not reach its target (a pump's
    step limit) or whose position does not rise above its neighbour's (a stop) is dropped
    when ``drop_saturated_ends`` -- together with the first level of such a plateau, where
    the stop may already have been reached -- and the reason is recorded in the table's
    ``provenance["dropped"]``.  Anything else that is not monotone is refused.

    Parameters
    ----------
    log_path : str or Path
        The sweep's :class:`~.runlog.RunLog` CSV (its ``t`` column is the controller's
        ``t_s``).
    sweep : SweepController
        The sweep that ran.
    steps_per_m : float, optional
        Steps per metre of plunger travel; default: ``syringe.steps_per_mm`` of
        ``rig_config`` or of the log's metadata (a ``RigConfig.as_dict()``).
    rig_config : dict, optional
        ``RigConfig.as_dict()`` of the rig, for the provenance.
    load : str, optional
        What loaded the payload during the sweep (e.g. ``"no load"``, ``"50 g on a
        pulley"``), for the provenance.
    hysteresis_tol_m : float
        Largest allowed difference between the positions of two visits of one level [m]
        (default 50 um, about twice the paper's repeatability of 0.022 mm).
    min_increase_sigmas : float
        How many standard errors (of the medians) each step up in ``x`` must exceed.
    min_rows : int
        Fewest steady rows with a finite position per visit.
    drop_saturated_ends : bool
        Drop saturated ends (with the reason recorded) instead of refusing.

    Returns
    -------
    OpenLoopTable

    Raises
    ------
    ParameterError
        An unreadable or incomplete log, a log of another sweep, too few steady rows, a
        plunger that did not follow inside the range, hysteresis, ``x`` not increasing with
        ``d`` (named by level, ``d`` and the values), fewer than two points left.
    """
    path = Path(log_path)
    if not isinstance(sweep, SweepController):
        raise ParameterError("sweep", sweep, "the SweepController that ran the calibration")
    hysteresis_tol_m = _real("hysteresis_tol_m", hysteresis_tol_m, lambda v: v >= 0, ">= 0 m")
    min_increase_sigmas = _real("min_increase_sigmas", min_increase_sigmas,
                                lambda v: v >= 0, ">= 0")
    if isinstance(min_rows, bool) or not isinstance(min_rows, numbers.Integral) or min_rows < 1:
        raise ParameterError("min_rows", min_rows, "an integer >= 1")
    if load is not None and not isinstance(load, str):
        raise ParameterError("load", load, "a description (str) or None")
    if rig_config is not None and not isinstance(rig_config, dict):
        raise ParameterError("rig_config", rig_config, "a dict (RigConfig.as_dict()) or None")

    header, rows = _read_log(path)
    sidecar = None
    side = sidecar_path(path)
    if side.is_file():
        try:
            sidecar = json.loads(side.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ParameterError("calibration log sidecar", str(side),
                                 f"the run log's readable JSON metadata ({exc})") from None
    log_meta = sidecar.get("metadata") if isinstance(sidecar, dict) else None

    if steps_per_m is None:
        steps_per_m = _steps_per_m_from(rig_config)
        if steps_per_m is None:
            steps_per_m = _steps_per_m_from(log_meta)
        if steps_per_m is None:
            raise ParameterError("steps_per_m", None,
                                 "steps per metre of plunger travel: pass steps_per_m, or a "
                                 "rig_config / log metadata with syringe.steps_per_mm (needed "
                                 "to check that the plungers reached their targets)")
    steps_per_m = _real("steps_per_m", steps_per_m, lambda v: v > 0, "> 0 steps/m")

    needed = ("t", "x", "steps1", "steps2")
    col = {}
    for name in needed:
        if name not in header:
            raise ParameterError(f"calibration log {path} columns", header,
                                 f"a run log with the column {name!r}")
        col[name] = header.index(name)
    flags = all(c in header for c, _ in sweep.log_columns)
    if flags:
        col["sweep_level"] = header.index("sweep_level")
        col["sweep_steady"] = header.index("sweep_steady")

    n_levels = len(sweep.levels_m)
    samples = [[] for _ in range(n_levels)]  # (x, steps1, steps2) of steady rows
    lost = [0] * n_levels                     # steady rows without a position
    last_t = None
    # The host loop's pre-fill and hold rows (negative t) come before the sweep.
    phase_col = header.index("phase") if "phase" in header else None
    for r, row in enumerate(rows, start=2):  # file line numbers (the header is line 1)
        if len(row) != len(header):
            raise ParameterError(f"calibration log {path} line {r}", len(row),
                                 f"{len(header)} fields, as in the header")
        if phase_col is not None and row[phase_col] != "control":
            continue
        try:
            t, x, s1, s2 = (float(row[col[c]]) for c in needed)
        except ValueError:
            raise ParameterError(f"calibration log {path} line {r}",
                                 [row[col[c]] for c in needed],
                                 "numbers in t, x, steps1, steps2") from None
        if not math.isfinite(t) or t < 0:
            raise ParameterError(f"calibration log {path} line {r}: t", t, "a finite time >= 0 s")
        last_t = t
        phase = sweep.level_at(t)
        if flags:
            declared = sweep.log_values(t)
            try:
                logged = {"sweep_level": int(row[col["sweep_level"]]),
                          "sweep_steady": int(row[col["sweep_steady"]])}
            except ValueError:
                logged = {c: row[col[c]] for c in ("sweep_level", "sweep_steady")}
            if logged != declared:
                raise ParameterError(
                    f"calibration log {path} line {r} (t = {t!r} s)", logged,
                    f"{declared} as the given sweep declares it at that time (is this the "
                    "log of another sweep?)")
        if phase is None or not phase.steady:
            continue
        if math.isfinite(x):
            samples[phase.index].append((x, s1, s2))
        else:
            lost[phase.index] += 1

    end = "" if last_t is None else f"; the log ends at t = {last_t!r} s"
    if isinstance(sidecar, dict):
        end += f" (end reason: {sidecar.get('end_reason')!r})"
    visits = []
    for k, rows_k in enumerate(samples):
        d = sweep.levels_m[k]
        if len(rows_k) < min_rows:
            raise ParameterError(
                f"calibration level {k} (d = {d!r} m)", f"{len(rows_k)} steady rows",
                f">= {min_rows} steady rows with a finite position (dwell too short for the "
                f"loop rate, position lost, or the run stopped early{end})")
        xs = [row[0] for row in rows_k]
        x_med = statistics.median(xs)
        x_std = statistics.pstdev(xs)
        follow = None
        for j, target in enumerate(sweep.targets_m[k], 1):
            want = target * steps_per_m
            # The loop rounds the target to the nearest step (0.5), plus one step of slack;
            # a missing step count (nan) is a failure too.
            bad = [row[j] for row in rows_k if not abs(row[j] - want) <= 1.0]
            if bad:
                worst = max(bad, key=lambda s: abs(s - want) if math.isfinite(s) else math.inf)
                follow = (f"plunger {j} did not reach its target: logged steps{j} = "
                          f"{worst:g} vs {want:.1f} steps ({target!r} m)")
                break
        visits.append(_Visit(k, d, x_med, x_std, _MEDIAN_SE * x_std / math.sqrt(len(xs)),
                             len(xs), lost[k], follow))

    # One point per distinct d: visits agree within the hysteresis tolerance.
    by_d = {}
    for v in visits:
        by_d.setdefault(v.d_m, []).append(v)
    points = []
    for d in sorted(by_d):
        group = by_d[d]
        followed = [v for v in group if v.follow_error is None]
        label = "level" + ("s " if len(group) > 1 else " ") + ", ".join(
            str(v.index) for v in group)
        if len(followed) > 1:
            values = [v.x_m for v in followed]
            if max(values) - min(values) > hysteresis_tol_m:
                raise ParameterError(
                    f"calibration {label} (d = {d!r} m)",
                    {v.index: v.x_m for v in followed},
                    f"positions that agree within hysteresis_tol_m = {hysteresis_tol_m!r} m "
                    f"(they differ by {max(values) - min(values):.6g} m: hysteresis, or the "
                    "payload moved; a single-valued table cannot represent it)")
        error = None if len(followed) == len(group) else \
            next(v.follow_error for v in group if v.follow_error)
        use = followed or group
        x = math.fsum(v.x_m for v in use) / len(use)
        se = math.sqrt(math.fsum(v.se_m ** 2 for v in use)) / len(use)
        points.append({"d": d, "label": label, "x": x, "se": se, "follow": error,
                       "levels": [v.index for v in group]})

    if len(points) >= 2 and points[-1]["x"] < points[0]["x"] and all(
            p["follow"] is None for p in (points[0], points[-1])):
        raise ParameterError(
            f"calibration {points[-1]['label']} (d = {points[-1]['d']!r} m)",
            points[-1]["x"],
            f"a position above {points[0]['x']!r} m of {points[0]['label']} (d = "
            f"{points[0]['d']!r} m): x falls as d = p2 - p1 rises, the opposite of the rig's "
            "physics (filling actuator 2 moves the payload towards +x); position.sign or the "
            "pumps' sides are swapped?")

    def threshold(a, b):
        return min_increase_sigmas * math.hypot(a["se"], b["se"])

    dropped = []

    def drop_end(top: bool):
        plateau = False
        while len(points) >= 2:
            end_, inner = (points[-1], points[-2]) if top else (points[0], points[1])
            if end_["follow"] is not None:
                reason = f"saturated: {end_['follow']}"
            elif top and not end_["x"] - inner["x"] > threshold(end_, inner):
                reason = (f"saturated: x = {end_['x']!r} m is not above x = {inner['x']!r} m "
                          f"of {inner['label']} (d = {inner['d']!r} m) by more than "
                          f"{threshold(end_, inner):.3g} m (a stop)")
                plateau = True
            elif not top and not inner["x"] - end_["x"] > threshold(end_, inner):
                reason = (f"saturated: x = {end_['x']!r} m is not below x = {inner['x']!r} m "
                          f"of {inner['label']} (d = {inner['d']!r} m) by more than "
                          f"{threshold(end_, inner):.3g} m (a stop)")
                plateau = True
            else:
                break
            if not drop_saturated_ends:
                raise ParameterError(f"calibration {end_['label']} (d = {end_['d']!r} m)",
                                     end_["x"], f"an unsaturated end of the sweep; {reason} "
                                     "(drop_saturated_ends is off)")
            dropped.append({"d_m": end_["d"], "levels": end_["levels"], "x_m": end_["x"],
                            "reason": reason})
            points.pop(-1 if top else 0)
        if plateau and len(points) >= 2:
            # The stop may have been reached at the plateau's first level already.
            end_ = points[-1] if top else points[0]
            dropped.append({"d_m": end_["d"], "levels": end_["levels"], "x_m": end_["x"],
                            "reason": "first level of a saturated plateau (the stop may "
                            "already have been reached there)"})
            points.pop(-1 if top else 0)

    drop_end(top=True)
    drop_end(top=False)

    for p in points:
        if p["follow"] is not None:
            raise ParameterError(f"calibration {p['label']} (d = {p['d']!r} m)", p["x"],
                                 f"a level whose plungers reached their targets inside the "
                                 f"sweep ({p['follow']})")
    for a, b in zip(points, points[1:]):
        if not b["x"] - a["x"] > threshold(a, b):
            raise ParameterError(
                f"calibration {b['label']} (d = {b['d']!r} m)", b["x"],
                f"a position above x = {a['x']!r} m of {a['label']} (d = {a['d']!r} m) by "
                f"more than {min_increase_sigmas:g} standard errors ({threshold(a, b):.3g} "
                "m): x(d) must increase strictly to make a table (noise larger than the "
                "level spacing, hysteresis, or a stop inside the sweep)")
    if len(points) < 2:
        raise ParameterError(f"calibration log {path}", f"{len(points)} usable level(s)",
                             f">= 2 levels after dropping saturated ends ({dropped})")

    from bellowpair import __version__

    target_of = {v.d_m: sweep.targets_m[v.index] for v in visits}
    provenance = {
        "created_utc": _now_utc(),
        "bellowpair_version": __version__,
        "source_log": str(path.resolve()),
        "source_log_sha256": _sha256(path),
        "source_log_rows": len(rows),
        "log_end_reason": sidecar.get("end_reason") if isinstance(sidecar, dict) else None,
        "log_metadata": log_meta,
        "rig_config": rig_config,
        "load": load,
        "sweep": sweep.describe(),
        "analysis": {
            "statistic": "median of each visit's steady rows; visits of one d averaged",
            "steps_per_m": steps_per_m,
            "hysteresis_tol_m": hysteresis_tol_m,
            "min_increase_sigmas": min_increase_sigmas,
            "min_rows": int(min_rows),
            "interpolation": "piecewise linear in x, no extrapolation",
        },
        "visits": [{"level": v.index, "d_m": v.d_m, "x_median_m": v.x_m,
                    "x_std_m": v.x_std_m, "rows": v.rows,
                    "rows_without_position": v.rows_without_position,
                    "follow_error": v.follow_error}
                   for v in visits],
        "dropped": dropped,
    }
    return OpenLoopTable.from_points(
        [p["x"] for p in points], [target_of[p["d"]][0] for p in points],
        [target_of[p["d"]][1] for p in points], start_m=sweep.start_m, provenance=provenance)


# ============================================================================ the controller


def _check_start(plunger_m, start_m: float, tolerance_m: float, what: str, expected: str,
                 why: str) -> None:
    """Both plungers at ``start_m`` within ``tolerance_m`` [m], else a ParameterError."""
    for j, p in enumerate(plunger_m, 1):
        if not (math.isfinite(p) and abs(p - start_m) <= tolerance_m):
            raise ParameterError(f"plunger {j} position at the start of {what}", p,
                                 f"{expected} within {tolerance_m!r} m ({why})")


class OpenLoopController:
    """A :class:`~.controllers.LoopController`: the plunger targets from the table.

    Each cycle returns ``plunger_target_m = table(x*)``, the flow that target change implies
    (``U_j = S (p_j - p_j,prev) / dt``, 0 on the first cycle) and no force estimate: the
    open-loop baseline of Fig. 5b, whose response is limited only by the steppers' speed.

    Parameters
    ----------
    table : OpenLoopTable
    syringe_area_m2 : float, optional
        ``S`` [m^2] for the reported flows; default: the table's sweep's
        (``provenance["sweep"]["syringe_area_m2"]``).
    out_of_range : {"raise", "clamp"}
        A setpoint outside the table's range: raise a ParameterError naming it and the
        range (default: the loop should call :meth:`check_setpoints` before it starts), or
        command the nearest end of the table and count the cycle in
        :attr:`clamped_cycles`.
    start_tolerance_m : float
        How far each plunger may be from the table's ``start_m`` when control starts [m].

    Attributes
    ----------
    name : str
        ``"open_loop"``.
    clamped_cycles : int
    """

    name = "open_loop"

    def __init__(self, table: OpenLoopTable, *, syringe_area_m2: float | None = None,
                 out_of_range: str = "raise", start_tolerance_m: float = 1e-5):
        if not isinstance(table, OpenLoopTable):
            raise ParameterError("table", table, "an OpenLoopTable")
        self.table = table
        if syringe_area_m2 is None:
            sweep = table.provenance.get("sweep")
            syringe_area_m2 = sweep.get("syringe_area_m2") if isinstance(sweep, dict) else None
            if syringe_area_m2 is None:
                raise ParameterError("syringe_area_m2", None,
                                     "the syringe cross-section in m^2 (the table's "
                                     "provenance has no sweep to take it from)")
        self.syringe_area_m2 = _real("syringe_area_m2", syringe_area_m2, lambda v: v > 0,
                                     "> 0 m^2")
        if out_of_range not in OUT_OF_RANGE:
            raise ParameterError("out_of_range", out_of_range,
                                 f"one of {', '.join(map(repr, OUT_OF_RANGE))}")
        self.out_of_range = out_of_range
        self.start_tolerance_m = _real("start_tolerance_m", start_tolerance_m,
                                       lambda v: v > 0, "> 0 m")
        self.clamped_cycles = 0
        self._last = (table.start_m, table.start_m)

    def __repr__(self) -> str:
        return f"OpenLoopController({self.table!r}, out_of_range={self.out_of_range!r})"

    def check_setpoints(self, setpoints) -> None:
        """Refuse, before a run, setpoints the table does not cover.

        Parameters
        ----------
        setpoints : SetpointSchedule or iterable of float
            A schedule (its breakpoint values; ramps between them stay inside their range)
            or the setpoints themselves [m].

        Raises
        ------
        ParameterError
            The first setpoint outside the calibrated range (or not finite).
        """
        values = getattr(setpoints, "values_m", setpoints)
        for x in values:
            self.table(x)  # raises, naming x* and the range

    def target(self, x_star_m: float) -> tuple:
        """The plunger targets for ``x_star_m`` under the out-of-range policy."""
        if self.out_of_range == "clamp" and _is_real(x_star_m) and math.isfinite(x_star_m) \
                and not self.table.contains(x_star_m):
            self.clamped_cycles += 1
            return self.table(self.table.clamp(x_star_m))
        return self.table(x_star_m)

    def check_start(self, plunger_m) -> None:
        """Refuse plungers that do not start where the table was calibrated from; the host
        loop calls it with the pre-fill's start before anything moves."""
        _check_start(plunger_m, self.table.start_m, self.start_tolerance_m,
                     "open-loop control", f"the table's start_m = {self.table.start_m!r} m",
                     "the table holds only from the pre-filled start it was calibrated from")

    def reset(self, first: ControlInput) -> None:
        """Check that both plungers start where the table was calibrated from
        (:meth:`check_start`)."""
        self.check_start(first.plunger_m)
        self._last = tuple(float(p) for p in first.plunger_m)
        self.clamped_cycles = 0

    def step(self, inp: ControlInput) -> ControlOutput:
        """``table(x*)`` and the flow it implies."""
        targets = self.target(inp.x_star_m)
        U = _implied_flow(self.syringe_area_m2, targets, self._last, inp.dt_s)
        self._last = targets
        return ControlOutput(U[0], U[1], 0.0, 0.0, plunger_target_m=targets)
