"""One rig's configuration: one TOML file, validated at start, SI values as properties.

:func:`load_config` reads the file, applies command-line overrides, and builds a frozen
:class:`RigConfig`; everything is checked before anything is opened or moved.  Errors are
:class:`~bellowpair.model.errors.ParameterError` (a ``ValueError``) and name the file (or the
override), the key, the value and what is allowed.  A tuning that fails Proposition 2 /
Remark 3 over the envelope is refused (:class:`TuningRefused`, naming the binding condition)
unless ``control.allow_unstable = true``.

The file has one table per section: ``[[pumps]]`` (one per actuator of the rig's model:
each pump's handshake key, which is its actuator's name in the model file, its port or
``"auto"``, and optionally ``side``, the actuator's 1-based index, derived from the key and
checked if given), ``[syringe]`` (bore, steps per mm, the step range, the pre-fill),
``[control]`` (gains, stepper mapping, loop rate, the start hold, what the pressures are
relative to), ``[position]`` (the position source: NatNet or the emulator's UDP stream) and,
optional, ``[filters]``, ``[firmware]`` (what the pumps' firmware does, as measured),
``[safety]``, ``[setpoint]`` (the command line may give it instead) and ``[model]``:
``file`` (the model file, relative to the rig file's folder; default the paper's pair,
``model/paper_bellows.toml``; ``load_config(model=...)`` / ``--model FILE`` overrides it),
``pressure_ratio`` (the envelope's), and changes to the model's parameters (for the paper's
pair the fields of :class:`~bellowpair.model.PhysicalParams`, as before; for another model
its file's ``[parameters]``).  A model whose actuator names are not pump keys (three ASCII
letters) is refused.  Every key, its unit, range and default is documented once, on the
section's dataclass in :mod:`.sections`; ``firmware_host/rig_example.toml`` is a complete,
commented example file.  Unknown keys are refused.

A gains table: ``[control.gains]`` with ``k_p, k_m, k_i, alpha`` (all four), or with
``preset = "..."`` and any of them as changes to that preset.

Overrides are a flat dict applied to the file's contents before validation, keyed by the
dotted path: ``{"control.sample_rate_hz": 40, "pumps.LHS.port": "/dev/ttyACM0",
"control.gains.k_p": 5.0, "setpoint.schedule": "0:0.002"}``.  Pumps are addressed by
their key.  :func:`parse_override` turns a command-line ``KEY=VALUE`` into one entry.

The package: :mod:`.sections` (one dataclass per table, each validating itself),
:mod:`.rig` (:class:`RigConfig`, the sections cross-checked, the tuning check), :mod:`.loader`
(the file, its keys derived from the dataclasses, overrides).
"""

from .loader import (EMULATED_CONFIG, EMULATED_PER_ACTUATOR_CONFIG, EMULATED_SINGLE_CONFIG,
                     EMULATED_THREE_CONFIG, EXAMPLE_CONFIG, load_config, parse_override)
from .rig import RigConfig, TuningRefused, check_actuator_keys, is_paper_model, paper_model
from .sections import (AXES, CALIBRATION_STOP_BAND_MBAR, POSITION_SOURCES, PRESSURE_REFERENCES,
                       STEPPER_MAPPINGS, TRAVEL_MAX_STEPS, ControlConfig, FilterConfig,
                       FirmwareConfig, PositionConfig, PumpConfig, SafetyConfig, SetpointConfig,
                       SyringeConfig)

__all__ = ["EMULATED_CONFIG", "EMULATED_THREE_CONFIG", "EMULATED_SINGLE_CONFIG",
           "EMULATED_PER_ACTUATOR_CONFIG",
           "EXAMPLE_CONFIG", "RigConfig", "PumpConfig", "SyringeConfig",
           "ControlConfig", "FilterConfig", "SafetyConfig", "FirmwareConfig", "PositionConfig",
           "SetpointConfig", "TuningRefused", "load_config", "parse_override",
           "is_paper_model", "paper_model", "check_actuator_keys",
           "STEPPER_MAPPINGS", "POSITION_SOURCES", "AXES", "PRESSURE_REFERENCES",
           "TRAVEL_MAX_STEPS", "CALIBRATION_STOP_BAND_MBAR"]
