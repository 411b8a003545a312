"""The analysis jobs' command-line glue: ``bellowpair plot`` (Fig. 4 and the error
statistics of a run log), ``bellowpair calibrate`` (the open-loop calibration sweep and its
table) and ``bellowpair experiments`` (Section IV-B on the emulator); :mod:`bellowpair.cli`
wires them.  The work is in :mod:`bellowpair.firmware_host.analysis`.
"""

from __future__ import annotations

import sys
from pathlib import Path

from bellowpair.firmware_host.analysis.fig4 import plot_fig4
from bellowpair.firmware_host.analysis.segments import (DEFAULT_BAND_M, DEFAULT_HOLD_S,
                                                        error_statistics, format_statistics)
from bellowpair.firmware_host.analysis.summary import (CONTROLLERS, FIG6_CONTROLLERS,
                                                       ExperimentError, format_mm, format_s)
from bellowpair.firmware_host.config import EMULATED_CONFIG
from bellowpair.firmware_host.errors import PumpError
from bellowpair.firmware_host.position import PositionError
from bellowpair.firmware_host.runlog import read_log
from bellowpair.firmware_host.sweep import LEVEL_KINDS, SPLITS
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

from .rig import (add_config_arguments, add_rig_choice_arguments, config_from_args,
                  rig_from_args)
from .progress import Progress

__all__ = ["default_plot_path", "add_plot_arguments", "run_plot", "add_calibrate_arguments",
           "run_calibrate", "add_experiments_arguments", "run_experiments_cli"]

_M_TO_MM = 1e3


# ---------------------------------------------------------------------------- plot


def default_plot_path(log_path) -> Path:
    """Where ``bellowpair plot LOG.csv`` writes its PNG: ``LOG_fig4.png`` beside the log."""
    log_path = Path(log_path)
    return log_path.with_name(f"{log_path.stem}_fig4.png")


def add_plot_arguments(parser):
    """Add the options of the ``plot`` subcommand to an ``argparse`` parser; return it.

    ``LOG.csv`` (positional), ``--out PNG``, ``--band-mm``, ``--hold-s``, ``--after-s``,
    ``--title``.  The subcommand runs :func:`run_plot`.
    """
    parser.add_argument("log", metavar="LOG.csv",
                        help="a run log written by the host loop (its NAME.json sidecar is "
                             "read if present)")
    parser.add_argument("--out", metavar="PNG", default=None,
                        help="the Fig. 4 PNG (default: LOG_fig4.png beside the log)")
    parser.add_argument("--band-mm", type=float, default=DEFAULT_BAND_M * _M_TO_MM,
                        help="settling band on |x - x*|, mm (default %(default)g: just above "
                             "the paper's 0.043 mm maximum error after settling)")
    parser.add_argument("--hold-s", type=float, default=DEFAULT_HOLD_S,
                        help="the error must stay in the band this long before a segment "
                             "ends to count as settled, s (default %(default)g)")
    parser.add_argument("--after-s", type=float, default=None,
                        help="statistics from this long after each segment's start, s, "
                             "instead of from the settling instant (the paper's 'after "
                             "settling' is t = 135 s)")
    parser.add_argument("--title", default=None, help="figure title (default: the log's name "
                                                      "and end reason)")
    return parser


