"""The emulated rig's plant: the controller's model (the rig configuration's model file, N
actuators) with a configurable mismatch, a hanging mass switched on when control starts, and
the emulators (:class:`~.pty_rig.RigEmulator`, :class:`~.world.InProcessRig`) built from a
rig configuration, one pump per actuator, keyed by the actuator's name.

Mismatch (``mismatch=True``): the plant's effective bulk modulus is 20 % stiffer, its dead
volume 10 % smaller and its friction 50 % higher than the controller's model
(:data:`MISMATCH`); geometry and mass are the model's.  (Geometry errors leave a damping
term the law does not cancel: see the README's mismatch study.)  A model file without one
of those parameters (``V0``) keeps the others' factors.
"""

from __future__ import annotations

import dataclasses
import math

from bellowpair.model import Envelope, PhysicalParams
from bellowpair.model.errors import ParameterError
from bellowpair.model.plant import bulk_moduli
from bellowpair.model.validate import real

from bellowpair.firmware_host.config import RigConfig
from .physics import Load, RigPhysics, hydraulic_frequency

__all__ = ["MISMATCH", "CALIBRATED_ABS_PA", "plant_params", "make_physics", "make_rig_emulator",
           "make_in_process_rig", "LoadSwitch"]

#: Plant parameter = model parameter * factor, with ``mismatch=True``.
MISMATCH = {"Gamma0": 1.2, "V0": 0.9, "R": 1.5}


def default_factors(config: RigConfig) -> dict:
    """:data:`MISMATCH` on the parameters ``config``'s model has: ``Gamma0``'s factor on
    every actuator's bulk modulus, ``V0``'s on every dead volume
    (:meth:`~bellowpair.model.modelfile.ModelFile.role`)."""
    model = config.model
    names = model.parameters if not isinstance(config.phys, PhysicalParams) else \
        [f.name for f in dataclasses.fields(PhysicalParams)]
    return {k: MISMATCH[model.role(k)] for k in names if model.role(k) in MISMATCH}


def plant_params(config: RigConfig, *, mismatch: bool = True, factors: dict | None = None):
    """The emulated plant's parameters: the configuration's model, mismatched (a
    :class:`~bellowpair.model.PhysicalParams` for the paper's pair, a
    :class:`~bellowpair.model.params.ModelParams` of the model file otherwise)."""
    phys = config.phys
    if not mismatch:
        return phys
    if isinstance(phys, PhysicalParams):
        names = [f.name for f in dataclasses.fields(PhysicalParams)]
    else:
        names = list(phys.values)
    factors = default_factors(config) if factors is None else dict(factors)
    for name, factor in factors.items():
        if name not in names:
            raise ParameterError("mismatch factor", name, f"one of {', '.join(names)}")
        real(f"mismatch factor {name}", factor, lambda v: v > 0, "> 0")
    return phys.replace(**{k: getattr(phys, k) * f for k, f in factors.items()})


#: Where calibration leaves each actuator, and where the emulated plant starts [Pa absolute]:
#: 835 mbar, inside the newer firmware's measured stop band (830 < P < 840 mbar), so that its
#: calibration completes in place (the 1 s discard, then ``stable_ms``).
#:
#: Why not an emptied actuator's ~850 mbar, from which the calibration would move the
#: plungers (41.7 steps/s) into the band: in this plant, filling one actuator raises the
#: *other* one's pressure about three times as much as its own (the payload moves), so two
#: independent calibrations are unstable in the differential mode.  They converge only in
#: lockstep (the in-process rig's two pumps hand-shaken in the same instant); with the ticks
#: out of phase (two pty threads, two real boards: measured here with the starts 1 ms apart)
#: one pump fills while the other empties and the payload runs to its stroke end.  Pass
#: ``start_abs_pa`` to :func:`make_physics` to start elsewhere.
CALIBRATED_ABS_PA = 835e2


def start_position(plant, start_rel_pa: float) -> float:
    """Where the emulated plant starts [m]: at rest with every actuator at ``start_rel_pa``
    [Pa relative] and no load.  The paper's pair: ``x = 0`` (``A1 + A2 = 0`` there).
    Another model: ``x = 0`` if the pressures' force ``sum_j A_j P - dPhi/dx`` vanishes
    there (balanced areas and no ``[potential]``, or a spring relaxed at 0), else the root of
    that force on the axis (a spring that balances the pressure), else the axis' middle.
    """
    if isinstance(plant, PhysicalParams):
        return 0.0
    import numpy as np
    import sympy

    from bellowpair.model.backend import sympy_backend

    model = plant.model
    be = sympy_backend()
    x = be.sym("x")
    values = dict(plant.values)
    force = sum(model.areas(x, be, values)) * start_rel_pa
    phi = model.potential(x, be, values)
    if phi is not None:
        force = force - sympy.diff(phi, x)
    f = sympy.lambdify(x, force, "numpy")
    lo, hi = model.axis(values)
    span = hi - lo
    inside = lo < 0.0 < hi
    if inside and abs(float(f(0.0))) <= 1e-9 * (1.0 + abs(start_rel_pa) * 1e-3):
        return 0.0
    grid = np.linspace(lo + 1e-3 * span, hi - 1e-3 * span, 2001)
    values_f = np.asarray(f(grid), dtype=float) * np.ones_like(grid)
    change = np.flatnonzero(np.sign(values_f[1:]) != np.sign(values_f[:-1]))
    if change.size:
        from scipy.optimize import brentq

        k = int(change[0])
        return float(brentq(lambda s: float(f(s)), grid[k], grid[k + 1], xtol=1e-12))
    return 0.0 if inside else 0.5 * (lo + hi)


