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


#: The options that ask for the sampled loop (besides --config).
_SAMPLED_OPTIONS = ("rate_hz", "k_u", "stepper_mapping", "velocity_cutoff_hz", "tick_phase_ms",
                    "choose_k_u", "suggest_gains", "stiffen", "load_g", "x_star", "law")


def _tuning_inputs(args):
    """``(model, phys, gains, config)`` of the tuning command: from ``--config`` (its model,
    parameters and gains; ``--model`` and the gain options override) or from ``--model`` and
    the gain options alone (``config`` None)."""
    from bellowpair.model.params import Gains
    from .gains import gains_from_args
    from .models import model_from_args

    if args.config is None:
        model, phys = model_from_args(args)
        return model, phys, gains_from_args(args), None
    from bellowpair.firmware_host.config import load_config
    from bellowpair.verify.tuning import gains_from_file

    config = load_config(args.config, model=args.model,
                         overrides={"control.allow_unstable": True})
    gains = config.control.gains
    if args.gains is not None:
        gains = Gains.preset(args.gains)
    changes = dict(gains_from_file(args.gains_file)) if args.gains_file else {}
    for name in ("k_p", "k_m", "k_i", "alpha"):
        if getattr(args, name) is not None:
            changes[name] = float(getattr(args, name))
    if changes:
        gains = gains.replace(**changes)
    return config.compiled_model, config.phys, gains, config


def _sampled_rig(args, config):
    """The :class:`~bellowpair.verify.sampled.SampledRig` of the tuning command's options
    (a ``--config``'s rig, or the host loop's defaults), and where it came from."""
    from bellowpair.firmware_host.config.sections import ControlConfig, FilterConfig
    from bellowpair.verify.sampled import SampledRig

    changes = {}
    if args.rate_hz is not None:
        changes["sample_rate_hz"] = args.rate_hz
    if args.k_u is not None:
        changes["k_U"] = args.k_u
    if args.stepper_mapping is not None:
        changes["stepper_mapping"] = args.stepper_mapping
    if args.velocity_cutoff_hz is not None:
        changes["velocity_cutoff_hz"] = args.velocity_cutoff_hz
    if args.tick_phase_ms is not None:
        changes["tick_phase_s"] = args.tick_phase_ms * 1e-3
    if config is not None:
        return SampledRig.from_config(config, **changes), Path(args.config).name
    defaults = {f: ControlConfig.__dataclass_fields__[f].default
                for f in ("sample_rate_hz", "k_U", "stepper_mapping")}
    defaults["velocity_cutoff_hz"] = FilterConfig.__dataclass_fields__[
        "velocity_cutoff_hz"].default
    defaults.update(changes)
    return SampledRig(**defaults), "the host loop's defaults (no --config)"


def _print_sampled(res, label, load_g) -> None:
    r = res.rig
    mapping = (f"k_U = {r.k_U:.4g} (gain form)" if r.stepper_mapping == "gain"
               else "the min-jerk 2dt form")
    print(f"sampled loop ({label}): {r.sample_rate_hz:g} Hz, {mapping}, velocity filter "
          f"{r.velocity_cutoff_hz:g} Hz, pressure filter "
          f"{'off' if r.pressure_cutoff_hz is None else f'{r.pressure_cutoff_hz:g} Hz'}, "
          f"syringe {r.syringe_area_m2:.4g} m^2, firmware tick {r.tick_hz:.5g} Hz; law "
          f"{res.law}; load {load_g:g} g ({res.load_n:.4g} N), x* = {res.x_star_m:g} m")
    phases = [b[0] for b in res.by_phase]
    span = (f"{phases[0] * 1e3:.1f} ms" if len(phases) == 1 else
            f"{phases[0] * 1e3:.1f}-{phases[-1] * 1e3:.1f} ms")
    mode = f"{res.frequency_hz:.3g} Hz" if res.frequency_hz > 0 else "a real mode"
    tau = (f", time constant {1 / res.decay_rate_per_s:.3g} s" if res.decay_rate_per_s > 0
           else "")
    print(f"  {'stable' if res.stable else 'UNSTABLE'}: spectral radius "
          f"{res.spectral_radius:.6f} per cycle (worst over the tick phases {span}, at "
          f"{res.worst_phase_s * 1e3:.1f} ms), dominant mode decay "
          f"{res.decay_rate_per_s:.4g} 1/s{tau}, {mode}")
    neutral = ", ".join(f"{abs(e):.9f}" for e in res.neutral_eigenvalues) or "none"
    print(f"  neutral modes (the equilibrium set's {len(res.neutral_eigenvalues)} "
          f"direction(s), excluded): |eigenvalue| {neutral}")
    print(f"  the continuous closed loop at the same equilibrium, for comparison: decay "
          f"{res.continuous_decay_rate_per_s:.4g} 1/s, {res.continuous_frequency_hz:.3g} Hz; "
          f"one plunger step is {res.step_pressure_pa:.3g} Pa in the smallest actuator "
          "(whole steps are not modelled)")


