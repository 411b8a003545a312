"""The sampled-loop prediction (:mod:`bellowpair.verify.sampled`) against the emulated rig
(``make sampled-check``).

Each point of a grid over ``(k_U, sample rate, gains, load)`` is run on the in-process
emulated rig (:class:`~bellowpair.firmware_host.emulator.rigs.EmulatedRig`: the real host
loop, serial transport, firmware emulator and plant, in simulated time; model mismatch on,
as in the experiments), and the loop's behaviour measured from its log
(:func:`measure_log`) is set beside the prediction for the same rig (:func:`predict`).

**The run.**  The pre-fill and the hold, then control with the setpoint ``x* = 0.5 mm``
from ``t = 0`` and the load hung at ``t = 0`` (as the experiments hung their masses), for
``duration_s`` (45 s).  By default sensor noise **off** and the firmware's slipped ticks
**off**: the prediction is about the loop's own dynamics; noise (0.5 mbar, 0.01 mm) adds a
floor of ~0.02-0.2 mm that hides a slow decay, and each slipped tick delays one move and
kicks a lightly damped mode.  Everything else the rig does stays on (mismatch, the
firmware's tick and spreading, whole steps, overruns).  ``run_validation(noise=True,
slips=True, seeds=4)`` (``tuning --emulator-check OUT --emulator-noise``) runs the same
grid with both on, each point with 4 noise seeds, measured on their mean error
(docs/sampled.md: every verdict and decay agrees, 27 of 27).

**The measurement** (:func:`measure_log`), on the error ``e = x - x*`` of the control rows
from ``t_fit0_s`` (2 s; 1 s after the last clamped target if the clamps stop within the
first half of the run: after the load's transient, whose first seconds move the plungers at
the board's limit):

- the envelope ``a(t) = max |e|`` over a window of one period of the observed oscillation
  (twice the mean spacing of the zero crossings of ``e`` after ``t_fit0_s``; 2 s when ``e``
  crosses zero fewer than three times: a real mode), centred on ``t``;
- the fit window: from ``t_fit0_s`` until ``a`` first falls to the floor (``floor_m``,
  0.03 mm: a few plunger steps' worth of payload motion, where the whole-step rounding takes
  over), or, if it grows, until it first reaches its maximum (a growing mode saturates: the
  board's 62 steps a tick, the stroke);
- the dominant mode: an order-2 linear prediction (Prony) of ``e`` over the fit window, by
  least squares, on block means of ``e`` over ``h`` = ``decimate_s`` (0.2 s; over a long
  window 1/30 of it, up to 0.5 s).  Block means, not every ``h``-th sample: the position's
  measurement noise, white at the loop's rate, biases the predictor's poles towards zero
  otherwise (measured: k_U = 15/16 with position noise read 0.40 1/s, without it 0.20).
  The largest root ``z`` gives the decay rate ``-ln|z| / h`` and the frequency
  ``|arg z| / (2 pi h)``; at least 8 blocks are required;
- **stable** when the run completed and the envelope over the last period is below
  ``settle_m`` (0.05 mm), or the decay rate is positive and that envelope is below half its
  value at the start of the fit (a slow decay that has not settled yet); **unstable**
  otherwise (a growing or sustained oscillation, a run that left the envelope).

**Agreement** at a point: the verdicts are equal, and for stable points the measured decay
rate is within a factor ``DECAY_TOLERANCE`` (1.6) of the predicted one.

Writes ``OUT/validation.json`` (every point: its settings, the prediction, the measurement,
the agreement), ``OUT/validation.md`` (the table) and the logs ``OUT/logs/*.csv``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bellowpair.files import write_atomic
from bellowpair.firmware_host.config import EMULATED_CONFIG, RigConfig, load_config
from bellowpair.firmware_host.emulator.physics import G_M_PER_S2
from bellowpair.firmware_host.emulator.plant import plant_params
from bellowpair.firmware_host.emulator.rigs import EmulatedRig
from bellowpair.firmware_host.runlog import read_log
from bellowpair.firmware_host.schedule import SetpointSchedule
from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import integer
from bellowpair.verify.sampled import SampledRig, sampled_loop

from .pool import default_workers, run_jobs

__all__ = ["GridPoint", "chosen_k_u", "evaluate", "run_tick_phase", "Measurement", "default_grid", "measure_log", "predict", "run_point",
           "run_validation", "format_table", "simulate_host_loop", "DECAY_TOLERANCE",
           "SETPOINT_M"]

#: The setpoint of every run [m] (the step from the start, x = 0).
SETPOINT_M = 0.5e-3
#: A stable point agrees when the measured decay rate is within this factor of the
#: predicted one.
DECAY_TOLERANCE = 1.6


@dataclass(frozen=True)
class GridPoint:
    """One point of the grid.

    Attributes
    ----------
    name : str
    k_U : float
    sample_rate_hz : float
    load_g : float
        Mass on the pulley [g].
    gains : dict
        Changes to the rig's gains (``{"k_p": 8.0}``), SI.
    stepper_mapping : str
    """

    name: str
    k_U: float
    sample_rate_hz: float = 20.84
    load_g: float = 50.0
    gains: tuple = ()
    stepper_mapping: str = "gain"

    def overrides(self) -> dict:
        out = {"control.k_U": self.k_U, "control.sample_rate_hz": self.sample_rate_hz,
               "control.stepper_mapping": self.stepper_mapping}
        for name, value in self.gains:
            out[f"control.gains.{name}"] = value
        return out

    def config(self, base=EMULATED_CONFIG) -> RigConfig:
        return load_config(base, overrides=self.overrides())

    def as_dict(self) -> dict:
        return {"name": self.name, "k_U": self.k_U, "sample_rate_hz": self.sample_rate_hz,
                "load_g": self.load_g, "gains": dict(self.gains),
                "stepper_mapping": self.stepper_mapping}


def chosen_k_u(base=EMULATED_CONFIG, load_g: float = 50.0) -> float:
    """The ``k_U`` :func:`~bellowpair.verify.sampled.choose_k_u` chooses for the rig
    ``base`` at the grid's setpoint and ``load_g``."""
    from bellowpair.verify.sampled import choose_k_u

    config = load_config(base)
    return choose_k_u(config.phys, config.control.gains, SampledRig.from_config(config),
                      x_star_m=SETPOINT_M, load_n=load_g * 1e-3 * G_M_PER_S2).k_U


