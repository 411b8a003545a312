"""Tuning the PID baseline by a stated method: a relay-feedback experiment (Astrom and
Hagglund, 1984) through the same host loop, its ultimate gain and period, and a stated rule.

The experiment (:class:`RelayController`, a :class:`~.controllers.LoopController`)
------------------------------------------------------------------------------------
It drives the plungers through the PID's own mapping (:class:`~.pid.PlungerMapping`: the
command ``u`` is a nominal payload displacement, the plungers sit on the model's consistent
path, ``p_j(u) = p_j0 + (V_j(x_0 + u) - V_j(x_0)) / S``), so
it identifies exactly the loop the PID will close, with the loop's sampling, the
differentiator, the steppers, the fluid and the load.  Two phases:

``centre`` (``centre_s``)
    An integral-only loop ``u = k_c * integral(x_c - x) dt`` brings the payload to the
    relay's centre ``x_c`` (default: where it started) and finds the bias ``u0`` that holds it
    there against the load.  ``k_c`` (default 2 /s) needs no knowledge of the plant beyond
    the mapping's construction: with a free payload ``x`` follows ``u`` one to one, so the
    loop crosses over near ``k_c`` rad/s, far below the loop's delays.
``relay`` (``relay_s``)
    ``u = u0 + h`` while the error ``x_c - x`` is above ``+eps``, ``u0 - h`` once it is below
    ``-eps`` (a relay with hysteresis ``eps`` against the position noise; ``u0`` frozen).
    The loop settles into a limit cycle at (close to) the phase crossover.

The analysis (:func:`analyse_relay`, from the run log)
------------------------------------------------------
Over the relay phase, after ``discard_periods`` transient periods: ``T_u`` is the mean time
between successive switches in the same direction (whole periods; those more than 25 %
from the median, lengthened by a late cycle, left out), ``|E_1|`` the first harmonic of the
error (a discrete Fourier coefficient per period on the loop's samples in it: the describing
function's own quantity; the peak amplitude ``a``, which the noise inflates, is recorded too),
and

    K_u = |U_1| / |E_1|          [m of u per m of error]

with ``|U_1|`` the first harmonic of the relay's output ``u - u0``, computed the same way.  For a continuous square wave ``|U_1| = 4 h / pi`` (Astrom-Hagglund's
``K_u = 4 h / (pi a)``); on a sampled loop whose relay switches every few cycles the sampled
square wave's harmonic differs from ``4 h / pi`` (at two cycles per period it is ``h``), and
the ratio stays right.  With hysteresis the limit cycle sits where the plant's phase is
``-180 deg + asin(eps/a)``: ``eps/a`` is recorded and must stay below
:data:`MAX_HYSTERESIS_RATIO`.  An oscillation that is not one (fewer than
:data:`MIN_PERIODS` whole periods, a duty cycle far from a half, periods that scatter) is
refused with one line saying what to change.

The rules (:data:`RULES`, :func:`gains_from_rule`)
--------------------------------------------------
``"tyreus-luyben"`` (default)
    ``k_p = K_u / 2.2``, ``T_i = 2.2 T_u``, ``T_d = T_u / 6.3``.
``"ziegler-nichols"`` (the classic ultimate-cycle rule, the first a practitioner would try)
    ``k_p = 0.6 K_u``, ``T_i = T_u / 2``, ``T_d = T_u / 8``.

with ``k_i = k_p / T_i`` and ``k_d = k_p T_d`` (the parallel form of :class:`~.pid.PIDGains`).

Why Tyreus-Luyben by default (measured, docs/pid.md): on the emulated pair the relay
oscillates at the loop's Nyquist frequency (``T_u`` = two cycles, 0.096 s: the payload follows
a plunger move within one cycle), and Ziegler-Nichols then puts ``T_i`` at one cycle; its
closed loop holds a +-0.1-0.15 mm limit cycle at that frequency and never settles within
+-0.05 mm.  The default was chosen after seeing that; both rules stay available, and the
tuning file records which one made its gains.

:func:`tune` runs it all on a rig factory (the in-process emulator, the pty emulator or the
hardware: ``rig(config)`` -> a context manager with ``run(log_path, ...)``; this module
imports no emulator) and saves a :class:`~.pid.PIDTuning` with its provenance.
"""

