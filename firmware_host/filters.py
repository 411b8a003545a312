"""Discrete filters for the host loop: pure state machines, no clock of their own.

The loop's sample period varies from cycle to cycle (serial latency, the newer firmware's
tick), so the filters that the host loop uses are first-order *continuous* filters discretised
exactly for the ``dt`` of each call, not difference equations with constants fixed for one
rate:

- :class:`LowPass` -- ``tau dy/dt = u - y``, ``tau = 1 / (2 pi cutoff_hz)``, for a pressure
  (or any signal).
- :class:`FilteredDifferentiator` -- velocity from timestamped position samples: the same
  low-pass applied to the difference quotient.
- :class:`Passthrough` -- the same interface, no filtering (``pressure_cutoff_hz = "off"``).

For comparison, :class:`LegacyTustinFilter` is the experiments' host's fixed-coefficient
filter ``y <- a y + b (u + u_prev)``, with the two coefficient sets of that code
(:data:`LEGACY_VELOCITY`, :data:`LEGACY_PRESSURE`); its coefficients assume one fixed rate.
At the paper's 20.84 Hz their -3 dB cut-offs are 0.2083 Hz (velocity) and 0.5213 Hz
(pressure), see :meth:`LegacyTustinFilter.cutoff_hz`.

Every ``update`` checks its input before it changes any state: a non-finite value, or a
``dt``/timestamp that does not advance, raises
:class:`~bellowpair.model.errors.ParameterError` and leaves the filter as it was.
"""

from __future__ import annotations

import math

from bellowpair.model.errors import ParameterError
from bellowpair.model.validate import real

__all__ = ["LowPass", "FilteredDifferentiator", "Passthrough", "LegacyTustinFilter",
           "LEGACY_VELOCITY", "LEGACY_PRESSURE", "make_lowpass", "time_constant_s"]


def _cutoff(name: str, cutoff_hz) -> float:
    return real(name, cutoff_hz, lambda f: f > 0, "> 0 Hz")


def time_constant_s(cutoff_hz: float) -> float:
    """Time constant of a first-order low-pass whose -3 dB cut-off is ``cutoff_hz``.

    ``tau = 1 / (2 pi f_c)`` [s]: ``|H(j 2 pi f_c)| = 1 / sqrt(1 + 1) = -3.01 dB`` for
    ``H(s) = 1 / (1 + tau s)``.
    """
    return 1.0 / (2.0 * math.pi * _cutoff("cutoff_hz", cutoff_hz))


class LowPass:
    """First-order low-pass ``tau dy/dt = u - y``, discretised exactly for each call's ``dt``.

    The -3 dB cut-off is ``cutoff_hz`` (``tau = 1 / (2 pi cutoff_hz)``), DC gain 1.  With
    ``a = exp(-dt / tau)`` the state-space solution over one interval is

    - ``hold="linear"`` (default; first-order hold: the input is taken as varying linearly
      between two samples, the natural assumption for a sampled physical signal)::

          y_k = a y_{k-1} + (1 - a) u_k + (a - (1 - a) tau / dt) (u_k - u_{k-1})

    - ``hold="step"`` (the input is taken as constant at its new value ``u_k`` over the
      interval that ends at sample ``k``, e.g. an average over that interval)::

          y_k = a y_{k-1} + (1 - a) u_k

    Both are exact for their input model and stable for every ``dt > 0``; for a well-sampled
    signal (``dt << 1/f``) both give the continuous filter's response, -3 dB at
    ``cutoff_hz``.

    Parameters
    ----------
    cutoff_hz : float
        -3 dB cut-off [Hz], > 0.
    hold : {"linear", "step"}
        The input's model between samples (see above).
    initial : float, optional
        Initial output.  Default: the first sample (no start-up transient).

    Attributes
    ----------
    cutoff_hz, tau_s : float
        The cut-off [Hz] and time constant [s].
    value : float or None
        The last output (``initial`` or None before the first sample).
    """

    def __init__(self, cutoff_hz: float, *, hold: str = "linear", initial: float | None = None):
        self.cutoff_hz = _cutoff("LowPass.cutoff_hz", cutoff_hz)
        self.tau_s = 1.0 / (2.0 * math.pi * self.cutoff_hz)
        if hold not in ("linear", "step"):
            raise ParameterError("LowPass.hold", hold, "'linear' or 'step'")
        self.hold = hold
        self._initial = None if initial is None else real("LowPass.initial", initial)
        self.reset()

    def __repr__(self) -> str:
        return f"LowPass(cutoff_hz={self.cutoff_hz!r}, hold={self.hold!r})"

    def reset(self) -> None:
        """Forget every sample (back to ``initial``)."""
        self.value = self._initial
        self._last_input: float | None = None

    def update(self, value: float, dt_s: float) -> float:
        """Feed one sample taken ``dt_s`` after the previous one; return the filtered value.

        Parameters
        ----------
        value : float
            The new sample (any unit; the output has the same).
        dt_s : float
            Time since the previous sample [s], > 0.  Ignored for the first sample without
            ``initial``, which becomes the output as it is.

        Raises
        ------
        ParameterError
            ``value`` not finite, or ``dt_s`` not a finite positive time; the state is then
            unchanged.
        """
        u = real("LowPass input", value)
        first = self._last_input is None
        if first and self.value is None:
            self.value, self._last_input = u, u
            return u
        dt_s = real("LowPass dt_s", dt_s, lambda dt: dt > 0, "a finite time > 0 s since the "
                    "previous sample")
        a = math.exp(-dt_s / self.tau_s)
        b = -math.expm1(-dt_s / self.tau_s)  # 1 - a, accurate for dt << tau
        y = a * self.value + b * u
        if self.hold == "linear" and not first:
            y += (a - b * self.tau_s / dt_s) * (u - self._last_input)
        self.value, self._last_input = y, u
        return y


