"""The compiled extension of any model file: the installed one, or one built on demand.

The installed extension ``bellowpair._bellowpair`` is the paper's pair, compiled from the
committed ``generated/`` by ``pip install`` (``make install``).  Any other model file
(:func:`~bellowpair.model.modelfile.load_model`) gets its own extension, in three separate
steps, under ``build/models/NAME/`` (``NAME`` = the model's ``[model] name``; the root is the
environment variable :data:`BUILD_DIR_ENV` if set, else ``build/`` under the current
directory)::

    generate_for(model)   # CasADi -> build/models/NAME/generated/   (needs CasADi)
    build_for(model)      # C compiler -> build/models/NAME/_bp_NAME<EXT_SUFFIX>
    load_for(model)       # import it (no CasADi, no compiler)

:func:`extension_for` does all three, each only when needed, and gives the installed module
for the paper's model.  The module of model ``NAME`` is ``_bp_NAME`` (the same
``_bellowpair.c``, compiled with ``-DBP_MODULE=_bp_NAME``), so several models' extensions load
side by side in one process; each says which model it is (``MODEL_NAME``, ``N_ACTUATORS``,
``MODEL_HASH``).

What is skipped, and when it is redone:

- generation, when ``generated/manifest.json`` already records the model's hash
  (:func:`bellowpair.codegen.fingerprint.model_hash`: the model and codegen source and the
  model file's bytes);
- compilation, when the stamp ``_bp_NAME.json`` beside the module records the same model
  hash, the same bytes of ``_bellowpair.c``, ``_dopri5.h`` and of the generated files, and
  the same compiler command.

**The tuning is not checked.**  An on-demand generation records the tuning
:data:`ON_DEMAND_TUNING` (the simulation preset's gains, ``"verified": False``, failure
``"not checked: built on demand"``) in its manifest: the gains are a runtime parameter, and
checking Proposition 2 over the model's envelope is the verifier's (``bellowpair verify``),
which this module may not import (the verifier imports the compiled functions).

Errors (no CasADi to generate with, no C compiler, a compilation that fails) are one-line
:class:`~bellowpair.model.errors.ModelError` naming the model and the cause (for a compiler,
its first error line).
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
import sysconfig
import threading
from pathlib import Path

from .files import write_atomic
from bellowpair.model.errors import ModelError
from bellowpair.model.modelfile import PAPER_MODEL, ModelFile
from bellowpair.model.params import GAIN_NAMES, GAIN_PRESETS

__all__ = ["BUILD_DIR_ENV", "COMPILE_FLAGS", "ON_DEMAND_TUNING", "build_root", "model_dir",
           "module_name", "is_installed_model", "generate_for", "build_for", "load_for",
           "extension_for"]

#: The environment variable naming the root of the on-demand builds (default ``./build``).
BUILD_DIR_ENV = "BELLOWPAIR_BUILD_DIR"
#: The compiler flags of ``setup.py``'s extension (``extra_compile_args``); an on-demand
#: build adds ``-fPIC -shared``, the include folders and ``-DBP_MODULE=_bp_NAME``.
COMPILE_FLAGS = ("-O2", "-Wall", "-Wextra", "-Wno-unused-parameter", "-ffp-contract=off")
#: The tuning record an on-demand generation writes into its manifest (not checked).
ON_DEMAND_TUNING = {
    "gains": {name: float(getattr(GAIN_PRESETS["simulation"], name)) for name in GAIN_NAMES},
    "verified": False,
    "failures": ["not checked: built on demand"],
    "margin": None,
    "binding": None,
}
#: The extension's own C sources (besides the model's generated C), in this folder.
SOURCE_DIR = Path(__file__).resolve().parent
C_SOURCES = ("_bellowpair.c", "_dopri5.h")
#: The generated files a build compiles or includes.
GENERATED_FILES = ("bellowpair_gen.c", "bellowpair_gen.h", "bellowpair_registry.h")
COMPILE_TIMEOUT_S = 600

_LOCK = threading.Lock()          # one build at a time in this process
_LOADED: dict = {}                # (resolved path, model hash) -> module
_EXTENSIONS: dict = {}            # (model sha256, build root) -> module, for extension_for


# ---------------------------------------------------------------------------- places

def build_root() -> Path:
    """The root of the on-demand builds: ``$BELLOWPAIR_BUILD_DIR``, else ``./build``."""
    root = os.environ.get(BUILD_DIR_ENV)
    return Path(root) if root else Path.cwd() / "build"


def model_dir(model: ModelFile) -> Path:
    """``<build root>/models/NAME/``: the model's generated C, extension and stamp."""
    return build_root() / "models" / model.name


