"""``bellowpair excite`` and ``bellowpair identify``: the identification experiment on a rig,
and the fit of the model to its logs (argument set-up and the runs; :mod:`bellowpair.cli`
wires them).  The work is in :mod:`bellowpair.firmware_host.excitation` and
:mod:`bellowpair.identify`.

Exit codes: 0 done; 1 the excitation run faulted (the pumps were stopped first) or the fit
did not converge; 2 bad input or a refused log (nothing moved; the message says what is
missing).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import sys
from pathlib import Path

from bellowpair.firmware_host.config import EMULATED_CONFIG
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

from .rig import add_config_arguments, add_rig_choice_arguments, config_from_args, rig_from_args
from .progress import Progress

__all__ = ["add_excite_arguments", "run_excite", "add_identify_arguments", "run_identify"]


def _stamp() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def _design_arguments(p) -> None:
    from bellowpair.firmware_host.excitation import (DEFAULT_DYNAMIC_S,
                                                     DEFAULT_PRESSURE_BOUND_PA)

    p.add_argument("--pressure-bound-kpa", type=float,
                   default=DEFAULT_PRESSURE_BOUND_PA / 1e3,
                   help="bound on every pressure's excursion from its level at rest, kPa: "
                        "the moves are scaled to 60 %% of it, and a pressure beyond it stops "
                        "the run (default %(default)g; checked against the safety limit "
                        "before anything moves)")
    p.add_argument("--dynamic-s", type=float, default=DEFAULT_DYNAMIC_S,
                   help="length of the dynamic part (mass and damping), s (default "
                        "%(default)g)")
    p.add_argument("--hold-s", type=float, default=1.5,
                   help="hold after each move, s (default %(default)g)")
    p.add_argument("--position-mm", type=float, default=None,
                   help="the position levels' largest offset from the start, mm (default: "
                        "50 %% of the half stroke, less if the plungers' range does not allow "
                        "it); the payload beyond 90 %% of the way to a stroke end stops the run")


def _design(args) -> dict:
    bound = real("--pressure-bound-kpa", args.pressure_bound_kpa, lambda v: v > 0, "> 0 kPa")
    return dict(pressure_bound_pa=bound * 1e3, dynamic_s=args.dynamic_s, hold_s=args.hold_s,
                position_m=None if args.position_mm is None else args.position_mm * 1e-3,
                seed=args.seed)


def add_excite_arguments(parser):
    """``bellowpair excite``: ``--out LOG.csv``, the design options, ``--rig``, ``--seed``,
    ``--overwrite`` and the rig's ``--config``/``--set``/``--model``."""
    parser.add_argument("--out", metavar="LOG.csv", default=None,
                        help="the run log (default build/identify/excite-<UTC>.csv)")
    _design_arguments(parser)
    add_rig_choice_arguments(parser, "the excitation")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing log")
    add_config_arguments(parser, default=str(EMULATED_CONFIG))
    return parser


def _check_no_load(args) -> None:
    real("--load-g", args.load_g, lambda v: v == 0,
         "0 g: the fit models no external force (take the load off the pulley)")


