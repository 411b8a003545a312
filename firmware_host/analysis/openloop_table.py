"""The open-loop table builder: a calibration sweep's run log -> an
:class:`~bellowpair.firmware_host.openloop.OpenLoopTable` (step 2 of the baseline described in
:mod:`bellowpair.firmware_host.openloop`), for any number ``N`` of pumps.

The log is read with the package's one reader
(:func:`~bellowpair.firmware_host.runlog.read_log`); every level's steady rows (as the
:class:`~bellowpair.firmware_host.sweep.SweepController` that ran declares them) give its
median position, the logged step counts ``steps1 .. stepsN`` show whether every plunger got
to its target, repeated visits must agree (hysteresis), and ``x`` must increase strictly with
the level (``d`` for the pair's displacement levels, ``dx`` for position levels); saturated
ends are dropped with the reason.  The table carries the sweep, the log's sha256, the rig and
the sweep's model (name, sha256, ``N``, actuators, signs of the areas) as its provenance.
"""

from __future__ import annotations

import datetime as _dt
import math
import statistics
from dataclasses import dataclass
from pathlib import Path

from bellowpair.files import sha256_file
from bellowpair.firmware_host.openloop import OpenLoopTable
from bellowpair.firmware_host.sweep import SweepController
from bellowpair.firmware_host.runlog import read_log
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer, is_real, real
from bellowpair.stats import percentile

__all__ = ["table_from_log"]

#: Standard error of a median of n Gaussian samples: about sqrt(pi/2) sigma / sqrt(n).
_MEDIAN_SE = math.sqrt(math.pi / 2.0)


def _now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


def _whole(value):
    """A logged flag as the sweep declares it: an integral number as ``int``, anything else
    as it was logged."""
    try:
        number = float(value)
    except ValueError:
        return str(value)
    return int(number) if math.isfinite(number) and number.is_integer() else number


def _steps_per_m_from(meta) -> float | None:
    """``syringe.steps_per_mm`` of a ``RigConfig.as_dict()``, at the top or one level down."""
    if not isinstance(meta, dict):
        return None
    candidates = [meta] + [v for v in meta.values() if isinstance(v, dict)]
    for c in candidates:
        syringe = c.get("syringe")
        if isinstance(syringe, dict) and is_real(syringe.get("steps_per_mm")):
            return float(syringe["steps_per_mm"]) * 1e3
    return None


