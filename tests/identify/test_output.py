"""identify.output: the fit as a model file -- the rig's model file's own text with the
identified values in place (comments and layout kept), one ``[identification]`` table (an
earlier one replaced), TOML literals, the file written once and read back, and a rig
configuration in which its identified values supersede the rig file's."""

import math
import tomllib
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest

from bellowpair.firmware_host.config import EMULATED_CONFIG, load_config
from bellowpair.identify.output import identified_model_text, toml_value, write_identified_model
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import PAPER_MODEL, load_model

PAPER_TEXT = PAPER_MODEL.read_text()
IDENTIFICATION = {"parameters": ["Gamma0", "V0"], "samples": 1234, "logs": ["a.csv"]}


def _lines(text):
    return text.splitlines()


# ---------------------------------------------------------------------- identified_model_text

def test_only_the_named_parameters_lines_change_and_their_comments_stay():
    text = identified_model_text(PAPER_TEXT, {"Gamma0": 1.25e6, "V0": np.float64(3e-5)},
                                 IDENTIFICATION, {})
    old, new = _lines(PAPER_TEXT), _lines(text)
    # The source's lines, in order, then the appended tables.
    assert len(new) > len(old)
    changed = [(a, b) for a, b in zip(old, new) if a != b]
    assert [a.split("=")[0].strip() for a, _ in changed] == ["Gamma0", "V0"]
    gamma = next(b for _, b in changed if b.startswith("Gamma0"))
    assert gamma.startswith("Gamma0 = 1250000.0") and gamma.endswith("# Pa, bulk modulus")
    assert "V0 = 3e-05" in new
    assert new[len(old):][0] == ""  # one blank line, then the comment and the tables
    data = tomllib.loads(text)
    assert data["parameters"]["Gamma0"] == 1.25e6 and data["parameters"]["V0"] == 3e-5
    assert data["parameters"]["R"] == 5.0 and data["parameters"]["n_L"] == 3
    assert data["identification"]["parameters"] == ["Gamma0", "V0"]
    assert data["identification"]["samples"] == 1234
    # The rest of the file is the source's: its comments too.
    assert all(line in new for line in old if not line.startswith(("Gamma0", "V0")))
    assert "[units]                           # optional" in text


def test_an_earlier_identification_and_its_subtables_are_replaced_not_duplicated():
    first = identified_model_text(
        PAPER_TEXT, {"Gamma0": 1.5e6}, {"parameters": ["Gamma0"], "samples": 1},
        {"estimates.Gamma0": {"value": 1.5e6, "unit": "Pa"}, "noise": {"P1": 40.0}})
    second = identified_model_text(
        first, {"Gamma0": 2.5e6, "R": 6.0}, {"parameters": ["Gamma0", "R"], "samples": 2},
        {"estimates.R": {"value": 6.0}})
    assert second.count("[identification]") == 1
    assert "[identification.estimates.Gamma0]" not in second
    assert "[identification.noise]" not in second
    assert second.count("[identification.estimates.R]") == 1
    data = tomllib.loads(second)
    assert data["parameters"]["Gamma0"] == 2.5e6 and data["parameters"]["R"] == 6.0
    assert data["identification"] == {"parameters": ["Gamma0", "R"], "samples": 2,
                                      "estimates": {"R": {"value": 6.0}}}
    # The source's own lines are all still there, once.
    for line in _lines(PAPER_TEXT):
        if line.strip() and not line.startswith(("Gamma0", "R ")):
            assert second.count(line + "\n") >= 1, line


def test_re_identifying_an_identified_file_is_a_fixed_point():
    args = ({"Gamma0": 2.5e6}, {"parameters": ["Gamma0"]}, {"estimates.Gamma0": {"value": 1.0}})
    once = identified_model_text(PAPER_TEXT, *args)
    assert once.count("# What bellowpair identify found") == 1
    twice = identified_model_text(once, *args)
    assert twice.count("# What bellowpair identify found") == 1
    assert twice == once


def test_an_identification_in_the_middle_is_removed_and_the_tables_after_it_kept():
    earlier = ("[identification]\nparameters = [\"V0\"]\n\n[identification.noise]\nP1 = 1.0\n\n")
    source = PAPER_TEXT.replace("[units]", earlier + "[units]", 1)
    assert tomllib.loads(source)["identification"]["noise"] == {"P1": 1.0}
    text = identified_model_text(source, {"V0": 2e-7}, {"parameters": ["V0"]}, {})
    data = tomllib.loads(text)
    assert data["units"]["V0"] == "m^3" and data["units"]["x_M"] == "m"
    assert data["identification"] == {"parameters": ["V0"]}
    assert text.count("[identification") == 1


@pytest.mark.parametrize("name", ["x_min", "K0", "nonexistent"])
def test_a_parameter_the_file_does_not_assign_is_refused(name):
    # x_min is assigned, but in [axis]; K0 in [definitions].
    with pytest.raises(ParameterError, match=f"identified model = '{name}'.*"
                                             r"\[parameters\] assigns"):
        identified_model_text(PAPER_TEXT, {"Gamma0": 1e6, name: 1.0}, IDENTIFICATION, {})


# -------------------------------------------------------------------------------- toml_value

