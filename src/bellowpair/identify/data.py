"""What identification reads from a run log: the measurements on the host's clock, and the
plungers' motion as the firmware made it.

One reader of a host-loop log for the fit (:func:`read_experiment`), with the checks that
refuse a log the fit cannot use (:class:`LogRefused`: too short, a saturated or stuck
sensor, no excitation, another rig, a log written before the loop logged when it read each
reply).

Where each sample was taken (the firmware's facts, ``legacy-syringe-protocol.md``):

* A step reply carries the board's ``millis()`` when it was written, the tick's pressure
  reading and the step count at the tick, before the tick's move.  The tick is
  ``firmware.reply_delay_s`` before the reply (~15 ms, newer firmware).  The board's ticks
  are periodic: a straight line through the replies' ``millis()`` against their tick index
  gives each tick's time on the board's clock to well under the 1 ms of ``millis()``.
* The board's clock is put on the host's by the replies' arrival (``received{j}_s``, log
  time): a reply is read no earlier than its tick plus the reply delay plus its wire time, so
  the offset is the lower envelope of the arrival minus those (the latency's floor).
* From its tick the board moves the count towards the new target, spread over one tick and
  at most ``firmware.steps_per_tick`` a tick, until the target or the next serviced line.
  The target is the one the host sent in the row before the reply's (the row's
  measurements come from the previous exchange).
* The position is the host's own sample at the row's time ``t``.

Units: SI, times in s of log time (0 at the start of control).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bellowpair.model.errors import ParameterError

__all__ = ["Experiment", "PumpSamples", "LogRefused", "read_experiment", "MIN_CONTROL_S",
           "plunger_path", "pressure_spans", "MIN_PRESSURE_SPAN_PA"]

#: The shortest control phase a log may have to be fitted [s].
MIN_CONTROL_S = 10.0
#: The fewest steps a plunger must have moved, and the least pressure change [Pa], in a log.
MIN_TRAVEL_STEPS = 20
MIN_PRESSURE_SPAN_PA = 500.0
#: The rest before control the simulation starts from [s]: its mean readings.
REST_S = 1.0


class LogRefused(ParameterError):
    """A log that identification cannot use: one line saying what is missing."""


@dataclass(frozen=True)
class PumpSamples:
    """One pump's replies on the host's clock.

    Attributes
    ----------
    tick_s : ndarray
        Each reply's tick [s, log time]: the pressure reading and the count.
    steps : ndarray
        The count at the tick, before its move [steps].
    target : ndarray
        The target the tick serviced [steps].
    pressure_pa : ndarray
        The reading, relative to the configured atmosphere [Pa] (from the raw field).
    clock_offset_s : float
        Host (log) time minus board time [s].
    tick_period_s : float
        The board's tick, as fitted [s].
    """

    tick_s: np.ndarray
    steps: np.ndarray
    target: np.ndarray
    pressure_pa: np.ndarray
    clock_offset_s: float
    tick_period_s: float


@dataclass(frozen=True)
class Experiment:
    """One log, ready to fit.

    Attributes
    ----------
    path : Path
    t_s, x_m : ndarray
        The host's position samples [s, m] (control rows).
    pumps : tuple of PumpSamples
        One per actuator, in order.
    t0_s : float
        Where the simulation starts [s]: the first control row.
    x0_m : float
        The payload's position at rest there [m].
    rest_pressure_pa : tuple of float
        Each sensor's mean reading at rest there [Pa, relative to the atmosphere].
    noise_x_m, noise_p_pa : float
        Standard deviations of the position and pressures at rest [m], [Pa] (floored at
        their quantisation).
    steps_per_m : float
    max_rate_steps_per_s : float
        The board's step rate.
    metadata : dict
        The log's sidecar.
    """

    path: Path
    t_s: np.ndarray
    x_m: np.ndarray
    pumps: tuple
    t0_s: float
    x0_m: float
    rest_pressure_pa: tuple
    noise_x_m: float
    noise_p_pa: float
    steps_per_m: float
    max_rate_steps_per_s: float
    tick_period_nominal_s: float
    metadata: dict

    @property
    def n_actuators(self) -> int:
        return len(self.pumps)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t0_s)

    @property
    def n_samples(self) -> int:
        return len(self.t_s) + sum(len(p.tick_s) for p in self.pumps)


def _wire_s(steps, pressure_dmbar, millis) -> np.ndarray:
    """Each step reply's time on the wire [s]: its frame as the protocol encodes it (the
    newer firmware's ``%06d`` count), 10 bits a byte at the protocol's baud rate."""
    from bellowpair.firmware_host.protocol import BAUDRATE, StepReply, encode_frame

    return np.array([len(encode_frame(StepReply(int(n), int(p), int(t)), step_width=6))
                     for n, p, t in zip(steps, pressure_dmbar, millis)]) * 10.0 / BAUDRATE


def _tick_grid(millis_ms: np.ndarray, period_s: float) -> tuple:
    """Each reply's tick time on the board's clock [s] from a line through ``millis()``
    against the tick index, and the fitted period [s].  ``millis()`` is whole ms, floored:
    the line goes through the intervals' middles."""
    m = (millis_ms.astype(float) + 0.5) / 1000.0
    index = np.rint((m - m[0]) / period_s)
    if len(np.unique(index)) < 2:
        return m, period_s
    A = np.vstack([np.ones_like(index), index]).T
    (a, b), *_ = np.linalg.lstsq(A, m, rcond=None)
    fit = a + b * index
    # A board that froze (a limit switch) is not periodic: keep its own times.
    if np.max(np.abs(fit - m)) > 0.002:
        return m, period_s
    return fit, float(b)


