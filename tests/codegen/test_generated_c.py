"""The generated C (``generated/``) and the extension built from it.

What is checked, with real gcc, real CasADi and the installed extension:

1. ``bellowpair_gen.c`` compiles as strict C99 with every warning an error;
2. the object needs nothing at run time but libm: no allocator, no CasADi; and its header
   names the pinned CasADi version;
3. under AddressSanitizer and UBSan, a plain-C harness (``tests/codegen/c/bp_harness.c``) calls every
   registered function through its CasADi C API over states sampled from the validity
   envelope: no report, and the outputs equal CasADi's own evaluation of the same Functions;
4. generation is deterministic, the committed ``generated/`` equals a fresh generation, and
   ``manifest.json`` describes it (functions, ports, parameter layout, versions, hashes);
5. the installed extension (``bellowpair.compiled``) agrees with CasADi over 3000 states;
6. ``bellowpair.compiled`` imports and evaluates with CasADi and sympy unavailable;
7. inputs outside the envelope, non-finite inputs and wrong argument counts are refused
   with errors that name the input, the value and the allowed range.

Build outputs go to pytest's temporary directories (``tmp_path`` / ``tmp_path_factory``).
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest

from bellowpair import compiled
from bellowpair.codegen import generate as gen
from bellowpair.codegen.fingerprint import model_source_hash, source_files
from bellowpair.codegen.functions import FUNCTION_OPTIONS, build
from bellowpair.codegen.registry import C_PREFIX, FUNCTIONS, by_name
from bellowpair.model import (PARAM_LAYOUT, Envelope, EnvelopeError, Gains, PhysicalParams,
                              param_vector)

REPO = Path(__file__).resolve().parents[2]
GENERATED = REPO / "generated"
GEN_C = GENERATED / "bellowpair_gen.c"
HARNESS_C = Path(__file__).resolve().parent / "c" / "bp_harness.c"

#: Requirement 1, verbatim.
STRICT_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wno-unused-parameter", "-Wpedantic",
                "-Wconversion", "-Werror"]
#: Requirement 3, plus float-divide-by-zero (not part of gcc's "undefined" group: inside the
#: envelope no division may hit zero) and frame pointers for readable reports.  The harness
#: itself is held to the strict warnings too.
SANITIZE_FLAGS = ["-fsanitize=address,undefined,float-divide-by-zero",
                  "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-g", "-O1"]
SANITIZER_ENV = {
    "ASAN_OPTIONS": "detect_leaks=1:halt_on_error=1:abort_on_error=0:"
                    "detect_stack_use_after_return=1:strict_init_order=1",
    "UBSAN_OPTIONS": "print_stacktrace=1:halt_on_error=1",
}

#: Functions of libm the generated code may call (C99 <math.h>, plus glibc's sincos, which
#: gcc substitutes for a sin/cos pair of the same argument).
LIBM = frozenset("""
    sqrt cbrt hypot exp exp2 expm1 log log2 log10 log1p pow sin cos tan sincos asin acos atan
    atan2 sinh cosh tanh asinh acosh atanh erf erfc lgamma tgamma fabs fmin fmax fmod
    remainder floor ceil round trunc rint nearbyint copysign fma
