"""Durable file writes: the one atomic write of the package, and what it builds on; and the
one reader of the JSON files the package writes (:func:`read_json`).

Every file that a reader must see whole or not at all (a run log's sidecar, an open-loop
table, a summary, a manifest, a bench result) is written by :func:`write_atomic`: into a
temporary file beside the target, flushed and fsynced, renamed over the target, and the rename
made durable by an fsync of the folder.  A crash at any point leaves either the old file or
the new one, never a torn one.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["write_atomic", "fsync_dir", "sha256_file", "read_json", "output_and_log"]


def fsync_dir(folder) -> None:
    """Make a new directory entry in ``folder`` durable (POSIX; a no-op where directories
    cannot be opened)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_atomic(path, data: str | bytes) -> Path:
    """Write ``data`` (text as UTF-8 with ``\\n`` line ends, or bytes) to ``path`` atomically.

    The parent folder is created when missing.  Returns ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)
    return path


def sha256_file(path) -> str:
    """The SHA-256 of a file's bytes, as hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 16), b""):
            digest.update(block)
    return digest.hexdigest()


def read_json(path, what: str, error):
    """The JSON document of ``path`` (a :class:`~pathlib.Path` or str), read strictly: UTF-8,
    no ``NaN``/``Infinity`` (a number a file of this package may hold is finite).

    ``error(name, value, allowed)`` makes the exception of a file that is not readable, not
    UTF-8, not JSON, or holds a non-finite constant: the caller's
    :class:`~bellowpair.model.errors.ParameterError` (one line naming ``what``, e.g.
    ``"open-loop table"``, and the file; this module sits below the model and does not
    import it).
    """
    import json

    def refuse(name: str):
        raise ValueError(f"{name} is not a number a {what} may hold")

    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise error(what, str(path), f"a readable UTF-8 file ({exc})") from None
    try:
        return json.loads(text, parse_constant=refuse)
    except ValueError as exc:
        raise error(what, str(path), f"valid JSON ({exc})") from None


def output_and_log(out, log, log_suffix: str, error, *, overwrite: bool,
                   out_name: str = "out", log_name: str = "log") -> tuple:
    """``(out, log)`` of a command that writes a JSON result and the run log it came from:
    ``out`` must end in ``.json``; ``log`` defaults to ``OUT-STEM_<log_suffix>.csv`` beside it
    and must end in ``.csv``; neither may exist unless ``overwrite``.

    Raises
    ------
    ``error(name, value, allowed)`` (the caller's ParameterError, named ``out_name`` /
    ``log_name``) for a wrong suffix; FileExistsError for an existing file without
    ``overwrite`` (nothing has moved yet).
    """
    out = Path(out)
    if out.suffix.lower() != ".json":
        raise error(out_name, str(out), "a file name ending in .json")
    log = out.with_name(f"{out.stem}_{log_suffix}.csv") if log is None else Path(log)
    if log.suffix.lower() != ".csv":
        raise error(log_name, str(log), "a file name ending in .csv")
    if not overwrite:
        for path in (out, log):
            if path.exists():
                raise FileExistsError(f"{path} exists: pass overwrite=True (--overwrite) to "
                                      "replace it")
    return out, log
