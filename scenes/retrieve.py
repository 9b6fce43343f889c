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


def _parse_point(text: str) -> np.ndarray:
    parts = text.split(",")
    if len(parts) != 3:
        raise ValueError
    return np.array([float(p) for p in parts])


def main(argv=None) -> int:
    from scenes.build import write_stage
    from scenes.cli import check_scene_args, fail, scene_parser

    p = scene_parser("python -m scenes.retrieve", "Run one retrieval and write USD, PNGs, outcome.")
    how = p.add_mutually_exclusive_group(required=True)
    how.add_argument("--point", type=str, help="grasp point x,y,z in m (snaps to the pile)")
    how.add_argument("--random", action="store_true", help="grasp a random visible point")
    args = p.parse_args(argv)
    error, num = check_scene_args(args)
    if error:
        return fail(error)
    point = None
    if args.point is not None:
        try:
            point = _parse_point(args.point)
        except ValueError:
            return fail(f"--point must be three numbers x,y,z in m, got {args.point!r}")

    import taichi_garment as tg
    from scenes.env import GarmentPileEnv
    from scenes.observe import render_scene
    from scenes.pile import PileError
    from taichi_garment.viz import save_png, shade

    tg.init(args.arch)
    env = GarmentPileEnv(args.scene, seed=args.seed, garments=num, resolution=args.resolution)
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
    out = args.out or Path("renders") / f"{args.scene}-{args.seed}-retrieve"
    out.mkdir(parents=True, exist_ok=True)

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