def default_grid(base=EMULATED_CONFIG) -> tuple:
    """The validation grid: 27 points over ``k_U`` (0.3 ... 6, the min-jerk mapping, and the
    ``k_U`` :func:`chosen_k_u` chooses), the rate (20.84, 13.89 and 10.42 Hz), the gains
    (``k_p``, ``k_m``, ``k_i``, ``alpha`` changed one at a time within the continuous-time
    conditions) and the load (0, 50, 100 g); ``k_U = 0.7, 15/16, 6`` at 20.84 Hz, 50 g,
    the experiment gains among them."""
    pts = [GridPoint("chosen", round(chosen_k_u(base), 4))]
    for k in (0.3, 0.5, 0.7, 0.8, 0.9, 15 / 16, 1.0, 1.2, 2.0, 6.0):
        pts.append(GridPoint(f"kU{k:.4g}", k))
    pts.append(GridPoint("minjerk", 1.0, stepper_mapping="min_jerk_2dt"))
    for load in (0.0, 100.0):
        pts.append(GridPoint(f"kU0.7_{load:g}g", 0.7, load_g=load))
        pts.append(GridPoint(f"kU0.9375_{load:g}g", 15 / 16, load_g=load))
    for rate in (13.89, 10.42):
        for k in (0.7, 1.5, 3.0):
            pts.append(GridPoint(f"kU{k:g}_{rate:g}Hz", k, sample_rate_hz=rate))
    for gains in ((("k_p", 8.0),), (("k_m", 2.0),), (("k_i", 20.0),), (("alpha", 5.0),)):
        tag = "_".join(f"{n}{v:g}" for n, v in gains)
        pts.append(GridPoint(f"kU0.7_{tag}", 0.7, gains=gains))
        if gains[0][0] == "k_p":
            pts.append(GridPoint(f"kU1.2_{tag}", 1.2, gains=gains))
    return tuple(pts)


# --------------------------------------------------------------------------------------
# the prediction