""".split())
ALLOCATORS = frozenset({"malloc", "calloc", "realloc", "free", "aligned_alloc",
                        "posix_memalign", "memalign", "valloc", "pvalloc", "reallocarray"})

#: Agreement of the generated C with CasADi's evaluation: |a - b| <= REL_TOL * max(|a|, |b|)
#: + ABS_FLOOR.  Both evaluate the same CSE'd operation sequence with the same libm, so they
#: agree to rounding (in practice bit for bit).  No absolute floor is needed: with "<=" two
#: exact zeros compare equal (the state at rest, among the corner rows, gives outputs of
#: exactly +-0), and a floor would only matter when one side is exactly zero and the other
#: tiny but non-zero, which is a real discrepancy for identical operations (there is no
#: -ffast-math / flush-to-zero anywhere).  Kept as a named 0 so that raising it must be
#: justified.
REL_TOL = 1e-12
ABS_FLOOR = 0.0

PHYS = PhysicalParams()
GAINS = Gains.preset("simulation")
ENVELOPE = Envelope.from_params(PHYS)
PARAMS = param_vector(PHYS, GAINS)
N_SANITIZED = 300       # states per function in the sanitizer run (requirement 3)
N_EXTENSION = 3000      # states per function through the installed extension (requirement 5)


# --------------------------------------------------------------------------------------
# helpers


def run(cmd, *, timeout=120, **kw) -> subprocess.CompletedProcess:
    """Run ``cmd`` (a list), capturing text output."""
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True,
                          timeout=timeout, **kw)


def tool(name: str) -> str:
    path = shutil.which(name)
    assert path is not None, f"{name} is required for these tests and was not found on PATH"
    return path


def gcc(*args) -> subprocess.CompletedProcess:
    """Run gcc and fail the test with its stderr if it does not succeed."""
    proc = run([tool("gcc"), *args])
    assert proc.returncode == 0, (f"gcc {' '.join(map(str, args))} failed "
                                  f"(exit {proc.returncode}):\n{proc.stderr}")
    return proc


def undefined_symbols(obj: Path) -> set:
    """The undefined symbols of an object file (``nm -u``), without version suffixes."""
    proc = run([tool("nm"), "-u", obj])
    assert proc.returncode == 0, proc.stderr
    return {line.split()[-1].split("@")[0] for line in proc.stdout.splitlines() if line.strip()}


def scalar_ports(spec):
    """The inputs of ``spec`` other than the parameter vector, in registry order."""
    return [p for p in spec.inputs if p.bound != "params"]


def with_params(spec, row) -> list:
    """All inputs of ``spec`` for one call: ``row`` with :data:`PARAMS` in its slot."""
    it = iter(row)
    return [list(PARAMS) if p.bound == "params" else float(next(it)) for p in spec.inputs]


def with_params_flat(spec, row) -> list:
    """:func:`with_params` flattened: the values the harness reads, in order."""
    flat = []
    for value in with_params(spec, row):
        flat.extend(value if isinstance(value, list) else [value])
    return flat


def casadi_outputs(f, spec, rows) -> np.ndarray:
    """CasADi's own evaluation of ``f`` (a casadi.Function) at every row: (n, n_out)."""
    return np.array([[float(v) for v in f.call(with_params(spec, row))] for row in rows])


def _inside(bound, n, rng, margin=1e-3):
    span = bound.high - bound.low
    return rng.uniform(bound.low + margin * span, bound.high - margin * span, n)


def _controller_inputs(n, rng):
    x, xdot, P1, P2 = ENVELOPE.sample(n, rng).T
    return dict(x=x, xdot=xdot, P1=P1, P2=P2, F_hat=rng.uniform(-50.0, 50.0, n),
                x_star=_inside(ENVELOPE.x, n, rng))


def _plant_inputs(n, rng):
    x, xdot, P1, P2 = ENVELOPE.sample(n, rng).T
    return dict(x=x, p=0.3 * xdot, P1=P1, P2=P2, U1=rng.uniform(-1e-7, 1e-7, n),
                U2=rng.uniform(-1e-7, 1e-7, n), F=rng.uniform(-50.0, 50.0, n))


def _closed_loop_inputs(n, rng):
    base = _plant_inputs(n, rng)
    out = {k: base[k] for k in ("x", "p", "P1", "P2")}
    out.update(F_hat=rng.uniform(-0.5, 0.5, n), x_star=_inside(ENVELOPE.x, n, rng),
               F_0=rng.uniform(-1, 1, n), F_x=rng.uniform(-20, 20, n),
               F_t=rng.uniform(0, 10, n), F_v=rng.uniform(0, 5, n))
    return out


def _geometry_inputs(n, rng):
    return dict(x=ENVELOPE.sample(n, rng)[:, 0])


def _stepper_common(n, rng):
    U = rng.uniform(-1e-7, 1e-7, n)
    U[0] = 0.0  # no flow: the target is x_s0
    return dict(U=U, x_s0=rng.uniform(0.0, 0.05, n), S=rng.uniform(1e-4, 6e-4, n))


def _stepper_min_jerk_inputs(n, rng):
    T_f = rng.uniform(0.02, 0.2, n)
    return dict(_stepper_common(n, rng), t=T_f * rng.uniform(0.01, 0.99, n), T_f=T_f)


def _stepper_gain_inputs(n, rng):
    return dict(_stepper_common(n, rng), k_U=rng.uniform(1.0, 10.0, n),
                dt=rng.uniform(0.01, 0.1, n))


