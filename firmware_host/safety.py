"""The host's checks on what a pump reports, in one place for calibration and the loop.

:class:`PressureGuard` -- one pump's pressure readings, frame by frame:

- a negative field is the 16-bit field wrapped (the firmware prints pressure x 10 in a signed
  16-bit integer): at least 3276.8 mbar absolute, an over-pressure, named as such;
- a reading above the configured limit is an over-pressure;
- a change faster than ``max_rate_pa_per_s`` between consecutive frames (over the board's
  ``millis()``, at least one firmware tick apart) is implausible: 6553.6-9830.3 mbar alias
  into ordinary-looking 0-3276.7 mbar fields, and a real pressure does not jump.

:func:`limit_switch_hit` -- the newer firmware's limit-switch signature (measured): the board
freezes ~0.43 s with its clock stopped, its step count jumps 2 mm back, then runs back up to
the target while the driver is disabled.  A count that leaves the span between its previous
value and its target by more than the tolerance can only be that.
"""

from __future__ import annotations

from bellowpair.model.validate import real

from .errors import PressureFault

__all__ = ["PressureGuard", "limit_switch_hit"]


class PressureGuard:
    """Checks one pump's successive pressure readings (see the module docstring).

    Parameters
    ----------
    limit_abs_pa : float
        The largest absolute pressure allowed [Pa].
    max_rate_pa_per_s : float
        The largest plausible rate of change [Pa/s].
    min_dt_s : float
        The shortest time over which a rate is taken [s] (one firmware tick: two frames of
        one tick carry the pressure of that tick).
    port, key : str, optional
        Where the frames come from, for the messages.
    """

    def __init__(self, limit_abs_pa: float, max_rate_pa_per_s: float, min_dt_s: float, *,
                 port: str | None = None, key: str | None = None):
        self.limit_abs_pa = real("PressureGuard.limit_abs_pa", limit_abs_pa, lambda v: v > 0,
                                 "> 0 Pa")
        self.max_rate_pa_per_s = real("PressureGuard.max_rate_pa_per_s", max_rate_pa_per_s,
                                      lambda v: v > 0, "> 0 Pa/s")
        self.min_dt_s = real("PressureGuard.min_dt_s", min_dt_s, lambda v: v > 0, "> 0 s")
        self.port, self.key = port, key
        self._last = None  # the last frame that passed

    @classmethod
    def for_pump(cls, config, pump) -> "PressureGuard":
        """The guard a rig configuration asks for (``safety.pressure_limit_abs_mbar``,
        ``safety.max_pressure_rate_mbar_per_s``, one ``firmware.tick_hz`` tick), for
        ``pump`` (its ``port`` and ``key`` name the messages)."""
        return cls(config.pressure_limit_abs_pa, config.safety.max_pressure_rate_pa_per_s,
                   1.0 / config.firmware.tick_hz, port=pump.port, key=pump.key)

    def _fault(self, kind: str, message: str, frame) -> PressureFault:
        return PressureFault(kind, message, frame, port=self.port, key=self.key)

    def check(self, frame, what: str = "pressure") -> None:
        """Check ``frame``'s pressure (any frame with ``pressure_dmbar`` and ``millis_ms``).

        Raises
        ------
        PressureFault
            ``kind`` ``"over_pressure"`` (a wrapped field or above the limit) or
            ``"pressure_jump"``; the frame is not taken as the new previous reading.
        """
        if frame.wrapped:
            raise self._fault("over_pressure", f"{what} field {frame.pressure_dmbar} is "
                              "negative: the firmware's 16-bit pressure field wrapped, the "
                              "pressure is at least 3276.8 mbar absolute (over-pressure)",
                              frame)
        p = frame.pressure_abs_pa
        if p > self.limit_abs_pa:
            raise self._fault("over_pressure", f"{what} {p / 100:.1f} mbar absolute, above "
                              f"the limit {self.limit_abs_pa / 100:g} mbar "
                              "(safety.pressure_limit_abs_mbar)", frame)
        last = self._last
        if last is not None:
            dt = max(self.min_dt_s, (frame.millis_ms - last.millis_ms) / 1000.0)
            rate = abs(p - last.pressure_abs_pa) / dt
            if rate > self.max_rate_pa_per_s:
                raise self._fault("pressure_jump", f"{what} jumped from "
                                  f"{last.pressure_abs_pa / 100:.1f} to {p / 100:.1f} mbar "
                                  f"absolute in {dt * 1e3:.0f} ms ({rate / 100:.0f} mbar/s, "
                                  f"above the plausible {self.max_rate_pa_per_s / 100:g} "
                                  "mbar/s: safety.max_pressure_rate_mbar_per_s): an aliased "
                                  "reading of 6553.6-9830.3 mbar looks like this", frame)
        self._last = frame


def limit_switch_hit(previous_steps: int, target_steps: int, steps: int,
                     tolerance_steps: int) -> bool:
    """Whether a step count shows the newer firmware's limit-switch jump.

    Between two replies the count moves from ``previous_steps`` towards ``target_steps``
    and nowhere else; after a limit switch it jumps 2 mm back, away from both.

    Parameters
    ----------
    previous_steps : int
        The count of the previous reply [steps].
    target_steps : int
        The target in force [steps].
    steps : int
        The count now [steps].
    tolerance_steps : int
        How far outside that span a count may lie [steps].
    """
    low, high = sorted((previous_steps, target_steps))
    return steps < low - tolerance_steps or steps > high + tolerance_steps