class Passthrough:
    """No filtering, with :class:`LowPass`'s interface (for ``cutoff_hz = "off"``)."""

    cutoff_hz = None

    def __init__(self):
        self.value: float | None = None

    def __repr__(self) -> str:
        return "Passthrough()"

    def reset(self) -> None:
        self.value = None

    def update(self, value: float, dt_s: float | None = None) -> float:
        """Return ``value`` (checked finite); ``dt_s`` is ignored."""
        self.value = real("Passthrough input", value)
        return self.value


def make_lowpass(cutoff_hz: float | None, **kwargs) -> LowPass | Passthrough:
    """A :class:`LowPass` at ``cutoff_hz``, or a :class:`Passthrough` for None ("off")."""
    return Passthrough() if cutoff_hz is None else LowPass(cutoff_hz, **kwargs)


class FilteredDifferentiator:
    """Velocity from timestamped position samples: a first-order low-pass of the difference
    quotient.

    For samples ``(t_k, x_k)`` the difference quotient ``v_k = (x_k - x_{k-1}) / (t_k -
    t_{k-1})`` is the exact mean velocity over the interval (the exact derivative of the
    piecewise-linear interpolation of the samples), so it is filtered with the ``"step"``
    hold of :class:`LowPass`::

        xdot_k = a xdot_{k-1} + (1 - a) v_k,   a = exp(-(t_k - t_{k-1}) / tau)

    which is the continuous ``s / (1 + tau s)`` applied to that interpolation, exactly, for
    any (varying) sample spacing.  The -3 dB cut-off of the velocity estimate is
    ``cutoff_hz`` (``tau = 1 / (2 pi cutoff_hz)``): below it the output is the derivative,
    above it the derivative attenuated by 20 dB per decade, so measurement noise, which
    raw differencing amplifies in proportion to frequency, is flattened out.  The price is a
    lag of about ``tau`` (the paper's note that raw differentiation made the force estimate
    noisy is why the filter exists; the cut-off sets the trade).

    Parameters
    ----------
    cutoff_hz : float
        -3 dB cut-off of the velocity estimate [Hz], > 0.
    initial_mps : float
        The velocity returned for the first sample and the filter's initial state [m/s]
        (0: the rig starts at rest after calibration).

    Attributes
    ----------
    cutoff_hz, tau_s : float
    value : float
        The last velocity estimate [m/s].
    samples : int
        Samples seen.
    """

    def __init__(self, cutoff_hz: float, *, initial_mps: float = 0.0):
        self.cutoff_hz = _cutoff("FilteredDifferentiator.cutoff_hz", cutoff_hz)
        self.tau_s = 1.0 / (2.0 * math.pi * self.cutoff_hz)
        self._initial = real("FilteredDifferentiator.initial_mps", initial_mps, allowed="[m/s]")
        self.reset()

    def __repr__(self) -> str:
        return f"FilteredDifferentiator(cutoff_hz={self.cutoff_hz!r})"

    def reset(self) -> None:
        """Forget every sample."""
        self.value = self._initial
        self.samples = 0
        self._t: float | None = None
        self._x: float | None = None

    def update(self, t_s: float, x_m: float) -> float:
        """Feed the position ``x_m`` [m] sampled at time ``t_s`` [s]; return the velocity
        estimate [m/s].

        The first sample returns ``initial_mps`` (no difference yet).  Timestamps are the
        source's own (e.g. NatNet frame times), any origin, strictly increasing.

        Raises
        ------
        ParameterError
            A non-finite time or position, or a timestamp that does not increase (a repeated
            or out-of-order frame: a stale position source is the caller's business, and
            must not produce a zero or infinite velocity); the state is then unchanged.
        """
        t = real("FilteredDifferentiator t_s", t_s, allowed="[s]")
        x = real("FilteredDifferentiator x_m", x_m, allowed="[m]")
        if self._t is None:
            self._t, self._x, self.samples = t, x, 1
            return self.value
        if not t > self._t:
            raise ParameterError("FilteredDifferentiator t_s", t,
                                 f"a time after the previous sample's t_s = {self._t!r} s "
                                 "(timestamps must increase strictly)")
        dt = t - self._t
        v = (x - self._x) / dt
        if not math.isfinite(v):
            raise ParameterError("FilteredDifferentiator difference quotient", v,
                                 f"a finite velocity (dt = {dt!r} s)")
        a = math.exp(-dt / self.tau_s)
        self.value = a * self.value - math.expm1(-dt / self.tau_s) * v
        self._t, self._x = t, x
        self.samples += 1
        return self.value


