"""Shared by the tests of generated C: the strict flags, what an object may need at run
time, and running the compiler and binutils."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

#: Requirement 1, verbatim.
STRICT_FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Wno-unused-parameter", "-Wpedantic",
                "-Wconversion", "-Werror"]
#: Functions of libm the generated code may call (C99 <math.h>, plus glibc's sincos, which
#: gcc substitutes for a sin/cos pair of the same argument).
LIBM = frozenset("""
    sqrt cbrt hypot exp exp2 expm1 log log2 log10 log1p pow sin cos tan sincos asin acos atan
    atan2 sinh cosh tanh asinh acosh atanh erf erfc lgamma tgamma fabs fmin fmax fmod
    remainder floor ceil round trunc rint nearbyint copysign fma
""".split())
ALLOCATORS = frozenset({"malloc", "calloc", "realloc", "free", "aligned_alloc",
                        "posix_memalign", "memalign", "valloc", "pvalloc", "reallocarray"})


def run(cmd, *, timeout=120, **kw) -> subprocess.CompletedProcess:
    """Run ``cmd`` (a list), capturing text output."""
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True,
                          timeout=timeout, **kw)


def tool(name: str) -> str:
    path = shutil.which(name)
    assert path is not None, f"{name} is required for these tests and was not found on PATH"
    return path


def undefined_symbols(obj: Path) -> set:
    """The undefined symbols of an object file (``nm -u``), without version suffixes."""
    proc = run([tool("nm"), "-u", obj])
    assert proc.returncode == 0, proc.stderr
    return {line.split()[-1].split("@")[0] for line in proc.stdout.splitlines() if line.strip()}
