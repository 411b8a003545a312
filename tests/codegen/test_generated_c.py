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
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest

from bellowpair import compiled
from bellowpair.codegen import generate as gen
from bellowpair.codegen.fingerprint import source_files
from bellowpair.codegen.functions import build
from bellowpair.codegen.registry import C_PREFIX, FUNCTIONS, by_name
from bellowpair.model import (PARAM_LAYOUT, Envelope, EnvelopeError, Gains, PhysicalParams,
                              param_vector)

from c_helpers import ALLOCATORS, LIBM, STRICT_FLAGS, run, tool, undefined_symbols

REPO = Path(__file__).resolve().parents[2]
GENERATED = REPO / "generated"
GEN_C = GENERATED / "bellowpair_gen.c"
HARNESS_C = Path(__file__).resolve().parent / "c" / "bp_harness.c"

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


def gcc(*args) -> subprocess.CompletedProcess:
    """Run gcc and fail the test with its stderr if it does not succeed."""
    proc = run([tool("gcc"), *args])
    assert proc.returncode == 0, (f"gcc {' '.join(map(str, args))} failed "
                                  f"(exit {proc.returncode}):\n{proc.stderr}")
    return proc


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


def _cocontraction_inputs(n, rng):
    # Common-mode levels across the envelope's pressures and a wide range of rates.
    return dict(_controller_inputs(n, rng), P_c=_inside(ENVELOPE.pressure, n, rng),
                k_c=rng.uniform(0.1, 20.0, n))


def _floor_inputs(n, rng):
    span = ENVELOPE.pressure.high - ENVELOPE.pressure.low
    # Widths from far below to far above the pressures' spread (the shifted log-sum-exp
    # must not overflow or lose the minimum at either end).
    return dict(_controller_inputs(n, rng), P_floor=_inside(ENVELOPE.pressure, n, rng),
                k_c=rng.uniform(0.1, 20.0, n), w=span * 10.0 ** rng.uniform(-9, 0, n))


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


def _cycle_inputs(n, rng, law_inputs=None):
    """A loop's state mid-run: the last sample a few ms back, pressures near their zero
    offsets, whole step targets with their remainders, either form of Remark 2, the
    pressure filter on or off, the board's move per cycle sometimes binding."""
    ctl = _controller_inputs(n, rng)
    x, t = ctl["x"], 10.0 + rng.uniform(0.0, 1.0, n)
    b = ENVELOPE.pressure
    zero = [1e5 + rng.uniform(-100.0, 100.0, n) for _ in range(2)]
    out = dict(x=x, t_src=t, new_sample=rng.integers(0, 2, n).astype(float),
               d_started=(rng.uniform(size=n) < 0.9).astype(float),
               d_t_prev=t - rng.uniform(0.002, 0.05, n),
               d_x_prev=x + rng.uniform(-1e-4, 1e-4, n), d_v_prev=rng.uniform(-0.01, 0.01, n),
               tau_v=rng.uniform(0.05, 1.0, n),
               P1_zero=zero[0], P2_zero=zero[1],
               P1_abs=zero[0] + 0.5 * ctl["P1"], P2_abs=zero[1] + 0.5 * ctl["P2"],
               P1_y_prev=0.5 * ctl["P1"], P2_y_prev=0.5 * ctl["P2"],
               P1_u_prev=0.5 * ctl["P1"] + rng.uniform(-1e3, 1e3, n),
               P2_u_prev=0.5 * ctl["P2"] + rng.uniform(-1e3, 1e3, n),
               pf_started=(rng.uniform(size=n) < 0.9).astype(float),
               pf_on=rng.integers(0, 2, n).astype(float), tau_p=rng.uniform(0.05, 1.0, n),
               dt=rng.uniform(0.002, 0.05, n), F_hat_prev=ctl["F_hat"],
               F_hat_dot_prev=rng.uniform(-10.0, 10.0, n), x_star=ctl["x_star"],
               steps1_prev=rng.integers(10, 40000, n).astype(float),
               steps2_prev=rng.integers(10, 40000, n).astype(float),
               rem1_prev=rng.uniform(-0.5, 0.5, n), rem2_prev=rng.uniform(-0.5, 0.5, n),
               gain_form=rng.integers(0, 2, n).astype(float), k_U=rng.uniform(1.0, 10.0, n),
               T=rng.uniform(0.002, 0.05, n), S=rng.uniform(1e-4, 6e-4, n),
               steps_per_m=np.full(n, 4e5), min_steps=np.full(n, 10.0),
               max_steps=np.full(n, 40000.0), max_move=rng.uniform(5.0, 100.0, n).round(),
               x_lo=np.full(n, ENVELOPE.x.low), x_hi=np.full(n, ENVELOPE.x.high),
               P_lo=np.full(n, b.low), P_hi=np.full(n, b.high))
    out.update({k: v for k, v in (law_inputs or {}).items()})
    return out


