"""Build a garment pile in a scene, settle it, and write what a researcher inspects.

    python -m scenes.build washer [--seed 0] [--garments 5] [--out DIR] [--usda]

Writes into DIR (default renders/<scene>-<seed>/; the files are staged beside it and
replace an older run's folder only once all are written): scene.usd (or .usda) with the
fixture, every garment time-sampled over the settling in the scene's frame, the scene
camera and the observed point cloud (a Points prim with per-point garment ids); for the
washer, loading.usd with the loading phase in the upright drum; pointcloud.npz; rgb.png,
depth.png, pointcloud.png from the scene camera; summary.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from taichi_garment.atomic import atomic_write, atomic_write_text

FPS = 60.0
"""USD time codes per second: time code = frame number of the simulation (1/60 s)."""


def subsample(recording, max_frames: int = 0):
    """(frames, times, enabled) of a :class:`scenes.pile.Recording`, at most
    ``max_frames`` evenly spread samples (0: all), the first and last always kept."""
    frames, times, enabled = recording.frames, recording.times, recording.enabled
    if max_frames and len(frames) > max_frames:
        pick = np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(int))
        return [frames[i] for i in pick], [times[i] for i in pick], [enabled[i] for i in pick]
    return list(frames), list(times), list(enabled)


def scene_stage(
    path: Path,
    pile,
    *,
    frames,
    times,
    enabled=None,
    fixture=None,
    camera=None,
    colors=None,
):
    """A :class:`taichi_garment.usd.StageWriter` (not saved yet) with the fixture meshes
    (default ``pile.fixture``), every garment time-sampled at ``times`` s from ``frames``
    (each (N,3) m, all particles) and the camera, if given.

    ``enabled`` ((G,) bool per frame, default all True) hides a garment that is not in the
    simulation yet: its mesh is invisible at those samples and its parked positions are
    not written.
    """
    from taichi_garment.usd import StageWriter

    writer = StageWriter(path, fps=FPS)
    for name, v, f in (fixture or pile.fixture).meshes():
        writer.add_static_mesh(name, v, f)
    offsets = pile.model.particle_offsets
    codes = [round(t * FPS) for t in times]
    if enabled is None:
        enabled = [np.ones(pile.num_garments, dtype=bool)] * len(frames)
    for g, mesh in enumerate(pile.garments):
        name = f"g{g}_{mesh.category.value}"
        part = slice(int(offsets[g]), int(offsets[g + 1]))
        shown = [bool(e[g]) for e in enabled]
        extra = {} if colors is None else {"color": tuple(colors[g])}
        if not any(shown):  # never in this recording: a valid, hidden mesh
            extra["rest_points"] = frames[0][part]
        writer.add_garment(
            name, np.asarray(mesh.triangles), num_vertices=part.stop - part.start, **extra
        )
        before = None
        for frame, code, on in zip(frames, codes, shown):
            if on != before:
                writer.set_visible(name, on, code)
                before = on
            if on:
                writer.set_points(name, frame[part], code)
    writer.set_time_range(codes[0], codes[-1])
    if camera is not None:
        writer.add_camera("scene_camera", camera)
    return writer


def add_observation(writer, points, garment_ids, *, colors, scores=None) -> str:
    """The observed cloud as ``/World/Observations/point_cloud``: per-point ``garment_id``
    and, where a model scored the points, ``affordance``; coloured by score where given
    (viridis, 0-1), else by garment (``colors`` (G,3))."""
    ids = np.asarray(garment_ids)
    if scores is None:
        shown = np.asarray(colors)[ids % len(colors)]
    else:
        from matplotlib import colormaps

        shown = colormaps["viridis"](np.clip(np.asarray(scores, np.float64), 0, 1))[:, :3]
    return writer.add_points("point_cloud", points, garment_ids=ids, scores=scores, colors=shown)


def pile_depth_range(depth: np.ndarray, labels: np.ndarray) -> tuple[float, float]:
    """(lo, hi) m of the colour scale of a depth image: the depths of garment pixels
    (labels >= 0) with 5 % margins, so the pile's relief shows (the floor and the
    fixture, metres away, saturate at the ends); every finite pixel when no garment is
    in view."""
    d = np.asarray(depth, dtype=np.float64)
    finite = np.isfinite(d)
    pick = finite & (np.asarray(labels) >= 0)
    if not pick.any():
        pick = finite
    if not pick.any():
        return 0.0, 1.0
    lo, hi = float(d[pick].min()), float(d[pick].max())
    pad = max(0.05 * (hi - lo), 0.005)
    return lo - pad, hi + pad


def write_outputs(pile, out: Path, *, usda: bool = False, max_frames: int = 0, scores=None) -> dict:
    """Write USD, point cloud, PNGs and summary for a built pile; return the summary.

    ``scene.usd`` holds the settle in the scene's own frame, the camera and the observed
    cloud (``/World/Observations/point_cloud`` with per-point garment ids); ``scores``
    (4096,) float, a model's affordance per observed point, go into it as the
    ``affordance`` primvar. A scene with a loading pose (the washer) also gets
    ``loading.usd``: the loading phase in its own frame, with the upright drum.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scenes.observe import observation_cloud, render_scene
    from taichi_garment.diagnostics import model_crossings
    from taichi_garment.viz import garment_colors, save_png, shade

    out.mkdir(parents=True, exist_ok=True)
    cfg = pile.config
    camera = cfg.camera.camera()
    model = pile.model
    x = pile.positions()
    render = render_scene(camera, pile.fixture, model, x)
    cloud = observation_cloud(render, seed=pile.seed)
    colors = garment_colors(pile.num_garments)

    # USD: fixture, garments with their motion, camera, the observation.
    ext = ".usda" if usda else ".usd"
    usd_path = out / f"scene{ext}"
    frames, times, enabled = subsample(pile.recording, max_frames)
    writer = scene_stage(
        usd_path, pile, frames=frames, times=times, enabled=enabled, camera=camera, colors=colors
    )
    add_observation(writer, cloud.points, cloud.garment_ids, colors=colors, scores=scores)
    writer.save()
    written = [usd_path]
    loading_frames = 0
    if pile.loading is not None:
        lf, lt, le = subsample(pile.loading, max_frames)
        loading_path = out / f"loading{ext}"
        scene_stage(
            loading_path, pile, frames=lf, times=lt, enabled=le, fixture=pile.loading.fixture,
            colors=colors,
        ).save()  # fmt: skip
        written.append(loading_path)
        loading_frames = len(lf)

    intr = camera.intrinsics
    arrays = dict(
        points=cloud.points,
        garment_ids=cloud.garment_ids,
        num_visible=np.int64(cloud.num_visible),
        padded=np.bool_(cloud.padded),
        depth=render.depth.astype(np.float32),
        labels=render.labels,
        intrinsics=intr.matrix.astype(np.float64),
        camera_to_world=np.asarray(camera.extrinsics, dtype=np.float64),
        categories=np.array([m.category.value for m in pile.garments]),
    )
    atomic_write(out / "pointcloud.npz", lambda f: np.savez_compressed(f, **arrays))
    save_png(out / "rgb.png", shade(render, colors))
    depth = render.depth.copy()
    finite = np.isfinite(depth)
    lo, hi = pile_depth_range(depth, render.labels)
    garment = finite & (render.labels >= 0)
    fig, ax = plt.subplots(figsize=(6, 5))
    # Fixture and floor in grey (their own scale), the garments in colour on the pile's.
    ax.imshow(np.where(finite & ~garment, depth, np.nan), cmap="gray_r", alpha=0.6)
    im = ax.imshow(np.where(garment, depth, np.nan), cmap="viridis", vmin=lo, vmax=hi)
    fig.colorbar(im, ax=ax, label="garment depth (m)", extend="both")
    ax.set_title(f"depth: garments in colour, {lo:.2f}-{hi:.2f} m; fixture grey", fontsize=9)
    ax.set_axis_off()
    fig.savefig(out / "depth.png", dpi=100, bbox_inches="tight")
    plt.close(fig)
    fig = plt.figure(figsize=(6, 6))
    ax = fig.add_subplot(projection="3d")
    p = cloud.points
    if len(p):
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=1, c=colors[cloud.garment_ids % len(colors)])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(f"{cfg.name} seed {pile.seed}: {len(p)} points")
    fig.savefig(out / "pointcloud.png", dpi=100, bbox_inches="tight")
    plt.close(fig)

    offsets = model.particle_offsets
    # Edges piercing triangles: 0 means no garment went through another or itself.
    crossings = model_crossings(model, pile.positions(), pile.control.garment_enabled)
    summary = dict(
        scene=cfg.name,
        seed=pile.seed,
        garments=[
            dict(name=m.name, category=m.category.value, particles=int(offsets[g + 1] - offsets[g]))
            for g, m in enumerate(pile.garments)
        ],
        particles=int(model.num_particles),
        settle_time_s=round(float(pile.sim_time), 3),
        build_wall_s=round(float(pile.wall_time), 2),
        attempts=int(pile.attempts),
        crossing_edges=crossings.count,
        crossing_edges_between_garments=crossings.between_garments,
        neighbor_builds=int(pile.solver.neighbor_builds),
        dropped_contact_candidates=pile.solver.neighbor_overflow(),
        visible_garment_points=int(cloud.num_visible),
        point_cloud_padded=bool(cloud.padded),
        usd_frames=len(frames),
        loading_usd_frames=loading_frames,
        files=sorted(
            str(p.name)
            for p in [
                *written,
                out / "pointcloud.npz",
                out / "rgb.png",
                out / "depth.png",
                out / "pointcloud.png",
                out / "summary.json",
            ]
        ),
    )
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2))
    return summary


