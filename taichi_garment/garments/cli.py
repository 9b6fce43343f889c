"""``python -m taichi_garment.garments``: contact sheet of all categories, .obj per garment.

Writes ``<out>/<name>.obj`` (rest shape), ``<out>/contact_sheet.png`` (rows: categories;
per seed the flat garment seen from above and, unless ``--no-sim``, the same garment after
a drop over a ball on the floor, draped) and ``<out>/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time
from collections.abc import Sequence

import numpy as np

from taichi_garment.garments.generate import (
    MAX_RESOLUTION,
    MIN_RESOLUTION,
    default_resolution,
    make_garment,
)
from taichi_garment.garments.mesh import GarmentMesh
from taichi_garment.garments.patterns import GarmentCategory, all_specs
from taichi_garment.validation import (
    ArgumentParser,
    CliError,
    OutputStage,
    add_arch_argument,
    check_output_dir,
    fail,
    int_range,
    positive_float,
)

DEFAULT_OUT = pathlib.Path("renders/garments")
_SUMMARY = "summary.json"  # also marks a folder as an earlier output of this command
_SHEET = "contact_sheet.png"
DROP_STAND = 0.35
"""The contact sheet's drops land over a ball this many times the garment's half-extent
in radius (:func:`~taichi_garment.garments.drop.stand_for`), so the dropped column shows
the garment draped, not lying as flat as the flat column."""

_PALETTE = (
    "#4C72B0",
    "#DD8452",
    "#55A868",
    "#C44E52",
    "#8172B3",
    "#937860",
    "#DA8BC3",
    "#8C8C8C",
    "#CCB974",
    "#64B5CD",
)


def _draw(ax, mesh: GarmentMesh, positions: np.ndarray, title: str, ball=None) -> None:
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import to_rgb
    from matplotlib.patches import Circle

    x = np.asarray(positions, dtype=np.float64)
    tri = mesh.triangles
    a, b, c = x[tri[:, 0]], x[tri[:, 1]], x[tri[:, 2]]
    n = np.cross(b - a, c - a)
    nz = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-30)
    # Painter's algorithm for a top-down view: draw low triangles first.
    order = np.argsort(a[:, 2] + b[:, 2] + c[:, 2])
    nreg = max(1, len(mesh.panel_names) // 2) if mesh.pattern_xy is not None else 1
    region = mesh.panels % nreg
    base = np.array([to_rgb(_PALETTE[r % len(_PALETTE)]) for r in range(nreg)])[region]
    colour = np.clip(base * (0.45 + 0.55 * nz)[:, None], 0, 1)
    polys = np.stack([a, b, c], axis=1)[order, :, :2]
    if ball is not None:  # (x, y, z, radius) m: what the garment was dropped over
        ax.add_patch(Circle(ball[:2], ball[3], facecolor="0.8", edgecolor="0.5", lw=0.5))
    ax.add_collection(PolyCollection(polys, facecolors=colour[order], edgecolors="none"))
    lo, hi = x[:, :2].min(axis=0), x[:, :2].max(axis=0)
    if ball is not None:
        lo = np.minimum(lo, np.asarray(ball[:2]) - ball[3])
        hi = np.maximum(hi, np.asarray(ball[:2]) + ball[3])
    pad = 0.05 * float(np.max(hi - lo))
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)
    ax.set_title(title, fontsize=7)


def render_contact_sheet(
    meshes: Sequence[GarmentMesh],
    path: str | pathlib.Path,
    *,
    dropped: Sequence[np.ndarray] | None = None,
    stands: Sequence[tuple[float, float, float, float]] | None = None,
    seeds_per_row: int = 3,
    sim_seconds: float = 2.0,
    dpi: int = 110,
) -> pathlib.Path:
    """PNG grid, one row per category: each seed flat (top-down) and, if given, dropped.

    Args:
        meshes: garments in row-major order (``seeds_per_row`` per category).
        path: output .png.
        dropped: per mesh, (V, 3) positions after the drop, m (or None for flat only).
        stands: per mesh, the ball (x, y, z, radius) m it was dropped over, drawn under it.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    per = 2 if dropped is not None else 1
    rows = -(-len(meshes) // seeds_per_row)
    cols = seeds_per_row * per
    fig = Figure(figsize=(1.9 * cols, 1.9 * rows))
    FigureCanvasAgg(fig)
    for k, mesh in enumerate(meshes):
        r, s = divmod(k, seeds_per_row)
        ax = fig.add_subplot(rows, cols, r * cols + s * per + 1)
        lo, hi = mesh.bounds
        size = f"{hi[0] - lo[0]:.2f}x{hi[1] - lo[1]:.2f} m"
        _draw(ax, mesh, mesh.vertices, f"{mesh.name}\n{mesh.num_particles} p, {size}")
        if dropped is not None:
            ax = fig.add_subplot(rows, cols, r * cols + s * per + 2)
            ball = None if stands is None else stands[k]
            how = "drop" if ball is None else "drop over a ball"
            _draw(ax, mesh, dropped[k], f"after {sim_seconds:g} s {how}", ball)
    fig.tight_layout()
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def _list(seeds: int) -> None:
    from taichi_garment.garments.materials import material_for

    print(
        f"{'category':<11}{'size axis':>10}{'size range m':>15}{'res m':>8}"
        f"{'particles':>16}{'kg/m^2':>8}  openings"
    )
    for sp in all_specs():
        counts = [make_garment(sp.category, seed=s).num_particles for s in range(seeds)]
        rng = f"{sp.size_range[0]:.2f}-{sp.size_range[1]:.2f}"
        axis = "xy"[sp.size_axis]
        print(
            f"{sp.category.value:<11}{axis:>10}{rng:>15}{sp.default_resolution:>8.4f}"
            f"{min(counts):>8}-{max(counts):<7}{material_for(sp.category).density:>8.2f}  "
            f"{', '.join(sp.openings) or '(none: closed two-layer strip)'}"
        )
    print(f"(particle range over seeds 0-{seeds - 1} at the default resolution)")


def _category_list(text: str) -> list[GarmentCategory]:
    """argparse ``type=``: comma-separated category names."""
    try:
        cats = [GarmentCategory.parse(c) for c in text.split(",") if c.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"must be comma-separated categories: {exc}") from None
    if not cats:
        raise argparse.ArgumentTypeError("must name at least one category")
    return cats


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="python -m taichi_garment.garments",
        description="Generate the nine garment categories, write one .obj per garment and a "
        "contact sheet (flat, and after a drop onto the floor).",
    )
    parser.add_argument(
        "--out",
        type=pathlib.Path,
        default=DEFAULT_OUT,
        help=f"output folder (default: {DEFAULT_OUT}); replaced as a whole once all is written",
    )
    parser.add_argument(
        "--seeds", type=int_range(1), default=3, help="seeds per category, >= 1 (default 3)"
    )
    parser.add_argument(
        "--categories",
        type=_category_list,
        default=list(GarmentCategory),
        help="comma-separated categories (default: all)",
    )
    parser.add_argument(
        "--resolution-scale",
        type=positive_float(""),
        default=1.0,
        help="multiply each category's default edge length (default 1)",
    )
    parser.add_argument(
        "--seconds", type=positive_float("s"), default=2.0, help="drop duration, s (default 2)"
    )
    parser.add_argument("--no-sim", action="store_true", help="skip the drop simulation")
    add_arch_argument(parser)
    parser.add_argument(
        "--list",
        action="store_true",
        help="print categories, default sizes and particle counts, then exit",
    )
    args = parser.parse_args(argv)
    if args.list:
        _list(args.seeds)
        return 0
    for cat in args.categories:
        h = default_resolution(cat) * args.resolution_scale
        if not MIN_RESOLUTION <= h <= MAX_RESOLUTION:
            return fail(
                f"--resolution-scale {args.resolution_scale:g} gives {cat.value} an edge length"
                f" of {h:g} m, outside [{MIN_RESOLUTION:g}, {MAX_RESOLUTION:g}] m"
            )
    try:
        stage = OutputStage(check_output_dir(args.out, marker=_SUMMARY))
    except CliError as err:
        return fail(str(err))
    with stage:
        return _generate(args, stage)


