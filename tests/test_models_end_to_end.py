"""Bring your own actuators, end to end: for each shipped kind of model -- the paper's pair, a
pair whose volumes are linear in x (cylinders), a piston pair of unequal bores, three
actuators on one axis (two on one side, of different sizes), one actuator against a spring --
the whole pipeline runs from its model file alone:

``bellowpair generate --model`` -> ``verify`` (every shipped claim holds) -> ``bellowpair
simulate --model`` (the compiled closed loop settles) -> a closed-loop run of the host loop on
the in-process emulated rig (simulated time, 50 g hung, model mismatch and sensor noise on)
that settles within 0.05 mm of its setpoint.

The rigs: the pair's emulated rig (``rig_emulated.toml``) with the model's file and its pumps
keyed by the model's actuator names; the three pistons' and the single piston's own emulated
rigs.  For the cylinders and the piston pair the stiffness is ``k_p = 8`` N/m (as for the
three pistons): with the emulated rig's compliant medium their loops settle in 20-50 s with
it, measured; the setpoints and durations below are what was measured to settle.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from bellowpair.cli import main
from bellowpair.firmware_host.analysis.segments import error_statistics
from bellowpair.firmware_host.config import (EMULATED_CONFIG, EMULATED_SINGLE_CONFIG,
                                             EMULATED_THREE_CONFIG, load_config)
from bellowpair.firmware_host.position import CallablePosition
from bellowpair.firmware_host.rig import Rig
from bellowpair.firmware_host.runlog import read_log
from bellowpair.model import GAIN_PRESETS
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.verify.report import collect

import verify_helpers

pytestmark = pytest.mark.subprocess  # models other than the paper's are compiled on demand

EXAMPLES = PAPER_MODEL.parent / "examples"
BAND_M = 0.05e-3
DISCOVERY = dict(reset_wait_s=0.05, resend_interval_s=0.1, handshake_timeout_s=2.0)

#: name -> (model file, rig config or None (the pair's, re-keyed), x* [m], overrides, run s)
CASES = {
    "paper_pair": (PAPER_MODEL, EMULATED_CONFIG, 1e-3, {}, 40.0),
    "linear_pair": (EXAMPLES / "cylinders.toml", None, 1e-3, {"control.gains.k_p": 8.0},
                    80.0),
    "piston_pair": (EXAMPLES / "piston_pair.toml", None, 1e-3, {"control.gains.k_p": 8.0},
                    50.0),
    "three_actuators": (EXAMPLES / "three_on_one_axis.toml", EMULATED_THREE_CONFIG, 1e-3, {},
                        40.0),  # its claims: computed once (tests/verify_helpers.py)
    "one_against_a_spring": (EXAMPLES / "single_piston.toml", EMULATED_SINGLE_CONFIG, 7e-3, {},
                             40.0),
}


def _rig_config(tmp_path, model_path, config_path):
    """The rig file of a case: its own, or the pair's emulated rig re-keyed to the model's
    actuators and naming the model file."""
    if config_path is not None:
        return config_path
    model = load_model(model_path)
    text = EMULATED_CONFIG.read_text()
    for old, new in zip(("LHS", "RHS"), model.actuator_names):
        assert f'key = "{old}"' in text
        text = text.replace(f'key = "{old}"', f'key = "{new}"')
    assert "\n[model]\n" in text
    text = text.replace("\n[model]\n", f'\n[model]\nfile = "{model_path.resolve()}"\n')
    path = tmp_path / f"rig_{model.name}.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("case", [pytest.param(c, marks=verify_helpers.mark)
                                  if c == "three_actuators" else c for c in CASES])
def test_a_model_file_goes_through_every_stage(case, tmp_path, monkeypatch):
    model_path, config_path, x_star, overrides, run_s = CASES[case]
    monkeypatch.chdir(tmp_path)  # build/models/NAME/ of the on-demand extension goes here
    model = load_model(model_path)
    n = model.n_actuators
    paper = model_path == PAPER_MODEL

    # 1. generate: C and manifest for the model, its N in the ports.
    assert main(["generate", "--model", str(model_path), "--out", "gen"]) == 0
    manifest = json.loads((tmp_path / "gen" / "manifest.json").read_text())
    controller = next(f for f in manifest["functions"] if f["name"] == "controller")
    assert [p["name"] for p in controller["outputs"]][:n] == [f"U{j}" for j in range(1, n + 1)]
    assert manifest["tuning"]["verified"] is True
    assert paper or manifest["model"]["actuators"] == list(model.actuator_names)

    # 2. verify: every shipped claim holds for this model (n/a ones are reported, not run).
    claims, _report = (collect(GAIN_PRESETS["simulation"]) if paper else
                       verify_helpers.collected(GAIN_PRESETS["simulation"], model))
    failing = [c.id for c in claims if c.subject == "shipped" and not c.holds]
    assert not failing, failing
    assert any(c.id == "shipped.generated_c" and c.applicable and c.holds for c in claims)

    # 3. simulate: the compiled closed loop (C engine) settles at x* under the constant load.
    assert main(["simulate", "--model", str(model_path), "--engine", "c", "--forces", "F2",
                 "--x-star", repr(x_star), "--duration", "40", "--out", "sim"]) == 0
    sim = np.genfromtxt(tmp_path / "sim" / "F2.csv", delimiter=",", names=True)
    assert abs(sim["x"][-1] - x_star) < 1e-6
    assert {f"P{j}" for j in range(1, n + 1)} <= set(sim.dtype.names)
    assert f"P{n + 1}" not in sim.dtype.names

    # 4. the host loop on the in-process emulated rig settles within 0.05 mm.
    from bellowpair.firmware_host.emulator.plant import LoadSwitch, make_in_process_rig

    config = load_config(_rig_config(tmp_path, model_path, config_path),
                         dict({"setpoint.schedule": f"0:{x_star!r}"}, **overrides))
    assert config.n_actuators == n and tuple(config.actuator_names) == model.actuator_names
    rig_sim = make_in_process_rig(config, seed=0, boot_s=0.05, stable_ms=200)
    with Rig(config, clock=rig_sim.clock,
             position=CallablePosition(rig_sim.position_m, rig_sim.clock.now),
             ports=list(rig_sim.ports.values()), discovery=DISCOVERY,
             calibration_timeout_s=60.0) as rig:
        result = rig.run(tmp_path / "run.csv", duration_s=run_s,
                         on_phase=LoadSwitch(rig_sim, 0.05))
    assert result.status == "completed", result.message
    data = read_log(tmp_path / "run.csv")
    assert data.n_actuators == n
    (segment,) = error_statistics(data).segments
    assert segment.settled and segment.max_abs_error_m <= BAND_M, segment