@pytest.mark.parametrize("value, literal", [
    (np.float64(1.5e6), "1500000.0"),
    (np.float64(3e-05), "3e-05"),
    (0.1, "0.1"),
    (7, "7"),
    (True, "true"),
    (False, "false"),
    ('say "hi" \\ there', '"say \\"hi\\" \\\\ there"'),
    ([1, 2.5, "x", [True]], '[1, 2.5, "x", [true]]'),
    ((np.float64(2.0),), "[2.0]"),
    ([], "[]"),
])
def test_toml_value_gives_literals_that_read_back(value, literal):
    assert toml_value(value) == literal
    back = tomllib.loads(f"v = {literal}")["v"]
    assert back == (list(value) if isinstance(value, tuple) else value)
    if isinstance(value, (bool, int, float, str)):  # (a numpy float64 is a float)
        assert type(back) is (float if isinstance(value, float) else type(value))


@pytest.mark.parametrize("value, literal", [(np.int64(3), "3"), (np.int32(-2), "-2"),
                                            (np.float32(1.5), "1.5"), (np.bool_(True), "true")],
                         ids=["int64", "int32", "float32", "bool_"])
def test_toml_value_of_other_numpy_scalars(value, literal):
    assert toml_value(value) == literal


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf, np.float64("nan"),
                                   [1.0, math.nan]])
def test_toml_value_refuses_non_finite_numbers(value):
    with pytest.raises(ParameterError, match="identification value.*a finite number"):
        toml_value(value)


@pytest.mark.parametrize("value", [None, {"a": 1}, object()])
def test_toml_value_refuses_what_toml_data_cannot_be(value):
    with pytest.raises(ParameterError, match="a string, number, boolean or list"):
        toml_value(value)


# -------------------------------------------------------------------- write_identified_model

@dataclass
class _Estimate:
    name: str
    value: float
    unit: str
    start: float

    @property
    def ci_low(self):
        return 0.9 * self.value

    @property
    def ci_high(self):
        return 1.1 * self.value

    @property
    def std(self):
        return 0.05 * self.value


IDENTIFIED = {"Gamma0": 1.2e6, "V0": 1.8e-5, "R": 5.5, "m": 0.24}
BORE_MM = 26.5


def _result():
    """What write_identified_model reads of a FitResult."""
    starts = {"Gamma0": 1e6, "V0": 2e-5, "R": 5.0, "m": 0.25}
    units = {"Gamma0": "Pa", "V0": "m^3", "R": "N s/m", "m": "kg"}
    est = {n: _Estimate(n, np.float64(v), units[n], starts[n]) for n, v in IDENTIFIED.items()}
    est["offset_1"] = _Estimate("offset_1", -120.0, "Pa", 0.0)
    est["offset_2"] = _Estimate("offset_2", 35.0, "Pa", 0.0)
    return SimpleNamespace(estimates=est, model_names=tuple(IDENTIFIED),
                           syringe_area_m2=math.pi * (BORE_MM * 1e-3 / 2) ** 2,
                           n_samples=np.int64(4321), seconds=12.5, inflation=1.7,
                           rms={"x": 1e-5, "P1": 45.0}, noise={"x": 1.1e-5, "P1": 44.0},
                           interval="95 % jointly (a test's)")


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    config = load_config(EMULATED_CONFIG)
    path = tmp_path_factory.mktemp("fit") / "fit.toml"
    return write_identified_model(path, config, _result(), ["excite.csv"],
                                  config_path="rig.toml")


def test_the_written_model_reads_back_with_the_identified_values(written):
    model = load_model(written)
    assert model.name == "paper_bellows" and model.actuator_names == ("LHS", "RHS")
    for name, value in IDENTIFIED.items():
        assert model.parameters[name] == value
    assert model.parameters["L0"] == 0.030  # the others are the source's
    assert model.identified_parameters == ("Gamma0", "V0", "R", "m")
    ident = model.identification
    assert ident["syringe_inner_diameter_mm"] == pytest.approx(BORE_MM, rel=1e-12)
    assert ident["samples"] == 4321 and ident["logs"] == ("excite.csv",)
    assert ident["config"] == "rig.toml" and ident["source_model"] == str(PAPER_MODEL)
    assert ident["estimates"]["Gamma0"]["ci_high"] == pytest.approx(1.32e6)
    assert ident["sensor_offsets_pa"] == {"LHS": -120.0, "RHS": 35.0}
    # The source's comments are kept.
    assert "# Pa, bulk modulus" in written.read_text()


def test_an_existing_file_is_never_overwritten(written, tmp_path):
    before = written.read_text()
    with pytest.raises(ParameterError, match="identify --out.*never overwritten"):
        write_identified_model(written, load_config(EMULATED_CONFIG), _result(), [])
    assert written.read_text() == before
    other = tmp_path / "other.toml"
    other.write_text("# mine\n")
    with pytest.raises(ParameterError, match="does not exist yet"):
        write_identified_model(other, load_config(EMULATED_CONFIG), _result(), [])
    assert other.read_text() == "# mine\n"


def test_the_identified_values_supersede_the_rig_files_model_values(written):
    config = load_config(EMULATED_CONFIG, model=written)
    for name, value in IDENTIFIED.items():
        assert getattr(config.phys, name) == value, name
    assert config.syringe.inner_diameter_mm == pytest.approx(BORE_MM)
    # rig_emulated.toml's Gamma0 = 1e6, V0 = 2e-5 and its bore of 27 mm gave way, and say so.
    superseded = " | ".join(config.superseded)
    assert len(config.superseded) == 3, config.superseded
    for key in ("model.Gamma0 = 1000000.0", "model.V0 = 2e-05", "syringe.inner_diameter_mm"):
        assert key in superseded, (key, superseded)
    assert str(written) in superseded
    # Without the identified model: the rig file's values, nothing superseded.
    plain = load_config(EMULATED_CONFIG)
    assert plain.phys.Gamma0 == 1e6 and plain.phys.V0 == 2e-5 and plain.superseded == ()
