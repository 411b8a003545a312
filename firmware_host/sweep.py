"""The calibration sweep of the open-loop baseline (Section IV-B): a staircase of levels run
by the host loop, whose steady rows
:func:`~bellowpair.firmware_host.analysis.openloop_table.table_from_log` turns into an
:class:`~bellowpair.firmware_host.openloop.OpenLoopTable`, for any model of ``N >= 1``
actuators.

What a level is (:data:`LEVEL_KINDS`)
-------------------------------------
``"displacement"`` (the paper's pair, and any pair whose actuator 2 pushes +x and actuator 1
-x, ``A1 < 0 < A2``; the default there)
    The differential plunger displacement ``d = p2 - p1`` [m]; both plungers start at
    ``start_m``, so ``d = 0`` there.  Split between the two plungers by the nominal model's
    consistent path (``"geometry"``) or symmetrically (``"symmetric"``).  This is the pair's
    sweep as it always was (its targets, tables and figures unchanged).
``"position"`` (any model: ``N`` actuators, any signs of the areas; the default for every
model that is not such a pair)
    The nominal payload displacement ``dx`` [m] from the start along the model's consistent
    plunger path: at a level, every plunger ``j`` sits at ``start_m + q_j(x_ref + dx)`` with
    ``q_j(x) = (V_j(x) - V_j(x_ref)) / S``, the plunger travel that fills (or empties) actuator
    ``j`` by exactly what its volume changes between ``x_ref`` and ``x``.  For two actuators
    this is the same path as ``"geometry"`` (parametrised by ``x`` instead of ``d``); for
    ``N`` it is the one parametrisation that moves all ``N`` plungers consistently: a
    sweep of ``N`` independent plungers would mostly compress the fluid against the others.
    Each ``q_j`` is monotone in ``x`` with the sign of ``A_j`` (the model file guarantees one
    sign per area on the axis), so the targets are monotone in the level for every sign
    convention (the piston pair's ``A1 > 0 > A2`` included).

The model only chooses the path; the table records the *measured* position of each level.
That matters most for a single actuator against a spring (``N = 1``): with a compressible
fluid the plunger's displacement sets the fluid's volume, and where the payload then stops is
decided by the spring, the load and the fluid's compliance together (on the emulated rig's
compliant medium it moves about two thirds of the nominal ``dx``).  The volume path alone does
not fix ``x`` there; calibration is exactly what measures it, and ``x`` still rises strictly
with the plunger, so the table is monotone.

``x_ref`` is the model's position at the pre-filled start (default: 0 if that is inside the
axis, else the axis' middle).  With volumes linear in ``x`` (every shipped example but the
paper's pair and the quadratic pair) the targets do not depend on it at all (``q_j = A_j dx /
S``); it only decides which ``dx`` keep the nominal payload inside the stroke.

:class:`SweepController` runs the staircase, each level reached along a ramp and held for a
dwell, and declares which log rows are steady (:meth:`SweepController.level_at`, or its extra
log columns).  See :mod:`bellowpair.firmware_host.openloop` for why the sweep follows the
consistent path.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from bellowpair.model import Envelope, PhysicalParams
from bellowpair.model.errors import ParameterError
from bellowpair.model.params import ModelParams
from bellowpair.model.validate import integer as _integer, real as _real

from .controllers import (ControlInput, ControlOutput, LoopController, check_start_position,
                          implied_flow, numbered_attribute)

__all__ = ["SweepController", "SweepPhase", "staircase_levels", "SPLITS", "LEVEL_KINDS",
           "check_pair_model", "area_signs", "default_level_kind", "default_x_ref",
           "model_record"]

#: How a differential displacement ``d`` is split between the two plungers.
SPLITS = ("geometry", "symmetric")
#: What a level of the staircase is (module docstring).
LEVEL_KINDS = ("displacement", "position")
#: The symbol of a level, by kind: ``d`` (``d = p2 - p1``) or ``dx`` (from the start).
LEVEL_SYMBOLS = {"displacement": "d", "position": "dx"}
#: The paper's pair's signs of ``A1, A2``.
PAPER_SIGNS = (-1, 1)
_PHASES = ("ramp", "settle", "steady")


def check_pair_model(model, what: str = "displacement levels") -> None:
    """Refuse, with one line, a model that ``"displacement"`` levels are not written for.

    ``d = p2 - p1`` (and its symmetric split) is the antagonistic pair's parametrisation:
    two actuators, and the sign convention that filling actuator 2 moves the payload towards
    +x and filling actuator 1 towards -x (``A1 < 0 < A2``).  Every other model calibrates
    with ``"position"`` levels (the module docstring), which work for any model.

    Parameters
    ----------
    model : ModelFile
    what : str
        What is refused, for the message.

    Raises
    ------
    ParameterError
        Naming the model, its actuators and what to use instead.
    """
    names = ", ".join(model.actuator_names)
    if model.n_actuators != 2:
        raise ParameterError(
            "model", model.name,
            f"an antagonistic pair (2 actuators) for {what}; the model {model.name} has "
            f"{model.n_actuators} ({names}): use kind = 'position' (levels of the payload's "
            f"position, any N)")
    signs = area_signs(model)
    if signs != PAPER_SIGNS:
        raise ParameterError(
            "model", model.name,
            f"a pair whose actuator 2 fills towards +x and actuator 1 towards -x (A1 < 0 < "
            f"A2) for {what}; {model.name} ({names}) has A = {signs[0]:+d}, {signs[1]:+d}: "
            f"use kind = 'position' (levels of the payload's position, any signs)")


def _values(phys) -> dict | None:
    return dict(phys.values) if isinstance(phys, ModelParams) else None


def area_signs(model, phys=None) -> tuple:
    """The sign (``+1`` or ``-1``) of each area ``A_j = dV_j/dx`` on the axis.

    The model file's checks make every area one sign over the axis, so its middle decides.

    Parameters
    ----------
    model : ModelFile or None
        None: the paper's pair, ``(-1, +1)``.
    phys : ModelParams, optional
        Parameter values replacing the file's (a rig's ``[model]`` keys).
    """
    if model is None:
        return PAPER_SIGNS
    import sympy

    from bellowpair.model.backend import sympy_backend

    values = _values(phys)
    be = sympy_backend()
    x = be.sym("x")
    lo, hi = model.axis(values)
    middle = 0.5 * (lo + hi)
    return tuple(int(sympy.sign(a.subs(x, middle))) for a in model.areas(x, be, values))


def _is_paper_signed_pair(model, phys=None) -> bool:
    return model is None or (model.n_actuators == 2 and area_signs(model, phys) == PAPER_SIGNS)


def default_level_kind(model, phys=None) -> str:
    """``"displacement"`` for a pair with the paper's signs (``A1 < 0 < A2``; None: the
    paper's), ``"position"`` for every other model."""
    return "displacement" if _is_paper_signed_pair(model, phys) else "position"


