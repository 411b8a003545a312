"""extensions: a model file other than the paper's gets its own extension, generated, compiled
and loaded on demand (bellowpair.extensions), side by side with the installed one; the compiled
functions and both simulation engines run it for N = 1 and N = 3 actuators.

The builds run the C compiler (a process): every test that needs one is marked
``subprocess`` (``make test`` runs them, ``make test-fast`` does not).  One module-scoped build
of each example model serves the tests, into a temporary ``BELLOWPAIR_BUILD_DIR``.
"""

import ast
import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from bellowpair import _bellowpair, extensions, sim
from bellowpair.codegen.functions import build
from bellowpair.codegen.registry import by_name, registry_for
from bellowpair.compiled import CompiledFunction, Controller, Geometry, Plant
from bellowpair.model import Envelope, EnvelopeError
from bellowpair.model.errors import ModelError, ParameterError
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.model.params import ModelParams

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "model" / "examples"
#: The example models built here: file stem -> (model name, N, a setpoint inside the axis, m).
MODELS = {
    "three_on_one_axis": ("three_pistons", 3, 1e-3),
    "single_piston": ("single_piston", 1, 6e-3),
}
builds = pytest.mark.subprocess  # runs the C compiler


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """Both example models generated and built once into a temporary build root (set as
    BELLOWPAIR_BUILD_DIR for the module's tests): ``{stem: (model, module path)}``."""
    root = tmp_path_factory.mktemp("models_build")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(extensions.BUILD_DIR_ENV, str(root))
        out = {}
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # the sources compile warning-free
            for stem in MODELS:
                model = load_model(EXAMPLES / f"{stem}.toml")
                out[stem] = (model, extensions.build_for(model))
        yield out


# --- building, stamps, loading ----------------------------------------------------------

@builds
def test_builds_land_in_the_model_folder_with_a_stamp(built):
    for stem, (name, n, _x_star) in MODELS.items():
        model, path = built[stem]
        folder = extensions.build_root() / "models" / name
        assert path.parent == folder and path.name.startswith(f"_bp_{name}.")
        assert (folder / "generated" / "bellowpair_gen.c").is_file()
        manifest = json.loads((folder / "generated" / "manifest.json").read_text())
        assert manifest["model"]["name"] == name
        assert manifest["tuning"] == extensions.ON_DEMAND_TUNING
        stamp_text = (folder / f"_bp_{name}.json").read_text()
        stamp = json.loads(stamp_text)
        assert stamp_text == json.dumps(stamp, indent=2, sort_keys=True) + "\n"
        assert stamp["model_hash"] == manifest["model_hash"]
        assert set(stamp["sources"]) == {"_bellowpair.c", "_dopri5.h"}
        assert stamp["flags"] == list(extensions.COMPILE_FLAGS)


@builds
def test_two_models_load_side_by_side(built):
    three = extensions.load_for(built["three_on_one_axis"][0])
    one = extensions.load_for(built["single_piston"][0])
    assert (three.__name__, three.N_ACTUATORS, three.MODEL_NAME) == (
        "_bp_three_pistons", 3, "three_pistons")
    assert (one.__name__, one.N_ACTUATORS, one.MODEL_NAME) == (
        "_bp_single_piston", 1, "single_piston")
    assert three.Function is not one.Function
    assert three.Function.__name__ == "Function" and three.Function.__module__ == "_bp_three_pistons"
    assert (_bellowpair.N_ACTUATORS, _bellowpair.MODEL_NAME) == (2, "paper_bellows")
    assert _bellowpair.Function.__module__ == "bellowpair._bellowpair"
    # Loaded once per file: the same module again, and what extension_for gives.
    assert extensions.load_for(built["single_piston"][0]) is one
    assert extensions.extension_for(built["single_piston"][0]) is one
    # All three evaluate in one process.
    assert len(Geometry(model=built["three_on_one_axis"][0]).eval(0.0)) == 7
    assert len(Geometry(model=built["single_piston"][0]).eval(5e-3)) == 3
    assert len(Geometry().eval(0.0)) == 5


