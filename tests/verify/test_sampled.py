"""verify.sampled: the sampled loop as the rig runs it, linearised at the equilibrium.

What could fail: the discrete map against a simulation of the same loop with the host's own
pieces (the compiled controller, filter and stepper, the emulator's RK4 plant); the verdicts
the emulated rig shows (k_U = 0.7 settles, 15/16 is lightly damped, 6 diverges); the neutral
direction of the paper's equilibrium line (an eigenvalue 1, fixed by the map, excluded);
other models (N = 3: two neutral directions, N = 1: none); the choice of k_U; bad input.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from bellowpair.firmware_host.analysis.sampled_check import simulate_host_loop
from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config
from bellowpair.firmware_host.emulator.physics import G_M_PER_S2
from bellowpair.firmware_host.emulator.plant import plant_params
from bellowpair.model import ParameterError
from bellowpair.model.modelfile import load_model
from bellowpair.model.params import ModelParams
from bellowpair.verify.sampled import (SampledRig, choose_k_u, law_function, loop_map,
                                       sampled_loop, stepper_gain, stiffen)

X_STAR = 0.5e-3
LOAD = 0.05 * G_M_PER_S2  # 50 g on the pulley


@pytest.fixture(scope="module")
def config():
    return load_config(EMULATED_CONFIG)


def _result(config, **rig_changes):
    rig = SampledRig.from_config(config, **rig_changes)
    return sampled_loop(config.phys, config.control.gains, rig, x_star_m=X_STAR, load_n=LOAD)


# --------------------------------------------------------------------------------------
# the discretisation against a simulation of the same loop


@pytest.mark.parametrize("k_u", [0.7, 15 / 16])
@pytest.mark.parametrize("mismatch", [False, True], ids=["nominal", "mismatched plant"])
def test_the_map_reproduces_a_simulation_of_the_sampled_loop(config, k_u, mismatch):
    """A 1 um perturbation of x at the equilibrium, 120 cycles (5.8 s): the linear map and
    the host's pieces on the emulator's plant (no firmware, no whole steps) agree step for
    step within 1 % of the perturbation in x and 1 % of its pressure swing.  (The
    difference is second order: 0.26 % of the swing at 1 um, 1.3 % at 5 um, for k_U =
    15/16.)"""
    cfg = load_config(EMULATED_CONFIG, overrides={"control.k_U": k_u})
    plant = plant_params(cfg) if mismatch else None
    rig = SampledRig.from_config(cfg)
    d = 0.012
    Phi, names, eq, _ = loop_map(cfg.phys, cfg.control.gains, rig, d_prev_s=d, d_s=d,
                                 x_star_m=X_STAR, load_n=LOAD, plant_phys=plant)
    dx = 1e-6
    sim = simulate_host_loop(cfg, x_star_m=X_STAR, load_n=LOAD, cycles=120, tick_phase_s=d,
                             plant_phys=plant,
                             initial={"x": eq.x + dx, "p": 0.0, "P": list(eq.P),
                                      "F_hat": eq.F_hat, "x_prev": eq.x + dx})
    xi = np.zeros(len(names))
    xi[names.index("x")] = xi[names.index("x_prev")] = dx
    lin_x, lin_P = [], []
    for _ in range(120):
        lin_x.append(xi[names.index("x")] + eq.x)
        lin_P.append([xi[names.index(f"P{j}")] + eq.P[j - 1] for j in (1, 2)])
        xi = Phi @ xi
    err_x = np.max(np.abs(np.asarray(lin_x) - sim["x"]))
    swing = np.max(np.abs(sim["P"] - np.asarray(eq.P)))
    err_P = np.max(np.abs(np.asarray(lin_P) - sim["P"]))
    assert np.max(np.abs(sim["x"] - eq.x)) > 0.5 * dx  # the perturbation did something
    assert err_x < 0.01 * dx, err_x
    assert err_P < 0.01 * swing, (err_P, swing)


# --------------------------------------------------------------------------------------
# the verdicts the emulated rig shows


def test_k_u_07_stable_15_16_lightly_damped_6_unstable(config):
    r07, r15, r6 = (_result(config, k_U=k) for k in (0.7, 15 / 16, 6.0))
    assert r07.stable and r07.frequency_hz == 0 and 0.3 < r07.decay_rate_per_s < 0.6
    assert r15.stable and 0 < r15.decay_rate_per_s < 0.2 and 0.1 < r15.frequency_hz < 0.2
    assert not r6.stable and r6.spectral_radius > 2
    assert not _result(config, k_U=1.0).stable
    # The continuous loop knows nothing of this: the same for every k_U.
    assert r07.continuous_decay_rate_per_s == pytest.approx(r6.continuous_decay_rate_per_s)


def test_the_worst_tick_phase_is_reported(config):
    r = _result(config, k_U=15 / 16)
    assert len(r.by_phase) == 7
    assert r.spectral_radius == pytest.approx(max(b[1] for b in r.by_phase))
    lo, hi = r.by_phase[0][0], r.by_phase[-1][0]
    assert 0.005 < lo < hi < 1 / 20.84 - 0.015  # re-anchored phase .. the overrun
    one = _result(config, k_U=15 / 16, tick_phase_s=lo)
    assert one.by_phase == (r.by_phase[0],)


def test_rates_that_are_not_a_whole_number_of_ticks_use_the_pattern(config):
    r = _result(config, k_U=0.7, sample_rate_hz=13.89)
    assert r.pattern == (2, 3)  # two cycles, three ticks
    assert r.stable
    assert _result(config, k_U=0.7, sample_rate_hz=10.42).pattern == (1, 2)


def test_the_stepper_gain_is_remark_2s(config):
    rig = SampledRig.from_config(config, k_U=0.7)
    T, S = rig.period_s, rig.syringe_area_m2
    assert stepper_gain(rig) == pytest.approx(0.7 * 16 * T / (15 * S), rel=1e-12)
    assert stepper_gain(rig.replace(stepper_mapping="min_jerk_2dt")) == pytest.approx(
        16 * T / (15 * S), rel=1e-12)


# --------------------------------------------------------------------------------------
# the neutral direction


def test_the_equilibrium_line_is_neutral_and_excluded(config):
    rig = SampledRig.from_config(config, k_U=0.7)
    Phi, names, eq, neutral = loop_map(config.phys, config.control.gains, rig, d_prev_s=0.01,
                                       d_s=0.01, x_star_m=X_STAR, load_n=LOAD)
    assert neutral.shape[1] == 1
    v = neutral[:, 0]
    assert np.linalg.norm(Phi @ v - v) < 1e-9 * np.linalg.norm(v)  # a fixed direction
    # along (A2, -A1): the force sum_j A_j P_j does not change
    from bellowpair.compiled import Geometry

    _M, _V1, _V2, A1, A2 = Geometry(config.phys).eval(eq.x)
    dP = v[[names.index("P1"), names.index("P2")]]
    assert abs(A1 * dP[0] + A2 * dP[1]) < 1e-9 * np.linalg.norm(dP) * abs(A1)
    full = np.max(np.abs(np.linalg.eigvals(Phi)))
    assert full == pytest.approx(1.0, abs=1e-9)  # the full map's radius is the neutral 1
    r = sampled_loop(config.phys, config.control.gains, rig.replace(tick_phase_s=0.01),
                     x_star_m=X_STAR, load_n=LOAD)
    assert r.spectral_radius < 0.99  # ... which the result excludes
    assert len(r.neutral_eigenvalues) == 1
    assert abs(r.neutral_eigenvalues[0] - 1) < 1e-9 and r.neutral_leak < 1e-9
    # the equilibrium: x*, the load's force on the line, the observer at the load
    assert eq.x == X_STAR and eq.F_hat == pytest.approx(LOAD)
    assert A1 * eq.P[0] + A2 * eq.P[1] == pytest.approx(LOAD, rel=1e-9)


@pytest.mark.parametrize("law", ["cocontraction", "floor"])
def test_laws_that_fix_the_null_space_have_no_neutral_mode(config, law):
    try:
        law_function(law)
    except ParameterError:
        pytest.skip(f"model/controller.py has no {law} law yet")
    r = sampled_loop(config.phys, config.control.gains, SampledRig.from_config(config),
                     x_star_m=X_STAR, load_n=LOAD, law=law)
    assert len(r.neutral_eigenvalues) == 0 and r.stable
    assert r.law_options  # the law's extra values, defaults from the model


# --------------------------------------------------------------------------------------
# other models


@pytest.mark.parametrize("name, neutral", [("three_on_one_axis", 2), ("single_piston", 0)])
def test_other_models(repo, name, neutral):
    cfg_name = {"three_on_one_axis": "rig_emulated_three.toml",
                "single_piston": "rig_emulated_single.toml"}[name]
    config = load_config(repo / "firmware_host" / cfg_name)
    assert config.model.name == load_model(repo / "model" / "examples" / f"{name}.toml").name
    assert isinstance(config.phys, ModelParams)
    r = sampled_loop(config.phys, config.control.gains, SampledRig.from_config(config),
                     load_n=LOAD)
    assert len(r.neutral_eigenvalues) == neutral
    assert all(abs(e - 1) < 1e-8 for e in r.neutral_eigenvalues)
    assert r.stable and math.isfinite(r.decay_rate_per_s) and r.decay_rate_per_s > 0
    assert len(r.equilibrium.P) == config.n_actuators
    assert not _unstable_k_u_is_stable(config)


def _unstable_k_u_is_stable(config):
    return sampled_loop(config.phys, config.control.gains,
                        SampledRig.from_config(config, k_U=6.0), load_n=LOAD).stable


# --------------------------------------------------------------------------------------
# choosing k_U


def test_choose_k_u_for_the_emulated_rig(config):
    c = choose_k_u(config.phys, config.control.gains, SampledRig.from_config(config),
                   x_star_m=X_STAR, load_n=LOAD)
    lo, hi = c.stable_range
    assert lo < c.k_U < hi < 1.0
    assert c.margin >= 1.25 - 1e-6
    for k in (c.k_U / 1.25, c.k_U * 1.25):
        assert _result(config, k_U=k).stable
    assert not _result(config, k_U=hi * 1.02).stable
    for k in (0.7, 15 / 16):
        assert c.result.decay_rate_per_s > _result(config, k_U=k).decay_rate_per_s
    assert c.result.rig.k_U == c.k_U and c.result.stable


def test_stiffen_raises_k_p_to_what_the_sampled_loop_allows_with_a_margin(config):
    """k_p is in none of Proposition 2's conditions; the sampled loop bounds it.  The choice
    is stable at twice its k_p (its k_U kept), the next step up is not admissible, and it
    decays faster than the paper's k_p = 4 with its own best k_U."""
    gains = config.control.gains
    rig = SampledRig.from_config(config)
    s = stiffen(config.phys, gains, rig, x_star_m=X_STAR, load_n=LOAD)
    g, k_u = s.gains, s.choice.k_U
    assert (g.k_m, g.k_i, g.alpha) == (gains.k_m, gains.k_i, gains.alpha)
    assert g.k_p > 16 * gains.k_p
    at = rig.replace(k_U=k_u, stepper_mapping="gain")
    assert sampled_loop(config.phys, g.replace(k_p=2 * g.k_p), at, x_star_m=X_STAR,
                        load_n=LOAD).stable
    # Somewhere above the choice the loop does go unstable (what bounds k_p).
    assert not sampled_loop(config.phys, g.replace(k_p=8 * g.k_p), at, x_star_m=X_STAR,
                            load_n=LOAD).stable
    paper = choose_k_u(config.phys, gains, rig, x_star_m=X_STAR, load_n=LOAD)
    assert s.choice.result.decay_rate_per_s > 5 * paper.result.decay_rate_per_s
    with pytest.raises(ParameterError, match="margin = 1.0"):
        stiffen(config.phys, gains, rig, margin=1.0, x_star_m=X_STAR, load_n=LOAD)


