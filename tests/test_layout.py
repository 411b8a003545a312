"""The tree's own rules, checked on the source: the import rule, the layering between the
packages, and that every package folder is installed.

- **Imports**: ``from .x import y`` only when ``x`` is a sibling *module* (a ``.py`` file in
  the same folder); everything else is absolute (``bellowpair.…``); never ``..``.
- **Layers** (who may import whom): the model at the bottom; codegen, the extension, verify and
  the simulation above it; the host runtime above those; the emulator and the analysis above
  the host runtime; the command line at the top.  Nothing below the command line imports it,
  and the host runtime imports neither its emulator nor its analysis.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
FOLDERS = {"bellowpair": REPO / "src" / "bellowpair", "bellowpair.model": REPO / "model",
           "bellowpair.codegen": REPO / "codegen",
           "bellowpair.firmware_host": REPO / "firmware_host"}


def _modules():
    """``{module name: (path, is_package)}`` of every source module."""
    out = {}
    for package, folder in FOLDERS.items():
        for path in sorted(folder.rglob("*.py")):
            rel = path.relative_to(folder).with_suffix("").parts
            if package == "bellowpair" and rel[0] in ("model", "codegen", "firmware_host"):
                continue
            is_pkg = rel[-1] == "__init__"
            parts = rel[:-1] if is_pkg else rel
            out[".".join((package, *parts))] = (path, is_pkg)
    return out


MODULES = _modules()


def _imports(name: str, source: str, is_pkg: bool):
    """``[(line, level, module, node)]``: every module an import statement of module ``name``
    (source text ``source``) names, resolved to an absolute name.  ``from pkg import x``
    names ``pkg.x`` when that is a module of the tree (or the extension), else ``pkg``."""
    package = name if is_pkg else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target in MODULES and not MODULES[target][1]:
                yield node.lineno, node.level, target, node
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                yield (node.lineno, node.level,
                       sub if sub in MODULES or sub == EXTENSION else target, node)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, 0, alias.name, node


#: The compiled extension (a shared object, not a source module): the ``compiled`` layer.
EXTENSION = "bellowpair._bellowpair"


def _layer(module: str) -> str:
    # The extension, and the module that generates, builds and loads a model's own one.
    if module in (EXTENSION, "bellowpair.extensions"):
        return "compiled"
    parts = module.split(".")
    if parts[:2] == ["bellowpair", "firmware_host"]:
        if len(parts) > 2 and parts[2] in ("emulator", "analysis"):
            return f"firmware_host.{parts[2]}"
        return "firmware_host"
    return parts[1] if len(parts) > 1 else "bellowpair"


#: layer -> the layers it may import (besides itself and the root's utility modules).
ALLOWED = {
    # The root's utility modules: the one atomic write, the one percentile.
    "files": set(),
    "stats": set(),
    "model": set(),
    "codegen": {"model"},
    "compiled": {"model", "codegen"},
    "verify": {"model", "compiled"},
    "sim": {"model", "compiled", "verify"},
    "firmware_host": {"model", "compiled", "verify"},
    "firmware_host.emulator": {"model", "compiled", "verify", "sim", "firmware_host"},
    "firmware_host.analysis": {"model", "compiled", "verify", "sim", "firmware_host",
                               "firmware_host.emulator"},
    # Identification: the logs (firmware_host), the emulator's plant (the compiled one the
    # fit simulates) and the tuning tool's verdict on the fitted rig.
    "identify": {"model", "compiled", "verify", "firmware_host", "firmware_host.emulator",
                 "firmware_host.analysis"},
    # Sweeps: the simulation's and the rig's runs of each point, their verdicts, the
    # figures' one style.
    "sweep": {"model", "compiled", "verify", "sim", "firmware_host", "firmware_host.emulator",
              "firmware_host.analysis", "identify"},
    # The live page: the run log (firmware_host's reader) and the validators.
    "watch": {"model", "firmware_host"},
    "bench": {"model", "codegen", "compiled", "verify", "sim", "firmware_host",
              "firmware_host.emulator", "firmware_host.analysis", "identify", "sweep",
              "watch"},
    "cli": {"model", "codegen", "compiled", "verify", "sim", "bench", "firmware_host",
            "firmware_host.emulator", "firmware_host.analysis", "identify", "sweep",
            "watch"},
}
UTILITIES = {"files", "stats", "bellowpair"}


def _sibling_violations(name: str, source: str, is_pkg: bool) -> list:
    """The import rule: ``from .x import y`` only when ``x`` is a sibling module (a ``.py``
    in the same folder), a sibling module always so, everything else absolute, never
    ``..``."""
    package = name if is_pkg else name.rsplit(".", 1)[0]
    bad = []
    for line, level, target, node in _imports(name, source, is_pkg):
        sibling = (target in MODULES and not MODULES[target][1]
                   and target.rsplit(".", 1)[0] == package)
        if level > 1:
            bad.append(f"{line}: '..' import")
        elif level == 1 and not sibling:
            bad.append(f"{line}: relative import of {target!r}, which is not a sibling module")
        elif level == 0 and sibling:
            bad.append(f"{line}: absolute import of the sibling module {target!r}")
    return bad


def _layer_violations(name: str, source: str, is_pkg: bool) -> list:
    """The layers: a module imports only its own layer, the layers :data:`ALLOWED` for it,
    and the root's utility modules."""
    mine = _layer(name)
    bad = []
    for line, _, target, _ in _imports(name, source, is_pkg):
        if not target.startswith("bellowpair"):
            continue
        theirs = _layer(target)
        if theirs == mine or (theirs in UTILITIES and mine not in UTILITIES):
            continue
        if theirs not in ALLOWED.get(mine, set()):
            bad.append(f"{line}: {mine} imports {target} ({theirs})")
    return bad


