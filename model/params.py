"""Physical parameters and tuning gains: frozen, typed, validated at construction.

Defaults are the paper's Section IV-A values (SI units throughout).  The runtime parameter
vector of the generated C functions is laid out by :data:`PARAM_LAYOUT`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import InitVar, KW_ONLY, dataclass, fields
from types import SimpleNamespace

from .errors import ParameterError
from .validate import real

__all__ = [
    "PhysicalParams",
    "ModelParams",
    "param_layout",
    "model_values",
    "Gains",
    "GAIN_PRESETS",
    "PARAM_LAYOUT",
    "param_vector",
    "symbolic_params",
    "K0_of",
    "GAIN_NAMES",
    "GAIN_UNITS",
    "gains_table",
]

_L0_PAPER = 30e-3


def K0_of(prm):
    """Volume scaling factor of eq. (3), from Section IV-A: ``K0 = k0 L0^2/n_L (d_c/3 + D_s/2)``.

    Evaluates on floats and on symbols alike.  With the paper's values it is 2.835e-6 m^3
    (the paper rounds it to 2.8e-6).
    """
    return prm.k0 * prm.L0 ** 2 / prm.n_L * (prm.d_c / 3 + prm.D_s / 2)


@dataclass(frozen=True)
class PhysicalParams:
    """Physical parameters of the antagonistic pair (Section II, values of Section IV-A).

    Parameters
    ----------
    Gamma0 : float
        Isothermal bulk modulus of the fluid, Pa.
    rho : float
        Fluid density, kg/m^3.
    R : float
        Damping of the transmission, N*s/m.
    m : float
        Payload mass, kg.
    L0 : float
        Length of the empty actuator, m.
    V0 : float
        Dead volume of each actuator, m^3.
    n_L : float
        Number of pouches per actuator (dimensionless).
    D_s, d_c : float
        Actuator geometry of eq. (2), m.
    k0 : float
        Scaling factor of eq. (2) (dimensionless); Section IV-A uses 1.05.
    x0 : float
        Initial contraction of actuator 2 (x = 0 there), m.  Paper: L0/8.
    x_M : float
        Maximum contraction of the actuators, m.  Paper: L0/4.
    P_atm : float
        Atmospheric pressure, Pa: relative pressures cannot go below -P_atm.
    name : str, keyword only
        What errors call the parameters (not stored): ``"PhysicalParams"`` (the default)
        names ``PhysicalParams.R``; a rig file's loader passes ``"model"``.
    """

    Gamma0: float = 2e9
    rho: float = 1e3
    R: float = 5.0
    m: float = 0.25
    L0: float = _L0_PAPER
    V0: float = 1e-7
    n_L: float = 3.0
    D_s: float = 12e-3
    d_c: float = 9e-3
    k0: float = 1.05
    x0: float = _L0_PAPER / 8
    x_M: float = _L0_PAPER / 4
    P_atm: float = 1e5
    _: KW_ONLY
    name: InitVar[str] = "PhysicalParams"

    def __post_init__(self, name: str):
        positive = {
            "Gamma0": "Pa", "rho": "kg/m^3", "m": "kg", "L0": "m", "V0": "m^3",
            "n_L": "", "D_s": "m", "d_c": "m", "k0": "", "x_M": "m", "P_atm": "Pa",
        }
        for field, unit in positive.items():
            value = getattr(self, field)
            real(f"{name}.{field}", value, lambda v: v > 0, f"> 0 {unit}".rstrip())
        # R = 0 is a legitimate (frictionless) model; the stability conditions then fail,
        # which is for the verifier to report, not for the constructor to forbid.
        real(f"{name}.R", self.R, lambda v: v >= 0, ">= 0 N*s/m")
        # Eq. (3) needs 0 < x + x0 < x_M for both square roots, so x0 must lie inside (0, x_M).
        real(f"{name}.x0", self.x0, lambda v: 0 < v < self.x_M, f"0 < x0 < x_M = {self.x_M!r} m")
        # dV/ds of eq. (3) vanishes at s = 4 L0/9; beyond it A_j changes sign and the control
        # law (which divides by A_j) breaks down.
        if not self.x_M < 4 * self.L0 / 9:
            raise ParameterError(f"{name}.x_M", self.x_M, f"x_M < 4*L0/9 = {4 * self.L0 / 9!r} "
                                 "m (A_j = dV_j/dx must keep its sign)")

    @property
    def K0(self) -> float:
        """Volume scaling factor of eq. (3), m^3 (see :func:`K0_of`)."""
        return K0_of(self)

    def replace(self, *, name: str = "PhysicalParams", **changes) -> "PhysicalParams":
        """A copy with some fields changed (validated again; errors call them ``name.FIELD``)."""
        return dataclasses.replace(self, name=name, **changes)


@dataclass(frozen=True)
class Gains:
    """Tuning gains of the observer (9) and the energy-shaping law (14)-(16).

    Parameters
    ----------
    k_p : float
        Stiffness of the desired potential energy ``Omega_d = k_p (x* - x)^2 / 2``, N/m.
    k_m : float
        Ratio of desired to physical mass, ``M_d = k_m M`` (dimensionless).
    k_i : float
        Damping injected on the pressures, 1/s.
    alpha : float
        Observer gain, 1/s.

    Notes
    -----
    Whether a set of gains makes the closed loop stable (Proposition 2) depends on the
    physical parameters too; that is checked by the verifier, not here.
    """

    k_p: float
    k_m: float
    k_i: float
    alpha: float

    def __post_init__(self):
        for name in GAIN_NAMES:
            value = getattr(self, name)
            real(f"Gains.{name}", value, lambda v: v > 0, f"> 0{_unit(name)}")

    @classmethod
    def preset(cls, name: str) -> "Gains":
        """A named preset: ``"simulation"`` or ``"experiment"`` (Section IV)."""
        try:
            return GAIN_PRESETS[name]
        except KeyError:
            raise ParameterError("gains preset", name,
                                 f"one of {sorted(GAIN_PRESETS)}") from None

    def replace(self, **changes) -> "Gains":
        """A copy with some gains changed (validated again)."""
        return dataclasses.replace(self, **changes)


#: The gains, in the order of :class:`Gains`' fields, and their units.
GAIN_NAMES = ("k_p", "k_m", "k_i", "alpha")
GAIN_UNITS = {"k_p": "N/m", "k_m": "1", "k_i": "1/s", "alpha": "1/s"}


def _unit(gain: str) -> str:
    return "" if GAIN_UNITS[gain] == "1" else f" {GAIN_UNITS[gain]}"


GAIN_PRESETS = {
    # Section IV-A, "for illustrative purposes".
    "simulation": Gains(k_p=1.0, k_m=2.0, k_i=10.0, alpha=10.0),
    # Section IV-B, the experiments.
    "experiment": Gains(k_p=4.0, k_m=4.0, k_i=10.0, alpha=10.0),
}


def gains_table(name: str, value) -> tuple:
    """Read a gains table (a rig file's ``control.gains``, a ``--gains-file``'s ``[gains]``).

    The one format: a preset's name (``"experiment"``), or a table with ``preset = "..."``
    and/or any of ``k_p, k_m, k_i, alpha`` (each a finite real number > 0).

    Parameters
    ----------
    name : str
        The table's dotted name in errors (``"control.gains"``); a key is ``name.KEY``.
    value
        The table as read (a ``str`` or a ``dict``).

    Returns
    -------
    preset : str or None
        The preset the table names, if any.
    changes : dict
        ``{gain: float}``, the gains the table gives (what to change in the preset).

    Raises
    ------
    ParameterError
        Not a preset name or a table, an unknown key (the known keys listed), an unknown
        preset, a gain that is not a finite real number > 0.
    """
    keys = ("preset",) + GAIN_NAMES
    presets = ", ".join(sorted(GAIN_PRESETS))
    if isinstance(value, str):
        value = {"preset": value}
        where = name
    elif isinstance(value, dict):
        where = f"{name}.preset"
    else:
        raise ParameterError(name, value, f"a preset name ({presets}) or a table of "
                             f"{', '.join(GAIN_NAMES)}")
    for key, v in value.items():
        if key not in keys:
            raise ParameterError(f"{name}.{key}", v, f"a key of a gains table: "
                                 f"{', '.join(keys)} (unknown key {key!r})")
    preset = value.get("preset")
    if preset is not None and (not isinstance(preset, str) or preset not in GAIN_PRESETS):
        raise ParameterError(where, preset, f"a preset: one of {presets}")
    changes = {key: real(f"{name}.{key}", value[key], lambda v: v > 0, f"> 0{_unit(key)}")
               for key in GAIN_NAMES if key in value}
    return preset, changes

# The runtime parameter vector of every generated function that takes ``params``:
# (name, unit, owner).  Order is part of the C interface (recorded in generated/manifest.json).
PARAM_LAYOUT = tuple(
    [(f.name, unit, "model") for f, unit in zip(
        [f for f in fields(PhysicalParams) if f.name != "P_atm"],
        ["Pa", "kg/m^3", "N*s/m", "kg", "m", "m^3", "1", "m", "m", "1", "m", "m"],
    )]
    + [("k_p", "N/m", "Gains"), ("k_m", "1", "Gains"), ("k_i", "1/s", "Gains"),
       ("alpha", "1/s", "Gains")]
)


def param_layout(model=None) -> tuple:
    """The runtime parameter vector of a model's generated functions: ``(name, unit, owner)``
    for each of the model file's ``[parameters]`` in the file's order (owner ``"model"``),
    then the gains (owner ``"Gains"``).  ``model``: a :class:`~.modelfile.ModelFile`, or
    ``None`` for the paper's (:data:`PARAM_LAYOUT`, which this equals; tested)."""
    if model is None:
        return PARAM_LAYOUT
    return (tuple((name, model.unit(name), "model") for name in model.parameters)
            + tuple((name, GAIN_UNITS[name], "Gains") for name in GAIN_NAMES))