def _tuning_law(args):
    """``(law, law_options)``: ``--law`` (else a ``--config``'s ``control.law``, else
    shipped) and its extra values: the config's, then ``--law-option NAME=VALUE``."""
    from bellowpair.model.errors import ParameterError
    from bellowpair.model.validate import real
    from bellowpair.verify.sampled import law_function, law_inputs

    config = getattr(args, "_config", None)
    ctl = getattr(config, "control", None)
    law = args.law or getattr(ctl, "law", None) or "shipped"
    law_function(law)
    options = {}
    if ctl is not None and getattr(ctl, "law", None) == law and hasattr(ctl, "law_inputs"):
        options.update(zip(law_inputs(law), ctl.law_inputs))
    for text in args.law_option:
        name, sep, value = text.partition("=")
        if not sep or name.strip() not in law_inputs(law):
            raise ParameterError("--law-option", text,
                                 f"NAME=VALUE with NAME one of the law {law}'s inputs: "
                                 f"{', '.join(law_inputs(law)) or 'none'}")
        try:
            number = float(value)
        except ValueError:
            number = value
        options[name.strip()] = real(f"--law-option {name.strip()}", number, None,
                                     "a finite number (SI)")
    return law, options


def _cmd_tuning(args) -> int:
    from bellowpair.model.errors import ParameterError
    from .models import model_label
    from bellowpair.verify.tuning import admissible_region_plot, check_tuning

    if args.emulator_check is not None:
        return _cmd_sampled_check(args)
    model, phys, gains, config = _tuning_inputs(args)
    args._config = config
    sampled = config is not None or bool(args.law_option) or any(
        getattr(args, name) is not None and getattr(args, name) is not False
        for name in _SAMPLED_OPTIONS)
    rig = label = None
    if sampled:  # every option is checked before anything is computed or written
        rig, label = _sampled_rig(args, config)
        if args.load_g is not None and not args.load_g >= 0:
            raise ParameterError("--load-g", args.load_g, "a mass >= 0 g")
        _tuning_law(args)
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
    sampled_ok = True
    if sampled:
        sampled_ok = _tuning_sampled(args, phys, gains, rig, label)
    if not report.holds:
        print(f"the tuning FAILS: {', '.join(c.name for c in report.failures)}")
        return 1
    print("the tuning satisfies Proposition 2" + (" and Remark 3" if args.epsilon else "")
          + " over the whole envelope" + ("" if not sampled else
                                          "; the sampled loop is " +
                                          ("stable" if sampled_ok else "UNSTABLE")))
    return 0 if sampled_ok else 1