def predict(point: GridPoint, *, mismatch: bool = False, base=EMULATED_CONFIG,
            tick_phase_s: float | None = None) -> dict:
    """The sampled-loop prediction for ``point`` (the worst over the tick phases unless
    ``tick_phase_s``), with the controller's model as the plant (what a user knows), or the
    emulator's mismatched plant (``mismatch``)."""
    config = point.config(base)
    rig = SampledRig.from_config(config, tick_phase_s=tick_phase_s)
    plant = plant_params(config) if mismatch else None
    res = sampled_loop(config.phys, config.control.gains, rig, x_star_m=SETPOINT_M,
                       load_n=point.load_g * 1e-3 * G_M_PER_S2, plant_phys=plant)
    return {"stable": res.stable, "spectral_radius": res.spectral_radius,
            "decay_rate_per_s": res.decay_rate_per_s, "frequency_hz": res.frequency_hz,
            "worst_phase_s": res.worst_phase_s, "pattern": list(res.pattern),
            "neutral": len(res.neutral_eigenvalues)}


# --------------------------------------------------------------------------------------
# the measurement


@dataclass(frozen=True)
class Measurement:
    """What a log says about the loop (see the module docstring).

    Attributes
    ----------
    stable : bool
    decay_rate_per_s : float or None
        None when no fit window of 2 s exists.
    frequency_hz : float
    fit_window_s : tuple of float
        The fitted span of ``t``.
    envelope_start_m, envelope_end_m, envelope_max_m : float
        The envelope at the start of the fit, at the end of the run, its maximum after
        ``t_fit0_s`` [m].
    settled_s : float or None
        When ``|e|`` last left 0.05 mm (None: it never stayed inside).
    end : str
        The run's end reason.
    """

    stable: bool
    decay_rate_per_s: float | None
    frequency_hz: float
    fit_window_s: tuple
    envelope_start_m: float
    envelope_end_m: float
    envelope_max_m: float
    settled_s: float | None
    end: str

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def _prony(t, e, order: int = 2):
    """The modes of ``e(t)`` (uniformly sampled) by linear prediction: ``e_k = sum_i a_i
    e_{k-i} + c`` fitted by least squares; returns the roots ``z`` of the predictor and the
    sampling interval [s]."""
    rows = np.column_stack([e[order - i - 1:len(e) - i - 1] for i in range(order)]
                           + [np.ones(len(e) - order)])
    coef = np.linalg.lstsq(rows, e[order:], rcond=None)[0]
    return np.roots(np.r_[1.0, -coef[:order]]), float(np.median(np.diff(t)))


def _control_error(path) -> tuple:
    """``(t, e, clamped, end)`` of a log's control rows."""
    data = read_log(path)
    c = data.columns
    control = np.asarray(c["phase"]) == "control"
    t = np.asarray(c["t"], dtype=float)[control]
    e = (np.asarray(c["x"], dtype=float) - np.asarray(c["x_star"], dtype=float))[control]
    return t, e, np.asarray(c["clamped"], dtype=float)[control] > 0, str(data.end_reason)


