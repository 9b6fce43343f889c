"""Atomic file writes: a reader (or a crash) never sees a half-written file."""

from __future__ import annotations

import contextlib
import os
import pathlib
import uuid
from collections.abc import Callable, Iterator
from typing import BinaryIO


@contextlib.contextmanager
def atomic_path(path: os.PathLike | str, *, keep_suffix: bool = False) -> Iterator[pathlib.Path]:
    """Yield a temporary path beside ``path`` for a writer that wants a file name (USD,
    matplotlib, Pillow). On a clean exit the file written there is fsynced and renamed
    over ``path`` (``os.replace`` is atomic on one filesystem); on an error, or if nothing
    was written, it is removed and ``path`` is left as it was.

    The temporary file is ``.<name>.<pid>.tmp`` (what a reader's cleanup of ``.*.tmp``
    finds); with ``keep_suffix`` it ends in ``path``'s suffix instead
    (``.<name>.<pid>-<random>.tmp<suffix>``), for writers that choose a format by the
    extension.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if keep_suffix:
        tmp = path.with_name(f".{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp{path.suffix}")
    else:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        if not tmp.is_file():
            raise OSError(f"nothing was written to {tmp} for {path}")
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def atomic_write(path: os.PathLike | str, write: Callable[[BinaryIO], None]) -> pathlib.Path:
    """Call ``write(f)`` on a temp file beside ``path``, then rename it over ``path``
    (see :func:`atomic_path`). Returns the path."""
    path = pathlib.Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        write(f)
        f.flush()
    return path


def atomic_write_text(path: os.PathLike | str, text: str) -> pathlib.Path:
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))
