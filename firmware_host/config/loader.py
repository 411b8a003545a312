"""Reading a rig's TOML file: the tables, their keys and defaults (derived from the section
dataclasses), overrides, and errors that say where a value came from.

A section's dataclass names a bad value by its dotted key (``control.sample_rate_hz``) where it
checks it; the loader puts the file in front (``rig.toml: control.sample_rate_hz = ...``), or
``override`` when the value came from one.

A model file with an ``[identification]`` table (``bellowpair identify`` writes one) is newer
knowledge of the rig than the rig file's hand-chosen values: the parameters it names
(``identification.parameters``, their values the file's ``[parameters]``) and its syringe
bore (``identification.syringe_inner_diameter_mm``) supersede the rig file's ``[model]``
values and ``[syringe] inner_diameter_mm``; an override (``--set``) still wins over them.
What was superseded is recorded in :attr:`RigConfig.superseded` (and the log's metadata).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import tomllib
from pathlib import Path

from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model import GAIN_PRESETS, Gains, PhysicalParams
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import ModelFile, load_model
from bellowpair.model.params import GAIN_NAMES, ModelParams, gains_table

from .rig import RigConfig, TuningRefused, is_paper_model, paper_model
from .sections import (ControlConfig, FilterConfig, FirmwareConfig, PositionConfig,
                       PumpConfig, SafetyConfig, SetpointConfig, SyringeConfig)

__all__ = ["EMULATED_CONFIG", "EXAMPLE_CONFIG", "EMULATED_THREE_CONFIG",
           "EMULATED_SINGLE_CONFIG", "EMULATED_PER_ACTUATOR_CONFIG", "load_config",
           "parse_override"]

_HERE = Path(__file__).resolve().parent.parent
#: The emulated rig's configuration (``bellowpair emulate``, ``rig-demo``, ``experiments``).
EMULATED_CONFIG = _HERE / "rig_emulated.toml"
#: A complete, commented configuration for the paper's rig.
EXAMPLE_CONFIG = _HERE / "rig_example.toml"
#: Emulated rigs of other model files: three pistons on one axis (N = 3), and one piston
#: against a spring (N = 1); the paper's pair with each bellows' own bulk modulus and dead
#: volume.
EMULATED_THREE_CONFIG = _HERE / "rig_emulated_three.toml"
EMULATED_SINGLE_CONFIG = _HERE / "rig_emulated_single.toml"
EMULATED_PER_ACTUATOR_CONFIG = _HERE / "rig_emulated_per_actuator.toml"

_REQUIRED = object()


def _keys(cls) -> dict:
    """``{key: default}`` of a section's dataclass (``_REQUIRED``: no default), the fields
    that are keys of the file (``metadata={"file": False}`` ones are not)."""
    out = {}
    for f in dataclasses.fields(cls):
        if not f.metadata.get("file", True):
            continue
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
        else:
            out[f.name] = _REQUIRED
    return out


_SECTIONS = {"pumps": PumpConfig, "syringe": SyringeConfig, "control": ControlConfig,
             "filters": FilterConfig, "safety": SafetyConfig, "firmware": FirmwareConfig,
             "position": PositionConfig, "setpoint": SetpointConfig}
#: Every key each table may have, with its default (``_REQUIRED``: no default).
_SCHEMA = {name: _keys(cls) for name, cls in _SECTIONS.items()}
# [setpoint] also has the schedule's own ramp_s; [model] names the model file and changes its
# parameters (which keys depend on the file: see _Loader.model), and has the envelope's
# pressure ratio.
_SCHEMA["setpoint"]["ramp_s"] = _keys(SetpointSchedule)["ramp_s"]
#: [model]'s own keys (besides the model's parameters).
_MODEL_KEYS = {"file": None, "pressure_ratio": _keys(RigConfig)["pressure_ratio"]}
_SCHEMA["model"] = dict(_MODEL_KEYS)
_OPTIONAL_SECTIONS = ("filters", "safety", "firmware", "setpoint", "model")
_GAINS_TABLE_KEYS = ("preset",) + GAIN_NAMES


def _known(keys) -> str:
    return ", ".join(keys)


_WORDS = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}


def _model_problem(exc: ParameterError) -> str:
    """What a model file's own refusal says, as what a rig file's ``model.file`` needs."""
    return f"a valid model file ({exc})"


class _Loader:
    """Reads one file's dict; knows which dotted keys came from overrides (for messages)."""

    def __init__(self, path: Path, overrides: dict):
        self.path = path
        self.overridden: set[str] = set()
        self.overrides = dict(overrides)
        #: The rig file's values the model file's [identification] superseded (messages).
        self.superseded: list[str] = []
        #: Dotted key -> where its value came from instead of the rig file (the model file's
        #: [identification]), for errors.
        self.identified: dict[str, str] = {}

    def where(self, name: str) -> str:
        """``name`` with where its value came from: the file, or an override.  A name is a
        dotted key, perhaps with a detail after a comma (``setpoint.schedule, breakpoint 2``)."""
        key, comma, detail = name.partition(", ")
        if comma:
            return self.where(key) + comma + detail
        if name in self.overridden:
            return f"override {name}"
        if name in self.identified:
            return self.identified[name]
        within = sorted(o for o in self.overridden if o.startswith(name + "."))
        if within:  # e.g. control.gains, changed by control.gains.k_p
            return f"{self.path} with override {', '.join(within)}: {name}"
        return f"{self.path}: {name}"

    def error(self, name: str, value, allowed: str) -> ParameterError:
        return ParameterError(self.where(name), value, allowed)

    @contextlib.contextmanager
    def located(self):
        """Put where the value came from in front of a section's error (it names the key)."""
        try:
            yield
        except TuningRefused as exc:
            raise TuningRefused(self.where(exc.name), exc.value, exc.allowed,
                                exc.report) from exc
        except ParameterError as exc:
            raise self.error(exc.name, exc.value, exc.allowed) from exc

    # ---------------------------------------------------------------- overrides

    def apply_overrides(self, data: dict) -> None:
        for dotted, value in self.overrides.items():
            if not isinstance(dotted, str) or not all(dotted.split(".")):
                raise ParameterError("override", dotted, "a dotted key such as "
                                     "'control.sample_rate_hz'")
            parts = dotted.split(".")
            self.overridden.add(dotted)
            section = parts[0]
            if section not in _SCHEMA:
                raise ParameterError(f"override {dotted}", value,
                                     f"a key in one of the sections {_known(_SCHEMA)} "
                                     f"(unknown section {section!r})")
            if section == "pumps":
                self._override_pump(data, dotted, parts, value)
                continue
            if len(parts) == 3 and parts[:2] == ["control", "gains"]:
                self._override_gain(data, dotted, parts[2], value)
                continue
            if len(parts) != 2:
                raise ParameterError(f"override {dotted}", value,
                                     f"'{section}.KEY' with KEY one of "
                                     f"{_known(_SCHEMA[section])}")
            if section != "model" and parts[1] not in _SCHEMA[section]:
                # ([model]'s keys depend on its file: they are checked when it is read.)
                raise ParameterError(f"override {dotted}", value,
                                     f"a key of [{section}]: {_known(_SCHEMA[section])} "
                                     f"(unknown key {parts[1]!r})")
            table = data.setdefault(section, {})
            if not isinstance(table, dict):
                raise self.error(section, table, "a table")
            table[parts[1]] = value

    def _override_pump(self, data, dotted, parts, value):
        if len(parts) != 3 or parts[2] not in _SCHEMA["pumps"]:
            raise ParameterError(f"override {dotted}", value,
                                 f"'pumps.KEY.FIELD' with KEY a pump's key and FIELD one of "
                                 f"{_known(_SCHEMA['pumps'])}")
        pumps = data.get("pumps")
        matches = ([p for p in pumps if isinstance(p, dict) and p.get("key") == parts[1]]
                   if isinstance(pumps, list) else [])
        if not matches:
            keys = [p.get("key") for p in pumps if isinstance(p, dict)] \
                if isinstance(pumps, list) else []
            raise ParameterError(f"override {dotted}", value,
                                 f"the key of a pump in {self.path} (pumps: "
                                 f"{', '.join(map(str, keys)) or 'none'})")
        matches[0][parts[2]] = value
        self.overridden.add(f"pumps.{parts[1]}.{parts[2]}")

    def _override_gain(self, data, dotted, name, value):
        if name not in _GAINS_TABLE_KEYS:
            raise ParameterError(f"override {dotted}", value,
                                 f"a key of control.gains: {_known(_GAINS_TABLE_KEYS)} "
                                 f"(unknown key {name!r})")
        control = data.setdefault("control", {})
        if not isinstance(control, dict):
            raise self.error("control", control, "a table")
        gains = control.get("gains")
        if isinstance(gains, str):
            gains = {"preset": gains}
        elif not isinstance(gains, dict):
            gains = {}
        gains[name] = value
        control["gains"] = gains

    # ---------------------------------------------------------------- sections

    def table(self, data: dict, section: str) -> dict:
        """The section's table with defaults filled in; unknown or missing keys raise."""
        raw = data.get(section)
        if raw is None:
            raw = {}
            if section not in _OPTIONAL_SECTIONS:
                missing = [k for k, v in _SCHEMA[section].items() if v is _REQUIRED]
                raise self.error(section, None, f"a [{section}] table (required; it needs "
                                 f"{_known(missing)})")
        if not isinstance(raw, dict):
            raise self.error(section, raw, f"a [{section}] table")
        return self.fill(raw, _SCHEMA[section], section, section)

    def fill(self, raw: dict, schema: dict, prefix: str, table: str) -> dict:
        """``raw`` with the defaults of ``schema`` filled in; its keys are ``prefix.KEY`` in
        errors, and the table is ``[table]``."""
        for key, value in raw.items():
            if key not in schema:
                raise self.error(f"{prefix}.{key}", value, f"a key of [{table}]: "
                                 f"{_known(schema)} (unknown key {key!r})")
        out = {}
        for key, default in schema.items():
            if key in raw:
                out[key] = raw[key]
            elif default is _REQUIRED:
                raise self.error(f"{prefix}.{key}", None, "a value (required key missing)")
            else:
                out[key] = default
        return out

    def gains(self, value) -> tuple:
        """``control.gains``: ``(Gains, preset or None)``; a table without a preset gives all
        four gains."""
        with self.located():
            preset, changes = gains_table("control.gains", value)
        if preset is not None:
            return GAIN_PRESETS[preset].replace(**changes), preset
        missing = [k for k in GAIN_NAMES if k not in changes]
        if missing:
            raise self.error(f"control.gains.{missing[0]}", None,
                             f"a value: a gains table without 'preset' needs all of "
                             f"{_known(GAIN_NAMES)}")
        return Gains(**changes), None

    def pumps(self, data: dict, model: ModelFile) -> tuple:
        """``[[pumps]]``: an array of tables; an entry is ``pumps[N]`` until its key is known."""
        raw_pumps = data.get("pumps")
        if raw_pumps is None:
            n = model.n_actuators
            tables = ("one [[pumps]] table" if n == 1 else
                      f"{_WORDS.get(n, n)} [[pumps]] tables")
            raise self.error("pumps", None, f"{tables} "
                             f"(required: one per actuator of the model {model.name}, "
                             f"{', '.join(model.actuator_names)}) with "
                             f"{_known(_SCHEMA['pumps'])}")
        if not isinstance(raw_pumps, list) or not all(isinstance(p, dict) for p in raw_pumps):
            raise self.error("pumps", raw_pumps, "an array of tables: [[pumps]] entries")
        pumps = []
        for n, raw in enumerate(raw_pumps, 1):
            entry = self.fill(raw, _SCHEMA["pumps"], f"pumps[{n}]", "pumps")
            with self.located():
                pumps.append(PumpConfig(**entry, name=f"pumps[{n}]"))
        return tuple(pumps)

    def model_file(self, data: dict, model) -> ModelFile:
        """The rig's model file: ``model`` (the caller's, e.g. ``--model FILE``) if given, else
        ``[model] file`` (relative to this file's folder), else the paper's pair."""
        if model is not None:
            if isinstance(model, ModelFile):
                return model
            if not Path(model).is_file():
                raise ParameterError("model", str(model), "an existing model file (TOML)")
            try:
                return load_model(model)
            except ParameterError as exc:
                raise ParameterError("model", str(model), _model_problem(exc)) from None
        table = data.get("model")
        if table is None:
            return paper_model()
        if not isinstance(table, dict):
            raise self.error("model", table, "a [model] table")
        file = table.get("file")
        if file is None:
            return paper_model()
        if not isinstance(file, str) or not file.strip():
            raise self.error("model.file", file, "a model file's path (a non-empty string, "
                             "relative to the rig file's folder)")
        path = Path(file)
        if not path.is_absolute():
            path = Path(os.path.normpath(self.path.parent / path))
        if not path.is_file():
            raise self.error("model.file", file, f"an existing model file (TOML, relative to "
                             f"the rig file's folder; {path.resolve()} does not exist)")
        try:
            return load_model(path)
        except ParameterError as exc:
            raise self.error("model.file", file, _model_problem(exc)) from None

    def model(self, data: dict, model: ModelFile, phys) -> tuple:
        """``[model]``: the model's parameters, changed, and the envelope's pressure ratio.

        For the paper's file the keys are :class:`~bellowpair.model.PhysicalParams`' fields
        (as before N actuators); for any other, the file's ``[parameters]``."""
        paper = is_paper_model(model)
        if paper:
            names = tuple(_keys(PhysicalParams))
        else:
            names = tuple(model.parameters)
        schema = dict(_MODEL_KEYS, **{name: None for name in names})
        raw = data.get("model") or {}
        if not isinstance(raw, dict):
            raise self.error("model", raw, "a [model] table")
        for key, value in raw.items():
            if key not in schema:
                raise self.error(f"model.{key}", value, f"a key of [model]: "
                                 f"{_known(schema)} (unknown key {key!r}; the parameters "
                                 f"are those of the model {model.name})")
        changes = {k: v for k, v in raw.items() if k not in _MODEL_KEYS}
        for key in dict.fromkeys(model.identified_parameters):
            if key in changes and f"model.{key}" not in self.overridden:
                self.supersede(f"model.{key}", changes.pop(key), model.parameters[key], model)
        ratio = raw.get("pressure_ratio", _MODEL_KEYS["pressure_ratio"])
        with self.located():
            if paper:
                base = phys if phys is not None else PhysicalParams()
                if not isinstance(base, PhysicalParams):
                    raise ParameterError("phys", base, "a bellowpair.model.PhysicalParams "
                                         "(the model is the paper's pair)")
                return base.replace(name="model", **changes), ratio
            if phys is not None:
                if not (isinstance(phys, ModelParams) and phys.model.sha256 == model.sha256):
                    raise ParameterError("phys", phys, f"a ModelParams of the model "
                                         f"{model.name}")
                return phys.replace(name="model", **changes), ratio
            return ModelParams(model, name="model", **changes), ratio

    def supersede(self, name: str, value, identified, model: ModelFile) -> None:
        """Record that the rig file's ``name = value`` gave way to the identified value."""
        self.superseded.append(f"{self.path}: {name} = {value!r} (identified: "
                               f"{identified!r} in {model.source})")

    def identified_syringe(self, data: dict, model: ModelFile) -> None:
        """``identification.syringe_inner_diameter_mm`` of the model file, in place of the
        rig file's ``[syringe] inner_diameter_mm`` (not of an override's)."""
        bore = model.identification.get("syringe_inner_diameter_mm")
        name = "syringe.inner_diameter_mm"
        syringe = data.get("syringe")
        if bore is None or name in self.overridden or not isinstance(syringe, dict):
            return  # (a missing or bad [syringe] is the table's own error)
        if "inner_diameter_mm" in syringe:
            self.supersede(name, syringe["inner_diameter_mm"], bore, model)
        syringe["inner_diameter_mm"] = bore
        self.identified[name] = (f"{model.source}: identification."
                                 f"syringe_inner_diameter_mm")

    def setpoint(self, data: dict):
        """``[setpoint]`` (optional: the command line may give the schedule instead)."""
        if data.get("setpoint") is None:
            return None
        spt = self.table(data, "setpoint")
        with self.located():
            schedule = SetpointSchedule.from_value(spt["schedule"], ramp_s=spt["ramp_s"],
                                                   name="setpoint.schedule",
                                                   ramp_name="setpoint.ramp_s")
            return SetpointConfig(schedule, spt["stroke_margin_m"])

    def build(self, data: dict, phys, model=None) -> RigConfig:
        for key, value in data.items():
            if key not in _SCHEMA:
                raise self.error(key, value, f"one of the sections {_known(_SCHEMA)} "
                                 f"(unknown key {key!r})")
        model = self.model_file(data, model)
        pumps = self.pumps(data, model)
        phys, pressure_ratio = self.model(data, model, phys)
        self.identified_syringe(data, model)
        tables = {name: self.table(data, name)
                  for name in ("syringe", "control", "filters", "safety", "firmware",
                               "position")}
        gains, preset = self.gains(tables["control"].pop("gains"))
        with self.located():
            sections = {name: _SECTIONS[name](**table) for name, table in tables.items()
                        if name != "control"}
            control = ControlConfig(gains=gains, gains_preset=preset, **tables["control"])
        setpoint = self.setpoint(data)
        with self.located():
            return RigConfig(pumps=pumps, control=control, setpoint=setpoint, phys=phys,
                             pressure_ratio=pressure_ratio, source=str(self.path), model=model,
                             superseded=tuple(self.superseded), **sections)