def measure_log(path, *, t_fit0_s: float = 2.0, floor_m: float = 3e-5,
                settle_m: float = 5e-5, decimate_s: float = 0.2) -> Measurement:
    """Measure the loop's stability and dominant mode from a run log, or from the mean error
    of several runs of one point with different noise seeds (``path`` a sequence of logs: the
    others put on the first's time grid by linear interpolation; ended "completed" only if
    every run did; clamped where any was).  See the module docstring for the definitions."""
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    t, e, clamped, end = _control_error(paths[0])
    for other in paths[1:]:
        t_o, e_o, c_o, end_o = _control_error(other)
        e = e + np.interp(t, t_o, e_o)
        clamped = clamped | (np.interp(t, t_o, c_o.astype(float)) > 0)
        end = end if end_o == "completed" else end_o
    e = e / len(paths)
    completed = end == "completed"
    # After the load's transient: t_fit0_s, or 1 s after the last clamped target if the
    # clamps stop within the first half of the run (a saturated transient), whichever later.
    if clamped.any():
        t_last = float(t[np.flatnonzero(clamped)[-1]])
        if t_last < 0.5 * t[-1]:
            t_fit0_s = max(t_fit0_s, t_last + 1.0)
    after = t >= t_fit0_s
    if after.sum() < 10:
        return Measurement(False, None, 0.0, (math.nan, math.nan), math.nan, math.nan,
                           math.nan, None, end)
    ta, ea = t[after], e[after]
    sign = np.sign(ea)
    nz = sign != 0
    crossings = []
    last = None
    for ti, si in zip(ta[nz], sign[nz]):
        if last is not None and si != last:
            crossings.append(ti)
        last = si
    window = 2.0 * float(np.mean(np.diff(crossings))) if len(crossings) >= 3 else 2.0
    dt = float(np.median(np.diff(t)))
    w = max(1, int(round(window / dt / 2)))
    absx = np.abs(ea)
    env = np.array([absx[max(0, i - w):i + w + 1].max() for i in range(len(absx))])
    i_max = int(np.argmax(env))
    grows = env[i_max] > 1.5 * env[0]
    # The fit: from the start until the envelope first falls to the floor (or, growing,
    # reaches its maximum).
    below = np.flatnonzero(env <= floor_m)
    stop = i_max if grows else (int(below[0]) if below.size else len(env))
    decay, freq = None, 0.0
    window_s = (math.nan, math.nan)
    # Block means, not every q-th sample: the position's measurement noise (white at the
    # loop's rate) would otherwise bias the linear prediction's poles towards zero (a
    # lightly damped mode then reads several times faster than it decays).  The blocks are
    # decimate_s long, longer (up to 2.5 times) over a long fit window: 1/30 of it.
    span = float(ta[min(stop, len(ta)) - 1] - ta[0]) if stop > 0 else 0.0
    block_s = min(max(decimate_s, span / 30.0), 2.5 * decimate_s)
    q = max(1, int(round(block_s / dt)))
    blocks = stop // q
    td = ta[:blocks * q].reshape(blocks, q).mean(axis=1)
    ed = ea[:blocks * q].reshape(blocks, q).mean(axis=1)
    if len(td) >= 8:
        roots, h = _prony(td, ed)
        z = roots[int(np.argmax(np.abs(roots)))]
        if abs(z.imag) > 1e-12 or z.real > 0:
            decay = float(-math.log(abs(z)) / h)
            freq = float(abs(np.angle(z)) / (2 * math.pi * h))
            window_s = (float(td[0]), float(td[-1]))
    tail = absx[ta >= ta[-1] - min(window, 5.0)]
    env_end = float(tail.max())
    inside = np.abs(e) <= settle_m
    settled = None
    if inside[-1]:
        outside = np.flatnonzero(~inside)
        settled = float(t[outside[-1] + 1]) if outside.size else float(t[0])
    stable = completed and (env_end < settle_m or (
        decay is not None and decay > 0 and env_end < 0.5 * env[0]))
    if not stable:
        # A loop that does not settle: its growth is bounded by what the linear model leaves
        # out (the board's 62 steps a tick, the stroke); the fit means nothing, the
        # amplitude it ends at (envelope_end_m) is the measurement.
        decay, window_s = None, (math.nan, math.nan)
    return Measurement(bool(stable), decay, float(freq), window_s, float(env[0]), env_end,
                       float(env[i_max]), settled, end)


# --------------------------------------------------------------------------------------
# running the grid


def run_point(job: tuple) -> dict:
    """Run one grid point on a fresh in-process emulated rig (a process pool's task):
    ``job = (point, log_path, duration_s, noise, slips, base, seed)``."""
    point, log_path, duration_s, noise, slips, base, seed = job
    wall = time.perf_counter()
    config = point.config(base)
    options = {} if noise else {"noise_std_mbar": 0.0, "position_noise_m": 0.0}
    if not slips:
        options["slip_probability"] = 0.0
    factory = EmulatedRig(load_g=point.load_g, seed=seed, mismatch=True, **options)
    with factory(config) as rig:
        result = rig.run(log_path, schedule=SetpointSchedule.parse(repr(SETPOINT_M)),
                         duration_s=duration_s, overwrite=True,
                         metadata={"sampled_check": point.as_dict()})
    return {"point": point.as_dict(), "status": result.status, "message": result.message,
            "overruns": result.overruns, "log": str(log_path), "seed": seed,
            "wall_s": time.perf_counter() - wall}


def run_tick_phase(path, config: RigConfig) -> float:
    """The tick phase ``d`` of a run [s], from its log: the exchange's duration ``io`` less
    the reply's delay and wire time (:attr:`SampledRig.reply_s`), the median over the
    control cycles when the phase is frozen (one cycle to the pattern), the first control
    cycle's otherwise; clipped to the phases a request can have."""
    rig = SampledRig.from_config(config)
    c = read_log(path).columns
    control = np.asarray(c["phase"]) == "control"
    io = np.asarray(c["io"], dtype=float)[control]
    K, _ = rig.pattern()
    d = (float(np.median(io)) if K == 1 else float(io[0])) - rig.reply_s
    w = rig.request_wire_s
    return min(max(d, w), w + rig.tick_s)