def _generate(args, stage: OutputStage) -> int:
    from tqdm import tqdm

    meshes = []
    jobs = [(c, s) for c in args.categories for s in range(args.seeds)]
    for cat, seed in tqdm(jobs, desc="generate", unit="garment"):
        h = default_resolution(cat) * args.resolution_scale
        try:
            mesh = make_garment(cat, seed=seed, resolution=h)
        except ValueError as err:  # e.g. a resolution scale that gives no valid mesh
            return fail(str(err))
        mesh.export(stage.path / f"{mesh.name}.obj")
        meshes.append(mesh)
    dropped, results, stands = None, None, None
    if not args.no_sim:
        import taichi_garment as tg
        from taichi_garment.garments.drop import drop_on_floor
        from taichi_garment.progress import note_first_compile

        tg.ensure_init(args.arch)
        note_first_compile()
        t0 = time.perf_counter()
        results = drop_on_floor(
            meshes, seconds=args.seconds, arch=args.arch, progress=True, stand=DROP_STAND
        )
        dropped = [r.positions for r in results]
        stands = [r.stand for r in results]
        print(
            f"drop: {sum(m.num_particles for m in meshes)} particles, {args.seconds:g} s "
            f"simulated in {time.perf_counter() - t0:.1f} s wall",
            file=sys.stderr,
        )
    render_contact_sheet(
        meshes,
        stage.path / _SHEET,
        dropped=dropped,
        stands=stands,
        seeds_per_row=args.seeds,
        sim_seconds=args.seconds,
    )
    summary = []
    for k, m in enumerate(meshes):
        row = {
            "name": m.name,
            "particles": m.num_particles,
            "triangles": m.num_triangles,
            "extent_m": [round(float(e), 4) for e in m.extent],
            "openings": list(m.loop_names),
            "obj": str(args.out / f"{m.name}.obj"),
        }
        if results is not None:
            r = results[k]
            row.update(
                final_stretch=round(r.final_stretch, 4),
                peak_stretch=round(r.peak_stretch, 4),
                max_speed=round(r.max_speed, 4),
            )
        summary.append(row)
    (stage.path / _SUMMARY).write_text(json.dumps(summary, indent=1))
    out = stage.commit()
    for row in summary:
        extra = ""
        if "final_stretch" in row:
            extra = (
                f", settled stretch {100 * row['final_stretch']:.1f} %, "
                f"speed {row['max_speed']:.3f} m/s"
            )
        print(f"{row['name']:<18} {row['particles']:>5} particles{extra}")
    print(f"wrote {len(meshes)} .obj, {out / _SHEET} and {out / _SUMMARY}")
    return 0
