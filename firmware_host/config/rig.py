"""The rig's configuration as a whole: :class:`RigConfig`, the sections cross-checked, the
pumps against the model's actuators, the setpoint against the stroke, and the tuning against
Proposition 2 / Remark 3."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
from dataclasses import dataclass, field

from bellowpair.firmware_host.protocol import check_key
from bellowpair.model import Envelope, PhysicalParams
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import PAPER_MODEL, ModelFile, load_model
from bellowpair.model.params import GAIN_NAMES, ModelParams
from bellowpair.model.validate import real

from .sections import (ControlConfig, FilterConfig, FirmwareConfig, PositionConfig,
                       PumpConfig, SafetyConfig, SetpointConfig, SyringeConfig)

__all__ = ["RigConfig", "TuningRefused", "paper_model", "is_paper_model",
           "check_actuator_keys"]


class TuningRefused(ParameterError):
    """The configured gains fail a stability condition of Proposition 2 / Remark 3 over the
    validity envelope, and ``control.allow_unstable`` is not set.

    Attributes
    ----------
    report : bellowpair.verify.tuning.TuningReport
        The verdict: every condition, the margin and the binding condition.
    """

    def __init__(self, name: str, value, allowed: str, report):
        self.report = report
        super().__init__(name, value, allowed)


@functools.lru_cache(maxsize=1)
def paper_model() -> ModelFile:
    """The paper's pair, ``model/paper_bellows.toml``, read once."""
    return load_model(PAPER_MODEL)


@functools.lru_cache(maxsize=1)
def _paper_sha256() -> str:
    return hashlib.sha256(PAPER_MODEL.read_bytes()).hexdigest()


def is_paper_model(model: ModelFile) -> bool:
    """Whether ``model`` is the paper's file byte for byte (then the installed extension and
    :class:`~bellowpair.model.PhysicalParams` serve it, as ``bellowpair --model`` does)."""
    return model.sha256 == _paper_sha256()


def check_actuator_keys(model: ModelFile, name: str = "model.file") -> tuple:
    """The model's actuator names, each a pump key (three ASCII letters: the firmware's
    handshake key is the actuator's name on the rig), or a ParameterError naming the
    actuator."""
    for j, actuator in enumerate(model.actuator_names, 1):
        try:
            check_key(actuator)
        except (TypeError, ValueError):
            raise ParameterError(
                name, str(model.source),
                f"a model whose actuator names are pump keys (three ASCII letters: the "
                f"firmware's handshake key); actuator {j}, {actuator!r}, is not") from None
    return model.actuator_names