def default_x_ref(phys) -> float:
    """The nominal position of the pre-filled start [m]: 0 if it is inside the (open) axis,
    else the axis' middle."""
    stroke = Envelope.from_params(phys).x
    return 0.0 if stroke.low < 0.0 < stroke.high else 0.5 * (stroke.low + stroke.high)


def model_record(model, phys=None) -> dict:
    """What a table records of the model it was calibrated on (JSON-ready): its name, the
    model file's sha256, ``N``, the actuators' names and the signs of their areas."""
    return {"name": model.name, "sha256": model.sha256, "n_actuators": model.n_actuators,
            "actuators": list(model.actuator_names),
            "area_signs": list(area_signs(model, phys))}


def staircase_levels(d_max_m: float, n_per_side: int, *, name: str = "d_max_m") -> list:
    """The levels of an up-and-down staircase covering both signs.

    ``0, h, 2h, ..., d_max, ..., h, 0, -h, ..., -d_max, ..., -h, 0`` with ``h = d_max_m /
    n_per_side``: every level but the extremes is visited once from below and once from
    above, so :func:`~bellowpair.firmware_host.analysis.openloop_table.table_from_log` can
    measure the hysteresis.  Each value depends only on
    its integer multiple ``i`` of ``h``, so repeated visits carry the same float.

    Parameters
    ----------
    d_max_m : float
        The largest level ``|d|`` (or ``|dx|``) [m], > 0.
    n_per_side : int
        Levels on each side of zero, >= 1.
    name : str, keyword only
        What a refusal calls ``d_max_m`` (``"dx_max_m"`` for position levels).

    Returns
    -------
    list of float, length ``4 n_per_side + 1`` [m]
    """
    d_max_m = _real(name, d_max_m, lambda v: v > 0, "> 0 m")
    n = _integer("n_per_side", n_per_side, lambda i: i >= 1, ">= 1")
    order = list(range(0, n + 1)) + list(range(n - 1, -n - 1, -1)) + list(range(-n + 1, 1))
    # 12 significant digits (far below a step): the levels print as written, 0.0004 rather
    # than 0.00039999999999999996, and -i gives exactly the negative of i.
    return [float(f"{i * d_max_m / n:.12g}") for i in order]