def load_config(path, overrides: dict | None = None, *, phys=None,
                model=None) -> RigConfig:
    """Read and validate one rig's TOML file.

    Parameters
    ----------
    path : str or Path
        The file.
    overrides : dict, optional
        ``{"section.key": value}`` (pumps: ``"pumps.KEY.field"``; gains:
        ``"control.gains.k_p"`` etc.), applied to the file's contents before validation.
    phys : PhysicalParams or ModelParams, optional
        The controller's model's parameters before the file's ``[model]`` changes (default:
        the model file's values; for the paper's pair :class:`PhysicalParams`); the stroke
        and the tuning check come from it.  Must belong to the rig's model.
    model : str, Path or ModelFile, optional
        The rig's model file, instead of the file's ``[model] file`` (the command line's
        ``--model FILE``; a path is taken as given, relative to the working directory).
        Whichever it is, its ``[identification]`` (if any) supersedes the file's values of
        the identified parameters and of ``syringe.inner_diameter_mm``, not an override's
        (:attr:`RigConfig.superseded` lists what it replaced).

    Returns
    -------
    RigConfig

    Raises
    ------
    ParameterError
        Unreadable file, invalid TOML, an unknown section or key (named, with the file), a
        missing required key, a value of the wrong type or out of range, inconsistent
        sections, a setpoint outside the stroke.  The message begins with the file (or
        ``override KEY``) and the dotted key.
    TuningRefused
        The tuning fails a stability condition and ``control.allow_unstable`` is false.
    """
    path = Path(path)
    if overrides is None:
        overrides = {}
    if not isinstance(overrides, dict):
        raise ParameterError("overrides", overrides, "a dict of {'section.key': value}")
    if phys is not None and not isinstance(phys, (PhysicalParams, ModelParams)):
        raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams or a "
                             "bellowpair.model.params.ModelParams")
    if not path.is_file():
        raise ParameterError("rig configuration", str(path), "an existing TOML file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as exc:
        raise ParameterError("rig configuration", str(path),
                             f"a readable UTF-8 file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("rig configuration", str(path), f"valid TOML ({exc})") from None
    loader = _Loader(path, overrides)
    loader.apply_overrides(data)
    return loader.build(data, phys, model)


def parse_override(text: str) -> tuple:
    """``"section.key=VALUE"`` (a command-line override) as ``(key, value)``.

    ``VALUE`` is read as a TOML value (``40``, ``2.5``, ``true``, ``"auto"``, ``[3, 7]``);
    anything that is not one is taken as a string (``/dev/ttyACM0``, ``off``,
    ``0:0.001,30:0``).
    """
    if not isinstance(text, str) or "=" not in text:
        raise ParameterError("override", text, "KEY=VALUE, e.g. control.sample_rate_hz=40")
    key, _, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not key or not all(key.split(".")):
        raise ParameterError("override", text, "KEY=VALUE with a dotted KEY, e.g. "
                             "control.sample_rate_hz=40")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value