#: The experiments' host: ``v_f <- 0.9391 v_f + 0.03047 (v + v_prev)``, on the raw
#: difference quotient ``v`` (cut-off 0.2083 Hz at 20.84 Hz).
LEGACY_VELOCITY = (0.9391, 0.03047)
#: The experiments' host: ``P_f <- 0.854 P_f + 0.073 (P + P_prev)`` (0.5213 Hz at 20.84 Hz).
LEGACY_PRESSURE = (0.854, 0.073)


class LegacyTustinFilter:
    """The experiments' host's fixed filter ``y_k = a y_{k-1} + b (u_k + u_{k-1})``.

    ``H(z) = b (1 + z^-1) / (1 - a z^-1)``: the bilinear (Tustin) transform of a first-order
    low-pass, for one fixed sample rate.  Its DC gain is ``2 b / (1 - a)`` (1.00066 for
    :data:`LEGACY_VELOCITY`, 1 for :data:`LEGACY_PRESSURE`, to the printed digits).

    **Cut-off, derived.**  With ``theta = 2 pi f / f_s``,
    ``|H|^2 = 2 b^2 (1 + cos theta) / (1 - 2 a cos theta + a^2)``.  Setting it to half the
    DC value ``2 b^2 / (1 - a)^2`` gives ``(1 + c)(1 - a)^2 = 1 - 2 a c + a^2``, i.e.
    ``cos theta_c = 2 a / (1 + a^2)``, equivalently ``tan(theta_c / 2) = (1 - a) / (1 + a)``
    (the bilinear transform's frequency warping of the analog pole ``(2 f_s)(1 - a)/(1 + a)``);
    it does not depend on ``b``.  So ``f_c = f_s / pi * atan((1 - a) / (1 + a))``:

    ==============  =========  ===================  ===================
    filter          a          f_c at 20.84 Hz      f_c at 120 Hz
    ==============  =========  ===================  ===================
    velocity        0.9391     0.2083 Hz            1.199 Hz
    pressure        0.854      0.5213 Hz            3.002 Hz
    ==============  =========  ===================  ===================

    (``tests/firmware_host/test_filters.py`` checks these against the measured gain of the
    filter.) The coefficients fix ``f_c / f_s``: run at another rate, the same code filters
    at another cut-off, which is why the host loop uses :class:`LowPass` instead.

    Parameters
    ----------
    a, b : float
        The coefficients; ``|a| < 1`` (stable), ``b != 0``.
    initial : float, optional
        Initial output and previous input.  Default: the first sample (steady state at it).
    """

    def __init__(self, a: float, b: float, *, initial: float | None = None):
        self.a = real("LegacyTustinFilter.a", a, lambda v: abs(v) < 1, "|a| < 1 (a stable pole)")
        self.b = real("LegacyTustinFilter.b", b, lambda v: v != 0, "b != 0")
        self._initial = (None if initial is None
                         else real("LegacyTustinFilter.initial", initial))
        self.reset()

    @classmethod
    def velocity(cls, **kwargs) -> "LegacyTustinFilter":
        """The experiments' velocity filter, :data:`LEGACY_VELOCITY`."""
        return cls(*LEGACY_VELOCITY, **kwargs)

    @classmethod
    def pressure(cls, **kwargs) -> "LegacyTustinFilter":
        """The experiments' pressure filter, :data:`LEGACY_PRESSURE`."""
        return cls(*LEGACY_PRESSURE, **kwargs)

    def __repr__(self) -> str:
        return f"LegacyTustinFilter(a={self.a!r}, b={self.b!r})"

    @property
    def dc_gain(self) -> float:
        """``H(1) = 2 b / (1 - a)``."""
        return 2.0 * self.b / (1.0 - self.a)

    def cutoff_hz(self, sample_rate_hz: float) -> float:
        """The -3 dB frequency (relative to the DC gain) at ``sample_rate_hz`` [Hz]:
        ``f_s / pi * atan((1 - a) / (1 + a))`` (derivation in the class docstring)."""
        fs = _cutoff("sample_rate_hz", sample_rate_hz)
        return fs / math.pi * math.atan((1.0 - self.a) / (1.0 + self.a))

    def gain(self, frequency_hz: float, sample_rate_hz: float) -> float:
        """``|H(exp(j 2 pi f / f_s))|``, the filter's gain at ``frequency_hz``."""
        theta = 2.0 * math.pi * frequency_hz / sample_rate_hz
        z_inv = complex(math.cos(theta), -math.sin(theta))
        return abs(self.b * (1 + z_inv) / (1 - self.a * z_inv))

    def reset(self) -> None:
        self.value = self._initial
        self._last_input = self._initial

    def update(self, value: float) -> float:
        """Feed one sample (at the filter's fixed rate); return the filtered value."""
        u = real("LegacyTustinFilter input", value)
        if self.value is None:
            self.value = self._last_input = u
            return u
        self.value = self.a * self.value + self.b * (u + self._last_input)
        self._last_input = u
        return self.value