def run_plot(args) -> int:
    """Run ``bellowpair plot``: print the error statistics of a log and write its Fig. 4.

    Parameters
    ----------
    args : argparse.Namespace
        From a parser set up by :func:`add_plot_arguments`.

    Returns
    -------
    int
        0 on success; 2 on bad input (the message, naming the file or option, on stderr).
    """
    prog = "bellowpair plot"
    try:
        band_mm = real("--band-mm", args.band_mm, lambda v: v > 0, "> 0 mm (the settling band)")
        hold_s = real("--hold-s", args.hold_s, lambda v: v >= 0, ">= 0 s")
        after_s = None if args.after_s is None else real(
            "--after-s", args.after_s, lambda v: v >= 0, ">= 0 s after each segment's start")
        data = read_log(args.log)
        for note in data.notes:
            print(f"{prog}: note: {note}", file=sys.stderr)
        stats = error_statistics(data, band_m=band_mm / _M_TO_MM, hold_s=hold_s,
                                 after_s=after_s)
        out = Path(args.out) if args.out is not None else default_plot_path(args.log)
        print(f"{data.path}: {data.n_rows} rows, "
              f"{data.columns['t'][-1] - data.columns['t'][0]:.3f} s, "
              f"{len(stats.segments)} setpoint segment(s), end reason: "
              f"{data.end_reason or 'none (not closed)'}")
        print(format_statistics(stats))
        plot_fig4(data.control_only(), out, stats=stats, title=args.title)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # e.g. the PNG's folder is a file
        print(f"{prog}: cannot write the PNG: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0

# ---------------------------------------------------------------- calibrate, experiments


def add_calibrate_arguments(parser):
    """Add the options of ``bellowpair calibrate`` to an ``argparse`` parser; return it.

    ``--out TABLE.json``, ``--log CSV``, ``--rig {in-process,pty,hardware}``,
    ``--level {displacement,position}``, ``--d-max-mm`` (displacement levels) or
    ``--dx-max-mm`` (position levels), ``--levels-per-side``, ``--dwell-s``, ``--ramp-s``,
    ``--split``, ``--load-g``, ``--seed``, ``--overwrite``, ``--config``, ``--set``,
    ``--model``.  Any model the rig runs (``N`` pumps).  The subcommand runs
    :func:`run_calibrate`.
    """
    parser.add_argument("--out", metavar="TABLE.json", default="build/openloop_table.json",
                        help="the open-loop table (default: build/openloop_table.json)")
    parser.add_argument("--log", metavar="CSV", default=None,
                        help="the sweep's run log (default: TABLE_calibration.csv beside "
                             "the table)")
    add_rig_choice_arguments(parser, "the sweep")
    parser.add_argument("--level", choices=LEVEL_KINDS, default=None,
                        help="what a level of the staircase is: displacement = the pair's "
                             "differential plunger displacement d = p2 - p1 (the default for "
                             "a pair whose actuator 2 pushes +x, as the paper's); position = "
                             "the nominal payload displacement dx from the start along the "
                             "model's consistent plunger path (the default for every other "
                             "model: any number of pumps, any signs)")
    parser.add_argument("--d-max-mm", type=float, default=None,
                        help="displacement levels: largest differential plunger displacement "
                             "|p2 - p1|, mm (default 0.8)")
    parser.add_argument("--dx-max-mm", type=float, default=None,
                        help="position levels: largest nominal payload displacement |dx| "
                             "from the start, mm (default 0.8)")
    parser.add_argument("--levels-per-side", type=int, default=4,
                        help="staircase levels on each side of the start (default "
                             "%(default)d)")
    parser.add_argument("--dwell-s", type=float, default=4.0,
                        help="hold per level, s (default %(default)g)")
    parser.add_argument("--ramp-s", type=float, default=1.0,
                        help="move between levels, s (default %(default)g)")
    parser.add_argument("--split", choices=SPLITS, default="geometry",
                        help="how a displacement is shared between the plungers (default "
                             "%(default)s)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing table and log")
    add_config_arguments(parser, default=str(EMULATED_CONFIG))
    return parser


def run_calibrate(args) -> int:
    """Run ``bellowpair calibrate``: the sweep, then the table.

    Returns
    -------
    int
        0 on success; 1 if the sweep did not complete; 2 on bad input (the message, naming
        the option or file, on stderr).
    """
    # The emulator and the experiments load the extension: imported here, when the command
    # runs (building the parser must not need it: `bellowpair generate` comes before it).
    from bellowpair.firmware_host.analysis.experiments import calibrate

    from bellowpair.firmware_host.sweep import default_level_kind

    prog = "bellowpair calibrate"
    try:
        for option, value in (("--d-max-mm", args.d_max_mm), ("--dx-max-mm", args.dx_max_mm)):
            if value is not None:
                real(option, value, lambda v: v > 0, "> 0 mm")
        real("--load-g", args.load_g, lambda v: v >= 0, ">= 0 g")
        config = config_from_args(args)
        kind = args.level
        if kind is None:
            kind = ("displacement" if args.split == "symmetric"
                    else default_level_kind(config.model, config.phys))
        for option, value, wants in (("--d-max-mm", args.d_max_mm, "displacement"),
                                     ("--dx-max-mm", args.dx_max_mm, "position")):
            if value is not None and kind != wants:
                other = "--dx-max-mm" if wants == "displacement" else "--d-max-mm"
                raise ParameterError(option, value, f"no {option} with {kind} levels (the "
                                     f"sweep of the model {config.model.name}: pass {other}, "
                                     f"or --level {wants})")
        rig, load = rig_from_args(args)
        with Progress("calibrate", "s") as bar:
            result = calibrate(
                config, args.out, rig=rig, log_path=args.log,
                d_max_m=None if args.d_max_mm is None else args.d_max_mm * 1e-3,
                dx_max_m=None if args.dx_max_mm is None else args.dx_max_mm * 1e-3,
                n_per_side=args.levels_per_side, dwell_s=args.dwell_s, ramp_s=args.ramp_s,
                split=args.split, kind=kind, load=load, overwrite=args.overwrite,
                on_cycle=lambda t_s, total_s: bar(round(max(0.0, t_s), 1), total_s))
    except (ParameterError, FileExistsError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # e.g. a rig whose position source needs an object
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except (ExperimentError, PumpError, PositionError) as exc:
        # The pumps are stopped (Rig's exit) before this is printed.
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    t = result.table
    names = ", ".join(config.actuator_names)
    print(f"calibration sweep: {len(result.sweep.levels_m)} {result.sweep.kind} levels "
          f"({result.sweep.symbol} up to {max(result.sweep.levels_m) * 1e3:g} mm) on "
          f"{config.model.name} ({config.n_actuators} pump"
          f"{'s' if config.n_actuators != 1 else ''}: {names}), "
          f"{result.sweep.duration_s:g} s of control, {result.wall_s:.1f} s wall; log "
          f"{result.log_path}")
    print(f"table: {len(t.x_m)} points, x in [{t.x_m[0] * 1e3:.4f}, {t.x_m[-1] * 1e3:.4f}] mm"
          + (f"; dropped as saturated: {[d['levels'] for d in t.provenance['dropped']]}"
             if t.provenance.get("dropped") else ""))
    print(f"wrote {result.table_path}")
    return 0


def _seeds(text: str) -> list:
    """``--seeds 1,2,3``: the integers of a comma-separated list."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ParameterError("--seeds", text, "comma-separated integers, e.g. 1,2,3,4,5") \
            from None


def _names(text):
    """``--controllers`` / ``--fig6-controllers``: comma-separated names (``none``: an
    empty list), or None."""
    if text is None:
        return None
    if text.strip().lower() == "none":
        return ()
    return tuple(name.strip() for name in text.split(",") if name.strip())


def add_experiments_arguments(parser):
    """Add the options of ``bellowpair experiments`` to an ``argparse`` parser; return it.

    ``--out DIR``, ``--quick``, ``--seeds 1,2,3,4,5``, ``--load-g G [G ...]``,
    ``--controllers A,B,...``, ``--fig6-controllers A,B,...``, ``--workers``, ``--config``,
    ``--set``.  The subcommand runs :func:`run_experiments_cli`.
    """
    parser.add_argument("--out", metavar="DIR", default="build/experiments",
                        help="output folder (default: build/experiments)")
    parser.add_argument("--quick", action="store_true",
                        help="short runs (for tests): the same experiments in about a third "
                             "of the time")
    parser.add_argument("--seeds", default=None,
                        help="noise seeds of the Fig. 5a repetitions, comma-separated "
                             "(default 1,2,3,4,5; quick: 1,2,3)")
    parser.add_argument("--load-g", type=float, nargs="+", default=None, dest="loads_g",
                        help="masses on the pulley for Figs. 5b and 6, g (default 50 75 100)")
    parser.add_argument("--controllers", default=None,
                        help="the controllers of Fig. 5b, comma-separated, of "
                             f"{','.join(CONTROLLERS)} (default: all)")
    parser.add_argument("--fig6-controllers", default=None, dest="fig6_controllers",
                        help="the controllers of Fig. 6, comma-separated (default "
                             f"{','.join(FIG6_CONTROLLERS)}; open_loop if its table covers "
                             "the setpoints; 'none' for no Fig. 6)")
    parser.add_argument("--workers", type=int, default=None,
                        help="parallel processes (default: 2, or 1 on a one-core machine)")
    add_config_arguments(parser, default=str(EMULATED_CONFIG))
    return parser


def run_experiments_cli(args) -> int:
    """Run ``bellowpair experiments`` (``make experiments``).

    Returns
    -------
    int
        0 if every run completed and the summary is complete; 1 otherwise (the problems on
        stderr); 2 on bad input.
    """
    from bellowpair.firmware_host.analysis.experiments import run_experiments

    prog = "bellowpair experiments"
    try:
        seeds = None if args.seeds is None else _seeds(args.seeds)
        controllers = _names(getattr(args, "controllers", None))
        fig6 = _names(getattr(args, "fig6_controllers", None))
        config = config_from_args(args)
        with Progress("experiments", "run") as bar:
            summary = run_experiments(args.out, quick=args.quick, seeds=seeds,
                                      loads_g=args.loads_g, controllers=controllers,
                                      fig6_controllers=fig6, config=config,
                                      workers=args.workers, progress=bar.write, bar=bar)
    except ParameterError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except ExperimentError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    out = Path(args.out)
    a = summary["fig5a"]
    print(f"Fig. 5a ({a['repetitions']} repetitions): max std {format_mm(a['max_std_m'], 4)} mm "
          f"(paper 0.022), max error {format_mm(a['max_error_m'], 4)} mm (0.043), mean "
          f"{format_mm(a['mean_error_m'], 4)} mm (0.006), std "
          f"{format_mm(a['std_error_m'], 4)} mm (0.033)")
    for r in summary["fig5b"]:
        print(f"Fig. 5b {r['load_g']:>5g} g {r['controller']:<15} settling "
              f"{format_s(r.get('settling_s')):>6} s, dip {format_mm(r.get('dip_m'), 3)} mm, "
              f"max error {format_mm(r['max_error_m'], 4)} mm, mean "
              f"{format_mm(r['mean_error_m'], 4)} mm, std {format_mm(r['std_error_m'], 4)} mm")
    for r in summary.get("common_mode") or []:
        drift = "-" if r["drift_pa"] is None else f"{r['drift_pa']:.0f} Pa"
        ref = ("its first settled value" if r["setpoint_pa"] is None
               else f"{r['setpoint_pa']:g} Pa")
        print(f"Fig. 6  {r['load_g']:>5g} g {r['controller']:<15} common mode "
              f"({r['quantity']}) drift {drift} from {ref}")
    print(f"wrote {out / 'summary.json'}, {out / 'summary.md'}, fig5a.png, fig5b.png, "
          f"fig6.png, common_mode.png ({summary['wall_s']:.0f} s)")
    if not summary["complete"]:
        for p in summary["problems"]:
            print(f"{prog}: {p}", file=sys.stderr)
        return 1
    return 0
