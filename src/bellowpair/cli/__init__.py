"""``bellowpair``: one console script, a subcommand per job.  SI units unless a name says not.

Subcommands import what they need when they run, so ``bellowpair generate`` works before the
extension has been rebuilt from the C it is about to write.
"""

from __future__ import annotations

import argparse
import filecmp
import sys
import tempfile
from pathlib import Path

__all__ = ["main", "build_parser"]


def _tuning_failures(report) -> str:
    """Which stability conditions a tuning fails over the envelope, one per line."""
    g = report.gains
    lines = [f"the tuning k_p={g.k_p!r}, k_m={g.k_m!r}, k_i={g.k_i!r}, alpha={g.alpha!r} "
             f"fails {len(report.failures)} stability condition(s) over the validity envelope "
             f"(M(x) in [{report.mass.lo:.9g}, {report.mass.hi:.9g}] kg):"]
    lines += [f"  {c.source}: {c.describe()}" for c in report.failures]
    return "\n".join(lines)


def _tuning_refusal(report) -> str:
    """The message of ``generate`` for a tuning that fails a stability condition."""
    return (f"refusing to generate C: {_tuning_failures(report)}\n"
            "check it with `bellowpair tuning` (same gain options); pass --allow-unstable "
            "to generate anyway (manifest.json then records verified: false)")


def _output_folder(path, option: str = "--out") -> Path:
    """``path`` if it is, or can be created as, a writable folder; else a
    :class:`~bellowpair.model.errors.ParameterError` -- before any work, nothing created."""
    import os

    from bellowpair.model.errors import ParameterError

    folder = Path(path)
    probe = folder
    while not probe.exists() and probe.parent != probe:  # the ancestor that gets the folders
        probe = probe.parent
    if not probe.is_dir():
        raise ParameterError(option, str(path), f"a folder that can be created ({probe} is "
                                                f"not a folder)")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ParameterError(option, str(path), f"a folder that can be written ({probe} is "
                                                f"not writable)")
    return folder


def _cmd_generate(args) -> int:
    from bellowpair.codegen.generate import REQUIRED_FILES, generate
    from .gains import gains_from_args
    from .models import model_from_args, model_label
    from bellowpair.verify.tuning import check_tuning

    model, phys = model_from_args(args)
    if args.out is not None:
        out = Path(args.out)
    else:
        out = Path("generated") if model is None else Path("build", "models", model.name,
                                                           "generated")
    gains = gains_from_args(args)
    report = check_tuning(gains, phys)
    if not report.holds and not args.allow_unstable:
        # Before anything is written.
        print(f"bellowpair generate: {_tuning_refusal(report)}", file=sys.stderr)
        return 2
    if not report.holds:
        print(f"bellowpair generate: warning: --allow-unstable: the tuning fails "
              f"{', '.join(c.name for c in report.failures)}; recorded in manifest.json as "
              f"verified: false", file=sys.stderr)
    tuning = report.manifest_record()
    if args.check:
        with tempfile.TemporaryDirectory() as tmp:
            generate(tmp, tuning=tuning, model=model)
            differ = [name for name in REQUIRED_FILES
                      if not (out / name).is_file()
                      or not filecmp.cmp(Path(tmp) / name, out / name, shallow=False)]
        if differ:
            print(f"{out}/ is out of date with model/ and codegen/: {', '.join(differ)} "
                  f"differ from a fresh generation; run `make generate`", file=sys.stderr)
            return 1
        print(f"{out}/ matches a fresh generation ({len(REQUIRED_FILES)} files)")
        return 0
    manifest = generate(_output_folder(out), tuning=tuning, model=model)
    for f in manifest["functions"]:
        ins = ", ".join(p["name"] for p in f["inputs"])
        outs = ", ".join(p["name"] for p in f["outputs"])
        print(f"  {f['c_symbol']:<24} ({ins}) -> ({outs})")
    verdict = (f"verified, margin {report.margin:.4g} ({report.binding})" if report.holds
               else "NOT verified (--allow-unstable)")
    print(f"tuning k_p={gains.k_p:g}, k_m={gains.k_m:g}, k_i={gains.k_i:g}, "
          f"alpha={gains.alpha:g}: {verdict}")
    print(f"wrote {', '.join(REQUIRED_FILES)} to {out}/ for {model_label(model)} "
          f"(CasADi {manifest['casadi_version']}, model {manifest['model_hash'][:12]})")
    return 0