def _cycle_law_inputs(sampler):
    def sample(n, rng):
        law = {k: v for k, v in sampler(n, rng).items()
               if k in ("P_c", "P_floor", "k_c", "w")}
        return _cycle_inputs(n, rng, law)
    return sample


#: Per registered function: ``(n, rng) -> {input name: array}`` inside the envelope.
SAMPLERS = {
    "cycle": _cycle_inputs,
    "cycle_matching": _cycle_inputs,
    "cycle_printed": _cycle_inputs,
    "cycle_cocontraction": _cycle_law_inputs(_cocontraction_inputs),
    "cycle_floor": _cycle_law_inputs(_floor_inputs),
    "controller": _controller_inputs,
    "controller_matching": _controller_inputs,
    "closed_loop": _closed_loop_inputs,
    "controller_printed": _controller_inputs,
    "plant": _plant_inputs,
    "geometry": _geometry_inputs,
    "stepper_min_jerk": _stepper_min_jerk_inputs,
    "stepper_gain": _stepper_gain_inputs,
    "controller_cocontraction": _cocontraction_inputs,
    "controller_floor": _floor_inputs,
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
    if spec.name.startswith("cycle"):
        return []  # a loop's state, not a point of the envelope: its samples only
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


def test_generation_is_deterministic(tmp_path, fresh_generation, shipped_tuning):
    gen.generate(tmp_path / "b", tuning=shipped_tuning)  # the session's generation is the first run
    for d in (fresh_generation, tmp_path / "b"):
        assert sorted(p.name for p in d.iterdir()) == sorted(gen.REQUIRED_FILES)
    for name in gen.REQUIRED_FILES:
        a = (fresh_generation / name).read_bytes()
        b = (tmp_path / "b" / name).read_bytes()
        assert a == b, f"{name} differs between two runs"
        assert str(fresh_generation).encode() not in a, f"{name} contains the output path"
        assert str(tmp_path).encode() not in b, f"{name} contains the output path"


def test_installed_model_is_the_repository_source():
    """The installed model/codegen (what the tests import) is this repository's source."""
    stale = [name for name, path in source_files()
             if not (REPO / name).is_file() or (REPO / name).read_bytes() != path.read_bytes()]
    assert not stale, (f"the installed package differs from the repository in {stale}: "
                       f"reinstall it (make install) before testing")


def test_committed_generated_is_fresh(fresh_generation):
    fresh = fresh_generation
    differ = [name for name in gen.REQUIRED_FILES
              if not (GENERATED / name).is_file()
              or (GENERATED / name).read_bytes() != (fresh / name).read_bytes()]
    if differ:
        committed = (GENERATED / differ[0])
        diff = difflib.unified_diff(
            committed.read_text().splitlines() if committed.is_file() else [],
            (fresh / differ[0]).read_text().splitlines(),
            f"generated/{differ[0]}", "fresh", lineterm="", n=1)
        pytest.fail(f"generated/ is out of date with model/ and codegen/ ({', '.join(differ)} "
                    f"differ from a fresh generation): run make generate\n"
                    + "\n".join(itertools.islice(diff, 30)))


@pytest.fixture(scope="module")
def c_api(harness):
    """``{name: {"in": [(port, size)], "out": [...]}}`` as the generated C's API reports it
    (``bp_*_name_in``, sparsity), read through the harness -- not from the registry."""
    proc = run_harness(harness, "describe\n")
    assert proc.returncode == 0, proc.stderr
    api = {}
    for block in proc.stdout.split("function ")[1:]:
        rows = block.strip().splitlines()
        name = rows[0].split()[1]
        ports = {"in": [], "out": []}
        for row in rows[2:]:
            kind, port, nrow, ncol, _nnz = row.split()
            ports[kind].append((port, int(nrow) * int(ncol)))
        api[name] = ports
    return api


@pytest.mark.parametrize("spec", FUNCTIONS, ids=lambda s: s.name)
def test_manifest_function(manifest, spec, c_api, casadi_functions):
    """Each manifest entry describes the C that was generated: its ports and sizes are the C
    API's, its instruction count that of a fresh CasADi build from the model."""
    entries = {f["name"]: f for f in manifest["functions"]}
    f = entries[spec.name]
    assert f["c_symbol"] == C_PREFIX + spec.name
    assert re.search(rf"\bint {f['c_symbol']}\(const casadi_real\*\* arg", GEN_C.read_text())
    assert [(p["name"], p["size"]) for p in f["inputs"]] == c_api[spec.name]["in"]
    assert [(p["name"], p["size"]) for p in f["outputs"]] == c_api[spec.name]["out"]
    assert f["n_instructions"] == casadi_functions[spec.name].n_instructions()
    assert [(p["unit"], p["bound"]) for p in f["inputs"]] == [(p.unit, p.bound)
                                                              for p in spec.inputs]


def test_manifest_lists_the_generated_functions_in_order(manifest):
    """The order of the C's function table (the registry header the extension compiles)."""
    table = re.findall(r"^  X\((\w+), ", (GENERATED / "bellowpair_registry.h").read_text(), re.M)
    assert [f["name"] for f in manifest["functions"]] == table
    assert table == [s.name for s in FUNCTIONS]


#: Section IV-A's values and the units of the runtime parameter vector, transcribed from the
#: paper (not from model/params.py).
SECTION_IV_A = [("Gamma0", "Pa", 2e9), ("rho", "kg/m^3", 1e3), ("R", "N*s/m", 5.0),
                ("m", "kg", 0.25), ("L0", "m", 30e-3), ("V0", "m^3", 1e-7), ("n_L", "1", 3.0),
                ("D_s", "m", 12e-3), ("d_c", "m", 9e-3), ("k0", "1", 1.05),
                ("x0", "m", 30e-3 / 8), ("x_M", "m", 30e-3 / 4), ("k_p", "N/m", 1.0),
                ("k_m", "1", 2.0), ("k_i", "1/s", 10.0), ("alpha", "1/s", 10.0)]


def test_manifest_param_layout(manifest):
    layout = manifest["param_layout"]
    assert [(p["name"], p["unit"], p["default_simulation"]) for p in layout] == SECTION_IV_A
    assert [p["index"] for p in layout] == list(range(len(SECTION_IV_A)))
    assert f"#define BP_N_PARAMS {len(SECTION_IV_A)}" in (
        GENERATED / "bellowpair_registry.h").read_text()


def test_manifest_versions_and_options(manifest):
    """What the manifest says about the generator is what the generated files show."""
    import casadi

    c_text, h_text = GEN_C.read_text(), (GENERATED / "bellowpair_gen.h").read_text()
    named = re.match(r"/\* This file was automatically generated by CasADi (\S+)\.", c_text)
    assert named and manifest["casadi_version"] == named.group(1) == casadi.__version__
    opts = manifest["codegen_options"]
    assert f"#define casadi_real {opts['casadi_real']}" in h_text
    assert f"#define casadi_int {opts['casadi_int']}" in h_text
    assert opts["with_header"] and opts["include_math"] and "#include <math.h>" in c_text
    assert opts["with_export"] and "CASADI_SYMBOL_EXPORT int bp_controller(" in c_text
    assert not opts["main"] and not re.search(r"^int main\(", c_text, re.M)
    assert not opts["mex"] and "mexFunction" not in c_text
    body = re.search(r"^CASADI_SYMBOL_EXPORT int bp_plant\(.*?\n(\s+)\S", c_text, re.M | re.S)
    assert body and len(body.group(1).strip("\n")) == opts["indent"]
    assert manifest["c_prefix"] == C_PREFIX and all(
        f["c_symbol"].startswith(manifest["c_prefix"]) for f in manifest["functions"])
    # The sources and the model files beside them (model/paper_bellows.toml drives eq. (3)).
    on_disk = sorted(f"{d}/{p.name}" for d in ("codegen", "model")
                     for pattern in ("*.py", "*.toml") for p in (REPO / d).glob(pattern))
    assert manifest["model_hash_inputs"] == on_disk


def test_manifest_model_hash(manifest):
    """The hash is recomputed here from the repository's model/ and codegen/ sources (name,
    length and bytes of each file, sorted), so a manifest that records another source, or a
    hash function that forgets a file, fails."""
    digest = hashlib.sha256()
    for name in manifest["model_hash_inputs"]:
        data = (REPO / name).read_bytes()
        digest.update(name.encode() + b"\0" + str(len(data)).encode() + b"\0" + data)
    assert manifest["model_hash"] == digest.hexdigest(), (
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


def _laws_by_hand(x, xdot, P1, P2, F_hat, x_star, phys=PHYS, gains=GAINS, h=1e-7):
    """The three laws and the observer, transcribed from the paper (not from model/), with
    the geometry (V_j, A_j, M) of the compiled ``geometry`` and dA_j/dx by central
    differences of it.

    - printed, eq. (16): U_j = A_j p/M - V_j/Gamma0 ((1 + k_m d_x varsigma)/(2 A_j) p/M
      + k_i varsigma/A_j);
    - matching, rows 3-4 of (17): the same with p/M_d = p/(k_m M) in the middle term;
    - shipped: matching + V_j/Gamma0 dF_hat/dt / (2 A_j) (the observer feed-forward);
    - observer, eq. (9): dF_hat/dt = alpha (-d_x H - R d_p H + Gamma0 A1/V1 d_P1 H
      + Gamma0 A2/V2 d_P2 H - F_hat - beta), beta = -alpha p.
    """
    geom = compiled.Geometry(phys)
    M, V1, V2, A1, A2 = geom.eval(x)
    dA1 = (geom.eval(x + h)[3] - geom.eval(x - h)[3]) / (2 * h)
    dA2 = (geom.eval(x + h)[4] - geom.eval(x - h)[4]) / (2 * h)
    G, k_p, k_m, k_i, alpha = phys.Gamma0, gains.k_p, gains.k_m, gains.k_i, gains.alpha
    p = M * xdot
    varsigma = P1 * A1 + P2 * A2 - F_hat + k_p * k_m * (x - x_star)
    ds_dx = P1 * dA1 + P2 * dA2 + k_p * k_m
    phi = [(-P + G * math.expm1(P / G)) for P in (P1, P2)]  # Phi_j / V_j
    dM_dx = phys.rho * (A1 + A2)
    dxH = -p ** 2 / (2 * M ** 2) * dM_dx + phi[0] * A1 + phi[1] * A2
    F_hat_dot = alpha * (-dxH - phys.R * p / M + G * A1 / V1 * math.expm1(P1 / G) * V1
                         + G * A2 / V2 * math.expm1(P2 / G) * V2 - F_hat + alpha * p)

    def law(c):
        return tuple(A * p / M - V / G * ((1 + k_m * ds_dx) / (2 * A) * p / M * c
                                           + k_i * varsigma / A)
                     for A, V in ((A1, V1), (A2, V2)))

    printed, matching = law(1.0), law(1 / k_m)
    shipped = tuple(U + V / G * F_hat_dot / (2 * A)
                    for U, A, V in zip(matching, (A1, A2), (V1, V2)))
    return {"printed": printed, "matching": matching, "shipped": shipped}, F_hat_dot


@pytest.mark.parametrize("row", [(1e-3, 0.05, 1e4, 2e4, 1.0, 0.0),
                                 (-2e-3, -0.02, -3e4, 5e3, -0.3, 1.5e-3),
                                 (3e-3, 0.01, 2e5, -5e4, 0.2, -1e-3)])
def test_each_law_is_the_law_it_names(row):
    """Each compiled law equals its equation transcribed by hand, and the terms that tell the
    laws apart are far larger than the tolerance: a law that is silently another one, or
    wrong in any of those terms, fails."""
    by_hand, F_hat_dot = _laws_by_hand(*row)
    for law, (U1, U2) in by_hand.items():
        got = compiled.Controller(law=law).eval(*row)
        assert got[0] == pytest.approx(U1, rel=1e-9), law
        assert got[1] == pytest.approx(U2, rel=1e-9), law
        assert got[2] == pytest.approx(F_hat_dot, rel=1e-9), law
    # The V_j/Gamma0 terms are small next to A_j p/M, but 100x the tolerance above.
    for a, b in (("printed", "matching"), ("matching", "shipped")):
        for j in range(2):
            gap = abs(by_hand[a][j] - by_hand[b][j])
            assert gap > 1e-7 * max(abs(by_hand[a][j]), abs(by_hand[b][j])), (a, b, j)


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


def test_a_list_where_a_bound_tuple_is_expected_is_a_type_error():
    """Each bound is a tuple (name, unit, lo, hi, lo_closed, hi_closed); a list there is the
    caller's mistake: a TypeError that says so (PyArg_ParseTuple would raise SystemError)."""
    from bellowpair import _bellowpair

    with pytest.raises(TypeError, match=r"geometry: bounds\[0\] must be a tuple \(name, unit, "
                                        r"lo, hi, lo_closed, hi_closed\), not list"):
        _bellowpair.Function("geometry", compiled.Geometry().params,
                             [["x", "m", -1.0, 1.0, False, False]], EnvelopeError,
                             compiled.EvaluationError)
    # The same bound as a tuple is accepted.
    f = _bellowpair.Function("geometry", compiled.Geometry().params,
                             [("x", "m", -1.0, 1.0, False, False)], EnvelopeError,
                             compiled.EvaluationError)
    assert f.eval(0.0) == compiled.Geometry().eval(0.0)