def main(argv=None) -> int:
    from scenes.cli import CliError, check_scene, fail, prepare_output, scene_parser
    from taichi_garment.validation import int_range

    p = scene_parser(
        "python -m scenes.build",
        "Build and settle a garment pile, write USD, point cloud and renders.",
    )
    p.add_argument("--usda", action="store_true", help="write text .usda instead of .usd")
    p.add_argument(
        "--frames", type=int_range(2), default=120, help="max time samples in the USD (>= 2)"
    )
    args = p.parse_args(argv)
    out = args.out or Path("renders") / f"{args.scene}-{args.seed}"
    try:
        check_scene(args)
        # Created now, so an unwritable --out fails before the minutes of settling.
        stage = prepare_output(out, marker="summary.json")
    except CliError as err:
        return fail(str(err))
    with stage:
        return _build(args, stage)


def pile_progress(desc: str):
    """A bar over a pile's stages (drops and final settle) with a total and an ETA, and
    the ``progress(line, done, total)`` callback that :func:`scenes.pile.build_pile`
    reports to. Returns (bar, callback)."""
    from taichi_garment.progress import bar

    b = bar(desc, total=1, unit="stages")

    def progress(line: str, done: int, total: int | None) -> None:
        if done == 0:  # a new attempt: restart the clock, so the ETA is this attempt's
            b.reset(total=b.total if total is None else total)
        elif total is not None and total != b.total:
            b.total = total
        b.n = done
        b.set_postfix_str(line[:60], refresh=False)
        b.refresh()

    return b, progress