from __future__ import annotations

import datetime as _dt
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bellowpair.files import output_and_log, sha256_file
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

from .controllers import ControlInput, ControlOutput, LoopController, implied_flow
from .pid import PIDController, PIDGains, PIDTuning, PlungerMapping, rig_fingerprint
from .runlog import read_log
from .schedule import SetpointSchedule

__all__ = ["RelayController", "RelayFailed", "RelayMeasurement", "TuningResult", "RULES",
           "DEFAULT_RULE", "gains_from_rule", "analyse_relay", "relay_experiment", "tune",
           "MIN_PERIODS", "MAX_HYSTERESIS_RATIO"]

#: The tuning rules: name -> (k_p / K_u, T_i / T_u, T_d / T_u), and where they come from.
RULES = {
    "tyreus-luyben": (1 / 2.2, 2.2, 1 / 6.3,
                      "Tyreus and Luyben (1992), PID: k_p = K_u/2.2, T_i = 2.2 T_u, "
                      "T_d = T_u/6.3"),
    "ziegler-nichols": (0.6, 0.5, 0.125,
                        "Ziegler and Nichols (1942), ultimate-cycle PID: k_p = 0.6 K_u, "
                        "T_i = T_u/2, T_d = T_u/8"),
}
DEFAULT_RULE = "tyreus-luyben"
#: The fewest whole relay periods an estimate is made from.
MIN_PERIODS = 3
#: The largest hysteresis-to-amplitude ratio accepted (the phase shift asin(eps/a) is then
#: at most 30 deg).
MAX_HYSTERESIS_RATIO = 0.5
_PHASES = ("centre", "relay")


class RelayFailed(ParameterError):
    """The relay experiment ran (the plungers moved) but gave no tuning: the run did not
    complete, or its log gives no estimate (:func:`analyse_relay`'s refusal, as ``cause``)."""


def _now_utc() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


# ============================================================================ the relay