@dataclass
class _Visit:
    index: int
    d_m: float  # the level's value (d or dx)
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
    counts (``steps1 .. stepsN``) must show that every plunger got there.  Repeated visits
    of one level (``d``, or ``dx`` for position levels) must agree within
    ``hysteresis_tol_m`` and are averaged.  Sorted by the level, the positions must
    increase by more than ``min_increase_sigmas`` standard errors from level to level.
    The table records the sweep's model (:meth:`SweepController.model_record`; none for a
    sweep without a model file: the pair's format of before).

    A level at either end of the sweep whose plunger did not reach its target (a pump's
    step limit) or whose position does not rise above its neighbour's (a stop) is dropped
    when ``drop_saturated_ends`` -- together with the first level of such a plateau, where
    the stop may already have been reached -- and the reason is recorded in the table's
    ``provenance["dropped"]``.  Anything else that is not monotone is refused.

    Parameters
    ----------
    log_path : str or Path
        The sweep's :class:`~bellowpair.firmware_host.runlog.RunLog` CSV (its ``t`` column
        is the controller's ``t_s``), read with
        :func:`~bellowpair.firmware_host.runlog.read_log`.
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
        An unreadable or incomplete log (a :class:`~bellowpair.firmware_host.runlog.RunLogError`
        naming the line and column), a log of another sweep, too few steady rows, a
        plunger that did not follow inside the range, hysteresis, ``x`` not increasing with
        the level (named by level, its value and the positions), fewer than two points left,
        a log without a step count per plunger of the sweep.
    """
    path = Path(log_path)
    if not isinstance(sweep, SweepController):
        raise ParameterError("sweep", sweep, "the SweepController that ran the calibration")
    hysteresis_tol_m = real("hysteresis_tol_m", hysteresis_tol_m, lambda v: v >= 0, ">= 0 m")
    min_increase_sigmas = real("min_increase_sigmas", min_increase_sigmas, lambda v: v >= 0,
                               ">= 0")
    min_rows = integer("min_rows", min_rows, lambda v: v >= 1, "an integer >= 1")
    if load is not None and not isinstance(load, str):
        raise ParameterError("load", load, "a description (str) or None")
    if rig_config is not None and not isinstance(rig_config, dict):
        raise ParameterError("rig_config", rig_config, "a dict (RigConfig.as_dict()) or None")

    data = read_log(path)
    log_meta = data.metadata
    if steps_per_m is None:
        steps_per_m = _steps_per_m_from(rig_config)
        if steps_per_m is None:
            steps_per_m = _steps_per_m_from(log_meta)
        if steps_per_m is None:
            raise ParameterError("steps_per_m", None,
                                 "steps per metre of plunger travel: pass steps_per_m, or a "
                                 "rig_config / log metadata with syringe.steps_per_mm (needed "
                                 "to check that the plungers reached their targets)")
    steps_per_m = real("steps_per_m", steps_per_m, lambda v: v > 0, "> 0 steps/m")

    sym = sweep.symbol
    n_plungers = len(sweep.targets_m[0])
    steps_columns = [f"steps{j}" for j in range(1, n_plungers + 1)]
    missing = [c for c in steps_columns if c not in data]
    if missing:
        raise ParameterError(f"calibration log {path}", f"no column {missing[0]}",
                             f"a log with {', '.join(steps_columns)}: the sweep drives "
                             f"{n_plungers} plunger(s) (a log of another rig?)")
    flags = ({c: data[c].tolist() for c, _ in sweep.log_columns}
             if all(c in data for c, _ in sweep.log_columns) else None)
    n_levels = len(sweep.levels_m)
    samples = [[] for _ in range(n_levels)]  # (x, steps1, ..., stepsN) of steady rows
    lost = [0] * n_levels                     # steady rows without a position
    last_t = None
    # The host loop's pre-fill and hold rows (negative t) come before the sweep.
    phases = data["phase"].tolist() if "phase" in data else None
    t_col, x_col = (data[c].tolist() for c in ("t", "x"))
    step_cols = [data[c].tolist() for c in steps_columns]
    for i, (t, x, *steps) in enumerate(zip(t_col, x_col, *step_cols)):
        r = i + 2  # the file's line (the header is line 1)
        if phases is not None and phases[i] != "control":
            continue
        if not math.isfinite(t) or t < 0:
            raise ParameterError(f"calibration log {path} line {r}: t", t, "a finite time >= 0 s")
        last_t = t
        phase = sweep.level_at(t)
        if flags is not None:
            declared = sweep.log_values(t)
            logged = {c: _whole(values[i]) for c, values in flags.items()}
            if logged != declared:
                raise ParameterError(
                    f"calibration log {path} line {r} (t = {t!r} s)", logged,
                    f"{declared} as the given sweep declares it at that time (is this the "
                    "log of another sweep?)")
        if phase is None or not phase.steady:
            continue
        if math.isfinite(x):
            samples[phase.index].append((x, *steps))
        else:
            lost[phase.index] += 1

    end = "" if last_t is None else f"; the log ends at t = {last_t!r} s"
    end += f" (end reason: {data.end_reason!r})"
    visits = []
    for k, rows_k in enumerate(samples):
        d = sweep.levels_m[k]
        if len(rows_k) < min_rows:
            raise ParameterError(
                f"calibration level {k} ({sym} = {d!r} m)", f"{len(rows_k)} steady rows",
                f">= {min_rows} steady rows with a finite position (dwell too short for the "
                f"loop rate, position lost, or the run stopped early{end})")
        xs = [row[0] for row in rows_k]
        x_med = percentile(xs, 50)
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
                    f"calibration {label} ({sym} = {d!r} m)",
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
        if sweep.kind == "displacement":
            why = ("x falls as d = p2 - p1 rises, the opposite of the rig's physics (filling "
                   "actuator 2 moves the payload towards +x); position.sign or the pumps' "
                   "sides are swapped?")
        else:
            why = ("x falls as the sweep's nominal position rises, the opposite of the "
                   "model's physics (the level fills the actuators whose areas are positive, "
                   "which push +x); position.sign swapped, or the pumps' keys on the wrong "
                   "actuators?")
        raise ParameterError(
            f"calibration {points[-1]['label']} ({sym} = {points[-1]['d']!r} m)",
            points[-1]["x"],
            f"a position above {points[0]['x']!r} m of {points[0]['label']} ({sym} = "
            f"{points[0]['d']!r} m): {why}")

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
                          f"of {inner['label']} ({sym} = {inner['d']!r} m) by more than "
                          f"{threshold(end_, inner):.3g} m (a stop)")
                plateau = True
            elif not top and not inner["x"] - end_["x"] > threshold(end_, inner):
                reason = (f"saturated: x = {end_['x']!r} m is not below x = {inner['x']!r} m "
                          f"of {inner['label']} ({sym} = {inner['d']!r} m) by more than "
                          f"{threshold(end_, inner):.3g} m (a stop)")
                plateau = True
            else:
                break
            if not drop_saturated_ends:
                raise ParameterError(f"calibration {end_['label']} ({sym} = {end_['d']!r} m)",
                                     end_["x"], f"an unsaturated end of the sweep; {reason} "
                                     "(drop_saturated_ends is off)")
            dropped.append({f"{sym}_m": end_["d"], "levels": end_["levels"],
                            "x_m": end_["x"], "reason": reason})
            points.pop(-1 if top else 0)
        if plateau and len(points) >= 2:
            # The stop may have been reached at the plateau's first level already.
            end_ = points[-1] if top else points[0]
            dropped.append({f"{sym}_m": end_["d"], "levels": end_["levels"],
                            "x_m": end_["x"],
                            "reason": "first level of a saturated plateau (the stop may "
                            "already have been reached there)"})
            points.pop(-1 if top else 0)

    drop_end(top=True)
    drop_end(top=False)

    for p in points:
        if p["follow"] is not None:
            raise ParameterError(f"calibration {p['label']} ({sym} = {p['d']!r} m)", p["x"],
                                 f"a level whose plungers reached their targets inside the "
                                 f"sweep ({p['follow']})")
    for a, b in zip(points, points[1:]):
        if not b["x"] - a["x"] > threshold(a, b):
            raise ParameterError(
                f"calibration {b['label']} ({sym} = {b['d']!r} m)", b["x"],
                f"a position above x = {a['x']!r} m of {a['label']} ({sym} = {a['d']!r} m) by "
                f"more than {min_increase_sigmas:g} standard errors ({threshold(a, b):.3g} "
                f"m): x({sym}) must increase strictly to make a table (noise larger than the "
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
        "source_log_sha256": sha256_file(path),
        "source_log_rows": data.n_rows,
        "log_end_reason": data.end_reason,
        "log_metadata": log_meta,
        "rig_config": rig_config,
        "load": load,
        "sweep": sweep.describe(),
        "analysis": {
            "statistic": f"median of each visit's steady rows; visits of one {sym} averaged",
            "steps_per_m": steps_per_m,
            "hysteresis_tol_m": hysteresis_tol_m,
            "min_increase_sigmas": min_increase_sigmas,
            "min_rows": int(min_rows),
            "interpolation": "piecewise linear in x, no extrapolation",
        },
        "visits": [{"level": v.index, f"{sym}_m": v.d_m, "x_median_m": v.x_m,
                    "x_std_m": v.x_std_m, "rows": v.rows,
                    "rows_without_position": v.rows_without_position,
                    "follow_error": v.follow_error}
                   for v in visits],
        "dropped": dropped,
    }
    return OpenLoopTable.from_points(
        [p["x"] for p in points],
        p_m=[[target_of[p["d"]][j] for p in points] for j in range(n_plungers)],
        start_m=sweep.start_m, provenance=provenance, model=sweep.model_record())
