"""The ``--model FILE`` option every stage accepts, and what it means: the model file, read
and checked once (:func:`bellowpair.model.modelfile.load_model`), and its parameter values.

The paper's file (``model/paper_bellows.toml``, byte for byte) is the default and means the
installed pair: ``generated/`` and the installed extension, :class:`PhysicalParams`.  Any
other file is a model of its own: :class:`~bellowpair.model.params.ModelParams`, its C
generated and built on demand under ``build/models/NAME/``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_model_argument", "model_from_args", "load_model_option", "model_label"]


def add_model_argument(parser: argparse.ArgumentParser):
    """Add ``--model FILE`` (default: the paper's pair)."""
    parser.add_argument("--model", metavar="FILE", default=None,
                        help="model file (TOML, see docs/model-file.md); default: the paper's "
                             "pair, model/paper_bellows.toml")


def load_model_option(path):
    """``(model, phys)`` for a model file path (``None``: the paper's pair).

    ``model`` is ``None`` for the paper's file (so the installed extension and ``generated/``
    serve it) and the :class:`~bellowpair.model.modelfile.ModelFile` otherwise; ``phys`` the
    matching parameter values (:class:`PhysicalParams` or :class:`ModelParams`).

    Raises
    ------
    ParameterError
        The file is missing or is not a valid model (one line naming the file and key).
    """
    from bellowpair.model import PhysicalParams
    from bellowpair.model.modelfile import PAPER_MODEL, load_model
    from bellowpair.model.params import ModelParams

    if path is None:
        return None, PhysicalParams()
    model = load_model(path)  # checks it, whatever it is
    if Path(path).read_bytes() == PAPER_MODEL.read_bytes():
        return None, PhysicalParams()
    return model, ModelParams(model)


def model_from_args(args: argparse.Namespace):
    """``(model, phys)`` of :func:`add_model_argument`'s option (see :func:`load_model_option`)."""
    return load_model_option(getattr(args, "model", None))


def model_label(model) -> str:
    """How output names a model: ``paper_bellows (2 actuators)``."""
    if model is None:
        return "paper_bellows (2 actuators: LHS, RHS)"
    return (f"{model.name} ({model.n_actuators} actuator{'s' if model.n_actuators > 1 else ''}"
            f": {', '.join(model.actuator_names)})")
