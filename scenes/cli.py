"""The flags every command line shares, declared once (one error line, exit 2).

``python -m scenes.build`` / ``scenes.retrieve`` and the ``affordance`` command lines take
the same scene, ``--seed``, ``--garments``, ``--resolution``, ``--categories``,
``--num-points``, ``--arch`` and ``--out``, with the same names, types, defaults and
checks: each is declared here once (``add_*_argument``), its limits come from
:mod:`scenes.config` and its default from the caller's config dataclass. Every check runs
while parsing or right after, before Taichi starts, so a bad argument never costs a
simulation.

The scene is a positional argument or ``--scene`` alike (``scenes.build washer`` and
``affordance.collect --scene washer`` both work with every command).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from scenes.config import (
    GARMENT_COUNT_RANGE,
    MIN_OBSERVATION_POINTS,
    OBSERVATION_POINTS,
    RESOLUTION_RANGE_M,
    RESOLUTION_SCALE_RANGE,
)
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
ALL_SCENES = "all"
"""The scene name that stands for every registered scene (where a command takes several)."""

__all__ = [
    "ALL_SCENES",
    "DEFAULT_SEED",
    "GARMENT_COUNT_RANGE",
    "OBSERVATION_POINTS",
    "RESOLUTION_RANGE_M",
    "RESOLUTION_SCALE_RANGE",
    "CliError",
    "CommandParser",
    "OutputStage",
    "add_arch_argument",
    "add_categories_argument",
    "add_garments_argument",
    "add_num_points_argument",
    "add_out_argument",
    "add_resolution_argument",
    "add_scene_argument",
    "add_seed_argument",
    "category_list",
    "check_scene",
    "field_default",
    "parse_command_line",
    "fail",
    "prepare_output",
    "scene_parser",
]

_SCENE_POSITIONAL = "_scene_positional"


def field_default(cls: type, name: str) -> Any:
    """The default of field ``name`` of dataclass ``cls`` (so a flag never restates it)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:
                return f.default_factory()
            raise ValueError(f"{cls.__name__}.{name} has no default")
    raise ValueError(f"{cls.__name__} has no field {name!r}")


class CommandParser(ArgumentParser):
    """:class:`~taichi_garment.validation.ArgumentParser` that merges the positional scene
    and ``--scene`` (see :func:`add_scene_argument`) into ``args.scene``."""

    _scene_spec: dict[str, Any] | None = None

    def parse_known_args(self, args=None, namespace=None):
        ns, rest = super().parse_known_args(args, namespace)
        spec = self._scene_spec
        if spec is None or not hasattr(ns, _SCENE_POSITIONAL):
            return ns, rest
        positional = getattr(ns, _SCENE_POSITIONAL)
        delattr(ns, _SCENE_POSITIONAL)
        if spec["multiple"]:
            merged = list(ns.scene or []) + list(positional or [])
            ns.scene = merged or None
        elif positional is not None:
            if ns.scene is not None and ns.scene != positional:
                self.error(f"scene given twice ({positional!r} and --scene {ns.scene!r})")
            ns.scene = positional
        if ns.scene is None and spec["required"]:
            from scenes.config import scene_names

            self.error(f"give a scene (one of: {', '.join(scene_names())}), "
                       "as the first argument or with --scene")
        if ns.scene is None and spec["default"] is not None:
            ns.scene = spec["default"]
        return ns, rest


def _scene_type(allow_all: bool):
    def parse(text: str) -> str:
        from scenes.config import scene_names

        name = text.strip().lower()
        names = scene_names()
        if name in names or (allow_all and name == ALL_SCENES):
            return name
        extra = f", {ALL_SCENES}" if allow_all else ""
        raise argparse.ArgumentTypeError(
            f"unknown scene {text!r}; valid scenes: {', '.join(names)}{extra}")

    return parse


def add_scene_argument(parser: argparse.ArgumentParser, *, multiple: bool = False,
                       required: bool = True, default: Any = None,
                       help: str | None = None) -> None:
    """The scene, as the first positional argument or ``--scene`` (same check either way:
    a name of :func:`scenes.config.scene_names`). ``multiple``: one or more names, ``all``
    for every scene. ``parser`` must be a :class:`CommandParser`."""
    from scenes.config import scene_names

    if not isinstance(parser, CommandParser):
        raise TypeError("add_scene_argument needs a CommandParser")
    parser._scene_spec = {"multiple": multiple, "required": required, "default": default}
    kind = _scene_type(allow_all=multiple)
    names = ", ".join(scene_names()) + (f" or {ALL_SCENES}" if multiple else "")
    text = help or (f"scene{'s' if multiple else ''}: {names}")
    parser.add_argument(_SCENE_POSITIONAL, metavar="scene", nargs="*" if multiple else "?",
                        type=kind, default=None, help=text)
    parser.add_argument("--scene", type=kind, nargs="+" if multiple else None, default=None,
                        help="the same as the positional scene")


def add_seed_argument(parser: argparse.ArgumentParser, *, default: int = DEFAULT_SEED,
                      hi: int | None = None, help: str | None = None) -> None:
    """``--seed``: an integer >= 0 (``<= hi`` when given)."""
    parser.add_argument(
        "--seed", type=int_range(0, hi), default=default,
        help=help or f"seed >= 0, same seed same piles (default {default})")


