"""The summary of Section IV-B's experiments, recomputed from their run logs: the figures of
Figs. 5a, 5b and 6 next to the paper's (:data:`PAPER`), the paper's claims checked on them,
``summary.json``, ``summary.md`` and the plots (:mod:`.figures`).

:func:`summarize` re-reads every experiment log under ``OUT/logs`` with
:func:`~bellowpair.firmware_host.runlog.read_log` (the runs themselves are made by
:func:`~.experiments.run_experiments`) and names each log with its sha256: nothing is carried
over from the runs.

Definitions
-----------
Error
    ``e = x - x*`` [m], as in :mod:`.segments`.
Settling time (``settling_s``)
    :func:`~.segments.error_statistics`' band rule: the first instant after which ``|e| <=
    0.05 mm`` (:data:`~.segments.DEFAULT_BAND_M`) holds to the end of the segment, timed from
    the segment's start; ``None`` if that never happens (an open loop under load).
Settling in a wider band (``settling_wide_s``, Fig. 5)
    The same rule with ``|e| <= 0.055 mm`` (:data:`WIDE_BAND_M`).  After settling the error's
    standard deviation is ~0.015 mm (the 0.01 mm tracker noise and the loop's response to
    it), so over a 60 s run a single sample beyond 0.05 mm late in the run is likely, and the
    0.05 mm rule then times the settling from there (33 s, 50 s, where the response settled
    in 10 s); 10 % wider, the figure says when the transient ended.
Settling to its own final value (``settling_final_s``)
    The same rule with ``x*`` replaced by the run's mean position over the statistics
    window: how fast the response stops moving, wherever it stops.  This is what "the
    open-loop approach yields a faster response" is about.
After settling (Figs. 5a and 5b)
    The paper's rule: a fixed instant ("t = 135 s in Figure 5a", read off its plot).  Here
    the statistics window of a Fig. 5 run starts at ``after_s``
    (:class:`~.experiments.ExperimentPlan`),
    the same for both controllers and every load, chosen well after the emulator's settling
    (the summary says whether every energy-shaping run had settled by then).  Max, mean and
    standard deviation of ``e`` over the window as :func:`~.segments.error_statistics` computes
    them (signed mean, standard deviation normalised by N).
Repeatability (Fig. 5a, ``max_std_m``)
    "A maximum standard deviation of the error with respect to the mean of 0.022 mm across
    any of the five repetitions": at each time ``t`` the standard deviation over the
    repetitions of ``e_i(t)`` (equivalently of ``x_i(t)``: ``x*`` is the same), normalised by
    the number of repetitions, maximised over the window ``t >= after_s``.  The repetitions
    are put on the first repetition's time grid by linear interpolation (in simulated time
    every run's grid is the same, so this only guards against a late cycle).  The paper's
    "maximum error after settling 0.043 mm, mean 0.006 mm, standard deviation 0.033 mm" is
    read here as pooled over the five repetitions' windows.  ``max_run_std_m`` gives the
    other reading (the largest of the five runs' own standard deviations).
Dip (``dip_m``, Figs. 5a and 5b)
    The mass is hung when control starts (``t = 0`` of the control phase, the emulated
    rig's load switch): how far the payload falls below its position at that instant
    within the next :data:`DIP_WINDOW_S`, ``x(0) - min x(t)`` over ``0 <= t <= 5 s``
    (>= 0; ``x(0)`` is one sample, so it carries one sample of the position noise).  The
    load pulls towards ``-x`` and the Fig. 5 setpoint is above the start, so this is the
    load's doing, not the step's (the earlier figure in docs/experiments.md,
    ``min(x - x*)``, included the 0.5 mm step itself).  The one definition: :func:`dip`.
Fig. 6
    Per setpoint segment, the band rule decides both the settling time and the window
    (:func:`~.segments.error_statistics` by default): the claim is about the transients.
Common mode (``common_mode``, the Fig. 6 runs)
    :func:`~.common_mode.common_mode_drift` of each Fig. 6 run: the pressures' common mode,
    averaged over 1 s, over the settled part of each setpoint segment; ``drift_pa`` its
    largest departure from the law's setpoint where the law has one, else from its value
    at the first settled instant.  What the common mode is follows the log's law
    (its sidecar's ``controller_details``): ``cocontraction`` the mean pressure against
    ``P_c``; ``floor`` the smooth minimum (width ``w``) against ``P_floor``; every other
    controller (the paper's law, the PID, the open loop) the mean pressure, no setpoint.
    ``min_pressure_pa``: the lowest pressure of any actuator logged in the control phase
    (one sample, not averaged: the transients included); ``settled_min_pressure_pa`` the
    same over the settled parts only.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from bellowpair.files import sha256_file, write_atomic
from bellowpair.firmware_host.openloop import OpenLoopTable
from bellowpair.firmware_host.runlog import read_log
from bellowpair.model.errors import ParameterError

from .common_mode import common_mode_drift
from .figures import plot_common_mode, plot_fig5a, plot_fig5b, plot_fig6
from .segments import DEFAULT_BAND_M, DEFAULT_HOLD_S, error_moments, error_statistics

__all__ = ["PAPER", "CONTROLLERS", "FIG6_CONTROLLERS", "CONTROLLER_TITLES", "DIP_WINDOW_S",
           "WIDE_BAND_M",
           "ExperimentError", "summarize", "markdown", "dip", "common_mode_row", "format_mm",
           "format_s"]

#: What Section IV-B reports, in SI units.  Only Fig. 5a has numbers; the others are claims.
PAPER = {
    "fig5a": {"repetitions": 5, "load_g": 50.0, "max_std_m": 0.022e-3,
              "max_error_m": 0.043e-3, "mean_error_m": 0.006e-3, "std_error_m": 0.033e-3,
              "after_s": 135.0},
    "fig5b": "open loop under 50/75/100 g: noticeable position errors; faster response",
    "fig6": "setpoints on both sides of the start, same tuning: similar transient to Fig. 4",
    "gains": {"k_p": 4.0, "k_m": 4.0, "k_i": 10.0, "alpha": 10.0},
    "k_U": 6.0,
    "sample_rate_hz": 20.84,
}
#: The controllers compared (Fig. 5b), in the summary's order: the paper's energy shaping
#: (law ``shipped``), the open-loop lookup table, the relay-tuned PID (docs/pid.md) and the
#: co-contraction laws (energy shaping that also holds the pressures' common mode).
CONTROLLERS = ("energy_shaping", "open_loop", "pid", "cocontraction", "floor", "stiffened")
#: Fig. 6's by default: every feedback law (the open loop never enters the band under a
#: load, so Fig. 6's statistics and the common-mode drift, both on settled parts, are empty
#: for it; it may be added to a plan).
FIG6_CONTROLLERS = ("energy_shaping", "pid", "cocontraction", "floor", "stiffened")
#: What each controller is, for tables and figures.
CONTROLLER_TITLES = {
    "energy_shaping": "energy shaping (the paper's law)",
    "open_loop": "open loop (lookup table)",
    "pid": "PID (relay-tuned)",
    "cocontraction": "co-contraction: mean pressure held at P_c",
    "floor": "co-contraction: pressures' smooth minimum held at P_floor",
    "stiffened": "energy shaping, k_p and k_U chosen on the sampled loop",
}
#: How long after control starts the dip is looked for [s] (the mass is hung at t = 0).
DIP_WINDOW_S = 5.0
#: The wider band of ``settling_wide_s`` [m] (module docstring).
WIDE_BAND_M = 0.055e-3

_FIGURES = ("fig5a", "fig5b", "fig6", "table_check")
_M_TO_MM = 1e3


class ExperimentError(RuntimeError):
    """A run that did not complete (a loop fault, an interruption), named with the loop's
    message; or a summary that cannot be made from the logs found."""


def _log_entry(path: Path, out: Path) -> dict:
    try:
        rel = path.relative_to(out)
    except ValueError:
        rel = path
    return {"path": str(rel), "sha256": sha256_file(path)}


def _order(controller) -> int:
    return CONTROLLERS.index(controller) if controller in CONTROLLERS else len(CONTROLLERS)


def dip(data, window_s: float = DIP_WINDOW_S) -> float:
    """How far the payload falls below its position at the start of control within
    ``window_s`` of it [m], >= 0: ``x(0) - min x(t)``, ``0 <= t <= window_s``, ``t`` from
    the first control sample (the module's definition).  ``data``: a RunLogData (its
    control phase is used)."""
    ctl = data.control_only()
    t, x = np.asarray(ctl["t"], dtype=float), np.asarray(ctl["x"], dtype=float)
    if t.size == 0:
        raise ParameterError("run log control rows", 0, "at least one control sample")
    early = t - t[0] <= window_s
    return float(x[0] - np.min(x[early]))


def _fig5_run(data, after_s: float) -> dict:
    """A Fig. 5 run's figures from its log (one constant setpoint)."""
    band = error_statistics(data)                       # settling: the band rule
    fixed = error_statistics(data, after_s=after_s)     # window: the paper's fixed instant
    ctl = data.control_only()
    t, x = np.asarray(ctl["t"]), np.asarray(ctl["x"])
    seg = fixed.segments[0]
    final_mean = fixed.mean_error_m + seg.segment.x_star_m if fixed.n_after else float(x[-1])
    own = error_statistics(t, x, np.full(t.size, final_mean))
    return {
        "x_star_m": seg.segment.x_star_m,
        "settled": band.settled,
        "settling_s": band.settling_time_s,
        "settling_final_s": own.settling_time_s,
        "settling_wide_s": error_statistics(data, band_m=WIDE_BAND_M).settling_time_s,
        "wide_band_m": WIDE_BAND_M,
        "final_position_m": final_mean,
        "after_s": after_s,
        "window_start_s": seg.window_start_s,
        "n_after": fixed.n_after,
        "max_error_m": fixed.max_abs_error_m,
        "mean_error_m": fixed.mean_error_m,
        "std_error_m": fixed.std_error_m,
        "dip_m": dip(data),
        "dip_window_s": DIP_WINDOW_S,
    }


