"""The honest baseline (issue 13, item 4): a PID on the position error, mapped to antagonistic
plunger moves, for any model of ``N >= 1`` actuators.

What it is
----------
The first controller a practitioner would try: a PID on ``e = x* - x`` whose output ``u`` is
turned into plunger moves.  Nothing of the energy-shaping law, the observer or the pressures
is used; the model enters only through the *directions* the plungers move in.

``u`` [m] is a commanded *nominal payload displacement* from the start: the plungers sit on
the model's consistent plunger path (the calibration sweep's ``"position"`` path,
:mod:`~bellowpair.firmware_host.sweep`),

    p_j(u) = p_j0 + (V_j(x_0 + u) - V_j(x_0)) / S,     dp_j/du = A_j(x_0 + u) / S,

with ``x_0``, ``p_j0`` the payload's position and the plungers' targets at the first control
cycle, ``V_j`` the model's volumes and ``A_j = dV_j/dx`` its areas (the compiled
``Geometry``), ``S`` the bore.  So every actuator's force contribution has the sign needed:
for ``du > 0`` an actuator that pushes +x (``A_j > 0``) is filled and one that pushes -x
(``A_j < 0``) is emptied, in the proportions that move the fluid without compressing it
against the other actuators.  The paper's pair: plunger 2 advances and plunger 1 retracts
(``A1 < 0 < A2``); three pistons on one axis: ``AAA`` and ``BBB`` advance, ``CCC`` retracts.
With the payload free and the fluid unloaded, ``x`` follows ``u`` statically one to one, so
``k_p`` is dimensionless.  The controller returns the plunger targets themselves (the loop's
Remark 2 mapping and ``k_U`` are not used): a position-form PID on the plunger path, memoryless
in ``u``, so nothing the loop rounds or clamps in one cycle accumulates.  (An incremental
mapping, ``dp_j = (A_j(x)/S) du`` at the *measured* ``x``, was tried first: where ``x`` and
``du`` are correlated, as in a relay experiment, it ratchets fluid into both actuators, ~3
steps per relay period on the emulated pair.)

The law (position form, one cycle of period ``dt``)::

    P = k_p e                    e = x* - x                      [m]
    D = -k_d xdot                derivative on the filtered position (the loop's
                                 differentiator, ``filters.velocity_cutoff_hz``), not on the
                                 error: a setpoint step gives no derivative kick
    I = I + k_i e dt             but only as far as the command stays admissible on the
                                 side e pushes towards (conditional integration, "clamping")
    u = clip(P + I + D, the admissible range this cycle)

Gains carry their units in their names: ``k_p_m_per_m`` [m of ``u`` per m of error],
``k_i_per_s`` [1/s], ``k_d_s`` [s].

The actuators' limits (anti-windup)
-----------------------------------
The admissible ``u`` of a cycle is the intersection of

- the *plunger range*: every target ``p_j(u)`` inside the syringe's ``[min_steps,
  max_steps]`` (``[syringe]``), and ``x_0 + u`` inside the stroke: ``[u_min, u_max]``;
- the *flow limit*: no plunger moves more than the board really moves in one cycle
  (``firmware.max_move_steps`` of the loop's period: 62 steps per tick, 0.155 mm at 400
  steps/mm; as a flow, ``S * 62 steps * tick_hz``), the same limit the loop clamps its
  targets to, so the targets this controller computes are the ones that are sent.

Anti-windup is conditional integration against that range: in a cycle whose command would
leave the admissible range on the side the error pushes towards, the integral advances only
up to the value that puts the command on the range's edge (and not at all if it is already
beyond it: a stored value is kept, not forced back); in addition the integral term itself is
clamped to the plunger range (it never holds more than the command that puts a plunger at an
end of its travel).  So under a sustained saturation (a setpoint the plungers cannot reach, a
blocked payload) the integral stays bounded, and it recovers as soon as the error changes
sign.  ``pid_saturated`` logs every cycle in which either limit acted.

Tuning
------
:mod:`~bellowpair.firmware_host.pid_tuning`: a relay-feedback experiment (Astrom-Hagglund)
through the same host loop and the same mapping, its ultimate gain and period, and a stated
rule (Tyreus-Luyben by default); the result is a JSON file
(:class:`PIDTuning`) which :meth:`PIDController.load` reads.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path

from bellowpair.files import read_json, write_atomic
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

from .controllers import ControlInput, ControlOutput, LoopController, implied_flow

__all__ = ["PIDGains", "PlungerMapping", "PIDController", "PIDTuning", "TUNING_FORMAT",
           "TUNING_FORMAT_VERSION", "TUNING_UNITS", "rig_fingerprint"]

#: The ``format`` tag and version of a saved tuning.
TUNING_FORMAT = "bellowpair.pid_tuning"
TUNING_FORMAT_VERSION = 1
#: The units of a saved tuning's gains (a file in other units is refused).
TUNING_UNITS = {
    "k_p_m_per_m": "m of command u (nominal payload displacement) per m of position error",
    "k_i_per_s": "1/s (integral gain: m of u per m of error per s)",
    "k_d_s": "s (derivative gain on the filtered velocity: m of u per m/s)",
}
_GAIN_NAMES = tuple(TUNING_UNITS)


def _finite_json(name: str, value):
    try:
        return json.loads(json.dumps(value, allow_nan=False, sort_keys=True))
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, value, f"JSON-serialisable data with finite numbers "
                             f"({exc})") from None


@dataclass(frozen=True)
class PIDGains:
    """The PID's gains, units in the names.

    Attributes
    ----------
    k_p_m_per_m : float
        Proportional gain [m of ``u`` per m of error], > 0.
    k_i_per_s : float
        Integral gain [1/s], >= 0 (0: no integral action).
    k_d_s : float
        Derivative gain on the filtered velocity [s], >= 0.
    """

    k_p_m_per_m: float
    k_i_per_s: float = 0.0
    k_d_s: float = 0.0

    def __post_init__(self):
        for name, ok, allowed in (("k_p_m_per_m", lambda v: v > 0, "> 0 m/m"),
                                  ("k_i_per_s", lambda v: v >= 0, ">= 0 1/s"),
                                  ("k_d_s", lambda v: v >= 0, ">= 0 s")):
            object.__setattr__(self, name, real(f"PID gain {name}", getattr(self, name), ok,
                                                allowed))

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def rig_fingerprint(config) -> dict:
    """What a PID tuning depends on, of a rig configuration (JSON-ready), and its sha256:
    the model (file sha256, parameters), the syringe, the loop's rate, the velocity filter
    and the board's move per tick.  (Not the ports, the safety limits, the setpoint or the
    energy-shaping gains: those do not change the loop a PID sees.)

    Returns
    -------
    dict
        ``{"sha256": ..., "content": {...}}``.
    """
    full = config.as_dict()
    content = {
        "model": full["model"],
        "model_file_sha256": config.model.sha256,
        "actuators": list(config.actuator_names),
        "syringe": full["syringe"],
        "sample_rate_hz": config.control.sample_rate_hz,
        "velocity_cutoff_hz": config.filters.velocity_cutoff_hz,
        "tick_hz": config.firmware.tick_hz,
        "steps_per_tick": config.firmware.steps_per_tick,
    }
    content = _finite_json("rig fingerprint", content)
    text = json.dumps(content, sort_keys=True, separators=(",", ":"))
    return {"sha256": hashlib.sha256(text.encode("utf-8")).hexdigest(), "content": content}


# ============================================================================ the mapping


class PlungerMapping:
    """From the command ``u`` [m, a nominal payload displacement from the start] to plunger
    targets along the model's consistent plunger path,

        p_j(u) = p_j0 + (V_j(x_0 + u) - V_j(x_0)) / S,

    where ``x_0`` and ``p_j0`` are the payload's position and the plungers' targets at the
    first control cycle (:meth:`start`), ``V_j`` the model's volumes (the compiled
    ``Geometry``) and ``S`` the bore.  Each plunger moves with the sign of its area ``A_j =
    dV_j/dx`` (one sign on the whole axis, the model file guarantees it): ``dp_j/du = A_j(x_0
    + u) / S``.  Position form: the targets are a function of ``u`` alone, so whatever the
    loop rounds or clamps in one cycle does not accumulate.

    Parameters
    ----------
    config : RigConfig
        The rig: its model (:attr:`~bellowpair.firmware_host.config.RigConfig.compiled_model`),
        its syringe (bore, steps per metre, ``min_steps``/``max_steps``) and its board's move
        per cycle (``firmware.max_move_steps`` of the loop's period).

    Attributes
    ----------
    n_actuators : int
    p_min_m, p_max_m : float
        The plunger range [m from step zero].
    max_move_m : float
        The most a plunger moves in one cycle [m].
    u_min_m, u_max_m : float
        The command range [m] after :meth:`start`: every plunger inside its range and
        ``x_0 + u`` inside the stroke.
    """

    def __init__(self, config):
        from bellowpair.compiled import Geometry

        self.config = config
        self.model = config.model
        self.n_actuators = config.n_actuators
        self._geometry = Geometry(config.phys, envelope=config.envelope,
                                  model=config.compiled_model)
        stroke = config.envelope.x
        margin = 1e-6 * (stroke.high - stroke.low)  # the stroke is open
        self.x_low_m, self.x_high_m = stroke.low + margin, stroke.high - margin
        self.syringe_area_m2 = config.syringe_area_m2
        spm = config.steps_per_m
        self.p_min_m = config.syringe.min_steps / spm
        self.p_max_m = config.syringe.max_steps / spm
        self.max_move_m = config.firmware.max_move_steps(config.sample_period_s) / spm
        self.period_s = config.sample_period_s
        start = config.syringe.start_steps / spm
        self.start(0.5 * (self.x_low_m + self.x_high_m) if not
                   self.x_low_m < 0.0 < self.x_high_m else 0.0,
                   (start,) * self.n_actuators)

    def __repr__(self) -> str:
        return (f"PlungerMapping({self.model.name}, N={self.n_actuators}, plungers in "
                f"[{self.p_min_m!r}, {self.p_max_m!r}] m, <= {self.max_move_m!r} m/cycle)")

    def _eval(self, x_m: float) -> tuple:
        """``(V_1..V_N, A_1..A_N)`` at ``x`` (clipped into the open stroke)."""
        x = min(max(float(x_m), self.x_low_m), self.x_high_m)
        out = self._geometry.eval(x)
        n = self.n_actuators
        return out[1:1 + n], out[1 + n:1 + 2 * n]

    def start(self, x0_m: float, plungers_m) -> None:
        """Anchor the path at the payload's position ``x0_m`` [m] and the plungers' targets
        ``plungers_m`` [m from step zero]; compute the command range."""
        plungers_m = tuple(float(p) for p in plungers_m)
        if len(plungers_m) != self.n_actuators:
            raise ParameterError("plunger positions", plungers_m,
                                 f"{self.n_actuators} (one per actuator)")
        self.x0_m = min(max(float(x0_m), self.x_low_m), self.x_high_m)
        self.p0_m = plungers_m
        self._V0 = self._eval(self.x0_m)[0]
        lo, hi = self.x_low_m - self.x0_m, self.x_high_m - self.x0_m
        # Each q_j(u) is monotone: the range of u keeping p_j in [p_min, p_max] is an
        # interval, found by bisection on the stroke.
        for j in range(self.n_actuators):
            lo = max(lo, self._limit(j, lo, 0.0, below=True))
            hi = min(hi, self._limit(j, 0.0, hi, below=False))
        self.u_min_m, self.u_max_m = min(lo, 0.0), max(hi, 0.0)

    def _inside(self, j: int, u: float) -> bool:
        V = self._eval(self.x0_m + u)[0][j]
        p = self.p0_m[j] + (V - self._V0[j]) / self.syringe_area_m2
        return self.p_min_m <= p <= self.p_max_m

    def _limit(self, j: int, a: float, b: float, *, below: bool) -> float:
        """The end of plunger ``j``'s admissible ``u`` in ``[a, b]`` (``below``: the lower
        end, searching ``[a, 0]``; else the upper one, in ``[0, b]``)."""
        if below:
            if self._inside(j, a):
                return a
            out, inside = a, 0.0  # p_j(a) outside, p_j(0) inside (or at the start)
        else:
            if self._inside(j, b):
                return b
            inside, out = 0.0, b
        for _ in range(60):
            mid = 0.5 * (out + inside)
            if self._inside(j, mid):
                inside = mid
            else:
                out = mid
        return inside

    def targets(self, u_m: float) -> tuple:
        """``p_j(u)`` [m from step zero], each clipped to the plunger range."""
        V = self._eval(self.x0_m + u_m)[0]
        S = self.syringe_area_m2
        return tuple(min(max(p0 + (v - v0) / S, self.p_min_m), self.p_max_m)
                     for p0, v, v0 in zip(self.p0_m, V, self._V0))

    def directions(self, u_m: float = 0.0) -> tuple:
        """``dp_j/du = A_j(x_0 + u) / S`` [m of plunger per m of ``u``]."""
        return tuple(a / self.syringe_area_m2 for a in self._eval(self.x0_m + u_m)[1])

    def signs(self, u_m: float = 0.0) -> tuple:
        """The sign (+1 / -1) each plunger moves in for ``du > 0``: the signs of the areas
        (+1: the actuator pushes +x and is filled; -1: it pushes -x and is emptied)."""
        return tuple((d > 0) - (d < 0) for d in self.directions(u_m))

    def step_range(self, u_m: float) -> tuple:
        """``(du_min, du_max)`` [m]: the largest steps down and up from ``u`` that move no
        plunger more than :attr:`max_move_m` (the flow limit), exactly: each plunger's
        travel is monotone in ``du``, so its end is found by bisection from the local
        slopes' estimate."""
        slope = max(abs(d) for d in self.directions(u_m))
        if slope == 0.0:
            return -math.inf, math.inf
        now = self.targets(u_m)

        def fits(du):
            return all(abs(p - q) <= self.max_move_m for p, q in
                       zip(self.targets(u_m + du), now))

        out = []
        for sign in (-1.0, 1.0):
            guess = self.max_move_m / slope
            if fits(sign * guess):
                out.append(sign * guess)  # the slopes only fall that way: good enough
                continue
            inside, outside = 0.0, guess
            for _ in range(40):
                mid = 0.5 * (inside + outside)
                if fits(sign * mid):
                    inside = mid
                else:
                    outside = mid
            out.append(sign * inside)
        return out[0], out[1]

    @property
    def flow_limit_m3ps(self) -> float:
        """The flow limit, as a flow into one actuator [m^3/s]: the board's move per cycle
        through the bore, per period."""
        return self.syringe_area_m2 * self.max_move_m / self.period_s


