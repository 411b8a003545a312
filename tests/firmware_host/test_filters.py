"""firmware_host.filters: the exact-discretisation low-pass and filtered differentiator, and
the experiments' fixed Tustin filters with their derived cut-offs."""

import math

import numpy as np
import pytest

from bellowpair.firmware_host.filters import (LEGACY_PRESSURE, LEGACY_VELOCITY,
                                              FilteredDifferentiator, LegacyTustinFilter,
                                              LowPass, Passthrough, make_lowpass,
                                              time_constant_s)
from bellowpair.model.errors import ParameterError

PAPER_RATE_HZ = 20.84
MINUS_3DB = 20 * math.log10(1 / math.sqrt(2))  # -3.0103 dB


def _amplitude(t, y, f):
    """Least-squares amplitude of the f-Hz component of y(t) (with an offset)."""
    w = 2 * np.pi * f
    basis = np.column_stack([np.sin(w * t), np.cos(w * t), np.ones_like(t)])
    coef, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return math.hypot(coef[0], coef[1])


def _jittered_times(rng, n, dt, jitter=0.3):
    steps = dt * (1 + jitter * rng.uniform(-1, 1, n - 1))
    return np.concatenate([[0.0], np.cumsum(steps)])


# ------------------------------------------------------------------------------ LowPass

def test_time_constant_is_that_of_the_cutoff():
    assert time_constant_s(1.0) == pytest.approx(1 / (2 * math.pi))
    assert LowPass(2.0).tau_s == pytest.approx(1 / (4 * math.pi))


@pytest.mark.parametrize("hold", ["linear", "step"])
def test_lowpass_dc_gain_is_one(rng, hold):
    lp = LowPass(1.0, hold=hold, initial=0.0)
    t = _jittered_times(rng, 3000, 0.01)
    for dt in np.diff(t):
        y = lp.update(3.7, float(dt))
    assert y == pytest.approx(3.7, rel=1e-12)  # 30 s = 190 time constants


@pytest.mark.parametrize("hold", ["linear", "step"])
def test_lowpass_is_minus_3_db_at_its_cutoff(rng, hold):
    f_c = 1.5
    t = _jittered_times(rng, 30_000, 1e-3)  # dt << 1/f: 1.5e-3 of a period
    u = np.sin(2 * np.pi * f_c * t)
    lp = LowPass(f_c, hold=hold)
    y = np.array([lp.update(float(u[0]), 0.0)]
                 + [lp.update(float(v), float(dt)) for v, dt in zip(u[1:], np.diff(t))])
    steady = t > 10 / f_c  # after 10 periods (70 time constants): no transient left
    gain_db = 20 * math.log10(_amplitude(t[steady], y[steady], f_c))
    assert gain_db == pytest.approx(MINUS_3DB, abs=0.2)
    # and a decade above: -20 dB per decade (first order)
    f = 10 * f_c
    u = np.sin(2 * np.pi * f * t)
    lp = LowPass(f_c, hold=hold)
    y = np.array([lp.update(float(u[0]), 0.0)]
                 + [lp.update(float(v), float(dt)) for v, dt in zip(u[1:], np.diff(t))])
    gain_db = 20 * math.log10(_amplitude(t[steady], y[steady], f))
    assert gain_db == pytest.approx(10 * math.log10(1 / 101), abs=0.2)  # -20.04 dB


@pytest.mark.parametrize("hold", ["linear", "step"])
def test_lowpass_step_response_has_the_time_constant(rng, hold):
    """A unit step from 0 follows 1 - exp(-t/tau) exactly, whatever the sample spacing."""
    lp = LowPass(0.8, hold=hold, initial=0.0)
    t = _jittered_times(rng, 400, 0.02, jitter=0.9)[1:]
    prev, out = 0.0, []
    for tk in t:
        out.append(lp.update(1.0, float(tk - prev)))
        prev = tk
    expected = 1 - np.exp(-t / lp.tau_s)
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-12)
    # the time constant read off the response: where it crosses 1 - 1/e
    crossing = np.interp(1 - math.exp(-1), out, t)
    assert crossing == pytest.approx(lp.tau_s, rel=2e-3)