def _tuning_sampled(args, phys, gains, rig, label) -> bool:
    """The sampled-loop part of ``tuning``: the prediction, and ``--choose-k-u`` /
    ``--suggest-gains``; True if the loop it leaves is stable."""
    from bellowpair.firmware_host.emulator.physics import G_M_PER_S2
    from bellowpair.verify.sampled import choose_k_u, sampled_loop, stiffen, suggest_gains

    load_g = 0.0 if args.load_g is None else args.load_g
    law, law_options = _tuning_law(args)
    options = dict(x_star_m=args.x_star, load_n=load_g * 1e-3 * G_M_PER_S2, law=law,
                   law_options=law_options)
    res = sampled_loop(phys, gains, rig, **options)
    _print_sampled(res, label, load_g)
    stable = res.stable
    if args.stiffen:
        sug = stiffen(phys, gains, rig, **options)
        print(f"  stiffened: {sug.summary()}; stable up to twice that k_p")
        g = sug.gains
        print(f"  (set control.gains.k_p = {g.k_p:g} and control.k_U = {sug.choice.k_U:.3g} "
              "in the rig file)")
        stable = sug.choice.result.stable
    elif args.suggest_gains:
        sug = suggest_gains(phys, gains, rig, **options)
        print(f"  {sug.summary()}")
        g = sug.gains
        print(f"  (set [control.gains] k_p = {g.k_p:g}, k_m = {g.k_m:g}, k_i = {g.k_i:g}, "
              f"alpha = {g.alpha:g} and control.k_U = {sug.choice.k_U:.3g} in the rig file)")
        stable = sug.choice.result.stable
    elif args.choose_k_u:
        choice = choose_k_u(phys, gains, rig, **options)
        print(f"  {choice.summary()}")
        print(f"  (set control.k_U = {choice.k_U:.3g} and control.stepper_mapping = "
              f"\"gain\" in the rig file)")
        stable = choice.result.stable
    return stable


