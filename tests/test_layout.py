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


def _imports(name: str, path: Path, is_pkg: bool):
    """``[(line, level, absolute target, node)]`` of every ``from … import`` and ``import``."""
    package = name if is_pkg else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield node.lineno, node.level, target, node
        elif isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, 0, alias.name, node


def _layer(module: str) -> str:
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
    "codegen": {"model", "verify"},  # generate records the tuning verdict in the manifest
    "compiled": {"model", "codegen"},
    "verify": {"model", "compiled"},
    "sim": {"model", "compiled", "verify"},
    "firmware_host": {"model", "compiled", "verify"},
    "firmware_host.emulator": {"model", "compiled", "verify", "sim", "firmware_host"},
    "firmware_host.analysis": {"model", "compiled", "verify", "sim", "firmware_host",
                               "firmware_host.emulator"},
    "bench": {"model", "codegen", "compiled", "verify", "sim", "firmware_host",
              "firmware_host.emulator", "firmware_host.analysis"},
    "cli": {"model", "codegen", "compiled", "verify", "sim", "bench", "firmware_host",
            "firmware_host.emulator", "firmware_host.analysis"},
}
UTILITIES = {"files", "stats", "bellowpair"}


def test_relative_imports_only_name_sibling_modules():
    bad = []
    for name, (path, is_pkg) in MODULES.items():
        for line, level, target, node in _imports(name, path, is_pkg):
            if level > 1:
                bad.append(f"{path.relative_to(REPO)}:{line}: '..' import")
            elif level == 1:
                names = ([target] if node.module else
                         [f"{target}.{a.name}" for a in node.names])
                for t in names:
                    if t not in MODULES or MODULES[t][1]:
                        bad.append(f"{path.relative_to(REPO)}:{line}: relative import of "
                                   f"{t!r}, which is not a sibling module")
    assert not bad, "\n".join(bad)


def test_a_sibling_module_is_imported_relatively():
    # The other half of the one rule: ``from bellowpair.pkg.sibling import x`` inside pkg
    # is written ``from .sibling import x``.
    bad = []
    for name, (path, is_pkg) in MODULES.items():
        package = name if is_pkg else name.rsplit(".", 1)[0]
        for line, level, target, node in _imports(name, path, is_pkg):
            if level == 0 and isinstance(node, ast.ImportFrom) and target in MODULES \
                    and not MODULES[target][1] and target.rsplit(".", 1)[0] == package:
                bad.append(f"{path.relative_to(REPO)}:{line}: absolute import of the sibling "
                           f"module {target!r}")
    assert not bad, "\n".join(bad)


def test_packages_import_only_the_layers_below_them():
    bad = []
    for name, (path, is_pkg) in MODULES.items():
        mine = _layer(name)
        for line, _, target, node in _imports(name, path, is_pkg):
            if not target.startswith("bellowpair"):
                continue
            targets = [target] if target in MODULES else [
                f"{target}.{a.name}" for a in getattr(node, "names", [])
                if f"{target}.{a.name}" in MODULES] or [target]
            for t in targets:
                theirs = _layer(t)
                if theirs == mine or (theirs in UTILITIES and mine not in UTILITIES):
                    continue
                if theirs not in ALLOWED.get(mine, set()):
                    bad.append(f"{path.relative_to(REPO)}:{line}: {mine} imports {t} "
                               f"({theirs})")
    assert not bad, "\n".join(bad)


def test_every_package_folder_is_installed():
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    folders = {name for name, (_, is_pkg) in MODULES.items() if is_pkg}
    assert folders == listed


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_every_layer_of_the_rules_exists(layer):
    # A layer named in the rules but absent from the tree is a rule that checks nothing.
    assert any(_layer(name) == layer for name in MODULES)