#: Per registered function: ``(n, rng) -> {input name: array}`` inside the envelope.
SAMPLERS = {
    "controller": _controller_inputs,
    "controller_matching": _controller_inputs,
    "closed_loop": _closed_loop_inputs,
    "controller_printed": _controller_inputs,
    "plant": _plant_inputs,
    "geometry": _geometry_inputs,
    "stepper_min_jerk": _stepper_min_jerk_inputs,
    "stepper_gain": _stepper_gain_inputs,
}


def sample_rows(spec, n, seed) -> np.ndarray:
    """``n`` rows of the scalar inputs of ``spec``, in port order: shape (n, n_scalar)."""
    cols = SAMPLERS[spec.name](n, np.random.default_rng(seed))
    names = [p.name for p in scalar_ports(spec)]
    assert sorted(cols) == sorted(names), f"sampler of {spec.name} does not match its ports"
    return np.column_stack([cols[name] for name in names])


def corner_rows(spec) -> list:
    """Inputs at the ends of the envelope, every other input zero (the state at rest).

    Positions one ulp inside their open interval (and the middle), pressures exactly at the
    ends of their closed interval (and zero).  Functions with ``positive`` inputs (whose
    useful range is function specific) have no corners; their samples include ``U = 0``.
    """
    choices = []
    for port in scalar_ports(spec):
        if port.bound == "x":
            b = ENVELOPE.x
            choices.append((math.nextafter(b.low, b.high), 0.0, math.nextafter(b.high, b.low)))
        elif port.bound == "pressure":
            choices.append((ENVELOPE.pressure.low, 0.0, ENVELOPE.pressure.high))
        elif port.bound == "finite":
            choices.append((0.0,))
        else:
            return []
    return [list(c) for c in itertools.product(*choices)]


def rows_for(spec, n, seed) -> np.ndarray:
    """:func:`sample_rows` followed by :func:`corner_rows`."""
    corners = corner_rows(spec)
    rows = sample_rows(spec, n, seed)
    return np.vstack([rows, corners]) if corners else rows


def assert_agree(actual, expected, rows, what: str):
    """Every output within the tolerance rule of :data:`REL_TOL`; report the first misses."""
    a = np.asarray(actual, dtype=float)
    b = np.asarray(expected, dtype=float)
    assert a.shape == b.shape, f"{what}: shape {a.shape} != CasADi's {b.shape}"
    assert np.isfinite(b).all(), f"{what}: CasADi itself is not finite inside the envelope"
    ok = np.abs(a - b) <= REL_TOL * np.maximum(np.abs(a), np.abs(b)) + ABS_FLOOR
    if not ok.all():
        bad = np.argwhere(~ok)
        lines = [f"  inputs {[float(v) for v in rows[i]]}: output {j} = {float(a[i, j])!r}, "
                 f"CasADi {float(b[i, j])!r}"
                 for i, j in bad[:5]]
        pytest.fail(f"{what}: {len(bad)} of {a.size} outputs differ from CasADi beyond "
                    f"{REL_TOL:g} relative:\n" + "\n".join(lines))


@pytest.fixture(scope="module")
def casadi_functions():
    """``{name: casadi.Function}`` built fresh from the installed model."""
    return {spec.name: build(spec) for spec in FUNCTIONS}


@pytest.fixture(scope="module")
def manifest():
    return json.loads((GENERATED / "manifest.json").read_text())


def test_samplers_cover_the_registry():
    assert sorted(SAMPLERS) == sorted(spec.name for spec in FUNCTIONS)


# --------------------------------------------------------------------------------------
# 1-2. strict compile; no allocation, no CasADi at run time


@pytest.fixture(scope="module")
def strict_objects(tmp_path_factory):
    """``{opt: path}``: generated/bellowpair_gen.c compiled with the strict flags."""
    out = tmp_path_factory.mktemp("strict")
    objs = {}
    for opt in ("-O2", "-O0"):
        obj = out / f"bellowpair_gen{opt}.o"
        proc = run([tool("gcc"), *STRICT_FLAGS, opt, "-c", GEN_C, "-o", obj])
        objs[opt] = (proc, obj)
    return objs


@pytest.mark.parametrize("opt", ["-O2", "-O0"])
def test_strict_compile(strict_objects, opt):
    proc, obj = strict_objects[opt]
    assert proc.returncode == 0, (f"gcc {' '.join(STRICT_FLAGS)} {opt} -c bellowpair_gen.c "
                                  f"failed:\n{proc.stderr}")
    assert proc.stderr == "", proc.stderr
    assert obj.stat().st_size > 0