def _scan(rule) -> list:
    return [f"{path.relative_to(REPO)}:{v}" for name, (path, is_pkg) in MODULES.items()
            for v in rule(name, path.read_text(encoding="utf-8"), is_pkg)]


def test_every_import_follows_the_one_rule():
    bad = _scan(_sibling_violations)
    assert not bad, "\n".join(bad)


def test_packages_import_only_the_layers_below_them():
    bad = _scan(_layer_violations)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("module, source, violations", [
    # the import rule
    ("bellowpair.firmware_host.loop", "from .protocol import StepReply", 0),
    ("bellowpair.firmware_host.loop", "from . import protocol", 0),
    ("bellowpair.firmware_host.loop", "from bellowpair.firmware_host.protocol import X", 1),
    ("bellowpair.firmware_host.loop", "from bellowpair.firmware_host import protocol", 1),
    ("bellowpair.firmware_host.loop", "import bellowpair.firmware_host.protocol", 1),
    ("bellowpair.firmware_host.loop", "from .config import RigConfig", 1),  # a package
    ("bellowpair.firmware_host.loop", "from .emulator import world", 1),
    ("bellowpair.firmware_host.emulator.world", "from ..config import RigConfig", 1),
    ("bellowpair.firmware_host.emulator.world", "from .physics import RigPhysics", 0),
    ("bellowpair.firmware_host.emulator.world",
     "from bellowpair.firmware_host.config import RigConfig", 0),
])
def test_the_import_rule_catches_what_it_should(module, source, violations):
    assert len(_sibling_violations(module, source, MODULES[module][1])) == violations


@pytest.mark.parametrize("module, source, violations", [
    ("bellowpair.model.plant", "from bellowpair import cli", 1),
    ("bellowpair.model.plant", "from bellowpair.cli import main", 1),
    ("bellowpair.model.plant", "import bellowpair.firmware_host.loop", 1),
    ("bellowpair.model.plant", "from bellowpair import files", 0),
    ("bellowpair.firmware_host.loop", "from bellowpair.firmware_host import analysis", 1),
    ("bellowpair.firmware_host.loop", "from bellowpair.firmware_host.emulator import world", 1),
    ("bellowpair.firmware_host.loop", "from bellowpair import _bellowpair", 0),
    ("bellowpair.codegen.generate", "from bellowpair.verify.tuning import check_tuning", 1),
    ("bellowpair.firmware_host.analysis.segments", "from bellowpair.firmware_host import runlog",
     0),
    ("bellowpair.bench", "from bellowpair.cli import main", 1),
])
def test_the_layer_rule_catches_what_it_should(module, source, violations):
    assert len(_layer_violations(module, source, MODULES[module][1])) == violations


def test_every_package_folder_is_installed():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    folders = {name for name, (_, is_pkg) in MODULES.items() if is_pkg}
    assert folders == listed


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_every_layer_of_the_rules_exists(layer):
    # A layer named in the rules but absent from the tree is a rule that checks nothing.
    assert any(_layer(name) == layer for name in MODULES)
