"""sweep.spec: the sweep spec, read without running code, every refusal one line naming the
key."""

import math
from pathlib import Path

import pytest

from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import PAPER_MODEL
from bellowpair.sweep.spec import MAX_POINTS, load_spec, parse_load

#: The issue's form, verbatim.
ISSUE = '''
[sweep]
run = "simulation"      # "simulation" (compiled C) | "rig" (in-process rig, simulated time)
sampling = "random"     # "grid": every combination of the axes' lists | "random": Latin hypercube
points = 2000           # random only
seed = 1
duration_s = 20.0
x_star_m = 0.001
force = "F2"            # "F1" | "F2" | "F3" (Section IV-A); for rig runs a load: "50g"

[axes]                  # grid: a list of values; random: [low, high]
k_p = [0.5, 8.0]        # gains: k_p, k_m, k_i, alpha
alpha = [1.0, 25.0]
R_factor = [0.8, 1.2]   # <parameter>_factor: the plant's parameter times the factor; the
                        # controller keeps the nominal model unless [sweep] informed = true
'''


def _write(tmp_path, text, name="spec.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_issues_form_is_read_as_written(tmp_path):
    s = load_spec(_write(tmp_path, ISSUE))
    assert (s.run, s.sampling, s.points, s.seed) == ("simulation", "random", 2000, 1)
    assert (s.duration_s, s.x_star_m, s.force, s.informed) == (20.0, 0.001, "F2", False)
    assert s.axis_names == ("k_p", "alpha", "R_factor")
    assert [a.values for a in s.axes] == [(0.5, 8.0), (1.0, 25.0), (0.8, 1.2)]
    assert [a.kind for a in s.axes] == ["gain", "gain", "factor"]
    assert s.model.name == "paper_bellows" and s.gains == "simulation"
    assert s.n_chunks == math.ceil(2000 / s.chunk_size)


def test_a_grid_has_every_combination_as_its_points(tmp_path):
    s = load_spec(_write(tmp_path, '[sweep]\nsampling = "grid"\n[axes]\nk_p = [1.0, 2.0, 4.0]\n'
                                   'force = ["F1", "F3"]\nm_factor = [0.9, 1.0, 1.1, 1.2]\n'))
    assert s.points == 3 * 2 * 4
    assert [a.kind for a in s.axes] == ["gain", "choice", "factor"]


def test_the_hash_is_the_specs_content(tmp_path):
    a = load_spec(_write(tmp_path, ISSUE, "a.toml"))
    b = load_spec(_write(tmp_path, ISSUE.replace("# random only", "# comments differ"),
                         "b.toml"))
    c = load_spec(_write(tmp_path, ISSUE.replace("seed = 1", "seed = 2"), "c.toml"))
    assert a.sha256 == b.sha256 != c.sha256
    d = load_spec(_write(tmp_path, ISSUE.replace("alpha = [1.0, 25.0]", "alpha = [1.0, 26.0]"),
                         "d.toml"))
    assert d.sha256 != a.sha256


def test_a_model_files_parameters_are_axes(tmp_path):
    model = PAPER_MODEL.parent / "examples" / "paper_pair_per_actuator.toml"
    s = load_spec(_write(tmp_path, f'[sweep]\nsampling = "grid"\nmodel = "{model}"\n[axes]\n'
                                   'Gamma0_LHS_factor = [0.5, 2.0]\nV0_RHS_factor = [1.0]\n'))
    assert s.model.name == "paper_pair_per_actuator" and s.points == 2
    with pytest.raises(ParameterError, match=r"axes.Gamma0_factor .*Gamma0_LHS_factor"):
        load_spec(_write(tmp_path, f'[sweep]\nsampling = "grid"\nmodel = "{model}"\n[axes]\n'
                                   'Gamma0_factor = [0.5, 2.0]\n'))


@pytest.mark.parametrize("old, new, match", [
    ("[axes]", "[plot]\nx = 1\n[axes]", r"\[plot\] = 'plot' .*the tables \[sweep\] and \[axes\]"),
    ("seed = 1", "seed = 1\nrepeat = 2", r"sweep.repeat = 2 .*unknown key 'repeat'"),
    ('run = "simulation"', 'run = "hardware"', r"sweep.run = 'hardware' .*'simulation', 'rig'"),
    ('sampling = "random"', 'sampling = "sobol"', r"sweep.sampling = 'sobol' .*'grid'"),
    ("points = 2000", "points = 0", r"sweep.points = 0 .*integer in \[1, "),
    ("points = 2000", "points = 2000.5", r"sweep.points = 2000.5"),
    ("points = 2000", "", r"sweep.points = None .*how many points"),
    ("seed = 1", "seed = -1", r"sweep.seed = -1 .*>= 0"),
    ("duration_s = 20.0", "duration_s = 0", r"sweep.duration_s = 0 .*\(0, 3600\] s"),
    ("x_star_m = 0.001", "x_star_m = 0.004", r"sweep.x_star_m = 0.004 .*inside the model's "
                                               r"axis \(-0.00375, 0.00375\) m"),
    ('force = "F2"', 'force = "F4"', r"sweep.force = 'F4' .*F1, F2, F3"),
    ("k_p = [0.5, 8.0]", "k_p = [8.0, 0.5]", r"axes.k_p = \[8.0, 0.5\] .*low < high"),
    ("k_p = [0.5, 8.0]", "k_p = [0.5, 2.0, 8.0]", r"axes.k_p = .*\[low, high\]"),
    ("k_p = [0.5, 8.0]", "k_p = [-0.5, 8.0]", r"axes.k_p\[1\] = -0.5 .*a gain > 0"),
    ("k_p = [0.5, 8.0]", "k_p = []", r"axes.k_p = \[\] .*non-empty list"),
    ("k_p = [0.5, 8.0]", "k_p = 0.5", r"axes.k_p = 0.5 .*non-empty list"),
    ("R_factor = [0.8, 1.2]", "R_factor = [0.0, 1.2]", r"axes.R_factor\[1\] = 0.0 .*factor > 0"),
    ("R_factor = [0.8, 1.2]", "Q_factor = [0.8, 1.2]",
     r"axes.Q_factor = .*one of k_p, k_m, k_i, alpha, x_star_m, force, or <parameter>_factor "
     r"of the model paper_bellows \(Gamma0_factor, "),
    ("R_factor = [0.8, 1.2]", "k_U = [0.5, 1.0]", r"axes.k_U = .*of run = 'rig' runs only"),
    ("R_factor = [0.8, 1.2]", 'force = ["F1", "F9"]', r"axes.force = 'F9' .*F1, F2, F3"),
    ("seed = 1", 'seed = 1\nconfig = "rig.toml"', r"sweep.config = 'rig.toml' .*run = \"rig\""),
    ("seed = 1", 'seed = 1\nmodel = "nope.toml"', r"sweep.model = 'nope.toml' .*existing file"),
    ("seed = 1", 'seed = 1\ninformed = "yes"', r"sweep.informed = 'yes' .*true or false"),
    ("seed = 1", 'seed = 1\ngains = "fast"', r"sweep.gains = 'fast' .*'simulation', "
                                             r"'experiment'"),
    ("seed = 1", "seed = 1\nchunk_size = 0", r"sweep.chunk_size = 0 .*\[1, 100000\]"),
])
def test_a_bad_spec_is_refused_in_one_line_naming_the_key(tmp_path, old, new, match):
    assert old in ISSUE, old
    with pytest.raises(ParameterError, match=match) as err:
        load_spec(_write(tmp_path, ISSUE.replace(old, new, 1)))
    assert "\n" not in str(err.value) and str(err.value).startswith(str(tmp_path))


@pytest.mark.parametrize("text, match", [
    ('[sweep]\nsampling = "grid"\npoints = 4\n[axes]\nk_p = [1.0]\n',
     r"sweep.points = 4 .*no points for sampling = \"grid\""),
    ('[sweep]\nsampling = "grid"\n[axes]\nk_p = [1.0, 1.0]\n', r"axes.k_p = .*each value once"),
    ('[sweep]\nsampling = "grid"\n', r"\[axes\] = None .*at least one axis"),
    ('[sweep]\nsampling = "grid"\n[axes]\nk_p = [' + ", ".join(str(1 + i) for i in range(1000))
     + ']\nk_m = [' + ", ".join(str(1 + i) for i in range(1000)) + ']\nalpha = ['
     + ", ".join(str(1 + i) for i in range(11)) + ']\n',
     rf"\[axes\] = 11000000 .*at most {MAX_POINTS} points"),
    ("sampling = 'grid'\n", r"\[sampling\] = 'sampling' .*unknown table"),
    ("[axes]\nk_p = [1.0]\n", r"\[sweep\] = None .*a table"),
    ('[sweep\nsampling = "grid"', r"sweep spec = .*valid TOML"),
])
def test_other_bad_specs(tmp_path, text, match):
    with pytest.raises(ParameterError, match=match):
        load_spec(_write(tmp_path, text))


def test_a_missing_file_is_refused(tmp_path):
    with pytest.raises(ParameterError, match=r"sweep spec = .*an existing TOML file"):
        load_spec(tmp_path / "none.toml")


def test_a_rig_run_reads_its_rig_file_and_a_load(tmp_path):
    s = load_spec(_write(tmp_path, '[sweep]\nrun = "rig"\nsampling = "grid"\nforce = "50g"\n'
                                   '[axes]\nk_U = [0.3, 0.7]\nlaw = ["shipped", "floor"]\n'))
    assert s.config_path.name == "rig_emulated.toml" and s.force == "50g"
    assert s.gains == "config" and s.points == 4
    assert parse_load("x", "50g") == 50.0 and parse_load("x", " 12.5 g") == 12.5
    for bad in ("50", "-5g", "fifty g", 50):
        with pytest.raises(ParameterError, match="grams"):
            parse_load("sweep.force", bad)


def test_the_command_refuses_a_bad_spec_in_one_line_exit_2_and_writes_nothing(tmp_path,
                                                                                 capsys):
    from bellowpair.cli import main

    bad = _write(tmp_path, ISSUE.replace("points = 2000", "points = -3"))
    out = tmp_path / "out"
    assert main(["sweep", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sweep.points = -3" in err[0] and "Traceback" not in err[0]
    assert not out.exists()
