"""Shared fixtures.  Tests run against the project's editable install (make install): the
package from src/bellowpair/ with its subpackages mapped from model/, codegen/ and
firmware_host/, and the extension compiled from generated/ -- what users get.

Markers (registered in pyproject.toml), set here at collection so that no test file has to
remember them:

* ``subprocess`` -- the test starts a process (the console script, the C compiler, a child
  Python): a test, one of its fixtures, or a helper of tests/ it calls names ``subprocess``.
* ``realtime`` -- the test waits on the wall clock: it (or a fixture or tests/ helper it uses)
  names one of :data:`REALTIME_NAMES` (the pty emulators, the UDP position stream, NatNet,
  ``sleep``).

A test may also carry either mark by hand.  ``pytest --fast`` (``make test-fast``) deselects
both and ``slow``, and fails any test it still runs that opens a pty or starts a process:
the marks above are then wrong, not the test.

``generate`` and ``verify`` run once per session where tests only read their output:
:func:`fresh_generation` (in process), :func:`verify_report` (the console script).
"""

import inspect
import os
import signal
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

# A suite started in the background of a shell without job control (``make test &``)
# inherits SIGINT ignored, and so would every process it starts: the tests of Ctrl-C need
# it delivered.  A handler (unlike an ignored signal) is reset to the default at exec, so
# the processes the tests start get Python's own Ctrl-C again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

from bellowpair.model import GAIN_PRESETS, Envelope, PhysicalParams

REPO = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
EXE = Path(sys.executable).parent / "bellowpair"

#: Names whose use means waiting on the wall clock: the firmware emulators on real
#: pseudo-terminals, the rig emulator factory, the UDP position stream, the NatNet client,
#: and sleeping.
REALTIME_NAMES = frozenset({
    "openpty", "RigEmulator", "make_rig_emulator", "LegacyFirmwareEmulator",
    "UdpPosition", "UdpPositionPublisher", "NatNetPosition", "sleep",
})
SUBPROCESS_NAMES = frozenset({"subprocess", "Popen"})
FAST_DESELECTS = ("realtime", "subprocess", "slow")
_GUARD = "_fast_means_no_process_and_no_pty"  # the autouse fixture below: not a use


# --- markers --------------------------------------------------------------------------

def pytest_addoption(parser):
    parser.addoption("--fast", action="store_true",
                     help="the edit loop: deselect the realtime, subprocess and slow tests "
                          "(make test-fast)")


def _defined_in_tests(obj) -> bool:
    try:
        return Path(inspect.getfile(obj)).resolve().is_relative_to(TESTS)
    except (TypeError, OSError):
        return False


def _code_names(code: types.CodeType) -> set:
    """Global and attribute names (and keyword names) a code object and its nested
    functions, lambdas and comprehensions refer to."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _code_names(const)
    return names


def _names(obj, seen: set) -> set:
    """The names ``obj`` (a function or class of tests/) refers to, followed through the
    functions and classes of tests/ it refers to."""
    if id(obj) in seen:
        return set()
    seen.add(id(obj))
    if isinstance(obj, type):
        members = [getattr(m, "__func__", m) for m in vars(obj).values()]
        members += [m.fget for m in vars(obj).values() if isinstance(m, property)]
        names = set()
        for m in members:
            if isinstance(m, types.FunctionType):
                names |= _names(m, seen)
        return names
    obj = inspect.unwrap(obj)
    code = getattr(obj, "__code__", None)
    if code is None:
        return set()
    names = _code_names(code)
    scope = getattr(obj, "__globals__", {})
    for name in list(names):
        target = scope.get(name)
        if isinstance(target, (types.FunctionType, type)) and _defined_in_tests(target):
            names |= _names(target, seen)
    return names


def _item_names(item) -> set:
    seen: set = set()
    names = _names(item.function, seen) if hasattr(item, "function") else set()
    info = getattr(item, "_fixtureinfo", None)
    for defs in (info.name2fixturedefs.values() if info else ()):
        for fixturedef in defs:
            if fixturedef.argname != _GUARD and _defined_in_tests(fixturedef.func):
                names |= _names(fixturedef.func, seen)
    return names


def _xdist_group(item) -> str | None:
    """Under ``pytest -n N --dist loadgroup`` (make test), the tests sharing an expensive
    fixture run on one worker, so that it is computed once: a module-scoped fixture of
    tests/ groups its module's users, a session one of :data:`SESSION_GROUPS` its users."""
    info = getattr(item, "_fixtureinfo", None)
    for name in (info.names_closure if info else ()):
        if name in SESSION_GROUPS:
            return name
        for fixturedef in info.name2fixturedefs.get(name, ()):
            if fixturedef.scope == "module" and _defined_in_tests(fixturedef.func):
                return item.nodeid.split("::")[0]
    return None


