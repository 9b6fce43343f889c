"""Build a garment pile in a scene, settle it, and write what a researcher inspects.

    python -m scenes.build washer [--seed 0] [--garments 5] [--out DIR] [--usda]

Writes into DIR (default renders/<scene>-<seed>/; the files are staged beside it and
replace an older run's folder only once all are written): scene.usd (or .usda) with the
fixture, every garment time-sampled over the settling and the scene camera;
pointcloud.npz; rgb.png, depth.png, pointcloud.png from the scene camera; summary.json.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from taichi_garment.atomic import atomic_write, atomic_write_text


def write_stage(path: Path, pile, frames, times, camera, colors=None) -> None:
    """USD stage: fixture meshes, every garment time-sampled at ``times`` s from
    ``frames`` (each (N,3) m, all particles), and the scene camera."""
    from taichi_garment.usd import StageWriter

    writer = StageWriter(path, fps=60.0)
    for name, v, f in pile.fixture.meshes():
        writer.add_static_mesh(name, v, f)
    offsets = pile.model.particle_offsets
    names = []
    for g, mesh in enumerate(pile.garments):
        names.append(f"g{g}_{mesh.category.value}")
        extra = {} if colors is None else {"color": tuple(colors[g])}
        writer.add_garment(
            names[-1],
            np.asarray(mesh.triangles),
            num_vertices=int(offsets[g + 1] - offsets[g]),
            **extra,
        )
    for frame, t in zip(frames, times):
        writer.add_frame(
            round(t * 60.0),
            {name: frame[offsets[g] : offsets[g + 1]] for g, name in enumerate(names)},
        )
    writer.set_time_range(round(times[0] * 60.0), round(times[-1] * 60.0))
    writer.add_camera("scene_camera", camera)
    writer.save()


def write_outputs(pile, out: Path, *, usda: bool = False, max_frames: int = 0) -> dict:
    """Write USD, point cloud, PNGs and summary for a built pile; return the summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from scenes.observe import observe, render_scene
    from taichi_garment.diagnostics import model_crossings
    from taichi_garment.viz import garment_colors, save_png, shade

    out.mkdir(parents=True, exist_ok=True)
    cfg = pile.config
    camera = cfg.camera.camera()
    model = pile.model
    x = pile.positions()
    render = render_scene(camera, pile.fixture, model, x)
    cloud = observe(render, seed=pile.seed)
    colors = garment_colors(pile.num_garments)

    # USD: fixture, garments with their motion, camera.
    usd_path = out / ("scene.usda" if usda else "scene.usd")
    frames, times = pile.frames, pile.frame_times
    if max_frames and len(frames) > max_frames:
        pick = np.unique(np.linspace(0, len(frames) - 1, max_frames).round().astype(int))
        frames, times = [frames[i] for i in pick], [times[i] for i in pick]
    write_stage(usd_path, pile, frames, times, camera, colors)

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
    fig, ax = plt.subplots(figsize=(6, 5))
    im = ax.imshow(np.where(finite, depth, np.nan), cmap="viridis")
    fig.colorbar(im, ax=ax, label="depth (m)")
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
        files=sorted(
            str(p.name)
            for p in [
                usd_path,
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


def _build(args, stage) -> int:
    from tqdm import tqdm

    import taichi_garment as tg
    from scenes.cli import fail
    from scenes.config import get_scene
    from scenes.pile import PileError, build_pile
    from taichi_garment.solver import SimulationDiverged

    start = time.perf_counter()
    try:
        tg.init(args.arch)
    except (RuntimeError, ValueError) as err:
        return fail(str(err))
    cfg = get_scene(args.scene)
    bar = tqdm(desc=f"building {args.scene} pile", unit="stage", leave=False)

    def progress(msg: str) -> None:
        bar.set_postfix_str(msg[:60])
        bar.update(1)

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
