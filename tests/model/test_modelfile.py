"""model.modelfile: the model file, read without running code, and its checks."""

import math
from pathlib import Path

import pytest
import sympy

from bellowpair.model import PhysicalParams
from bellowpair.model import plant
from bellowpair.model.backend import casadi_backend, sympy_backend
from bellowpair.model.errors import ParameterError
from bellowpair.model.modelfile import PAPER_MODEL, compile_expression, load_model

PAPER_TEXT = PAPER_MODEL.read_text()


def _write(tmp_path, text, name="m.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _edit(tmp_path, old, new):
    assert old in PAPER_TEXT, old
    return _write(tmp_path, PAPER_TEXT.replace(old, new, 1))


# ---------------------------------------------------------------------------- the paper's file

def test_the_paper_file_reads_as_written():
    m = load_model(PAPER_MODEL)
    assert m.name == "paper_bellows" and [a.name for a in m.actuators] == ["LHS", "RHS"]
    phys = PhysicalParams()
    assert (m.x_min, m.x_max) == pytest.approx((-phys.x0, phys.x_M - phys.x0), rel=0, abs=0)
    assert m.parameters["Gamma0"] == 2e9 and m.parameters["n_L"] == 3.0
    assert len(m.sha256) == 64


def _eq3(phys, x):
    """Eq. (3) and its derivative written out here, in floats (independent of the file, of
    the backends and of plant.py, which now reads the file)."""
    K0 = phys.k0 * phys.L0 ** 2 / phys.n_L * (phys.d_c / 3 + phys.D_s / 2)

    def V(s):
        return K0 * (2 / 3 - s / (2 * phys.L0)) * math.sqrt(6 * s / phys.L0) + phys.V0

    def dV(s):  # d/ds
        r = math.sqrt(6 * s / phys.L0)
        return K0 * (-r / (2 * phys.L0) + (2 / 3 - s / (2 * phys.L0)) * 3 / (phys.L0 * r))

    s1, s2 = phys.x_M - x - phys.x0, x + phys.x0
    return [V(s1), V(s2)], [-dV(s1), dV(s2)]


@pytest.mark.parametrize("x", [-0.00374, -0.002, 0.0, 0.001, 0.0037])
def test_the_paper_file_is_eq_3_to_1e_12(x):
    """The file's volumes and areas are the paper's eq. (3), on both backends; plant.py
    (which reads the file) gives the same."""
    m = load_model(PAPER_MODEL)
    phys = PhysicalParams()
    ref_v, ref_a = _eq3(phys, x)
    sp = sympy_backend()
    xs = sp.sym("x")
    ours_v = [float(v.subs(xs, sympy.Rational(x)).evalf(30)) for v in m.volumes(xs, sp)]
    ours_a = [float(a.subs(xs, sympy.Rational(x)).evalf(30)) for a in m.areas(xs, sp)]
    assert ours_v == pytest.approx(ref_v, rel=1e-12)
    assert ours_a == pytest.approx(ref_a, rel=1e-12)
    import casadi

    ca = casadi_backend()
    xc = ca.sym("x")
    for vols in (m.volumes(xc, ca), plant.volumes(xc, phys, ca)):
        areas = [ca.diff(v, xc) for v in vols]
        f = casadi.Function("f", [xc], [casadi.vertcat(*vols, *areas)])
        assert [float(v) for v in f(x).full().ravel()] == pytest.approx(ref_v + ref_a,
                                                                          rel=1e-12)


def test_the_paper_files_parameters_are_the_default_physical_parameters():
    # plant.py takes the parameters PhysicalParams has from it (run-time inputs of the C):
    # the file and the defaults must agree, or the file would say one thing and the C do
    # another.
    m = load_model(PAPER_MODEL)
    phys = PhysicalParams()
    assert {k: v for k, v in m.parameters.items()} == {k: float(getattr(phys, k))
                                                       for k in m.parameters}


def test_a_decimal_number_is_read_exactly_as_written():
    e = compile_expression("e", "1.5e-4*x + 0.1", {"x"})
    sp = sympy_backend()
    x = sp.sym("x")
    assert sympy.simplify(e.emit({"x": x}, sp) - (sympy.Rational(3, 20000) * x
                                                  + sympy.Rational(1, 10))) == 0


def test_pi_and_every_function_are_accepted():
    e = compile_expression("e", "sqrt(x) + exp(x) + log(x) + sin(x) + cos(x) + tan(x) + "
                                "tanh(x) + pi + -x + +x - x**2 / 3", {"x"})
    value = float(e.emit({"x": sympy.Rational(1, 2)}, sympy_backend()).evalf())
    h = 0.5
    expect = (math.sqrt(h) + math.exp(h) + math.log(h) + math.sin(h) + math.cos(h)
              + math.tan(h) + math.tanh(h) + math.pi - h + h - h ** 2 / 3)
    assert value == pytest.approx(expect, rel=1e-14)


# ---------------------------------------------------------------------------- nothing runs

@pytest.mark.parametrize("volume, token", [
    ("__import__('os').system('touch pwned')", "__import__('os').system"),
    ("__import__('os')", "__import__"),
    ("x.real", "x.real"),
    ("(lambda: 1)()", "lambda: 1"),
    ("open('f')", "open"),
    ("[x][0]", "[x][0]"),
    ("sqrt(x, 2)", "sqrt(x, 2)"),
    ("sqrt(x=1)", "sqrt(x=1)"),
    ("'x'", "'x'"),
    ("x if x else 1", "x if x else 1"),
    ("x < 1", "x < 1"),
    ("y + x", "y"),
    ("True * x", "True"),
    ("1j * x", "1j"),
    ("x @ x", "x @ x"),
])
def test_anything_but_the_grammar_is_refused_naming_the_token(tmp_path, volume, token,
                                                               monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _edit(tmp_path, 'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + V0"',
                 f'volume = """{volume}"""')
    with pytest.raises(ParameterError) as err:
        load_model(path)
    message = str(err.value)
    assert message.startswith(f"{path}: actuator[2].volume = ")
    assert repr(token) in message and "\n" not in message
    assert not (tmp_path / "pwned").exists()


@pytest.mark.parametrize("volume, match", [
    ("V0 + 9**9**9**9*x", r"actuator\[2\].volume: an exponent in .* = 387420489\.0 .*"
                          r"magnitude <= 1000"),
    ("V0 + x**1e6", r"an exponent .* = 1000000\.0 .*magnitude <= 1000"),
    ("V0 + (x + 0.01)**x", r"an exponent that depends on x, 'x' is not"),
])
def test_a_power_that_would_not_end_is_refused(tmp_path, volume, match):
    # Exact arithmetic on 9**9**9**9 would never finish: a colleague's file must not hang
    # the tool any more than run code.
    path = _edit(tmp_path, 'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + V0"',
                 f'volume = "{volume}"')
    with pytest.raises(ParameterError, match=match):
        load_model(path)


@pytest.mark.parametrize("text", ["(" * 5000 + "x" + ")" * 5000, "+".join(["x"] * 50000)])
def test_an_expression_too_deep_to_walk_is_refused_not_a_crash(text):
    with pytest.raises(ParameterError, match=r"actuator\[1\].volume = .*(nested less deeply|"
                                             r"too many nested parentheses)") as err:
        compile_expression("m.toml: actuator[1].volume", text, {"x"})
    assert len(str(err.value)) < 600  # the value is shown cut short


def test_a_syntax_error_names_its_column(tmp_path):
    path = _edit(tmp_path, 'K0 = "k0*L0**2/n_L*(d_c/3 + D_s/2)"', 'K0 = "k0*L0**2/(n_L"')
    with pytest.raises(ParameterError, match=r"definitions.K0 = .*syntax error at column"):
        load_model(path)


# ---------------------------------------------------------------------------- the checks

@pytest.mark.parametrize("old, new, match", [
    ("Gamma0 = 2e9", "Gamma0 = nan", r"parameters.Gamma0 = nan .*finite"),
    ("Gamma0 = 2e9", "Gamma0 = 'big'", r"parameters.Gamma0 = 'big' .*real number"),
    ("Gamma0 = 2e9", "Gamma0 = true", r"parameters.Gamma0 = True"),
    ("rho = 1000.0", "", r"parameters = .*missing rho"),
    ('x_max = "x_M - x0"', 'x_max = "-x0"', r"axis = .*x_min < x_max"),
    ('x_max = "x_M - x0"', 'x_max = "-2*x0"', r"axis = .*x_min < x_max"),
    ('x_max = "x_M - x0"', 'x_max = "x_M"', r"actuator 'LHS'.volume = .*finite volume > 0"),
    ('name = "RHS"', 'name = "LHS"', r"actuator\[2\].name = 'LHS' .*no other actuator"),
    ('name = "RHS"', 'name = "2HS"', r"actuator\[2\].name = '2HS' .*identifier"),
    ("[axis]", "[axis]\nx_mid = 0", r"\[axis\] = 'x_mid' .*unknown key"),
    ("[model]", "[model]\nversion = 2", r"\[model\] = 'version' .*unknown key"),
    ('K0 = "', 'x = "', r"definitions.x = 'x' .*not x"),
    ('K0 = "', 'V0 = "', r"definitions.V0 = .*is a parameter"),
    ('name = "paper_bellows"', 'name = "paper bellows"', r"model.name = .*identifier"),
])
def test_a_bad_file_is_refused_in_one_line(tmp_path, old, new, match):
    with pytest.raises(ParameterError, match=match) as err:
        load_model(_edit(tmp_path, old, new))
    assert "\n" not in str(err.value) and str(err.value).startswith(str(tmp_path))


def test_a_volume_whose_area_vanishes_on_the_axis_is_refused(tmp_path):
    # V = V0 + K*(x - c)^2 has dV/dx = 0 at x = c, inside the axis: the law divides by A.
    path = _edit(tmp_path, 'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + V0"',
                 'volume = "V0 + 1e-3*(x - 0.001)**2"')
    with pytest.raises(ParameterError, match=r"actuator 'RHS'.volume = .*non-zero and of one "
                                             r"sign .*the law divides by it"):
        load_model(path)


def test_no_actuator_and_a_missing_file_are_refused(tmp_path):
    text = PAPER_TEXT[:PAPER_TEXT.index("[[actuator]]")]
    with pytest.raises(ParameterError, match=r"actuator = None .*at least one"):
        load_model(_write(tmp_path, text))
    with pytest.raises(ParameterError, match=r"model file = .*an existing TOML file"):
        load_model(tmp_path / "nope.toml")
    with pytest.raises(ParameterError, match=r"valid TOML"):
        load_model(_write(tmp_path, "[model\nname = 1"))


def test_one_actuator_and_three_actuators_are_models(tmp_path):
    one = """
[model]
name = "cylinder_against_a_spring"
[parameters]
Gamma0 = 1e9
rho = 1000.0
R = 5.0
m = 0.1
D = 0.02
[axis]
x_min = 0.0
x_max = 0.01
[[actuator]]
name = "CYL"
volume = "pi*D**2/4*(0.012 - x)"
"""
    m = load_model(_write(tmp_path, one, "one.toml"))
    assert m.n_actuators == 1 and (m.x_min, m.x_max) == (0.0, 0.01)
    three = one.replace('name = "CYL"', 'name = "AAA"') + """
[[actuator]]
name = "BBB"
volume = "pi*D**2/4*(0.002 + x)"
[[actuator]]
name = "CCC"
volume = "2*pi*D**2/4*(0.003 + x)"
"""
    assert [a.name for a in load_model(_write(tmp_path, three, "three.toml")).actuators] == \
        ["AAA", "BBB", "CCC"]


# ---------------------------------------------------------------------------- the examples

EXAMPLES = sorted((PAPER_MODEL.parent / "examples").glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.stem)
def test_every_shipped_example_is_a_model(path):
    m = load_model(path)
    assert m.n_actuators >= 1 and m.x_min < m.x_max
    # Each area keeps one sign over the axis, and the areas are not all of one sign when
    # there are actuators on both sides (every pair and the three pistons).
    sp = sympy_backend()
    x = sp.sym("x")
    mid = sympy.Rational((m.x_min + m.x_max) / 2)
    signs = [sympy.sign(a.subs(x, mid)) for a in m.areas(x, sp)]
    assert all(s != 0 for s in signs)
    if m.n_actuators > 1:
        assert set(signs) == {-1, 1}


def test_the_worked_example_in_the_docs_is_the_shipped_file():
    doc = (PAPER_MODEL.parents[1] / "docs" / "model-file.md").read_text()
    block = doc.split("```toml\n", 1)[1].split("```", 1)[0]
    shipped = PAPER_MODEL.parent / "examples" / "cylinders.toml"
    assert block == shipped.read_text()
    m = load_model(shipped)
    sp = sympy_backend()
    x = sp.sym("x")
    S = sympy.pi * sympy.Rational(2, 100) ** 2 / 4
    assert [sympy.simplify(a - e) for a, e in zip(m.areas(x, sp), (-S, S))] == [0, 0]


def test_the_plant_reads_its_volumes_from_the_model_file(tmp_path, monkeypatch):
    """model/plant.py's eq. (3) is the model file's: an edit of the file (not of Python)
    changes the volumes every stage derives from."""
    edited = _edit(tmp_path, 'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + V0"',
                   'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + V0 + 1e-6"')
    phys = PhysicalParams()
    before = [float(v) for v in plant.volumes(0.001, phys, sympy_backend())]
    monkeypatch.setattr(plant, "MODEL_FILE", edited)
    after = [float(v) for v in plant.volumes(0.001, phys, sympy_backend())]
    assert after[0] == before[0] and after[1] == pytest.approx(before[1] + 1e-6, rel=1e-12)


def test_the_model_file_is_hashed_into_generated():
    from bellowpair.codegen.fingerprint import source_files

    assert "model/paper_bellows.toml" in [name for name, _ in source_files()]


# ------------------------------------------------------------------ [potential] and [units]

BARE_TEXT = PAPER_TEXT[:PAPER_TEXT.index("\n[units]")] + "\n"   # the issue's file, verbatim


def _insert(tmp_path, text):
    return _write(tmp_path, BARE_TEXT.replace("[axis]", text + "\n\n[axis]", 1))


def test_the_shipped_file_is_the_issues_plus_units(tmp_path):
    shipped, bare = load_model(PAPER_MODEL), load_model(_write(tmp_path, BARE_TEXT))
    def seen(m):
        return m.parameters, [(a.name, a.volume.text) for a in m.actuators], m.axis()

    assert seen(bare) == seen(shipped)
    assert bare.units == () and all(shipped.unit(k) != "SI" for k in shipped.parameters)

def test_a_potential_and_units_are_read(tmp_path):
    path = _insert(tmp_path, '[potential]\nenergy = "k0*(x + x0)**2/2"\n\n[units]\nL0 = "m"')
    m = load_model(path)
    sp = sympy_backend()
    x = sp.sym("x")
    assert sympy.simplify(m.potential(x, sp) - sympy.Rational(105, 100) * (x + sympy.Rational(
        375, 100000)) ** 2 / 2) == 0
    assert m.unit("L0") == "m" and m.unit("Gamma0") == "Pa" and m.unit("n_L") == "SI"
    assert m.unit("V0") == "m^3"  # the volumes' dead volume (without [units] too)
    assert load_model(PAPER_MODEL).potential(x, sp) is None


@pytest.mark.parametrize("insert, match", [
    ('[potential]\nenergy = "__import__(\'os\').system(\'touch pwned\')"',
     r"potential.energy = .*the attribute .*is not"),
    ('[potential]\nenergy = "k_s*x**2/2"', r"potential.energy = .*the name 'k_s' is not"),
    ("[potential]\nspring = 1", r"\[potential\] = 'spring' .*unknown key"),
    ("[potential]", r"potential = \[\] .*an energy"),
    ('[potential]\nenergy = "sqrt(x)"', r"potential.energy = 'sqrt\(x\)' .*finite and real on "
                                       r"the axis"),
    ('[units]\nL9 = "m"', r"units.L9 = 'm' .*no parameter 'L9'"),
    ("[units]\nL0 = 3", r"units.L0 = 3 .*a unit as a short string"),
])
def test_a_bad_potential_or_unit_is_refused_in_one_line(tmp_path, monkeypatch, insert, match):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ParameterError, match=match) as err:
        load_model(_insert(tmp_path, insert))
    assert "\n" not in str(err.value)
    assert not (tmp_path / "pwned").exists()


def test_the_axis_follows_replaced_parameters():
    m = load_model(PAPER_MODEL)
    assert m.axis() == (m.x_min, m.x_max) == (-0.00375, 0.00375)
    assert m.axis({"x0": 0.002, "x_M": 0.006}) == pytest.approx((-0.002, 0.004), rel=1e-15)


# ------------------------------------------------------------------ [identification]

IDENTIFICATION = """
[identification]
parameters = ["Gamma0", "V0", "R", "m"]
syringe_inner_diameter_mm = 27.1
method = "__import__('os').system('touch pwned')"
converged = true
iterations = 12
logs = ["run1.csv", "run2.csv"]

[identification.Gamma0]
ci_low = 1.1e6
ci_high = 1.5e6

[[identification.runs]]
log = "run1.csv"
rmse_m = 1.5e-5
"""


def test_an_identification_table_is_read_as_read_only_data(tmp_path, monkeypatch):
    import pickle

    monkeypatch.chdir(tmp_path)
    m = load_model(_write(tmp_path, PAPER_TEXT + IDENTIFICATION))
    ident = m.identification
    assert m.identified_parameters == ("Gamma0", "V0", "R", "m")
    assert ident["syringe_inner_diameter_mm"] == 27.1
    assert ident["Gamma0"]["ci_low"] == 1.1e6 and ident["converged"] is True
    assert ident["logs"] == ("run1.csv", "run2.csv")
    assert ident["runs"][0]["rmse_m"] == 1.5e-5
    # Data, never evaluated: the string stays a string and nothing ran.
    assert ident["method"] == "__import__('os').system('touch pwned')"
    assert not (tmp_path / "pwned").exists()
    # Read-only at every level, and the model file stays frozen, comparable and picklable.
    with pytest.raises(TypeError):
        ident["converged"] = False
    with pytest.raises(TypeError):
        ident["Gamma0"]["ci_low"] = 0.0
    with pytest.raises(AttributeError):
        ident._items = {}
    assert ident.as_dict()["runs"] == [{"log": "run1.csv", "rmse_m": 1.5e-5}]
    assert hash(ident) == hash(pickle.loads(pickle.dumps(ident)))
    assert pickle.loads(pickle.dumps(m)) == m
    # The rest of the file reads as without the table.
    assert load_model(PAPER_MODEL).identification == {}
    assert load_model(PAPER_MODEL).identified_parameters == ()
    assert m.parameters == load_model(PAPER_MODEL).parameters


def test_the_identification_table_is_part_of_the_models_identity(tmp_path):
    plain = load_model(PAPER_MODEL)
    identified = load_model(_write(tmp_path, PAPER_TEXT + "\n[identification]\n"))
    assert identified.identification == {}
    assert identified.sha256 != plain.sha256
    assert identified != plain


@pytest.mark.parametrize("table, key, match", [
    ("[identification.Gamma0]\nci_low = nan", "identification.Gamma0.ci_low",
     r" = nan .*a number must be finite"),
    ("[identification]\nrmse = -inf", "identification.rmse", r" = -inf .*must be finite"),
    ("[identification]\nlogs = [1.0, inf]", "identification.logs[2]", r" = inf "),
    ("[identification]\nwhen = 2024-05-01T10:00:00Z", "identification.when",
     r" = datetime\.datetime\(2024, 5, 1.* a date or time is not"),
    ("[[identification.runs]]\nday = 2024-05-01", "identification.runs[1].day",
     r" = datetime\.date\(2024, 5, 1\) .*a date or time is not"),
    ('[identification]\nparameters = ["Gamma0", "G0"]', "identification.parameters[2]",
     r" = 'G0' .*names of parameters of \[parameters\] .*no parameter 'G0'"),
    ('[identification]\nparameters = "Gamma0"', "identification.parameters",
     r" = 'Gamma0' .*an array of strings"),
    ("[identification]\nparameters = [1, 2]", "identification.parameters",
     r" = \[1, 2\] .*an array of strings"),
    ("[identification]\nsyringe_inner_diameter_mm = 0", "identification.syringe_inner_"
     "diameter_mm", r" = 0 .*> 0 mm"),
    ("[identification]\nsyringe_inner_diameter_mm = -27.0", "identification.syringe_inner_"
     "diameter_mm", r" = -27\.0 .*> 0 mm"),
    ('[identification]\nsyringe_inner_diameter_mm = "27"', "identification.syringe_inner_"
     "diameter_mm", r" = '27' .*a real number"),
    ("identification = 3", "[identification]", r" = 3 .*a table"),
])
def test_a_bad_identification_is_refused_in_one_line_naming_the_key(tmp_path, table, key,
                                                                     match):
    text = (f"{table}\n{PAPER_TEXT}" if table.startswith("identification =")
            else f"{PAPER_TEXT}\n{table}\n")
    path = _write(tmp_path, text)
    with pytest.raises(ParameterError, match=match) as err:
        load_model(path)
    assert str(err.value).startswith(f"{path}: {key} = ")
    assert "\n" not in str(err.value)


# ---------------------------------------------------------------------------- each actuator's fluid

PER_ACTUATOR = PAPER_MODEL.parent / "examples" / "paper_pair_per_actuator.toml"
PER_ACTUATOR_TEXT = PER_ACTUATOR.read_text()


def _edit_per_actuator(tmp_path, old, new):
    assert old in PER_ACTUATOR_TEXT, old
    return _write(tmp_path, PER_ACTUATOR_TEXT.replace(old, new, 1))


def test_each_actuator_may_name_its_own_bulk_modulus_and_dead_volume():
    m = load_model(PER_ACTUATOR)
    assert m.bulk_moduli == ("Gamma0_LHS", "Gamma0_RHS")
    assert m.dead_volumes == ("V0_LHS", "V0_RHS")
    assert "Gamma0" not in m.parameters  # not required when every actuator names its own
    assert [m.unit(n) for n in ("Gamma0_LHS", "V0_RHS", "R", "L0")] == ["Pa", "m^3",
                                                                         "N*s/m", "m"]
    assert [m.role(n) for n in ("Gamma0_RHS", "V0_LHS", "R", "k0")] == ["Gamma0", "V0", "R",
                                                                         "k0"]
    # Without the keys: the paper's one Gamma0 for all, and V0 (which the volumes use).
    paper = load_model(PAPER_MODEL)
    assert paper.bulk_moduli == ("Gamma0", "Gamma0") and paper.dead_volumes == ("V0", "V0")
    assert paper.role("Gamma0") == "Gamma0" and paper.role("V0") == "V0"


def test_a_volume_without_v0_has_no_dead_volume(tmp_path):
    # The RHS's volume without its V0: the LHS keeps V0 as its dead volume, the RHS has none.
    path = _edit(tmp_path, 'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + V0"',
                 'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + 1e-7"')
    assert load_model(path).dead_volumes == ("V0", None)


def test_the_per_actuator_file_is_the_papers_with_its_own_names():
    """The example is the paper's pair, parameter for parameter: with equal values on both
    sides it is the paper's model (tests/model/test_model.py checks the equations)."""
    m, paper = load_model(PER_ACTUATOR), load_model(PAPER_MODEL)
    renamed = {"Gamma0_LHS": "Gamma0", "Gamma0_RHS": "Gamma0", "V0_LHS": "V0",
               "V0_RHS": "V0"}
    assert {renamed.get(k, k): v for k, v in m.parameters.items()} == paper.parameters
    assert (m.x_min, m.x_max) == (paper.x_min, paper.x_max)
    for a, b, side in zip(m.actuators, paper.actuators, ("LHS", "RHS")):
        assert a.name == b.name == side
        assert a.volume.text == b.volume.text.replace("V0", f"V0_{side}")


@pytest.mark.parametrize("old, new, match", [
    ('bulk_modulus = "Gamma0_RHS"', 'bulk_modulus = "Gamma0_XYZ"',
     r"actuator\[2\].bulk_modulus = 'Gamma0_XYZ' .*the name of a parameter .*Gamma0_LHS"),
    ('bulk_modulus = "Gamma0_RHS"', "bulk_modulus = 2e9",
     r"actuator\[2\].bulk_modulus = 2000000000.0 .*the name of a parameter"),
    ("Gamma0_RHS = 2e9", "Gamma0_RHS = -2e9",
     r"parameters.Gamma0_RHS \(actuator 'RHS''s bulk modulus\) = -2000000000.0 .*> 0 Pa"),
    ('dead_volume = "V0_RHS"', 'dead_volume = "V0_LHS"',
     r"actuator\[2\].dead_volume = 'V0_LHS' .*that its volume uses .*V0_RHS"),
    ('dead_volume = "V0_RHS"', 'dead_volume = "nope"',
     r"actuator\[2\].dead_volume = 'nope' .*that its volume uses"),
    ('bulk_modulus = "Gamma0_RHS"\n', "",
     r"parameters = .*missing Gamma0; Gamma0 is the bulk modulus of every actuator that "
     r"names no bulk_modulus"),
    ('bulk_modulus = "Gamma0_RHS"', 'bulk_modulus = "Gamma0_RHS"\nfluid = "water"',
     r"actuator\[2\] = 'fluid' .*unknown key"),
])
def test_a_bad_bulk_modulus_or_dead_volume_is_refused_in_one_line(tmp_path, old, new, match):
    with pytest.raises(ParameterError, match=match) as err:
        load_model(_edit_per_actuator(tmp_path, old, new))
    assert "\n" not in str(err.value) and str(err.value).startswith(str(tmp_path))


def test_a_bulk_modulus_replaced_at_run_time_must_stay_positive():
    from bellowpair.model.params import ModelParams

    m = load_model(PER_ACTUATOR)
    assert ModelParams(m, Gamma0_RHS=1e6).Gamma0_RHS == 1e6
    with pytest.raises(ParameterError, match=r"model.Gamma0_RHS = 0.0 .*> 0 Pa"):
        ModelParams(m, Gamma0_RHS=0.0)