@pytest.mark.parametrize("opt", ["-O2", "-O0"])
def test_object_needs_only_libm(strict_objects, opt):
    proc, obj = strict_objects[opt]
    assert proc.returncode == 0, proc.stderr
    undefined = undefined_symbols(obj)
    assert not undefined & ALLOCATORS, f"the generated code allocates: {undefined & ALLOCATORS}"
    assert not {s for s in undefined if "casadi" in s.lower()}, (
        f"the generated code links against CasADi: {sorted(undefined)}")
    assert undefined <= LIBM, f"undefined symbols outside libm: {sorted(undefined - LIBM)}"
    # The generated functions really are in the object (so the check above is not vacuous).
    defined = run([tool("nm"), "--defined-only", obj]).stdout.split()
    for spec in FUNCTIONS:
        assert spec.c_symbol in defined and f"{spec.c_symbol}_work" in defined


def test_sources_include_only_math_h():
    includes = re.findall(r"^\s*#\s*include\s*(\S+)", GEN_C.read_text(), re.M)
    assert includes == ["<math.h>"], f"bellowpair_gen.c includes {includes}"
    assert not re.findall(r"^\s*#\s*include", (GENERATED / "bellowpair_gen.h").read_text(),
                          re.M)


def test_generated_by_pinned_casadi():
    import casadi

    assert gen.CASADI_VERSION == "3.8.2"
    head = GEN_C.read_text().splitlines()[0]
    assert f"generated by CasADi {gen.CASADI_VERSION}." in head, head
    header = (GENERATED / "bellowpair_gen.h").read_text().splitlines()[0]
    assert f"generated by CasADi {gen.CASADI_VERSION}." in header, header
    # The same pin in pyproject.toml, and it is the CasADi the tests run against.
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert f"casadi=={gen.CASADI_VERSION}" in deps
    assert casadi.__version__ == gen.CASADI_VERSION


# --------------------------------------------------------------------------------------
# 3. sanitizers


@pytest.fixture(scope="module")
def harness(tmp_path_factory) -> Path:
    """tests/codegen/c/bp_harness.c + generated/bellowpair_gen.c under ASan and UBSan."""
    exe = tmp_path_factory.mktemp("sanitized") / "bp_harness"
    gcc(*STRICT_FLAGS, *SANITIZE_FLAGS, f"-I{GENERATED}", HARNESS_C, GEN_C, "-lm", "-o", exe)
    return exe


def run_harness(exe: Path, stdin: str) -> subprocess.CompletedProcess:
    return run([exe], input=stdin, env={**os.environ, **SANITIZER_ENV}, timeout=60)


def test_harness_sees_the_registry(harness):
    """The C API of every function agrees with the registry (names, ports, sizes, work)."""
    proc = run_harness(harness, "describe\nversion\n")
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == f"n_functions {len(FUNCTIONS)} {len(FUNCTIONS)}"
    assert lines[-1] == (f"casadi {gen.CASADI_VERSION} registry {gen.CASADI_VERSION} "
                         f"int_size 8 real_size 8 n_params {len(PARAM_LAYOUT)}")
    blocks = "\n".join(lines[1:-1]).split("function ")[1:]
    assert len(blocks) == len(FUNCTIONS)
    for index, (spec, block) in enumerate(zip(FUNCTIONS, blocks)):
        rows = block.strip().splitlines()
        n_in, n_out = len(spec.inputs), len(spec.outputs)
        params_index = next((i for i, p in enumerate(spec.inputs) if p.bound == "params"), -1)
        assert rows[0] == f"{index} {spec.name} {n_in} {n_out} {n_in} {n_out} {params_index}"
        work, macros = rows[1].split(" macros ")
        assert work == f"work {macros}", f"{spec.name}: _work() and the SZ_ macros disagree"
        expected = [f"in {p.name} {len(PARAM_LAYOUT) if p.bound == 'params' else 1} 1 "
                    f"{len(PARAM_LAYOUT) if p.bound == 'params' else 1}" for p in spec.inputs]
        expected += [f"out {p.name} 1 1 1" for p in spec.outputs]
        assert rows[2:] == expected


