"""Progress of long work on stderr: bars with a total and an ETA, and a note before the
first kernel compilation (which takes tens of seconds and would otherwise look like a hang).

Command lines own the output; library code takes a callback and reports to it.
"""

from __future__ import annotations

import os
import sys

COMPILE_NOTE = "compiling kernels (first run, ~40 s on a CPU; cached for later runs)..."


def bar(
    desc: str,
    *,
    total: float | None = None,
    unit: str = "it",
    decimals: int = 0,
    leave: bool = False,
):
    """A tqdm bar on stderr: ``desc``, done/total in ``unit`` (``decimals`` digits after
    the point, for a fractional unit such as simulated seconds), elapsed time and ETA.

    ``total`` may be changed later through ``bar.total`` (then ``bar.refresh()``).
    """
    from tqdm import tqdm

    counts = f"{{n:.{decimals}f}}/{{total:.{decimals}f}}" if decimals else "{n_fmt}/{total_fmt}"
    return tqdm(
        desc=desc,
        total=total,
        unit=unit,
        leave=leave,
        file=sys.stderr,
        dynamic_ncols=True,
        mininterval=0.5,
        bar_format=f"{{desc}}: {{percentage:3.0f}}%|{{bar}}| {counts} {{unit}} "
        "[{elapsed}<{remaining}]{postfix}"
        if total is not None
        else None,
    )


def kernels_cached() -> bool:
    """Whether Taichi's offline cache holds compiled kernels (call after ``init``); False
    when the cache is off or empty, i.e. this run compiles every kernel it launches. True
    before ``init`` (nothing will compile yet)."""
    import taichi as ti

    from taichi_garment.runtime import is_initialized

    if not is_initialized():
        return True
    cfg = ti.lang.impl.current_cfg()
    if not getattr(cfg, "offline_cache", False):
        return False
    folder = getattr(cfg, "offline_cache_file_path", "")
    try:
        return any(name.endswith(".tic") for name in os.listdir(folder))
    except OSError:
        return False


def note_first_compile(stream=None) -> bool:
    """Print :data:`COMPILE_NOTE` on ``stream`` (stderr) when no kernel is cached yet;
    return whether it was printed."""
    if kernels_cached():
        return False
    print(COMPILE_NOTE, file=stream or sys.stderr, flush=True)
    return True


__all__ = ["COMPILE_NOTE", "bar", "kernels_cached", "note_first_compile"]
