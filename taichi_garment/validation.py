"""Checks of user input shared by the library and its command lines.

Library checks raise ``ValueError`` (or a subclass the caller names) with one sentence that
says which argument is wrong and what is accepted. The command-line helpers turn such
problems into one line on stderr and exit status 2, before any simulation starts, and
stage every output folder so that a failed run leaves nothing half-written.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import shutil
import signal
import sys
import threading
from collections.abc import Callable, Sequence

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


def as_positive(value, name: str, unit: str = "m") -> float:
    """``value`` as a finite float > 0 (in ``unit``, a length by default); else ValueError."""
    v = float(value)
    require(math.isfinite(v) and v > 0, f"{name} must be a finite float > 0 {unit}")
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
    """``argparse.ArgumentParser`` whose errors are one line on stderr (no usage block) with
    exit status :data:`EXIT_USAGE`; ``--help`` still prints the full usage.

    argparse says ``argument --seed: must be ...``; this prints ``error: --seed must be ...``
    so that type checks (:func:`int_range` etc.) and later checks read alike.
    """

    def error(self, message: str):
        flag, sep, rest = message.partition(": ")
        if sep and flag.startswith("argument "):
            flag = flag[len("argument ") :]
            message = f"{flag} {rest}" if rest.startswith("must") else f"{flag}: {rest}"
        self.exit(EXIT_USAGE, f"error: {message}\n")


def int_range(lo: int, hi: int | None = None) -> Callable[[str], int]:
    """argparse ``type=``: an int with ``lo <= value (<= hi)``."""
    accepted = f"an integer >= {lo}" if hi is None else f"an integer in [{lo}, {hi}]"

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < lo or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"must be {accepted}, got {text!r}")
        return value

    return parse


def float_range(lo: float, hi: float, unit: str) -> Callable[[str], float]:
    """argparse ``type=``: a finite float in ``[lo, hi]`` (``unit`` for the message)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not lo <= value <= hi:  # also refuses nan
            raise argparse.ArgumentTypeError(f"must be in [{lo:g}, {hi:g}] {unit}, got {text!r}")
        return value

    return parse


def positive_float(unit: str) -> Callable[[str], float]:
    """argparse ``type=``: a finite float > 0 (``unit`` for the message)."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and value > 0):
            accepted = f"a finite number > 0 {unit}".rstrip()
            raise argparse.ArgumentTypeError(f"must be {accepted}, got {text!r}")
        return value

    return parse


def point3(text: str) -> np.ndarray:
    """argparse ``type=``: ``"x,y,z"`` (m) as a finite float64 (3,) array."""
    parts = text.split(",")
    try:
        point = np.array([float(p) for p in parts]) if len(parts) == 3 else None
    except ValueError:
        point = None
    if point is None:
        raise argparse.ArgumentTypeError(f"must be three numbers x,y,z in m, got {text!r}")
    if not np.all(np.isfinite(point)):
        raise argparse.ArgumentTypeError(f"must be three finite numbers x,y,z in m, got {text!r}")
    return point


def add_arch_argument(parser: argparse.ArgumentParser) -> None:
    """``--arch``, the same for every command line: default and choices from
    :class:`taichi_garment.runtime.Arch` (the default is ``init``'s own)."""
    import inspect

    from taichi_garment.runtime import Arch, init

    default = inspect.signature(init).parameters["arch"].default
    parser.add_argument(
        "--arch",
        default=Arch(default).value,
        choices=[a.value for a in Arch],
        help=f"Taichi backend (default {Arch(default).value}: a GPU if found, else the CPU)",
    )


def check_output_dir(path: os.PathLike | str, *, marker: str, flag: str = "--out") -> pathlib.Path:
    """Refuse an output folder that cannot take a fresh run, before any work starts.

    A run replaces the folder as a whole (:class:`OutputStage`), so it must not be an
    existing file, and an existing non-empty folder must be an older run of the same
    command (it holds ``marker``, e.g. ``summary.json``): a slip such as ``--out .`` must
    not wipe unrelated files. Writability is tested by creating the :class:`OutputStage`.

    Raises:
        CliError: one line naming ``flag``.
    """
    out = pathlib.Path(path)
    if out.exists() and not out.is_dir():
        raise CliError(f"{flag} {out} is an existing file; give a folder")
    ancestor = out.absolute().parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise CliError(f"{flag} {out}: {ancestor} is a file, not a folder")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise CliError(f"{flag} {out}: no permission to write in {ancestor}")
    if out.is_dir() and any(out.iterdir()) and not (out / marker).is_file():
        raise CliError(
            f"{flag} {out} is a non-empty folder without {marker}, so not an earlier output"
            " of this command; give a new or empty folder"
        )
    return out


class OutputStage:
    """A fresh temporary folder beside ``target`` that replaces it on :meth:`commit`.

    Creating the stage creates the folder (and missing parents), so an unwritable target
    fails at once, before anything is simulated. Leaving the ``with`` block without
    :meth:`commit` (an error, an early return) deletes the stage and leaves ``target``
    as it was; :meth:`commit` moves an older ``target`` aside, renames the stage into
    place and deletes the old one, so a folder never mixes files of two runs.

    Attributes:
        target: the output folder the user asked for.
        path: the staging folder to write into, ``.<name>.<pid>.tmp`` beside ``target``.
    """

    def __init__(self, target: os.PathLike | str, *, flag: str = "--out"):
        self.target = pathlib.Path(target)
        self.path = self.target.with_name(f".{self.target.name}.{os.getpid()}.tmp")
        self._committed = False
        try:
            self.target.parent.mkdir(parents=True, exist_ok=True)
            if self.path.exists():
                shutil.rmtree(self.path)
            self.path.mkdir()
        except OSError as err:
            reason = err.strerror or str(err)
            raise CliError(f"{flag} {self.target}: cannot write there ({reason})") from None

    def commit(self) -> pathlib.Path:
        """Put the staged files in place of ``target``; returns ``target``."""
        old = self.target.with_name(f".{self.target.name}.{os.getpid()}.old")
        if self.target.exists():
            os.replace(self.target, old)
        os.replace(self.path, self.target)
        self._committed = True
        shutil.rmtree(old, ignore_errors=True)
        return self.target

    def discard(self) -> None:
        """Delete the staging folder (nothing of this run remains)."""
        if not self._committed:
            shutil.rmtree(self.path, ignore_errors=True)

    def __enter__(self) -> OutputStage:
        # A SIGTERM (kill, a job scheduler's stop) ends a Python process without running
        # __exit__, which left the staging folder behind; while the stage is open it
        # raises SystemExit instead, so the stage goes as it does on Ctrl-C or an error.
        self._old_sigterm = None  # None: this stage installed no handler
        if threading.current_thread() is threading.main_thread():
            previous = signal.signal(signal.SIGTERM, _exit_on_signal)
            # signal() gives None for a handler not set from Python: the default then.
            self._old_sigterm = signal.SIG_DFL if previous is None else previous
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.discard()
        finally:
            if self._old_sigterm is not None:
                signal.signal(signal.SIGTERM, self._old_sigterm)


def _exit_on_signal(signum, frame) -> None:
    raise SystemExit(128 + signum)


__all__: Sequence[str] = [
    "EXIT_USAGE",
    "ArgumentParser",
    "CliError",
    "OutputStage",
    "add_arch_argument",
    "as_finite_vec3",
    "as_points",
    "as_positive",
    "check_output_dir",
    "fail",
    "float_range",
    "int_range",
    "point3",
    "positive_float",
    "require",
]