class RelayController(LoopController):
    """The relay-feedback experiment (module docstring) as a loop controller: plunger
    targets through :class:`~.pid.PlungerMapping`.

    Parameters
    ----------
    config : RigConfig
    amplitude_m : float
        The relay's half-amplitude ``h`` [m of ``u``], > 0.
    hysteresis_m : float
        ``eps`` [m], >= 0 (default 0.03 mm: three times the emulator's 0.01 mm position
        noise, so that the noise does not switch the relay).
    centre_m : float, optional
        The relay's centre ``x_c`` [m]; None: the position at the first control cycle.
    centre_s, relay_s : float
        The phases' lengths [s], > 0.
    centre_gain_per_s : float
        ``k_c``, the centring loop's integral gain [1/s], > 0.

    Attributes
    ----------
    name : str
        ``"relay"``.
    duration_s : float
        ``centre_s + relay_s``.
    """

    name = "relay"
    log_columns = (
        ("relay_phase", "0 centring (integral-only), 1 relay"),
        ("relay_centre_m", "m (the relay's centre x_c)"),
        ("relay_u_m", "m (the command u: nominal payload displacement from the start)"),
        ("relay_bias_m", "m (u0, the centring phase's command, frozen during the relay)"),
        ("relay_state", "+1 or -1 (the relay's output, u = u0 +- h; 0 while centring)"),
    )

    def __init__(self, config, *, amplitude_m: float = 0.2e-3, hysteresis_m: float = 0.03e-3,
                 centre_m: float | None = None, centre_s: float = 5.0, relay_s: float = 10.0,
                 centre_gain_per_s: float = 2.0):
        self.amplitude_m = real("relay amplitude_m", amplitude_m, lambda v: 0 < v <= 2e-3,
                                "in (0, 0.002] m (the relay's half-amplitude h)")
        self.hysteresis_m = real("relay hysteresis_m", hysteresis_m,
                                 lambda v: 0 <= v < self.amplitude_m,
                                 f"in [0, amplitude_m = {self.amplitude_m!r}) m")
        stroke = config.envelope.x
        self.centre_m = None if centre_m is None else real(
            "relay centre_m", centre_m, lambda v: stroke.low < v < stroke.high,
            f"a position inside the stroke ({stroke.low!r}, {stroke.high!r}) m")
        self.centre_s = real("relay centre_s", centre_s, lambda v: v > 0, "> 0 s")
        self.relay_s = real("relay relay_s", relay_s, lambda v: v > 0, "> 0 s")
        self.centre_gain_per_s = real("relay centre_gain_per_s", centre_gain_per_s,
                                      lambda v: v > 0, "> 0 1/s")
        self.duration_s = self.centre_s + self.relay_s
        self.mapping = PlungerMapping(config)
        self.n_actuators = self.mapping.n_actuators
        self._values = {name: -1 for name, _ in self.log_columns}
        self._reset_state()

    def _reset_state(self, centre=None):
        self._centre = centre
        self.u_m = 0.0
        self.bias_m = 0.0
        self.state = 0
        self.limited_cycles = 0

    def describe(self) -> dict:
        return {"experiment": "relay feedback (Astrom-Hagglund) with hysteresis",
                "amplitude_m": self.amplitude_m, "hysteresis_m": self.hysteresis_m,
                "centre_m": self.centre_m if self.centre_m is not None
                else "the position at the first control cycle",
                "centre_s": self.centre_s, "relay_s": self.relay_s,
                "centre_gain_per_s": self.centre_gain_per_s}

    def check_model(self, model) -> None:
        if model is not None and model.sha256 != self.mapping.model.sha256:
            raise ParameterError("relay model", self.mapping.model.name,
                                 f"the rig's model {model.name}")

    def reset(self, first: ControlInput) -> None:
        self.mapping.start(first.x_m, first.plunger_target_m)
        self._reset_state(first.x_m if self.centre_m is None else self.centre_m)

    def log_values(self, t_s: float) -> dict:
        return dict(self._values)

    def step(self, inp: ControlInput) -> ControlOutput:
        m = self.mapping
        e = self._centre - inp.x_m
        if inp.t_s < self.centre_s:
            phase = 0
            u_req = self.u_m + self.centre_gain_per_s * e * inp.dt_s
        else:
            phase = 1
            if self.state == 0:
                self.state = 1 if e >= 0 else -1
            elif e > self.hysteresis_m:
                self.state = 1
            elif e < -self.hysteresis_m:
                self.state = -1
            u_req = self.bias_m + self.state * self.amplitude_m
        down, up = m.step_range(self.u_m)
        u = min(max(u_req, self.u_m + down, m.u_min_m), self.u_m + up, m.u_max_m)
        if u != u_req:
            self.limited_cycles += 1
        self.u_m = u
        if phase == 0:
            self.bias_m = u  # what the centring loop really commands
        targets = m.targets(u)
        last = tuple(inp.plunger_target_m)
        self._values = {"relay_phase": phase, "relay_centre_m": self._centre,
                        "relay_u_m": u, "relay_bias_m": self.bias_m,
                        "relay_state": self.state if phase else 0}
        dt = inp.dt_s if inp.dt_s > 0 else m.period_s
        U = implied_flow(m.syringe_area_m2, targets, last, dt)
        return ControlOutput(U_m3ps=U, F_hat_n=0.0, F_tilde_n=0.0, plunger_target_m=targets)


# ============================================================================ the analysis