# --------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize("changes, name", [
    ({"sample_rate_hz": 30.0}, "sample_rate_hz"),
    ({"sample_rate_hz": 0.0}, "sample_rate_hz"),
    ({"k_U": 0.0}, "k_U"),
    ({"k_U": math.nan}, "k_U"),
    ({"stepper_mapping": "linear"}, "stepper_mapping"),
    ({"velocity_cutoff_hz": 10.5}, "velocity_cutoff_hz"),
    ({"pressure_cutoff_hz": -1.0}, "pressure_cutoff_hz"),
    ({"syringe_area_m2": 0.0}, "syringe_area_m2"),
    ({"tick_phase_s": 0.2}, "tick_phase_s"),
])
def test_bad_rigs_are_refused(changes, name):
    with pytest.raises(ParameterError, match=name):
        SampledRig(**changes)


def test_bad_loop_inputs_are_refused(config):
    rig = SampledRig.from_config(config)
    g, phys = config.control.gains, config.phys
    with pytest.raises(ParameterError, match="law"):
        sampled_loop(phys, g, rig, law="nope")
    with pytest.raises(ParameterError, match="x_star_m"):
        sampled_loop(phys, g, rig, x_star_m=0.01)  # outside the stroke
    with pytest.raises(ParameterError, match="load_n"):
        sampled_loop(phys, g, rig, load_n=math.inf)
    with pytest.raises(ParameterError, match="gains"):
        sampled_loop(phys, {"k_p": 4}, rig)
    with pytest.raises(ParameterError, match="rig"):
        sampled_loop(phys, g, {"sample_rate_hz": 20.84})
    with pytest.raises(ParameterError, match="k_max"):
        choose_k_u(phys, g, rig, k_min=2.0, k_max=1.0)
