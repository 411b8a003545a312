"""``make identify-demo``: identification end to end on emulated truths, and what it is for.

For each truth (a seed): draw factors on the emulated rig's model (:func:`draw_factors`), run
the designed excitation on the emulated rig with that truth
(:func:`~.pipeline.run_excitation`), fit the model to its log (:func:`~.pipeline.
identify_logs`), write the identified model file (:func:`~.output.write_identified_model`),
compare the estimates with the truth (:func:`~.pipeline.compare_with_truth`); then run the
closed loop of ``make rig-demo`` (the configuration's ``[setpoint]`` schedule, 50 g on the
pulley) on the *true* plant, in simulated time, twice:

``identified``
    the controller's model is the fit's (:attr:`~.fit.FitResult.phys`, with its own
    envelope), tuned for it by the tuning tool (:func:`~.pipeline.tune_for`: gains that
    satisfy Proposition 2 on it, ``k_p`` raised and ``k_U`` chosen on its sampled loop), with
    the pre-fill that brings its actuators to the atmosphere (:func:`~.pipeline.
    prefill_for`) -- what a user does after identifying;
``nominal``
    the configured model and ``k_U`` (:meth:`~bellowpair.firmware_host.controllers.
    EnergyShapingController.from_config`).

The goals (:data:`GOALS`, :func:`evaluate_goals`), per truth and overall: ``Gamma0`` and
``V0`` within 10 % of the truth, ``R`` within 20 %, ``m`` within 10 %, every true value
inside its interval (jointly 95 % for the model's parameters), and the identified model
settles (every segment, within
:data:`~bellowpair.firmware_host.analysis.segments.DEFAULT_BAND_M` = 0.05 mm).  Beside
them, not goals: on how many truths the nominal model does not settle, or settles slower
than the identified one.

Writes ``OUT/truthSEED/`` (``excite.csv``, ``fit.toml``, ``closed_identified.csv``,
``closed_nominal.csv``, each log with its sidecar), ``OUT/summary.json``, ``OUT/summary.md``
and ``OUT/estimates.png``.  The truths are independent: they run on a process pool
(:func:`~bellowpair.firmware_host.analysis.pool.run_jobs`).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from bellowpair.files import write_atomic
from bellowpair.firmware_host.config import EMULATED_CONFIG
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer, real

from .pipeline import truth_parameters

__all__ = ["run_demo", "run_truth", "draw_factors", "evaluate_goals", "GOALS", "goals_of",
           "FACTOR_RANGES", "LOAD_G", "CLOSED_LOOP_DURATION_S", "MODELS"]

#: How each truth's factor is drawn: ``(low, high, "log" | "linear")`` (uniform in the
#: logarithm, or uniform), by role (:meth:`~bellowpair.model.modelfile.ModelFile.role`:
#: ``Gamma0``'s range for every actuator's bulk modulus, ``V0``'s for every dead volume), in
#: :func:`~.pipeline.truth_parameters`' order.
FACTOR_RANGES = {"Gamma0": (0.3, 3.0, "log"), "V0": (0.5, 2.0, "log"),
                 "R": (0.5, 2.0, "log"), "m": (0.8, 1.2, "linear")}
#: The goal on each estimate: ``|estimate - true| / true`` at most this (by role, as
#: :data:`FACTOR_RANGES`).
GOALS = {"Gamma0": 0.10, "V0": 0.10, "R": 0.20, "m": 0.10}
#: The closed loop's load [g] and control time [s] (``make rig-demo``'s: under 60 s of loop
#: with the pre-fill and the hold).
LOAD_G = 50.0
CLOSED_LOOP_DURATION_S = 57.0
#: The closed loops run on each truth.
MODELS = ("identified", "nominal")


# ---------------------------------------------------------------------------- truths


def _model(model):
    if model is None:
        from bellowpair.model.plant import model_of

        return model_of(None)
    return model


def goals_of(model=None) -> dict:
    """``{parameter: tolerance}`` for ``model``'s :func:`~.pipeline.truth_parameters`
    (default: the paper's), from :data:`GOALS` by role."""
    model = _model(model)
    return {n: GOALS[model.role(n)] for n in truth_parameters(model)}


def draw_factors(seed: int, model=None) -> dict:
    """The truth of seed ``seed``: ``{name: factor}`` on ``model`` (default: the paper's),
    drawn with ``numpy.random.default_rng(seed)`` in :func:`~.pipeline.truth_parameters`'
    order (a bulk modulus log-uniform in [0.3, 3], a dead volume and ``R`` log-uniform in
    [0.5, 2], ``m`` uniform in [0.8, 1.2])."""
    seed = integer("seed", seed, lambda v: v >= 0, "an integer >= 0")
    model = _model(model)
    rng = np.random.default_rng(seed)
    out = {}
    for name in truth_parameters(model):
        low, high, scale = FACTOR_RANGES[model.role(name)]
        if scale == "log":
            out[name] = float(math.exp(rng.uniform(math.log(low), math.log(high))))
        else:
            out[name] = float(rng.uniform(low, high))
    return out


# ---------------------------------------------------------------------------- one truth


def _closed_loop(config, controller, factory, log_path, schedule,
                 duration_s: float = CLOSED_LOOP_DURATION_S) -> tuple:
    """Run one closed loop; ``(status, message, stats or None)``.  A fault (the loop stops
    the pumps and reports it) or an error before or during the run is a status, never
    raised."""
    from bellowpair.firmware_host.analysis.segments import error_statistics
    from bellowpair.firmware_host.runlog import read_log

    try:
        with factory(config) as session:
            result = session.run(log_path, controller=controller, schedule=schedule,
                                 duration_s=duration_s, overwrite=True)
        status, message = result.status, result.message
    except Exception as exc:  # noqa: BLE001 -- a failed run is a result (not settled)
        return "error", f"{type(exc).__name__}: {exc}", None
    if status != "completed":
        return status, message, None
    try:
        return status, message, error_statistics(read_log(log_path))
    except Exception as exc:  # noqa: BLE001
        return "error", f"error statistics: {type(exc).__name__}: {exc}", None


def _loop_row(seed, model, k_u, status, message, stats, log_path, wall_s) -> dict:
    settled = bool(stats is not None and stats.settled)
    return {"seed": seed, "model": model, "k_U": None if k_u is None else float(k_u),
            "status": status, "message": message, "settled": settled,
            "max_error_m": (None if stats is None or stats.max_abs_error_m is None
                            else float(stats.max_abs_error_m)),
            "settling_s": (float(stats.settling_time_s) if settled
                           and stats.settling_time_s is not None else None),
            "segments": ([] if stats is None else
                         [{"x_star_m": s.segment.x_star_m, "settled": bool(s.settled),
                           "settling_s": s.settling_time_s,
                           "max_error_m": s.max_abs_error_m} for s in stats.segments]),
            "log": str(log_path), "wall_s": wall_s}


def run_truth(job: dict) -> dict:
    """Everything for one truth (a process pool's task: ``job`` and the result are plain
    data): ``{"seed", "factors", "truth", "parameters", "closed_loop", "timing", "fit",
    "error"}``.  A failed excitation or fit is reported in ``"error"`` (no parameter
    rows, no closed loop); a failed closed loop in its row."""
    from bellowpair.firmware_host.config import load_config
    from bellowpair.firmware_host.controllers import EnergyShapingController
    from bellowpair.firmware_host.emulator.physics import G_M_PER_S2
    from bellowpair.firmware_host.emulator.rigs import EmulatedRig
    from bellowpair.model import Envelope
    from .output import write_identified_model
    from .pipeline import (compare_with_truth, identify_logs, prefill_for, run_excitation,
                           true_parameters, tune_for)

    seed, factors = int(job["seed"]), dict(job["factors"])
    config_path = job["config_path"]
    folder = Path(job["out_dir"]) / f"truth{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    began = time.perf_counter()
    config = load_config(config_path)
    truth = true_parameters(config, factors)
    out = {"seed": seed, "factors": factors, "truth": truth, "parameters": [],
           "closed_loop": [], "timing": {}, "fit": None, "error": None}
    timing = out["timing"]

    # The identification.
    try:
        excite = folder / "excite.csv"
        run = run_excitation(config, EmulatedRig(seed=seed, factors=factors), excite,
                             **job.get("excitation", {}),
                             overwrite=True)
        timing["excite_s"] = run.seconds
        if run.result.status != "completed":
            raise RuntimeError(f"the excitation did not complete: {run.result.status}: "
                               f"{run.result.message}")
        wall = time.perf_counter()
        experiments, result = identify_logs([excite], config)
        timing["identify_s"] = time.perf_counter() - wall
        model_path = folder / "fit.toml"
        model_path.unlink(missing_ok=True)  # an earlier demo's (the writer never overwrites)
        write_identified_model(model_path, config, result, [excite], config_path=config_path)
    except Exception as exc:  # noqa: BLE001 -- one failed truth must not lose the others
        out["error"] = f"{type(exc).__name__}: {exc}"
        timing["total_s"] = time.perf_counter() - began
        return out
    out["parameters"] = [{"seed": seed, **row} for row in compare_with_truth(result, truth)]
    out["fit"] = {"model": str(model_path), "status": result.status,
                  "seconds": result.seconds, "evaluations": result.evaluations,
                  "residual_rms": dict(result.rms),
                  "estimates": {k: e.as_dict() for k, e in result.estimates.items()}}

    # The closed loops on the true plant.
    wall_loops = time.perf_counter()
    schedule = config.setpoint.schedule
    factory = EmulatedRig(load_g=LOAD_G, seed=seed, factors=factors)
    k_u, chosen, k_error = None, None, None
    wall = time.perf_counter()
    try:
        tuned = tune_for(config, result.phys, load_n=LOAD_G * 1e-3 * G_M_PER_S2)
        prefill = prefill_for(config, result, experiments[0])
        k_u = tuned.k_U
        overrides = dict(tuned.overrides(), **{"syringe.start_steps": prefill,
                                               "control.allow_unstable": True})
        chosen = {"k_U": k_u, "predicted_decay_per_s": tuned.decay_per_s, "how": tuned.how,
                  "gains": {n: float(getattr(tuned.gains, n))
                            for n in ("k_p", "k_m", "k_i", "alpha")},
                  "start_steps": prefill}
    except Exception as exc:  # noqa: BLE001 -- no tuning: the identified run cannot be made
        k_error = f"tuning: {type(exc).__name__}: {exc}"
    timing["tuning_s"] = time.perf_counter() - wall
    out["tuning"] = chosen

    log_path = folder / "closed_identified.csv"
    wall = time.perf_counter()
    if k_error is not None:
        status, message, stats = "error", k_error, None
    else:
        try:
            # The rig as the fitted model says to run it (its gains and k_U checked on that
            # model, Proposition 2 and the sampled loop; the configuration's own check is
            # against the nominal model, hence allow_unstable) and the pre-fill that brings
            # the actuators to the atmosphere.
            identified = load_config(config_path, overrides)
            controller = EnergyShapingController(
                result.phys, identified.control.gains, law=identified.control.law,
                law_inputs=identified.control.law_inputs, model=identified.compiled_model,
                envelope=Envelope.from_params(result.phys,
                                              pressure_ratio=identified.pressure_ratio))
        except Exception as exc:  # noqa: BLE001
            status, message, stats = "error", f"{type(exc).__name__}: {exc}", None
        else:
            status, message, stats = _closed_loop(identified, controller, factory, log_path,
                                                  schedule, job.get("duration_s",
                                                                    CLOSED_LOOP_DURATION_S))
    out["closed_loop"].append(_loop_row(seed, "identified", k_u, status, message, stats,
                                        log_path, time.perf_counter() - wall))

    log_path = folder / "closed_nominal.csv"
    wall = time.perf_counter()
    try:
        controller = EnergyShapingController.from_config(config)
    except Exception as exc:  # noqa: BLE001
        status, message, stats = "error", f"{type(exc).__name__}: {exc}", None
    else:
        status, message, stats = _closed_loop(config, controller, factory, log_path, schedule,
                                              job.get("duration_s", CLOSED_LOOP_DURATION_S))
    out["closed_loop"].append(_loop_row(seed, "nominal", config.control.k_U, status, message,
                                        stats, log_path, time.perf_counter() - wall))
    timing["closed_loop_s"] = time.perf_counter() - wall_loops
    timing["total_s"] = time.perf_counter() - began
    return out


# ---------------------------------------------------------------------------- goals


def _pct(v: float) -> str:
    return f"{v * 100:+.2f} %"


def evaluate_goals(parameters, closed_loop, seeds, *, errors: dict | None = None,
                   model=None) -> dict:
    """The goals on the rows (``summary.json``'s ``parameters`` and ``closed_loop``), per
    truth of ``seeds`` and overall.

    Per truth (``per_truth[str(seed)]``): ``within[name]`` (``|rel_error| <=``
    :func:`goals_of` ``model``, default the paper's), ``inside[name]`` (``ci_low <= true <= ci_high``), ``identified_settled``,
    ``held`` (all of them) and ``failed`` (one line per failed goal; a missing estimate or
    run fails its goals).  Overall: ``held`` (on every truth), ``failed`` (every truth's
    lines), ``truths_held``, and -- not goals -- ``nominal_failed`` / ``nominal_slower``
    (truths on which the nominal model does not settle / settles slower than the identified
    one) with their seeds.
    """
    errors = errors or {}
    goals = goals_of(model)
    per_truth, failed_all = {}, []
    nominal_failed, nominal_slower = [], []
    for seed in seeds:
        rows = {r["parameter"]: r for r in parameters if r["seed"] == seed}
        loops = {r["model"]: r for r in closed_loop if r["seed"] == seed}
        within, inside, failed = {}, {}, []
        if not rows:
            why = f": {errors[seed]}" if errors.get(seed) else ""
            failed.append(f"truth {seed}: no estimates{why}")
        for name, tol in goals.items():
            r = rows.get(name)
            if r is None:
                within[name] = inside[name] = False
                if rows:
                    failed.append(f"truth {seed}: no estimate of {name}")
                continue
            within[name] = bool(abs(r["rel_error"]) <= tol)
            inside[name] = bool(r["ci_low"] <= r["true"] <= r["ci_high"])
            if not within[name]:
                failed.append(f"truth {seed}: {name} off by {_pct(r['rel_error'])} "
                              f"(goal: within {tol * 100:g} %)")
            if not inside[name]:
                failed.append(f"truth {seed}: true {name} = {r['true']:.5g} outside its "
                              f"interval [{r['ci_low']:.5g}, {r['ci_high']:.5g}]")
        ident, nom = loops.get("identified"), loops.get("nominal")
        settled = bool(ident is not None and ident["settled"])
        if not settled:
            state = ("no run" if ident is None else
                     f"status {ident['status']}" + (f": {ident.get('message')}"
                                                    if ident["status"] != "completed"
                                                    else ", not every segment within "
                                                    "0.05 mm"))
            failed.append(f"truth {seed}: the identified model did not settle ({state})")
        if nom is not None and not nom["settled"]:
            nominal_failed.append(seed)
        elif (nom is not None and settled and nom["settling_s"] is not None
              and ident["settling_s"] is not None and nom["settling_s"] > ident["settling_s"]):
            nominal_slower.append(seed)
        held = all(within.values()) and all(inside.values()) and settled
        per_truth[str(seed)] = {"within": within, "inside": inside,
                                "identified_settled": settled, "held": bool(held),
                                "failed": failed}
        failed_all += failed
    return {"tolerances": goals, "band_m": _band_m(),
            "per_truth": per_truth,
            "overall": {"held": bool(seeds) and not failed_all, "failed": failed_all,
                        "truths": len(seeds),
                        "truths_held": sum(v["held"] for v in per_truth.values()),
                        "nominal_failed": len(nominal_failed),
                        "nominal_failed_seeds": nominal_failed,
                        "nominal_slower": len(nominal_slower),
                        "nominal_slower_seeds": nominal_slower}}


def _band_m() -> float:
    from bellowpair.firmware_host.analysis.segments import DEFAULT_BAND_M

    return float(DEFAULT_BAND_M)


# ---------------------------------------------------------------------------- outputs


def _mm(v) -> str:
    return "-" if v is None else f"{v * 1e3:.4f}"


def _s(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def _markdown(summary: dict) -> str:
    seeds = summary["seeds"]
    goals = summary["goals"]
    rows = {(r["seed"], r["parameter"]): r for r in summary["parameters"]}
    loops = {(r["seed"], r["model"]): r for r in summary["closed_loop"]}
    tolerances = goals["tolerances"]
    names = list(tolerances)
    tol = ", ".join(f"{n} {t * 100:g} %" for n, t in tolerances.items())
    lines = ["# Identification demo", "",
             f"{len(seeds)} emulated truths (the configured model times the factors; "
             f"{summary['config']}); the excitation, the fit, then the closed loop of "
             f"`make rig-demo` (schedule {summary['schedule']}, {summary['load_g']:g} g, "
             f"{summary['duration_s']:g} s) on the true plant with the identified model "
             "(tuned for it by the tuning tool: gains, k_U, pre-fill) and with the "
             "nominal one.", "",
             f"Goals: |relative error| within {tol}; every true value inside its interval "
             f"(jointly 95 %); the identified model settles within "
             f"{goals['band_m'] * 1e3:g} mm.",
             "", "## Estimates (relative error, * = true value outside the interval)", "",
             "| seed | " + " | ".join(f"{n} factor" for n in names) + " | "
             + " | ".join(f"{n} error" for n in names) + " | goals |",
             "|---" * (2 * len(names) + 2) + "|"]
    for seed in seeds:
        f = summary["factors"][str(seed)]
        cells = [f"{f[n]:.3f}" for n in names]
        for n in names:
            r = rows.get((seed, n))
            cells.append("-" if r is None else
                         _pct(r["rel_error"]) + ("" if r["inside"] else " *"))
        held = goals["per_truth"][str(seed)]["held"]
        lines.append(f"| {seed} | " + " | ".join(cells) + f" | {'held' if held else 'FAILED'} |")
    lines += ["", "## Closed loop on the true plant", "",
              "| seed | model | k_U | status | settled | segments settled | settling [s] "
              "| max error after settling (settled segments) [mm] |",
              "|---|---|---|---|---|---|---|---|"]
    for seed in seeds:
        for model in MODELS:
            r = loops.get((seed, model))
            if r is None:
                continue
            k = "-" if r["k_U"] is None else f"{r['k_U']:.3g}"
            segs = r.get("segments") or []
            n_ok = f"{sum(g['settled'] for g in segs)}/{len(segs)}" if segs else "-"
            lines.append(f"| {seed} | {model} | {k} | {r['status']} | "
                         f"{'yes' if r['settled'] else 'no'} | {n_ok} | "
                         f"{_s(r['settling_s'])} | "
                         f"{_mm(r['max_error_m'])} |")
    o = goals["overall"]
    lines += ["", "## Goals", "",
              f"- every goal held: {'yes' if o['held'] else 'no'} "
              f"({o['truths_held']} of {o['truths']} truths)",
              f"- the nominal model did not settle on {o['nominal_failed']} truth(s)"
              + (f" (seeds {', '.join(map(str, o['nominal_failed_seeds']))})"
                 if o["nominal_failed_seeds"] else ""),
              f"- the nominal model settled slower than the identified one on "
              f"{o['nominal_slower']} truth(s)"
              + (f" (seeds {', '.join(map(str, o['nominal_slower_seeds']))})"
                 if o["nominal_slower_seeds"] else "")]
    lines += [f"- FAILED: {line}" for line in o["failed"]]
    lines += ["", "## Timing (wall, s)", "", "| seed | excitation | fit | closed loops |",
              "|---|---|---|---|"]
    for seed in seeds:
        t = summary["timing"][str(seed)]
        lines.append(f"| {seed} | {_s(t.get('excite_s'))} | {_s(t.get('identify_s'))} | "
                     f"{_s(t.get('closed_loop_s'))} |")
    return "\n".join(lines) + "\n"


def _figure(summary: dict, path: Path) -> Path:
    from bellowpair.firmware_host.analysis.figures import agg_figure, save_png

    seeds = summary["seeds"]
    tolerances = summary["goals"]["tolerances"]
    units = summary.get("units", {})
    fig = agg_figure((3.2 * len(tolerances), 3.6))
    axes = fig.subplots(1, len(tolerances), squeeze=False)
    for ax, (name, goal) in zip(axes[0], tolerances.items()):
        tol = goal * 100
        ax.axhspan(-tol, tol, color="C2", alpha=0.15, lw=0, label=f"goal +-{tol:g} %")
        ax.axhline(0.0, color="0.4", lw=0.8)
        for i, seed in enumerate(seeds):
            r = next((r for r in summary["parameters"]
                      if r["seed"] == seed and r["parameter"] == name), None)
            if r is None:
                continue
            y = r["rel_error"] * 100
            lo = (r["ci_low"] - r["true"]) / r["true"] * 100
            hi = (r["ci_high"] - r["true"]) / r["true"] * 100
            ok = r["inside"] and abs(r["rel_error"]) <= goal
            ax.errorbar([i], [y], yerr=[[max(y - lo, 0.0)], [max(hi - y, 0.0)]], fmt="o",
                        ms=4, capsize=3, color="C0" if ok else "C3")
        ax.set_xticks(range(len(seeds)), [str(s) for s in seeds])
        ax.set_xlim(-0.6, len(seeds) - 0.4)
        ax.set_xlabel("truth (seed)")
        ax.set_title(f"{name} [{units.get(name, '')}]", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("(estimate - true) / true [%]\n(bars: the intervals, jointly 95 %)")
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle("Identified parameters against the emulated truths", fontsize=11)
    return save_png(fig, path, dpi=120)


def _progress_line(done: dict) -> str:
    seed = done["seed"]
    f = ", ".join(f"{n} x{v:.3g}" for n, v in done["factors"].items())
    t = done["timing"]
    if done["error"] is not None:
        return f"truth {seed} ({f}): FAILED: {done['error']} ({t.get('total_s', 0):.0f} s)"
    errs = ", ".join(f"{r['parameter']} {_pct(r['rel_error'])}"
                     + ("" if r["inside"] else " (outside)") for r in done["parameters"])
    loops = "; ".join(
        f"{r['model']} " + (f"settled in {r['settling_s']:.1f} s" if r["settled"] else
                            f"NOT settled ({r['status']})")
        + ("" if r["k_U"] is None else f" (k_U {r['k_U']:.3g})") for r in done["closed_loop"])
    return f"truth {seed} ({f}): {errs}; {loops} ({t.get('total_s', 0):.0f} s)"


# ---------------------------------------------------------------------------- the demo


def run_demo(out_dir="build/identify", *, truths: int = 5, first_seed: int = 1,
             workers: int | None = None, config_path=EMULATED_CONFIG,
             progress=print, duration_s: float = CLOSED_LOOP_DURATION_S,
             excitation: dict | None = None) -> dict:
    """Run the identification demo (module docstring) on ``truths`` truths, seeds
    ``first_seed``, ``first_seed + 1``, ...; write ``OUT/summary.json``, ``summary.md``,
    ``estimates.png`` and every truth's folder; return the summary (``summary.json``'s).

    Parameters
    ----------
    out_dir : str or Path
    truths : int
        >= 1.
    first_seed : int
        >= 0: each truth's seed draws its factors and seeds its emulator's noise.
    workers : int, optional
        Processes (default :func:`~bellowpair.firmware_host.analysis.pool.default_workers`);
        1 runs the truths in this process.
    config_path : str or Path
        The emulated rig (default ``rig_emulated.toml``); it needs a ``[setpoint]``.
    progress : callable or None
        Called with one line per finished truth (None: quiet).
    duration_s : float
        Each closed loop's control time [s] (default the rig demo's).
    excitation : dict, optional
        The excitation's design options (:func:`~.pipeline.run_excitation`; default its
        defaults).

    Raises
    ------
    ParameterError
        A bad option or configuration (nothing has run).  A truth whose excitation, fit or
        closed loop fails does not raise: the summary says so and its goals fail.
    """
    from bellowpair.firmware_host.analysis.pool import default_workers, run_jobs
    from bellowpair.firmware_host.config import load_config

    truths = integer("truths", truths, lambda v: v >= 1, "an integer >= 1")
    first_seed = integer("first_seed", first_seed, lambda v: v >= 0, "an integer >= 0 (a "
                         "noise seed)")
    if workers is not None:
        workers = integer("workers", workers, lambda v: v >= 1, "an integer >= 1")
    config = load_config(config_path)
    if config.setpoint is None:
        raise ParameterError("config [setpoint]", str(config_path), "a rig configuration "
                             "with a [setpoint] schedule (the closed loop's)")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ParameterError("out_dir", str(out), "a folder (or a path that does not exist)")
    out.mkdir(parents=True, exist_ok=True)
    seeds = [first_seed + i for i in range(truths)]
    real("duration_s", duration_s, lambda v: v > 0, "> 0 s")
    jobs = [{"seed": s, "factors": draw_factors(s, config.model), "out_dir": str(out),
             "config_path": str(config_path), "duration_s": float(duration_s),
             "excitation": dict(excitation or {})} for s in seeds]
    say = progress if progress is not None else (lambda line: None)
    wall = time.perf_counter()
    done = run_jobs(run_truth, jobs, workers=workers or default_workers(),
                    on_done=lambda d: say(_progress_line(d)))
    parameters = [r for d in done for r in d["parameters"]]
    closed_loop = [r for d in done for r in d["closed_loop"]]
    errors = {d["seed"]: d["error"] for d in done if d["error"] is not None}
    summary = {
        "config": str(config_path), "schedule": str(config.setpoint.schedule),
        "load_g": LOAD_G, "duration_s": float(duration_s), "seeds": seeds,
        "nominal_k_U": float(config.control.k_U),
        "parameters": parameters, "closed_loop": closed_loop,
        "factors": {str(d["seed"]): d["factors"] for d in done},
        "truth": {str(d["seed"]): d["truth"] for d in done},
        "timing": {str(d["seed"]): d["timing"] for d in done},
        "fit": {str(d["seed"]): d["fit"] for d in done},
        "tuning": {str(d["seed"]): d.get("tuning") for d in done},
        "errors": {str(s): e for s, e in errors.items()},
        "goals": evaluate_goals(parameters, closed_loop, seeds, errors=errors,
                                model=config.model),
        "units": {n: config.model.unit(n) for n in truth_parameters(config.model)},
        "wall_s": time.perf_counter() - wall,
    }
    write_atomic(out / "summary.json", json.dumps(summary, indent=2, sort_keys=True) + "\n")
    write_atomic(out / "summary.md", _markdown(summary))
    _figure(summary, out / "estimates.png")
    return summary
