"""firmware_host.config with model files of N actuators: the rig file's ``[model] file`` (or
``load_config(model=...)``, the command line's ``--model``) names the model; every actuator
has one pump keyed by its name, in the model's order; the other ``[model]`` keys change the
model's parameters; bad files are one-line errors naming the key, the value and what is
allowed."""

import re
import shutil
from pathlib import Path

import pytest

from bellowpair.firmware_host.config import (EMULATED_CONFIG, EMULATED_SINGLE_CONFIG,
                                             EMULATED_THREE_CONFIG, TuningRefused,
                                             load_config)
from bellowpair.model import PhysicalParams
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.model.params import ModelParams

EXAMPLES = PAPER_MODEL.parent / "examples"

RIG = """\
{pumps}
[syringe]
inner_diameter_mm = 27
steps_per_mm = 400
max_steps = 2526

[control]
gains = "experiment"

[position]
source = "emulator"

[model]
file = "{file}"
{model}
"""


def _pumps(*keys, sides=None) -> str:
    out = []
    for k, key in enumerate(keys):
        side = "" if sides is None else f"side = {sides[k]}\n"
        out.append(f'[[pumps]]\nkey = "{key}"\nport = "auto"\n{side}')
    return "\n".join(out)


@pytest.fixture
def rig(tmp_path):
    """Write a rig file beside a copy of a model file (named relative to the rig file)."""

    def write(model_file, *keys, sides=None, model="", file=None, text=RIG):
        folder = tmp_path / "models"
        folder.mkdir(exist_ok=True)
        shutil.copyfile(model_file, folder / Path(model_file).name)
        path = tmp_path / "rig.toml"
        path.write_text(text.format(pumps=_pumps(*keys, sides=sides),
                                    file=file or f"models/{Path(model_file).name}",
                                    model=model))
        return path

    return write


def _one_line(exc) -> str:
    text = str(exc.value)
    assert "\n" not in text
    return text


# ---------------------------------------------------------------------- good files

@pytest.mark.parametrize("name, keys, params", [
    ("piston_pair.toml", ("PSH", "PUL"), {"D1": 0.016}),
    ("three_on_one_axis.toml", ("AAA", "BBB", "CCC"), {"L": 0.03}),
    ("single_piston.toml", ("PIS",), {"k_s": 200.0}),
])
def test_a_rig_naming_a_model_file_loads_with_a_pump_per_actuator(rig, name, keys, params):
    model = load_model(EXAMPLES / name)
    # The pumps in reverse order: they come out in the model's actuator order, sides derived.
    path = rig(EXAMPLES / name, *reversed(keys), model="Gamma0 = 1e6\npressure_ratio = 0.2")
    cfg = load_config(path)
    assert cfg.model.name == model.name and cfg.model.sha256 == model.sha256
    assert cfg.n_actuators == len(keys) and cfg.actuator_names == keys
    assert [(p.side, p.key) for p in cfg.pumps] == list(enumerate(keys, 1))
    assert cfg.sides == tuple(range(1, len(keys) + 1))
    assert not cfg.is_paper_model and cfg.compiled_model is cfg.model
    # The model's own parameters, changed by [model]:
    assert isinstance(cfg.phys, ModelParams) and cfg.phys.Gamma0 == 1e6
    for key, value in params.items():
        assert getattr(cfg.phys, key) == value
    assert (cfg.envelope.x.low, cfg.envelope.x.high) == model.axis()
    assert cfg.envelope.pressure.high == pytest.approx(0.2 * 1e6)
    summary = cfg.as_dict()["model_file"]
    assert summary == {"name": model.name, "file": str(path.parent / "models" / name),
                       "sha256": model.sha256, "n_actuators": len(keys),
                       "actuators": list(keys)}
    assert cfg.as_dict()["model"]["Gamma0"] == 1e6
    assert cfg.tuning.holds


