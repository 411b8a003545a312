"""Emit the C of every registered function into ``generated/``, with a manifest.

One place, pinned options, one pass: all functions are registered first
(:func:`.functions.build_all`) and emitted by one ``casadi.CodeGenerator``.  Output is
deterministic: no timestamps, no absolute paths, sorted JSON; running it twice gives
byte-identical files.

Files written:

- ``bellowpair_gen.c`` / ``bellowpair_gen.h``: CasADi's code (never edited by hand);
- ``bellowpair_registry.h``: a table of the functions for the extension (ours);
- ``manifest.json``: symbols, ports, units, parameter layout, CasADi version, source hash,
  and the tuning the generation was checked for (``"tuning"``: gains, verdict of
  Proposition 2 / Remark 3 over the envelope, margin, binding condition).  The gains stay a
  runtime parameter; the record says which tuning was verified when the C was emitted.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

from bellowpair.files import write_atomic
from bellowpair.model.params import (GAIN_PRESETS, ModelParams, PhysicalParams, param_layout,
                                     param_vector)
from .fingerprint import model_hash as hash_of_model, source_files
from .functions import FUNCTION_OPTIONS, build_all, functions_of
from .registry import C_PREFIX, GEN_BASENAME

__all__ = ["CASADI_VERSION", "CODEGEN_OPTIONS", "generate", "manifest_of", "REQUIRED_FILES",
           "TUNING_RECORD_KEYS"]

#: The CasADi version the committed C was generated with (it is written into the C header).
CASADI_VERSION = "3.8.2"

#: CodeGenerator options, pinned (unknown keys raise in CasADi, so typos cannot pass).
CODEGEN_OPTIONS = {
    "with_header": True,
    "with_export": True,
    "casadi_real": "double",
    "casadi_int": "long long",
    "include_math": True,
    "main": False,
    "mex": False,
    "cpp": False,
    "indent": 2,
    "avoid_stack": False,
    "codegen_scalars": False,
    "verbose": False,
}

REQUIRED_FILES = (f"{GEN_BASENAME}.c", f"{GEN_BASENAME}.h", "bellowpair_registry.h",
                  "manifest.json")


class CasadiVersionError(RuntimeError):
    """The installed CasADi is not the pinned one, so the output would differ."""


def _check_casadi():
    import casadi

    if casadi.__version__ != CASADI_VERSION:
        raise CasadiVersionError(
            f"casadi {casadi.__version__} is installed but generated/ is pinned to "
            f"{CASADI_VERSION}: install casadi=={CASADI_VERSION} (make install does)")
    return casadi


def _registry_header(model_hash: str, model=None) -> str:
    functions = functions_of(model)
    layout = param_layout(model)
    name = "paper_bellows" if model is None else model.name
    n_act = 2 if model is None else model.n_actuators
    lines = [
        "/* bellowpair_registry.h: the generated functions, for the extension.",
        " * Written by bellowpair.codegen.generate; do not edit. */",
        "#ifndef BELLOWPAIR_REGISTRY_H",
        "#define BELLOWPAIR_REGISTRY_H",
        f'#include "{GEN_BASENAME}.h"',
        f'#define BP_MODEL_HASH "{model_hash}"',
        f'#define BP_CASADI_VERSION "{CASADI_VERSION}"',
        f'#define BP_MODEL_NAME "{name}"',
        f"#define BP_N_ACT {n_act} /* actuators: P1..P{n_act}, U1..U{n_act} */",
        f"#define BP_N_PARAMS {len(layout)}",
        f"#define BP_N_FUNCTIONS {len(functions)}",
        "/* Ports of each function (BP_N_IN_<name>, BP_N_OUT_<name>) and the largest counts,",
        " * for arrays sized at compile time; work sizes: CasADi's <c_symbol>_SZ_* macros. */",
    ]
    for spec in functions:
        lines.append(f"#define BP_N_IN_{spec.name} {len(spec.inputs)}")
        lines.append(f"#define BP_N_OUT_{spec.name} {len(spec.outputs)}")
    lines += [
        f"#define BP_MAX_N_IN {max(len(spec.inputs) for spec in functions)}",
        f"#define BP_MAX_N_OUT {max(len(spec.outputs) for spec in functions)}",
        "/* X(name, c_symbol, n_in, n_out, params_index or -1) */",
        "#define BP_FUNCTION_TABLE(X) \\",
    ]
    for spec in functions:
        params_index = next((i for i, p in enumerate(spec.inputs) if p.bound == "params"), -1)
        lines.append(f"  X({spec.name}, {spec.c_symbol}, {len(spec.inputs)}, "
                     f"{len(spec.outputs)}, {params_index}) \\")
    lines += ["", "#endif", ""]
    return "\n".join(lines)


#: Keys every ``tuning`` record must have (see :func:`generate`).
TUNING_RECORD_KEYS = ("gains", "verified", "failures", "margin", "binding")


def _checked_tuning(tuning) -> dict:
    if not isinstance(tuning, dict):
        raise TypeError(f"tuning = {tuning!r}: expected a dict (TuningReport.manifest_record())")
    missing = [k for k in TUNING_RECORD_KEYS if k not in tuning]
    if missing:
        raise ValueError(f"tuning record lacks {', '.join(missing)}: expected the keys "
                         f"{', '.join(TUNING_RECORD_KEYS)} (TuningReport.manifest_record())")
    if not isinstance(tuning["verified"], bool):
        raise ValueError(f"tuning['verified'] = {tuning['verified']!r}: expected a bool")
    return tuning


def manifest_of(functions: dict, model_hash: str, file_hashes: dict,
                tuning: dict | None = None, model=None) -> dict:
    """The manifest as a dict (JSON-ready, deterministic).  ``tuning``: see :func:`generate`
    (omitted from the manifest when None); ``model``: the model file (``None``: the
    paper's)."""
    phys = PhysicalParams() if model is None else ModelParams(model)
    gains = GAIN_PRESETS["simulation"]
    defaults = param_vector(phys, gains, model)
    layout = param_layout(model)
    entries = []
    for spec in functions_of(model):
        f = functions[spec.name]
        ports_in = []
        for i, port in enumerate(spec.inputs):
            ports_in.append({"name": port.name, "size": int(f.numel_in(i)), "unit": port.unit,
                             "bound": port.bound, "doc": port.doc})
        ports_out = [{"name": port.name, "size": int(f.numel_out(i)), "unit": port.unit,
                      "doc": port.doc} for i, port in enumerate(spec.outputs)]
        entries.append({
            "name": spec.name,
            "c_symbol": spec.c_symbol,
            "doc": spec.doc,
            "inputs": ports_in,
            "outputs": ports_out,
            "n_instructions": int(f.n_instructions()),
        })
    manifest = {
        "generator": "bellowpair.codegen.generate",
        "casadi_version": CASADI_VERSION,
        "codegen_options": CODEGEN_OPTIONS,
        "function_options": FUNCTION_OPTIONS,
        "c_prefix": C_PREFIX,
        "model_hash": model_hash,
        "model_hash_inputs": [name for name, _ in source_files()],
        "param_layout": [
            {"index": i, "name": name, "unit": unit, "owner": owner,
             "default_simulation": defaults[i]}
            for i, (name, unit, owner) in enumerate(layout)
        ],
        "functions": entries,
        "files": file_hashes,
    }
    if model is not None:
        manifest["model"] = {"name": model.name, "file": model.source.name,
                             "file_sha256": model.sha256, "actuators": list(model.actuator_names)}
    if tuning is not None:
        manifest["tuning"] = tuning
    return manifest


def generate(out_dir, *, tuning: dict, model=None) -> dict:
    """Generate everything into ``out_dir`` (replacing the files listed in REQUIRED_FILES).

    Parameters
    ----------
    out_dir : str or Path
    tuning : dict
        The record of the tuning the generation was checked for, written as
        ``manifest["tuning"]``: ``{"gains", "verified", "failures", "margin", "binding", ...}``
        as made by :meth:`bellowpair.verify.tuning.TuningReport.manifest_record` (it must be
        deterministic: no timestamps, rounded floats).  The check is the caller's (codegen
        does not depend on the verifier): ``bellowpair generate`` checks the tuning and
        refuses an unverified one unless ``--allow-unstable``; this function only records
        it.
    model : ModelFile, optional
        The model to generate (:func:`~bellowpair.model.modelfile.load_model`); ``None``:
        the paper's pair, whose output is ``generated/``.  Another model's manifest names it
        (``"model"``), and its hash covers the model file too.

    Returns
    -------
    dict
        The manifest.
    """
    tuning = _checked_tuning(tuning)
    ca = _check_casadi()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    functions = build_all(model)
    model_hash = hash_of_model(model)
    with tempfile.TemporaryDirectory() as tmp:
        # CasADi writes into the current directory when given a bare name; give it a path.
        gen = ca.CodeGenerator(f"{GEN_BASENAME}.c", dict(CODEGEN_OPTIONS))
        for spec in functions_of(model):
            gen.add(functions[spec.name])
        gen.generate(tmp + os.sep)
        tmp = Path(tmp)
        (tmp / "bellowpair_registry.h").write_text(_registry_header(model_hash, model))
        file_hashes = {name: hashlib.sha256((tmp / name).read_bytes()).hexdigest()
                       for name in REQUIRED_FILES if name != "manifest.json"}
        manifest = manifest_of(functions, model_hash, file_hashes, tuning, model)
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        for name in REQUIRED_FILES:
            # Leave identical files untouched, so their mtime does not trigger rebuilds.
            target = out_dir / name
            if not target.is_file() or target.read_bytes() != (tmp / name).read_bytes():
                write_atomic(target, (tmp / name).read_bytes())
    return manifest
