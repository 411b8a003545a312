"""The rig's command-line jobs: ``bellowpair rig``, ``bellowpair emulate`` and
``bellowpair rig-demo`` (argument set-up and the runs; :mod:`bellowpair.cli` wires them).

Exit codes: 0 completed, 1 the loop faulted (the pumps were stopped first, confirmed), 2 bad
input (nothing moved), 3 a pump did not confirm its stop (its driver may still be enabled: the
message names it; this wins over every other status), 130 interrupted by Ctrl-C or SIGTERM
(the pumps were stopped, confirmed).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import logging
import sys
import threading
import time
from pathlib import Path

from bellowpair.firmware_host.config import EMULATED_CONFIG, EXAMPLE_CONFIG
from bellowpair.firmware_host.shutdown import sigterm_raises
from bellowpair.model.validate import real
from bellowpair.firmware_host.errors import EXIT_STOP_UNCONFIRMED, StopUnconfirmed
from .laws import add_law_arguments, law_overrides
from .watch import check_watch_options

__all__ = ["add_config_arguments", "config_from_args", "add_rig_choice_arguments",
           "rig_from_args", "add_rig_arguments", "run_rig",
           "add_emulate_arguments", "run_emulate", "add_rig_demo_arguments", "run_rig_demo",
           "EMULATED_CONFIG", "EXAMPLE_CONFIG"]

log = logging.getLogger("bellowpair.rig")


def _overrides(items) -> dict:
    from bellowpair.firmware_host.config import parse_override

    return dict(parse_override(text) for text in items or ())


def config_from_args(args):
    """The rig configuration of :func:`add_config_arguments`' options: ``--config``, its
    ``--set`` overrides (and ``--schedule``), and ``--model FILE`` instead of the file's
    ``[model] file``."""
    from bellowpair.firmware_host.config import load_config

    overrides = _overrides(args.set)
    if getattr(args, "schedule", None) is not None:
        overrides["setpoint.schedule"] = args.schedule
    overrides.update(law_overrides(args))  # --law, --k-c, ... where the command has them
    return load_config(args.config, overrides, model=getattr(args, "model", None))


def add_config_arguments(p: argparse.ArgumentParser, default=None) -> None:
    """``--config RIG.toml``, ``--set SECTION.KEY=VALUE`` (repeatable) and ``--model
    FILE``."""
    p.add_argument("--config", default=default, required=default is None,
                   help="the rig's TOML file" + (f" (default: {default})" if default else ""))
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE",
                   help="override a key of the file, e.g. control.sample_rate_hz=50 or "
                        "pumps.LHS.port=/dev/ttyACM1 (repeatable)")
    p.add_argument("--model", metavar="FILE", default=None,
                   help="the rig's model file (TOML, docs/model-file.md), instead of the "
                        "config's [model] file (default: that, else the paper's pair); its "
                        "actuators' names are the pumps' keys")


def _print_statistics(path) -> None:
    from bellowpair.firmware_host.analysis.segments import error_statistics, format_statistics
    from bellowpair.firmware_host.runlog import read_log

    try:
        data = read_log(path)
        print(format_statistics(error_statistics(data)))
    except ValueError as exc:  # e.g. no control rows: the run stopped before control
        print(f"(no error statistics: {exc})")


def _positive(option: str, value, *, optional: bool = False) -> None:
    """A duration option: a finite real > 0 s (``None`` allowed when ``optional``)."""
    if value is None and optional:
        return
    real(option, value, lambda v: v > 0, "> 0 s")


def _default_log() -> Path:
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return Path("build/rig") / f"run-{stamp}.csv"


# ---------------------------------------------------------------------------- rig

def add_rig_choice_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """``--rig {in-process,pty,hardware}``, ``--load-g`` and ``--seed``: where a command that
    runs ``what`` on a rig (a sweep, a relay experiment) runs it; read back with
    :func:`rig_from_args`."""
    p.add_argument("--rig", choices=("in-process", "pty", "hardware"), default="in-process",
                   help=f"where to run {what}: the emulator in process, faster than real "
                        "time (default); the emulator over pseudo-terminals in real time; or "
                        "the rig of --config (its ports and position source)")
    p.add_argument("--load-g", type=float, default=0.0,
                   help=f"mass on the pulley during {what}, g: hung by the emulator when "
                        "control starts, recorded for the hardware (default %(default)g)")
    p.add_argument("--seed", type=int, default=0,
                   help="the emulator's noise seed (default %(default)d)")


def rig_from_args(args) -> tuple:
    """``(factory, load)`` of :func:`add_rig_choice_arguments`' options: the hardware's
    :class:`~bellowpair.firmware_host.rig.Rig` with the stated load (a description for the
    provenance), or an :class:`~bellowpair.firmware_host.emulator.rigs.EmulatedRig` that hangs
    the load itself (``load`` None: it describes itself)."""
    if args.rig == "hardware":
        from bellowpair.firmware_host.rig import Rig

        return Rig, (f"{args.load_g:g} g on the pulley (stated on the command line)"
                     if args.load_g else "no load (stated on the command line)")
    from bellowpair.firmware_host.emulator.rigs import EmulatedRig

    return EmulatedRig(load_g=args.load_g, seed=args.seed, realtime=args.rig == "pty"), None


def add_rig_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p)
    add_law_arguments(p, config=True)
    p.add_argument("--schedule", help="setpoint: metres, or seconds:metres breakpoints "
                                      "'0:0.001,30:-0.001' (overrides [setpoint])")
    p.add_argument("--duration-s", type=float,
                   help="control time, s (default: the schedule's last breakpoint + 10 s)")
    p.add_argument("--log", type=Path, help="run log CSV (default: build/rig/run-<UTC>.csv)")
    from .watch import add_watch_option

    add_watch_option(p)
    p.add_argument("--overwrite", action="store_true", help="replace an existing log")
    p.add_argument("--port", action="append", metavar="DEVICE",
                   help="candidate serial port for pumps with port = auto (repeatable; "
                        "default: every serial port of this machine)")
    p.add_argument("--controller", choices=("energy_shaping", "open_loop", "pid"),
                   default="energy_shaping",
                   help="energy_shaping (the generated law, --law), open_loop (a calibrated "
                        "lookup table, --table) or pid (the PID baseline, --pid)")
    p.add_argument("--table", type=Path, help="open-loop table JSON (bellowpair calibrate)")
    p.add_argument("--pid", type=Path, metavar="PID.json",
                   help="the PID baseline's tuning (bellowpair pid-tune)")
    p.add_argument("--calibration-timeout-s", type=float, default=None,
                   help="bound on the pumps' calibration, s (default: from the config's "
                        "[firmware]: the longest travel at the calibration speed, the stable "
                        "time and a margin; ~87 s for maxSteps 2526 at 41.7 steps/s)")


def _controller(args, config):
    if args.table is not None and args.controller != "open_loop":
        raise ValueError("--table is for --controller open_loop")
    if args.pid is not None and args.controller != "pid":
        raise ValueError("--pid is for --controller pid")
    if args.controller != "energy_shaping" and getattr(args, "law", None) is not None:
        raise ValueError(f"--law is for --controller energy_shaping, not "
                         f"{args.controller}")
    if args.controller == "open_loop":
        if args.table is None:
            raise ValueError("--controller open_loop needs --table FILE (from bellowpair "
                             "calibrate)")
        from bellowpair.firmware_host.openloop import OpenLoopController, OpenLoopTable

        return OpenLoopController(OpenLoopTable.load(args.table),
                                  syringe_area_m2=config.syringe_area_m2)
    if args.controller == "pid":
        if args.pid is None:
            raise ValueError("--controller pid needs --pid FILE (from bellowpair pid-tune)")
        from bellowpair.firmware_host.pid import PIDController

        return PIDController.load(args.pid, config)
    return None  # the loop's default: the energy-shaping controller of control.law


def run_rig(args) -> int:
    """``bellowpair rig``: discover and calibrate the pumps, run the host loop, log."""
    from bellowpair.firmware_host.config import TuningRefused
    from bellowpair.firmware_host.loop import HostLoop
    from bellowpair.firmware_host.rig import Rig
    from bellowpair.model.errors import ParameterError

    prog = "bellowpair rig"
    log_path = args.log or _default_log()
    try:
        config = config_from_args(args)
        controller = _controller(args, config)
        # Everything that can be refused is refused here, before the boards are reset and
        # calibrated (which moves the plungers).
        _positive("--duration-s", args.duration_s, optional=True)
        _positive("--calibration-timeout-s", args.calibration_timeout_s, optional=True)
        check_watch_options(args)
        if log_path.exists() and not args.overwrite:
            raise ParameterError("--log", str(log_path), "a file that does not exist yet "
                                 "(or --overwrite)")
        if config.setpoint is None:
            raise ParameterError("setpoint", None, "a --schedule or a [setpoint] section")
        if controller is not None:
            HostLoop.check_controller(config, controller, config.setpoint.schedule)
        rig = Rig(config, ports=args.port, calibration_timeout_s=args.calibration_timeout_s,
                  progress=_progress(prog))  # opens nothing yet
    except (ParameterError, ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        with sigterm_raises(), _watcher(args, log_path, prog), rig:
            try:
                loop = rig.loop(log_path, overwrite=args.overwrite, controller=controller,
                                duration_s=args.duration_s)
            except (ParameterError, ValueError, FileExistsError) as exc:
                print(f"{prog}: refusing to start: {exc}", file=sys.stderr)
                loop = None
            if loop is not None:
                where = ", ".join(f"{p.key} on {p.port}" for p in rig.pumps.values())
                print(f"{prog}: pumps calibrated ({where}); logging to {log_path}", flush=True)
                result = loop.run()
        if loop is None:  # refused after the handshake: the pumps were stopped on exit
            return _unconfirmed(prog, rig.unconfirmed) if rig.unconfirmed else 2
    except StopUnconfirmed as exc:  # the loudest outcome: a pump may still be running
        return _unconfirmed(prog, [exc], exc.__cause__ or exc.__context__)
    except TuningRefused as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return _unconfirmed(prog, rig.unconfirmed) if rig.unconfirmed else 2
    except KeyboardInterrupt:  # during discovery or calibration: Rig stopped the pumps
        if rig.unconfirmed:
            print(f"{prog}: interrupted", file=sys.stderr)
            return _unconfirmed(prog, rig.unconfirmed)
        print(f"{prog}: interrupted before control; pumps stopped (confirmed)",
              file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 -- the pumps are stopped (Rig.__exit__): explain
        print(f"{prog}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return _unconfirmed(prog, rig.unconfirmed) if rig.unconfirmed else 1
    print(f"{prog}: {result.status}: {result.message} ({result.cycles} cycles, "
          f"{result.overruns} overruns, {result.slipped} slipped replies); log {log_path}")
    if result.control_cycles:
        _print_statistics(log_path)
    if rig.unconfirmed:
        return _unconfirmed(prog, rig.unconfirmed)
    return result.exit_code


def _progress(prog: str):
    """A progress line on stderr (calibration can take minutes)."""
    def say(line: str) -> None:
        print(f"{prog}: {line}", file=sys.stderr, flush=True)
    return say


def _unconfirmed(prog: str, errors, cause=None) -> int:
    """Say loudly which pumps did not confirm their stop; the exit status for it."""
    if cause is not None:
        print(f"{prog}: {type(cause).__name__}: {cause}", file=sys.stderr)
    for exc in errors:
        print(f"{prog}: {exc}", file=sys.stderr)
    return EXIT_STOP_UNCONFIRMED


# ---------------------------------------------------------------------------- emulate

def _factors(text):
    """``"Gamma0=1.2,R=1.5"`` -> ``{"Gamma0": 1.2, "R": 1.5}`` (None -> None: the default)."""
    from bellowpair.model.errors import ParameterError

    if text is None:
        return None
    factors = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise ParameterError("--mismatch", text, "NAME=FACTOR pairs, "
                                 "e.g. 'Gamma0=1.2,V0=0.9,R=1.5'")
        try:
            number = float(value)
        except ValueError:
            number = value.strip()  # not a number: real() refuses it, the type in front
        factors[name] = real(f"--mismatch.{name}", number, lambda f: f > 0, "> 0")
    return factors


def add_emulate_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, default=str(EMULATED_CONFIG))
    p.add_argument("--load-g", type=float, default=0.0,
                   help="mass hung on the pulley, g (a constant force in -x; default 0)")
    p.add_argument("--load-delay-s", type=float, default=5.0,
                   help="hang it this long after every pump finished calibrating, s")
    p.add_argument("--spring-n-per-m", type=float, default=0.0,
                   help="a spring on the payload, F = k x (Section IV-A's F2: 10 N/m)")
    p.add_argument("--no-mismatch", action="store_true",
                   help="the plant is the controller's model exactly (default: mismatched)")
    p.add_argument("--mismatch", metavar="NAME=FACTOR,...",
                   help="plant parameter = model parameter * factor, e.g. "
                        "'Gamma0=1.2,V0=0.9,R=1.5' (the default)")
    p.add_argument("--noise-mbar", type=float, default=0.5,
                   help="pressure sensor noise (std), mbar (default 0.5)")
    p.add_argument("--position-noise-mm", type=float, default=0.01,
                   help="position noise (std), mm (default 0.01)")
    p.add_argument("--variant", choices=("newer", "earlier"), default="newer",
                   help="which legacy firmware to emulate (default newer)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--position-address", default="127.0.0.1",
                   help="where to send the position stream (default 127.0.0.1)")
    p.add_argument("--duration-s", type=float,
                   help="stop after this long, s (default: until Ctrl-C / SIGTERM)")


def run_emulate(args) -> int:
    """``bellowpair emulate``: one pump per actuator of the model on pseudo-terminals (each
    answering its actuator's name), the physics, and the position stream, until Ctrl-C /
    SIGTERM (or ``--duration-s``)."""
    from bellowpair.model.errors import ParameterError

    from bellowpair.firmware_host.emulator.plant import make_rig_emulator
    from bellowpair.firmware_host.emulator.physics import Load
    from bellowpair.firmware_host.udp_position import UdpPositionPublisher

    prog = "bellowpair emulate"
    try:
        config = config_from_args(args)
        for name, value in (("--load-g", args.load_g), ("--load-delay-s", args.load_delay_s),
                            ("--noise-mbar", args.noise_mbar),
                            ("--position-noise-mm", args.position_noise_mm)):
            if not (0 <= value < float("inf")):
                raise ParameterError(name, value, "a finite number >= 0")
        if not (abs(args.spring_n_per_m) < float("inf")):
            raise ParameterError("--spring-n-per-m", args.spring_n_per_m, "a finite rate")
        _positive("--duration-s", args.duration_s, optional=True)
    except (ParameterError, ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        factors = _factors(args.mismatch)
        emu = make_rig_emulator(config, mismatch=not args.no_mismatch, factors=factors,
                                noise_std_mbar=args.noise_mbar,
                                position_noise_m=args.position_noise_mm * 1e-3,
                                seed=args.seed, variant=args.variant)
    except (ParameterError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if args.spring_n_per_m:
        emu.set_load(Load.spring(args.spring_n_per_m))
    def position():
        # A stopped physics (stroke end, over-pressure) publishes nothing: the host sees a
        # stale source and stops, rather than controlling a frozen payload.
        if emu.fault is not None:
            raise ValueError(emu.fault)
        return emu.position_m()

    publisher = UdpPositionPublisher(position, args.position_address,
                                     config.position.emulator_port)
    hung = threading.Event()

    def hang_when_active():
        while not all(p.state == "active" for p in emu.pumps.values()):
            if hung.wait(0.05):
                return
        if not hung.wait(args.load_delay_s) and args.load_g > 0:
            mass = Load.hanging_mass(args.load_g * 1e-3)
            spring = Load.spring(args.spring_n_per_m)
            emu.set_load(Load(mass.F_0 + spring.F_0, mass.F_x + spring.F_x))
            print(f"{prog}: hung {args.load_g:g} g on the pulley", flush=True)

    with sigterm_raises():
        try:
            emu.start()
            publisher.start()
            threading.Thread(target=hang_when_active, daemon=True).start()
            for j, pump in emu.pumps.items():
                print(f"{prog}: pump {pump.key} (actuator {j}) on {pump.port}", flush=True)
            print(f"{prog}: position stream to udp://{args.position_address}:"
                  f"{config.position.emulator_port} at 120 Hz; Ctrl-C to stop", flush=True)
            end = None if args.duration_s is None else time.monotonic() + args.duration_s
            while end is None or time.monotonic() < end:
                time.sleep(0.1 if end is None else max(0.0, min(0.1, end - time.monotonic())))
        except KeyboardInterrupt:
            pass
        finally:
            hung.set()
            publisher.close()
            snapshot = emu.snapshot()
            emu.stop()
    pressures = ", ".join(f"P{j} = {snapshot[f'P{j}']:.0f} Pa" for j in config.sides)
    print(f"{prog}: stopped; final state x = {snapshot['x'] * 1e3:.4f} mm, {pressures}"
          + (f"; {snapshot['fault']}" if snapshot["fault"] else ""))
    return 1 if snapshot["fault"] else 0


# ---------------------------------------------------------------------------- rig-demo

def add_rig_demo_arguments(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, default=str(EMULATED_CONFIG))
    add_law_arguments(p, config=True)
    p.add_argument("--out", type=Path, default=Path("build/rig"),
                   help="folder of demo.csv and demo.png (default build/rig)")
    p.add_argument("--load-g", type=float, default=50.0,
                   help="mass hung on the pulley when control starts, g (default 50)")
    p.add_argument("--duration-s", type=float, default=57.0,
                   help="control time, s (default 57: with the pre-fill and hold, under "
                        "60 s of loop)")
    p.add_argument("--no-mismatch", action="store_true",
                   help="the plant is the controller's model exactly")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    from .watch import add_watch_option

    add_watch_option(p)


def _watcher(args, log_path, prog):
    """The live page's child process for ``--watch`` (a context that does nothing
    without it)."""
    import contextlib

    from .watch import Watcher

    if not args.watch:
        return contextlib.nullcontext()
    return Watcher(log_path, port=args.watch_port, linger_s=args.watch_linger_s, prog=prog)


def run_rig_demo(args) -> int:
    """``bellowpair rig-demo`` (``make rig-demo``): the emulator on real pseudo-terminals and
    the host loop against it, in real time, in one process."""
    from bellowpair.model.errors import ParameterError

    from bellowpair.firmware_host.clock import MonotonicClock
    from bellowpair.firmware_host.emulator.plant import LoadSwitch, make_rig_emulator
    from bellowpair.firmware_host.position import CallablePosition
    from bellowpair.firmware_host.analysis.fig4 import plot_fig4
    from bellowpair.firmware_host.analysis.segments import error_statistics, format_statistics
    from bellowpair.firmware_host.runlog import read_log
    from bellowpair.firmware_host.rig import Rig

    prog = "bellowpair rig-demo"
    try:
        config = config_from_args(args)
        if not (0 <= args.load_g < float("inf")):
            raise ParameterError("--load-g", args.load_g, "a finite mass >= 0 g")
        _positive("--duration-s", args.duration_s)
        check_watch_options(args)
    except (ParameterError, ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path, png_path = out / "demo.csv", out / "demo.png"
    if args.watch:  # the page follows this run's log, not the last one's
        csv_path.unlink(missing_ok=True)
    emu = make_rig_emulator(config, mismatch=not args.no_mismatch, seed=args.seed)
    clock = MonotonicClock()
    t0 = time.monotonic()
    with sigterm_raises(), _watcher(args, csv_path, prog):
        try:
            emu.start()
            print(f"{prog}: emulator pumps on {', '.join(emu.ports.values())}; "
                  f"{args.load_g:g} g load, mismatch {'off' if args.no_mismatch else 'on'}; "
                  f"schedule {config.setpoint.schedule}", flush=True)
            with Rig(config, clock=clock, position=CallablePosition(emu.position_m, clock.now),
                     ports=list(emu.ports.values()), progress=_progress(prog)) as rig:
                result = rig.run(csv_path, overwrite=True, duration_s=args.duration_s,
                                 on_phase=LoadSwitch(emu, args.load_g * 1e-3),
                                 metadata={"emulator": {"load_g": args.load_g,
                                                        "mismatch": not args.no_mismatch,
                                                        "seed": args.seed}})
        except StopUnconfirmed as exc:
            return _unconfirmed(prog, [exc], exc.__cause__ or exc.__context__)
        except KeyboardInterrupt:
            print(f"{prog}: interrupted; pumps stopped (confirmed)", file=sys.stderr)
            return 130
        except Exception as exc:  # noqa: BLE001 -- discovery/calibration: Rig stopped the pumps
            print(f"{prog}: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        finally:
            emu.stop()
    print(f"{prog}: {result.status}: {result.message} ({result.cycles} cycles, "
          f"{result.overruns} overruns, {result.slipped} slipped replies, "
          f"{time.monotonic() - t0:.1f} s)")
    if result.control_cycles:
        data = read_log(csv_path)
        stats = error_statistics(data)
        print(format_statistics(stats))
        plot_fig4(data.control_only(), png_path, stats=stats,
                  title=f"Emulated rig, {args.load_g:g} g, {config.control.law} law, k_U = "
                        f"{config.control.k_U:g}")
        print(f"wrote {csv_path} and {png_path}")
    return result.exit_code