def _casadi_outputs(name, model, inputs, params):
    f = build(by_name(name, registry_for(model.n_actuators)), model)
    out = f(*inputs, params)
    out = out if isinstance(out, (tuple, list)) else (out,)
    return np.array([float(v) for v in out])


def _random_inputs(spec, env, rng):
    values = []
    for port in spec.inputs:
        if port.bound == "params":
            continue
        b = env.bound(port.bound, port.unit)
        lo, hi = (b.low, b.high) if math.isfinite(b.low) else (-1.0, 1.0)
        if port.name == "p":
            lo, hi = -0.02, 0.02
        elif port.name.startswith("U"):
            lo, hi = -1e-7, 1e-7
        span = hi - lo
        values.append(float(rng.uniform(lo + 1e-3 * span, hi - 1e-3 * span)))
    return values


@builds
@pytest.mark.parametrize("stem", sorted(MODELS))
@pytest.mark.parametrize("name", ["controller", "controller_matching", "plant", "geometry",
                                  "closed_loop"])
def test_on_demand_functions_equal_casadi(built, stem, name):
    """The on-demand extension's outputs are CasADi's evaluation of codegen.functions.build
    for the model, at random points inside the envelope, within 1e-12 relative."""
    model = built[stem][0]
    f = CompiledFunction(name, model=model)
    assert f.extension.MODEL_NAME == model.name
    env = Envelope.from_params(ModelParams(model))
    rng = np.random.default_rng(20261212)
    for _ in range(20):
        inputs = _random_inputs(f.spec, env, rng)
        actual = np.array(f.eval(*inputs))
        expected = _casadi_outputs(name, model, inputs, list(f.params))
        np.testing.assert_allclose(actual, expected, rtol=1e-12, atol=0,
                                   err_msg=f"{model.name} {name} at {inputs}")