def test_sanitizer_catches_an_overrun(harness):
    """The harness build really is instrumented: an undersized buffer is reported."""
    proc = run_harness(harness, "canary\n")
    assert proc.returncode != 0
    assert "AddressSanitizer: global-buffer-overflow" in proc.stderr, proc.stderr
    assert "canary not caught" not in proc.stdout


@pytest.mark.parametrize("spec", FUNCTIONS, ids=lambda s: s.name)
def test_sanitized_outputs_equal_casadi(harness, casadi_functions, spec):
    rows = rows_for(spec, N_SANITIZED, seed=3)
    index = FUNCTIONS.index(spec)
    # Every other call names the function by its index, to exercise both lookups; repr()
    # round-trips doubles exactly through strtod.
    stdin = "".join(
        f"{spec.name if k % 2 == 0 else index} "
        + " ".join(repr(v) for v in with_params_flat(spec, row)) + "\n"
        for k, row in enumerate(rows))
    proc = run_harness(harness, stdin)
    assert proc.returncode == 0, f"sanitized run failed (exit {proc.returncode}):\n{proc.stderr}"
    assert proc.stderr == "", proc.stderr
    out = [[float(v) for v in line.split()] for line in proc.stdout.splitlines()]
    assert len(out) == len(rows)
    assert_agree(out, casadi_outputs(casadi_functions[spec.name], spec, rows), rows,
                 f"sanitized C of {spec.name}")


# --------------------------------------------------------------------------------------
# 4. determinism, sync with the committed files, manifest


def test_generation_is_deterministic(tmp_path):
    gen.generate(tmp_path / "a")
    gen.generate(tmp_path / "b")
    for d in ("a", "b"):
        assert sorted(p.name for p in (tmp_path / d).iterdir()) == sorted(gen.REQUIRED_FILES)
    for name in gen.REQUIRED_FILES:
        a = (tmp_path / "a" / name).read_bytes()
        assert a == (tmp_path / "b" / name).read_bytes(), f"{name} differs between two runs"
        assert str(tmp_path).encode() not in a, f"{name} contains the output path"


def test_installed_model_is_the_repository_source():
    """The installed model/codegen (what the tests import) is this repository's source."""
    stale = [name for name, path in source_files()
             if not (REPO / name).is_file() or (REPO / name).read_bytes() != path.read_bytes()]
    assert not stale, (f"the installed package differs from the repository in {stale}: "
                       f"reinstall it (make install) before testing")


def test_committed_generated_is_fresh(tmp_path):
    gen.generate(tmp_path)
    differ = [name for name in gen.REQUIRED_FILES
              if not (GENERATED / name).is_file()
              or (GENERATED / name).read_bytes() != (tmp_path / name).read_bytes()]
    if differ:
        committed = (GENERATED / differ[0])
        diff = difflib.unified_diff(
            committed.read_text().splitlines() if committed.is_file() else [],
            (tmp_path / differ[0]).read_text().splitlines(),
            f"generated/{differ[0]}", "fresh", lineterm="", n=1)
        pytest.fail(f"generated/ is out of date with model/ and codegen/ ({', '.join(differ)} "
                    f"differ from a fresh generation): run make generate\n"
                    + "\n".join(itertools.islice(diff, 30)))


@pytest.mark.parametrize("spec", FUNCTIONS, ids=lambda s: s.name)
def test_manifest_function(manifest, spec):
    entries = {f["name"]: f for f in manifest["functions"]}
    f = entries[spec.name]
    assert f["c_symbol"] == spec.c_symbol == C_PREFIX + spec.name
    assert f["doc"] == spec.doc
    assert [(p["name"], p["unit"], p["bound"], p["size"]) for p in f["inputs"]] == [
        (p.name, p.unit, p.bound, len(PARAM_LAYOUT) if p.bound == "params" else 1)
        for p in spec.inputs]
    assert [(p["name"], p["unit"], p["size"]) for p in f["outputs"]] == [
        (p.name, p.unit, 1) for p in spec.outputs]
    assert isinstance(f["n_instructions"], int) and f["n_instructions"] > 0


def test_manifest_lists_the_registry_in_order(manifest):
    assert [f["name"] for f in manifest["functions"]] == [s.name for s in FUNCTIONS]


