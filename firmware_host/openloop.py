"""The open-loop baseline of Section IV-B (Fig. 5b): a lookup table from the setpoint ``x*``
to the plunger positions of every actuator, built from a calibration sweep that the tool runs
itself, for any model of ``N >= 1`` actuators.

The paper compares the energy-shaping controller with the authors' earlier open-loop
controller, "a lookup table from prescribed position x* to stepper positions, built by
characterising each actuator".  Here the table is made in three steps, on the rig or on the
emulator, through the same host loop (same logging, same safety) as every other controller:

1. :class:`~bellowpair.firmware_host.sweep.SweepController` runs a staircase of levels, each
   reached along a ramp and held for a dwell, and declares which log rows are steady
   (``SweepController.level_at``, or its extra log columns).  A level is the pair's
   differential plunger displacement ``d = p2 - p1`` (``"displacement"``, the paper's pair)
   or the nominal payload displacement ``dx`` from the start along the model's consistent
   plunger path (``"position"``, any model; see :mod:`~bellowpair.firmware_host.sweep`);
   every plunger starts at ``start_m``;
2. :func:`~bellowpair.firmware_host.analysis.openloop_table.table_from_log` reads the run
   log, takes the median position of each level's steady rows, checks that ``x`` is
   single-valued and strictly increasing in the level, and builds an :class:`OpenLoopTable`
   with the sweep, the log's sha256, the rig and the model (its name and sha256, ``N``, the
   actuators' names, the signs of their areas) as provenance;
3. :class:`OpenLoopController` commands ``plunger_target_m = table(x*)`` every cycle, one
   target per plunger.

Sign convention: filling an actuator whose area ``A_j = dV_j/dx`` is positive moves the
payload towards +x, filling one with ``A_j < 0`` towards -x.  So along a table a plunger of the
first kind never retracts and one of the second never advances as ``x`` increases (the pair,
Section II: ``A1 < 0 < A2``, ``p2`` never falls and ``p1`` never rises).  A table records the
signs of its model, and is refused on a rig of another model or another ``N``
(:meth:`OpenLoopTable.check_model`, one line naming both).

The file: format version 2 has a model record; version 1, the pair's tables of before N
actuators (no model record, two plungers, ``A1 < 0 < A2``), still loads, on a pair with those
signs.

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
is compliant enough, or for small sweeps.  The same reasoning, for ``N`` actuators, gives
the ``"position"`` levels: ``N`` plungers moved independently would mostly compress the
fluid against each other; along the consistent path they fill and empty together.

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
  controller.  Space the levels by 0.25 mm in ``x`` or less towards the stroke ends.  With
  volumes linear in ``x`` (the other shipped examples) the consistent path is linear too
  and the interpolation adds no error of its own.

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
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from bellowpair.files import read_json, write_atomic
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import is_real as _is_real
from bellowpair.model.validate import real as _real

from .controllers import (ControlInput, ControlOutput, LoopController, check_start_position,
                          implied_flow, numbered_attribute, pair_or_sequence)

__all__ = ["OpenLoopTable", "OpenLoopController", "OUT_OF_RANGE", "TABLE_FORMAT",
           "TABLE_FORMAT_VERSION", "LEGACY_FORMAT_VERSION", "TABLE_UNITS", "table_units"]

#: What :class:`OpenLoopController` does with a setpoint outside the table.
OUT_OF_RANGE = ("raise", "clamp")
#: The ``format`` tag and version of a saved table: version 2 has a model record (``N``
#: plungers, the actuators' names, the model's name and sha256, the signs of its areas).
TABLE_FORMAT = "bellowpair.openloop_table"
TABLE_FORMAT_VERSION = 2
#: The pair's format of before N actuators: no model record, two plungers, the paper's
#: signs (``A1 < 0 < A2``).  Still read, and written for a table without a model record.
LEGACY_FORMAT_VERSION = 1
#: The units of a saved pair's table (a file in other units is refused); :func:`table_units`
#: gives them for ``N`` plungers.
TABLE_UNITS = {
    "x_m": "m (payload position, as the host loop measures it)",
    "p1_m": "m (plunger 1 from the firmware's step zero)",
    "p2_m": "m (plunger 2 from the firmware's step zero)",
    "start_m": "m (both plungers at the pre-filled start, from the firmware's step zero)",
}
#: The paper's signs of ``A1, A2``: what a table without a model record holds.
_PAPER_SIGNS = (-1, 1)
_MODEL_KEYS = ("name", "sha256", "n_actuators", "actuators", "area_signs")


def table_units(n_actuators: int) -> dict:
    """The units of a saved table of ``n_actuators`` plungers (:data:`TABLE_UNITS` for 2)."""
    if n_actuators == 2:
        return dict(TABLE_UNITS)
    units = {"x_m": TABLE_UNITS["x_m"]}
    for j in range(1, n_actuators + 1):
        units[f"p{j}_m"] = f"m (plunger {j} from the firmware's step zero)"
    every = "the plunger" if n_actuators == 1 else "every plunger"
    units["start_m"] = f"m ({every} at the pre-filled start, from the firmware's step zero)"
    return units


def _columns(n: int) -> tuple:
    return tuple(f"p{j}_m" for j in range(1, n + 1))


def _listing(names) -> str:
    """``a``, ``a and b``, ``a, b and c``."""
    names = list(names)
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def _names(prefix: str, n: int, given: dict | None = None) -> dict:
    """The names an :class:`OpenLoopTable`'s refusals carry, by quantity (``point`` is
    followed by the point's index): ``OpenLoopTable.x_m`` and so on, or the file's keys
    (``points.x_m``) for :meth:`OpenLoopTable.load`; ``given`` replaces some."""
    if prefix == "table":
        names = {"x_m": "OpenLoopTable.x_m", "points": "OpenLoopTable points",
                 "point": "OpenLoopTable point ", "start_m": "OpenLoopTable.start_m",
                 "provenance": "OpenLoopTable.provenance", "model": "OpenLoopTable.model"}
        names.update({c: f"OpenLoopTable.{c}" for c in _columns(n)})
    else:
        names = {"x_m": f"{prefix}points.x_m", "points": f"{prefix}points",
                 "point": f"{prefix}points, point ", "start_m": f"{prefix}start_m",
                 "provenance": f"{prefix}provenance", "model": f"{prefix}model"}
        names.update({c: f"{prefix}points.{c}" for c in _columns(n)})
    names.update(given or {})
    return names


def _json_normalised(name: str, value):
    """``value`` as it reads back from JSON (tuples as lists, keys as strings), so that a
    table equals its saved and loaded copy."""
    try:
        return json.loads(json.dumps(value, allow_nan=False, sort_keys=True))
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, value, f"JSON-serialisable data with finite numbers "
                             f"({exc})") from None


def _model_record(name: str, record) -> dict:
    """A table's model record, checked: ``name``, ``sha256``, ``n_actuators``,
    ``actuators`` (N names) and ``area_signs`` (N of +1 / -1)."""
    if not isinstance(record, dict) or sorted(record) != sorted(_MODEL_KEYS):
        raise ParameterError(name, record, f"an object with exactly {', '.join(_MODEL_KEYS)} "
                             "(the model the table was calibrated on)")
    if not isinstance(record["name"], str) or not record["name"]:
        raise ParameterError(f"{name}.name", record["name"], "the model's name (a string)")
    if not isinstance(record["sha256"], str) or not re.fullmatch(r"[0-9a-f]{64}",
                                                                 record["sha256"]):
        raise ParameterError(f"{name}.sha256", record["sha256"],
                             "the model file's sha256 (64 lower-case hex digits)")
    n = record["n_actuators"]
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ParameterError(f"{name}.n_actuators", n, "an integer >= 1")
    actuators = record["actuators"]
    if (not isinstance(actuators, (list, tuple)) or len(actuators) != n
            or not all(isinstance(a, str) and a for a in actuators)
            or len(set(actuators)) != n):
        raise ParameterError(f"{name}.actuators", actuators,
                             f"{n} distinct actuator names (n_actuators = {n})")
    signs = record["area_signs"]
    if (not isinstance(signs, (list, tuple)) or len(signs) != n
            or not all(s in (1, -1) and not isinstance(s, bool) for s in signs)):
        raise ParameterError(f"{name}.area_signs", signs,
                             f"{n} signs, each +1 or -1 (the signs of the areas dV_j/dx)")
    return {"name": record["name"], "sha256": record["sha256"], "n_actuators": n,
            "actuators": list(actuators), "area_signs": [int(s) for s in signs]}


def _describe_model(record: dict) -> str:
    return (f"{record['name']} ({record['n_actuators']} actuator"
            f"{'s' if record['n_actuators'] != 1 else ''}: {', '.join(record['actuators'])}; "
            f"sha256 {record['sha256'][:12]}...)")


# ============================================================================ the table


@dataclass(frozen=True, init=False)
class OpenLoopTable:
    """``x*`` [m] -> ``(p1, ..., pN)`` [m from step zero], piecewise linear, monotone.

    Construct it as the pair always has, ``OpenLoopTable(x_m, p1_m, p2_m, start_m,
    provenance)``, or for any ``N`` with the plungers' columns as one sequence,
    ``OpenLoopTable(x_m, p_m=(p1_m, ..., pN_m), start_m=..., provenance=..., model=...)``.

    Parameters
    ----------
    x_m : sequence of float, shape (n,), n >= 2
        Payload positions [m], strictly increasing.
    p1_m, p2_m : sequence of float, shape (n,)
        The pair's plunger positions (or ``p_m``, one column per actuator) that put the
        payload there [m from the firmware's step zero]: each column is monotone in ``x``
        in the direction of its actuator's area -- a plunger whose actuator pushes +x
        (``A_j > 0``) never retracts as ``x`` increases, one that pushes -x never advances
        (for the pair: ``p1`` never increases, ``p2`` never decreases) -- and no two points
        share every plunger position.
    start_m : float
        The pre-filled start every plunger sat at when the table was measured [m from step
        zero]; the table's ``x`` and volumes are relative to it.
    provenance : dict
        JSON-ready data: where the points come from (stored as it reads back from JSON).
    p_m : sequence of sequences of float, keyword only
        The ``N`` columns, instead of ``p1_m, p2_m``.
    model : dict, optional, keyword only
        The model the table was calibrated on (:func:`~bellowpair.firmware_host.sweep.model_record`:
        ``name``, ``sha256``, ``n_actuators``, ``actuators``, ``area_signs``); required for
        ``N != 2``.  None: a pair's table of before N actuators (``A1 < 0 < A2``).
    names : dict, optional, keyword only
        The dotted names a refusal carries, by quantity (default: ``OpenLoopTable.x_m``
        and so on; :meth:`load` names the file's keys).  Not stored.

    Notes
    -----
    ``load(save(t)) == t``: every float is written with its shortest exact representation.
    """

    x_m: tuple
    p_m: tuple
    start_m: float
    provenance: dict = field(hash=False, repr=False)
    model: dict | None = field(hash=False, repr=False)

    def __init__(self, x_m, p1_m=None, p2_m=None, start_m=None, provenance=None, *,
                 p_m=None, model=None, names=None):
        p_m = pair_or_sequence("OpenLoopTable", ("p1_m", "p2_m"), (p1_m, p2_m), "p_m", p_m,
                               "p1_m, ..., pN_m")
        if start_m is None:
            raise TypeError("OpenLoopTable needs start_m")
        if isinstance(p_m, (str, bytes)) or not hasattr(p_m, "__iter__"):
            raise TypeError(f"p_m must be a sequence of columns (one per actuator), got "
                            f"{p_m!r}")
        p_m = tuple(p_m)
        n = len(p_m)
        names = _names("table", max(n, 1), names)
        if model is not None:
            model = _model_record(names["model"], model)
            if model["n_actuators"] != n:
                raise ParameterError(names["points"], f"{n} plunger column(s)",
                                     f"{model['n_actuators']} (one per actuator of the model "
                                     f"{_describe_model(model)})")
            directions = tuple(model["area_signs"])
        elif n != 2:
            raise ParameterError(names["model"], None,
                                 f"the model the table was calibrated on (a table of {n} "
                                 "plungers needs its model record; only a pair's table of "
                                 "before N actuators has none)")
        else:
            directions = _PAPER_SIGNS
        labels = ([f" ({a})" for a in model["actuators"]] if model is not None
                  else [""] * n)
        columns = {}
        for name, values in (("x_m", x_m),) + tuple(zip(_columns(n), p_m)):
            if isinstance(values, (str, bytes)) or not hasattr(values, "__iter__"):
                raise ParameterError(names[name], values, "a sequence of positions in m")
            values = tuple(values)
            for i, v in enumerate(values):
                _real(f"{names[name]}[{i}]", v, lambda v: True, "a finite position in m")
            columns[name] = tuple(float(v) for v in values)
        x = columns["x_m"]
        cols = tuple(columns[c] for c in _columns(n))
        if any(len(c) != len(x) for c in cols) or len(x) < 2:
            raise ParameterError(names["points"], (len(x),) + tuple(len(c) for c in cols),
                                 f"{_listing(('x_m',) + _columns(n))} of one length >= 2")
        for i in range(1, len(x)):
            if not x[i] > x[i - 1]:
                raise ParameterError(
                    f"{names['x_m']}[{i}]", x[i],
                    f"> x_m[{i - 1}] = {x[i - 1]!r} m: the positions must strictly increase "
                    "(x(d) must be monotone to be inverted)")
            for j, (col, sign, label) in enumerate(zip(cols, directions, labels), 1):
                if sign < 0 and not col[i] <= col[i - 1]:
                    raise ParameterError(
                        f"{names[f'p{j}_m']}[{i}]", col[i],
                        f"<= p{j}_m[{i - 1}] = {col[i - 1]!r} m: plunger {j} must not "
                        f"advance as x increases (filling actuator {j}{label} moves the "
                        "payload towards -x)")
                if sign > 0 and not col[i] >= col[i - 1]:
                    raise ParameterError(
                        f"{names[f'p{j}_m']}[{i}]", col[i],
                        f">= p{j}_m[{i - 1}] = {col[i - 1]!r} m: plunger {j} must not "
                        f"retract as x increases (filling actuator {j}{label} moves the "
                        "payload towards +x)")
            if all(col[i] == col[i - 1] for col in cols):
                what = "a plunger pair" if n == 2 else "plunger positions"
                one = "one pair" if n == 2 else "one set of plunger positions"
                raise ParameterError(
                    f"{names['point']}{i}", tuple(col[i] for col in cols),
                    f"{what} other than point {i - 1}'s: positions {x[i - 1]!r} m "
                    f"and {x[i]!r} m cannot both come from {one}")
        object.__setattr__(self, "x_m", x)
        object.__setattr__(self, "p_m", cols)
        object.__setattr__(self, "start_m", _real(names["start_m"], start_m,
                                                  lambda v: v > 0, "> 0 m from step zero"))
        if provenance is None:
            provenance = {}
        if not isinstance(provenance, dict):
            raise ParameterError(names["provenance"], provenance, "a dict")
        object.__setattr__(self, "provenance",
                           _json_normalised(names["provenance"], provenance))
        object.__setattr__(self, "model", model)

    @classmethod
    def from_points(cls, x_m, p1_m=None, p2_m=None, *, start_m: float,
                    provenance: dict | None = None, p_m=None,
                    model: dict | None = None) -> "OpenLoopTable":
        """A table from measured points (see the class for what is required of them)."""
        return cls(x_m, p1_m, p2_m, start_m, dict(provenance or {}), p_m=p_m, model=model)

    def __getattr__(self, name: str):
        return numbered_attribute(self, name, "p", "_m", "p_m")  # p1_m, p2_m, ...

    def __repr__(self) -> str:
        model = "" if self.model is None else f", model={self.model['name']!r}"
        return (f"OpenLoopTable({len(self.x_m)} points, x in [{self.x_m[0]!r}, "
                f"{self.x_m[-1]!r}] m, {self.n_actuators} plunger"
                f"{'s' if self.n_actuators != 1 else ''}, "
                f"start_m={self.start_m!r}{model})")

    @property
    def n_actuators(self) -> int:
        """``N``, the plungers the table drives."""
        return len(self.p_m)

    @property
    def actuator_names(self) -> tuple | None:
        """The model's actuators (None: a pair's table without a model record)."""
        return None if self.model is None else tuple(self.model["actuators"])

    @property
    def directions(self) -> tuple:
        """Each plunger's direction as ``x`` increases: the signs of the areas."""
        return _PAPER_SIGNS if self.model is None else tuple(self.model["area_signs"])

    # ------------------------------------------------------------ the rig

    def check_model(self, model, *, what: str = "open-loop table") -> None:
        """Refuse, in one line naming both, a rig whose model is not the table's.

        A table with a model record holds on that model file only (same sha256, so the same
        actuators in the same order); a pair's table without one (format 1) on a pair with
        the paper's signs (``A1 < 0 < A2``), as before N actuators.

        Parameters
        ----------
        model : ModelFile or None
            The rig's model (``RigConfig.model``); None: nothing to check.
        """
        if model is None:
            return
        names = ", ".join(model.actuator_names)
        rig = (f"the rig's model {model.name} ({model.n_actuators} actuator"
               f"{'s' if model.n_actuators != 1 else ''}: {names}; sha256 "
               f"{model.sha256[:12]}...)")
        if self.model is None:
            from .sweep import area_signs

            if model.n_actuators == 2 and area_signs(model) == _PAPER_SIGNS:
                return
            raise ParameterError(
                f"{what} model", "none recorded (format 1, from before N actuators: a "
                "pair of 2 plungers, A1 < 0 < A2)",
                f"{rig}: a table of 2 plungers for a pair whose actuator 1 pushes -x and "
                "actuator 2 +x; calibrate this rig (bellowpair calibrate)")
        if (self.model["sha256"] != model.sha256
                or self.model["n_actuators"] != model.n_actuators):
            raise ParameterError(
                f"{what} model", _describe_model(self.model),
                f"{rig}: a table holds only on the model it was calibrated on; calibrate "
                "this rig (bellowpair calibrate)")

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
        """The plunger targets ``(p1, ..., pN)`` [m from step zero] for the setpoint
        ``x_star_m`` [m].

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
            return tuple(col[i + 1] for col in self.p_m)
        return tuple(_lerp(col[i], col[i + 1], t) for col in self.p_m)

    # ------------------------------------------------------------ the file

    def to_dict(self) -> dict:
        """The saved form (see :meth:`save`)."""
        points = {"x_m": list(self.x_m)}
        points.update({c: list(col) for c, col in zip(_columns(self.n_actuators), self.p_m)})
        data = {
            "format": TABLE_FORMAT,
            "format_version": (LEGACY_FORMAT_VERSION if self.model is None
                               else TABLE_FORMAT_VERSION),
            "units": table_units(self.n_actuators),
            "start_m": self.start_m,
            "points": points,
            "provenance": self.provenance,
        }
        if self.model is not None:
            data["model"] = dict(self.model)
        return data

    def to_json(self) -> str:
        """The file's text: sorted keys, exact floats, one trailing newline."""
        return json.dumps(self.to_dict(), indent=2, sort_keys=True, allow_nan=False) + "\n"

    def save(self, path) -> Path:
        """Write the table as JSON (atomically: a reader sees the old file or the new one).

        The file holds ``format``, ``format_version`` (2; 1 for a table without a model
        record), ``units``, ``start_m``, ``points`` (``x_m``, ``p1_m`` ... ``pN_m``),
        ``provenance`` and ``model`` (version 2: the model's name and sha256, ``N``, the
        actuators' names and the signs of their areas).

        Returns
        -------
        Path
        """
        return write_atomic(path, self.to_json())

    @classmethod
    def load(cls, path, *, model=None) -> "OpenLoopTable":
        """Read and validate a table written by :meth:`save` (either format version).

        Parameters
        ----------
        path : str or Path
        model : ModelFile, optional
            The rig's model: a table of another model (or another ``N``) is refused
            (:meth:`check_model`).

        Raises
        ------
        ParameterError
            Unreadable file, not JSON, another format or version, other units, missing or
            unknown keys, or points that are not a valid table, the message naming the file
            and the key; a table of another model than ``model``'s.
        """
        path = Path(path)
        data = read_json(path, "open-loop table", ParameterError)

        def err(key, value, allowed):
            return ParameterError(f"{path}: {key}", value, allowed)

        if not isinstance(data, dict):
            raise err("(top level)", type(data).__name__, "a JSON object")
        required = ("format", "format_version", "units", "start_m", "points", "provenance")
        known = required + ("model",)
        for key in data:
            if key not in known:
                raise err(key, data[key], f"one of the keys {', '.join(known)} "
                          f"(unknown key {key!r})")
        for key in required:
            if key not in data:
                raise err(key, None, "a value (required key missing)")
        if data["format"] != TABLE_FORMAT:
            raise err("format", data["format"], repr(TABLE_FORMAT))
        version = data["format_version"]
        if isinstance(version, bool) or version not in (LEGACY_FORMAT_VERSION,
                                                        TABLE_FORMAT_VERSION):
            raise err("format_version", version, f"{TABLE_FORMAT_VERSION} (or "
                      f"{LEGACY_FORMAT_VERSION}, a pair's table without a model record)")
        if version == TABLE_FORMAT_VERSION and "model" not in data:
            raise err("format_version", version, f"{LEGACY_FORMAT_VERSION} for a table "
                      f"without a model record (format_version {TABLE_FORMAT_VERSION} "
                      "tables have one)")
        if version == LEGACY_FORMAT_VERSION and "model" in data:
            raise err("model", data["model"], f"absent from a format_version "
                      f"{LEGACY_FORMAT_VERSION} table (a pair's table without a model "
                      f"record; format_version {TABLE_FORMAT_VERSION} has one)")
        record = (None if "model" not in data
                  else _model_record(f"{path}: model", data["model"]))
        n = 2 if record is None else record["n_actuators"]
        units = table_units(n)
        if data["units"] != units:
            raise err("units", data["units"], f"exactly {units!r}")
        points = data["points"]
        keys = ("x_m",) + _columns(n)
        if not isinstance(points, dict) or sorted(points) != sorted(keys):
            raise err("points", points, f"an object with exactly {', '.join(keys)}")
        for key, values in points.items():
            if not isinstance(values, list):
                raise err(f"points.{key}", values, "a list of positions in m")
        if not isinstance(data["provenance"], dict):
            raise err("provenance", data["provenance"], "an object")
        table = cls(points["x_m"], p_m=[points[c] for c in _columns(n)],
                    start_m=data["start_m"], provenance=data["provenance"], model=record,
                    names=_names(f"{path}: ", n))
        table.check_model(model, what=f"open-loop table {path}")
        return table


def _lerp(a: float, b: float, t: float) -> float:
    """``a + (b - a) t`` for ``t`` in [0, 1), clipped to the segment's ends, so the result is
    a monotone function of ``t`` in floating point and never leaves ``[a, b]``."""
    value = a + (b - a) * t
    return min(max(value, min(a, b)), max(a, b))


# ============================================================================ the controller


class OpenLoopController(LoopController):
    """A :class:`~.controllers.LoopController`: the plunger targets from the table.

    Each cycle returns ``plunger_target_m = table(x*)`` (one target per plunger, ``N`` of
    the table), the flow that target change implies (``U_j = S (p_j - p_j,prev) / dt``, 0 on
    the first cycle) and no force estimate: the open-loop baseline of Fig. 5b, whose response
    is limited only by the steppers' speed.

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
    model : ModelFile, optional
        The rig's model: a table of another model is refused here
        (:meth:`OpenLoopTable.check_model`); the host loop checks it too
        (:meth:`check_model`, with the rig's).

    Attributes
    ----------
    name : str
        ``"open_loop"``.
    n_actuators : int
        The table's plungers: the loop refuses a rig of another number.
    clamped_cycles : int
    """

    name = "open_loop"

    def __init__(self, table: OpenLoopTable, *, syringe_area_m2: float | None = None,
                 out_of_range: str = "raise", start_tolerance_m: float = 1e-5, model=None):
        if not isinstance(table, OpenLoopTable):
            raise ParameterError("table", table, "an OpenLoopTable")
        self.table = table
        self.n_actuators = table.n_actuators
        table.check_model(model)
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
        self._last = (table.start_m,) * self.n_actuators

    def __repr__(self) -> str:
        return f"OpenLoopController({self.table!r}, out_of_range={self.out_of_range!r})"

    def check_model(self, model) -> None:
        """Refuse a rig whose model is not the table's (:meth:`OpenLoopTable.check_model`);
        the host loop calls it with the rig's model before anything moves."""
        self.table.check_model(model)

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
        """Check that every plunger starts where the table was calibrated from
        (:meth:`check_start`)."""
        self.check_start(first.plunger_m)
        self._last = tuple(float(p) for p in first.plunger_m)
        self.clamped_cycles = 0

    def step(self, inp: ControlInput) -> ControlOutput:
        """``table(x*)`` and the flow it implies."""
        targets = self.target(inp.x_star_m)
        U = implied_flow(self.syringe_area_m2, targets, self._last, inp.dt_s)
        self._last = targets
        return ControlOutput(U_m3ps=U, F_hat_n=0.0, F_tilde_n=0.0, plunger_target_m=targets)