def add_garments_argument(parser: argparse.ArgumentParser) -> None:
    """``--garments``: garments per pile, in :data:`GARMENT_COUNT_RANGE` (default: the
    scene's own range)."""
    lo, hi = GARMENT_COUNT_RANGE
    parser.add_argument(
        "--garments", type=int_range(lo, hi), default=None,
        help=f"number of garments per pile, {lo}-{hi} (default: drawn from the scene's range)")


def add_resolution_argument(parser: argparse.ArgumentParser) -> None:
    """``--resolution``: garment edge length (m) in :data:`RESOLUTION_RANGE_M`, or
    ``--resolution-scale``: a multiple of each category's default edge length in
    :data:`RESOLUTION_SCALE_RANGE` (one or the other; both None when not given)."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--resolution", type=float_range(*RESOLUTION_RANGE_M, "m"), default=None,
        help="garment edge length, m, in [{:g}, {:g}] (default: per category)".format(
            *RESOLUTION_RANGE_M))
    group.add_argument(
        "--resolution-scale", type=float_range(*RESOLUTION_SCALE_RANGE, "x"), default=None,
        help="each category's default edge length times this, in [{:g}, {:g}] (default: "
             "the scene's)".format(*RESOLUTION_SCALE_RANGE))


def category_list(text: str) -> list[str]:
    """argparse ``type=``: comma-separated garment categories, each checked."""
    from taichi_garment.garments import GarmentCategory

    out = []
    for part in text.split(","):
        if not part.strip():
            continue
        try:
            out.append(GarmentCategory.parse(part.strip()).value)
        except ValueError:
            valid = ", ".join(c.value for c in GarmentCategory)
            raise argparse.ArgumentTypeError(
                f"unknown category {part.strip()!r}; valid: {valid}") from None
    if not out:
        raise argparse.ArgumentTypeError(f"must name at least one category, got {text!r}")
    return out


class _CategoriesAction(argparse.Action):
    """Collect the categories of every ``--categories`` word (each a comma list), in order
    and without repeats."""

    def __call__(self, parser, namespace, values, option_string=None):
        old = getattr(namespace, self.dest, None) or []
        words = [c for value in values for c in value]
        setattr(namespace, self.dest, list(dict.fromkeys([*old, *words])))


def add_categories_argument(parser: argparse.ArgumentParser, *,
                            help: str | None = None) -> None:
    """``--categories``: garment categories, comma- or space-separated (``tshirt,scarf``
    and ``tshirt scarf`` alike); None when not given."""
    parser.add_argument(
        "--categories", type=category_list, nargs="+", action=_CategoriesAction, default=None,
        metavar="CATEGORY",
        help=help or "garment categories to draw from, e.g. tshirt,scarf (default: all)")


def add_num_points_argument(parser: argparse.ArgumentParser, *,
                            default: int = OBSERVATION_POINTS) -> None:
    """``--num-points``: observation size N, >= :data:`MIN_OBSERVATION_POINTS`."""
    parser.add_argument(
        "--num-points", type=int_range(MIN_OBSERVATION_POINTS), default=default,
        help=f"points of an observed cloud, >= {MIN_OBSERVATION_POINTS} (default {default})")


def add_out_argument(parser: argparse.ArgumentParser, *, required: bool = False,
                     default: Path | str | None = None, help: str = "output folder") -> None:
    """``--out``: the output folder (a :class:`~pathlib.Path`)."""
    if default is not None:
        help = f"{help} (default {default})"
    parser.add_argument("--out", type=Path, required=required,
                        default=None if default is None else Path(default), help=help)


def scene_parser(prog: str, description: str) -> argparse.ArgumentParser:
    """A parser with the scene, --seed, --garments, --resolution, --out and --arch."""
    p = CommandParser(prog=prog, description=description)
    add_scene_argument(p)
    add_seed_argument(p, help=f"pile seed >= 0, same seed same pile (default {DEFAULT_SEED})")
    add_garments_argument(p)
    add_resolution_argument(p)
    add_out_argument(p)
    add_arch_argument(p)
    return p


def check_scene(args) -> None:
    """Raise :class:`CliError` for an unknown scene (the registry lists the valid ones)."""
    from scenes.config import scene_names

    names = scene_names()
    scenes: Sequence[str] = args.scene if isinstance(args.scene, list) else [args.scene]
    for scene in scenes:
        if scene not in names:
            raise CliError(f"unknown scene {scene!r}; valid scenes: {', '.join(names)}")


def prepare_output(out: Path, *, marker: str) -> OutputStage:
    """Check ``out`` and create its :class:`OutputStage` (CliError if either fails)."""
    return OutputStage(check_output_dir(out, marker=marker))


def parse_command_line(parser: argparse.ArgumentParser, argv: Sequence[str] | None
                       ) -> tuple[argparse.Namespace | None, int]:
    """``(args, 0)``, or ``(None, status)`` where argparse stopped (an error line already
    printed, status 2; ``--help``, status 0): lets ``main`` return the status in-process."""
    try:
        return parser.parse_args(argv), 0
    except SystemExit as stop:
        return None, int(stop.code or 0)