def make_physics(config: RigConfig, *, mismatch: bool = True, factors: dict | None = None,
                 dt_s: float | None = None,
                 start_abs_pa: float = CALIBRATED_ABS_PA) -> RigPhysics:
    """The plant integrator for ``config``: at rest (:func:`start_position`: x = 0 for the
    paper's pair) with every actuator at ``start_abs_pa`` [Pa absolute] (default
    :data:`CALIBRATED_ABS_PA`, where the newer firmware's calibration stops; the host's
    pre-fill then brings them back up), no load yet (see :class:`LoadSwitch`)."""
    plant = plant_params(config, mismatch=mismatch, factors=factors)
    real("start_abs_pa", start_abs_pa, lambda v: v > 0, "> 0 Pa absolute")
    start = start_abs_pa - 1.01325e5  # RigPhysics' default P_atm_pa
    x0 = start_position(plant, start)
    lo, hi = Envelope.from_params(plant).x.low, Envelope.from_params(plant).x.high
    if isinstance(plant, PhysicalParams):
        probes = (-0.5 * plant.x0, 0.0, 0.5 * plant.x0)
    else:
        probes = tuple(lo + f * (hi - lo) for f in (0.05, 0.25, 0.5, 0.75, 0.95)) + (x0,)
    omega = max(hydraulic_frequency(plant, x) for x in probes)
    if dt_s is None:
        dt_s = min(2e-5, 0.1 / omega)
    physics = RigPhysics(phys=plant, syringe_area_m2=config.syringe_area_m2, dt_s=dt_s,
                         pressure_max_pa=min(13e5, 0.5 * min(bulk_moduli(plant))),
                         state=[x0, 0.0] + [start] * config.n_actuators)
    return physics


class LoadSwitch:
    """Hangs ``mass_kg`` on the pulley (a constant force in -x) when the host loop enters
    the phase ``at_phase``: the experiments attached the masses after the start.  Pass it as
    ``HostLoop(on_phase=...)``; ``rig`` is a :class:`~.pty_rig.RigEmulator` or an
    :class:`~.world.InProcessRig` (anything with ``set_load``)."""

    def __init__(self, rig, mass_kg: float, *, at_phase: str = "control"):
        if not (math.isfinite(mass_kg) and mass_kg >= 0):
            raise ValueError(f"load mass = {mass_kg!r} kg: expected a finite mass >= 0 kg")
        self.rig, self.mass_kg, self.at_phase = rig, float(mass_kg), at_phase
        self.applied_phase = None

    def __call__(self, phase: str) -> None:
        if phase == self.at_phase and self.applied_phase is None:
            self.rig.set_load(Load.hanging_mass(self.mass_kg))
            self.applied_phase = phase


def make_rig_emulator(config: RigConfig, *, mismatch: bool = True, factors: dict | None = None,
                      noise_std_mbar: float = 0.5, position_noise_m: float = 1e-5,
                      seed: int = 0, variant: str = "newer", **options):
    """A :class:`~.pty_rig.RigEmulator` (one pty per actuator + physics) for ``config``'s
    rig, each pump keyed by its actuator's name (``factors``: the mismatch, default
    :data:`MISMATCH`); the firmwares' ``max_steps`` and ``min_steps`` are the
    configuration's, ``options`` any other firmware options."""
    from .pty_rig import RigEmulator

    keys = config.actuator_names
    return RigEmulator(make_physics(config, mismatch=mismatch, factors=factors), keys,
                       steps_per_m=config.steps_per_m, noise_std_mbar=noise_std_mbar,
                       position_noise_m=position_noise_m, seed=seed, variant=variant,
                       max_steps=config.syringe.max_steps, min_steps=config.syringe.min_steps,
                       **options)


def make_in_process_rig(config: RigConfig, *, mismatch: bool = True,
                        factors: dict | None = None, noise_std_mbar: float = 0.5,
                        position_noise_m: float = 1e-5, seed: int = 0, variant: str = "newer",
                        **options):
    """An :class:`~.world.InProcessRig` (simulated time) for ``config``'s rig: the same
    firmware, transport and physics as :func:`make_rig_emulator`, faster than real time
    (``factors``: the mismatch, default :data:`MISMATCH`)."""
    from .world import InProcessRig

    keys = config.actuator_names
    return InProcessRig(make_physics(config, mismatch=mismatch, factors=factors), keys,
                        steps_per_m=config.steps_per_m, noise_std_mbar=noise_std_mbar,
                        position_noise_m=position_noise_m, seed=seed, variant=variant,
                        max_steps=config.syringe.max_steps,
                        min_steps=config.syringe.min_steps, **options)
