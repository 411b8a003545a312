"""The pressures' common mode in a run log, and how far it drifts (issue: the co-contraction
laws).

Definitions
-----------
Common mode
    Per cycle, from the logged pressures ``P1 .. PN`` [Pa, relative to the run's pressure
    reference]: their mean (``quantity = "mean"``, what the ``cocontraction`` law holds at
    ``P_c``), or their smooth minimum ``-w log(sum_j exp(-P_j/w))`` (``"smooth_min"``, what
    the ``floor`` law holds at ``P_floor``; the model's own function,
    :meth:`~bellowpair.model.backend.Backend.softmin`, evaluated numerically).
Averaged
    Over a centred moving window of :data:`WINDOW_S` (1 s, ~21 cycles at 20.84 Hz): a drift
    is a slow departure; the sensor noise (0.5 mbar on the emulated rig, ~35 Pa on a mean of
    two) and the one-step quantisation of each plunger (~80 Pa of one pressure on the
    emulated rig) are not.  The window is cut at each setpoint segment's ends.
Settled part
    Of each setpoint segment, from its settling instant (the band rule of
    :func:`~.segments.error_statistics`) to its end.  A segment that never settles adds
    nothing.
Drift
    ``drift_pa``: the largest ``|averaged common mode - reference|`` over the settled parts
    of every segment, where the reference is the law's setpoint when it has one (``P_c``,
    ``P_floor``), else the averaged common mode at the first settled instant of the run.
"""

from __future__ import annotations

import numpy as np

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real
from .segments import error_statistics

__all__ = ["WINDOW_S", "QUANTITIES", "common_mode", "moving_average", "common_mode_drift"]

#: The moving average's length [s].
WINDOW_S = 1.0
#: What the common mode is: ``"mean"`` or ``"smooth_min"`` (width ``width_pa``).
QUANTITIES = ("mean", "smooth_min", "min")


def _pressures(data) -> np.ndarray:
    names = []
    j = 1
    while f"P{j}" in data.columns:
        names.append(f"P{j}")
        j += 1
    if not names:
        raise ParameterError("run log pressures", data.path, "a log with columns P1 .. PN")
    return np.vstack([np.asarray(data[name], dtype=float) for name in names])


def common_mode(data, quantity: str = "mean", width_pa: float | None = None) -> np.ndarray:
    """The common mode of every row of ``data`` (a control-phase
    :class:`~bellowpair.firmware_host.runlog.RunLogData`) [Pa], shape ``(rows,)``."""
    P = _pressures(data)
    if quantity == "mean":
        return P.mean(axis=0)
    if quantity == "min":
        return P.min(axis=0)
    if quantity != "smooth_min":
        raise ParameterError("quantity", quantity, f"one of {QUANTITIES}")
    width = real("width_pa", width_pa, lambda v: v > 0, "> 0 Pa (the smooth minimum's)")
    import casadi as ca

    from bellowpair.model.backend import casadi_backend

    value = casadi_backend().softmin([ca.DM(row) for row in P], width)
    return np.asarray(value, dtype=float).ravel()


def moving_average(t: np.ndarray, v: np.ndarray, window_s: float) -> np.ndarray:
    """``v`` averaged over the centred window ``[t - window_s/2, t + window_s/2]`` at every
    sample (``t`` increasing, s; the window shrinks at the ends), shape of ``v``."""
    out = np.empty_like(v)
    c = np.concatenate(([0.0], np.cumsum(v)))
    lo = np.searchsorted(t, t - window_s / 2, side="left")
    hi = np.searchsorted(t, t + window_s / 2, side="right")
    out[:] = (c[hi] - c[lo]) / (hi - lo)
    return out


def common_mode_drift(data, *, quantity: str = "mean", setpoint_pa: float | None = None,
                      width_pa: float | None = None, window_s: float = WINDOW_S) -> dict:
    """How far the common mode of a run drifts once each setpoint has settled (see the
    module's definitions).

    Parameters
    ----------
    data : RunLogData
        A run log (its control phase is used).
    quantity : {"mean", "smooth_min", "min"}
    setpoint_pa : float, optional
        The law's setpoint of that quantity [Pa]; None: the reference is the averaged value
        at the first settled instant.
    width_pa : float, optional
        The smooth minimum's width [Pa] (``"smooth_min"`` only).
    window_s : float
        The moving average's length [s], > 0.

    Returns
    -------
    dict
        ``quantity``, ``setpoint_pa``, ``reference_pa``, ``drift_pa`` (None if no segment
        settled), ``relative_drift`` (``drift_pa / |reference_pa|``, None for a zero
        reference), ``window_s`` and per segment ``{x_star_m, settled, low_pa, high_pa}``
        (the averaged common mode's range over its settled part).
    """
    window_s = real("window_s", window_s, lambda v: v > 0, "> 0 s")
    if setpoint_pa is not None:
        setpoint_pa = real("setpoint_pa", setpoint_pa, None, "a finite pressure in Pa")
    ctl = data.control_only()
    stats = error_statistics(ctl)
    t = np.asarray(ctl["t"], dtype=float)
    value = common_mode(ctl, quantity, width_pa)
    reference = setpoint_pa
    drift = None
    segments = []
    for seg in stats.segments:
        rows = slice(seg.segment.first, seg.segment.stop)
        avg = moving_average(t[rows], value[rows], window_s)
        entry = {"x_star_m": seg.segment.x_star_m, "settled": seg.settled, "low_pa": None,
                 "high_pa": None}
        if seg.settled:
            part = avg[t[rows] >= seg.settled_at_s]
            if reference is None:
                reference = float(part[0])
            worst = float(np.max(np.abs(part - reference)))
            drift = worst if drift is None else max(drift, worst)
            entry.update(low_pa=float(part.min()), high_pa=float(part.max()))
        segments.append(entry)
    relative = (None if drift is None or reference is None or reference == 0
                else drift / abs(reference))
    return {"quantity": quantity, "setpoint_pa": setpoint_pa, "reference_pa": reference,
            "drift_pa": drift, "relative_drift": relative, "window_s": window_s,
            "width_pa": width_pa, "segments": segments}
