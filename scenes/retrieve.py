"""Run one retrieval in a scene and write what happened.

    python -m scenes.retrieve washer --seed 0 --random
    python -m scenes.retrieve sofa --seed 2 --point 0.3,0.1,0.6

Prints progress (the pile's stages, then the retrieval in simulated seconds, each with an
ETA) and the outcome, and writes renders/<scene>-<seed>-retrieve/: motion.usd (the pile
and the retrieval time-sampled, the observed point cloud with garment ids, the gripper's
path), strip.png (captioned frames from the scene camera), motion.gif (a short captioned
video from the scene camera) and outcome.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

VIDEO_FPS = 10.0
"""Frames per second of motion.gif."""
VIDEO_MAX_FRAMES = 45
"""At most this many frames in motion.gif, evenly spread over the recorded motion (a
4-5 s retrieval plays at about real time; each frame is one render)."""
STRIP_TILES = 6
RECORD_EVERY = 2
"""Keep every 2nd simulated frame (1/30 s) of the retrieval."""


def main(argv=None) -> int:
    from scenes.cli import CliError, check_scene, fail, prepare_output, scene_parser
    from taichi_garment.validation import point3

    p = scene_parser("python -m scenes.retrieve", "Run one retrieval and write USD, PNGs, outcome.")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--point", type=point3, help="grasp point x,y,z in m (snaps to the pile)")
    how.add_argument("--random", action="store_true", help="grasp a random visible point")
    args = p.parse_args(argv)
    out = args.out or Path("renders") / f"{args.scene}-{args.seed}-retrieve"
    try:
        check_scene(args)
        # Created now, so an unwritable --out fails before the pile is built.
        stage = prepare_output(out, marker="outcome.json")
    except CliError as err:
        return fail(str(err))
    with stage:
        return _retrieve(args, stage)


def expected_motion_time(config, point) -> float:
    """Simulated s a retrieval from ``point`` takes: the waypoints' path at the gripper
    speed, then the settle after the release (an estimate: the grasp snaps to the pile,
    and a carry that touches the floor stops early)."""
    from scenes.env import resolve_waypoints

    rc = config.retrieval
    path = [np.asarray(point, dtype=np.float64)] + resolve_waypoints(point, rc.waypoints)
    length = sum(float(np.linalg.norm(b - a)) for a, b in zip(path, path[1:]))
    return length / rc.speed + rc.release_settle_time


def evenly(count: int, most: int) -> list[int]:
    """At most ``most`` indices of ``range(count)``, evenly spread, first and last kept."""
    return sorted({int(i) for i in np.linspace(0, count - 1, min(most, count)).round()})


def render_views(camera, pile, frames, picks, on_view=None) -> dict[int, np.ndarray]:
    """Shaded (H, W, 3) uint8 views from ``camera`` of ``frames[i]`` [(t s, positions)]
    for each i in ``picks``; ``on_view()`` after each (the progress bar)."""
    from scenes.observe import render_scene
    from taichi_garment.viz import garment_colors, shade

    colors = garment_colors(pile.num_garments)
    views = {}
    for i in picks:
        views[i] = shade(render_scene(camera, pile.fixture, pile.model, frames[i][1]), colors)
        if on_view is not None:
            on_view()
    return views


def _retrieve(args, stage) -> int:
    import taichi_garment as tg
    from scenes.build import FPS, add_observation, pile_progress, scene_stage
    from scenes.cli import fail
    from scenes.env import GarmentPileEnv
    from scenes.pile import PileError, reporting_to
    from taichi_garment.progress import bar, note_first_compile
    from taichi_garment.viz import caption, garment_colors, save_gif, save_png

    try:
        tg.init(args.arch)
    except (RuntimeError, ValueError) as err:
        return fail(str(err))
    note_first_compile()
    env = GarmentPileEnv(
        args.scene, seed=args.seed, garments=args.garments, resolution=args.resolution,
        resolution_scale=args.resolution_scale,
    )
    pile_bar, progress = pile_progress(f"building {args.scene} pile")
    try:
        with reporting_to(progress):
            obs = env.reset()
    except PileError as err:
        pile_bar.close()
        return fail(str(err))
    pile_bar.close()
    point = args.point
    if point is None:
        rng = np.random.default_rng(args.seed)
        point = obs.points[rng.integers(len(obs.points))].astype(float)
    pile = env.pile
    start_x = pile.state.positions()
    env.record_every = RECORD_EVERY
    expected = expected_motion_time(env.config, point)
    motion_bar = bar("retrieving", total=round(expected, 2), unit="s simulated", decimals=2)

    def on_frame(t: float) -> None:
        if t > motion_bar.total:  # the estimate was short: grow the total, not past 100 %
            motion_bar.total = round(t, 2)
        motion_bar.update(round(t - motion_bar.n, 4))

    env.on_frame = on_frame
    try:
        outcome = env.retrieve(point)
    finally:
        motion_bar.close()
    out = stage.path
    frames = [(0.0, start_x)] + env.frames
    colors = garment_colors(pile.num_garments)
    writer = scene_stage(
        out / "motion.usd",
        pile,
        frames=[x for _, x in frames],
        times=[t for t, _ in frames],
        camera=env.camera,
        colors=colors,
    )
    add_observation(writer, obs.points, obs.garment_ids, colors=colors)
    if outcome.grasp_point is not None:
        grasp = np.asarray(outcome.grasp_point, dtype=np.float64)
        handle = [(0.0, grasp, True)] + env.handle_frames
        writer.add_path(
            "gripper",
            np.array([p for _, p, _ in handle]),
            [round(t * FPS) for t, _, _ in handle],
            active=[a for _, _, a in handle],
        )
    writer.save()

    target = short = "-"
    if outcome.target is not None:
        mesh = pile.garments[outcome.target]
        target, short = mesh.name, f"g{outcome.target} {mesh.category.value}"
    verdict = f"outcome: {outcome.reason.value} (target {short})"
    video_picks = evenly(len(frames), VIDEO_MAX_FRAMES)
    strip_picks = evenly(len(frames), STRIP_TILES)
    picks = sorted(set(video_picks) | set(strip_picks))
    with bar("rendering strip and video", total=len(picks), unit="views") as views_bar:
        views = render_views(env.camera, pile, frames, picks, on_view=views_bar.update)
    strip = np.concatenate(
        [caption(views[i], f"t = {frames[i][0]:.2f} s") for i in strip_picks], axis=1
    )
    save_png(out / "strip.png", caption(strip, f"{args.scene} seed {args.seed}: {verdict}"))
    video = [
        caption(views[i], f"{args.scene} seed {args.seed}  t = {frames[i][0]:.2f} s  {verdict}")
        for i in video_picks
    ]
    save_gif(out / "motion.gif", video, fps=VIDEO_FPS)
    record = dict(
        scene=args.scene,
        seed=args.seed,
        point=[float(c) for c in point],
        success=outcome.success,
        reason=outcome.reason.value,
        target=outcome.target,
        held=list(outcome.held),
        moved_out=list(outcome.moved_out),
        sim_time_s=round(outcome.sim_time, 3),
        wall_time_s=round(outcome.wall_time, 2),
    )
    (out / "outcome.json").write_text(json.dumps(record, indent=2))
    out = stage.commit()
    print(
        f"{args.scene} seed {args.seed}: {outcome.reason.value} (target {target}, "
        f"held {list(outcome.held)}, {outcome.sim_time:.2f} s simulated)"
    )
    for name in ("motion.usd", "strip.png", "motion.gif", "outcome.json"):
        print(f"  wrote {out / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