#: Session fixtures worth computing once for all of their users.
SESSION_GROUPS = ("fresh_generation", "verify_report")


def pytest_collection_modifyitems(config, items):
    for item in items:
        names = _item_names(item)
        if names & SUBPROCESS_NAMES:
            item.add_marker(pytest.mark.subprocess)
        if names & REALTIME_NAMES:
            item.add_marker(pytest.mark.realtime)
        group = _xdist_group(item) if config.pluginmanager.hasplugin("xdist") else None
        if group and not item.get_closest_marker("xdist_group"):
            item.add_marker(pytest.mark.xdist_group(group))
    if config.getoption("fast"):
        kept, dropped = [], []
        for item in items:
            (dropped if any(item.get_closest_marker(m) for m in FAST_DESELECTS)
             else kept).append(item)
        if dropped:
            config.hook.pytest_deselected(items=dropped)
            items[:] = kept


@pytest.fixture(autouse=True)
def _fast_means_no_process_and_no_pty(request, monkeypatch):
    """Under ``--fast``, a test that the marks let through may neither open a pty nor start
    a process: fail it, naming the mark it lacks."""
    if not request.config.getoption("fast"):
        return

    def refuse(what, mark):
        def refused(*args, **kwargs):
            pytest.fail(f"{request.node.nodeid} {what} but is not marked {mark}: name the "
                        f"entry point in tests/conftest.py or mark it @pytest.mark.{mark}",
                        pytrace=False)
        return refused

    monkeypatch.setattr(os, "openpty", refuse("opens a pty", "realtime"))
    monkeypatch.setattr(subprocess.Popen, "__init__",
                        refuse("starts a process", "subprocess"))




# --- model fixtures -------------------------------------------------------------------

@pytest.fixture(scope="session")
def repo() -> Path:
    return REPO


@pytest.fixture(scope="session")
def phys() -> PhysicalParams:
    return PhysicalParams()


@pytest.fixture(scope="session")
def sim_gains():
    return GAIN_PRESETS["simulation"]


@pytest.fixture(scope="session")
def envelope(phys) -> Envelope:
    return Envelope.from_params(phys)


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


# --- generate and verify, once per session ----------------------------------------------

@pytest.fixture(scope="session")
def shipped_tuning() -> dict:
    """The tuning record ``bellowpair generate`` writes without gain options: the simulation
    preset checked for the paper's parameters."""
    from bellowpair.model import GAIN_PRESETS, PhysicalParams
    from bellowpair.verify.tuning import check_tuning

    return check_tuning(GAIN_PRESETS["simulation"], PhysicalParams()).manifest_record()


@pytest.fixture(scope="session")
def fresh_generation(tmp_path_factory, shipped_tuning) -> Path:
    """One fresh generation (``bellowpair.codegen.generate``, in process, the shipped tuning)
    per session, into a directory of its own: the directory.  Read it, never write to it."""
    from bellowpair.codegen.generate import generate

    out = tmp_path_factory.mktemp("generated")
    generate(out, tuning=shipped_tuning)
    return out


@pytest.fixture(scope="session")
def verify_report(tmp_path_factory):
    """``bellowpair verify --out DIR`` once per session (the shipped gains):
    ``(completed process, DIR)`` with DIR/verify.json, verify.md, verify/tuning_region.png.
    Read it, never write to it."""
    out = tmp_path_factory.mktemp("verify")
    proc = subprocess.run([str(EXE), "verify", "--out", str(out)], capture_output=True,
                          text=True, timeout=300)
    return proc, out