def plunger_path(pump: PumpSamples, max_rate: float, tick_s: float) -> tuple:
    """The plunger's motion as the firmware makes it: breakpoints ``(t [s], steps)`` of a
    piecewise-linear path (from each tick, towards its target over one tick at most
    ``max_rate``, until the target or the next tick)."""
    times, counts = [], []
    t, n, a = pump.tick_s, pump.steps.astype(float), pump.target.astype(float)
    for k in range(len(t)):
        times.append(t[k])
        counts.append(n[k])
        distance = a[k] - n[k]
        if distance == 0:
            continue
        rate = min(abs(distance) / tick_s, max_rate)
        end = t[k] + abs(distance) / rate
        if k + 1 < len(t) and end >= t[k + 1]:
            continue  # superseded: the next tick's count is where it got to
        times.append(end)
        counts.append(a[k])
    return np.asarray(times), np.asarray(counts)


def _float(data, name) -> np.ndarray:
    return np.asarray(data[name], dtype=float)


def read_experiment(path, config, *, pressure_span: bool = True) -> Experiment:
    """Read a host-loop log of ``config``'s rig for the fit, refusing what it cannot use
    (``pressure_span=False``: a log whose pressures hardly change, e.g. a calibration
    sweep along the consistent path, is accepted -- the caller checks that another log
    excites them).

    Raises
    ------
    LogRefused
        Another rig's log (model, pumps, syringe), no ``received{j}_s`` columns (a log of
        before), too short a control phase (:data:`MIN_CONTROL_S`), a saturated, wrapped
        or stuck sensor, a plunger that never moved or pressures that never changed.
    """
    from bellowpair.firmware_host.runlog import RunLogError, read_log

    path = Path(path)
    try:
        data = read_log(path)
    except RunLogError as exc:
        raise LogRefused(f"identification log {path}", "unreadable", f"a run log ({exc})") \
            from None
    _check_rig(path, data, config)
    n = config.n_actuators
    missing = [f"received{j}_s" for j in range(1, n + 1) if f"received{j}_s" not in data]
    if missing or "phase" not in data:
        raise LogRefused(f"identification log {path}", f"no column {(missing or ['phase'])[0]}",
                         "a log of the host loop that records when it read each reply (runs "
                         "of this version: bellowpair excite, rig, calibrate)")
    phase = np.asarray(data["phase"])
    control = np.flatnonzero(phase == "control")
    if control.size == 0:
        raise LogRefused(f"identification log {path}", "no control rows",
                         "a run that reached its control phase")
    t_all = _float(data, "t")
    first = int(control[0])
    t_ctl = t_all[control]
    if t_ctl[-1] - t_ctl[0] < MIN_CONTROL_S:
        raise LogRefused(f"identification log {path}",
                         f"{t_ctl[-1] - t_ctl[0]:.3g} s of control",
                         f"at least {MIN_CONTROL_S:g} s (the run stopped early? its end: "
                         f"{data.end_reason})")
    fw = config.firmware
    tick_nominal = 1.0 / fw.tick_hz
    atmosphere_pa = config.control.atmosphere_mbar * 100.0
    # The rows from the last second before control (the rest the simulation starts from;
    # the row before control's target is what the first control reply serviced) to the
    # end.
    before = np.flatnonzero(t_all < t_ctl[0] - REST_S)
    rows = np.arange(int(before[-1]) if before.size else 0, len(t_all))
    pumps = []
    for j in range(1, n + 1):
        raw = _float(data, f"p{j}_raw_dmbar")[rows]
        millis = _float(data, f"millis{j}_ms")[rows]
        received = _float(data, f"received{j}_s")[rows]
        steps = _float(data, f"steps{j}")[rows]
        target_sent = _float(data, f"steps{j}_target")[rows]
        # Row k's reply answered row k-1's target.
        keep = np.arange(1, len(rows))
        keep = keep[np.isfinite(received[keep])]
        # Replies repeat when a cycle reads none new: keep each tick once.
        _, unique = np.unique(millis[keep], return_index=True)
        keep = keep[np.sort(unique)]
        raw_k, millis_k, rec_k = raw[keep], millis[keep], received[keep]
        _check_sensor(path, j, raw_k)
        tick_board, period = _tick_grid(millis_k, tick_nominal)
        wire = _wire_s(steps[keep], raw_k, millis_k)
        offset = float(np.min(rec_k - wire - fw.reply_delay_s - tick_board))
        tick_host = tick_board + offset
        pumps.append(PumpSamples(
            tick_s=tick_host, steps=steps[keep], target=target_sent[keep - 1],
            pressure_pa=raw_k * 10.0 - atmosphere_pa, clock_offset_s=offset,
            tick_period_s=period))
    for j, pump in enumerate(pumps, 1):
        ctl = pump.tick_s >= t_ctl[0]
        travel = np.ptp(pump.steps[ctl]) if ctl.any() else 0.0
        if travel < MIN_TRAVEL_STEPS:
            raise LogRefused(f"identification log {path}",
                             f"plunger {j} moved {travel:.0f} steps",
                             f"an excitation: at least {MIN_TRAVEL_STEPS} steps of every "
                             "plunger's travel (bellowpair excite)")
        span = np.ptp(pump.pressure_pa[ctl])
        if pressure_span and span < MIN_PRESSURE_SPAN_PA:
            raise LogRefused(f"identification log {path}",
                             f"pressure {j} changed {span:.0f} Pa",
                             f"an excitation: at least {MIN_PRESSURE_SPAN_PA:g} Pa of every "
                             "pressure's span (bellowpair excite)")
    x_all = _float(data, "x")
    t_x, x = t_all[control], x_all[control]
    # At rest before control: the hold's second half (or the first control row).
    hold = np.flatnonzero((phase == "hold") & (t_all >= t_ctl[0] - REST_S))
    rest_rows = hold if hold.size >= 3 else control[:1]
    x0 = float(np.mean(x_all[rest_rows]))
    noise_x = float(np.std(x_all[rest_rows])) if rest_rows.size >= 3 else 1e-6
    rest_p, noise_p = [], []
    for pump in pumps:
        before = (pump.tick_s >= t_ctl[0] - REST_S) & (pump.tick_s < t_ctl[0])
        sel = pump.pressure_pa[before] if before.sum() >= 3 else pump.pressure_pa[:1]
        rest_p.append(float(np.mean(sel)))
        noise_p.append(float(np.std(sel)) if sel.size >= 3 else 50.0)
    return Experiment(
        path=path, t_s=t_x, x_m=x, pumps=tuple(pumps), t0_s=float(t_ctl[0]), x0_m=x0,
        rest_pressure_pa=tuple(rest_p),
        noise_x_m=max(noise_x, 1e-7), noise_p_pa=max(float(np.mean(noise_p)), 10.0 / 12 ** 0.5),
        steps_per_m=config.steps_per_m, max_rate_steps_per_s=fw.max_step_rate_steps_per_s,
        tick_period_nominal_s=tick_nominal, metadata=dict(data.metadata))