def _repeatability(runs: list, after_s: float) -> dict:
    """Fig. 5a's statistics from the repetitions' logs: ``runs`` is a list of control-phase
    RunLogData (same setpoint)."""
    t0 = np.asarray(runs[0]["t"])
    lo = max(float(np.asarray(d["t"])[0]) for d in runs)
    hi = min(float(np.asarray(d["t"])[-1]) for d in runs)
    grid = t0[(t0 >= lo) & (t0 <= hi)]
    xs = np.vstack([np.interp(grid, np.asarray(d["t"]), np.asarray(d["x"])) for d in runs])
    std_t = np.std(xs, axis=0)                          # across repetitions, normalised by N
    window = grid - t0[0] >= after_s
    if not window.any():
        raise ExperimentError(f"the Fig. 5a repetitions share no time after after_s = "
                              f"{after_s!r} s (common span [{lo!r}, {hi!r}] s)")
    k = int(np.argmax(np.where(window, std_t, -np.inf)))
    pooled, per_run_std = [], []
    for d in runs:
        st = error_statistics(d, after_s=after_s)
        seg = st.segments[0]
        t, e = np.asarray(d["t"]), np.asarray(d["x"]) - np.asarray(d["x_star"])
        win = e[t >= seg.window_start_s] if seg.window_start_s is not None else e[:0]
        pooled.append(win)
        per_run_std.append(st.std_error_m)
    mx, mean, std = error_moments(np.concatenate(pooled))
    return {"max_std_m": float(std_t[k]), "max_std_at_s": float(grid[k]),
            "grid_points": int(window.sum()), "max_error_m": mx, "mean_error_m": mean,
            "std_error_m": std, "max_run_std_m": max(per_run_std)}


