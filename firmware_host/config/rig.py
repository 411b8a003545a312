"""The rig's configuration as a whole: :class:`RigConfig`, the sections cross-checked, the
setpoint against the stroke, and the tuning against Proposition 2 / Remark 3."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from bellowpair.model import Envelope, PhysicalParams
from bellowpair.model.params import GAIN_NAMES
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

from .sections import (ControlConfig, FilterConfig, FirmwareConfig, PositionConfig,
                       PumpConfig, SafetyConfig, SetpointConfig, SyringeConfig)

__all__ = ["RigConfig", "TuningRefused"]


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



@dataclass(frozen=True)
class RigConfig:
    """One rig, validated as a whole: every section, the cross-checks between them, the
    setpoint against the stroke, and the tuning against Proposition 2 / Remark 3.

    Attributes
    ----------
    pumps : tuple of PumpConfig
        Two, sides 1 and 2, in side order.
    syringe, control, filters, safety, position : the sections
    setpoint : SetpointConfig or None
    phys : PhysicalParams
        The model the controller uses (the stroke and the tuning check come from it).
    source : str or None
        The file it was read from.
    tuning : TuningReport
        :func:`~bellowpair.verify.tuning.check_tuning` for the gains (computed).
    """

    pumps: tuple
    syringe: SyringeConfig
    control: ControlConfig
    position: PositionConfig
    filters: FilterConfig = field(default_factory=FilterConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    firmware: FirmwareConfig = field(default_factory=FirmwareConfig)
    setpoint: SetpointConfig | None = None
    phys: PhysicalParams = field(default_factory=PhysicalParams)
    pressure_ratio: float = 1e-3
    source: str | None = None
    tuning: object = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        for name, kind in (("syringe", SyringeConfig), ("control", ControlConfig),
                           ("position", PositionConfig), ("filters", FilterConfig),
                           ("safety", SafetyConfig), ("firmware", FirmwareConfig),
                           ("phys", PhysicalParams)):
            if not isinstance(getattr(self, name), kind):
                raise ParameterError(name, getattr(self, name), f"a {kind.__name__}")
        pumps = tuple(self.pumps)
        if len(pumps) != 2 or not all(isinstance(p, PumpConfig) for p in pumps):
            raise ParameterError("pumps", pumps, "exactly two [[pumps]] entries, one per "
                                 "actuator")
        if sorted(p.side for p in pumps) != [1, 2]:
            raise ParameterError("pumps.side", [p.side for p in pumps],
                                 "one pump on side 1 and one on side 2")
        if pumps[0].key == pumps[1].key:
            raise ParameterError("pumps.key", pumps[1].key, "two different keys")
        if not pumps[0].auto and pumps[0].port == pumps[1].port:
            raise ParameterError(f"pumps.{pumps[1].key}.port", pumps[1].port,
                                 f"a port other than pump {pumps[0].key}'s (or 'auto')")
        object.__setattr__(self, "pumps", tuple(sorted(pumps, key=lambda p: p.side)))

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
        if self.setpoint is not None:
            if not isinstance(self.setpoint, SetpointConfig):
                raise ParameterError("setpoint", self.setpoint, "a SetpointConfig")
            self.setpoint.schedule.validate(self.envelope, self.setpoint.stroke_margin_m,
                                            name="setpoint.schedule",
                                            margin_name="setpoint.stroke_margin_m")

        from bellowpair.verify.tuning import check_tuning

        report = check_tuning(self.control.gains, self.phys)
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

    def pump(self, side: int) -> PumpConfig:
        """The pump on ``side`` (1 or 2)."""
        for p in self.pumps:
            if p.side == side:
                return p
        raise ParameterError("side", side, "1 or 2")

    def as_dict(self) -> dict:
        """JSON-ready summary (for a run log's metadata): every section's fields, and what
        is derived from them (the syringe's area, the tuning's verdict)."""
        control = _fields(self.control)
        control.update(tuning_verified=bool(self.tuning.holds),
                       tuning_binding=self.tuning.binding)
        return {
            "source": self.source,
            "model": dict(_fields(self.phys), pressure_ratio=self.pressure_ratio),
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