def test_manifest_param_layout(manifest):
    assert manifest["param_layout"] == [
        {"index": i, "name": name, "unit": unit, "owner": owner, "default_simulation": PARAMS[i]}
        for i, (name, unit, owner) in enumerate(PARAM_LAYOUT)]
    assert len(PARAMS) == 16


def test_manifest_versions_and_options(manifest):
    assert manifest["casadi_version"] == gen.CASADI_VERSION
    assert manifest["codegen_options"] == gen.CODEGEN_OPTIONS
    assert manifest["function_options"] == FUNCTION_OPTIONS
    assert manifest["c_prefix"] == C_PREFIX
    assert manifest["model_hash_inputs"] == [name for name, _ in source_files()]


def test_manifest_model_hash(manifest):
    assert manifest["model_hash"] == model_source_hash(), (
        "generated/ was generated from another model source: run make generate")
    registry_h = (GENERATED / "bellowpair_registry.h").read_text()
    assert f'#define BP_MODEL_HASH "{manifest["model_hash"]}"' in registry_h


def test_manifest_file_hashes(manifest):
    expected = sorted(n for n in gen.REQUIRED_FILES if n != "manifest.json")
    assert sorted(manifest["files"]) == expected
    for name in expected:
        digest = hashlib.sha256((GENERATED / name).read_bytes()).hexdigest()
        assert manifest["files"][name] == digest, f"manifest hash of {name} is stale"


def test_extension_was_built_from_the_committed_c(manifest):
    assert compiled.MODEL_HASH == manifest["model_hash"], (
        "the installed extension was built from another generated/: reinstall (make install)")
    assert compiled.CASADI_VERSION == gen.CASADI_VERSION


# --------------------------------------------------------------------------------------
# 5. the installed extension against CasADi


def _compiled_cases():
    """``(id, registry name, factory of the evaluator, row -> evaluator arguments)``."""
    same = list
    return [
        ("controller", "controller", lambda: compiled.Controller().eval, same),
        ("controller_matching", "controller_matching",
         lambda: compiled.Controller(law="matching").eval, same),
        ("controller_printed", "controller_printed",
         lambda: compiled.Controller(law="printed").eval, same),
        ("plant", "plant", lambda: compiled.Plant().eval, same),
        ("geometry", "geometry", lambda: compiled.Geometry().eval, same),
        ("stepper.min_jerk", "stepper_min_jerk",
         lambda: (lambda *a: (compiled.Stepper().min_jerk(*a),)), same),
        # min_jerk_2dt(U, x_s0, dt, S) is stepper_min_jerk at t = dt, T_f = 2 dt.
        ("stepper.min_jerk_2dt", "stepper_min_jerk",
         lambda: (lambda U, x_s0, t, T_f, S: (compiled.Stepper().min_jerk_2dt(U, x_s0, t, S),)),
         lambda r: [r[0], r[1], r[3] / 2, r[3], r[4]]),
        ("stepper.gain", "stepper_gain", lambda: (lambda *a: (compiled.Stepper().gain(*a),)),
         same),
    ]


@pytest.mark.parametrize("case", _compiled_cases(), ids=lambda c: c[0])
def test_extension_equals_casadi(casadi_functions, case):
    case_id, name, factory, adapt = case
    spec = by_name(name)
    evaluate = factory()
    rows = np.array([adapt(list(r)) for r in rows_for(spec, N_EXTENSION, seed=5)])
    actual = [evaluate(*(float(v) for v in row)) for row in rows]
    assert_agree(actual, casadi_outputs(casadi_functions[name], spec, rows), rows,
                 f"extension, {case_id}")


@pytest.mark.parametrize("law, name", [("shipped", "controller"),
                                       ("matching", "controller_matching"),
                                       ("printed", "controller_printed")])
def test_controller_binds_law_and_params(law, name):
    ctl = compiled.Controller(law=law)
    assert ctl.spec.name == name
    assert ctl.params == PARAMS
    assert ctl._f.input_names == tuple(p.name for p in by_name(name).inputs)
    assert ctl.output_names == ("U1", "U2", "F_hat_dot", "F_tilde")


def test_laws_differ():
    """The laws are different functions (none is silently another)."""
    row = (1e-3, 0.05, 1e4, 2e4, 1.0, 0.0)
    outs = {law: compiled.Controller(law=law).eval(*row)[:2]
            for law in ("shipped", "matching", "printed")}
    assert len(set(outs.values())) == 3, outs


# --------------------------------------------------------------------------------------
# 6. importable without CasADi

