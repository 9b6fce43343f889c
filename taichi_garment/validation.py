"""Checks of user input shared by the library and its command lines.

Library checks raise ``ValueError`` (or a subclass the caller names) with one sentence that
says which argument is wrong and what is accepted. The command-line helpers turn such
problems into one line on stderr and exit status 2, before any simulation starts, and
stage every output folder so that a failed run leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import pathlib
import shutil
import sys
from collections.abc import Iterator, Sequence

import numpy as np


def require(cond: bool, message: str, error: type[Exception] = ValueError) -> None:
    """Raise ``error(message)`` unless ``cond``."""
    if not cond:
        raise error(message)


def as_finite_vec3(value, name: str) -> tuple[float, float, float]:
    """``value`` as 3 finite floats (any shape with 3 elements); else ValueError."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    ok = arr.shape == (3,) and bool(np.all(np.isfinite(arr)))
    require(ok, f"{name} must be 3 finite floats")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def as_positive(value, name: str) -> float:
    """``value`` as a finite float > 0 (a length in m); else ValueError."""
    v = float(value)
    require(math.isfinite(v) and v > 0, f"{name} must be a finite float > 0 m")
    return v


def as_points(points) -> np.ndarray:
    """``points`` as a float64 (N, 3) array; one point (3,) becomes (1, 3)."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p.reshape(1, 3)
    require(p.ndim == 2 and p.shape[1] == 3, f"points must have shape (N, 3), got {p.shape}")
    return p


# --------------------------------------------------------------------------------------
# Command lines

EXIT_USAGE = 2
"""Exit status of a command line given arguments it cannot use (argparse's own)."""


class CliError(Exception):
    """An argument a command line cannot use; its message is the one line printed."""


def fail(message: str) -> int:
    """Print ``error: message`` as one line on stderr and return :data:`EXIT_USAGE`."""
    print(f"error: {message}", file=sys.stderr)
    return EXIT_USAGE


class ArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line on stderr (no usage block),
    exit status :data:`EXIT_USAGE`; ``--help`` still prints the full usage."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"error: {message} (see {self.prog} --help)\n")


def check_output_dir(path: os.PathLike | str, *, flag: str = "--out",
                     marker: str | None = None) -> pathlib.Path:
    """Refuse an output folder that cannot hold a fresh run, before any work starts.

    The folder is replaced as a whole at the end of a run (:func:`staged_output_dir`), so
    it must not be an existing file, and an existing non-empty folder must look like an
    older run of the same command (it holds ``marker``): a typo such as ``--out .`` must
    not wipe unrelated files. Writability is tested by :func:`staged_output_dir` itself,
    which creates its staging folder beside the target.

    Raises:
        CliError: with a one-line message naming ``flag``.
    """
    out = pathlib.Path(path)
    if out.exists() and not out.is_dir():
        raise CliError(f"{flag} {out} is an existing file; give a folder")
    if out.is_dir() and any(out.iterdir()):
        if marker is None or not (out / marker).is_file():
            raise CliError(
                f"{flag} {out} is a non-empty folder that is not an output of this command"
                f" (no {marker}); give a new or empty folder"
                if marker else f"{flag} {out} is a non-empty folder; give a new or empty folder"
            )
    return out


@contextlib.contextmanager
def staged_output_dir(path: os.PathLike | str, *, flag: str = "--out") -> Iterator[pathlib.Path]:
    """Yield a fresh temporary folder beside ``path``; on success it replaces ``path``.

    Entering creates the staging folder (and missing parents), so an unwritable target
    fails here, before the caller simulates anything, with :class:`CliError`. On an
    exception the staging folder is removed and ``path`` is left as it was; on success an
    older ``path`` is moved aside, the staging folder renamed into place and the old one
    deleted, so the folder never mixes files of two runs.
    """
    out = pathlib.Path(path)
    stage = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        if stage.exists():
            shutil.rmtree(stage)
        stage.mkdir()
    except OSError as err:
        raise CliError(f"{flag} {out}: cannot write there ({err.strerror or err})") from None
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = out.with_name(f".{out.name}.{os.getpid()}.old")
    if out.exists():
        os.replace(out, old)
    os.replace(stage, out)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)


def parse_point(text: str, *, flag: str = "--point") -> np.ndarray:
    """``"x,y,z"`` (m) as a finite float64 (3,) array; else :class:`CliError`."""
    parts = text.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        point = np.array([float(p) for p in parts])
    except ValueError:
        raise CliError(f"{flag} must be three numbers x,y,z in m, got {text!r}") from None
    if not np.all(np.isfinite(point)):
        raise CliError(f"{flag} must be finite, got {text!r}")
    return point


def check_int_range(value: int, flag: str, lo: int, hi: int | None = None) -> int:
    """``value`` if ``lo <= value (<= hi)``; else :class:`CliError` naming ``flag``."""
    if value < lo or (hi is not None and value > hi):
        accepted = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"
        raise CliError(f"{flag} must be {accepted}, got {value}")
    return value


__all__: Sequence[str] = [
    "EXIT_USAGE",
    "ArgumentParser",
    "CliError",
    "as_finite_vec3",
    "as_points",
    "as_positive",
    "check_int_range",
    "check_output_dir",
    "fail",
    "parse_point",
    "require",
    "staged_output_dir",
]
