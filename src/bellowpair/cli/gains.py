"""The gain options shared by ``generate``, ``simulate``, ``tuning`` and ``verify``: a preset,
then a TOML file's ``[gains]`` table, then single-gain overrides."""

from __future__ import annotations

import argparse

from bellowpair.model.params import GAIN_NAMES, GAIN_PRESETS, GAIN_UNITS, Gains
from bellowpair.verify.tuning import gains_from_file

__all__ = ["add_gain_arguments", "gains_from_args"]


def add_gain_arguments(parser: argparse.ArgumentParser, default: str = "simulation"):
    """Add ``--gains``, ``--gains-file``, ``--k-p``, ``--k-m``, ``--k-i``, ``--alpha``.

    Precedence: the preset (``--gains``, default ``default``), then the ``[gains]`` table of
    ``--gains-file`` (any subset of the four gains), then the single-gain options.  Read them
    back with :func:`gains_from_args`.
    """
    group = parser.add_argument_group(
        "gains", "tuning: a preset, then a TOML file's [gains] table, then single overrides")
    group.add_argument("--gains", default=default, choices=sorted(GAIN_PRESETS),
                       metavar="PRESET",
                       help=f"gains preset: {' or '.join(sorted(GAIN_PRESETS))} "
                            f"(default: {default})")
    group.add_argument("--gains-file", metavar="PATH",
                       help="TOML file with a [gains] table of k_p, k_m, k_i, alpha "
                            "(overrides the preset)")
    for name in GAIN_NAMES:
        group.add_argument(f"--{name.replace('_', '-')}", dest=name, type=float, default=None,
                           metavar="VALUE", help=f"{name}, {GAIN_UNITS[name]} (overrides)")
    return group


def gains_from_args(args: argparse.Namespace) -> Gains:
    """The :class:`Gains` that :func:`add_gain_arguments`' options describe.

    Raises
    ------
    ParameterError
        Unknown preset, a bad ``--gains-file`` (see :func:`gains_from_file`), or a gain that
        :class:`Gains` refuses (not > 0, not finite).
    """
    preset = getattr(args, "gains", None) or "simulation"
    gains = Gains.preset(preset)
    changes = {}
    if getattr(args, "gains_file", None):
        changes.update(gains_from_file(args.gains_file))
    for name in GAIN_NAMES:
        value = getattr(args, name, None)
        if value is not None:
            changes[name] = float(value)
    return gains.replace(**changes) if changes else gains
