"""The fit as a model file: the rig's model file with the identified values in its
``[parameters]`` and an ``[identification]`` table saying what was found, from what, and how
sure it is (``docs/model-file.md``).

The file is the rig's model file's own text with the identified parameters' values replaced
in place (comments and layout kept: a diff shows what the fit changed), any earlier
``[identification]`` removed, and the new one appended.  It is then read back with
:func:`~bellowpair.model.modelfile.load_model` and refused if it does not give the
identified values: what is written is what every command reads (``rig --model FIT.toml``,
``emulate``, ``verify``, ``tuning``, ``generate``).  In a rig configuration the identified
values supersede the rig file's own ``[model]`` values for them (an explicit ``--set``
still wins), and the identified syringe bore its ``syringe.inner_diameter_mm``.
"""

from __future__ import annotations

import datetime as _dt
import math
import numbers
import re
from pathlib import Path

import numpy as np

from bellowpair.model.errors import ParameterError

__all__ = ["identified_model_text", "write_identified_model", "toml_value"]

_HEADER = re.compile(r"^\s*\[\[?\s*([A-Za-z0-9_.\"' -]+?)\s*\]\]?\s*(#.*)?$")
_ASSIGN = re.compile(r"^(\s*)([A-Za-z_][A-Za-z0-9_]*)(\s*=\s*)([^#\n]*?)(\s*(#.*)?)$")


def toml_value(value) -> str:
    """A TOML literal of a str, bool, integer, finite real (numpy's scalars too) or list of
    those."""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        if not math.isfinite(value):
            raise ParameterError("identification value", value, "a finite number")
        return repr(float(value))  # (a numpy float's repr names its type)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    raise ParameterError("identification value", value, "a string, number, boolean or list")


def _table(lines: list, name: str, values: dict, comment: str | None = None) -> None:
    lines.append(f"[{name}]")
    if comment:  # inside the table: it goes when the table is replaced
        lines.append(comment)
    for key, value in values.items():
        lines.append(f"{key} = {toml_value(value)}")
    lines.append("")


def identified_model_text(source_text: str, parameters: dict, identification: dict,
                          tables: dict) -> str:
    """``source_text`` (a model file) with ``parameters``' values replaced in its
    ``[parameters]`` table, without any ``[identification]`` tables, and with
    ``[identification]`` (``identification``'s keys) and ``[identification.NAME]`` (each of
    ``tables``) appended.

    Raises
    ------
    ParameterError
        A parameter that the source's ``[parameters]`` does not assign on a line of its
        own.
    """
    out, table, skipping = [], None, False
    done = set()
    for line in source_text.splitlines():
        header = _HEADER.match(line)
        if header:
            table = header.group(1).strip().strip('"')
            skipping = table == "identification" or table.startswith("identification.")
        if skipping:
            continue
        if table == "parameters" and not header:
            m = _ASSIGN.match(line)
            if m and m.group(2) in parameters:
                name = m.group(2)
                line = f"{m.group(1)}{name}{m.group(3)}{toml_value(float(parameters[name]))}" \
                       f"{m.group(5)}"
                done.add(name)
        out.append(line)
    missing = [name for name in parameters if name not in done]
    if missing:
        raise ParameterError("identified model", ", ".join(missing),
                             "parameters that the model file's [parameters] assigns, one a "
                             "line")
    while out and not out[-1].strip():
        out.pop()
    lines = out + [""]
    _table(lines, "identification", identification,
           "# What bellowpair identify found (the values above are its estimates): data, "
           "never evaluated.")
    for name, values in tables.items():
        _table(lines, f"identification.{name}", values)
    return "\n".join(lines).rstrip("\n") + "\n"


def write_identified_model(path, config, result, logs, *, config_path=None) -> Path:
    """Write ``result`` (a :class:`~.fit.FitResult` of ``config``'s model) as a model file
    at ``path`` (exclusive: an existing file is refused); returns the path.

    The identified values are read back and compared before the file is kept.
    """
    from bellowpair.model.modelfile import load_model

    path = Path(path)
    model = config.model
    source_text = Path(model.source).read_text(encoding="utf-8")
    est = result.estimates
    fitted = {name: est[name].value for name in result.model_names}
    diameter_mm = 2.0 * math.sqrt(result.syringe_area_m2 / math.pi) * 1e3
    offsets = {key: est[f"offset_{j}"].value
               for j, key in enumerate(model.actuator_names, 1)}
    identification = {
        "parameters": list(fitted),
        "syringe_inner_diameter_mm": diameter_mm,
        "date": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "source_model": str(model.source),
        "source_sha256": model.sha256,
        "config": "" if config_path is None else str(config_path),
        "logs": [str(p) for p in logs],
        "samples": int(result.n_samples),
        "fit_seconds": float(result.seconds),
        "interval": result.interval,
        "residual_inflation": float(result.inflation),
    }
    tables = {}
    for name, e in est.items():
        tables[f"estimates.{name}"] = {"value": e.value, "ci_low": e.ci_low,
                                       "ci_high": e.ci_high, "std": e.std, "unit": e.unit,
                                       "start": e.start}
    tables["sensor_offsets_pa"] = offsets
    tables["residual_rms"] = dict(result.rms)
    tables["noise"] = dict(result.noise)
    text = identified_model_text(source_text, fitted, identification, tables)
    try:
        with open(path, "x", encoding="utf-8") as fh:
            fh.write(text)
    except FileExistsError:
        raise ParameterError("identify --out", str(path), "a file that does not exist yet "
                             "(an identified model is never overwritten)") from None
    try:
        back = load_model(path)
        for name, value in fitted.items():
            if back.parameters[name] != value:
                raise ParameterError(f"{path}: parameters.{name}", back.parameters[name],
                                     f"the identified {value!r}")
    except ParameterError:
        path.unlink()
        raise
    return path
