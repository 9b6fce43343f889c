"""Arguments and checks shared by the scene CLIs (one error line, exit code 2)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def scene_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser with the scene, --seed, --garments, --resolution, --out and --arch."""
    from scenes.config import scene_names

    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("scene", help=f"one of: {', '.join(scene_names())}")
    p.add_argument("--seed", type=int, default=0, help="pile seed (same seed, same pile)")
    p.add_argument("--garments", type=str, default=None, help="number of garments, 1-9")
    p.add_argument("--resolution", type=float, default=None, help="garment edge length (m)")
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.add_argument("--arch", default="auto", help="auto | cpu | gpu | cuda | vulkan | metal")
    return p


def fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def check_scene_args(args) -> tuple[str | None, int | None]:
    """(error message or None, number of garments or None) for the shared arguments."""
    from scenes.config import scene_names

    names = scene_names()
    if args.scene not in names:
        return f"unknown scene {args.scene!r}; valid scenes: {', '.join(names)}", None
    num = None
    if args.garments is not None:
        try:
            num = int(args.garments)
        except ValueError:
            return f"--garments must be an integer in [1, 9], got {args.garments!r}", None
        if not 1 <= num <= 9:
            return f"--garments must be an integer in [1, 9], got {num}", None
    if args.resolution is not None and not 0.005 <= args.resolution <= 0.2:
        return "--resolution must be in [0.005, 0.2] m", None
    return None, num