@dataclass(frozen=True)
class RelayMeasurement:
    """What a relay experiment's log gives (SI).

    Attributes
    ----------
    K_u_m_per_m : float
        The ultimate gain: the relay output's first harmonic over the error's (``4 h / (pi
        a)`` for a continuous square wave).
    T_u_s : float
        The ultimate period (mean of the whole periods used).
    error_harmonic_m : float
        ``|E_1|``, the first harmonic of the error (a discrete Fourier coefficient per period,
        averaged over the regular periods; at two samples per period it is twice the
        oscillation's amplitude, and so is ``|U_1|``).
    relay_harmonic_m : float
        ``|U_1|``, the same of the relay's output ``u - u0``.
    peak_amplitude_m : float
        Half the mean peak-to-peak error over the periods (noise included).
    relay_amplitude_m, hysteresis_m : float
        ``h`` and ``eps``.
    periods_s : tuple of float
        Each whole period (``T_u`` is the mean of those within 25 % of their median; a late
        cycle lengthens the one it falls in).
    irregular_periods : int
        Periods left out of ``T_u``.
    duty : float
        Fraction of the periods' time with the relay up (0.5: symmetric).
    hysteresis_ratio : float
        ``eps`` over the peak amplitude.
    limited_cycles : int
        Relay cycles whose command was limited by the plungers' range or speed.
    log : str
    log_sha256 : str
    """

    K_u_m_per_m: float
    T_u_s: float
    error_harmonic_m: float
    relay_harmonic_m: float
    peak_amplitude_m: float
    relay_amplitude_m: float
    hysteresis_m: float
    periods_s: tuple
    irregular_periods: int
    duty: float
    hysteresis_ratio: float
    limited_cycles: int
    log: str
    log_sha256: str

    def as_dict(self) -> dict:
        return {"K_u_m_per_m": self.K_u_m_per_m, "T_u_s": self.T_u_s,
                "error_harmonic_m": self.error_harmonic_m,
                "relay_harmonic_m": self.relay_harmonic_m,
                "peak_amplitude_m": self.peak_amplitude_m,
                "relay_amplitude_m": self.relay_amplitude_m, "hysteresis_m": self.hysteresis_m,
                "periods_s": list(self.periods_s),
                "irregular_periods": self.irregular_periods, "duty": self.duty,
                "hysteresis_ratio": self.hysteresis_ratio,
                "limited_cycles": self.limited_cycles, "log": self.log,
                "log_sha256": self.log_sha256}