def _agree(pred: dict, at_phase: dict, meas: dict) -> bool:
    """The verdicts equal (the prediction's, worst over the tick phases, and at the run's
    phase), and for a stable point the measured decay within :data:`DECAY_TOLERANCE` of
    the prediction at the run's tick phase."""
    if not (pred["stable"] == at_phase["stable"] == meas["stable"]):
        return False
    if not pred["stable"]:
        return True
    d_m, d_p = meas["decay_rate_per_s"], at_phase["decay_rate_per_s"]
    if d_m is None:
        return False
    return d_m > 0 and 1 / DECAY_TOLERANCE <= d_m / d_p <= DECAY_TOLERANCE


def evaluate(point: GridPoint, run: dict, base=EMULATED_CONFIG) -> dict:
    """The prediction (worst over the tick phases; at the run's tick phase; with the
    emulator's mismatched plant) and the measurement of one run, and whether they agree."""
    config = point.config(base)
    phase = run_tick_phase(run["log"], config)
    logs = run.get("logs", [run["log"]])
    meas = measure_log(logs).as_dict()
    if len(logs) > 1:
        # Several seeds: stable only if every run is (a sustained oscillation's phase differs
        # from seed to seed, so their mean would decay); the decay from the mean error, or,
        # where that fit fails, the median of the runs'.
        each = [measure_log(path) for path in logs]
        meas["stable"] = all(m.stable for m in each)
        decays = sorted(m.decay_rate_per_s for m in each if m.decay_rate_per_s is not None)
        if not meas["stable"]:
            meas["decay_rate_per_s"] = None
            # The amplitude a run ends at (the mean of out-of-phase oscillations is smaller).
            meas["envelope_end_m"] = max(m.envelope_end_m for m in each)
        elif meas["decay_rate_per_s"] is None and decays:
            meas["decay_rate_per_s"] = float(np.median(decays))
        meas["per_seed_decay_rate_per_s"] = [m.decay_rate_per_s for m in each]
    pred = predict(point, base=base)
    at_phase = predict(point, base=base, tick_phase_s=phase)
    with_mismatch = predict(point, base=base, mismatch=True, tick_phase_s=phase)
    return {**run, "tick_phase_s": phase, "measured": meas, "predicted": pred,
            "predicted_at_phase": at_phase, "predicted_with_mismatch": with_mismatch,
            "agree": _agree(pred, at_phase, meas)}


def run_validation(out_dir, *, points=None, duration_s: float = 45.0,
                   workers: int | None = None, noise: bool = False, slips: bool = False,
                   seeds: int = 1, base=EMULATED_CONFIG, progress=None) -> dict:
    """Run the grid (default :func:`default_grid`) on the emulator, predict every point,
    write ``OUT/validation.json`` and ``OUT/validation.md``; returns the JSON's content.

    Parameters
    ----------
    out_dir : str or Path
    points : sequence of GridPoint, optional
    duration_s : float
        Control time of each run [s].
    workers : int, optional
        Processes (default: 2, or 1 on a one-core machine); 1 runs in this process.
    noise : bool
        Sensor noise on (the emulator's defaults) or off (the default; see the module).
    slips : bool
        The firmware's slipped ticks on (its measured 13 in 2665) or off (the default;
        see the module).
    seeds : int
        Runs per point, with noise seeds ``0 .. seeds-1``: the point is measured on their
        mean error (:func:`measure_log`), which averages the noise out (with noise on, a
        single run's fit of a fast decay is noise-limited: the error reaches the noise floor
        within a second or two).  Logs ``NAME.csv`` (seed 0), ``NAME_seedK.csv``.
    base : path
        The rig configuration the points change (default ``rig_emulated.toml``).
    progress : callable, optional
        Called with one line per finished run.
    """
    out = Path(out_dir)
    points = tuple(default_grid(base) if points is None else points)
    if not points:
        raise ParameterError("points", points, "at least one grid point")
    if workers is None:
        workers = default_workers()
    workers = integer("workers", workers, lambda v: v >= 1, "an integer >= 1")
    seeds = integer("seeds", seeds, lambda v: v >= 1, "an integer >= 1 (runs per point)")
    for p in points:  # a bad point is refused before anything runs
        p.config(base)
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    say = progress if progress is not None else (lambda line: None)
    def log_of(p, seed):
        return logs / (f"{p.name}.csv" if seed == 0 else f"{p.name}_seed{seed}.csv")

    jobs = [(p, log_of(p, seed), duration_s, noise, slips, base, seed)
            for p in points for seed in range(seeds)]
    wall = time.perf_counter()
    runs = run_jobs(run_point, jobs, workers=workers, on_done=lambda done: say(_line(done)))
    per_point = [runs[k * seeds:(k + 1) * seeds] for k in range(len(points))]
    rows = []
    for p, group in zip(points, per_point):
        first = dict(group[0])
        first["logs"] = [r["log"] for r in group]
        if any(r["status"] != "completed" for r in group):
            bad = next(r for r in group if r["status"] != "completed")
            first.update(status=bad["status"], message=bad["message"])
        rows.append(evaluate(p, first, base))
    summary = {"points": rows, "n_points": len(rows),
               "agree": sum(r["agree"] for r in rows),
               "noise": noise, "slips": slips, "seeds": seeds, "mismatch": True,
               "duration_s": duration_s,
               "setpoint_m": SETPOINT_M, "decay_tolerance": DECAY_TOLERANCE,
               "wall_s": time.perf_counter() - wall}
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "validation.json", json.dumps(summary, indent=2, sort_keys=True) + "\n")
    write_atomic(out / "validation.md", format_table(summary) + "\n")
    return summary