def _fig6_run(data) -> dict:
    st = error_statistics(data)
    segments = [{"x_star_m": s.segment.x_star_m, "start_s": s.segment.start_s,
                 "settled": s.settled, "settling_s": s.settling_time_s,
                 "max_error_m": s.max_abs_error_m, "mean_error_m": s.mean_error_m,
                 "std_error_m": s.std_error_m} for s in st.segments]
    return {"settled": st.settled, "max_settling_s": st.settling_time_s,
            "segments": segments}


def _law_quantity(details: dict) -> tuple:
    """``(quantity, setpoint_pa, width_pa)`` of the common mode a law holds (module
    docstring): from a log's ``controller_details``."""
    law = details.get("law")
    if law == "cocontraction":
        return "mean", float(details["P_c"]), None
    if law == "floor":
        return "smooth_min", float(details["P_floor"]), float(details["w"])
    return "mean", None, None


def common_mode_row(data, spec: dict) -> dict:
    """A ``common_mode`` row of the summary from a run's log (``spec``: its sidecar's
    ``experiment`` entry): ``controller``, ``load_g``, ``setpoint_pa``, ``drift_pa``,
    ``quantity``, ``law``, ``reference_pa``, ``relative_drift``, ``width_pa``, ``settled``
    (every segment), ``min_pressure_pa``, ``settled_min_pressure_pa``, ``segments``."""
    details = data.metadata.get("controller_details") or {}
    if spec.get("controller") == "energy_shaping" and "law" not in details:
        details = {"law": "shipped"}   # a log from before the laws were recorded
    quantity, setpoint, width = _law_quantity(details)
    drift = common_mode_drift(data, quantity=quantity, setpoint_pa=setpoint, width_pa=width)
    ctl = data.control_only()
    P = [np.asarray(ctl[f"P{j}"], dtype=float) for j in range(1, data.n_actuators + 1)
         if f"P{j}" in ctl.columns]
    lowest = np.min(np.vstack(P), axis=0) if P else None
    settled_low = None
    if lowest is not None:
        t = np.asarray(ctl["t"], dtype=float)
        parts = [lowest[seg.segment.first:seg.segment.stop][
                     t[seg.segment.first:seg.segment.stop] >= seg.settled_at_s]
                 for seg in error_statistics(ctl).segments if seg.settled]
        parts = [p for p in parts if p.size]
        settled_low = float(min(np.min(p) for p in parts)) if parts else None
    return {"controller": spec.get("controller"), "load_g": spec.get("load_g"),
            "setpoint_pa": setpoint, "drift_pa": drift["drift_pa"], "quantity": quantity,
            "law": details.get("law"), "reference_pa": drift["reference_pa"],
            "relative_drift": drift["relative_drift"], "width_pa": width,
            "window_s": drift["window_s"],
            "settled": all(seg["settled"] for seg in drift["segments"]),
            "min_pressure_pa": None if lowest is None else float(np.min(lowest)),
            "settled_min_pressure_pa": settled_low,
            "segments": drift["segments"]}