def pressure_spans(exp: Experiment) -> tuple:
    """Each pressure's span over ``exp``'s control phase [Pa]."""
    return tuple(float(np.ptp(p.pressure_pa[p.tick_s >= exp.t0_s])) for p in exp.pumps)


def _check_sensor(path, j: int, raw: np.ndarray) -> None:
    """Refuse a wrapped (>= 3276.8 mbar), clamped (0) or stuck sensor."""
    from bellowpair.firmware_host.protocol import MAX_PRESSURE_DMBAR

    if np.any(raw <= 0) or np.any(raw >= MAX_PRESSURE_DMBAR):
        bad = raw[(raw <= 0) | (raw >= MAX_PRESSURE_DMBAR)][0]
        raise LogRefused(f"identification log {path}",
                         f"sensor {j} read {bad / 10:g} mbar",
                         f"readings inside the sensor's range (0, "
                         f"{MAX_PRESSURE_DMBAR / 10:g}) mbar: a saturated or wrapped sensor "
                         "cannot be fitted")
    values, counts = np.unique(raw, return_counts=True)
    if counts.max() > 0.9 * raw.size:
        raise LogRefused(f"identification log {path}",
                         f"sensor {j} read {values[np.argmax(counts)] / 10:g} mbar in "
                         f"{counts.max()} of {raw.size} replies",
                         "a sensor that follows the pressure (stuck?)")