def run_excite(args) -> int:
    """Run ``bellowpair excite``."""
    from bellowpair.firmware_host.errors import PumpError
    from bellowpair.firmware_host.position import PositionError

    from bellowpair.identify.pipeline import run_excitation

    prog = "bellowpair excite"
    try:
        _check_no_load(args)
        config = config_from_args(args)
        design = _design(args)
        from bellowpair.firmware_host.excitation import ExcitationController

        ExcitationController(config, **design)  # refuse bad options before anything moves
        rig, load = rig_from_args(args)
    except (ParameterError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("build/identify") / f"excite-{_stamp()}.csv"
    try:
        with Progress("excite", "s") as bar:
            run = run_excitation(config, rig, out, load=load, overwrite=args.overwrite,
                                 on_cycle=lambda t_s, total_s: bar(round(max(0.0, t_s), 1),
                                                                   total_s), **design)
    except (ParameterError, FileExistsError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except (PumpError, PositionError) as exc:  # the pumps are stopped (Rig's exit) first
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    _print_run(run)
    return 0 if run.result.status == "completed" else 1


def _print_run(run) -> None:
    c, r = run.controller, run.result
    print(f"excitation: {r.status} ({r.message}); {r.cycles} cycles, "
          f"{c.duration_s:.1f} s of experiment in {run.seconds:.1f} s; log {run.log_path}")
    if c.push_steps is not None:
        k = ", ".join(f"{v:.3g}" for v in c.stiffness_pa_per_step)
        print(f"  pilot: {k} Pa a step; pressure step {c.push_steps} steps, dynamic "
              f"+-{c.dynamic_steps} steps, positions +-{c.plan.position_m * 1e3:.3g} mm")


def add_identify_arguments(parser):
    """``bellowpair identify``: ``LOG.csv...`` or ``--rig in-process`` with ``--mismatch``,
    ``--out FIT.toml``, ``--figure``, ``--fit-parameter``, the design options and the rig's
    ``--config``/``--set``/``--model``."""
    parser.add_argument("logs", nargs="*", metavar="LOG.csv",
                        help="calibration, excitation or rig logs of this rig (bellowpair "
                             "excite)")
    parser.add_argument("--out", metavar="FIT.toml", required=True,
                        help="the identified model file (never overwritten): --model FIT.toml "
                             "for rig, emulate, verify, tuning, generate")
    parser.add_argument("--figure", metavar="PNG", default=None,
                        help="measured vs predicted over the excitation and the estimates "
                             "(default: FIT.png beside --out)")
    parser.add_argument("--fit-parameter", action="append", default=[], metavar="NAME",
                        help="also estimate this parameter of the model file (repeatable; "
                             "> 0): for the paper's pair k0 scales every bellows volume "
                             "(the optional scale on the volume function; with it, --hold "
                             "area_factor: a common scale on the volumes and the syringe "
                             "cannot be told apart)")
    parser.add_argument("--hold", action="append", default=[], metavar="NAME",
                        help="hold this estimate at its configured value (repeatable), e.g. "
                             "area_factor when the syringe's bore is known")
    parser.add_argument("--rig", choices=("in-process",), default=None,
                        help="run the excitation first, on the in-process emulated rig whose "
                             "true parameters are the model's times --mismatch's factors")
    parser.add_argument("--mismatch", metavar="NAME=FACTOR,...", default=None,
                        help="the emulated truth: Gamma0, V0, R, m (or each actuator's "
                             "own bulk modulus and dead volume, where the model file names "
                             "them: Gamma0_LHS, ...), each times its factor (with --rig "
                             "in-process; default: the emulator's default mismatch)")
    parser.add_argument("--seed", type=int, default=0,
                        help="the emulator's noise seed and the excitation's (default "
                             "%(default)d)")
    _design_arguments(parser)
    add_config_arguments(parser, default=str(EMULATED_CONFIG))
    return parser


def run_identify(args) -> int:
    """Run ``bellowpair identify``."""
    from bellowpair.firmware_host.errors import PumpError
    from bellowpair.firmware_host.position import PositionError

    from bellowpair.firmware_host.emulator.plant import default_factors
    from bellowpair.firmware_host.emulator.rigs import EmulatedRig
    from bellowpair.identify.output import write_identified_model
    from bellowpair.identify.pipeline import (compare_with_truth, identify_logs,
                                              parse_mismatch, prefill_for, run_excitation,
                                              true_parameters, tuning_verdict)

    prog = "bellowpair identify"
    out = Path(args.out)
    figure = Path(args.figure) if args.figure else out.with_suffix(".png")
    truth = None
    try:
        config = config_from_args(args)
        if out.exists():
            raise ParameterError("--out", str(out), "a file that does not exist yet (an "
                                 "identified model is never overwritten)")
        if args.rig is None and (args.mismatch is not None):
            raise ParameterError("--mismatch", args.mismatch, "only with --rig in-process "
                                 "(the truth of an emulated rig)")
        if args.rig is None and not args.logs:
            raise ParameterError("identify LOG.csv", "none", "at least one log, or --rig "
                                 "in-process to run the excitation on the emulator")
        if args.rig is not None and args.logs:
            raise ParameterError("identify LOG.csv", ", ".join(args.logs),
                                 "no logs with --rig in-process (it writes its own)")
        logs = [Path(p) for p in args.logs]
        if args.rig is not None:
            factors = (parse_mismatch(args.mismatch, config.model)
                       if args.mismatch is not None else None)
            design = _design(args)
            from bellowpair.firmware_host.excitation import ExcitationController

            ExcitationController(config, **design)
            use = default_factors(config) if factors is None else factors
            truth = true_parameters(config, use)
    except (ParameterError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if args.rig is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        log = out.with_name(out.stem + "_excite.csv")
        rig = EmulatedRig(seed=args.seed, factors=factors)
        try:
            with Progress("identify: excitation", "s") as bar:
                run = run_excitation(config, rig, log, on_cycle=lambda t_s, total_s: bar(
                    round(max(0.0, t_s), 1), total_s), **design)
        except (ParameterError, FileExistsError) as exc:
            print(f"{prog}: {exc}", file=sys.stderr)
            return 2
        except (PumpError, PositionError) as exc:  # the pumps are stopped (Rig's exit) first
            print(f"{prog}: {exc}", file=sys.stderr)
            return 1
        _print_run(run)
        if run.result.status != "completed":
            print(f"{prog}: the excitation did not complete: {run.result.message}",
                  file=sys.stderr)
            return 1
        logs = [log]
    try:
        with Progress("identify: fit", "simulation") as bar:
            experiments, result = identify_logs(logs, config, extra=tuple(args.fit_parameter),
                                                hold=tuple(args.hold), progress=bar)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    _print_fit(result, experiments)
    out.parent.mkdir(parents=True, exist_ok=True)
    written = write_identified_model(out, config, result, logs, config_path=args.config)
    rows = compare_with_truth(result, truth) if truth is not None else []
    if rows:
        print("against the emulated truth:")
        for r in rows:
            print(f"  {r['parameter']:7s} true {r['true']:.5g}, estimate {r['estimate']:.5g} "
                  f"({r['rel_error'] * 100:+.2f} %), "
                  f"{'inside' if r['inside'] else 'OUTSIDE'} its interval")
    verdict = tuning_verdict(config, result.phys)
    _print_verdict(verdict)
    prefill = prefill_for(config, result, experiments[0])
    verdict["start_steps"] = prefill
    print(f"  pre-fill: syringe.start_steps = {prefill} brings the actuators from where "
          f"calibration leaves them to the atmosphere by the fitted stiffness (configured "
          f"{config.syringe.start_steps}, which left them at "
          f"{sum(experiments[0].rest_pressure_pa) / experiments[0].n_actuators:.4g} Pa); "
          f"`bellowpair tuning --config {args.config} --model {out} --stiffen` tunes the "
          "loop for the fitted rig")
    from bellowpair.identify.figure import plot_fit

    plot_fit(experiments, config, result, figure, truth=truth)
    summary = {"model": str(written), "figure": str(figure), "logs": [str(p) for p in logs],
               "estimates": {k: e.as_dict() for k, e in result.estimates.items()},
               "residual_rms": result.rms, "noise": result.noise,
               "fit_seconds": result.seconds, "samples": result.n_samples,
               "tuning": verdict, "truth": rows}
    out.with_suffix(".json").write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
    print(f"wrote {written} (--model {written}), {figure} and {out.with_suffix('.json')}")
    return 0


def _print_fit(result, experiments) -> None:
    n = sum(e.n_samples for e in experiments)
    span = sum(e.duration_s for e in experiments)
    print(f"fit: {len(experiments)} log(s), {span:.1f} s, {n} samples; {result.evaluations} "
          f"simulations in {result.seconds:.1f} s ({result.status})")
    print(f"  intervals: {result.interval}")
    print(f"  {'parameter':12s} {'estimate':>12s}   {'interval':>27s}  {'unit':7s} "
          f"{'configured':>11s}")
    for e in result.estimates.values():
        print(f"  {e.name:12s} {e.value:12.5g}   [{e.ci_low:12.5g}, {e.ci_high:12.5g}]  "
              f"{e.unit:7s} {e.start:11.4g}")
    rms = ", ".join(f"{k} {v:.3g} (noise {result.noise.get(k, math.nan):.3g})"
                    for k, v in result.rms.items())
    print(f"  residuals (rms): {rms}")


def _print_verdict(v: dict) -> None:
    g = v["gains"]
    gains = ", ".join(f"{k} = {x:g}" for k, x in g.items())
    cont = "holds" if v["continuous"] else f"FAILS ({', '.join(v['continuous_failures'])})"
    print(f"tuning of the fitted rig with the configured gains ({gains}): Proposition 2 / "
          f"Remark 3 over the envelope {cont}")
    if v.get("sampled") is None:
        print(f"  sampled loop: not evaluated ({v.get('sampled_error')})")
    else:
        state = "stable" if v["sampled"] else "UNSTABLE"
        print(f"  sampled loop at {v['sampled_rate_hz']:g} Hz ({v['stepper_mapping']}, k_U = "
              f"{v['k_U']:g}): {state}, dominant decay {v['sampled_decay_per_s']:.3g} 1/s")
