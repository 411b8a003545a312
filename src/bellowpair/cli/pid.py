"""``bellowpair pid-tune``: the PID baseline's relay-feedback tuning (argument set-up and the
run; :mod:`bellowpair.cli` wires it with ``sub.add_parser("pid-tune", ...)``,
:func:`add_pid_tune_arguments` and ``set_defaults(func=run_pid_tune)``).  The work is in
:mod:`bellowpair.firmware_host.pid_tuning`.

Exit codes: 0 the tuning was written; 1 the relay run did not complete or gave no estimate
(the pumps were stopped first); 2 bad input (nothing moved).
"""

from __future__ import annotations

import sys

from bellowpair.firmware_host.config import EMULATED_CONFIG
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

from .rig import (add_config_arguments, add_rig_choice_arguments, config_from_args,
                  rig_from_args)

__all__ = ["add_pid_tune_arguments", "run_pid_tune"]

_M_TO_MM = 1e3


def add_pid_tune_arguments(parser):
    """Add the options of ``bellowpair pid-tune`` to an ``argparse`` parser; return it.

    ``--out PID.json``, ``--log CSV``, ``--rig {in-process,pty,hardware}``, ``--load-g``,
    ``--seed``, ``--rule``, ``--amplitude-mm``, ``--hysteresis-mm``, ``--centre-mm``,
    ``--centre-s``, ``--relay-s``, ``--overwrite``, ``--config``, ``--set``, ``--model``.
    The subcommand runs :func:`run_pid_tune`.
    """
    from bellowpair.firmware_host.pid_tuning import DEFAULT_RULE, RULES

    parser.add_argument("--out", metavar="PID.json", default="build/pid.json",
                        help="the tuning file (default: build/pid.json)")
    parser.add_argument("--log", metavar="CSV", default=None,
                        help="the relay experiment's run log (default: PID_relay.csv beside "
                             "the tuning)")
    add_rig_choice_arguments(parser, "the relay experiment")
    parser.add_argument("--rule", choices=tuple(RULES), default=DEFAULT_RULE,
                        help="the tuning rule from K_u and T_u (default %(default)s; "
                             "docs/pid.md says why)")
    parser.add_argument("--amplitude-mm", type=float, default=0.2,
                        help="the relay's half-amplitude h, mm of command (nominal payload "
                             "displacement; default %(default)g)")
    parser.add_argument("--hysteresis-mm", type=float, default=0.03,
                        help="the relay's hysteresis, mm: above the position noise "
                             "(default %(default)g)")
    parser.add_argument("--centre-mm", type=float, default=None,
                        help="the relay's centre, mm (default: where the payload starts)")
    parser.add_argument("--centre-s", type=float, default=5.0,
                        help="the centring phase (integral-only) before the relay, s "
                             "(default %(default)g)")
    parser.add_argument("--relay-s", type=float, default=10.0,
                        help="the relay phase, s (default %(default)g)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing tuning and log")
    add_config_arguments(parser, default=str(EMULATED_CONFIG))
    return parser


def run_pid_tune(args) -> int:
    """Run ``bellowpair pid-tune``: the relay experiment, K_u and T_u, the rule's gains.

    Returns
    -------
    int
        0 on success; 1 if the relay run did not complete or gave no estimate; 2 on bad
        input (the message, naming the option or file, on stderr).
    """
    # The emulator loads the extension: imported when the command runs.
    from bellowpair.firmware_host.errors import PumpError
    from bellowpair.firmware_host.pid_tuning import RelayController, RelayFailed, tune
    from bellowpair.firmware_host.position import PositionError

    prog = "bellowpair pid-tune"
    try:
        real("--load-g", args.load_g, lambda v: v >= 0, ">= 0 g")
        for option, value in (("--centre-s", args.centre_s), ("--relay-s", args.relay_s)):
            real(option, value, lambda v: v > 0, "> 0 s")
        config = config_from_args(args)
        relay_options = dict(amplitude_m=args.amplitude_mm / _M_TO_MM,
                             hysteresis_m=args.hysteresis_mm / _M_TO_MM,
                             centre_m=None if args.centre_mm is None
                             else args.centre_mm / _M_TO_MM,
                             centre_s=args.centre_s, relay_s=args.relay_s)
        RelayController(config, **relay_options)  # refuse bad options before anything moves
        rig, load = rig_from_args(args)
    except (ParameterError, ValueError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    try:
        result = tune(config, rig, args.out, log_path=args.log, rule=args.rule, load=load,
                      overwrite=args.overwrite, **relay_options)
    except RelayFailed as exc:  # the run did not complete, or no estimate from its log
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    except (ParameterError, FileExistsError) as exc:  # refused before anything moved
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except (PumpError, PositionError) as exc:  # the pumps are stopped (Rig's exit) first
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1
    m, g = result.measurement, result.tuning.gains
    print(f"relay: K_u = {m.K_u_m_per_m:.4g} m/m, T_u = {m.T_u_s:.4g} s "
          f"({len(m.periods_s)} periods, {m.irregular_periods} irregular, duty "
          f"{m.duty:.2f}, peak amplitude {m.peak_amplitude_m * _M_TO_MM:.4f} mm); log "
          f"{result.log_path}")
    print(f"{args.rule}: k_p = {g.k_p_m_per_m:.4g} m/m, k_i = {g.k_i_per_s:.4g} 1/s, "
          f"k_d = {g.k_d_s:.4g} s")
    print(f"wrote {result.path}")
    return 0