def _check_rig(path, data, config) -> None:
    """Refuse a log of another rig: its model, its pumps, its syringe (from the sidecar:
    a log without one cannot say which rig it is of)."""
    if not data.metadata:
        from bellowpair.firmware_host.runlog import sidecar_path

        raise LogRefused(f"identification log {path}", "no sidecar",
                         f"its metadata {sidecar_path(path).name} beside it (the rig, model "
                         "and syringe it was run with)")
    meta = data.metadata
    model = meta.get("model") or {}
    if data.n_actuators != config.n_actuators:
        raise LogRefused(f"identification log {path}", f"{data.n_actuators} pumps",
                         f"a log of this rig's {config.n_actuators} pumps")
    # The model's structure, not its values: a rig run on an identified copy of its model
    # (other parameters, the same actuators) is the same rig.
    if isinstance(model, dict) and model.get("name") is not None:
        theirs = (model.get("name"), tuple(model.get("actuators") or ()))
        mine = (config.model.name, tuple(config.model.actuator_names))
        if theirs != mine:
            raise LogRefused(f"identification log {path}",
                             f"model {theirs[0]} (actuators {', '.join(theirs[1])})",
                             f"a log of this rig's model {mine[0]} (actuators "
                             f"{', '.join(mine[1])}): a log of another rig")
    logged = (meta.get("config") or {}).get("syringe") or {}
    for key, mine in (("steps_per_mm", config.syringe.steps_per_mm),
                      ("inner_diameter_mm", config.syringe.inner_diameter_mm)):
        theirs = logged.get(key)
        if theirs is not None and not math.isclose(float(theirs), float(mine), rel_tol=1e-9):
            raise LogRefused(f"identification log {path}", f"syringe.{key} = {theirs}",
                             f"this rig's syringe.{key} = {mine}: a log of another rig")