def analyse_relay(log_path, *, discard_periods: int = 2) -> RelayMeasurement:
    """The ultimate gain and period from a relay experiment's run log (module docstring).

    Parameters
    ----------
    log_path : str or Path
        A log written by the host loop running a :class:`RelayController`.
    discard_periods : int
        Whole periods left out at the start of the relay phase (its transient), >= 0.

    Raises
    ------
    ParameterError
        Not a relay log; too few whole periods; a duty cycle outside [0.3, 0.7]; periods
        scattering by more than 25 %; a hysteresis above :data:`MAX_HYSTERESIS_RATIO` of the
        amplitude.  Each in one line saying what to change.
    """
    if isinstance(discard_periods, bool) or not isinstance(discard_periods, int) \
            or discard_periods < 0:
        raise ParameterError("discard_periods", discard_periods, "an integer >= 0")
    data = read_log(log_path).control_only()
    for column in ("relay_phase", "relay_centre_m", "relay_state", "relay_u_m",
                   "relay_bias_m"):
        if column not in data:
            raise ParameterError(f"relay log {log_path}", f"no column {column}",
                                 "a log of the host loop running a RelayController")
    meta = data.metadata.get("controller_details") or {}
    h = meta.get("amplitude_m")
    eps = meta.get("hysteresis_m")
    if not isinstance(h, (int, float)) or not isinstance(eps, (int, float)):
        raise ParameterError(f"relay log {log_path}", "no relay amplitude and hysteresis "
                             "in its metadata", "a log of the host loop running a "
                             "RelayController (its sidecar's controller_details)")
    phase = np.asarray(data["relay_phase"])
    keep = phase == 1
    t = np.asarray(data["t"])[keep]
    e = (np.asarray(data["relay_centre_m"]) - np.asarray(data["x"]))[keep]
    state = np.asarray(data["relay_state"])[keep]
    u = np.asarray(data["relay_u_m"])[keep]
    bias = np.asarray(data["relay_bias_m"])[keep]
    if t.size < 4:
        raise ParameterError(f"relay log {log_path}", f"{t.size} relay rows",
                             "a relay phase of several periods (lengthen relay_s)")
    ups = [i for i in range(1, state.size) if state[i] > 0 >= state[i - 1]]
    starts = ups[discard_periods:]
    n_periods = len(starts) - 1
    if n_periods < MIN_PERIODS:
        raise ParameterError(
            f"relay log {log_path}", f"{n_periods} whole period(s) after the "
            f"{discard_periods} discarded", f">= {MIN_PERIODS} whole relay periods: "
            "lengthen relay_s, or raise the relay amplitude above the noise and hysteresis "
            "(no limit cycle: the relay never switched back)")
    periods = np.diff(t[starts])
    # A late cycle (the loop re-anchors its grid half a period later) lengthens the period
    # it falls in: the periods within 25 % of the median make T_u, and most must be.
    median = float(np.median(periods))
    regular = np.abs(periods - median) <= 0.25 * median
    if regular.sum() < max(MIN_PERIODS, 0.8 * periods.size):
        raise ParameterError(
            f"relay log {log_path}", f"{int(regular.sum())} of {periods.size} periods within "
            f"25 % of their median {median:.4g} s (from {float(periods.min()):.4g} to "
            f"{float(periods.max()):.4g} s)", "at least 80 % (an irregular oscillation: raise "
            "the relay amplitude or the hysteresis above the noise)")
    T_u = float(np.mean(periods[regular]))
    first, last = starts[0], starts[-1]
    sw = state[first:last]
    dt = np.diff(t[first:last + 1])
    span = float(np.sum(dt))
    duty = float(np.sum(dt[sw > 0]) / span)
    if not 0.3 <= duty <= 0.7:
        raise ParameterError(
            f"relay log {log_path}", f"duty cycle {duty:.2f}",
            "in [0.3, 0.7] (an asymmetric relay oscillation: a bias the centring phase did "
            "not find; lengthen centre_s)")
    # First harmonics of the error and of the relay's output, period by period (a discrete
    # Fourier coefficient at each regular period's own frequency, on the loop's samples in
    # it, about the period's mean); their ratio is the describing function's estimate of
    # K_u, right on the loop's grid too (for a continuous square wave the output's
    # harmonic is 4h/pi: Astrom-Hagglund's K_u = 4h/(pi a)).
    E1, U1 = [], []
    for k in np.flatnonzero(regular):
        i, j = starts[k], starts[k + 1]
        theta = 2 * math.pi * (t[i:j] - t[i]) / periods[k]
        kernel = np.exp(-1j * theta) * 2 / (j - i)
        E1.append(abs(np.sum((e[i:j] - np.mean(e[i:j])) * kernel)))
        du = u[i:j] - bias[i:j]
        U1.append(abs(np.sum((du - np.mean(du)) * kernel)))
    a, relay_first = float(np.mean(E1)), float(np.mean(U1))
    peaks = [0.5 * (float(np.max(e[i:j])) - float(np.min(e[i:j])))
             for i, j in zip(starts[:-1], starts[1:])]
    peak = float(np.mean(peaks))
    ratio = eps / peak if peak > 0 else math.inf
    if not ratio <= MAX_HYSTERESIS_RATIO:
        raise ParameterError(
            f"relay log {log_path}", f"hysteresis / amplitude = {ratio:.2f}",
            f"<= {MAX_HYSTERESIS_RATIO:g} (raise the relay amplitude, or lower the "
            "hysteresis)")
    if not a > 0:
        raise ParameterError(f"relay log {log_path}", "no oscillation of the error",
                             "a relay limit cycle (raise the relay amplitude)")
    limited = int(np.sum(np.abs(np.abs(u[first:last] - bias[first:last]) - h) > 1e-12))
    K_u = relay_first / a
    return RelayMeasurement(
        K_u_m_per_m=K_u, T_u_s=T_u, error_harmonic_m=a, relay_harmonic_m=relay_first,
        peak_amplitude_m=peak,
        relay_amplitude_m=float(h), hysteresis_m=float(eps),
        periods_s=tuple(float(p) for p in periods),
        irregular_periods=int(periods.size - regular.sum()), duty=duty, hysteresis_ratio=ratio,
        limited_cycles=limited, log=str(Path(log_path).resolve()),
        log_sha256=sha256_file(log_path))