def _line(run: dict) -> str:
    return f"{run['point']['name']}: {run['status']} ({run['wall_s']:.1f} s)"


def _fmt(v, spec=".3g"):
    return "-" if v is None else format(v, spec)


def format_table(summary: dict) -> str:
    """The markdown table of :func:`run_validation`'s result: per point the prediction
    (worst over the tick phases), the prediction at the run's tick phase, the measurement
    (for a loop that does not settle, the amplitude of its sustained oscillation)."""
    head = ("| point | rate [Hz] | k_U | gains | load [g] | predicted (worst phase) "
            "| d [ms] | predicted at d: decay [1/s], f [Hz] | measured "
            "| decay [1/s], f [Hz] | settled [s] | agree |")
    lines = [head, "|" + "---|" * 12]
    for r in summary["points"]:
        p, pr, pa, m = r["point"], r["predicted"], r["predicted_at_phase"], r["measured"]
        gains = ", ".join(f"{k}={v:g}" for k, v in p["gains"].items()) or "experiment"
        k_u = "min-jerk" if p["stepper_mapping"] == "min_jerk_2dt" else f"{p['k_U']:.4g}"
        worst = (f"{'stable' if pr['stable'] else 'unstable'}, "
                 f"{pr['decay_rate_per_s']:.3g} 1/s")
        if m["stable"]:
            meas = f"{_fmt(m['decay_rate_per_s'])}, {m['frequency_hz']:.3g}"
            verdict = "stable"
        else:
            meas = f"oscillates, +-{m['envelope_end_m'] * 1e3:.2g} mm at the end"
            verdict = "unstable"
        lines.append(
            f"| {p['name']} | {p['sample_rate_hz']:g} | {k_u} | {gains} | {p['load_g']:g} "
            f"| {worst} | {r['tick_phase_s'] * 1e3:.1f} "
            f"| {pa['decay_rate_per_s']:.3g}, {pa['frequency_hz']:.3g} | {verdict} | {meas} "
            f"| {_fmt(m['settled_s'], '.1f')} | {'yes' if r['agree'] else 'NO'} |")
    lines.append("")
    lines.append(f"{summary['agree']} of {summary['n_points']} points agree (noise "
                 f"{'on' if summary['noise'] else 'off'}, slipped ticks "
                 f"{'on' if summary.get('slips') else 'off'}, mismatch on, "
                 f"{summary['duration_s']:g} s each"
                 + ("" if summary.get("seeds", 1) == 1 else
                    f", measured on the mean error of {summary['seeds']} noise seeds")
                 + "; a stable point agrees when the measured "
                 f"decay is within x{summary['decay_tolerance']:g} of the one predicted at "
                 "the run's tick phase d).")
    return "\n".join(lines)


# --------------------------------------------------------------------------------------
# the nominal sampled loop, simulated (no firmware, no rounding): for the tests