def test_lowpass_linear_hold_is_exact_for_a_ramp(rng):
    """For an input linear between samples, the 'linear' hold gives the continuous filter's
    output exactly: for u = c t from y(0) = 0, y = c (t - tau (1 - exp(-t/tau)))."""
    lp = LowPass(0.5, hold="linear")
    t = _jittered_times(rng, 300, 0.05, jitter=0.8)
    c = 2.5
    assert lp.update(0.0, 0.0) == 0.0  # the ramp's first sample, at t = 0
    out = [lp.update(c * tk, tk - tp) for tp, tk in zip(t[:-1], t[1:])]
    tau = lp.tau_s
    expected = c * (t[1:] - tau * (1 - np.exp(-t[1:] / tau)))
    np.testing.assert_allclose(out, expected, rtol=1e-10, atol=1e-12)
    # the step hold lags by about half a sample there
    lp_step = LowPass(0.5, hold="step")
    lp_step.update(0.0, 0.0)
    out_step = [lp_step.update(c * tk, tk - tp) for tp, tk in zip(t[:-1], t[1:])]
    assert max(abs(np.array(out_step) - expected)) > 1e-3


def test_lowpass_first_sample_passes_and_errors_leave_state():
    lp = LowPass(1.0)
    assert lp.value is None
    assert lp.update(2.0, float("nan")) == 2.0  # the first sample: no dt needed
    with pytest.raises(ParameterError, match=r"LowPass dt_s = 0 .*a finite time > 0 s"):
        lp.update(5.0, 0)
    with pytest.raises(ParameterError, match=r"LowPass dt_s = -0.1 .*> 0 s"):
        lp.update(5.0, -0.1)
    with pytest.raises(ParameterError, match=r"LowPass input = nan .*finite"):
        lp.update(float("nan"), 0.1)
    assert lp.value == 2.0
    assert lp.update(2.0, 0.1) == pytest.approx(2.0)
    lp.reset()
    assert lp.value is None


@pytest.mark.parametrize("bad", [0, -1.0, float("inf"), float("nan"), True, "2"])
def test_lowpass_refuses_a_bad_cutoff(bad):
    with pytest.raises(ParameterError, match=r"LowPass.cutoff_hz = .* > 0 Hz"):
        LowPass(bad)


def test_lowpass_refuses_an_unknown_hold():
    with pytest.raises(ParameterError, match=r"LowPass.hold = 'zoh' .*'linear' or 'step'"):
        LowPass(1.0, hold="zoh")


def test_passthrough_and_make_lowpass():
    assert isinstance(make_lowpass(None), Passthrough)
    assert isinstance(make_lowpass(3.0), LowPass)
    p = make_lowpass(None)
    assert p.update(1.25, 0.05) == 1.25
    with pytest.raises(ParameterError, match="Passthrough input = inf"):
        p.update(float("inf"))


# -------------------------------------------------------------- FilteredDifferentiator

def test_differentiator_of_a_ramp_converges_to_the_slope(rng):
    slope = 2e-3  # m/s
    d = FilteredDifferentiator(2.0)
    t = 100.0 + _jittered_times(rng, 200, 1 / PAPER_RATE_HZ, jitter=0.5)  # any time origin
    out = [d.update(float(tk), 0.001 + slope * (tk - 100.0)) for tk in t]
    assert out[0] == 0.0  # the first sample: no difference yet, initial_mps
    # exactly the continuous filter's response to a velocity step at the first sample
    expected = slope * (1 - np.exp(-(t - t[0]) / d.tau_s))
    np.testing.assert_allclose(out, expected, rtol=1e-9, atol=1e-15)
    assert out[-1] == pytest.approx(slope, rel=1e-9)  # 9.5 s = 120 time constants
    assert d.samples == 200


def test_differentiator_is_minus_3_db_at_its_cutoff():
    f_c = 1.0
    dt = 1e-3
    t = np.arange(0, 20, dt)
    x = np.sin(2 * np.pi * f_c * t) / (2 * np.pi * f_c)  # velocity amplitude 1 m/s
    d = FilteredDifferentiator(f_c)
    v = np.array([d.update(float(tk), float(xk)) for tk, xk in zip(t, x)])
    steady = t > 5
    gain_db = 20 * math.log10(_amplitude(t[steady], v[steady], f_c))
    assert gain_db == pytest.approx(MINUS_3DB, abs=0.2)


def test_differentiator_attenuates_noise_compared_with_raw_differencing():
    """OptiTrack-like noise (10 um) on a slow motion, sampled at the paper's 20.84 Hz."""
    rng = np.random.default_rng(4)
    dt = 1 / PAPER_RATE_HZ
    t = np.arange(0, 60, dt)
    f = 0.1
    x_true = 1e-3 * np.sin(2 * np.pi * f * t)
    v_true = 1e-3 * 2 * np.pi * f * np.cos(2 * np.pi * f * t)
    x = x_true + rng.normal(0, 1e-5, t.size)
    raw = np.diff(x) / dt
    raw_error = raw - 0.5 * (v_true[1:] + v_true[:-1])  # raw differencing: mid-interval
    d = FilteredDifferentiator(1.0)
    v = np.array([d.update(float(tk), float(xk)) for tk, xk in zip(t, x)])[1:]
    settled = t[1:] > 5
    filt_error = v - v_true[1:]
    ratio = np.std(filt_error[settled]) / np.std(raw_error[settled])
    # white noise through the differentiator: its power grows with f^2 up to Nyquist for raw
    # differencing, but stops at 1 Hz with the filter
    assert ratio < 0.35, ratio
    assert np.std(raw_error[settled]) == pytest.approx(math.sqrt(2) * 1e-5 / dt, rel=0.1)