def summarize(out_dir, *, write: bool = True) -> dict:
    """The summary of the experiments logged under ``OUT/logs``, recomputed from the logs.

    Every log whose sidecar's metadata has an ``"experiment"`` entry (as
    :func:`~.experiments.run_experiments` writes it) is re-read with
    :func:`~bellowpair.firmware_host.runlog.read_log`; its figures come from
    :func:`~.segments.error_statistics` on what it logged (see the module
    docstring for the definitions), and the summary records its path (relative to
    ``OUT``) and sha256.  With ``OUT/plan.json`` (written by
    :func:`~.experiments.run_experiments`), a
    planned run without a log is a problem too.

    Parameters
    ----------
    out_dir : str or Path
    write : bool
        Write ``summary.json``, ``summary.md`` and the figures ``fig5a.png``, ``fig5b.png``,
        ``fig6.png``, ``common_mode.png`` into ``OUT`` (False: only return the summary).

    Returns
    -------
    dict
        ``fig5b``: one entry per load and controller (``load_g``, ``controller``,
        ``settling_s``, ``max_error_m``, ``mean_error_m``, ``std_error_m``, ``dip_m``, ...);
        ``common_mode``: one entry per Fig. 6 run (``controller``, ``load_g``,
        ``setpoint_pa``, ``drift_pa``, ``quantity``, ...); ``pid_tuning`` (``OUT/pid.json``'s
        gains and relay figures, or None); ``stiffened`` (the stiffened runs' ``k_p``,
        ``k_U``, predicted decay and the base tuning, as their logs record it, or None);
        ``fig5a``: ``repetitions``, ``max_std_m``, ``max_error_m``, ``mean_error_m``,
        ``std_error_m``, ...; ``fig6``; ``table_check``; ``table``; ``logs``; ``paper``;
        ``placement`` (where :func:`~.experiments.place_plan` put the setpoints, from
        ``plan.json``, or None);
        ``complete`` (every run completed and has statistics); ``problems``.

    Raises
    ------
    ExperimentError
        No experiment logs under ``OUT/logs``.
    """
    out = Path(out_dir)
    logs_dir = out / "logs"
    found = []
    for csv_path in sorted(logs_dir.glob("*.csv")) if logs_dir.is_dir() else []:
        data = read_log(csv_path)
        spec = data.metadata.get("experiment")
        if isinstance(spec, dict):
            found.append((csv_path, data, spec))
    if not found:
        raise ExperimentError(f"no experiment logs in {logs_dir} (run run_experiments, or "
                              "`make experiments`, first)")
    problems, logs, control = [], [], {}
    planned = out / "plan.json"
    placement = None
    if planned.is_file():
        try:
            plan_data = json.loads(planned.read_text(encoding="utf-8"))
            names = plan_data["runs"]
            placement = plan_data.get("placement")
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ExperimentError(f"{planned} is not the plan run_experiments writes "
                                  f"({exc})") from None
        have = {path.stem for path, _, _ in found}
        problems += [f"no log for the planned run {name} (it failed to start; see "
                     "run_experiments' output)" for name in names if name not in have]
    by_figure = {f: [] for f in _FIGURES + ("calibration",)}
    for path, data, spec in found:
        entry = _log_entry(path, out)
        overrun = data.columns.get("overrun")
        entry.update(name=path.stem, figure=spec.get("figure"), rows=data.n_rows,
                     end_reason=data.end_reason,
                     overruns=None if overrun is None else int(np.nansum(overrun)),
                     controller=spec.get("controller"), load_g=spec.get("load_g"),
                     seed=spec.get("seed"))
        logs.append(entry)
        if data.end_reason != "completed":
            problems.append(f"{entry['path']}: the run did not complete "
                            f"({data.end_reason or 'not closed'})")
        figure = spec.get("figure")
        if figure not in by_figure:
            problems.append(f"{entry['path']}: unknown figure {figure!r}")
            continue
        by_figure[figure].append((path, data, spec, entry))

    def analysed(path, data, fn, *args):
        try:
            return fn(data, *args)
        except ParameterError as exc:  # e.g. a run that never reached control
            problems.append(f"{_log_entry(path, out)['path']}: no statistics ({exc})")
            return None

    summary = {"format": "bellowpair.experiments_summary", "format_version": 1,
               "out_dir": str(out), "paper": PAPER, "band_m": DEFAULT_BAND_M,
               "hold_s": DEFAULT_HOLD_S}
    fig5b = []
    for path, data, spec, entry in by_figure["fig5b"]:
        stats = analysed(path, data, _fig5_run, spec["after_s"])
        row = {"load_g": spec["load_g"], "controller": spec["controller"],
               "seed": spec["seed"], "log": entry["path"]}
        row.update(stats or {k: None for k in ("settling_s", "max_error_m", "mean_error_m",
                                               "std_error_m")})
        fig5b.append(row)
        if stats:
            control[path.stem] = data.control_only()
    fig5b.sort(key=lambda r: (r["load_g"], _order(r["controller"])))
    summary["fig5b"] = fig5b

    checks = []
    for path, data, spec, entry in by_figure["table_check"]:
        stats = analysed(path, data, _fig5_run, spec["after_s"])
        checks.append({"load_g": spec["load_g"], "controller": spec["controller"],
                       "log": entry["path"], **(stats or {})})
        if stats:
            control[path.stem] = data.control_only()
    summary["table_check"] = checks

    reps = sorted(by_figure["fig5a"], key=lambda item: item[0].stem)
    fig5a = {"repetitions": len(reps), "seeds": [s["seed"] for _, _, s, _ in reps],
             "load_g": reps[0][2]["load_g"] if reps else None,
             "after_s": reps[0][2]["after_s"] if reps else None,
             "logs": [e["path"] for _, _, _, e in reps], "per_run": []}
    usable = []
    for path, data, spec, entry in reps:
        stats = analysed(path, data, _fig5_run, spec["after_s"])
        fig5a["per_run"].append({"seed": spec["seed"], "log": entry["path"], **(stats or {})})
        if stats:
            usable.append(data.control_only())
            control[path.stem] = usable[-1]
    if len({s["after_s"] for _, _, s, _ in reps}) > 1 or len(
            {s["schedule"] for _, _, s, _ in reps}) > 1:
        problems.append("the Fig. 5a repetitions differ in setpoint or window")
    keys = ("max_std_m", "max_std_at_s", "max_error_m", "mean_error_m", "std_error_m",
            "max_run_std_m")
    if len(usable) >= 2 and len(usable) == len(reps):
        fig5a.update(_repeatability(usable, fig5a["after_s"]))
    else:
        problems.append(f"Fig. 5a: {len(usable)} usable repetition(s) of {len(reps)}: no "
                        "repeatability statistics")
        fig5a.update(dict.fromkeys(keys))
    summary["fig5a"] = fig5a

    fig6, common = [], []
    for path, data, spec, entry in by_figure["fig6"]:
        stats = analysed(path, data, _fig6_run)
        fig6.append({"load_g": spec["load_g"], "controller": spec["controller"],
                     "schedule": spec["schedule"], "log": entry["path"], **(stats or {})})
        if stats:
            control[path.stem] = data.control_only()
            row = analysed(path, data, common_mode_row, spec)
            if row is not None:
                common.append({**row, "log": entry["path"]})
    fig6.sort(key=lambda r: (r["load_g"], _order(r["controller"])))
    common.sort(key=lambda r: (_order(r["controller"]), r["load_g"]))
    summary["fig6"] = fig6
    summary["common_mode"] = common
    # The tuning the PID runs used (a pid.json left by an earlier plan is not reported).
    summary["pid_tuning"] = (_pid_summary(out, problems)
                             if any(spec.get("controller") == "pid" for _, _, spec in found)
                             else None)
    # The stiffened runs' tuning, as their logs record it (one tuning for all of them).
    stiffened = {json.dumps(spec["stiffened"], sort_keys=True) for _, _, spec in found
                 if spec.get("controller") == "stiffened" and spec.get("stiffened")}
    if len(stiffened) > 1:
        problems.append("the stiffened runs record different tunings")
    summary["stiffened"] = json.loads(sorted(stiffened)[0]) if stiffened else None

    summary["setup"] = _setup([(path, data) for path, data, _ in found], out, problems)
    summary["placement"] = placement
    summary["table"] = _table_summary(out, by_figure["calibration"], problems)
    summary["logs"] = logs
    summary["claims"] = _claims(summary)
    summary["complete"] = not problems
    summary["problems"] = problems
    if write:
        text = json.dumps(summary, indent=2, sort_keys=True, allow_nan=False) + "\n"
        write_atomic(out / "summary.json", text)
        write_atomic(out / "summary.md", markdown(summary))
        plot_fig5b(summary, control, out / "fig5b.png")
        plot_fig5a(summary, control, out / "fig5a.png")
        plot_fig6(summary, control, out / "fig6.png")
        plot_common_mode(summary, control, out / "common_mode.png")
    return summary