def simulate_host_loop(config: RigConfig, *, x_star_m: float, load_n: float, cycles: int,
                       tick_phase_s: float, initial: dict, plant_phys=None,
                       physics_dt_s: float = 2e-5, whole_steps: bool = False) -> dict:
    """The host loop's cycle with the host's own pieces -- the filtered differentiator, the
    compiled controller integrating its observer (``EnergyShapingController``), the compiled
    stepper mapping -- and the plant integrated by the emulator's physics (RK4), timed as
    :mod:`bellowpair.verify.sampled` models it (pressures read at the tick, moves spread
    over ``min(tick, T)``), without the serial link, the firmware or whole steps.

    Parameters
    ----------
    initial : dict
        ``{"x", "p", "P"}``: the plant's start (m, kg*m/s, Pa), the controller's
        ``F_hat`` (``"F_hat"``, N), the previous position (``"x_prev"``) and filtered
        velocity (``"xdot"``) the differentiator starts from.
    whole_steps : bool
        Round the targets to whole steps as the host does (``StepAccumulator``, remainder
        carried; no clamps): the rounding the linear model leaves out.

    Returns
    -------
    dict
        ``"t"``, ``"x"``, ``"P"`` (rows of N), ``"F_hat"`` per cycle, before each cycle's
        control (arrays).
    """
    from bellowpair.compiled import Stepper
    from bellowpair.firmware_host.controllers import ControlInput, EnergyShapingController
    from bellowpair.firmware_host.emulator.physics import Load, RigPhysics
    from bellowpair.firmware_host.filters import FilteredDifferentiator

    n = config.n_actuators
    T = config.sample_period_s
    S = config.syringe_area_m2
    Ttick = 1.0 / config.firmware.tick_hz
    Tmv = min(Ttick, T)
    plant = config.phys if plant_phys is None else plant_phys
    phys = RigPhysics(phys=plant, syringe_area_m2=S, dt_s=physics_dt_s,
                      pressure_max_pa=0.5 * plant.Gamma0, load=Load(F_0=load_n),
                      state=[initial["x"], initial["p"], *initial["P"]])
    ctl = EnergyShapingController(config.phys, config.control.gains,
                                  envelope=config.envelope, model=config.compiled_model,
                                  F_hat0_n=initial["F_hat"])
    diff = FilteredDifferentiator(config.filters.velocity_cutoff_hz,
                                  initial_mps=initial.get("xdot", 0.0))
    diff.update(-T, initial.get("x_prev", initial["x"]))
    stepper = Stepper()
    k_U, mapping = config.control.k_U, config.control.stepper_mapping
    held = list(initial["P"])
    prev = [0.0] * n
    x_s = [0.0] * n
    x_s_exact = [0.0] * n
    out = {"t": [], "x": [], "P": [], "F_hat": []}
    d = tick_phase_s
    e_prev = min(max(0.0, d + Tmv - T), d)
    e_new = min(d + Tmv, T)
    ctl._F_hat_dot = initial.get("F_hat_dot", 0.0)
    for k in range(cycles):
        t = k * T
        x = phys.state[0]
        xdot = diff.update(t, x)
        out["t"].append(t)
        out["x"].append(x)
        out["P"].append(list(phys.state[2:]))
        inp = ControlInput(t, T, x, xdot, P_pa=tuple(held), x_star_m=x_star_m,
                           plunger_m=tuple(x_s), plunger_target_m=tuple(x_s))
        o = ctl.step(inp)
        out["F_hat"].append(ctl.F_hat_n)
        new = []
        for j, U in enumerate(o.U_m3ps):
            if mapping == "gain":
                target = stepper.gain(U, x_s[j], k_U, T, S)
            else:
                target = stepper.min_jerk_2dt(U, x_s[j], T, S)
            if whole_steps:
                spm = config.steps_per_m
                q = [round(x_s_exact[j] * spm) / spm, round(target * spm) / spm]
                x_s_exact[j] = target
                new.append(q[1] - q[0])
            else:
                new.append(target - x_s[j])
            x_s[j] = target
        v_prev = [q / Tmv for q in prev]
        v_new = [q / Tmv for q in new]
        zero = [0.0] * n
        if e_prev > 0:
            phys.advance(e_prev, *v_prev)
        if d - e_prev > 0:
            phys.advance(d - e_prev, *zero)
        held = list(phys.state[2:])
        phys.advance(e_new - d, *v_new)
        if T - e_new > 0:
            phys.advance(T - e_new, *zero)
        prev = new
    return {key: np.asarray(v) for key, v in out.items()}