def gains_from_rule(K_u_m_per_m: float, T_u_s: float, rule: str = DEFAULT_RULE) -> PIDGains:
    """The PID gains of a rule of :data:`RULES` from ``K_u`` [m/m] and ``T_u`` [s]."""
    if rule not in RULES:
        raise ParameterError("rule", rule, f"one of {', '.join(map(repr, RULES))}")
    K_u = real("K_u_m_per_m", K_u_m_per_m, lambda v: v > 0, "> 0 m/m")
    T_u = real("T_u_s", T_u_s, lambda v: v > 0, "> 0 s")
    kp_ratio, ti_ratio, td_ratio, _ = RULES[rule]
    k_p = kp_ratio * K_u
    return PIDGains(k_p_m_per_m=k_p, k_i_per_s=k_p / (ti_ratio * T_u),
                    k_d_s=k_p * td_ratio * T_u)


# ============================================================================ the runs


def relay_experiment(config, rig, log_path, *, overwrite: bool = False,
                     metadata: dict | None = None, **relay_options):
    """Run the relay experiment once on ``rig(config)``; returns ``(LoopResult,
    RelayController)``.

    Parameters
    ----------
    config : RigConfig
    rig : callable
        ``rig(config)`` -> a context manager giving a connected rig with ``run(log_path,
        **options)`` (``EmulatedRig(...)`` or ``Rig``).
    log_path : str or Path
    overwrite : bool
    metadata : dict, optional
    **relay_options
        For :class:`RelayController`.
    """
    if not callable(rig):
        raise ParameterError("rig", rig, "a rig factory: rig(config) -> a context manager "
                             "with run() (EmulatedRig(...), or Rig)")
    relay = RelayController(config, **relay_options)
    stroke = config.envelope.x
    x_log = relay.centre_m
    if x_log is None:  # the loop logs a setpoint; the relay's centre is its own column
        x_log = 0.0 if stroke.low < 0.0 < stroke.high else 0.5 * (stroke.low + stroke.high)
    meta = {"pid_tuning": {"experiment": "relay"}}
    meta.update(metadata or {})
    with rig(config) as connected:
        result = connected.run(log_path, controller=relay,
                               schedule=SetpointSchedule.constant(x_log),
                               duration_s=relay.duration_s, overwrite=overwrite,
                               metadata=meta)
    return result, relay


@dataclass(frozen=True)
class TuningResult:
    """What :func:`tune` made: the measurement, the tuning (saved), its file and the relay's
    log."""

    measurement: RelayMeasurement
    tuning: PIDTuning
    path: Path
    log_path: Path
    status: str

    def controller(self, config) -> PIDController:
        """The PID of this tuning on ``config``."""
        return PIDController.load(self.path, config)