def _pid_summary(out: Path, problems: list) -> dict | None:
    """``OUT/pid.json`` (the relay-tuned gains the PID runs used), or None without one."""
    path = out / "pid.json"
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        relay = doc.get("relay") or {}
        info = {"path": "pid.json", "sha256": sha256_file(path), "gains": doc["gains"],
                "rule": (doc.get("method") or {}).get("rule"),
                "K_u_m_per_m": relay.get("K_u_m_per_m"), "T_u_s": relay.get("T_u_s"),
                "relay_log": relay.get("log"), "relay_log_sha256": relay.get("log_sha256")}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        problems.append(f"{path} is not a PID tuning file ({exc})")
        return None
    return info


def _setup(found: list, out: Path, problems: list) -> dict:
    """The set-up the logs record (their sidecars' metadata), checked to be one set-up."""
    seen = {}
    for path, data in found:
        meta = data.metadata
        control = dict((meta.get("config") or {}).get("control") or {})
        stiffened = (meta.get("experiment") or {}).get("stiffened")
        if stiffened:  # the same rig: only the tuning differs, by design (its base is kept)
            control.update(gains=stiffened["base_gains"], k_U=stiffened["base_k_U"])
        emulator = meta.get("emulator") or {}
        setup = {"gains": control.get("gains"), "k_U": control.get("k_U"),
                 "sample_rate_hz": control.get("sample_rate_hz"),
                 "stepper_mapping": control.get("stepper_mapping"),
                 "model": (meta.get("config") or {}).get("model"),
                 "emulator_kind": emulator.get("kind"),
                 "mismatch_factors": emulator.get("mismatch_factors"),
                 "noise_std_mbar": emulator.get("noise_std_mbar"),
                 "position_noise_m": emulator.get("position_noise_m")}
        key = json.dumps(setup, sort_keys=True, default=str)
        seen.setdefault(key, (setup, []))[1].append(_log_entry(path, out)["path"])
    if len(seen) > 1:
        problems.append("the logs come from different set-ups: " + "; ".join(
            f"{', '.join(paths)}" for _, paths in seen.values()))
    return next(iter(seen.values()))[0]


def _table_summary(out: Path, calibration: list, problems: list) -> dict | None:
    path = out / "openloop_table.json"
    if not path.is_file():
        problems.append(f"no open-loop table {path}")
        return None
    table = OpenLoopTable.load(path)
    info = {"path": "openloop_table.json", "sha256": sha256_file(path),
            "points": len(table.x_m), "range_m": list(table.range_m),
            "dropped_levels": [d["levels"] for d in table.provenance.get("dropped", [])],
            "dropped": [{"levels": d["levels"], **{k: d[k] for k in ("d_m", "dx_m") if k in d},
                         "reason": d["reason"]}
                        for d in table.provenance.get("dropped", [])],
            "model": table.model,
            "source_log_sha256": table.provenance.get("source_log_sha256"),
            "calibration_log": None}
    if calibration:
        cal_path, _, _, entry = calibration[0]
        info["calibration_log"] = entry["path"]
        if entry["sha256"] != info["source_log_sha256"]:
            problems.append(f"the open-loop table was not built from {entry['path']} (its "
                            "provenance names another log's sha256)")
    else:
        problems.append("no calibration log under logs/")
    return info


def _claims(s: dict) -> dict:
    """The paper's claims, checked on our figures (None where a figure is missing)."""
    rows = {(r["load_g"], r["controller"]): r for r in s["fig5b"]}
    loads = sorted({r["load_g"] for r in s["fig5b"]})
    es = [rows.get((m, "energy_shaping")) for m in loads]
    ol = [rows.get((m, "open_loop")) for m in loads]

    def ok(values):
        return None if any(v is None for v in values) else all(values)

    regardless = ok([None if r is None or r.get("settled") is None else r["settled"]
                     for r in es])
    more_accurate = ok([None if a is None or b is None or a.get("mean_error_m") is None
                        or b.get("max_error_m") is None
                        else abs(a["mean_error_m"]) > b["max_error_m"]
                        for a, b in zip(ol, es)])
    faster = ok([None if a is None or b is None or a.get("settling_final_s") is None
                 or b.get("settling_s") is None
                 else a["settling_final_s"] < b["settling_s"] for a, b in zip(ol, es)])
    es6 = [r for r in s["fig6"] if r.get("controller") == "energy_shaping"]
    both_sides = ok([r.get("settled") for r in es6]) if es6 else None
    settled_before_window = ok([None if r is None or r.get("settling_s") is None
                                else r["settling_s"] <= r["after_s"] for r in es]
                               + [None if r.get("settling_s") is None
                                  else r["settling_s"] <= r["after_s"]
                                  for r in s["fig5a"]["per_run"]])
    return {"fig4_reaches_setpoint_regardless_of_load": regardless,
            "fig5b_open_loop_error_exceeds_energy_shaping_max_error": more_accurate,
            "fig5b_open_loop_settles_faster": faster,
            "fig6_every_segment_settles_under_every_load": both_sides,
            "energy_shaping_settled_before_the_statistics_window": settled_before_window}


