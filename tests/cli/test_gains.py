"""cli.gains: the gain options (a preset, then a file's [gains] table, then single gains)
and verify.tuning.gains_from_file behind them."""

import argparse

import pytest

from bellowpair.cli.gains import add_gain_arguments, gains_from_args
from bellowpair.model import GAIN_PRESETS, Gains, ParameterError

SIM, EXP = GAIN_PRESETS["simulation"], GAIN_PRESETS["experiment"]


def _parse(*argv):
    parser = argparse.ArgumentParser()
    add_gain_arguments(parser)
    return gains_from_args(parser.parse_args(list(argv)))


def test_gains_default_and_presets():
    assert _parse() == SIM
    assert _parse("--gains", "experiment") == EXP
    with pytest.raises(SystemExit):
        _parse("--gains", "fast")


def test_gains_overrides():
    assert _parse("--alpha", "5") == SIM.replace(alpha=5.0)
    assert _parse("--gains", "experiment", "--k-p", "2", "--k-m", "3", "--k-i", "7",
                  "--alpha", "1.5") == Gains(k_p=2.0, k_m=3.0, k_i=7.0, alpha=1.5)
    with pytest.raises(ParameterError, match=r"Gains\.k_m = -1\.0 is not allowed"):
        _parse("--k-m", "-1")


def test_gains_file(tmp_path):
    f = tmp_path / "g.toml"
    f.write_text("# a tuning\n[gains]\nk_m = 3\nalpha = 8.5\n")
    assert _parse("--gains-file", str(f)) == SIM.replace(k_m=3.0, alpha=8.5)
    g = _parse("--gains", "experiment", "--gains-file", str(f), "--alpha", "2")
    assert g == EXP.replace(k_m=3.0, alpha=2.0)  # preset < file < flags
    assert isinstance(g.k_m, float)
    # A preset in the file (as in a rig file's control.gains): the preset's gains, changed.
    f.write_text("[gains]\npreset = 'experiment'\nk_m = 3\n")
    assert _parse("--gains-file", str(f)) == EXP.replace(k_m=3.0)


@pytest.mark.parametrize("text, pattern", [
    ("[gains]\nk_d = 1.0\n", r"\[gains\]\.k_d = 1\.0 is not allowed: .*unknown key 'k_d'"),
    ("[gains]\nk_m = 'two'\n", r"\[gains\]\.k_m = 'two' is not allowed: expected a real number"),
    ("[gains]\nk_m = true\n", r"\[gains\]\.k_m = True is not allowed: expected a real number"),
    ("[gains]\nk_m = -2.0\n", r"\[gains\]\.k_m = -2\.0 is not allowed: expected > 0$"),
    ("[gains]\npreset = 'fast'\n", r"\[gains\]\.preset = 'fast' .*experiment, simulation"),
    ("[gain]\nk_m = 2.0\n", r"top-level key 'gain' .* expected only a \[gains\] table"),
    ("gains = 3\n", r"\[gains\] = 3 is not allowed: expected a table"),
    ("[gains\nk_m = 2.0\n", r"--gains-file = '.*' is not allowed: expected valid TOML"),
], ids=["unknown-key", "string", "bool", "negative", "preset", "wrong-table", "not-a-table",
        "syntax"])
def test_gains_file_errors(tmp_path, text, pattern):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ParameterError, match=pattern):
        _parse("--gains-file", str(f))


def test_gains_file_missing(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(ParameterError, match=rf"--gains-file = '{missing}' is not allowed: "
                                             rf"expected an existing TOML file"):
        _parse("--gains-file", str(missing))


def test_the_gain_names_and_units_are_the_models(monkeypatch):
    from bellowpair.model import params
    from bellowpair.verify import tuning

    # One definition, in bellowpair.model.params; tuning uses it and does not re-export it.
    assert tuning.GAIN_NAMES is params.GAIN_NAMES
    assert "GAIN_NAMES" not in tuning.__all__
    # The options' units are the model's GAIN_UNITS (no copy of the table here).
    monkeypatch.setitem(params.GAIN_UNITS, "k_p", "N/m (patched)")
    parser = argparse.ArgumentParser()
    add_gain_arguments(parser)
    helps = {a.dest: a.help for a in parser._actions if a.dest in params.GAIN_NAMES}
    assert helps == {name: f"{name}, {params.GAIN_UNITS[name]} (overrides)"
                     for name in params.GAIN_NAMES}
    assert helps["k_p"] == "k_p, N/m (patched) (overrides)"
