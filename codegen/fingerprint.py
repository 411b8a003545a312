"""The hash of the model source that produced ``generated/`` (no CasADi needed).

It covers every ``.py`` file of the ``model`` and ``codegen`` packages and the model files
beside them (``model/*.toml``: the paper's pair the volumes are read from), by relative path
and content, so the compiled extension can tell whether it was generated from the source that is
installed next to it.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["source_files", "model_source_hash", "model_hash"]


def source_files() -> list:
    """``[(relative_name, Path), ...]`` of the hashed files, sorted."""
    from bellowpair import codegen, model

    files = []
    for pkg in (model, codegen):
        root = Path(pkg.__file__).resolve().parent
        for path in sorted([*root.glob("*.py"), *root.glob("*.toml")]):
            files.append((f"{root.name}/{path.name}", path))
    return sorted(files)


def model_source_hash() -> str:
    """SHA-256 (hex) over the names and bytes of :func:`source_files`."""
    digest = hashlib.sha256()
    for name, path in source_files():
        data = path.read_bytes()
        digest.update(name.encode() + b"\0" + str(len(data)).encode() + b"\0" + data)
    return digest.hexdigest()


def model_hash(model=None) -> str:
    """The hash a model's generated C is stamped with: :func:`model_source_hash` for the
    paper's (``None``), else SHA-256 over it and the model file's own SHA-256, so that an
    extension built on demand is rebuilt when its model file or the code generator changes."""
    source = model_source_hash()
    if model is None:
        return source
    return hashlib.sha256(f"{source}\0{model.sha256}".encode()).hexdigest()