def model_values(phys, model=None) -> dict:
    """``{parameter: float}`` of a model's parameters from ``phys``: a
    :class:`PhysicalParams` (the paper's pair), a :class:`ModelParams` or a mapping."""
    names = [n for n, _u, owner in param_layout(model) if owner != "Gains"]
    if isinstance(phys, ModelParams):
        phys = phys.values
    if isinstance(phys, dict):
        missing = [n for n in names if n not in phys]
        if missing:
            raise ParameterError("model parameters", sorted(phys),
                                 f"values of {', '.join(missing)} too")
        return {n: float(phys[n]) for n in names}
    return {n: float(getattr(phys, n)) for n in names}


def param_vector(phys, gains: Gains, model=None) -> tuple:
    """The runtime parameter vector, in the order of :func:`param_layout` of ``model``."""
    values = model_values(phys, model)
    return tuple(float(values[name]) if owner != "Gains" else float(getattr(gains, name))
                 for name, _unit, owner in param_layout(model))


class ModelParams:
    """The parameter values of any model file: the file's, some of them replaced.

    The model's counterpart of :class:`PhysicalParams` (which is the paper's pair's, typed):
    attribute access by parameter name (``prm.Gamma0``), plus ``P_atm`` (Pa, 1e5 unless the
    file has a parameter ``P_atm``), and the model it belongs to.

    Parameters
    ----------
    model : ModelFile
    name : str, keyword only
        What errors call the parameters (``"model"`` in a rig file).
    **changes : float
        Values replacing the file's (each a parameter of the file).

    Raises
    ------
    ParameterError
        An unknown parameter, a value that is not a finite number, ``Gamma0, rho, m`` or an
        actuator's bulk modulus not > 0, ``R`` < 0, or values at which the model file's checks fail (an empty axis, a
        volume not > 0 or an area that vanishes on it: :meth:`ModelFile.check_values`).
    """

    _POSITIVE = {"Gamma0": "Pa", "rho": "kg/m^3", "m": "kg", "P_atm": "Pa"}

    def __init__(self, model, *, name: str = "model", **changes):
        values = dict(model.parameters)
        for key, value in changes.items():
            if key not in values:
                raise ParameterError(f"{name}.{key}", value, f"a parameter of "
                                     f"{model.name}: one of {', '.join(values)}")
            values[key] = real(f"{name}.{key}", value, None, "a finite number (SI)")
        positive = dict(self._POSITIVE, **{k: "Pa" for k in model.bulk_moduli})
        for key, unit in positive.items():
            if key in values:
                real(f"{name}.{key}", values[key], lambda v: v > 0, f"> 0 {unit}")
        real(f"{name}.R", values["R"], lambda v: v >= 0, ">= 0 N*s/m")
        changed = {k: v for k, v in values.items() if v != model.parameters[k]}
        if changed:
            shown = ", ".join(f"{k} = {v!r}" for k, v in changed.items())
            model.check_values(changed, f"{name} ({model.name} with {shown})")
        object.__setattr__(self, "model", model)
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "_name", name)

    def __getattr__(self, key):
        values = self.__dict__.get("values", {})
        if key in values:
            return values[key]
        if key == "P_atm":
            return 1e5
        raise AttributeError(key)

    def __setattr__(self, key, value):
        raise AttributeError("ModelParams is immutable: use replace()")

    def __eq__(self, other):
        return (isinstance(other, ModelParams) and other.model.sha256 == self.model.sha256
                and other.values == self.values)

    def __hash__(self):
        return hash((self.model.sha256, tuple(sorted(self.values.items()))))

    def __repr__(self):
        return f"ModelParams({self.model.name}, {self.values!r})"

    def replace(self, *, name: str | None = None, **changes) -> "ModelParams":
        """A copy with some parameters changed (validated again)."""
        base = {k: v for k, v in self.values.items() if v != self.model.parameters[k]}
        return ModelParams(self.model, name=name or self._name, **dict(base, **changes))


def symbolic_params(be, vector=None, model=None):
    """Symbols for every entry of :func:`param_layout` of ``model``, as one namespace.

    Parameters
    ----------
    be : Backend
    vector : optional
        For CasADi, an ``SX`` column of length ``len(param_layout(model))`` whose entries
        become the parameters; by default each parameter is its own symbol.
    model : ModelFile, optional
        The model (default: the paper's); the namespace carries it as ``prm.model``, which
        is how :mod:`.plant` finds the volumes.

    Returns
    -------
    prm : SimpleNamespace
        Attributes named as the model's parameters and the gains, and ``model``.
    """
    prm = SimpleNamespace()
    for i, (name, _unit, _owner) in enumerate(param_layout(model)):
        setattr(prm, name, vector[i] if vector is not None else be.sym(name, positive=True))
    prm.model = model
    return prm