def test_differentiator_refuses_timestamps_that_do_not_increase():
    d = FilteredDifferentiator(2.0)
    d.update(1.0, 0.0)
    v = d.update(1.1, 1e-4)
    with pytest.raises(ParameterError, match=r"FilteredDifferentiator t_s = 1.1 .*after the "
                                             r"previous sample's t_s = 1.1 s"):
        d.update(1.1, 2e-4)
    with pytest.raises(ParameterError, match=r"t_s = 1.05 .*strictly"):
        d.update(1.05, 2e-4)
    with pytest.raises(ParameterError, match=r"FilteredDifferentiator x_m = nan"):
        d.update(1.2, float("nan"))
    with pytest.raises(ParameterError, match=r"FilteredDifferentiator t_s = inf"):
        d.update(float("inf"), 0.0)
    assert d.value == v and d.samples == 2  # unchanged by the refused samples
    assert d.update(1.2, 2e-4) == pytest.approx(
        math.exp(-0.1 / d.tau_s) * v + (1 - math.exp(-0.1 / d.tau_s)) * 1e-3)


def test_differentiator_initial_value_and_reset():
    d = FilteredDifferentiator(2.0, initial_mps=0.5)
    assert d.update(0.0, 0.0) == 0.5
    d.update(0.1, 0.0)
    d.reset()
    assert d.samples == 0 and d.value == 0.5
    with pytest.raises(ParameterError, match=r"FilteredDifferentiator.cutoff_hz = -2"):
        FilteredDifferentiator(-2)


# ---------------------------------------------------------------- legacy Tustin filters

def _measured_gain(filt, f, fs, n=6000):
    t = np.arange(n) / fs
    u = np.sin(2 * np.pi * f * t)
    y = np.array([filt.update(float(v)) for v in u])
    keep = t > t[-1] / 2
    return _amplitude(t[keep], y[keep], f)


@pytest.mark.parametrize("coefficients, cutoff_hz", [(LEGACY_VELOCITY, 0.20827),
                                                     (LEGACY_PRESSURE, 0.52131)])
def test_legacy_filter_cutoff_at_the_papers_rate(coefficients, cutoff_hz):
    """The derived f_c = f_s/pi atan((1 - a)/(1 + a)) is where the filter, run at 20.84 Hz,
    is 3.01 dB below its DC gain."""
    filt = LegacyTustinFilter(*coefficients)
    f_c = filt.cutoff_hz(PAPER_RATE_HZ)
    print(f"legacy filter a={filt.a}, b={filt.b}: -3 dB at {f_c:.4f} Hz at {PAPER_RATE_HZ} Hz "
          f"(tau = {1 / (2 * math.pi * f_c):.3f} s), DC gain {filt.dc_gain:.6f}")
    assert f_c == pytest.approx(cutoff_hz, abs=5e-5)
    measured = _measured_gain(LegacyTustinFilter(*coefficients), f_c, PAPER_RATE_HZ)
    assert 20 * math.log10(measured / filt.dc_gain) == pytest.approx(MINUS_3DB, abs=0.01)
    assert filt.gain(f_c, PAPER_RATE_HZ) / filt.dc_gain == pytest.approx(1 / math.sqrt(2),
                                                                          rel=1e-9)
    # the coefficients fix f_c/f_s: six times the rate, six times the cut-off
    assert filt.cutoff_hz(6 * PAPER_RATE_HZ) == pytest.approx(6 * f_c)


def test_legacy_filter_dc_gain_and_recursion():
    v = LegacyTustinFilter.velocity()
    p = LegacyTustinFilter.pressure()
    assert v.dc_gain == pytest.approx(1.000657, abs=1e-6)  # the printed digits are not exact
    assert p.dc_gain == pytest.approx(1.0, abs=1e-12)
    assert p.update(1000.0) == 1000.0  # first sample: steady state at it
    assert p.update(1010.0) == pytest.approx(0.854 * 1000 + 0.073 * (1010 + 1000))
    z = LegacyTustinFilter(0.5, 0.25, initial=0.0)
    assert z.update(1.0) == pytest.approx(0.25)
    with pytest.raises(ParameterError, match=r"LegacyTustinFilter.a = 1.0 .*\|a\| < 1"):
        LegacyTustinFilter(1.0, 0.1)