class GeometryPath:
    """The nominal model's consistent plunger path, ``q_j(x) = (V_j(x) - V_j(x_ref)) / S``
    [m] for every actuator, parametrised by ``d = q2 - q1`` (``"displacement"``, the pair)
    or by ``dx = x - x_ref`` (``"position"``): ``solve(level) -> (x, (q1, ..., qN))``."""

    def __init__(self, phys, area_m2: float, kind: str, x_ref_m: float):
        self.kind = kind
        self.area_m2 = area_m2
        if isinstance(phys, ModelParams):
            import sympy

            from bellowpair.model.backend import sympy_backend

            be = sympy_backend()
            x = be.sym("x")
            volumes = phys.model.volumes(x, be, dict(phys.values))
            function = sympy.lambdify(x, volumes, "math")
            self._volumes = lambda s: tuple(float(v) for v in function(s))
        else:
            from bellowpair.compiled import Geometry

            geometry = Geometry(phys)
            self._volumes = lambda s: tuple(geometry.eval(s)[1:3])
        stroke = Envelope.from_params(phys).x
        # The stroke is open (eq. 3's square roots vanish at its ends).
        margin = 1e-9 * (stroke.high - stroke.low)
        self.x_low, self.x_high = stroke.low + margin, stroke.high - margin
        self.x_ref = x_ref_m
        self.V_ref = self._volumes(x_ref_m)
        self.n = len(self.V_ref)
        if kind == "displacement":
            self.low, self.high = self._d(self.x_low), self._d(self.x_high)
        else:
            self.low, self.high = self.x_low - x_ref_m, self.x_high - x_ref_m

    def _q(self, x: float) -> tuple:
        return tuple((V - V0) / self.area_m2 for V, V0 in zip(self._volumes(x), self.V_ref))

    def _d(self, x: float) -> float:
        q1, q2 = self._q(x)
        return q2 - q1

    def solve(self, level: float) -> tuple:
        if level == 0.0:
            return self.x_ref, (0.0,) * self.n
        if self.kind == "position":
            x = self.x_ref + level
            return x, self._q(x)
        from scipy.optimize import brentq

        x = brentq(lambda s: self._d(s) - level, self.x_low, self.x_high, xtol=1e-15,
                   maxiter=200)
        return x, self._q(x)


