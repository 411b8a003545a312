"""The rig emulator's physics: eq. (7) driven by N syringe plungers (one per actuator of the
model; the paper's pair is N = 2), in real or faster time.

The plant is the compiled ``bp_plant`` integrated by fixed-step RK4 in C (the extension's
``integrate_plant``: ``bellowpair._bellowpair`` for the paper's pair, the model's own
extension otherwise, see :func:`plant_extension`) with the flows held constant over each
interval.  With water's bulk modulus the plant has a lightly damped hydraulic mode near
``omega_h = sqrt(sum_j Gamma0_j A_j^2/V_j / M)`` (about 1.6e4 rad/s for the paper's
parameters), which a controller cancels only where its model is exact; the step ``dt_s``
(default 5 us, ``omega_h dt ~ 0.08``) resolves it, and :func:`hydraulic_frequency` gives it
for any parameters.

Units: SI inside.  The edges are the sensors: :meth:`RigPhysics.pressure_abs_dmbar` gives
what an MS5803-14BA reports (absolute pressure, tenths of a mbar, quantised, with noise), and
:meth:`RigPhysics.position_m` what the tracker reports.

The plant's parameters are its own (:class:`~bellowpair.model.PhysicalParams` for the
paper's pair, :class:`~bellowpair.model.params.ModelParams` for another model file): give it
parameters other than the controller's to emulate model mismatch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from bellowpair import _bellowpair
from bellowpair.firmware_host.config import is_paper_model
from bellowpair.model import GAIN_PRESETS, Envelope, EnvelopeError, PhysicalParams, param_vector
from bellowpair.model.errors import ParameterError
from bellowpair.model.params import ModelParams
from bellowpair.model.plant import bulk_moduli
from bellowpair.model.validate import real

__all__ = ["Load", "RigPhysics", "hydraulic_frequency", "plant_extension", "plant_model",
           "G_M_PER_S2"]

G_M_PER_S2 = 9.80665


def _state_names(n: int) -> tuple:
    return ("x", "p") + tuple(f"P{j}" for j in range(1, n + 1))


def _state_units(n: int) -> tuple:
    return ("m", "kg*m/s") + ("Pa",) * n


@dataclass(frozen=True)
class Load:
    """External force on the payload, ``F = F_0 + F_x x + F_t tanh(F_v xdot)`` (N; in eq. (7)
    it acts in -x).

    Use :meth:`hanging_mass` for Section IV-B's masses on a pulley and :meth:`spring` for
    Section IV-A's springs.
    """

    F_0: float = 0.0
    F_x: float = 0.0
    F_t: float = 0.0
    F_v: float = 0.0
    doc: str = "no load"

    @classmethod
    def hanging_mass(cls, mass_kg: float) -> "Load":
        """A mass on a pulley: a constant force ``m g`` in -x."""
        real("Load.mass_kg", mass_kg, lambda v: v >= 0, ">= 0 kg")
        return cls(F_0=mass_kg * G_M_PER_S2, doc=f"{mass_kg * 1e3:g} g on a pulley")

    @classmethod
    def spring(cls, rate_n_per_m: float) -> "Load":
        """A spring ``F = k x`` (k > 0 compression, k < 0 tension, as F2/F3 of Fig. 2)."""
        return cls(F_x=rate_n_per_m, doc=f"spring {rate_n_per_m:g} N/m")

    @property
    def coefficients(self) -> tuple:
        return (self.F_0, self.F_x, self.F_t, self.F_v)


def plant_model(phys):
    """The model file of ``phys`` that the compiled layer is given: None for the paper's pair
    (a :class:`~bellowpair.model.PhysicalParams`, or a ModelParams of the paper's file: the
    installed extension), the ModelFile of any other :class:`ModelParams`."""
    if isinstance(phys, ModelParams) and not is_paper_model(phys.model):
        return phys.model
    return None


def plant_extension(model):
    """The extension module whose ``integrate_plant`` integrates ``model``'s plant:
    ``bellowpair._bellowpair`` for the paper's pair (``None``), else the model's own,
    built on demand (:func:`bellowpair.compiled.extension_for`: the first time, CasADi and a
    C compiler)."""
    if model is None:
        return _bellowpair
    from bellowpair.compiled import extension_for

    return extension_for(model)


def _geometry(phys, x: float) -> tuple:
    """``(M, V_1..V_N, A_1..A_N)`` of ``phys``' model at ``x``: the compiled geometry."""
    from bellowpair.compiled import Geometry

    return Geometry(phys, model=plant_model(phys)).eval(x)