def tune(config, rig, out_path, *, log_path=None, rule: str = DEFAULT_RULE,
         load: str | None = None, overwrite: bool = False, discard_periods: int = 2,
         **relay_options) -> TuningResult:
    """The relay experiment, its analysis and a rule's gains, saved as a tuning file.

    Parameters
    ----------
    config : RigConfig
    rig : callable
        The rig factory (see :func:`relay_experiment`).
    out_path : str or Path
        The tuning (JSON).
    log_path : str or Path, optional
        The relay's run log (default ``NAME_relay.csv`` beside the tuning).
    rule : str
        One of :data:`RULES` (default :data:`DEFAULT_RULE`).
    load : str, optional
        What loads the payload, for the provenance (default: the factory's
        ``load_description``).
    overwrite : bool
        Replace an existing tuning and log.
    discard_periods : int
    **relay_options
        For :class:`RelayController` (``amplitude_m``, ``hysteresis_m``, ``centre_m``,
        ``centre_s``, ``relay_s``, ``centre_gain_per_s``).

    Raises
    ------
    ParameterError
        A bad option (one line; nothing has moved).
    RelayFailed
        A relay run that did not complete (the loop's message), or whose log gives no
        estimate (:func:`analyse_relay`'s refusal); a ParameterError too.
    FileExistsError
        The tuning or the log exists and ``overwrite`` is false (nothing has moved).
    """
    from bellowpair.firmware_host.config import RigConfig

    if not isinstance(config, RigConfig):
        raise ParameterError("config", config, "a RigConfig (load_config(...))")
    if rule not in RULES:
        raise ParameterError("rule", rule, f"one of {', '.join(map(repr, RULES))}")
    out_path, log_path = output_and_log(out_path, log_path, "relay", ParameterError,
                                        overwrite=overwrite)
    if isinstance(discard_periods, bool) or not isinstance(discard_periods, int) \
            or discard_periods < 0:
        raise ParameterError("discard_periods", discard_periods, "an integer >= 0")
    RelayController(config, **relay_options)  # refuse bad options before anything moves
    if load is None:
        load = getattr(rig, "load_description", None) or "not stated"
    result, relay = relay_experiment(config, rig, log_path, overwrite=overwrite,
                                     **relay_options)
    if result.status != "completed":
        raise RelayFailed("relay experiment", result.status,
                          f"a completed run ({result.message}; log {log_path})")
    try:
        measured = analyse_relay(log_path, discard_periods=discard_periods)
    except ParameterError as exc:
        raise RelayFailed(exc.name, exc.value, exc.allowed) from None
    gains = gains_from_rule(measured.K_u_m_per_m, measured.T_u_s, rule)
    from bellowpair import __version__

    fingerprint = rig_fingerprint(config)
    source = config.source
    file_sha = (sha256_file(source) if source is not None and Path(source).is_file()
                else None)
    tuning = PIDTuning(
        gains=gains,
        method={"experiment": "relay feedback (Astrom-Hagglund 1984) with hysteresis, "
                              "through the host loop and the PID's own plunger mapping",
                "estimate": "K_u = |U_1| / |E_1|, the first harmonics of the relay's "
                            "output and of the error over whole periods (4 h / (pi a) for a "
                            "continuous square wave); T_u the mean whole period",
                "rule": rule, "rule_text": RULES[rule][3],
                "discard_periods": discard_periods, "relay": relay.describe()},
        relay=measured.as_dict(),
        provenance={"created_utc": _now_utc(), "bellowpair_version": __version__,
                    "config_source": None if source is None else str(source),
                    "config_file_sha256": file_sha,
                    "rig_sha256": fingerprint["sha256"], "rig": fingerprint["content"],
                    "model": {"name": config.model.name, "sha256": config.model.sha256,
                              "n_actuators": config.n_actuators,
                              "actuators": list(config.actuator_names)},
                    "load": load,
                    "rig_factory": (rig.describe() if hasattr(rig, "describe")
                                    and not isinstance(rig, type) else repr(rig))})
    tuning.save(out_path)
    return TuningResult(measured, tuning, out_path, log_path, result.status)
