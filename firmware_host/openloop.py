"""The open-loop baseline of Section IV-B (Fig. 5b): a lookup table from the setpoint ``x*``
to the two plunger positions, built from a calibration sweep that the tool runs itself.

The paper compares the energy-shaping controller with the authors' earlier open-loop
controller, "a lookup table from prescribed position x* to stepper positions, built by
characterising each actuator".  Here the table is made in three steps, on the rig or on the
emulator, through the same host loop (same logging, same safety) as every other controller:

1. :class:`~bellowpair.firmware_host.sweep.SweepController` runs a staircase of
   differential plunger displacements ``d = p2 - p1`` (m; both plungers start at
   ``start_m``, so ``d = 0`` there), each reached along a ramp and held for a dwell, and
   declares which log rows are steady (``SweepController.level_at``, or its extra log
   columns);
2. :func:`~bellowpair.firmware_host.analysis.openloop_table.table_from_log` reads the run
   log, takes the median position of each level's steady rows, checks that ``x(d)`` is
   single-valued and strictly increasing, and builds an :class:`OpenLoopTable` with the
   sweep, the log's sha256 and the rig as provenance;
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

For the paper's pair only (and pairs with its sign convention): a rig of another number of
actuators is refused before anything moves (:attr:`OpenLoopController.n_actuators` = 2, and
:func:`~bellowpair.firmware_host.sweep.check_pair_model` for the sweep): the baseline is the
paper's comparison for its pair, not yet generalised to N actuators.
"""

from __future__ import annotations

import bisect
import json
import math
from dataclasses import KW_ONLY, InitVar, dataclass, field
from pathlib import Path

from bellowpair.files import write_atomic
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import is_real as _is_real
from bellowpair.model.validate import real as _real

from .controllers import (ControlInput, ControlOutput, LoopController, check_start_position,
                          implied_flow)

__all__ = ["OpenLoopTable", "OpenLoopController", "OUT_OF_RANGE", "TABLE_FORMAT",
           "TABLE_FORMAT_VERSION", "TABLE_UNITS"]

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


#: The names an :class:`OpenLoopTable`'s refusals carry, by quantity (``point`` is followed
#: by the point's index); :meth:`OpenLoopTable.load` names the file's keys instead.
_TABLE_NAMES = {"x_m": "OpenLoopTable.x_m", "p1_m": "OpenLoopTable.p1_m",
                "p2_m": "OpenLoopTable.p2_m", "points": "OpenLoopTable points",
                "point": "OpenLoopTable point ", "start_m": "OpenLoopTable.start_m",
                "provenance": "OpenLoopTable.provenance"}
#: The same quantities by their keys in a saved table.
_FILE_NAMES = {"x_m": "points.x_m", "p1_m": "points.p1_m", "p2_m": "points.p2_m",
               "points": "points", "point": "points, point ", "start_m": "start_m",
               "provenance": "provenance"}


def _json_normalised(name: str, value):
    """``value`` as it reads back from JSON (tuples as lists, keys as strings), so that a
    table equals its saved and loaded copy."""
    try:
        return json.loads(json.dumps(value, allow_nan=False, sort_keys=True))
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, value, f"JSON-serialisable data with finite numbers "
                             f"({exc})") from None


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
    names : dict, optional, keyword only
        The dotted names a refusal carries, by quantity (default: ``OpenLoopTable.x_m``
        and so on; :meth:`load` names the file's keys).  Not stored.

    Notes
    -----
    ``load(save(t)) == t``: every float is written with its shortest exact representation.
    """

    x_m: tuple
    p1_m: tuple
    p2_m: tuple
    start_m: float
    provenance: dict = field(default_factory=dict, hash=False, repr=False)
    _: KW_ONLY
    names: InitVar[dict | None] = None

    def __post_init__(self, names):
        names = _TABLE_NAMES if names is None else names
        columns = {}
        for name in ("x_m", "p1_m", "p2_m"):
            values = getattr(self, name)
            if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
                raise ParameterError(names[name], values, "a sequence of positions in m")
            values = tuple(values)
            for i, v in enumerate(values):
                _real(f"{names[name]}[{i}]", v, lambda v: True, "a finite position in m")
            columns[name] = tuple(float(v) for v in values)
            object.__setattr__(self, name, columns[name])
        x, p1, p2 = columns["x_m"], columns["p1_m"], columns["p2_m"]
        if not len(x) == len(p1) == len(p2) or len(x) < 2:
            raise ParameterError(names["points"], (len(x), len(p1), len(p2)),
                                 "x_m, p1_m and p2_m of one length >= 2")
        for i in range(1, len(x)):
            if not x[i] > x[i - 1]:
                raise ParameterError(
                    f"{names['x_m']}[{i}]", x[i],
                    f"> x_m[{i - 1}] = {x[i - 1]!r} m: the positions must strictly increase "
                    "(x(d) must be monotone to be inverted)")
            if not p1[i] <= p1[i - 1]:
                raise ParameterError(
                    f"{names['p1_m']}[{i}]", p1[i],
                    f"<= p1_m[{i - 1}] = {p1[i - 1]!r} m: plunger 1 must not advance as x "
                    "increases (filling actuator 1 moves the payload towards -x)")
            if not p2[i] >= p2[i - 1]:
                raise ParameterError(
                    f"{names['p2_m']}[{i}]", p2[i],
                    f">= p2_m[{i - 1}] = {p2[i - 1]!r} m: plunger 2 must not retract as x "
                    "increases (filling actuator 2 moves the payload towards +x)")
            if p1[i] == p1[i - 1] and p2[i] == p2[i - 1]:
                raise ParameterError(
                    f"{names['point']}{i}", (p1[i], p2[i]),
                    f"a plunger pair other than point {i - 1}'s: positions {x[i - 1]!r} m "
                    f"and {x[i]!r} m cannot both come from one pair")
        object.__setattr__(self, "start_m", _real(names["start_m"], self.start_m,
                                                  lambda v: v > 0, "> 0 m from step zero"))
        if not isinstance(self.provenance, dict):
            raise ParameterError(names["provenance"], self.provenance, "a dict")
        object.__setattr__(self, "provenance",
                           _json_normalised(names["provenance"], self.provenance))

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
        return write_atomic(path, self.to_json())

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
        return cls(points["x_m"], points["p1_m"], points["p2_m"], data["start_m"],
                   data["provenance"],
                   names={key: f"{path}: {name}" for key, name in _FILE_NAMES.items()})


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a number a table may hold")


def _lerp(a: float, b: float, t: float) -> float:
    """``a + (b - a) t`` for ``t`` in [0, 1), clipped to the segment's ends, so the result is
    a monotone function of ``t`` in floating point and never leaves ``[a, b]``."""
    value = a + (b - a) * t
    return min(max(value, min(a, b)), max(a, b))


# ============================================================================ the controller


class OpenLoopController(LoopController):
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
    #: The antagonistic pair's (the table's two plungers).
    n_actuators = 2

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
        check_start_position(plunger_m, self.table.start_m, self.start_tolerance_m,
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
        U = implied_flow(self.syringe_area_m2, targets, self._last, inp.dt_s)
        self._last = targets
        return ControlOutput(U[0], U[1], 0.0, 0.0, plunger_target_m=targets)
