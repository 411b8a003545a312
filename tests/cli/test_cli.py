"""The console script: help, generate --check, and clear errors for bad input."""

import json
import shutil
import subprocess
import textwrap
import sys
from pathlib import Path

import pytest

EXE = shutil.which("bellowpair", path=str(Path(sys.executable).parent))


def run(*args, cwd=None):
    return subprocess.run([EXE, *args], capture_output=True, text=True, cwd=cwd, timeout=300)


def test_the_package_imports_from_the_repository_root_as_installed(repo):
    """No folder at the root shadows the package: ``python`` started in the root (as
    ``python -m pytest`` is) imports the editable install, with its mapped subpackages and
    the compiled extension."""
    import bellowpair
    import bellowpair.model

    assert not (repo / "bellowpair").exists()  # the root package is src/bellowpair
    assert Path(bellowpair.__file__).resolve() == repo / "src" / "bellowpair" / "__init__.py"
    assert Path(bellowpair.model.__file__).resolve() == repo / "model" / "__init__.py"
    code = ("import bellowpair.model, bellowpair.firmware_host, bellowpair._bellowpair as ext;"
            "print(bellowpair.firmware_host.__file__, ext.__file__)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=repo, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    firmware_host, ext = proc.stdout.split()
    assert Path(firmware_host).resolve() == repo / "firmware_host" / "__init__.py"
    assert Path(ext).resolve().parent == repo / "src" / "bellowpair"
    proc = subprocess.run([sys.executable, "-m", "pytest", "--co", "-q",
                           "tests/firmware_host/test_steps.py"], cwd=repo, capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0 and "tests collected" in proc.stdout, proc.stdout + proc.stderr


def test_help_lists_subcommands():
    proc = run("--help")
    assert proc.returncode == 0
    for sub in ("generate", "simulate", "info"):
        assert sub in proc.stdout


def test_help_lists_tuning_and_gain_options():
    proc = run("--help")
    assert "tuning" in proc.stdout and "verify" in proc.stdout
    for sub in ("generate", "tuning", "simulate", "verify"):
        proc = run(sub, "--help")
        assert proc.returncode == 0, proc.stderr
        for option in ("--gains", "--gains-file", "--k-p", "--k-m", "--k-i", "--alpha"):
            assert option in proc.stdout, (sub, option)
    assert "--allow-unstable" in run("generate", "--help").stdout
    assert "--epsilon" in run("tuning", "--help").stdout


def test_generate_check_passes_on_committed_tree(repo):
    proc = run("generate", "--check", "--out", str(repo / "generated"))
    assert proc.returncode == 0, proc.stderr


def test_generate_needs_no_extension(repo):
    """`bellowpair generate` comes before the extension it rebuilds: the parser and the
    command run with the extension unimportable (as after a model edit that breaks it)."""
    code = textwrap.dedent("""
        import sys

        class NoExtension:
            def find_spec(self, name, path=None, target=None):
                if name == "bellowpair._bellowpair":
                    raise ImportError("the extension is not importable in this test")

        sys.meta_path.insert(0, NoExtension())
        from bellowpair.cli import main
        status = main(["generate", "--check", "--out", sys.argv[1]])
        assert "bellowpair._bellowpair" not in sys.modules
        sys.exit(status)
    """)
    proc = subprocess.run([sys.executable, "-c", code, str(repo / "generated")],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "matches a fresh generation" in proc.stdout


def test_generate_check_fails_on_edited_copy(repo, tmp_path):
    shutil.copytree(repo / "generated", tmp_path / "g")
    c_file = tmp_path / "g" / "bellowpair_gen.c"
    c_file.write_text(c_file.read_text().replace("casadi_real a0", "casadi_real  a0", 1))
    proc = run("generate", "--check", "--out", str(tmp_path / "g"))
    assert proc.returncode == 1
    assert "bellowpair_gen.c" in proc.stderr and "make generate" in proc.stderr


def test_generate_writes_all_files(tmp_path, fresh_generation):
    proc = run("generate", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "bellowpair_gen.c", "bellowpair_gen.h", "bellowpair_registry.h", "manifest.json"]
    assert "bp_controller" in proc.stdout
    # The console script writes what the library writes (another process, another path).
    for p in tmp_path.iterdir():
        assert p.read_bytes() == (fresh_generation / p.name).read_bytes(), p.name


def test_simulate_rejects_setpoint_outside_stroke(tmp_path):
    proc = run("simulate", "--out", str(tmp_path), "--x-star", "0.01", "--forces", "F1")
    assert proc.returncode == 2
    assert "x_star = 0.01 m is outside the validity envelope" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_info_names_the_build():
    proc = run("info")
    assert proc.returncode == 0
    assert "CasADi 3.8.2" in proc.stdout and "controller" in proc.stdout


def test_extension_was_built_from_installed_model():
    from bellowpair import compiled
    from bellowpair.codegen.fingerprint import model_source_hash

    assert compiled.MODEL_HASH == model_source_hash(), "stale extension: run make generate"


def test_a_python_edit_needs_no_reinstall_a_c_or_generated_change_does(repo):
    """The install is editable: make's install stamp depends only on what builds the
    extension (its C sources, generated/) and the package metadata."""
    if not (repo / ".venv" / ".installed").exists():
        pytest.skip("not installed by make (no .venv/.installed stamp)")

    def up_to_date(*what_if):
        args = ["make", "-q", "install"] + [f"--what-if={p}" for p in what_if]
        return subprocess.run(args, cwd=repo, capture_output=True, timeout=60).returncode == 0

    assert up_to_date()
    python_files = ["firmware_host/loop.py", "firmware_host/emulator/world.py",
                    "model/plant.py", "src/bellowpair/cli/__init__.py", "src/bellowpair/sim.py"]
    assert all((repo / f).is_file() for f in python_files)  # a what-if of nothing proves nothing
    assert up_to_date(*python_files)
    assert not up_to_date("generated/bellowpair_gen.c")
    assert not up_to_date("src/bellowpair/_bellowpair.c")
    assert not up_to_date("pyproject.toml")


# ------------------------------------------------------------------ --model FILE, every stage

EXAMPLES = Path(__file__).resolve().parents[2] / "model" / "examples"
PAPER_FILE = EXAMPLES.parent / "paper_bellows.toml"


def test_every_model_command_takes_a_model_file(tmp_path):
    """generate (default out: build/models/NAME/generated), tuning, verify, simulate, info
    with --model: each names the model and works on its N (here N = 3; verify on the
    cylinder pair)."""
    three = str(EXAMPLES / "three_on_one_axis.toml")
    proc = run("generate", "--model", three, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "build" / "models" / "three_pistons" / "generated"
    assert "for three_pistons (3 actuators: AAA, BBB, CCC)" in proc.stdout
    assert "(x, xdot, P1, P2, P3, F_hat, x_star, params) -> (U1, U2, U3, F_hat_dot" \
        in proc.stdout
    assert sorted(p.name for p in out.iterdir()) == [
        "bellowpair_gen.c", "bellowpair_gen.h", "bellowpair_registry.h", "manifest.json"]
    proc = run("tuning", "--model", three, "--out", str(tmp_path / "t"))
    assert proc.returncode == 0 and "model three_pistons (3 actuators" in proc.stdout
    # verify's plumbing on another model file: the three actuators' own claims take ~1.5 min
    # and are checked in process (tests/verify/test_models.py).
    cylinders = str(EXAMPLES / "cylinders.toml")
    proc = run("verify", "--model", cylinders, "--out", str(tmp_path / "v"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "shipped 0 failing" in proc.stdout and "3 not applicable to this model" in proc.stdout
    assert json.loads((tmp_path / "v" / "verify.json").read_text())["model"]["name"] == \
        "cylinder_pair"
    proc = run("simulate", "--model", three, "--engine", "c", "--forces", "F2", "--out",
               str(tmp_path / "s"), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "peak |P3| [Pa]" in proc.stdout and "peak |P4|" not in proc.stdout
    proc = run("info", "--model", three, cwd=tmp_path)
    assert proc.returncode == 0 and "_bp_three_pistons (built on demand" in proc.stdout
    # The paper's file, byte for byte, is the installed pair.
    proc = run("info", "--model", str(PAPER_FILE))
    assert proc.returncode == 0 and "bellowpair._bellowpair (installed)" in proc.stdout


@pytest.mark.parametrize("command", ["generate", "verify", "tuning", "simulate", "info"])
def test_a_bad_model_file_is_one_line_exit_2_and_nothing_runs(tmp_path, command):
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER_FILE.read_text().replace(
        'volume = "K0*(2/3 - (x + x0)/(2*L0))*sqrt(6*(x + x0)/L0) + V0"',
        'volume = "__import__(\'os\').system(\'touch pwned\')"'))
    args = [command, "--model", str(bad)]
    if command != "info":
        args += ["--out", str(tmp_path / "out")]
    proc = run(*args, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "actuator[2].volume" in lines[0] and "is not allowed" in lines[0]
    assert not (tmp_path / "pwned").exists() and not (tmp_path / "out").exists()
    assert not (tmp_path / "build").exists()