def _cmd_tuning(args) -> int:
    from .gains import gains_from_args
    from .models import model_from_args, model_label
    from bellowpair.verify.tuning import admissible_region_plot, check_tuning

    model, phys = model_from_args(args)
    gains = gains_from_args(args)
    _output_folder(args.out)
    report = check_tuning(gains, phys, epsilon=args.epsilon)
    m = report.mass
    print(f"model {model_label(model)}")
    print(f"tuning k_p={gains.k_p:g} N/m, k_m={gains.k_m:g}, k_i={gains.k_i:g} 1/s, "
          f"alpha={gains.alpha:g} 1/s; R = {phys.R:g} N*s/m, epsilon = {args.epsilon:g} N/m")
    print(f"mass M(x) over the stroke [{m.x_lo:g}, {m.x_hi:g}] m: [{m.lo:.12g}, {m.hi:.12g}] kg "
          f"(interval enclosure; {m.n_samples} samples: [{m.sampled_lo:.12g}, "
          f"{m.sampled_hi:.12g}] kg)")
    print(f"(R - alpha M) alpha k_m over the envelope: [{report.product_lo:.9g}, "
          f"{report.product_hi:.9g}]")
    rows = [("condition", "quantity", "range over envelope", "required", "slack", "rel. slack",
             "holds")]
    for c in report.conditions:
        unit = f" {c.unit}" if c.unit else ""
        rows.append((c.name, c.quantity, f"[{c.value_lo:.6g}, {c.value_hi:.6g}]{unit}",
                     f"> {c.required:.6g}{unit}", f"{c.slack:.6g}", f"{c.relative_slack:.4f}",
                     "yes" if c.holds else "NO"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip())
    print(f"margin {report.margin:.6g} (smallest relative slack), binding: {report.binding}")
    png = admissible_region_plot(phys, Path(args.out) / "tuning_region.png",
                                 gains_marks={"under test": gains}, epsilon=args.epsilon)
    print(f"wrote {png}")
    if not report.holds:
        print(f"the tuning FAILS: {', '.join(c.name for c in report.failures)}")
        return 1
    print("the tuning satisfies Proposition 2" + (" and Remark 3" if args.epsilon else "")
          + " over the whole envelope")
    return 0


def _cmd_verify(args) -> int:
    from bellowpair.verify.report import format_table, run_verify
    from .gains import gains_from_args
    from .models import model_from_args, model_label

    model, phys = model_from_args(args)
    claims, elapsed_s, written = run_verify(gains=gains_from_args(args), phys=phys,
                                            out_dir=_output_folder(args.out))
    print(f"model {model_label(model)}")
    print(format_table(claims))
    shipped_fail = [c.id for c in claims if c.subject == "shipped" and not c.holds]
    printed_fail = [c.id for c in claims if c.subject == "printed" and not c.holds]
    n_a = [c.id for c in claims if not c.applicable]
    print()
    print(f"{len(claims)} claims in {elapsed_s:.1f} s: shipped {len(shipped_fail)} failing, "
          f"printed {len(printed_fail)} findings, {len(n_a)} not applicable to this model; "
          f"wrote {', '.join(map(str, written))}")
    if shipped_fail:
        print(f"shipped claims FAIL: {', '.join(shipped_fail)}", file=sys.stderr)
        return 1
    return 0


def _cmd_simulate(args) -> int:
    from bellowpair import sim
    from .gains import gains_from_args
    from .laws import law_inputs_from_args
    from .models import model_from_args, model_label
    from bellowpair.model.controller import LAW_INPUTS
    from bellowpair.verify.tuning import check_tuning

    model, phys = model_from_args(args)
    gains = gains_from_args(args)
    report = check_tuning(gains, phys)
    if not report.holds:
        # Simulating an unstable tuning is legitimate (to see it fail); say so up front.
        print(f"bellowpair simulate: warning: {_tuning_failures(report)}\nsimulating anyway",
              file=sys.stderr)
    config = sim.SimConfig(
        phys=phys,
        model=model,
        gains=gains,
        law=args.law,
        law_inputs=law_inputs_from_args(args),
        x_star=args.x_star,
        duration=args.duration,
        method=args.method if args.engine == "scipy" else "RK45",
        rtol=args.rtol,
        engine=args.engine,
    )
    out = _output_folder(args.out)
    results = []
    for force in args.forces:
        res = sim.simulate(force, config)
        sim.write_csv(res, out / f"{force}.csv")
        results.append(res)
    sim.plot_fig2(results, out / "fig2.png")
    print(f"model {model_label(model)}")
    inputs = "".join(f", {name} = {v:g} {unit}" for (name, unit), v in
                     zip(LAW_INPUTS[args.law], config.law_inputs))
    print(f"closed loop, law={args.law}{inputs}, gains k_p={gains.k_p:g}, k_m={gains.k_m:g}, "
          f"k_i={gains.k_i:g}, alpha={gains.alpha:g}, x* = {args.x_star!r} m, "
          f"{args.duration} s, engine {args.engine} ({config.method}) rtol={args.rtol:g}")
    n_act = 2 if model is None else model.n_actuators
    pressures = [f"P{j}" for j in range(1, n_act + 1)]
    header = ("force", "final x [m]", "x - x* [m]", "final F_tilde [N]", "2% settling [s]",
              *(f"peak |{P}| [Pa]" for P in pressures))
    print("  ".join(f"{h:>17}" for h in header))
    for res in results:
        c = res.columns
        row = (res.force, f"{res.final('x'):.9g}", f"{res.final('x') - args.x_star:.3e}",
               f"{res.final('F_tilde'):.6g}",
               f"{sim.settling_time(c['t'], c['x'], args.x_star):.3f}",
               *(f"{abs(c[P]).max():.4g}" for P in pressures))
        print("  ".join(f"{v:>17}" for v in row))
    print(f"wrote {', '.join(f'{f}.csv' for f in args.forces)} (+ .json metadata) and fig2.png "
          f"to {out}/")
    return 0


def _cmd_bench(args) -> int:
    from bellowpair.bench import format_table, run_bench

    out = Path(args.out)
    from bellowpair.model.modelfile import load_model

    for path in args.model:
        load_model(path)  # a bad file is refused before anything runs
    print(format_table(run_bench(repo=Path(args.repo), out=out, quick=args.quick,
                                 models=args.model)))
    print(f"wrote {out}")
    return 0


def _cmd_info(args) -> int:
    from bellowpair import compiled
    from .models import model_from_args, model_label

    model, _phys = model_from_args(args)
    ext = compiled.extension_for(model)
    where = "installed" if model is None else f"built on demand, {ext.__file__}"
    print(f"model {model_label(model)}: extension {ext.__name__} ({where}), generated by "
          f"CasADi {ext.CASADI_VERSION}, model hash {ext.MODEL_HASH}")
    for name in ext.function_names():
        print(f"  {name}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .gains import add_gain_arguments
    from .laws import add_law_arguments
    from .models import add_model_argument

    parser = argparse.ArgumentParser(
        prog="bellowpair",
        description="Soft hydraulic actuators on one axis (the paper's antagonistic pair, or "
                    "any model file): model -> generated C -> simulation/rig. All quantities "
                    "SI unless an option's name says otherwise.")
    sub = parser.add_subparsers(dest="command", required=True)

    g = sub.add_parser("generate", help="emit the controller/plant C into generated/",
                       description="Build CasADi Functions from model/ and emit C, headers and "
                                   "manifest.json (deterministic).")
    g.add_argument("--out", default=None,
                   help="output folder (default: generated for the paper's pair, "
                        "build/models/NAME/generated for another --model)")
    add_model_argument(g)
    g.add_argument("--check", action="store_true",
                   help="do not write: exit 1 if OUT differs from a fresh generation")
    g.add_argument("--allow-unstable", action="store_true",
                   help="generate even if the tuning fails Proposition 2 / Remark 3 over the "
                        "envelope (recorded in manifest.json as verified: false); without it "
                        "such a tuning exits 2 and nothing is written")
    add_gain_arguments(g)
    g.set_defaults(func=_cmd_generate)

    s = sub.add_parser("simulate", help="closed-loop simulation of Fig. 2",
                       description="Simulate eq. (7) with the compiled controller and observer "
                                   "under the forces of Section IV-A; write CSVs and fig2.png.")
    s.add_argument("--out", default="build/sim", help="output folder (default: build/sim)")
    add_model_argument(s)
    s.add_argument("--forces", nargs="+", default=["F1", "F2", "F3"],
                   choices=["F1", "F2", "F3"], help="which external forces (default: all)")
    add_law_arguments(s)
    add_gain_arguments(s)
    s.add_argument("--x-star", type=float, default=1e-3, help="setpoint, m (default 0.001)")
    s.add_argument("--duration", type=float, default=20.0, help="simulated time, s")
    s.add_argument("--engine", default="scipy", choices=["scipy", "c"],
                   help="scipy: solve_ivp on the compiled functions (any law); c: the "
                        "generated closed loop integrated in C, Dormand-Prince 5(4) (shipped "
                        "law only; much faster)")
    s.add_argument("--method", default="DOP853",
                   help="solve_ivp method for --engine scipy (default DOP853)")
    s.add_argument("--rtol", type=float, default=1e-10, help="solve_ivp relative tolerance")
    s.set_defaults(func=_cmd_simulate)

    t = sub.add_parser("tuning", help="check a tuning against Proposition 2 / Remark 3",
                       description="Check the stability conditions of Proposition 2 (and "
                                   "Remark 3 for epsilon > 0) over the validity envelope, with "
                                   "a rigorous (interval) enclosure of the mass M(x); print "
                                   "the conditions, the margin and the binding one, and plot "
                                   "the admissible (alpha, k_m) region.  Exit 1 if the tuning "
                                   "fails.")
    add_gain_arguments(t)
    add_model_argument(t)
    t.add_argument("--epsilon", type=float, default=0.0,
                   help="Remark 3: bound on c of dF/dt = c xdot, N/m (default 0)")
    t.add_argument("--out", default="build/verify",
                   help="folder of tuning_region.png (default: build/verify)")
    t.set_defaults(func=_cmd_tuning)

    v = sub.add_parser("verify", help="check Section III's claims; write build/verify.json",
                       description="Run every machine check of the paper's claims (as printed "
                                   "and as shipped) and write verify.json / verify.md.")
    add_gain_arguments(v)
    add_model_argument(v)
    v.add_argument("--out", default="build", help="output folder (default: build)")
    v.set_defaults(func=_cmd_verify)

    b = sub.add_parser("bench", help="benchmarks (ratios against baselines in the same run)",
                       description="Time the controller step (extension, CasADi, plain Python, "
                                   "raw C) and the toolchain; write a JSON of every figure.")
    b.add_argument("--out", default="build/bench.json", help="result file (default: "
                                                             "build/bench.json)")
    b.add_argument("--repo", default=".", help="repository root holding generated/ (for the "
                                               "raw-C harness; default: .)")
    b.add_argument("--quick", action="store_true",
                   help="few repetitions: checks the benchmark runs, numbers are rough")
    b.add_argument("--model", metavar="FILE", action="append", default=[],
                   help="also measure this model file (generate, verify, controller step; "
                        "repeatable); N = 1, 2, 3 examples are always measured")
    b.set_defaults(func=_cmd_bench)

    from . import analysis
    from . import rig

    r = sub.add_parser("rig", help="run the host loop on the live rig (or an emulator)",
                       description="Find the pumps by handshake key, calibrate them, run the "
                                   "generated controller at a fixed rate and log every cycle. "
                                   "Faults, Ctrl-C and SIGTERM stop the pumps first, each "
                                   "stop confirmed by the pump.  Exit 0 completed, 1 fault, 2 "
                                   "bad input (nothing moved), 3 a pump did not confirm its "
                                   "stop (cut its power), 130 interrupted.")
    rig.add_rig_arguments(r)
    r.set_defaults(func=rig.run_rig)

    e = sub.add_parser("emulate", help="emulate the rig: one pump per actuator on "
                                       "pseudo-terminals",
                       description="One legacy pump firmware per actuator of the rig's model "
                                   "(two for the paper's pair) on pseudo-terminals, driven by "
                                   "the plant of eq. (7) in real time, and the payload "
                                   "position as a UDP stream; run `bellowpair rig` against "
                                   "them.")
    rig.add_emulate_arguments(e)
    e.set_defaults(func=rig.run_emulate)

    d = sub.add_parser("rig-demo", help="the emulator and the host loop, real time (make "
                                        "rig-demo)",
                       description="Start the emulator (50 g, model mismatch on), run the host "
                                   "loop against it through the pseudo-terminals with a "
                                   "setpoint schedule on both sides of the start, write "
                                   "demo.csv and demo.png, print the error statistics.  Exit "
                                   "1 if the loop faulted.")
    rig.add_rig_demo_arguments(d)
    d.set_defaults(func=rig.run_rig_demo)

    ca = sub.add_parser("calibrate", help="calibration sweep -> open-loop lookup table",
                        description="Run the open-loop calibration sweep on the emulator or "
                                    "the rig (same host loop, logging and safety) and save "
                                    "the lookup table x* -> stepper positions with its "
                                    "provenance.")
    analysis.add_calibrate_arguments(ca)
    ca.set_defaults(func=analysis.run_calibrate)

    ex = sub.add_parser("experiments", help="Section IV-B on the emulator (make experiments)",
                        description="Fig. 5b (loads, energy shaping vs open loop), Fig. 5a "
                                    "(five repetitions), Fig. 6 (setpoints on both sides), and "
                                    "a summary next to the paper's numbers, computed from the "
                                    "run logs; faster than real time.")
    analysis.add_experiments_arguments(ex)
    ex.set_defaults(func=analysis.run_experiments_cli)

    pl = sub.add_parser("plot", help="Fig. 4 panels and error statistics of a run log")
    analysis.add_plot_arguments(pl)
    pl.set_defaults(func=analysis.run_plot)

    i = sub.add_parser("info", help="what the extension of a model was built from")
    add_model_argument(i)
    i.set_defaults(func=_cmd_info)
    return parser


#: Commands whose every failure ends in one line on stderr and exit 2, never a traceback
#: (set BELLOWPAIR_TRACEBACK=1 to see the traceback of an unexpected one).
_ONE_LINE_FAILURES = ("generate", "verify", "tuning", "simulate")


def _failure_text(exc) -> str:
    """One line for an unexpected failure: what could not be done and why."""
    if isinstance(exc, OSError) and exc.filename is not None:
        return f"cannot write or read {str(exc.filename)!r}: {exc.strerror or exc}"
    text = " ".join(str(exc).split()) or "(no message)"
    return f"{type(exc).__name__}: {text}"


def main(argv=None) -> int:
    import os

    from bellowpair.model.errors import (EnvelopeError, ModelError, ParameterError,
                                         SimulationError)

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (EnvelopeError, ParameterError) as exc:
        print(f"bellowpair {args.command}: {exc}", file=sys.stderr)
        return 2
    except (ModelError, SimulationError) as exc:
        print(f"bellowpair {args.command}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except Exception as exc:
        if args.command not in _ONE_LINE_FAILURES or os.environ.get("BELLOWPAIR_TRACEBACK"):
            raise
        print(f"bellowpair {args.command}: {_failure_text(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