@dataclass(frozen=True)
class SweepPhase:
    """Where a calibration sweep is at one time.

    Attributes
    ----------
    index : int
        The level (position in ``levels_m``).
    level_m : float
        The level's value [m]: ``d = p2 - p1`` relative to the start (``"displacement"``) or
        the nominal payload displacement ``dx`` from the start (``"position"``).  ``d_m`` is
        its other name (the pair's).
    p_m : tuple of float
        The level's plunger targets ``(p1, ..., pN)`` [m from step zero] (during the ramp the
        targets are on their way there); ``p1_m``, ``p2_m``, ... are its entries.
    phase : {"ramp", "settle", "steady"}
        Moving to the level; holding it, not yet settled; holding it, settled (these rows
        characterise ``x`` at the level).
    """

    index: int
    level_m: float
    p_m: tuple
    phase: str

    @property
    def d_m(self) -> float:
        """The level's value (the pair's name for it)."""
        return self.level_m

    def __getattr__(self, name: str):
        return numbered_attribute(self, name, "p", "_m", "p_m")  # p1_m, p2_m, ...

    @property
    def steady(self) -> bool:
        """The row belongs to the level's steady window."""
        return self.phase == "steady"


class SweepController(LoopController):
    """A :class:`~.controllers.LoopController` that runs a calibration sweep.

    Level ``k`` occupies ``[k T, (k + 1) T)`` with ``T = ramp_s + dwell_s`` (time since
    control started): for ``ramp_s`` the level's value moves linearly from the previous
    level's (0 before level 0) to ``levels_m[k]``, then it is held for ``dwell_s``.  The
    first ``settle_fraction`` of the dwell is left to settle; the rest is the level's steady
    window.  After the last level the targets stay where they are and :meth:`level_at`
    returns None; the run should end at :attr:`duration_s`.

    Parameters
    ----------
    levels_m : sequence of float
        The levels [m], in the order they are run (``kind`` says what they are); at least
        one negative and one positive (the table must cover both sides of the start).
        Repeated values are repeated visits (see :func:`staircase_levels`).
    dwell_s : float
        How long each level is held [s], > 0.
    start_m : float
        Where every plunger sits at the pre-filled start [m from step zero], > 0.
    syringe_area_m2 : float
        Syringe cross-section ``S`` [m^2] (``RigConfig.syringe_area_m2``).
    settle_fraction : float
        Fraction of each dwell discarded before the steady window, in [0, 1).
    ramp_s : float
        Time to move from one level to the next [s], >= 0.  The plungers then move
        together along the path instead of each at the stepper's full speed (which, with
        unequal travels, would leave the actuators inconsistent on the way).
    split : {"geometry", "symmetric"}
        ``"geometry"``: the nominal model's consistent path (module docstring);
        ``"symmetric"`` (``"displacement"`` levels only): ``p1 = start_m - d/2``, ``p2 =
        start_m + d/2``.
    phys : PhysicalParams or ModelParams, optional
        The nominal model for ``"geometry"`` (default: the paper's); not allowed with
        ``"symmetric"``.  With ``"displacement"`` levels a
        :class:`~bellowpair.model.params.ModelParams` must be a pair with the paper's signs
        (:func:`check_pair_model`).
    plunger_range_m : (float, float), optional
        The plunger positions the pumps accept [m from step zero] (``min_steps /
        steps_per_m``, ``max_steps / steps_per_m``); every level must lie inside.
    start_tolerance_m : float
        How far each plunger may be from ``start_m`` when control starts [m], > 0.
    kind : {"displacement", "position"}, optional
        What a level is (module docstring); default :func:`default_level_kind` of the model
        (``"displacement"`` for the paper's pair and for ``"symmetric"``).
    x_ref_m : float, optional
        The nominal model's position at the pre-filled start [m], inside the stroke
        (default :func:`default_x_ref`: 0 for the pair).
    model : ModelFile, optional
        The rig's model file, recorded by the table (:func:`model_record`); default: the
        ModelParams' model, none for a PhysicalParams (a table without a model record, the
        pair's format of before).

    Attributes
    ----------
    name : str
        ``"calibration_sweep"``.
    kind : str
    symbol : str
        ``"d"`` or ``"dx"``: the level's name in messages and provenance (``d_m``/``dx_m``).
    n_actuators : int
        ``N``: the plungers it drives (2 for ``"displacement"``).
    levels_m : tuple of float
    targets_m : tuple of tuple of float
        Each level's plunger targets ``(p1, ..., pN)`` [m from step zero].
    x_model_m : tuple of float or None
        Each level's position in the nominal model (``"geometry"``), or None.
    directions : tuple of int
        ``+1`` where a plunger advances as the level rises, ``-1`` where it retracts (the
        sign of its area; ``(-1, +1)`` for the pair).
    log_columns : tuple of (str, str)
        Extra run-log columns (name, unit) the loop can log with :meth:`log_values`.
    """

    name = "calibration_sweep"
    log_columns = (("sweep_level", "level index (-1: after the sweep)"),
                   ("sweep_steady", "1: the row is in its level's steady window"))

    def __init__(self, levels_m, dwell_s: float, *, start_m: float, syringe_area_m2: float,
                 settle_fraction: float = 0.5, ramp_s: float = 1.0, split: str = "geometry",
                 phys: PhysicalParams | None = None, plunger_range_m=None,
                 start_tolerance_m: float = 1e-5, kind: str | None = None,
                 x_ref_m: float | None = None, model=None):
        if split not in SPLITS:
            raise ParameterError("split", split, f"one of {', '.join(map(repr, SPLITS))}")
        if kind is not None and kind not in LEVEL_KINDS:
            raise ParameterError("kind", kind, f"one of {', '.join(map(repr, LEVEL_KINDS))} "
                                 "(what a level is)")
        if split == "geometry":
            if phys is None:
                phys = PhysicalParams()
            elif not isinstance(phys, (PhysicalParams, ModelParams)):
                raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams or a "
                                     "ModelParams of the rig's model")
        params_model = phys.model if isinstance(phys, ModelParams) else None
        if model is None:
            model = params_model
        elif params_model is not None and model.sha256 != params_model.sha256:
            raise ParameterError("model", model.name, f"the model of phys ({params_model.name})")
        self.model = model
        if kind is None:
            kind = "displacement" if split == "symmetric" else \
                default_level_kind(params_model, phys)
        self.kind = kind
        self.symbol = LEVEL_SYMBOLS[kind]
        word = "d" if kind == "displacement" else "dx"
        if isinstance(levels_m, (str, bytes)) or not hasattr(levels_m, "__iter__"):
            what = ("differential displacements" if kind == "displacement"
                    else "nominal payload displacements from the start")
            raise ParameterError("levels_m", levels_m, f"a sequence of {what} in m")
        levels = tuple(levels_m)
        for i, d in enumerate(levels):
            _real(f"levels_m[{i}]", d, lambda v: True, "a finite displacement in m")
        levels = tuple(float(d) for d in levels)
        if not levels or not (min(levels) < 0.0 < max(levels)):
            raise ParameterError("levels_m", list(levels),
                                 f"levels covering both signs of {word} (at least one < 0 m "
                                 "and one > 0 m): the table must reach both sides of the "
                                 "start")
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
        self.split = split
        if split == "symmetric":
            if phys is not None:
                raise ParameterError("phys", phys, "None with split = 'symmetric' (the "
                                     "symmetric split uses no model)")
            if kind != "displacement":
                raise ParameterError("kind", kind, "'displacement' with split = 'symmetric' "
                                     "(the symmetric split halves d = p2 - p1 between a "
                                     "pair's plungers)")
            if x_ref_m is not None:
                raise ParameterError("x_ref_m", x_ref_m, "None with split = 'symmetric' (the "
                                     "symmetric split uses no model)")
            if model is not None:
                check_pair_model(model, "the calibration sweep's symmetric split")
            self.phys = None
            self._path = None
            self.x_ref_m = None
            self.n_actuators = 2
            self.directions = PAPER_SIGNS
        else:
            if kind == "displacement" and params_model is not None:
                check_pair_model(params_model, "the calibration sweep's displacement levels "
                                 "(d = p2 - p1)")
            stroke = Envelope.from_params(phys).x
            if x_ref_m is None:
                x_ref_m = default_x_ref(phys)
            self.x_ref_m = _real("x_ref_m", x_ref_m, lambda v: stroke.low < v < stroke.high,
                                 f"a position inside the nominal model's stroke "
                                 f"({stroke.low!r}, {stroke.high!r}) m")
            self.phys = phys
            self._path = GeometryPath(phys, self.syringe_area_m2, kind, self.x_ref_m)
            self.n_actuators = self._path.n
            self.directions = (PAPER_SIGNS if params_model is None
                               else area_signs(params_model, phys))
        if model is not None and model.n_actuators != self.n_actuators:
            raise ParameterError("model", model.name, f"a model of {self.n_actuators} "
                                 f"actuators (the sweep's), not {model.n_actuators}")

        targets, x_model = [], []
        for i, d in enumerate(levels):
            if self._path is not None and not self._path.low < d < self._path.high:
                if kind == "displacement":
                    why = (f"the differential displacement that keeps the nominal model's "
                           f"payload inside its stroke ({self._path.x_low!r}, "
                           f"{self._path.x_high!r}) m")
                else:
                    why = (f"a displacement from x_ref_m = {self.x_ref_m!r} m that keeps the "
                           f"nominal model's payload inside its stroke "
                           f"({self._path.x_low!r}, {self._path.x_high!r}) m")
                raise ParameterError(f"levels_m[{i}]", d,
                                     f"in ({self._path.low!r}, {self._path.high!r}) m: {why}")
            x, p = self._targets(d)
            targets.append(p)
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
            # Every path moves each plunger monotonically in the level, so ramps stay
            # between levels.
            for i, (d, p_level) in enumerate(zip(levels, targets)):
                for j, p in enumerate(p_level, 1):
                    if not lo <= p <= hi:
                        raise ParameterError(
                            f"levels_m[{i}]", d,
                            f"a level whose plunger {j} target ({p!r} m) lies in "
                            f"plunger_range_m [{lo!r}, {hi!r}] m (the pumps' step range)")
        self._last = (self.start_m,) * self.n_actuators

    @classmethod
    def for_rig(cls, config, levels_m, dwell_s: float, *, start_m: float,
                **options) -> "SweepController":
        """A sweep for one rig: ``syringe_area_m2``, ``plunger_range_m``, the model (recorded
        by the table) and (for the geometry split) ``phys`` from a
        :class:`~.config.RigConfig`; ``kind`` defaults to the model's
        (:func:`default_level_kind`).

        Raises
        ------
        ParameterError
            ``"displacement"`` levels (or the symmetric split) on a model that is not a pair
            with the paper's signs (:func:`check_pair_model`), or any refusal of the class.
        """
        syr = config.syringe
        options.setdefault("phys", None if options.get("split") == "symmetric"
                           else config.phys)
        options.setdefault("model", config.model)
        return cls(levels_m, dwell_s, start_m=start_m, syringe_area_m2=config.syringe_area_m2,
                   plunger_range_m=(syr.min_steps / syr.steps_per_m,
                                    syr.max_steps / syr.steps_per_m), **options)

    def __repr__(self) -> str:
        return (f"SweepController({len(self.levels_m)} levels in "
                f"[{min(self.levels_m)!r}, {max(self.levels_m)!r}] m, dwell_s={self.dwell_s!r}, "
                f"ramp_s={self.ramp_s!r}, split={self.split!r}, kind={self.kind!r}, "
                f"n_actuators={self.n_actuators}, start_m={self.start_m!r})")

    # ------------------------------------------------------------------ timing

    @property
    def period_s(self) -> float:
        """Time per level, ramp plus dwell [s]."""
        return self.ramp_s + self.dwell_s

    @property
    def duration_s(self) -> float:
        """The whole sweep [s]."""
        return len(self.levels_m) * self.period_s

    def _targets(self, level: float) -> tuple:
        """``(x_model or None, (p1, ..., pN))`` for a level's value."""
        if self._path is None:
            return None, (self.start_m - level / 2.0, self.start_m + level / 2.0)
        x, q = self._path.solve(level)
        return x, tuple(self.start_m + qj for qj in q)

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
        return SweepPhase(k, self.levels_m[k], self.targets_m[k], phase)

    def targets_at(self, t_s: float) -> tuple:
        """The plunger targets ``(p1, ..., pN)`` [m from step zero] at ``t_s`` [s]."""
        k, tau = self._locate(t_s)
        if k is None:
            return self.targets_m[-1]
        if tau < self.ramp_s:
            d_from = self.levels_m[k - 1] if k > 0 else 0.0
            d = d_from + (self.levels_m[k] - d_from) * (tau / self.ramp_s)
            return self._targets(d)[1]
        return self.targets_m[k]

    def log_values(self, t_s: float) -> dict:
        """The values of :attr:`log_columns` at ``t_s``."""
        phase = self.level_at(t_s)
        if phase is None:
            return {"sweep_level": -1, "sweep_steady": 0}
        return {"sweep_level": phase.index, "sweep_steady": int(phase.steady)}

    # ------------------------------------------------------------ controller

    def check_start(self, plunger_m) -> None:
        """Refuse plungers that do not start at ``start_m`` (the sweep's levels are relative
        to it); the host loop calls it with the pre-fill's start before anything moves."""
        check_start_position(plunger_m, self.start_m, self.start_tolerance_m, "the sweep",
                     f"start_m = {self.start_m!r} m", "the sweep's displacements are "
                     "relative to the pre-filled start")

    def check_model(self, model) -> None:
        """Refuse a rig whose model is not the sweep's (when the sweep has one): its path and
        the table it makes are that model's."""
        if self.model is not None and model is not None and model.sha256 != self.model.sha256:
            raise ParameterError(
                "calibration sweep model", self.model.name,
                f"the rig's model {model.name} (sha256 {model.sha256[:12]}...): the sweep "
                f"was made for {self.model.name} (sha256 {self.model.sha256[:12]}...)")

    def reset(self, first: ControlInput) -> None:
        """Check that every plunger starts at ``start_m`` (:meth:`check_start`)."""
        self.check_start(first.plunger_m)
        self._last = (self.start_m,) * self.n_actuators

    def step(self, inp: ControlInput) -> ControlOutput:
        """The sweep's targets at ``inp.t_s``; ``U_j = S (p_j - p_j,prev) / dt`` (0 when
        ``dt_s`` is 0), no force estimate."""
        targets = self.targets_at(inp.t_s)
        U = implied_flow(self.syringe_area_m2, targets, self._last, inp.dt_s)
        self._last = targets
        return ControlOutput(U_m3ps=U, F_hat_n=0.0, F_tilde_n=0.0, plunger_target_m=targets)

    def model_record(self) -> dict | None:
        """What the table records of the model (:func:`model_record`), or None (a sweep
        without a model file: a table in the pair's format of before)."""
        if self.model is None:
            return None
        return model_record(self.model, self.phys if isinstance(self.phys, ModelParams)
                            else None)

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
            "kind": self.kind,
            "x_ref_m": self.x_ref_m,
            "n_actuators": self.n_actuators,
            "model": None if self.model is None else self.model.name,
            "phys": (None if self.phys is None else dataclasses.asdict(self.phys)
                     if isinstance(self.phys, PhysicalParams)
                     else dict(self.phys.values, model=self.phys.model.name)),
            "plunger_range_m": None if self.plunger_range_m is None else
            list(self.plunger_range_m),
            "targets_m": [list(t) for t in self.targets_m],
            "x_model_m": None if self.x_model_m is None else list(self.x_model_m),
        }
