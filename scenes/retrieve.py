"""Run one retrieval in a scene and write what happened.

    python -m scenes.retrieve washer --seed 0 --random
    python -m scenes.retrieve sofa --seed 2 --point 0.3,0.1,0.6

Prints the outcome and writes renders/<scene>-<seed>-retrieve/: motion.usd (the pile and
the retrieval, time-sampled), strip.png (frames from the scene camera) and outcome.json.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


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


def _retrieve(args, stage) -> int:
    import taichi_garment as tg
    from scenes.build import write_stage
    from scenes.cli import fail
    from scenes.env import GarmentPileEnv
    from scenes.observe import render_scene
    from scenes.pile import PileError
    from taichi_garment.viz import save_png, shade

    try:
        tg.init(args.arch)
    except (RuntimeError, ValueError) as err:
        return fail(str(err))
    point = args.point
    env = GarmentPileEnv(
        args.scene, seed=args.seed, garments=args.garments, resolution=args.resolution
    )
    try:
        obs = env.reset()
    except PileError as err:
        return fail(str(err))
    if point is None:
        rng = np.random.default_rng(args.seed)
        point = obs.points[rng.integers(len(obs.points))].astype(float)
    pile = env.pile
    start_x = pile.state.positions()
    env.record_every = 2
    outcome = env.retrieve(point)
    out = stage.path
    frames = [(0.0, start_x)] + env.frames
    write_stage(
        out / "motion.usd", pile, [x for _, x in frames], [t for t, _ in frames], env.camera
    )

    picks = np.unique(np.linspace(0, len(frames) - 1, 6).round().astype(int))
    tiles = [shade(render_scene(env.camera, pile.fixture, pile.model, frames[i][1])) for i in picks]
    save_png(out / "strip.png", np.concatenate(tiles, axis=1))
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
    target = "-" if outcome.target is None else pile.garments[outcome.target].name
    print(
        f"{args.scene} seed {args.seed}: {outcome.reason.value} (target {target}, "
        f"held {list(outcome.held)}, {outcome.sim_time:.2f} s simulated)"
    )
    for name in ("motion.usd", "strip.png", "outcome.json"):
        print(f"  wrote {out / name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