def test_side_may_be_given_and_must_agree(rig):
    path = rig(EXAMPLES / "three_on_one_axis.toml", "CCC", "AAA", "BBB", sides=(3, 1, 2))
    assert [p.key for p in load_config(path).pumps] == ["AAA", "BBB", "CCC"]
    path = rig(EXAMPLES / "three_on_one_axis.toml", "CCC", "AAA", "BBB", sides=(1, 2, 3))
    with pytest.raises(ParameterError) as info:
        load_config(path)
    assert _one_line(info) == (
        f"{path}: pumps.CCC.side = 1 is not allowed: expected 3, the index of actuator CCC "
        "in the model three_pistons (1 AAA, 2 BBB, 3 CCC); or no side: it is derived from "
        "the key")


def test_the_paper_is_the_default_and_its_keys_are_unchanged():
    cfg = load_config(EMULATED_CONFIG)
    assert cfg.model.name == "paper_bellows" and cfg.is_paper_model
    assert cfg.compiled_model is None and isinstance(cfg.phys, PhysicalParams)
    assert cfg.phys.Gamma0 == 1e6 and cfg.phys.V0 == 2e-5  # rig_emulated.toml's [model]
    assert [(p.side, p.key) for p in cfg.pumps] == [(1, "LHS"), (2, "RHS")]
    # Naming the paper's file is the same rig.
    named = load_config(EMULATED_CONFIG, {"model.file": str(PAPER_MODEL)})
    assert named.phys == cfg.phys and named.model == cfg.model


def test_the_model_argument_overrides_the_files_model(rig, tmp_path):
    # A rig file of three pumps without a [model] file is the paper's: refused...
    text = RIG.replace('file = "{file}"\n', "")
    path = rig(EXAMPLES / "three_on_one_axis.toml", "AAA", "BBB", "CCC", text=text)
    with pytest.raises(ParameterError, match=r"pumps\[1\].key = 'AAA' .*paper_bellows: LHS, "
                                             r"RHS"):
        load_config(path)
    # ... and loads with the model given (as --model FILE: relative to the working folder).
    cfg = load_config(path, model=EXAMPLES / "three_on_one_axis.toml")
    assert cfg.actuator_names == ("AAA", "BBB", "CCC")
    # It wins over the file's [model] file, too.
    path = rig(EXAMPLES / "three_on_one_axis.toml", "PIS", file="models/none.toml")
    assert load_config(path, model=EXAMPLES / "single_piston.toml").n_actuators == 1
    with pytest.raises(ParameterError) as info:
        load_config(path, model=tmp_path / "nope.toml")
    assert _one_line(info) == (f"model = '{tmp_path / 'nope.toml'}' is not allowed: expected "
                               "an existing model file (TOML)")


def test_the_shipped_emulated_rigs_of_other_models_load():
    three = load_config(EMULATED_THREE_CONFIG)
    assert three.actuator_names == ("AAA", "BBB", "CCC") and three.control.gains.k_p == 8.0
    single = load_config(EMULATED_SINGLE_CONFIG)
    assert single.actuator_names == ("PIS",)
    # Every setpoint of the single piston is above its spring's rest: a positive pressure.
    assert min(single.setpoint.schedule.values_m) > single.phys.x_s
    assert single.phys.k_s == 1000.0 and single.syringe.start_steps == 800


# ---------------------------------------------------------------------- refused files

def test_a_pump_key_that_is_no_actuator(rig):
    path = rig(EXAMPLES / "three_on_one_axis.toml", "AAA", "BBB", "DDD")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    assert _one_line(info) == (
        f"{path}: pumps[3].key = 'DDD' is not allowed: expected the name of an actuator of "
        "the model three_pistons: AAA, BBB, CCC (each pump's key is its actuator's name)")


def test_a_missing_pump(rig):
    path = rig(EXAMPLES / "three_on_one_axis.toml", "AAA", "CCC")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    assert _one_line(info) == (
        f"{path}: pumps = ['AAA', 'CCC'] is not allowed: expected 3 pumps, one per actuator "
        "of the model three_pistons (AAA, BBB, CCC): no [[pumps]] entry has the key BBB")


def test_a_pump_given_twice(rig):
    path = rig(EXAMPLES / "single_piston.toml", "PIS", "PIS")
    with pytest.raises(ParameterError, match=re.escape(
            f"{path}: pumps.key = 'PIS' is not allowed: expected each actuator's key once "
            "(PIS is given 2 times; the model single_piston has PIS)")):
        load_config(path)