@dataclass(frozen=True)
class RigConfig:
    """One rig, validated as a whole: every section, the cross-checks between them, the
    pumps against the model's actuators, the setpoint against the stroke, and the tuning
    against Proposition 2 / Remark 3.

    Attributes
    ----------
    pumps : tuple of PumpConfig
        One per actuator of the model, in actuator order (``side`` 1 .. N, each pump's key
        its actuator's name).
    syringe, control, filters, safety, position : the sections
    setpoint : SetpointConfig or None
    model : ModelFile
        The rig's model file (default: the paper's pair, ``model/paper_bellows.toml``).
    phys : PhysicalParams or ModelParams
        The model the controller uses (the stroke and the tuning check come from it): a
        :class:`~bellowpair.model.PhysicalParams` for the paper's file (as before), a
        :class:`~bellowpair.model.params.ModelParams` of ``model`` otherwise.  Default: the
        model's own values.
    pressure_ratio : float
        The envelope's largest pressure as a fraction of ``Gamma0``, in (0, 0.5].
    source : str or None
        The file it was read from.
    superseded : tuple of str
        The file's values that the model file's ``[identification]`` superseded, one line
        each (``"rig.toml: model.Gamma0 = 1000000.0 (identified: 1300000.0 in fit.toml)"``);
        empty without one (:func:`~bellowpair.firmware_host.config.load_config`).
    tuning : TuningReport
        :func:`~bellowpair.verify.tuning.check_tuning` for the gains and the model
        (computed).

    Notes
    -----
    **Pumps and actuators.**  Each pump's ``key`` must be the name of one actuator of the
    model (the firmware's handshake key is the actuator's name on the rig; discovery finds
    each pump by it), and every actuator has exactly one pump.  ``side`` is the actuator's
    1-based index in the model file: derived from the key when a pump leaves it out, checked
    against it when it is given (the files written before N actuators give it).
    """

    pumps: tuple
    syringe: SyringeConfig
    control: ControlConfig
    position: PositionConfig
    filters: FilterConfig = field(default_factory=FilterConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    setpoint: SetpointConfig | None = None
    phys: object = None
    pressure_ratio: float = 1e-3
    source: str | None = None
    model: ModelFile | None = None
    superseded: tuple = ()
    tuning: object = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        for name, kind in (("syringe", SyringeConfig), ("control", ControlConfig),
                           ("position", PositionConfig), ("filters", FilterConfig),
                           ("safety", SafetyConfig), ("firmware", FirmwareConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ParameterError(name, getattr(self, name), f"a {kind.__name__}")
        superseded = self.superseded
        if (not isinstance(superseded, (tuple, list))
                or not all(isinstance(s, str) for s in superseded)):
            raise ParameterError("superseded", superseded, "a tuple of strings")
        object.__setattr__(self, "superseded", tuple(superseded))
        self._resolve_model()
        self._resolve_pumps()

        object.__setattr__(self, "pressure_ratio", real(
            "model.pressure_ratio", self.pressure_ratio, lambda v: 0 < v <= 0.5,
            "in (0, 0.5]: the envelope's largest pressure as a fraction of Gamma0"))
        nyquist = self.control.sample_rate_hz / 2
        for name in ("velocity_cutoff_hz", "pressure_cutoff_hz"):
            value = getattr(self.filters, name)
            if value is not None and not value < nyquist:
                raise ParameterError(f"filters.{name}", value,
                                     f"< {nyquist:g} Hz, the Nyquist frequency of "
                                     f"control.sample_rate_hz = {self.control.sample_rate_hz:g} Hz")
        if not self.safety.watchdog_s > self.control.sample_period_s:
            raise ParameterError("safety.watchdog_s", self.safety.watchdog_s,
                                 f"> {self.control.sample_period_s:.6g} s, one loop period at "
                                 f"control.sample_rate_hz = {self.control.sample_rate_hz:g} Hz")
        slipped = 2.5 / self.firmware.tick_hz
        if not self.safety.watchdog_s > slipped:
            raise ParameterError("safety.watchdog_s", self.safety.watchdog_s,
                                 f"> {slipped:.4g} s, 2.5 ticks at firmware.tick_hz = "
                                 f"{self.firmware.tick_hz:g} Hz (a reply that slips a tick "
                                 "comes ~2.3 ticks after its request)")
        board_rate = self.firmware.max_step_rate_steps_per_s
        if not self.syringe.prefill_rate_steps_per_s <= board_rate:
            raise ParameterError("syringe.prefill_rate_steps_per_s",
                                 self.syringe.prefill_rate_steps_per_s,
                                 f"<= {board_rate:.6g} steps/s, the board's real step rate "
                                 f"(firmware.steps_per_tick x firmware.tick_hz)")
        self._check_law()
        if self.setpoint is not None:
            if not isinstance(self.setpoint, SetpointConfig):
                raise ParameterError("setpoint", self.setpoint, "a SetpointConfig")
            self.setpoint.schedule.validate(self.envelope, self.setpoint.stroke_margin_m,
                                            name="setpoint.schedule",
                                            margin_name="setpoint.stroke_margin_m")

        report = self._check_tuning()
        object.__setattr__(self, "tuning", report)
        if not report.holds and not self.control.allow_unstable:
            g = self.control.gains
            binding = report.condition(report.binding)
            failures = "; ".join(f"{c.source}: {c.describe()}" for c in report.failures)
            raise TuningRefused(
                "control.gains", {n: getattr(g, n) for n in GAIN_NAMES},
                f"a tuning that satisfies every stability condition over the validity "
                f"envelope; it fails {len(report.failures)}: {failures}. Binding condition: "
                f"{binding.name} (relative slack {binding.relative_slack:.4g}). Refusing to "
                "start; check it with `bellowpair tuning`, or set control.allow_unstable = "
                "true to run anyway", report)

    def _check_law(self) -> None:
        """A co-contraction law needs a null space (N >= 2) and a level the envelope and the
        safety limit allow (as a gauge pressure when ``pressure_reference`` is the
        atmosphere)."""
        ctl = self.control
        if ctl.law not in ("cocontraction", "floor"):
            return
        n = self.model.n_actuators
        if n < 2:
            raise ParameterError("control.law", ctl.law,
                                 f"'shipped' for the model {self.model.name}: one actuator's "
                                 "pressure has no null space to regulate (a co-contraction "
                                 "law needs N >= 2)")
        name = "common_mode_pa" if ctl.law == "cocontraction" else "pressure_floor_pa"
        level = getattr(ctl, name)
        bound = self.envelope.pressure
        high = bound.high
        why = "the validity envelope's largest pressure"
        if ctl.pressure_reference == "atmosphere":
            safety = (self.safety.pressure_limit_abs_mbar - ctl.atmosphere_mbar) * 100.0
            if safety < high:
                high, why = safety, ("safety.pressure_limit_abs_mbar less control."
                                     "atmosphere_mbar")
        if not bound.low < level < high:
            raise ParameterError(f"control.{name}", level,
                                 f"in ({bound.low:.6g}, {high:.6g}) Pa ({why} above, the "
                                 "envelope's lowest below)")

    def _resolve_model(self) -> None:
        """``model`` and ``phys`` agree: the paper's file with a PhysicalParams, any other
        with a ModelParams of it."""
        model, phys = self.model, self.phys
        if model is None:
            model = phys.model if isinstance(phys, ModelParams) else paper_model()
        if not isinstance(model, ModelFile):
            raise ParameterError("model", model, "a ModelFile (bellowpair.model.modelfile."
                                 "load_model)")
        if is_paper_model(model):
            if phys is None:
                phys = PhysicalParams()
            if not isinstance(phys, PhysicalParams):
                raise ParameterError("phys", phys, "a bellowpair.model.PhysicalParams (the "
                                     "model is the paper's pair)")
        else:
            if phys is None:
                phys = ModelParams(model)
            if not (isinstance(phys, ModelParams) and phys.model.sha256 == model.sha256):
                raise ParameterError("phys", phys, f"a ModelParams of the model {model.name} "
                                     f"({model.source})")
        check_actuator_keys(model)
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "phys", phys)

    def _resolve_pumps(self) -> None:
        """One pump per actuator, keyed by its name, in actuator order, sides derived or
        checked."""
        model = self.model
        names = model.actuator_names
        n = len(names)
        listed = ", ".join(f"{j} {a}" for j, a in enumerate(names, 1))
        pumps = tuple(self.pumps)
        if not all(isinstance(p, PumpConfig) for p in pumps):
            raise ParameterError("pumps", pumps, "PumpConfig entries, one per actuator")
        for i, p in enumerate(pumps, 1):
            if p.key not in names:
                raise ParameterError(
                    f"pumps[{i}].key", p.key,
                    f"the name of an actuator of the model {model.name}: "
                    f"{', '.join(names)} (each pump's key is its actuator's name)")
        keys = [p.key for p in pumps]
        for key in keys:
            if keys.count(key) > 1:
                raise ParameterError("pumps.key", key,
                                     f"each actuator's key once ({key} is given "
                                     f"{keys.count(key)} times; the model {model.name} has "
                                     f"{', '.join(names)})")
        missing = [a for a in names if a not in keys]
        if missing:
            raise ParameterError(
                "pumps", keys,
                f"{'one pump' if n == 1 else f'{n} pumps'}, one per actuator of the model "
                f"{model.name} ({', '.join(names)}): no [[pumps]] entry has the key "
                f"{' or '.join(missing)}")
        resolved = []
        for p in pumps:
            side = names.index(p.key) + 1
            if p.side is not None and p.side != side:
                raise ParameterError(
                    f"pumps.{p.key}.side", p.side,
                    f"{side}, the index of actuator {p.key} in the model {model.name} "
                    f"({listed}); or no side: it is derived from the key")
            resolved.append(p if p.side == side else dataclasses.replace(p, side=side))
        ports = {}
        for p in resolved:  # in the order given: the later of two is named
            if not p.auto and p.port in ports:
                raise ParameterError(f"pumps.{p.key}.port", p.port,
                                     f"a port other than pump {ports[p.port]}'s (or 'auto')")
            ports.setdefault(p.port, p.key)
        object.__setattr__(self, "pumps", tuple(sorted(resolved, key=lambda p: p.side)))

    def _check_tuning(self):
        from bellowpair.verify.tuning import check_tuning

        # The verifier's rigorous check over the envelope, for the paper's pair and for
        # any model file (its mass M(x) enclosed with interval arithmetic).
        return check_tuning(self.control.gains, self.phys)

    # -------------------------------------------------------------- SI views

    @property
    def envelope(self) -> Envelope:
        """The model's validity envelope (``envelope.x`` is the stroke, open, in m)."""
        return Envelope.from_params(self.phys, pressure_ratio=self.pressure_ratio)

    @property
    def syringe_area_m2(self) -> float:
        """Syringe cross-section [m^2]."""
        return self.syringe.area_m2

    @property
    def steps_per_m(self) -> float:
        """Steps per metre of plunger travel."""
        return self.syringe.steps_per_m

    @property
    def sample_period_s(self) -> float:
        """The loop's nominal period [s]."""
        return self.control.sample_period_s

    @property
    def pressure_limit_abs_pa(self) -> float:
        """The pressure limit, absolute [Pa]."""
        return self.safety.pressure_limit_abs_pa

    @property
    def calibration_timeout_s(self) -> float:
        """The bound on the pumps' calibration [s] (:meth:`FirmwareConfig.calibration_timeout_s`
        for ``syringe.max_steps``)."""
        return self.firmware.calibration_timeout_s(self.syringe.max_steps)

    @property
    def n_actuators(self) -> int:
        """``N``, the model's actuators (and the rig's pumps)."""
        return self.model.n_actuators

    @property
    def actuator_names(self) -> tuple:
        """The model's actuator names, in order: the pumps' keys."""
        return self.model.actuator_names

    @property
    def sides(self) -> tuple:
        """``(1, ..., N)``: the actuators' indices (the pumps' sides)."""
        return tuple(range(1, self.n_actuators + 1))

    @property
    def is_paper_model(self) -> bool:
        """The model is the paper's pair (the installed extension serves it)."""
        return is_paper_model(self.model)

    @property
    def compiled_model(self) -> ModelFile | None:
        """What the compiled layer's ``model=`` is given: None for the paper's pair (the
        installed extension), the model file otherwise."""
        return None if self.is_paper_model else self.model

    def model_summary(self) -> dict:
        """The model file, JSON-ready (for a run log's metadata): its name, file, sha256 and
        actuators, and ``superseded`` (:attr:`superseded`) when its ``[identification]``
        replaced values of the rig file."""
        summary = {"name": self.model.name, "file": str(self.model.source),
                   "sha256": self.model.sha256, "n_actuators": self.n_actuators,
                   "actuators": list(self.actuator_names)}
        if self.superseded:
            summary["superseded"] = list(self.superseded)
        return summary

    def pump(self, side: int) -> PumpConfig:
        """The pump on ``side`` (1 .. N)."""
        for p in self.pumps:
            if p.side == side:
                return p
        raise ParameterError("side", side, f"an actuator index in 1 .. {self.n_actuators}")

    def as_dict(self) -> dict:
        """JSON-ready summary (for a run log's metadata): every section's fields, and what
        is derived from them (the syringe's area, the tuning's verdict)."""
        control = _fields(self.control)
        control.update(tuning_verified=bool(self.tuning.holds),
                       tuning_binding=self.tuning.binding)
        params = (_fields(self.phys) if isinstance(self.phys, PhysicalParams)
                  else dict(self.phys.values, P_atm=self.phys.P_atm))
        return {
            "source": self.source,
            "model": dict(params, pressure_ratio=self.pressure_ratio),
            "model_file": self.model_summary(),
            "pumps": [_fields(p) for p in self.pumps],
            "syringe": dict(_fields(self.syringe), area_m2=self.syringe.area_m2),
            "control": control,
            "filters": _fields(self.filters),
            "safety": _fields(self.safety),
            "firmware": _fields(self.firmware),
            "position": _fields(self.position),
            "setpoint": (None if self.setpoint is None else
                         {"schedule": str(self.setpoint.schedule),
                          "ramp_s": self.setpoint.schedule.ramp_s,
                          "stroke_margin_m": self.setpoint.stroke_margin_m}),
        }


def _fields(section) -> dict:
    """A section's fields as JSON values (a tuple as a list, a nested dataclass as a dict)."""
    def json_value(value):
        if dataclasses.is_dataclass(value):
            return _fields(value)
        if isinstance(value, tuple):
            return [json_value(v) for v in value]
        return value
    return {f.name: json_value(getattr(section, f.name)) for f in dataclasses.fields(section)}
