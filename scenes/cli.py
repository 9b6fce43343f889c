"""The flags every scene command line shares, declared once (one error line, exit 2).

``python -m scenes.build`` and ``python -m scenes.retrieve`` take the same scene, ``--seed``,
``--garments``, ``--resolution``, ``--arch`` and ``--out``, with the same types, defaults
and checks. Every check runs while parsing or right after, before Taichi starts, so a bad
argument never costs a simulation.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from taichi_garment.validation import (
    ArgumentParser,
    CliError,
    OutputStage,
    add_arch_argument,
    check_output_dir,
    fail,
    float_range,
    int_range,
)

DEFAULT_SEED = 0
"""Pile seed when none is given (the README's examples)."""
GARMENT_COUNT_RANGE = (1, 9)
"""Garments a pile may hold: the limit of ``SceneConfig.num_garments`` and ``build_pile``."""
RESOLUTION_RANGE_M = (0.005, 0.2)
"""Garment edge lengths (m) a scene accepts: finer takes hours, coarser is not cloth."""

__all__ = [
    "DEFAULT_SEED",
    "GARMENT_COUNT_RANGE",
    "RESOLUTION_RANGE_M",
    "CliError",
    "OutputStage",
    "check_scene",
    "fail",
    "prepare_output",
    "scene_parser",
]


def scene_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser with the scene, --seed, --garments, --resolution, --out and --arch."""
    from scenes.config import scene_names

    lo, hi = GARMENT_COUNT_RANGE
    p = ArgumentParser(prog=prog, description=description)
    p.add_argument("scene", help=f"one of: {', '.join(scene_names())}")
    p.add_argument(
        "--seed",
        type=int_range(0),
        default=DEFAULT_SEED,
        help=f"pile seed >= 0, same seed same pile (default {DEFAULT_SEED})",
    )
    p.add_argument(
        "--garments",
        type=int_range(lo, hi),
        default=None,
        help=f"number of garments, {lo}-{hi} (default: drawn from the scene's range)",
    )
    p.add_argument(
        "--resolution",
        type=float_range(*RESOLUTION_RANGE_M, "m"),
        default=None,
        help="garment edge length, m, in [{:g}, {:g}] (default: per category)".format(
            *RESOLUTION_RANGE_M
        ),
    )
    p.add_argument("--out", type=Path, default=None, help="output folder")
    add_arch_argument(p)
    return p


def check_scene(args) -> None:
    """Raise :class:`CliError` for an unknown scene (the registry lists the valid ones)."""
    from scenes.config import scene_names

    names = scene_names()
    if args.scene not in names:
        raise CliError(f"unknown scene {args.scene!r}; valid scenes: {', '.join(names)}")


def prepare_output(out: Path, *, marker: str) -> OutputStage:
    """Check ``out`` and create its :class:`OutputStage` (CliError if either fails)."""
    return OutputStage(check_output_dir(out, marker=marker))
