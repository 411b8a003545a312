"""The control-law options shared by ``simulate`` and the rig commands: ``--law`` and the
co-contraction laws' inputs (``--common-mode-pa``, ``--pressure-floor-pa``,
``--floor-width-pa``, ``--k-c``)."""

from __future__ import annotations

import argparse

from bellowpair.model.controller import LAW_INPUT_DEFAULTS, LAW_INPUTS, LAWS

__all__ = ["add_law_arguments", "law_inputs_from_args", "law_overrides"]

#: Each law input's option and the rig config key it sets.
_OPTIONS = {"P_c": ("common_mode_pa", "control.common_mode_pa",
                    "cocontraction: the mean pressure's setpoint, Pa"),
            "P_floor": ("pressure_floor_pa", "control.pressure_floor_pa",
                        "floor: the floor of the pressures' smooth minimum, Pa"),
            "w": ("floor_width_pa", "control.floor_width_pa",
                  "floor: the smooth minimum's width, Pa"),
            "k_c": ("k_c", "control.k_c",
                    "co-contraction laws: decay rate of the null-space coordinates, 1/s")}


def add_law_arguments(parser: argparse.ArgumentParser, *, config: bool = False):
    """Add ``--law`` and the law inputs' options.  ``config``: the defaults are the rig
    config's (an option given overrides its ``[control]`` key); else the defaults are
    :data:`~bellowpair.model.controller.LAW_INPUT_DEFAULTS` and ``--law`` defaults to
    ``shipped``."""
    group = parser.add_argument_group(
        "control law", "the law and the co-contraction laws' null-space target"
        + (" (default: the config's [control])" if config else ""))
    descriptions = "; ".join(f"{name}: {text}" for name, text in LAWS.items())
    group.add_argument("--law", choices=tuple(LAWS), default=None if config else "shipped",
                       help=f"control law ({descriptions})"
                            + ("" if config else "; default shipped"))
    for name, (dest, _key, text) in _OPTIONS.items():
        default = None if config else LAW_INPUT_DEFAULTS[name]
        group.add_argument(f"--{dest.replace('_', '-')}", dest=dest, type=float,
                           default=default, metavar="VALUE",
                           help=text + ("" if config else f" (default {default:g})"))
    return group


def law_inputs_from_args(args: argparse.Namespace) -> tuple:
    """The inputs of ``args.law`` (:data:`~bellowpair.model.controller.LAW_INPUTS`) from
    :func:`add_law_arguments`' options (``config=False``)."""
    return tuple(float(getattr(args, _OPTIONS[name][0])) for name, _unit in
                 LAW_INPUTS[args.law])


def law_overrides(args: argparse.Namespace) -> dict:
    """The rig config overrides of :func:`add_law_arguments`' options (``config=True``):
    ``{"control.law": ..., "control.k_c": ...}`` for the options given."""
    out = {}
    if getattr(args, "law", None) is not None:
        out["control.law"] = args.law
    for dest, key, _text in _OPTIONS.values():
        value = getattr(args, dest, None)
        if value is not None:
            out[key] = float(value)
    return out