_WITHOUT_CASADI = textwrap.dedent("""
    import json, sys

    class Refuse:
        def find_spec(self, name, path=None, target=None):
            if name.partition(".")[0] in ("casadi", "sympy"):
                raise ImportError(f"{name} is not available in this test")
            return None

    sys.meta_path.insert(0, Refuse())
    blocked = []
    for name in ("casadi", "sympy"):
        try:
            __import__(name)
        except ImportError:
            blocked.append(name)

    import bellowpair.compiled
    out = bellowpair.compiled.Controller().eval(1e-3, 0.05, 1e4, 2e4, 1.0, 0.0)
    print(json.dumps({"out": out, "blocked": blocked,
                      "loaded": sorted(m for m in sys.modules
                                       if m.partition(".")[0] in ("casadi", "sympy"))}))
""")


def test_importable_without_casadi(tmp_path):
    # -I and a neutral cwd: only the installed package is importable, not the source tree.
    proc = run([sys.executable, "-I", "-c", _WITHOUT_CASADI], cwd=tmp_path, timeout=60)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout.splitlines()[-1])
    assert result["blocked"] == ["casadi", "sympy"], "the import blocker did not work"
    assert result["loaded"] == []
    assert "casadi" not in result["loaded"]
    assert tuple(result["out"]) == compiled.Controller().eval(1e-3, 0.05, 1e4, 2e4, 1.0, 0.0)
    assert all(math.isfinite(v) for v in result["out"])


# --------------------------------------------------------------------------------------
# 7. errors

X_LO, X_HI = -PHYS.x0, PHYS.x_M - PHYS.x0
P_LO, P_HI = ENVELOPE.pressure.low, ENVELOPE.pressure.high
CONTROLLER_OK = dict(x=1e-3, xdot=0.05, P1=1e4, P2=2e4, F_hat=1.0, x_star=0.0)


def _outside(name, value, lo, hi, unit, brackets="()"):
    return re.escape(f"{name} = {value!r} {unit} is outside the validity envelope: allowed "
                     f"{brackets[0]}{lo!r}, {hi!r}{brackets[1]} {unit}")


def _not_finite(name, value, unit):
    return re.escape(f"{name} = {value!r} {unit} is not finite: allowed "
                     f"(-inf, inf) {unit}")


@pytest.mark.parametrize("name, value, pattern", [
    pytest.param("x", X_LO, _outside("x", X_LO, X_LO, X_HI, "m"), id="x=-x0"),
    pytest.param("x", X_HI, _outside("x", X_HI, X_LO, X_HI, "m"), id="x=x_M-x0"),
    pytest.param("x", 0.02, _outside("x", 0.02, X_LO, X_HI, "m"), id="x-far"),
    pytest.param("P1", -PHYS.P_atm - 1.0,
                 _outside("P1", -PHYS.P_atm - 1.0, P_LO, P_HI, "Pa", "[]"), id="P1<-P_atm"),
    pytest.param("P2", P_HI * (1 + 1e-12),
                 _outside("P2", P_HI * (1 + 1e-12), P_LO, P_HI, "Pa", "[]"), id="P2>P_max"),
    pytest.param("P1", math.nan,
                 re.escape("P1 = nan Pa is not finite: allowed [-100000.0, 2000000.0] Pa"),
                 id="P1-nan"),
    pytest.param("xdot", math.nan, _not_finite("xdot", math.nan, "m/s"), id="xdot-nan"),
    pytest.param("F_hat", math.inf, _not_finite("F_hat", math.inf, "N"), id="F_hat-inf"),
    pytest.param("F_hat", -math.inf, _not_finite("F_hat", -math.inf, "N"), id="F_hat--inf"),
    pytest.param("x_star", X_HI + 1e-3, _outside("x_star", X_HI + 1e-3, X_LO, X_HI, "m"),
                 id="x_star-above"),
    pytest.param("x_star", X_LO, _outside("x_star", X_LO, X_LO, X_HI, "m"), id="x_star=-x0"),
])
@pytest.mark.parametrize("law", ["shipped", "matching", "printed"])
def test_controller_refuses(law, name, value, pattern):
    inputs = dict(CONTROLLER_OK, **{name: value})
    with pytest.raises(EnvelopeError, match=pattern) as info:
        compiled.Controller(law=law).eval(*inputs.values())
    assert isinstance(info.value, ValueError)
    assert info.value.name == name
    assert info.value.value == value or (math.isnan(value) and math.isnan(info.value.value))


