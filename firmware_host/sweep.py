"""The calibration sweep of the open-loop baseline (Section IV-B): a staircase of differential
plunger displacements run by the host loop, whose steady rows
:func:`~bellowpair.firmware_host.analysis.openloop_table.table_from_log` turns into an
:class:`~bellowpair.firmware_host.openloop.OpenLoopTable`.

:class:`SweepController` runs a staircase of differential plunger displacements
``d = p2 - p1`` (m; both plungers start at ``start_m``, so ``d = 0`` there), each reached along
a ramp and held for a dwell, and declares which log rows are steady
(:meth:`SweepController.level_at`, or its extra log columns).  See
:mod:`bellowpair.firmware_host.openloop` for the sign convention and the two splits.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from bellowpair.firmware_host.config import is_paper_model
from bellowpair.model import Envelope, PhysicalParams
from bellowpair.model.errors import ParameterError
from bellowpair.model.params import ModelParams
from bellowpair.model.validate import integer as _integer, real as _real

from .controllers import (ControlInput, ControlOutput, LoopController, check_start_position,
                          implied_flow)

__all__ = ["SweepController", "SweepPhase", "staircase_levels", "SPLITS", "check_pair_model"]

#: How a differential displacement ``d`` is split between the two plungers.
SPLITS = ("geometry", "symmetric")
_PHASES = ("ramp", "settle", "steady")


def check_pair_model(model, what: str = "the open-loop table") -> None:
    """Refuse, with one line, a model the open-loop baseline is not written for.

    The calibration sweep, the open-loop table and its controller are the paper's
    antagonistic pair's: two actuators, a differential displacement ``d = p2 - p1``, and the
    sign convention that filling actuator 2 moves the payload towards +x and filling actuator
    1 towards -x (``A1 < 0 < A2``).  A model of another number of actuators, or a pair with
    other signs, is not supported yet.

    Parameters
    ----------
    model : ModelFile
    what : str
        What is refused, for the message.

    Raises
    ------
    ParameterError
        Naming the model, its actuators and what is supported.
    """
    names = ", ".join(model.actuator_names)
    if model.n_actuators != 2:
        raise ParameterError(
            "model", model.name,
            f"an antagonistic pair (2 actuators): {what} is not supported yet for N != 2 "
            f"actuators (the calibration sweep, the open-loop table and its controller are "
            f"the pair's); the model {model.name} has {model.n_actuators} ({names})")
    import sympy

    from bellowpair.model.backend import sympy_backend

    be = sympy_backend()
    x = be.sym("x")
    middle = 0.5 * (model.x_min + model.x_max)
    signs = [float(sympy.sign(a.subs(x, middle))) for a in model.areas(x, be)]
    if not signs[0] < 0 < signs[1]:
        raise ParameterError(
            "model", model.name,
            f"a pair whose actuator 2 fills towards +x and actuator 1 towards -x (A1 < 0 < "
            f"A2, the open-loop table's sign convention): {what} is not supported yet for "
            f"the signs of {model.name} ({names}: A = {signs[0]:+g}, {signs[1]:+g})")

def staircase_levels(d_max_m: float, n_per_side: int) -> list:
    """The levels of an up-and-down staircase covering both signs.

    ``0, h, 2h, ..., d_max, ..., h, 0, -h, ..., -d_max, ..., -h, 0`` with ``h = d_max_m /
    n_per_side``: every level but the extremes is visited once from below and once from
    above, so :func:`~bellowpair.firmware_host.analysis.openloop_table.table_from_log` can
    measure the hysteresis.  Each value depends only on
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
    n = _integer("n_per_side", n_per_side, lambda i: i >= 1, ">= 1")
    order = list(range(0, n + 1)) + list(range(n - 1, -n - 1, -1)) + list(range(-n + 1, 1))
    # 12 significant digits (far below a step): the levels print as written, 0.0004 rather
    # than 0.00039999999999999996, and -i gives exactly the negative of i.
    return [float(f"{i * d_max_m / n:.12g}") for i in order]


class _GeometryPath:
    """The nominal model's consistent plunger path: ``d -> (x, q1, q2)`` with ``q_j =
    (V_j(x) - V_j(0)) / S`` [m] and ``q2 - q1 = d``."""

    def __init__(self, phys, area_m2: float, model=None):
        from bellowpair.compiled import Geometry

        if model is None:
            self.geometry = Geometry(phys)
        else:
            self.geometry = Geometry(phys, Envelope.from_params(phys), model=model)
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


class SweepController(LoopController):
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
    phys : PhysicalParams or ModelParams, optional
        The nominal model for ``"geometry"`` (default: the paper's); not allowed with
        ``"symmetric"``.  A :class:`~bellowpair.model.params.ModelParams` must be a pair's
        (:func:`check_pair_model`).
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
    #: The antagonistic pair's (:func:`check_pair_model`).
    n_actuators = 2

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
            elif not isinstance(phys, (PhysicalParams, ModelParams)):
                raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams or a "
                                     "ModelParams of a pair")
            model = None
            if isinstance(phys, ModelParams):
                check_pair_model(phys.model, "the calibration sweep's geometry split")
                model = None if is_paper_model(phys.model) else phys.model
            self.phys = phys
            self._path = _GeometryPath(phys, self.syringe_area_m2, model)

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
        geometry split) ``phys`` from a :class:`~.config.RigConfig`.

        Raises
        ------
        ParameterError
            The rig's model is not a pair the sweep is written for (:func:`check_pair_model`).
        """
        check_pair_model(config.model, "the calibration sweep")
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
        check_start_position(plunger_m, self.start_m, self.start_tolerance_m, "the sweep",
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
        U = implied_flow(self.syringe_area_m2, targets, self._last, inp.dt_s)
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
            "phys": (None if self.phys is None else dataclasses.asdict(self.phys)
                     if isinstance(self.phys, PhysicalParams)
                     else dict(self.phys.values, model=self.phys.model.name)),
            "plunger_range_m": None if self.plunger_range_m is None else
            list(self.plunger_range_m),
            "targets_m": [list(t) for t in self.targets_m],
            "x_model_m": None if self.x_model_m is None else list(self.x_model_m),
        }