def test_a_model_file_that_does_not_exist(rig, tmp_path):
    path = rig(EXAMPLES / "single_piston.toml", "PIS", file="models/nope.toml")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    assert _one_line(info) == (
        f"{path}: model.file = 'models/nope.toml' is not allowed: expected an existing model "
        f"file (TOML, relative to the rig file's folder; {tmp_path / 'models' / 'nope.toml'} "
        "does not exist)")


def test_a_model_file_the_model_refuses(rig, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text((EXAMPLES / "single_piston.toml").read_text().replace(
        'volume = "S*(L + x) + V0"', 'volume = "__import__(1)"'))
    path = rig(bad, "PIS")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    text = _one_line(info)
    assert text.startswith(f"{path}: model.file = 'models/bad.toml' is not allowed: expected "
                           "a valid model file (")
    assert "actuator[1].volume" in text


@pytest.mark.parametrize("name, why", [
    ("Pump1", "actuator 1, 'Pump1', is not"),   # a digit: the calibration frames' key
    ("LH", "actuator 1, 'LH', is not"),          # two letters
    ("LHSX", "actuator 1, 'LHSX', is not"),      # four
])
def test_actuator_names_that_are_not_pump_keys(rig, tmp_path, name, why):
    model = tmp_path / "named.toml"
    model.write_text((EXAMPLES / "single_piston.toml").read_text().replace(
        'name = "PIS"', f'name = "{name}"'))
    path = rig(model, "PIS")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    assert _one_line(info) == (
        f"{path}: model.file = '{tmp_path / 'models' / 'named.toml'}' is not allowed: "
        "expected a model whose actuator names are pump keys (three ASCII letters: the "
        f"firmware's handshake key); {why}")


def test_model_keys_are_the_models_parameters(rig):
    path = rig(EXAMPLES / "three_on_one_axis.toml", "AAA", "BBB", "CCC", model="x0 = 0.001")
    with pytest.raises(ParameterError) as info:
        load_config(path)
    assert _one_line(info) == (
        f"{path}: model.x0 = 0.001 is not allowed: expected a key of [model]: file, "
        "pressure_ratio, Gamma0, rho, R, m, L, V0, stroke (unknown key 'x0'; the parameters "
        "are those of the model three_pistons)")
    path = rig(EXAMPLES / "three_on_one_axis.toml", "AAA", "BBB", "CCC", model="R = -1")
    with pytest.raises(ParameterError, match=re.escape(f"{path}: model.R = -1.0 is not "
                                                       "allowed: expected >= 0 N*s/m")):
        load_config(path)
    with pytest.raises(ParameterError, match=r"override model.nope = 1 .*unknown key 'nope'"):
        load_config(rig(EXAMPLES / "single_piston.toml", "PIS"), {"model.nope": 1})


def test_the_tuning_is_checked_for_another_model(rig):
    # alpha = 30 > R/M = 5 N s/m / 0.26 kg: refused, the condition named, the model's mass.
    path = rig(EXAMPLES / "three_on_one_axis.toml", "AAA", "BBB", "CCC",
               text=RIG.replace('gains = "experiment"',
                                'gains = {{ preset = "experiment", alpha = 30.0 }}'))
    with pytest.raises(TuningRefused) as info:
        load_config(path)
    text = _one_line(info)
    assert "alpha < R/M" in text and "FAILS" in text
    report = info.value.report
    assert not report.holds and report.binding in ("alpha < R/M",
                                                   "(R - alpha M) alpha k_m > 1/4")
    M = report.mass_range
    # m = 0.25 kg and the pistons' 10 mL of water, the same at every x (S1 + S2 = S3).
    assert M[0] == pytest.approx(0.25 + 1e3 * (0.03 / 2 * 3.1416e-4 * 2 + 3 * 2e-7), rel=1e-4)
    assert M[1] == pytest.approx(M[0], rel=1e-9)
    cfg = load_config(path, {"control.allow_unstable": True})
    assert cfg.as_dict()["control"]["tuning_verified"] is False
