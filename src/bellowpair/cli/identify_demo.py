"""``bellowpair identify-demo`` (``make identify-demo``): identification on emulated truths,
the fit against each truth and the closed loop with the identified model against the
nominal one (argument set-up and the run; :mod:`bellowpair.cli` wires them).  The work is
in :mod:`bellowpair.identify.demo`.

Exit codes: 0 every goal held; 1 the demo ran but a goal failed (each failure on stderr);
2 bad input (one line naming the option, the value and what is allowed; nothing ran).
"""

from __future__ import annotations

import sys
from pathlib import Path

from bellowpair.firmware_host.config import EMULATED_CONFIG
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer

__all__ = ["add_identify_demo_arguments", "run_identify_demo"]


def add_identify_demo_arguments(parser):
    """``--out DIR``, ``--truths N``, ``--first-seed S``, ``--workers W``, ``--config
    RIG.toml``; returns the parser."""
    parser.add_argument("--out", metavar="DIR", default="build/identify",
                        help="output folder: summary.json, summary.md, estimates.png and "
                             "one truthSEED/ folder of logs and model file per truth "
                             "(default: build/identify)")
    parser.add_argument("--truths", metavar="N", type=int, default=5,
                        help="emulated truths, >= 1 (default %(default)d)")
    parser.add_argument("--first-seed", metavar="S", type=int, default=1,
                        help="the first truth's seed, >= 0: truth i has seed S + i, which "
                             "draws its factors and seeds its emulator (default %(default)d)")
    parser.add_argument("--workers", metavar="W", type=int, default=None,
                        help="parallel processes, >= 1 (default: 2, or 1 on a one-core "
                             "machine)")
    parser.add_argument("--config", metavar="RIG.toml", default=str(EMULATED_CONFIG),
                        help="the emulated rig: its model (times each truth's factors), "
                             "gains, k_U and [setpoint] schedule (default: "
                             f"{EMULATED_CONFIG})")
    return parser


def _check(args) -> None:
    """Refuse bad options before anything runs (ParameterError naming the option)."""
    integer("--truths", args.truths, lambda v: v >= 1, "an integer >= 1")
    integer("--first-seed", args.first_seed, lambda v: v >= 0, "an integer >= 0 (a seed)")
    if args.workers is not None:
        integer("--workers", args.workers, lambda v: v >= 1, "an integer >= 1")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ParameterError("--out", str(out), "a folder (or a path that does not exist "
                             "yet)")
    if not Path(args.config).is_file():
        raise ParameterError("--config", str(args.config), "an existing rig configuration "
                             "(TOML)")
    from bellowpair.firmware_host.config import load_config

    config = load_config(args.config)
    if config.setpoint is None:
        raise ParameterError("--config", str(args.config), "a rig configuration with a "
                             "[setpoint] schedule (the closed loop's)")


def run_identify_demo(args) -> int:
    """Run ``bellowpair identify-demo``."""
    from bellowpair.identify.demo import run_demo

    prog = "bellowpair identify-demo"
    try:
        _check(args)
    except (ParameterError, ValueError) as exc:
        print(f"{prog}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    out = Path(args.out)
    print(f"{prog}: {args.truths} truth(s), seeds {args.first_seed}.."
          f"{args.first_seed + args.truths - 1}, into {out}", flush=True)
    try:
        summary = run_demo(out, truths=args.truths, first_seed=args.first_seed,
                           workers=args.workers, config_path=args.config,
                           progress=lambda line: print(line, flush=True))
    except ParameterError as exc:
        print(f"{prog}: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    o = summary["goals"]["overall"]
    print(f"goals held on {o['truths_held']} of {o['truths']} truth(s); the nominal model "
          f"did not settle on {o['nominal_failed']} and settled slower than the identified "
          f"one on {o['nominal_slower']}")
    print(f"wrote {out / 'summary.json'}, {out / 'summary.md'} and "
          f"{out / 'estimates.png'} ({summary['wall_s']:.0f} s)")
    if not o["held"]:
        for line in o["failed"]:
            print(f"{prog}: goal failed: {line}", file=sys.stderr)
        return 1
    return 0