def hydraulic_frequency(phys, x: float = 0.0) -> float:
    """``omega_h`` in rad/s at position ``x``: the fluid columns' stiffness over the mass,
    ``sqrt(sum_j Gamma0_j A_j^2/V_j / M)``, for ``phys`` of any model."""
    M, *VA = _geometry(phys, x)
    n = len(VA) // 2
    V, A = VA[:n], VA[n:]
    return math.sqrt(sum(g * a ** 2 / v for g, a, v in zip(bulk_moduli(phys), A, V)) / M)


@dataclass
class RigPhysics:
    """The actuators of a model with their syringes, one per actuator.

    Parameters
    ----------
    phys : PhysicalParams or ModelParams
        The plant's (true) parameters; its model (the paper's pair for a PhysicalParams)
        gives the number of actuators ``N``.
    syringe_area_m2 : float
        Cross-section ``S`` of each syringe, m^2 (ID 27 mm: 5.73e-4 m^2).
    load : Load
        External force.
    dt_s : float
        Integration step, s (must resolve the hydraulic mode: ``omega_h dt_s <= 0.2``).
    P_atm_pa : float
        Atmospheric pressure for the absolute sensor readings, Pa.
    pressure_max_pa : float
        Highest relative pressure the emulated rig survives, Pa (default 13 bar: the
        MS5803-14BA's 14 bar absolute).  This, not the model's ``|P| << Gamma0`` bound, is
        the rig's limit; it must stay below ``Gamma0``.
    state : list, optional
        ``[x, p, P1, ..., PN]`` (m, kg*m/s, Pa relative); default at rest at ``x = 0`` and
        the atmosphere.

    Notes
    -----
    With water (``Gamma0`` = 2e9 Pa) and the paper's volumes, one 2.5 um plunger step into a
    blocked actuator adds about 18 bar: a real rig's tubing and bellows add compliance, which
    an effective ``Gamma0`` (a plant parameter the controller's model may not share) emulates.

    Attributes
    ----------
    state : list
        ``[x, p, P1, ..., PN]`` (m, kg*m/s, Pa relative).
    t_s : float
        Simulated time, s.
    n_actuators : int
    model : ModelFile or None
        The model file whose compiled plant is integrated (None: the paper's pair).
    """

    phys: object = field(default_factory=PhysicalParams)
    syringe_area_m2: float = math.pi * (27e-3 / 2) ** 2
    load: Load = field(default_factory=Load)
    dt_s: float = 5e-6
    P_atm_pa: float = 1.01325e5
    pressure_max_pa: float = 13e5
    state: list | None = None
    t_s: float = 0.0

    def __post_init__(self):
        if not isinstance(self.phys, (PhysicalParams, ModelParams)):
            raise ParameterError("RigPhysics.phys", self.phys, "a PhysicalParams or a "
                                 "ModelParams")
        self.model = plant_model(self.phys)
        self.n_actuators = 2 if self.model is None else self.model.n_actuators
        if self.state is None:
            self.state = [0.0] * (2 + self.n_actuators)
        self.state = [float(v) for v in self.state]
        if len(self.state) != 2 + self.n_actuators:
            raise ParameterError("RigPhysics.state", self.state,
                                 f"{2 + self.n_actuators} values [x, p, P1..P{self.n_actuators}]")
        real("RigPhysics.syringe_area_m2", self.syringe_area_m2, lambda v: v > 0, "> 0 m^2")
        omega = hydraulic_frequency(self.phys, self.state[0])
        real("RigPhysics.dt_s", self.dt_s, lambda v: 0 < v <= 0.2 / omega,
             f"in (0, {0.2 / omega:.3g}] s (omega_h dt <= 0.2 with omega_h = {omega:.4g} rad/s)")
        self._params = param_vector(self.phys, GAIN_PRESETS["simulation"], self.model)
        gamma = min(bulk_moduli(self.phys))
        real("RigPhysics.pressure_max_pa", self.pressure_max_pa,
             lambda v: 0 < v < gamma, f"in (0, Gamma0 = {gamma!r}) Pa (the smallest bulk "
             "modulus)")
        env = Envelope.from_params(self.phys, pressure_ratio=self.pressure_max_pa / gamma)
        self._env = env
        self._bounds = (env.x.low, env.x.high, env.pressure.low, env.pressure.high)
        self._ext = plant_extension(self.model)

    def advance(self, duration_s: float, *plunger_velocities_mps: float) -> None:
        """Integrate ``duration_s`` with each plunger moving at constant velocity (m/s, one
        per actuator, in order): the flow into actuator j is ``U_j = S * v_j``.

        Raises
        ------
        EnvelopeError
            If the payload or a pressure leaves the validity envelope (the rig would hit
            its stroke end or over-pressure): the state is left where it was.
        """
        real("duration_s", duration_s, lambda v: v >= 0, ">= 0 s")
        if len(plunger_velocities_mps) != self.n_actuators:
            raise ValueError(f"{len(plunger_velocities_mps)} plunger velocities for "
                             f"{self.n_actuators} actuators")
        n = max(1, int(math.ceil(duration_s / self.dt_s - 1e-9))) if duration_s > 0 else 0
        if n == 0:
            return
        dt = duration_s / n
        S = self.syringe_area_m2
        U = tuple(S * v for v in plunger_velocities_mps)
        status, y, _done, bad, value = self._ext.integrate_plant(
            self._params, tuple(self.state), U, self.load.coefficients, dt, n, self._bounds)
        if status == 1:
            b = self._env.x if bad == 0 else self._env.pressure if bad >= 2 else \
                self._env.bound("finite")
            raise EnvelopeError(_state_names(self.n_actuators)[bad], value, b.low, b.high,
                                _state_units(self.n_actuators)[bad], b.low_closed,
                                b.high_closed)
        if status != 0:
            raise RuntimeError(f"plant integration failed (status {status}) at t = "
                               f"{self.t_s:.6g} s, state {self.state}")
        self.state = list(y)
        self.t_s += duration_s

    def pressure_abs_dmbar(self, j: int, rng=None, noise_std_mbar: float = 0.0) -> int:
        """Actuator ``j``'s (1 .. N) pressure as the sensor reports it: absolute, in tenths
        of a mbar, quantised to 0.1 mbar, with Gaussian noise; clamped at 0 as the firmware
        does."""
        if not (isinstance(j, int) and 1 <= j <= self.n_actuators):
            raise ValueError(f"actuator j = {j!r}: expected 1 .. {self.n_actuators}")
        p_mbar = (self.state[1 + j] + self.P_atm_pa) / 100.0
        if noise_std_mbar > 0 and rng is not None:
            p_mbar += rng.normal(0.0, noise_std_mbar)
        return max(0, int(round(p_mbar * 10.0)))

    def position_m(self, rng=None, noise_std_m: float = 0.0) -> float:
        """The payload position as the tracker reports it, m."""
        x = self.state[0]
        if noise_std_m > 0 and rng is not None:
            x += rng.normal(0.0, noise_std_m)
        return x