def module_name(model: ModelFile) -> str:
    """The extension module's name for ``model``: ``_bp_NAME``."""
    return f"_bp_{model.name}"


def _module_path(model: ModelFile) -> Path:
    return model_dir(model) / f"{module_name(model)}{sysconfig.get_config_var('EXT_SUFFIX')}"


def _paper_sha256() -> str:
    return hashlib.sha256(PAPER_MODEL.read_bytes()).hexdigest()


def is_installed_model(model: ModelFile | None) -> bool:
    """Whether ``model`` is the installed extension's: ``None``, or a file whose bytes are
    the installed paper file's (:data:`~bellowpair.model.modelfile.PAPER_MODEL`)."""
    return model is None or model.sha256 == _paper_sha256()


def _check_model(model) -> ModelFile:
    if not isinstance(model, ModelFile):
        raise TypeError(f"model = {model!r}: expected a ModelFile (bellowpair.model.modelfile"
                        ".load_model(path))")
    return model


def _model_hash(model: ModelFile) -> str:
    from bellowpair.codegen.fingerprint import model_hash

    return model_hash(model)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@contextlib.contextmanager
def _locked(folder: Path):
    """Hold this process's build lock and, where there is ``fcntl``, an exclusive lock on
    ``folder/.lock`` (another process building the same model waits)."""
    folder.mkdir(parents=True, exist_ok=True)
    with _LOCK:
        try:
            import fcntl
        except ImportError:  # not POSIX: this process's lock only
            yield
            return
        with open(folder / ".lock", "a+b") as fh:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


# ---------------------------------------------------------------------------- generate

def _generated_is_fresh(out: Path, wanted_hash: str) -> bool:
    try:
        manifest = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return False
    return (isinstance(manifest, dict) and manifest.get("model_hash") == wanted_hash
            and all((out / name).is_file() for name in GENERATED_FILES))


def generate_for(model: ModelFile) -> Path:
    """Generate ``model``'s C into ``<build root>/models/NAME/generated/`` (needs CasADi).

    Skipped when that folder's ``manifest.json`` already records the model's hash
    (:func:`bellowpair.codegen.fingerprint.model_hash`).  The manifest's tuning is
    :data:`ON_DEMAND_TUNING` (not checked; see the module).

    Parameters
    ----------
    model : ModelFile

    Returns
    -------
    Path
        The folder of the generated C.

    Raises
    ------
    ModelError
        CasADi missing or not the pinned version, or the model cannot be generated: one line
        naming the model and the cause.
    """
    model = _check_model(model)
    out = model_dir(model) / "generated"
    wanted = _model_hash(model)
    if _generated_is_fresh(out, wanted):
        return out
    with _locked(model_dir(model)):
        if _generated_is_fresh(out, wanted):  # another process did it meanwhile
            return out
        what = f"generating the C of model {model.name!r} ({model.source})"
        try:
            from bellowpair.codegen.generate import generate
        except ImportError as exc:
            raise ModelError.wrap(what, exc) from exc
        try:
            generate(out, tuning=json.loads(json.dumps(ON_DEMAND_TUNING)), model=model)
        except ModelError as exc:
            raise ModelError(what, str(exc)) from exc
        except Exception as exc:  # no CasADi, another CasADi, a model CasADi refuses
            raise ModelError.wrap(what, exc) from exc
    return out


# ---------------------------------------------------------------------------- build