# ============================================================================ the tuning file


@dataclass(frozen=True)
class PIDTuning:
    """A saved PID tuning: its gains, how they were found, and for which rig.

    Attributes
    ----------
    gains : PIDGains
    method : dict
        How: ``{"experiment": "relay feedback (Astrom-Hagglund)", "rule": ..., ...}``.
    relay : dict
        What the experiment measured (``K_u_m_per_m``, ``T_u_s``, ...).
    provenance : dict
        The rig (``rig_sha256``: :func:`rig_fingerprint`; ``config_source``,
        ``config_file_sha256``), the model (name, sha256, ``N``), the relay's log and its
        sha256, the load, the time and version.
    """

    gains: PIDGains
    method: dict
    relay: dict
    provenance: dict

    def to_dict(self) -> dict:
        return {"format": TUNING_FORMAT, "format_version": TUNING_FORMAT_VERSION,
                "units": dict(TUNING_UNITS), "gains": self.gains.as_dict(),
                "method": _finite_json("PIDTuning.method", self.method),
                "relay": _finite_json("PIDTuning.relay", self.relay),
                "provenance": _finite_json("PIDTuning.provenance", self.provenance)}

    def save(self, path) -> Path:
        """Write it as JSON, atomically (sorted keys, one trailing newline)."""
        return write_atomic(path, json.dumps(self.to_dict(), indent=2, sort_keys=True,
                                             allow_nan=False) + "\n")

    @classmethod
    def load(cls, path, config=None) -> "PIDTuning":
        """Read and check a tuning written by :meth:`save`.

        Parameters
        ----------
        path : str or Path
        config : RigConfig, optional
            The rig it is to run on: a tuning made on another model, or on a rig whose
            :func:`rig_fingerprint` differs (another syringe, loop rate, velocity filter or
            board), is refused.

        Raises
        ------
        ParameterError
            One line naming the file and the key: unreadable, not JSON, another format or
            version, other units, bad gains, another rig.
        """
        path = Path(path)
        data = read_json(path, "PID tuning", ParameterError)

        def err(key, value, allowed):
            return ParameterError(f"{path}: {key}", value, allowed)

        keys = ("format", "format_version", "units", "gains", "method", "relay",
                "provenance")
        if not isinstance(data, dict):
            raise err("(top level)", type(data).__name__, "a JSON object")
        for key in data:
            if key not in keys:
                raise err(key, data[key], f"one of the keys {', '.join(keys)}")
        for key in keys:
            if key not in data:
                raise err(key, None, "a value (required key missing)")
        if data["format"] != TUNING_FORMAT:
            raise err("format", data["format"], repr(TUNING_FORMAT))
        if data["format_version"] != TUNING_FORMAT_VERSION or isinstance(
                data["format_version"], bool):
            raise err("format_version", data["format_version"], str(TUNING_FORMAT_VERSION))
        if data["units"] != TUNING_UNITS:
            raise err("units", data["units"], f"exactly {TUNING_UNITS!r}")
        gains = data["gains"]
        if not isinstance(gains, dict) or sorted(gains) != sorted(_GAIN_NAMES):
            raise err("gains", gains, f"an object with exactly {', '.join(_GAIN_NAMES)}")
        for key in ("method", "relay", "provenance"):
            if not isinstance(data[key], dict):
                raise err(key, data[key], "an object")
        try:
            pid_gains = PIDGains(**gains)
        except ParameterError as exc:
            raise err("gains", gains, str(exc)) from None
        tuning = cls(pid_gains, data["method"], data["relay"], data["provenance"])
        if config is not None:
            tuning.check_rig(config, what=f"PID tuning {path}")
        return tuning

    def check_rig(self, config, *, what: str = "PID tuning") -> None:
        """Refuse, in one line naming both, a rig of another model or another
        :func:`rig_fingerprint` than the tuning's."""
        prov = self.provenance
        model = prov.get("model") or {}
        if model.get("sha256") != config.model.sha256:
            raise ParameterError(
                f"{what} model", f"{model.get('name')} (sha256 "
                f"{str(model.get('sha256'))[:12]}...)",
                f"the rig's model {config.model.name} (sha256 {config.model.sha256[:12]}...): "
                "a tuning holds only on the rig it was measured on; tune this rig "
                "(bellowpair pid-tune)")
        mine = rig_fingerprint(config)
        if prov.get("rig_sha256") != mine["sha256"]:
            theirs = prov.get("rig") or {}
            changed = sorted(k for k in set(theirs) | set(mine["content"])
                             if theirs.get(k) != mine["content"].get(k)) or ["(unknown)"]
            raise ParameterError(
                f"{what} rig", f"rig sha256 {str(prov.get('rig_sha256'))[:12]}...",
                f"this rig's {mine['sha256'][:12]}... (differs in {', '.join(changed)}): "
                "the gains were measured with another syringe, loop rate, velocity filter or "
                "board; tune this rig (bellowpair pid-tune)")


