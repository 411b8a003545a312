"""codegen for any model file: every example generates deterministically, into C that is
strict-clean, allocation-free and CasADi-free, with a registry and manifest of its own N.

The paper's pair (``generated/``) is covered in depth by ``test_generated_c.py``; here the
same properties are held for every shipped example model (N = 1, 2, 3), generated into
temporary folders (never ``generated/``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bellowpair.codegen.fingerprint import model_hash, model_source_hash
from bellowpair.codegen.generate import REQUIRED_FILES, generate
from bellowpair.codegen.registry import registry_for
from bellowpair.model.modelfile import PAPER_MODEL, load_model
from bellowpair.model.params import param_layout

from c_helpers import ALLOCATORS, LIBM, STRICT_FLAGS, run, tool, undefined_symbols

EXAMPLES = sorted((PAPER_MODEL.parent / "examples").glob("*.toml"))
GENERATED = Path(__file__).resolve().parents[2] / "generated"
TUNING = json.loads((GENERATED / "manifest.json").read_text())["tuning"]


@pytest.fixture(scope="module", params=EXAMPLES, ids=lambda p: p.stem)
def generated(request, tmp_path_factory):
    model = load_model(request.param)
    out = tmp_path_factory.mktemp(model.name)
    manifest = generate(out / "a", tuning=TUNING, model=model)
    generate(out / "b", tuning=TUNING, model=model)
    return model, out, manifest


def test_generation_is_deterministic(generated):
    model, out, _ = generated
    for name in REQUIRED_FILES:
        assert (out / "a" / name).read_bytes() == (out / "b" / name).read_bytes(), name


def test_the_registry_and_manifest_have_the_models_n(generated):
    model, out, manifest = generated
    n = model.n_actuators
    specs = registry_for(n)
    assert [f["name"] for f in manifest["functions"]] == [s.name for s in specs]
    ctl = next(f for f in manifest["functions"] if f["name"] == "controller")
    assert [p["name"] for p in ctl["inputs"]] == \
        ["x", "xdot", *(f"P{j}" for j in range(1, n + 1)), "F_hat", "x_star", "params"]
    assert [p["name"] for p in ctl["outputs"]] == \
        [*(f"U{j}" for j in range(1, n + 1)), "F_hat_dot", "F_tilde"]
    assert [p["name"] for p in manifest["param_layout"]] == [n_ for n_, _, _ in
                                                             param_layout(model)]
    assert manifest["model"] == {"name": model.name, "file": model.source.name,
                                 "file_sha256": model.sha256,
                                 "actuators": list(model.actuator_names)}
    assert manifest["model_hash"] == model_hash(model) != model_source_hash()
    header = (out / "a" / "bellowpair_registry.h").read_text()
    assert f"#define BP_N_ACT {n} " in header and f'#define BP_MODEL_NAME "{model.name}"' \
        in header


@pytest.mark.subprocess
@pytest.mark.parametrize("opt", ["-O2", "-O0"])
def test_strict_compile_and_only_libm(generated, opt):
    model, out, _ = generated
    obj = out / f"gen{opt}.o"
    proc = run([tool("gcc"), *STRICT_FLAGS, opt, "-c", out / "a" / "bellowpair_gen.c", "-o",
                obj])
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    undefined = undefined_symbols(obj)
    assert not undefined & ALLOCATORS and undefined <= LIBM, sorted(undefined - LIBM)


def test_the_model_hash_follows_the_model_file(tmp_path):
    path = tmp_path / "m.toml"
    text = EXAMPLES[0].read_text()
    path.write_text(text)
    before = model_hash(load_model(path))
    path.write_text(text.replace("R = 5.0", "R = 5.5"))
    assert model_hash(load_model(path)) != before
    assert model_hash(None) == model_source_hash()