def _cmd_sampled_check(args) -> int:
    """``tuning --emulator-check OUT``: the sampled-loop prediction against the emulated rig
    on the validation grid (``make sampled-check``)."""
    from bellowpair.firmware_host.analysis.sampled_check import run_validation
    from bellowpair.firmware_host.config import EMULATED_CONFIG

    base = EMULATED_CONFIG if args.config is None else Path(args.config)
    out = _output_folder(args.emulator_check, "--emulator-check")
    # With noise on, each point is measured on the mean error of 4 noise seeds (a single
    # run's fit of a fast decay is noise-limited, docs/sampled.md).
    summary = run_validation(out, base=base, noise=args.emulator_noise,
                             slips=args.emulator_noise,
                             seeds=4 if args.emulator_noise else 1, progress=print)
    print((out / "validation.md").read_text().rstrip())
    print(f"wrote {out / 'validation.json'}, {out / 'validation.md'} and the logs in "
          f"{out / 'logs'}/ ({summary['wall_s']:.0f} s)")
    return 0 if summary["agree"] == summary["n_points"] else 1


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
    from .progress import Progress

    with Progress("bench", "part") as bar:
        result = run_bench(repo=Path(args.repo), out=out, quick=args.quick,
                           models=args.model, progress=bar)
    print(format_table(result))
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

    t = sub.add_parser("tuning", help="check a tuning against Proposition 2 / Remark 3 and "
                                      "the sampled loop the rig runs",
                       description="Check the stability conditions of Proposition 2 (and "
                                   "Remark 3 for epsilon > 0) over the validity envelope, with "
                                   "a rigorous (interval) enclosure of the mass M(x); print "
                                   "the conditions, the margin and the binding one, and plot "
                                   "the admissible (alpha, k_m) region.  With a rig (--config, "
                                   "or any of the sampled-loop options), also the sampled loop "
                                   "as the rig runs it (rate, one-cycle delays, hold, filter, "
                                   "observer Euler step, stepper mapping, the firmware's "
                                   "spreading), linearised at the equilibrium: its spectral "
                                   "radius and dominant mode (docs/sampled.md); --choose-k-u "
                                   "chooses k_U.  Exit 1 if the tuning fails or the sampled "
                                   "loop is unstable.")
    add_gain_arguments(t)
    t.set_defaults(gains=None)  # a --config's gains unless a preset is given
    add_model_argument(t)
    t.add_argument("--epsilon", type=float, default=0.0,
                   help="Remark 3: bound on c of dF/dt = c xdot, N/m (default 0)")
    t.add_argument("--out", default="build/verify",
                   help="folder of tuning_region.png (default: build/verify)")
    sl = t.add_argument_group("the sampled loop", "the rig the loop runs on: a rig file, "
                                                   "then single overrides")
    sl.add_argument("--config", metavar="RIG.toml", default=None,
                    help="rig configuration: its model, gains, control.sample_rate_hz, "
                         "control.k_U, control.stepper_mapping, filters, syringe and "
                         "firmware.tick_hz")
    sl.add_argument("--rate-hz", type=float, default=None,
                    help="loop rate, Hz (default: the rig's, or 20.84)")
    sl.add_argument("--k-u", type=float, default=None,
                    help="k_U of the gain mapping (dimensionless; default: the rig's, or 6)")
    sl.add_argument("--stepper-mapping", choices=["gain", "min_jerk_2dt"], default=None,
                    help="gain (x_s* = x_s0 + k_U 16 U dt/(15 S)) or min_jerk_2dt (Remark 2)")
    sl.add_argument("--velocity-cutoff-hz", type=float, default=None,
                    help="the filtered differentiator's cut-off, Hz (default: the rig's, or "
                         "2)")
    sl.add_argument("--tick-phase-ms", type=float, default=None,
                    help="the firmware tick's phase after the request, ms (default: every "
                         "phase the loop can be in, the worst reported)")
    sl.add_argument("--load-g", type=float, default=None,
                    help="mass on the pulley, g (a constant force in -x; default 0)")
    sl.add_argument("--x-star", type=float, default=None,
                    help="setpoint, m (default: 0 for the paper's pair, the axis' middle "
                         "otherwise)")
    sl.add_argument("--law", default=None,
                    help="control law of bellowpair.model.controller by name (default: the "
                         "rig's control.law, or shipped)")
    sl.add_argument("--law-option", metavar="NAME=VALUE", action="append", default=[],
                    help="one of the law's extra values, SI (cocontraction: P_c, k_c; floor: "
                         "P_floor, k_c, w); repeatable; default the rig's, or the model's "
                         "defaults")
    sl.add_argument("--choose-k-u", action="store_true",
                    help="choose k_U: the fastest predicted decay that stays stable with "
                         "k_U off by a factor 1.25 either way")
    sl.add_argument("--suggest-gains", action="store_true",
                    help="also suggest gains (the tuning times 0.5, 1 or 2 in each gain, "
                         "within Proposition 2's conditions), each with its k_U")
    sl.add_argument("--stiffen", action="store_true",
                    help="raise k_p as far as the sampled loop allows (Proposition 2 does not "
                         "bound it): the fastest predicted decay whose loop stays stable at "
                         "twice that k_p, each with its k_U (docs/control.md)")
    sl.add_argument("--emulator-check", metavar="OUT", default=None,
                    help="instead: validate the sampled-loop prediction on the emulated rig "
                         "(a grid of 27 points over k_U, rate, gains, load; --config: the "
                         "rig they change, default rig_emulated.toml); write OUT/"
                         "validation.json, validation.md and the logs (make sampled-check)")
    sl.add_argument("--emulator-noise", action="store_true",
                    help="with --emulator-check: sensor noise and slipped ticks on (default "
                         "off), each point measured on the mean error of 4 noise seeds")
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
    from . import pid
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

    pt = sub.add_parser("pid-tune", help="relay-tune the PID baseline -> PID.json",
                        description="Run a relay-feedback experiment (Astrom-Hagglund) through "
                                    "the host loop on the emulator or the rig, estimate the "
                                    "ultimate gain and period, and save the PID baseline's "
                                    "gains from a stated rule with their provenance "
                                    "(docs/pid.md).  Exit 1 if the relay gave no estimate, "
                                    "2 on bad input (nothing moved).")
    pid.add_pid_tune_arguments(pt)
    pt.set_defaults(func=pid.run_pid_tune)

    from . import identify

    xc = sub.add_parser("excite", help="the identification experiment on the rig -> LOG.csv",
                        description="Run a designed excitation (plunger steps at three "
                                    "positions, pressure steps scaled by a pilot, a "
                                    "pseudo-random sequence) through the host loop, with its "
                                    "logging and safety, on the emulator or the rig, for "
                                    "`bellowpair identify`.  Exit 1 if the run faulted (the "
                                    "pumps stopped first), 2 on bad input (nothing moved).")
    identify.add_excite_arguments(xc)
    xc.set_defaults(func=identify.run_excite)

    idf = sub.add_parser("identify", help="fit the model to the rig's logs -> FIT.toml",
                         description="Estimate the effective bulk modulus, dead volume, "
                                     "damping, moving mass, the sensors' offsets and the "
                                     "syringe area from excitation (or calibration) logs with "
                                     "the model's own compiled plant, with intervals (jointly "
                                     "95 % for the model's parameters); "
                                     "write a model file for --model, a figure, and what the "
                                     "tuning tool says of the fitted rig.  --rig in-process "
                                     "--mismatch runs the excitation on an emulated truth.  "
                                     "Exit 2 on bad input or a refused log.")
    identify.add_identify_arguments(idf)
    idf.set_defaults(func=identify.run_identify)

    from . import identify_demo

    idd = sub.add_parser("identify-demo", help="identification on emulated truths and the "
                                               "closed loop it gives (make identify-demo)",
                         description="Draw N emulated truths (the rig's model with Gamma0, V0, "
                                     "R and m -- each actuator's own Gamma0 and V0 where its "
                                     "model file names them -- times seeded factors), run "
                                     "the excitation on "
                                     "each, fit the model to its log, write the model file and "
                                     "compare the estimates with the truth; then run the "
                                     "rig-demo schedule with 50 g on the true plant, in "
                                     "simulated time, with the identified model (tuned for "
                                     "it by the tuning tool: gains, k_U and pre-fill) and with "
                                     "the nominal one.  Write summary.json, summary.md and "
                                     "estimates.png.  Exit 0 if every goal held (Gamma0, V0 "
                                     "and m within 10 %, R within 20 %, each true value inside "
                                     "its interval (jointly 95 %), the identified model settled within "
                                     "0.05 mm), 1 if one failed (printed), 2 on bad input.")
    identify_demo.add_identify_demo_arguments(idd)
    idd.set_defaults(func=identify_demo.run_identify_demo)

    from . import sweep

    sw = sub.add_parser("sweep", help="a robustness or tuning study over many points, on "
                                      "Dask -> DIR/points/*.parquet",
                        description="Run every point of a sweep spec (grid or Latin "
                                    "hypercube over gains, parameter factors, setpoints, "
                                    "force laws): the compiled closed loop and the tuning "
                                    "tool's verdict, in chunks on Dask (embedded, or "
                                    "--scheduler for a distributed cluster), into a Parquet "
                                    "dataset; the same spec into the same folder resumes.  "
                                    "Exit 2 on a bad spec (naming the key), 130 on Ctrl-C "
                                    "(finished chunks kept).")
    sweep.add_sweep_arguments(sw)
    sw.set_defaults(func=sweep.run_sweep_cli)

    sr = sub.add_parser("sweep-report", help="figures and a summary of a sweep's results",
                        description="A settling map over two axes, the verified region "
                                    "drawn over the simulated one, the distributions of the "
                                    "errors, and summary.md, from a sweep's folder.")
    sweep.add_report_arguments(sr)
    sr.set_defaults(func=sweep.run_report_cli)

    ex = sub.add_parser("experiments", help="Section IV-B on the emulator (make experiments)",
                        description="Fig. 5b (loads, energy shaping vs open loop), Fig. 5a "
                                    "(five repetitions), Fig. 6 (setpoints on both sides), and "
                                    "a summary next to the paper's numbers, computed from the "
                                    "run logs; faster than real time.")
    analysis.add_experiments_arguments(ex)
    ex.set_defaults(func=analysis.run_experiments_cli)

    from . import watch

    wa = sub.add_parser("watch", help="a run's live page in the browser (Fig. 4's panels)",
                        description="Serve a local web page that shows a run log as it is "
                                    "written: x with x* and the band, the force estimate, "
                                    "every pressure, step targets against counts, the loop's "
                                    "period and overruns, the phase and the end reason; "
                                    "updated 5 times a second.  A finished log is shown "
                                    "whole, or replayed (--replay-speed).  Read-only; binds "
                                    "to loopback.")
    watch.add_watch_arguments(wa)
    wa.set_defaults(func=watch.run_watch)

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