def _compiler() -> list:
    """The C compiler command: ``$CC``, else Python's own (sysconfig ``CC``), else ``cc``."""
    for text in (os.environ.get("CC"), sysconfig.get_config_var("CC"), "cc"):
        if text:
            argv = shlex.split(text)
            if argv and shutil.which(argv[0]):
                return argv
    return []


def _include_dirs() -> list:
    paths = sysconfig.get_paths()
    dirs = []
    for key in ("include", "platinclude"):
        if paths.get(key) and paths[key] not in dirs:
            dirs.append(paths[key])
    return dirs


def _compile_command(model: ModelFile, gen: Path, output: Path, cc: list) -> list:
    link = ["-undefined", "dynamic_lookup"] if sys.platform == "darwin" else []
    return [*cc, *COMPILE_FLAGS, "-fPIC", "-shared", f"-DBP_MODULE={module_name(model)}",
            *(f"-I{d}" for d in _include_dirs()), f"-I{gen}", f"-I{SOURCE_DIR}",
            str(SOURCE_DIR / "_bellowpair.c"), str(gen / "bellowpair_gen.c"), "-o", str(output),
            *link, "-lm"]


def _stamp(model: ModelFile, gen: Path, cc: list) -> dict:
    """What a build depends on (sorted JSON beside the module)."""
    return {
        "model": model.name,
        "module": module_name(model),
        "model_hash": _model_hash(model),
        "sources": {name: _sha256(SOURCE_DIR / name) for name in C_SOURCES},
        "generated": {name: _sha256(gen / name) for name in GENERATED_FILES},
        "compiler": cc,
        "flags": list(COMPILE_FLAGS),
        "ext_suffix": sysconfig.get_config_var("EXT_SUFFIX"),
    }


def _stamp_path(model: ModelFile) -> Path:
    return model_dir(model) / f"{module_name(model)}.json"


def _is_built(model: ModelFile, stamp: dict) -> bool:
    try:
        recorded = json.loads(_stamp_path(model).read_text())
    except (OSError, ValueError):
        return False
    return recorded == stamp and _module_path(model).is_file()


def _first_error(text: str) -> str:
    lines = [line.strip() for line in text.splitlines() if line.strip()]
    for line in lines:
        if "error" in line.lower():
            return line
    return lines[0] if lines else "(no output)"


def build_for(model: ModelFile) -> Path:
    """Compile ``model``'s extension ``<build root>/models/NAME/_bp_NAME<EXT_SUFFIX>``.

    Generates first when needed (:func:`generate_for`).  Compiles ``_bellowpair.c`` and the
    model's ``bellowpair_gen.c`` with the system C compiler (``$CC``, else Python's
    sysconfig ``CC``, else ``cc``) and :data:`COMPILE_FLAGS` plus ``-fPIC -shared``, Python's
    include folder and ``-DBP_MODULE=_bp_NAME``; into a temporary file, renamed over the
    module when it succeeds, then the stamp ``_bp_NAME.json`` (sorted JSON: model hash,
    SHA-256 of the C sources and generated files, compiler command).  Skipped when the stamp
    is the one this build would write and the module exists.  A compiler warning is passed
    on as a :class:`UserWarning` (the sources compile warning-free).

    Parameters
    ----------
    model : ModelFile

    Returns
    -------
    Path
        The extension module file.

    Raises
    ------
    ModelError
        No C compiler, or the compilation fails: one line naming the model and the
        compiler's first error line.
    """
    model = _check_model(model)
    gen = generate_for(model)
    what = f"building the extension of model {model.name!r}"
    cc = _compiler()
    if not cc:
        raise ModelError(what, "no C compiler found ($CC, Python's sysconfig CC and cc are "
                               "not on PATH): install gcc or clang, or set CC")
    stamp = _stamp(model, gen, cc)
    target = _module_path(model)
    if _is_built(model, stamp):
        return target
    with _locked(model_dir(model)):
        stamp = _stamp(model, gen, cc)
        if _is_built(model, stamp):
            return target
        tmp = target.with_name(f".{target.stem}.{os.getpid()}.tmp{target.suffix}")
        argv = _compile_command(model, gen, tmp, cc)
        try:
            proc = subprocess.run(argv, capture_output=True, text=True,
                                  timeout=COMPILE_TIMEOUT_S)
        except (OSError, subprocess.SubprocessError) as exc:
            tmp.unlink(missing_ok=True)
            raise ModelError(what, f"{cc[0]} could not run: {exc}") from None
        if proc.returncode != 0 or not tmp.is_file():
            tmp.unlink(missing_ok=True)
            raise ModelError(what, f"{cc[0]} failed (exit {proc.returncode}): "
                                   f"{_first_error(proc.stderr + proc.stdout)}")
        if proc.stderr.strip():
            import warnings

            warnings.warn(f"{what}: {cc[0]} warns: {_first_error(proc.stderr)}", UserWarning,
                          stacklevel=2)
        os.replace(tmp, target)
        write_atomic(_stamp_path(model), json.dumps(stamp, indent=2, sort_keys=True) + "\n")
    return target


