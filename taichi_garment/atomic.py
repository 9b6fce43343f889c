"""Atomic file writes: a reader (or a crash) never sees a half-written file."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Callable
from typing import BinaryIO


def atomic_write(path: os.PathLike | str, write: Callable[[BinaryIO], None]) -> pathlib.Path:
    """Call ``write(f)`` on a temp file beside ``path``, fsync it, then rename it over
    ``path`` (``os.replace`` is atomic on one filesystem). Returns the path."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def atomic_write_text(path: os.PathLike | str, text: str) -> pathlib.Path:
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))
