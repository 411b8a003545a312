"""The sweep spec: a TOML file naming the axes of a study and what each point runs, read
without running code (the one reader of the format).

::

    [sweep]
    run = "simulation"      # "simulation" (compiled C) | "rig" (in-process rig, simulated time)
    sampling = "random"     # "grid": every combination of the axes' lists | "random": LHS
    points = 2000           # random only
    seed = 1
    duration_s = 20.0
    x_star_m = 0.001
    force = "F2"            # "F1" | "F2" | "F3" (Section IV-A); for rig runs a load: "50g"

    [axes]                  # grid: a list of values; random: [low, high]
    k_p = [0.5, 8.0]        # gains: k_p, k_m, k_i, alpha
    alpha = [1.0, 25.0]
    R_factor = [0.8, 1.2]   # <parameter>_factor: the plant's parameter times the factor

Further keys of ``[sweep]`` (all optional): ``informed`` (the controller is given each
point's plant, default false: it keeps the nominal model), ``gains`` (the preset of the gains
that are not axes; default ``"simulation"`` for simulations, the rig file's for rig runs),
``model`` (a model file, relative to the spec; default the paper's pair; for rig runs the
rig file's), ``config`` (the rig file of rig runs, relative to the spec; default
``rig_emulated.toml``), ``chunk_size`` (points per task, default :data:`DEFAULT_CHUNK`),
``output_dt_s`` (the simulation's output interval, default 0.01 s).

Axes (:data:`GAIN_AXES`, ``<parameter>_factor`` for every parameter of the model, and
:data:`POINT_AXES`): ``x_star_m`` (the setpoint, m) and ``force`` (a list of the force laws'
names) for any run; ``k_U``, ``rate_hz``, ``load_g`` and ``law`` (a list of laws) for rig
runs.  A string axis (``force``, ``law``) is a list of choices in both samplings.

Every refusal is one :class:`~bellowpair.model.errors.ParameterError` naming the file and the
key: ``spec.toml: sweep.points = 0 is not allowed: expected an integer >= 1``.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from bellowpair.model.errors import ParameterError
from bellowpair.model.params import GAIN_NAMES, GAIN_PRESETS
from bellowpair.model.validate import flag, integer, real

__all__ = ["SweepSpec", "load_spec", "RUNS", "SAMPLINGS", "GAIN_AXES", "POINT_AXES",
           "DEFAULT_CHUNK", "MAX_POINTS", "parse_load"]

RUNS = ("simulation", "rig")
SAMPLINGS = ("grid", "random")
#: The gains an axis may vary.
GAIN_AXES = tuple(GAIN_NAMES)
#: The other axes: ``name -> (runs it applies to, "number" | "choice", unit text)``.
POINT_AXES = {
    "x_star_m": (RUNS, "number", "m"),
    "force": (("simulation",), "choice", ""),
    "k_U": (("rig",), "number", "1"),
    "rate_hz": (("rig",), "number", "Hz"),
    "load_g": (("rig",), "number", "g"),
    "law": (("rig",), "choice", ""),
}
#: Points per task by default: a task of simulations takes about a second.
DEFAULT_CHUNK = 200
#: The most points a spec may ask for (a grid's product included).
MAX_POINTS = 10_000_000
FORCE_NAMES = ("F1", "F2", "F3")
_SWEEP_KEYS = ("run", "sampling", "points", "seed", "duration_s", "x_star_m", "force",
               "informed", "gains", "model", "config", "chunk_size", "output_dt_s")
_LOAD = re.compile(r"\s*([0-9]+(?:\.[0-9]*)?(?:[eE][-+]?[0-9]+)?)\s*g\s*\Z")


def parse_load(where: str, text) -> float:
    """A load as a rig run names it: ``"50g"`` -> 50.0 [g] (>= 0)."""
    m = _LOAD.match(text) if isinstance(text, str) else None
    if m is None:
        raise ParameterError(where, text, "a load in grams as a string, e.g. \"50g\"")
    return real(where, float(m.group(1)), lambda v: v >= 0, "a load >= 0 g, e.g. \"50g\"")


@dataclass(frozen=True)
class Axis:
    """One axis: its name, kind (``"gain"``, ``"factor"``, ``"number"``, ``"choice"``) and
    its values (grid: the list; random: ``(low, high)`` for a number, the choices for a
    choice)."""

    name: str
    kind: str
    values: tuple

    @property
    def numeric(self) -> bool:
        return self.kind != "choice"


@dataclass(frozen=True)
class SweepSpec:
    """A read and checked sweep spec (:func:`load_spec`).

    Attributes
    ----------
    source : Path
    run, sampling : str
    points : int
        The number of points (random: as asked; grid: the product of the axes' lengths).
    seed : int
    duration_s, x_star_m : float
    force : str
        A force law's name (simulation) or a load (rig), as written.
    informed : bool
    gains : str
        The preset of the gains that are not axes.
    model_path, config_path : Path or None
    chunk_size : int
    output_dt_s : float
    axes : tuple of Axis
        In the file's order (the grid's order: the last axis varies fastest).
    model : ModelFile
        The model whose parameters the factors scale.
    """

    source: Path
    run: str
    sampling: str
    points: int
    seed: int
    duration_s: float
    x_star_m: float
    force: str
    informed: bool
    gains: str
    model_path: Path | None
    config_path: Path | None
    chunk_size: int
    output_dt_s: float
    axes: tuple
    model: object = field(compare=False, repr=False)

    @property
    def axis_names(self) -> tuple:
        return tuple(a.name for a in self.axes)

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.points / self.chunk_size)

    def as_dict(self) -> dict:
        """The spec as plain data (JSON): what a point's result depends on."""
        return {"run": self.run, "sampling": self.sampling, "points": self.points,
                "seed": self.seed, "duration_s": self.duration_s, "x_star_m": self.x_star_m,
                "force": self.force, "informed": self.informed, "gains": self.gains,
                "model": None if self.model_path is None else str(self.model_path),
                "model_sha256": self.model.sha256,
                "config": None if self.config_path is None else str(self.config_path),
                "config_sha256": (None if self.config_path is None else
                                  hashlib.sha256(self.config_path.read_bytes()).hexdigest()),
                "chunk_size": self.chunk_size, "output_dt_s": self.output_dt_s,
                "axes": [{"name": a.name, "kind": a.kind, "values": list(a.values)}
                         for a in self.axes]}

    @property
    def sha256(self) -> str:
        """The hash of :meth:`as_dict` as sorted JSON, without the files' paths (their
        contents' hashes are in it): a folder's results belong to it, wherever the spec and
        its files sit."""
        content = {k: v for k, v in self.as_dict().items() if k not in ("model", "config")}
        text = json.dumps(content, sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()


def load_spec(path) -> SweepSpec:
    """Read and check a sweep spec (module docstring).

    Raises
    ------
    ParameterError
        One line naming the file, the key and what is allowed.
    """
    path = Path(path)
    where = str(path)
    if not path.is_file():
        raise ParameterError("sweep spec", where, "an existing TOML file")
    try:
        data = tomllib.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise ParameterError("sweep spec", where, f"a UTF-8 file ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParameterError("sweep spec", where, f"valid TOML ({exc})") from None
    for key in data:
        if key not in ("sweep", "axes"):
            raise ParameterError(f"{where}: [{key}]", key, "the tables [sweep] and [axes] "
                                 f"(unknown table {key!r})")
    sweep = data.get("sweep")
    if not isinstance(sweep, dict):
        raise ParameterError(f"{where}: [sweep]", sweep, "a table")
    for key in sweep:
        if key not in _SWEEP_KEYS:
            raise ParameterError(f"{where}: sweep.{key}", sweep[key],
                                 f"a key among {', '.join(_SWEEP_KEYS)} (unknown key {key!r})")

    def at(key):
        return f"{where}: sweep.{key}"

    run = sweep.get("run", "simulation")
    if run not in RUNS:
        raise ParameterError(at("run"), run, f"one of {', '.join(map(repr, RUNS))}")
    sampling = sweep.get("sampling")
    if sampling not in SAMPLINGS:
        raise ParameterError(at("sampling"), sampling,
                             f"one of {', '.join(map(repr, SAMPLINGS))}")
    seed = integer(at("seed"), sweep.get("seed", 0), lambda v: v >= 0, "an integer >= 0")
    duration = real(at("duration_s"), sweep.get("duration_s", 20.0),
                    lambda v: 0 < v <= 3600, "a duration in (0, 3600] s")
    out_dt = real(at("output_dt_s"), sweep.get("output_dt_s", 0.01),
                  lambda v: 0 < v <= duration / 10, f"in (0, {duration / 10:g}] s (at least "
                  "ten output rows)")
    informed = flag(at("informed"), sweep.get("informed", False))
    chunk = integer(at("chunk_size"), sweep.get("chunk_size", DEFAULT_CHUNK),
                    lambda v: 1 <= v <= 100_000, "an integer in [1, 100000]")
    base = path.parent
    config_path = None
    if run == "rig":
        from bellowpair.firmware_host.config import EMULATED_CONFIG

        config_path = _file(at("config"), sweep.get("config"), base, EMULATED_CONFIG)
    elif "config" in sweep:
        raise ParameterError(at("config"), sweep["config"], "no rig file for run = "
                             "\"simulation\" (a rig file is for run = \"rig\")")
    model_path = (_file(at("model"), sweep["model"], base, None) if "model" in sweep
                  else None)
    model = _model(at("model"), model_path, config_path)
    gains = sweep.get("gains", "simulation" if run == "simulation" else "config")
    allowed_gains = tuple(GAIN_PRESETS) + (("config",) if run == "rig" else ())
    if gains not in allowed_gains:
        raise ParameterError(at("gains"), gains, "a gains preset: one of "
                             + ", ".join(map(repr, allowed_gains))
                             + (" (\"config\": the rig file's)" if run == "rig" else ""))
    x_lo, x_hi = model.x_min, model.x_max
    x_star = real(at("x_star_m"), sweep.get("x_star_m", 1e-3), lambda v: x_lo < v < x_hi,
                  f"a setpoint inside the model's axis ({x_lo:g}, {x_hi:g}) m")
    force = sweep.get("force", "F2" if run == "simulation" else "0g")
    if run == "simulation" and force not in FORCE_NAMES:
        raise ParameterError(at("force"), force, f"one of {', '.join(FORCE_NAMES)} "
                             "(Section IV-A's force laws)")
    if run == "rig":
        parse_load(at("force"), force)

    axes = _axes(where, data.get("axes"), run, sampling, model)
    if sampling == "random":
        if "points" not in sweep:
            raise ParameterError(at("points"), None, "an integer >= 1: how many points "
                                 "sampling = \"random\" draws")
        points = integer(at("points"), sweep["points"], lambda v: 1 <= v <= MAX_POINTS,
                         f"an integer in [1, {MAX_POINTS}]")
    else:
        if "points" in sweep:
            raise ParameterError(at("points"), sweep["points"], "no points for sampling = "
                                 "\"grid\" (its points are every combination of the axes' "
                                 "lists)")
        points = math.prod(len(a.values) for a in axes)
        if points > MAX_POINTS:
            raise ParameterError(f"{where}: [axes]", points, f"a grid of at most "
                                 f"{MAX_POINTS} points (the product of the lists' lengths)")
    return SweepSpec(source=path, run=run, sampling=sampling, points=points, seed=seed,
                     duration_s=duration, x_star_m=x_star, force=force, informed=informed,
                     gains=gains, model_path=model_path, config_path=config_path,
                     chunk_size=chunk, output_dt_s=out_dt, axes=axes, model=model)


def _file(where, value, base: Path, default):
    if value is None:
        return default
    if not isinstance(value, str) or not value:
        raise ParameterError(where, value, "a path (relative to the spec's folder)")
    path = (base / value).resolve()
    if not path.is_file():
        raise ParameterError(where, value, f"an existing file ({path} is not)")
    return path


def _model(where, model_path, config_path):
    from bellowpair.model.modelfile import load_model
    from bellowpair.model.plant import model_of

    if model_path is not None:
        try:
            return load_model(model_path)
        except ParameterError as exc:
            raise ParameterError(where, str(model_path), f"a model file ({exc})") from None
    if config_path is not None:
        from bellowpair.firmware_host.config import load_config

        return load_config(config_path).model
    return model_of(None)


def _axes(where, table, run, sampling, model) -> tuple:
    if not isinstance(table, dict) or not table:
        raise ParameterError(f"{where}: [axes]", table, "a table of at least one axis "
                             "(NAME = [values] or [low, high])")
    factors = {f"{p}_factor": p for p in model.parameters}
    out = []
    for name, values in table.items():
        at = f"{where}: axes.{name}"
        if name in GAIN_AXES:
            kind = "gain"
        elif name in factors:
            kind = "factor"
        elif name in POINT_AXES:
            runs, kind, _unit = POINT_AXES[name]
            if run not in runs:
                raise ParameterError(at, values, f"an axis of run = {runs[0]!r} runs only "
                                     f"(this spec's run is {run!r})")
        else:
            known = list(GAIN_AXES) + [n for n, (r, _k, _u) in POINT_AXES.items() if run in r]
            raise ParameterError(at, values, f"an axis: one of {', '.join(known)}, or "
                                 f"<parameter>_factor of the model {model.name} "
                                 f"({', '.join(factors)})")
        if not isinstance(values, list) or not values:
            raise ParameterError(at, values, "a non-empty list (grid: the values; random: "
                                 "[low, high])")
        if kind == "choice":
            choices = FORCE_NAMES if name == "force" else _laws()
            for v in values:
                if v not in choices:
                    raise ParameterError(at, v, f"one of {', '.join(choices)}")
            if len(set(values)) != len(values):
                raise ParameterError(at, values, "each choice once")
            out.append(Axis(name, kind, tuple(values)))
            continue
        checked = []
        for i, v in enumerate(values):
            checked.append(_axis_value(f"{at}[{i + 1}]", name, kind, v, model))
        if sampling == "random":
            if len(checked) != 2 or not checked[0] < checked[1]:
                raise ParameterError(at, values, "[low, high] with low < high (sampling = "
                                     "\"random\" draws in the range)")
        elif len(set(checked)) != len(checked):
            raise ParameterError(at, values, "each value once (sampling = \"grid\")")
        out.append(Axis(name, kind, tuple(checked)))
    return tuple(out)


def _axis_value(at, name, kind, v, model) -> float:
    if kind in ("gain", "factor"):
        unit = "a factor" if kind == "factor" else "a gain"
        return real(at, v, lambda x: x > 0, f"{unit} > 0 (a finite number)")
    if name == "x_star_m":
        return real(at, v, lambda x: model.x_min < x < model.x_max,
                    f"a setpoint inside the model's axis ({model.x_min:g}, {model.x_max:g}) m")
    if name == "load_g":
        return real(at, v, lambda x: x >= 0, "a load >= 0 g")
    if name == "k_U":
        return real(at, v, lambda x: 0 < x <= 4, "in (0, 4]")
    return real(at, v, lambda x: 1 <= x <= 400, "a rate in [1, 400] Hz")


def _laws() -> tuple:
    from bellowpair.model.controller import LAWS

    return tuple(LAWS)