@builds
def test_controller_of_a_model_names_its_ports(built):
    model = built["three_on_one_axis"][0]
    ctl = Controller(model=model)
    assert ctl.input_names == ("x", "xdot", "P1", "P2", "P3", "F_hat", "x_star")
    assert ctl.output_names == ("U1", "U2", "U3", "F_hat_dot", "F_tilde")
    assert isinstance(ctl.phys, ModelParams) and ctl.model is model
    with pytest.raises(TypeError, match="takes 7 inputs"):
        ctl.eval(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    with pytest.raises(EnvelopeError, match=r"^x = 0.006 m is outside the validity envelope: "
                                            r"allowed \(-0.005, 0.005\) m"):
        ctl.eval(6e-3, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    # A ModelParams carries its model; another model's parameters are refused.
    assert Controller(ModelParams(model)).model is model
    with pytest.raises(ParameterError, match=r"^phys = .* the parameters of model "
                                             r"'single_piston'"):
        Controller(ModelParams(model), model=built["single_piston"][0])


@builds
def test_a_second_build_does_not_rebuild(built):
    model, path = built["three_on_one_axis"]
    stamp = path.with_name("_bp_three_pistons.json")
    manifest = path.parent / "generated" / "manifest.json"
    before = [p.stat().st_mtime_ns for p in (path, stamp, manifest)]
    assert extensions.build_for(model) == path
    assert extensions.generate_for(load_model(EXAMPLES / "three_on_one_axis.toml")) == \
        manifest.parent
    assert [p.stat().st_mtime_ns for p in (path, stamp, manifest)] == before


@builds
def test_changing_the_model_file_rebuilds(tmp_path, monkeypatch):
    monkeypatch.setenv(extensions.BUILD_DIR_ENV, str(tmp_path / "root"))
    source = tmp_path / "piston.toml"
    shutil.copyfile(EXAMPLES / "single_piston.toml", source)
    first = load_model(source)
    path = extensions.build_for(first)
    old = extensions.load_for(first)
    stamp = path.with_name("_bp_single_piston.json")
    before = (path.stat().st_mtime_ns, stamp.read_text())
    # The same bytes elsewhere: the same model, nothing to do.
    shutil.copyfile(source, tmp_path / "again.toml")
    extensions.build_for(load_model(tmp_path / "again.toml"))
    assert (path.stat().st_mtime_ns, stamp.read_text()) == before
    # One more comment line: another file, another hash, a rebuild.
    source.write_text(source.read_text() + "# touched\n")
    second = load_model(source)
    assert extensions.build_for(second) == path
    assert stamp.read_text() != before[1]
    assert json.loads(stamp.read_text())["model_hash"] != json.loads(before[1])["model_hash"]
    # This process holds the first build: the second loads beside it, from a copy.
    new = extensions.load_for(second)
    assert new is not old and new.MODEL_HASH != old.MODEL_HASH
    assert Path(new.__file__).parent.parent == path.parent / "loaded"
    assert new.MODEL_HASH == json.loads(stamp.read_text())["model_hash"]
    assert Geometry(model=second).eval(5e-3) == Geometry(model=first).eval(5e-3)


def test_the_paper_file_is_the_installed_module(tmp_path):
    assert extensions.extension_for() is _bellowpair
    assert extensions.extension_for(load_model(PAPER_MODEL)) is _bellowpair
    copy = tmp_path / "paper_copy.toml"
    shutil.copyfile(PAPER_MODEL, copy)
    paper = load_model(copy)
    assert extensions.is_installed_model(paper)
    ctl = Controller(model=paper)
    assert ctl.extension is _bellowpair
    assert ctl.params == Controller().params
    assert ctl.eval(1e-3, 0.0, 1e4, 2e4, 0.0, 0.0) == Controller().eval(1e-3, 0.0, 1e4, 2e4,
                                                                          0.0, 0.0)


def test_the_build_flags_are_setup_pys():
    tree = ast.parse((REPO / "setup.py").read_text())
    args = [kw.value for node in ast.walk(tree) if isinstance(node, ast.Call)
            for kw in node.keywords if kw.arg == "extra_compile_args"]
    assert [tuple(ast.literal_eval(a)) for a in args] == [extensions.COMPILE_FLAGS]


@builds
def test_no_compiler_is_one_line_naming_the_model(tmp_path, monkeypatch):
    monkeypatch.setenv(extensions.BUILD_DIR_ENV, str(tmp_path / "root"))
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    model = load_model(EXAMPLES / "single_piston.toml")
    with pytest.raises(ModelError, match=r"^building the extension of model 'single_piston': "
                                         r"no C compiler found") as info:
        extensions.build_for(model)
    assert "\n" not in str(info.value)


@builds
def test_a_failing_compiler_is_named_with_its_first_error(tmp_path, monkeypatch):
    monkeypatch.setenv(extensions.BUILD_DIR_ENV, str(tmp_path / "root"))
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\necho 'note: something first' >&2\n"
                    "echo '_bellowpair.c:1:1: error: boom' >&2\n"
                    "echo 'more detail' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    model = load_model(EXAMPLES / "single_piston.toml")
    with pytest.raises(ModelError, match=r"^building the extension of model 'single_piston': "
                                         r".*fakecc failed \(exit 1\): _bellowpair.c:1:1: "
                                         r"error: boom$"):
        extensions.build_for(model)
    assert not list((tmp_path / "root" / "models" / "single_piston").glob("_bp_*"))


def test_not_a_model_is_a_type_error():
    with pytest.raises(TypeError, match=r"model = 'single_piston': expected a ModelFile"):
        extensions.build_for("single_piston")


# --- the plant integrator (the emulator's) for N actuators ------------------------------

def _rk4_reference(plant, geom, y, U, force, dt, n):
    def f(y):
        xdot = y[1] / geom.eval(y[0])[0]
        F = force[0] + force[1] * y[0] + force[2] * math.tanh(force[3] * xdot)
        return np.array(plant.eval(*y, *U, F))
    y = np.array(y, dtype=float)
    for _ in range(n):
        k1 = f(y)
        k2 = f(y + 0.5 * dt * k1)
        k3 = f(y + 0.5 * dt * k2)
        k4 = f(y + dt * k3)
        y = y + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


@builds
@pytest.mark.parametrize("stem", sorted(MODELS))
def test_integrate_plant_takes_n_flows(built, stem):
    model = built[stem][0]
    n = model.n_actuators
    plant, geom = Plant(model=model), Geometry(model=model)
    env = plant.envelope
    bounds = (env.x.low, env.x.high, env.pressure.low, env.pressure.high)
    y0 = sim.rest_state(plant.phys, model)[:-1]          # (x, p, P1..PN)
    U = tuple(1e-8 * (j + 1) * (-1) ** j for j in range(n))
    force = (0.01, 1.0, 0.02, 3.0)
    status, y, done, bad, _value = plant.extension.integrate_plant(
        plant.params, y0, U, force, 1e-5, 200, bounds)
    assert (status, done, bad) == (0, 200, 0) and len(y) == n + 2
    np.testing.assert_allclose(y, _rk4_reference(plant, geom, y0, U, force, 1e-5, 200),
                               rtol=1e-12, atol=1e-300)
    with pytest.raises(ValueError, match=rf"U \(one flow per actuator\): expected {n} values, "
                                         rf"got {n + 1}"):
        plant.extension.integrate_plant(plant.params, y0, (0.0,) * (n + 1), force, 1e-5, 1,
                                        bounds)
    # A flow that over-pressurises the last actuator: its pressure index is named.
    big = tuple([0.0] * (n - 1) + [1e-3 * (1 if n == 1 else -1)])
    status, y, done, bad, value = plant.extension.integrate_plant(
        plant.params, y0, big, (0.0,) * 4, 1e-4, 100, bounds)
    assert status == 1 and 2 <= bad < n + 2 and not env.pressure.contains(value)


# --- the closed loop for N = 1 and N = 3, both engines ----------------------------------

FORCE_AT = {"F1": lambda x: 0.0, "F2": lambda x: 10.0 * x, "F3": lambda x: -10.0 * x}


@builds
@pytest.mark.parametrize("stem", sorted(MODELS))
@pytest.mark.parametrize("force", ["F1", "F2", "F3"])
def test_engines_agree_and_settle_for_n_actuators(built, stem, force):
    """The generated closed loop integrated in C is the trajectory of solve_ivp's RK45 on the
    compiled plant/controller/geometry, for a model of N = 1 or N = 3 actuators, and the
    simulation gains bring x to x_star (same tolerances as the pair's test in test_sim)."""
    model = built[stem][0]
    _name, n, x_star = MODELS[stem]
    fast = sim.simulate(force, sim.SimConfig(model=model, engine="c", x_star=x_star))
    ref = sim.simulate(force, sim.SimConfig(model=model, method="RK45", x_star=x_star))
    assert np.max(np.abs(fast.columns["x"] - ref.columns["x"])) < 1e-10
    assert np.max(np.abs(fast.columns["F_tilde"] - ref.columns["F_tilde"])) < 1e-9
    assert abs(fast.final("x") - x_star) < 1e-6
    assert abs(fast.final("F_tilde") - FORCE_AT[force](x_star)) < 2e-4
    assert 0 < sim.settling_time(fast.columns["t"], fast.columns["x"], x_star) < 20
    s = fast.metadata["solver"]
    assert s["engine"] == "c" and s["naccept"] > 0
    assert 0.8 < s["nfev"] / ref.metadata["solver"]["nfev"] < 1.25
    assert tuple(fast.columns) == sim.csv_columns(n)
    assert fast.metadata["model"]["name"] == model.name
    assert fast.metadata["model_hash"] == extensions.load_for(model).MODEL_HASH


@builds
def test_single_piston_starts_at_rest_against_its_spring(built):
    """The default start holds the spring (3 N at mid-stroke) with a positive pressure."""
    model = built["single_piston"][0]
    config = sim.SimConfig(model=model)
    x, p, P1, F_hat = config.initial_state
    assert (x, p, F_hat) == (5e-3, 0.0, 0.0)
    assert P1 == pytest.approx(200.0 * (5e-3 + 0.010) / 2.0e-4, rel=1e-12)  # k_s (x - x_s) / S
    assert abs(Plant(model=model).eval(x, p, P1, 0.0, 0.0)[1]) < 1e-9   # pdot ~ 0 N
    assert config.atol == (1e-12, 1e-12, 1e-6, 1e-10)
    three = sim.SimConfig(model=built["three_on_one_axis"][0])
    assert three.initial_state == (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@builds
def test_mismatch_path_for_three_actuators(built):
    """bp_geometry + bp_controller + bp_plant assembled in C (N = 3) = the fused
    bp_closed_loop, and a mismatched plant still settles."""
    model = built["three_on_one_axis"][0]
    fused = sim.simulate("F2", sim.SimConfig(model=model, engine="c", duration=5.0))
    split = sim.simulate("F2", sim.SimConfig(model=model, engine="c", duration=5.0,
                                             plant_phys=ModelParams(model)))
    assert np.max(np.abs(fused.columns["x"] - split.columns["x"])) < 1e-10
    plant = ModelParams(model).replace(R=4.5, m=0.27, Gamma0=1.8e9)
    res = sim.simulate("F2", sim.SimConfig(model=model, engine="c", plant_phys=plant))
    assert abs(res.final("x") - 1e-3) < 1e-6
    assert res.metadata["plant_physical_params"]["R"] == 4.5


@builds
def test_leaving_the_envelope_names_the_state(built):
    model = built["three_on_one_axis"][0]
    with pytest.raises(EnvelopeError, match=r"^x = .* is outside the validity envelope: "
                                            r"allowed \(-0.005, 0.005\) m"):
        sim.simulate(sim.ForceLaw(F_0=50.0), sim.SimConfig(model=model, engine="c",
                                                           duration=1.0))


@builds
def test_csv_and_figure_for_n_actuators(built, tmp_path):
    for stem in sorted(MODELS):
        model = built[stem][0]
        n = model.n_actuators
        res = sim.simulate("F2", sim.SimConfig(model=model, engine="c", duration=1.0,
                                               x_star=MODELS[stem][2]))
        path = sim.write_csv(res, tmp_path / f"{stem}.csv")
        header = path.read_text().splitlines()[0].split(",")
        assert header == list(sim.csv_columns(n))
        meta = json.loads(path.with_suffix(".json").read_text())
        assert set(meta["solver"]["atol"]) == set(sim.state_names(n))
        assert meta["units"][f"P{n}"] == "Pa" and meta["units"][f"U{n}"] == "m^3/s"
        assert meta["physical_params"] == model.parameters
        png = sim.plot_fig2([res], tmp_path / f"{stem}.png").read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_sim_config_refuses_what_does_not_fit_the_model():
    model = load_model(EXAMPLES / "single_piston.toml")
    with pytest.raises(ParameterError, match=r"^SimConfig.initial_state = \(0.0, 0.0, 0.0, "
                                             r"0.0, 0.0\) .* 4 numbers, one per state "
                                             r"\(x, p, P1, F_hat\)"):
        sim.SimConfig(model=model, initial_state=(0.0,) * 5)
    with pytest.raises(ParameterError, match=r"^SimConfig.phys = .* ModelParams\(model\) of "
                                             r"model 'single_piston'"):
        sim.SimConfig(model=model, phys=sim.PhysicalParams())
    with pytest.raises(ParameterError, match=r"^SimConfig.plant_phys = .* parameters of the "
                                             r"paper's pair"):
        sim.SimConfig(engine="c", plant_phys=ModelParams(model))
    with pytest.raises(ParameterError, match=r"^SimConfig.model = 'single_piston'"):
        sim.SimConfig(model="single_piston")