def _build(args, stage) -> int:
    import taichi_garment as tg
    from scenes.cli import fail
    from scenes.config import get_scene
    from scenes.pile import PileError, build_pile
    from taichi_garment.progress import note_first_compile
    from taichi_garment.solver import SimulationDiverged

    start = time.perf_counter()
    try:
        tg.init(args.arch)
    except (RuntimeError, ValueError) as err:
        return fail(str(err))
    cfg = get_scene(args.scene)
    if args.resolution_scale is not None:
        cfg = cfg.replace(resolution_scale=args.resolution_scale)
    note_first_compile()
    bar, progress = pile_progress(f"building {args.scene} pile")
    try:
        pile = build_pile(
            cfg,
            args.seed,
            num_garments=args.garments,
            resolution=args.resolution,
            record_every=2,
            progress=progress,
        )
    except (PileError, SimulationDiverged) as err:
        bar.close()
        return fail(str(err))
    bar.close()
    print("writing USD, point cloud and renders...", file=sys.stderr, flush=True)
    summary = write_outputs(pile, stage.path, usda=args.usda, max_frames=args.frames)
    summary["total_wall_s"] = round(time.perf_counter() - start, 2)
    atomic_write_text(stage.path / "summary.json", json.dumps(summary, indent=2))
    out = stage.commit()
    cats = ", ".join(g["category"] for g in summary["garments"])
    print(
        f"{args.scene} seed {args.seed}: {len(summary['garments'])} garments ({cats}), "
        f"{summary['particles']} particles, settled in {summary['settle_time_s']} s simulated, "
        f"{summary['total_wall_s']} s wall; {summary['crossing_edges']} crossing edges "
        f"({summary['crossing_edges_between_garments']} between garments)"
    )
    for name in summary["files"]:
        print(f"  wrote {out / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