# ---------------------------------------------------------------------------- load

def _load_file(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ImportError(f"{path}: not loadable as an extension module")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_for(model: ModelFile):
    """Import ``model``'s built extension (:func:`build_for` must have run): the module
    ``_bp_NAME``, cached per file and model hash (not entered in ``sys.modules``).

    A module file rebuilt while this process holds its earlier build (the model file
    changed) is loaded from a copy, ``<build root>/models/NAME/loaded/<hash>/``: a process
    cannot load two different files from one path.

    Raises
    ------
    ModelError
        Not built, or built for another model or source (its stamp's hash differs), or not
        loadable.
    """
    model = _check_model(model)
    path = _module_path(model).resolve()
    what = f"loading the extension of model {model.name!r}"
    wanted = _model_hash(model)
    key = (path, wanted)
    if key in _LOADED:
        return _LOADED[key]
    try:
        recorded = json.loads(_stamp_path(model).read_text()).get("model_hash")
    except (OSError, ValueError):
        recorded = None
    if recorded != wanted or not path.is_file():
        raise ModelError(what, f"{path} is not built for this model file (run build_for)")
    source = path
    if any(p == path for p, _h in _LOADED):
        # This process already holds another build from this path: load a copy.
        source = model_dir(model) / "loaded" / wanted[:16] / path.name
        if not source.is_file():
            source.parent.mkdir(parents=True, exist_ok=True)
            tmp = source.with_name(f".{source.name}.{os.getpid()}.tmp")
            shutil.copyfile(path, tmp)
            os.replace(tmp, source)
    try:
        module = _load_file(source, module_name(model))
    except ImportError as exc:
        raise ModelError.wrap(what, exc) from exc
    if module.MODEL_HASH != wanted:
        raise ModelError(what, f"{source} was built for model hash {module.MODEL_HASH[:12]}, "
                               f"this model file's is {wanted[:12]} (run build_for)")
    _LOADED[key] = module
    return module


def extension_for(model: ModelFile | None = None):
    """The compiled extension of ``model``.

    ``None``, or a file whose bytes are the installed paper file's: the installed
    ``bellowpair._bellowpair``.  Any other model: its on-demand extension
    (:func:`generate_for`, :func:`build_for`, :func:`load_for`, each only when needed; checked
    once per process and build root, then cached).

    Parameters
    ----------
    model : ModelFile, optional

    Returns
    -------
    module
        With ``Function``, ``integrate_closed_loop``, ``integrate_plant``, ``MODEL_HASH``,
        ``MODEL_NAME``, ``N_ACTUATORS``, ``N_PARAMS``, ``CASADI_VERSION``.
    """
    if is_installed_model(model):
        from bellowpair import _bellowpair

        return _bellowpair
    model = _check_model(model)
    key = (model.sha256, str(build_root().resolve()))
    module = _EXTENSIONS.get(key)
    if module is None:
        build_for(model)
        module = _EXTENSIONS[key] = load_for(model)
    return module