# ============================================================================ the controller


class PIDController(LoopController):
    """A :class:`~.controllers.LoopController`: the PID of the module docstring, returning
    plunger targets directly (position-form PID on the commanded displacement; the loop's
    stepper mapping and ``k_U`` are not used).

    Parameters
    ----------
    config : RigConfig
        The rig (its model's areas, its syringe and board: :class:`PlungerMapping`).
    gains : PIDGains
    tuning : dict, optional
        How the gains were found (for the log's metadata; :meth:`load` gives the tuning
        file's method, relay result and provenance).  None: "given, not tuned".

    Attributes
    ----------
    name : str
        ``"pid"``.
    n_actuators : int
        The rig's.
    integral_m, u_m : float
        The integral term and the applied command [m].
    saturated_cycles : int
        Cycles whose command was limited.
    """

    name = "pid"
    log_columns = (
        ("pid_P_m", "m (proportional term of the command u: k_p (x* - x))"),
        ("pid_I_m", "m (integral term of the command u, after anti-windup)"),
        ("pid_D_m", "m (derivative term of the command u: -k_d xdot, filtered)"),
        ("pid_u_m", "m (the applied command u: nominal payload displacement from the start)"),
        ("pid_saturated", "1 if the command was limited by the plunger range or the flow "
                          "limit"),
    )

    def __init__(self, config, gains: PIDGains, *, tuning: dict | None = None):
        if not isinstance(gains, PIDGains):
            raise ParameterError("gains", gains, "a PIDGains (k_p_m_per_m, k_i_per_s, "
                                 "k_d_s)")
        self.gains = gains
        self.mapping = PlungerMapping(config)
        self.n_actuators = self.mapping.n_actuators
        self.tuning = (None if tuning is None
                       else _finite_json("PIDController tuning", dict(tuning)))
        self._values = {name: -1 for name, _ in self.log_columns}
        self.integral_m = 0.0
        self.u_m = 0.0
        self.saturated_cycles = 0

    def __repr__(self) -> str:
        g = self.gains
        return (f"PIDController(k_p={g.k_p_m_per_m!r} m/m, k_i={g.k_i_per_s!r} 1/s, "
                f"k_d={g.k_d_s!r} s, {self.mapping.model.name})")

    @classmethod
    def load(cls, path, config) -> "PIDController":
        """The controller of a tuning file (:class:`PIDTuning`), checked against ``config``
        (same model, same :func:`rig_fingerprint`)."""
        tuning = PIDTuning.load(path, config)
        return cls(config, tuning.gains, tuning={"file": str(Path(path)),
                                                 "method": tuning.method,
                                                 "relay": tuning.relay,
                                                 "provenance": tuning.provenance})

    def check_model(self, model) -> None:
        """Refuse a rig of another model than the one the mapping was built for."""
        if model is not None and model.sha256 != self.mapping.model.sha256:
            raise ParameterError(
                "pid controller model", f"{self.mapping.model.name} (sha256 "
                f"{self.mapping.model.sha256[:12]}...)",
                f"the rig's model {model.name} (sha256 {model.sha256[:12]}...): the "
                "plunger directions come from the model's areas")

    def describe(self) -> dict:
        m = self.mapping
        return {
            "gains": self.gains.as_dict(),
            "law": "u = k_p (x* - x) + I - k_d xdot (derivative on the filtered position); "
                   "plunger targets p_j(u) = p_j0 + (V_j(x_0 + u) - V_j(x_0))/S, sent "
                   "directly",
            "anti_windup": "conditional integration against the admissible command (plunger "
                           "range and flow limit); integral clamped to the plunger range",
            "limits": {"plunger_min_m": m.p_min_m, "plunger_max_m": m.p_max_m,
                       "u_min_m": m.u_min_m, "u_max_m": m.u_max_m,
                       "u_range_from": "the plungers at syringe.start_steps and the payload "
                                       "at the model's nominal start (until the first "
                                       "cycle anchors the path)",
                       "max_move_m_per_cycle": m.max_move_m,
                       "flow_limit_m3ps": m.flow_limit_m3ps},
            "tuning": self.tuning if self.tuning is not None else "given, not tuned",
        }

    def reset(self, first: ControlInput) -> None:
        """Anchor the plunger path at the first cycle's position and targets; zero the
        integral and the command."""
        self.mapping.start(first.x_m, first.plunger_target_m)
        self.integral_m = 0.0
        self.u_m = 0.0
        self.saturated_cycles = 0

    def log_values(self, t_s: float) -> dict:
        return dict(self._values)

    def step(self, inp: ControlInput) -> ControlOutput:
        g, m = self.gains, self.mapping
        e = inp.x_star_m - inp.x_m
        p_term = g.k_p_m_per_m * e
        d_term = -g.k_d_s * inp.xdot_mps
        u_prev = self.u_m
        # The admissible command this cycle: the plunger range and the flow limit.
        down, up = m.step_range(u_prev)
        u_lo, u_hi = max(m.u_min_m, u_prev + down), min(m.u_max_m, u_prev + up)
        # The integral never holds more than the command that puts a plunger at an end.
        i_try = min(max(self.integral_m + g.k_i_per_s * e * inp.dt_s, m.u_min_m), m.u_max_m)
        # Conditional integration: the integral advances only as far as the command stays
        # admissible in the direction the error pushes (never further into a saturation;
        # a stored value is kept, not forced back).
        free = i_try
        if e > 0 and p_term + i_try + d_term > u_hi:
            i_try = min(i_try, max(self.integral_m, u_hi - p_term - d_term))
        elif e < 0 and p_term + i_try + d_term < u_lo:
            i_try = max(i_try, min(self.integral_m, u_lo - p_term - d_term))
        i_try = min(max(i_try, m.u_min_m), m.u_max_m)
        u_req = p_term + i_try + d_term
        self.integral_m = i_try
        u = min(max(u_req, u_lo), u_hi)
        saturated = int(u != u_req or i_try != free)
        self.saturated_cycles += saturated
        targets = m.targets(u)
        last = tuple(inp.plunger_target_m)
        self.u_m = u
        self._values = {"pid_P_m": p_term, "pid_I_m": i_try, "pid_D_m": d_term,
                        "pid_u_m": u, "pid_saturated": saturated}
        dt = inp.dt_s if inp.dt_s > 0 else m.period_s
        U = implied_flow(m.syringe_area_m2, targets, last, dt)
        return ControlOutput(U_m3ps=U, F_hat_n=0.0, F_tilde_n=0.0, plunger_target_m=targets)