def test_envelope_ends_are_as_declared():
    """Closed pressure ends are accepted; the open position ends are not (see above)."""
    ctl = compiled.Controller()
    for P in (P_LO, P_HI):
        assert all(math.isfinite(v) for v in ctl.eval(1e-3, 0.0, P, P, 0.0, 0.0))
    for x in (math.nextafter(X_LO, 0.0), math.nextafter(X_HI, 0.0)):
        assert all(math.isfinite(v) for v in compiled.Geometry().eval(x))


@pytest.mark.parametrize("call, pattern", [
    (lambda: compiled.Plant().eval(0.0, 0.0, P_LO - 1.0, 0.0, 0.0, 0.0, 0.0),
     _outside("P1", P_LO - 1.0, P_LO, P_HI, "Pa", "[]")),
    (lambda: compiled.Plant().eval(0.0, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0),
     _not_finite("p", math.inf, "kg*m/s")),
    (lambda: compiled.Geometry().eval(X_LO - 1e-3), _outside("x", X_LO - 1e-3, X_LO, X_HI, "m")),
    (lambda: compiled.Stepper().min_jerk(1e-7, 0.0, 0.1, 0.1, 3e-4),
     _outside("t", 0.1, 0.0, 0.1, "s")),
    (lambda: compiled.Stepper().min_jerk(1e-7, 0.0, 0.0, 0.1, 3e-4),
     _outside("t", 0.0, 0.0, math.inf, "s")),
    (lambda: compiled.Stepper().min_jerk(1e-7, 0.0, 0.05, math.nan, 3e-4),
     re.escape("T_f = nan s is not finite: allowed (0.0, inf) s")),
    (lambda: compiled.Stepper().gain(1e-7, 0.0, 6.0, 0.05, 0.0),
     _outside("S", 0.0, 0.0, math.inf, "m^2")),
    (lambda: compiled.Stepper().gain(math.nan, 0.0, 6.0, 0.05, 3e-4),
     _not_finite("U", math.nan, "m^3/s")),
], ids=["plant-P1", "plant-p-inf", "geometry-x", "min_jerk-t=T_f", "min_jerk-t=0",
        "min_jerk-T_f-nan", "gain-S=0", "gain-U-nan"])
def test_other_functions_refuse(call, pattern):
    with pytest.raises(EnvelopeError, match=pattern):
        call()


@pytest.mark.parametrize("make, n_inputs", [
    (compiled.Controller, 6),
    (lambda: compiled.Controller(law="printed"), 6),
    (compiled.Plant, 7),
    (compiled.Geometry, 1),
    (lambda: compiled.CompiledFunction("stepper_min_jerk"), 5),
    (lambda: compiled.CompiledFunction("stepper_gain"), 5),
], ids=["controller", "controller_printed", "plant", "geometry", "stepper_min_jerk",
        "stepper_gain"])
@pytest.mark.parametrize("delta", [-1, +1])
def test_wrong_argument_count(make, n_inputs, delta):
    f = make()
    with pytest.raises(TypeError, match=rf"{f.spec.name} takes {n_inputs} inputs .*, "
                                        rf"got {n_inputs + delta}$"):
        f.eval(*([0.0] * (n_inputs + delta)))
    with pytest.raises(TypeError):
        f(*([0.0] * (n_inputs + delta)))


def test_non_number_argument():
    with pytest.raises(TypeError):
        compiled.Controller().eval(1e-3, "fast", 1e4, 2e4, 1.0, 0.0)


def test_failed_reinit_leaves_a_refusing_object():
    """A failed __init__ on a live Function must not leave entry and work arrays disagreeing."""
    from bellowpair import _bellowpair

    f = compiled.Geometry()._f
    with pytest.raises(ValueError, match="plant needs 7 bounds, got 1"):
        f.__init__("plant", compiled.Plant().params, [("x", "m", -1.0, 1.0, False, False)],
                   EnvelopeError, compiled.EvaluationError)
    with pytest.raises(RuntimeError, match="not initialised"):
        f.eval(*([0.0] * 7))
    with pytest.raises(ValueError, match="'nope' is not in this extension"):
        _bellowpair.Function("nope", None, [], EnvelopeError, compiled.EvaluationError)
