"""Atomic file writes: a temporary file in the target's folder, ``fsync``, ``os.replace``.

A reader (or a resumed sweep) sees either the old file or the complete new one, never a
partial write; a write killed half-way leaves only a ``.<name>.*.tmp`` file behind.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Callable, IO


def write_atomic(path: str | os.PathLike, write: Callable[[IO], None], *, binary: bool = False
                 ) -> Path:
    """Create ``path`` by calling ``write(file)`` on a temporary file, then renaming it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