# ---------------------------------------------------------------------------- markdown


def format_mm(value, digits: int = 3) -> str:
    """``value`` [m] in mm with ``digits`` decimals, ``-`` for None."""
    return "-" if value is None else f"{value * _M_TO_MM:.{digits}f}"


def format_s(value) -> str:
    """A settling time [s] with one decimal, ``never`` for None."""
    return "never" if value is None else f"{value:.1f}"


def _compare(ours, paper) -> str:
    if ours is None:
        return "ours is missing (see the problems above)"
    ratio = ours / paper
    if 0.8 <= ratio <= 1.25:
        return f"ours is within 25 % of the paper's ({ratio:.2f} times)"
    return f"ours is {ratio:.2f} times the paper's"


def _verdict(value, yes: str, no: str) -> str:
    return {True: yes, False: no, None: "not decidable (figures missing)."}[value]


def _span(values) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    lo, hi = f"{min(values):.1f}", f"{max(values):.1f}"
    return f"{lo} s" if lo == hi else f"{lo}-{hi} s"


def _pa(value, digits: int = 0) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def _comparison(s: dict) -> list:
    """summary.md's side-by-side section: per load and controller, and the common mode."""
    lines = ["", "## The controllers side by side", ""]
    lines += [f"- `{c}`: {CONTROLLER_TITLES[c]}" for c in CONTROLLERS
              if any(r["controller"] == c for r in s["fig5b"] + s["fig6"])]
    tuning = s.get("pid_tuning")
    if tuning:
        g = tuning["gains"]
        lines.append(f"- the PID's gains (`{tuning['path']}`, relay experiment, no load, rule "
                     f"{tuning.get('rule')}): k_p = {g.get('k_p_m_per_m'):.3f} m/m, k_i = "
                     f"{g.get('k_i_per_s'):.2f} /s, k_d = {g.get('k_d_s'):.4f} s (K_u = "
                     f"{tuning.get('K_u_m_per_m'):.3f} m/m, T_u = {tuning.get('T_u_s'):.4f} s)")
    stiff = s.get("stiffened")
    if stiff:
        lines.append(f"- the stiffened tuning (`bellowpair tuning --stiffen`, for "
                     f"{stiff['load_g']:g} g at x* = {stiff['x_star_m'] * 1e3:g} mm): k_p = "
                     f"{stiff['k_p']:g} N/m (the paper's {stiff['base_gains']['k_p']:g}), "
                     f"k_U = {stiff['k_U']:.3g} (the rig's {stiff['base_k_U']:g}); predicted "
                     f"decay {stiff['predicted_decay_per_s']:.3g} 1/s")
    fig6 = {(r["load_g"], r["controller"]): r for r in s["fig6"]}
    lines += ["", "Fig. 5b (settling, dip, errors over the statistics window) and Fig. 6 (the "
              "slowest segment's settling, the largest error after settling):", "",
              f"| load [g] | controller | settling [s] (±{format_mm(WIDE_BAND_M)} mm) | dip "
              "[mm] | max error [mm] | mean [mm] | std [mm] | Fig. 6 settling [s] | Fig. 6 "
              "max error [mm] |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in s["fig5b"]:
        f6 = fig6.get((r["load_g"], r["controller"]))
        f6_settle, f6_max = "-", "-"
        if f6 is not None and f6.get("segments"):
            segs = f6["segments"]
            f6_settle = ("never" if not f6.get("settled")
                         else format_s(max(x["settling_s"] for x in segs)))
            errs = [x["max_error_m"] for x in segs if x.get("max_error_m") is not None]
            f6_max = format_mm(max(errs), 4) if errs else "-"
        lines.append(f"| {r['load_g']:g} | {r['controller']} | "
                     f"{format_s(r.get('settling_s'))} ({format_s(r.get('settling_wide_s'))}) | "
                     f"{format_mm(r.get('dip_m'), 3)} | "
                     f"{format_mm(r.get('max_error_m'), 4)} | "
                     f"{format_mm(r.get('mean_error_m'), 4)} | "
                     f"{format_mm(r.get('std_error_m'), 4)} | {f6_settle} | {f6_max} |")
    if s.get("common_mode"):
        lines += ["", "The pressures' common mode in the Fig. 6 runs (1 s average, settled "
                  "parts): its largest departure from the law's setpoint, or, for a law "
                  "without one, from its value at the first settled instant; the lowest "
                  "pressure logged (one sample, any actuator) over the whole control phase "
                  "and over the settled parts only (gauge):", "",
                  "| controller | load [g] | quantity | setpoint [Pa] | reference [Pa] | "
                  "drift [Pa] | drift / setpoint | lowest pressure [Pa] | lowest once "
                  "settled [Pa] |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for r in s["common_mode"]:
            rel = r.get("relative_drift")
            rel = "-" if rel is None or r.get("setpoint_pa") is None else f"{100 * rel:.1f} %"
            lines.append(f"| {r['controller']} | {r['load_g']:g} | {r['quantity']} | "
                         f"{_pa(r.get('setpoint_pa'))} | {_pa(r.get('reference_pa'))} | "
                         f"{_pa(r.get('drift_pa'))} | {rel} | "
                         f"{_pa(r.get('min_pressure_pa'))} | "
                         f"{_pa(r.get('settled_min_pressure_pa'))} |")
    return lines


def markdown(s: dict) -> str:
    """``summary.md``: the summary :func:`summarize` returns, as Markdown."""
    a, p, setup = s["fig5a"], PAPER["fig5a"], s["setup"]
    sigma = setup.get("position_noise_m")
    g = setup.get("gains") or {}
    mismatch = ", ".join(f"{k} x{v:g}" for k, v in (setup.get("mismatch_factors") or {}).items())
    lines = ["# Section IV-B on the emulator", "",
             "Computed from the run logs under `logs/` (listed at the end with their "
             "sha256) by `bellowpair.firmware_host.analysis.summary.summarize`; errors "
             "`e = x - x*`, in mm.  Set-up, as the logs record it: "
             f"{setup.get('emulator_kind', '-')}, model mismatch "
             f"{mismatch or 'none'}, "
             f"pressure noise {setup.get('noise_std_mbar', '-')} mbar, position noise "
             f"{format_mm(sigma, 4)} mm (standard deviations); gains k_p = {g.get('k_p')}, "
             f"k_m = {g.get('k_m')}, k_i = {g.get('k_i')}, alpha = {g.get('alpha')}, "
             f"k_U = {setup.get('k_U')}, {setup.get('sample_rate_hz')} Hz.", ""]
    placed = s.get("placement")
    if placed and (placed.get("centre_m") != 0.0 or placed.get("scale") != 1.0):
        lines += [f"Model {placed.get('model')} (not the paper's pair): its rig's gains, and "
                  f"the paper's setpoints placed around its start, x* = "
                  f"{format_mm(placed['centre_m'], 1)} mm + {placed['scale']:g} x the paper's "
                  f"(Fig. 5: {format_mm(placed['fig5_setpoint_m'])} mm; Fig. 6: "
                  f"`{placed['fig6_schedule']}`).", ""]
    if s["problems"]:
        lines += ["**Problems:**", ""] + [f"- {p_}" for p_ in s["problems"]] + [""]

    load = "-" if a["load_g"] is None else f"{a['load_g']:g}"
    lines += [f"## Fig. 5a: repeatability (energy shaping, {load} g)", "",
              f"{a['repetitions']} repetitions (noise seeds {a['seeds']}), statistics from "
              f"t = {a['after_s']} s (the paper: t = 135 s), pooled over the repetitions.", "",
              "| figure | paper [mm] | ours [mm] |", "|---|---|---|"]
    names = (("max std across repetitions", "max_std_m"),
             ("max error after settling", "max_error_m"),
             ("mean error after settling", "mean_error_m"),
             ("std of the error after settling", "std_error_m"))
    for label, key in names:
        lines.append(f"| {label} | {format_mm(p[key])} | {format_mm(a.get(key), 4)} |")
    lines.append(f"| (largest single-run std) | - | {format_mm(a.get('max_run_std_m'), 4)} |")
    lines += ["", "Differences:", ""]
    if a.get("max_std_m") is not None and sigma:
        lines.append(
            f"- Max std across repetitions: {_compare(a['max_std_m'], p['max_std_m'])}.  "
            "Our repetitions differ only in the sensor noise's seed (one plant, one start, "
            "the mass hung at the same instant), so this figure measures the noise: the "
            "standard deviation across the runs at one instant scatters around the position "
            f"noise's {format_mm(sigma, 4)} mm, and the maximum over the window's "
            f"{a['grid_points']} instants is an extreme of that scatter "
            f"({a['max_std_m'] / sigma:.1f} times the noise).  The paper's repetitions "
            "differed also in the re-filled start, the hand-attached mass and the rig's "
            "drift, under another tracker's noise: a similar magnitude does not mean equally "
            "repeatable mechanics.")
    if a.get("max_error_m") is not None and a.get("std_error_m"):
        lines.append(
            f"- Max error after settling: {_compare(a['max_error_m'], p['max_error_m'])}.  "
            f"Ours is {a['max_error_m'] / a['std_error_m']:.1f} times our standard deviation, "
            "as the largest of many samples of a nearly white noise is; the paper's is "
            f"{p['max_error_m'] / p['std_error_m']:.1f} times its own, which suggests an error "
            "dominated by slower deviations than white noise (the paper names the syringe "
            "pumps and steppers as unmodelled); the emulator has none of those.")
    if a.get("mean_error_m") is not None:
        se = a["std_error_m"] / math.sqrt(max(1, a["grid_points"] * a["repetitions"]))
        lines.append(
            f"- Mean error: {_compare(a['mean_error_m'], p['mean_error_m'])}.  The integral "
            "action (k_i) drives the mean to zero against a constant force; on the emulator "
            "what remains is the noise's average over the window (standard error about "
            f"{format_mm(se, 4)}"
            " mm) and the steps' quantisation; the paper does not say what its 0.006 mm "
            "offset comes from.")
    if a.get("std_error_m") is not None and sigma:
        lines.append(
            f"- Std of the error: {_compare(a['std_error_m'], p['std_error_m'])}.  Ours is "
            f"{a['std_error_m'] / sigma:.2f} times the emulator's position noise, which is "
            "its floor; the paper's includes its tracking noise and the slower deviations "
            "above.")

    es = [r for r in s["fig5b"] if r["controller"] == "energy_shaping"]
    x_star = next((r.get("x_star_m") for r in s["fig5b"] if r.get("x_star_m") is not None),
                  None)
    lines += ["", "## Fig. 5b: the controllers under load", "",
              f"Setpoint x* = {format_mm(x_star)} mm (inside the open-loop table's calibrated "
              "range), the mass hung when control starts.  Settling: |e| <= "
              f"{format_mm(s['band_m'], 2)} mm from then to the end (band rule); the errors are "
              "over the statistics window; dip: how far the payload falls below its position "
              f"at the start of control within {DIP_WINDOW_S:g} s.", "",
              "| load [g] | controller | settling [s] | settles to its own final value "
              "[s] | window from [s] | dip [mm] | max error [mm] | mean error [mm] | "
              "std [mm] |",
              "|---|---|---|---|---|---|---|---|---|"]
    for r in s["fig5b"] + s["table_check"]:
        lines.append(f"| {r['load_g']:g} | {r['controller']} | {format_s(r.get('settling_s'))} | "
                     f"{format_s(r.get('settling_final_s'))} | {r.get('after_s', '-')} | "
                     f"{format_mm(r.get('dip_m'), 3)} | "
                     f"{format_mm(r.get('max_error_m'), 4)} | "
                     f"{format_mm(r.get('mean_error_m'), 4)} | "
                     f"{format_mm(r.get('std_error_m'), 4)} |")
    if s["table_check"]:
        lines += ["", "(The 0 g open-loop row checks the table itself: it was calibrated "
                  "without a load.)"]
    lines += ["", "Differences:", ""]
    c = s["claims"]
    ol = {r["load_g"]: r for r in s["fig5b"] if r["controller"] == "open_loop"}
    ol_errors = ", ".join(f"{format_mm(r.get('mean_error_m'))} mm at {m:g} g"
                          for m, r in sorted(ol.items()))
    lines.append(
        "- The paper gives no numbers for Fig. 5b, only that the loads cause noticeable "
        "position errors in open loop: "
        + _verdict(c["fig5b_open_loop_error_exceeds_energy_shaping_max_error"],
                   "reproduced: under every load the open loop's mean error exceeds the "
                   "energy-shaping controller's maximum error after settling.",
                   "NOT reproduced under every load here (see the table).")
        + f"  The open loop's mean errors ({ol_errors}) grow with the load: the table holds "
          "the plungers where the unloaded sweep put the payload, and the load compresses "
          "the compliant fluid and tubing of this rig.")
    lines.append(
        "- 'The open-loop approach yields a faster response': "
        + _verdict(c["fig5b_open_loop_settles_faster"],
                   "reproduced: under every load the open loop stops moving (settles to its "
                   f"own final value, {_span(r.get('settling_final_s') for r in ol.values())})"
                   " sooner than the energy-shaping controller settles on x* "
                   f"({_span(r.get('settling_s') for r in es)}).",
                   "NOT reproduced under every load here (see the table).")
        + "  The open loop waits only for the steppers and the fluid; the feedback loop's "
          "transient is set by its gains and k_U (0.7 here, the paper's empirical 6 there; "
          "rig_emulated.toml says why 6 diverges on this emulator).")
    lines.append(
        "- Fig. 4's 'regardless of the external forces': "
        + _verdict(c["fig4_reaches_setpoint_regardless_of_load"],
                   "every energy-shaping run settled within the band.",
                   "some energy-shaping run did not settle within the band (see the table).")
        + f"  Our settling times ({_span(r.get('settling_s') for r in es)}) are shorter than "
          "the paper's (it reads its errors after 135 s): the emulated plant is the "
          "controller's model with the mismatch above, without the syringe and stepper "
          "dynamics the paper names as the cause of its slower settling.")
    if c["energy_shaping_settled_before_the_statistics_window"] is False:
        lines.append("- Warning: some energy-shaping run had not settled when its "
                     "statistics window began; its errors include the transient.")

    lines += ["", "## Fig. 6: setpoints on both sides of the start", "",
              "| load [g] | controller | schedule | segment x* [mm] | settling [s] | max error "
              "after settling [mm] | mean [mm] | std [mm] |",
              "|---|---|---|---|---|---|---|---|"]
    for r in s["fig6"]:
        for seg in r.get("segments") or []:
            lines.append(f"| {r['load_g']:g} | {r['controller']} | `{r['schedule']}` | "
                         f"{format_mm(seg['x_star_m'])} | {format_s(seg['settling_s'])} | "
                         f"{format_mm(seg['max_error_m'], 4)} | "
                         f"{format_mm(seg['mean_error_m'], 4)} | "
                         f"{format_mm(seg['std_error_m'], 4)} |")
    settle = [seg.get("settling_s") for r in s["fig6"] for seg in r.get("segments") or []
              if r.get("controller") == "energy_shaping"]
    lines += ["", "Differences:", ""]
    lines.append(
        "- The paper shows the same tuning working on both sides of the start, with a "
        "transient similar to Fig. 4, without numbers: "
        + _verdict(c["fig6_every_segment_settles_under_every_load"],
                   "reproduced: every segment under every load settled with the paper's law, "
                   f"in {_span(settle)}.",
                   f"NOT every segment settled here with the paper's law (the settled ones: "
                   f"{_span(settle)}).")
        + "  Our schedule's setpoints are our choice (the paper's can only be read off its "
          "figure); after settling the band rule bounds the maximum error by the band, so "
          "the transients, not the errors, are the comparison here.")

    lines += _comparison(s)

    t = s["table"]
    lines += ["", "## Open-loop table", ""]
    if t:
        lines.append(f"`{t['path']}` (sha256 `{t['sha256'][:16]}...`): {t['points']} points, "
                     f"x in [{format_mm(t['range_m'][0])}, {format_mm(t['range_m'][1])}] mm, "
                     "built from "
                     f"`{t['calibration_log']}`; levels dropped at the sweep's ends: "
                     f"{'none' if not t['dropped'] else ''}")
        lines += [f"- levels {d['levels']} ({'d' if 'd_m' in d else 'dx'} = "
                  f"{format_mm(d.get('d_m', d.get('dx_m')))} mm): {d['reason']}"
                  for d in t["dropped"]]
    lines += ["", "## Logs", "", "| log | rows | overruns | end | sha256 |",
              "|---|---|---|---|---|"]
    for e in s["logs"]:
        lines.append(f"| `{e['path']}` | {e['rows']} | {e['overruns']} | {e['end_reason']} | "
                     f"`{e['sha256']}` |")
    return "\n".join(lines) + "\n"
