"""Crossing edges in the scenes' settled default piles, seed by seed.

    python benchmarks/pile_crossings.py                          # washer, sofa, basket; seeds 0-9
    python benchmarks/pile_crossings.py --scenes washer --seeds 1 3 --json
    python benchmarks/pile_crossings.py --no-guard               # SolverConfig.crossing_guard off

Per scene and seed the default pile is built (as ``GarmentPileEnv.reset`` does) and its
mesh edges passing through triangles are counted (:func:`taichi_garment.diagnostics.
model_crossings`: in all, between garments and within one). Printed too: particles,
garments, the wall time of the build, its attempts (a pile with a garment outside the
region or garments through each other is redrawn), and the frames that the crossing
guard ran again with more substeps (``ContactStats.crossing_reruns``) and the crossing
edges it kept, as the accepted pile's solver counted them (the washer's from its turn
into the drum on: its drops had a solver of their own). ``--no-guard`` builds with the guard
off (the reference for its cost and effect). The issue's target: 0 crossings for seeds 0-9.
Progress goes to stderr; ``--json`` prints JSON only on stdout.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time


def build_and_count(scene: str, seed: int, guard: bool) -> dict:
    from scenes.config import get_scene
    from scenes.pile import build_pile
    from taichi_garment.diagnostics import model_crossings

    config = get_scene(scene)
    config = config.replace(solver=dataclasses.replace(config.solver, crossing_guard=guard))
    start = time.perf_counter()
    pile = build_pile(config, seed)
    wall = time.perf_counter() - start
    crossings = model_crossings(pile.model, pile.positions(), pile.control.garment_enabled)
    stats = pile.solver.stats
    return dict(
        scene=scene, seed=seed, crossing_guard=guard, particles=pile.model.num_particles,
        garments=[g.name for g in pile.garments], attempts=pile.attempts, build_wall_s=wall,
        crossings=crossings.count, between_garments=crossings.between_garments,
        self_crossings=crossings.self_crossings, crossing_reruns=stats.crossing_reruns,
        crossings_kept=stats.crossings_kept,
    )  # fmt: skip


def main(argv=None) -> int:
    from scenes.config import scene_names

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["washer", "sofa", "basket"],
                   choices=scene_names())
    p.add_argument("--seeds", nargs="+", type=int, default=list(range(10)))
    p.add_argument("--no-guard", action="store_true",
                   help="build with SolverConfig.crossing_guard off")
    p.add_argument("--arch", default="cpu")
    p.add_argument("--json", action="store_true", help="print JSON only (stdout)")
    args = p.parse_args(argv)
    if any(s < 0 for s in args.seeds):
        p.error("seeds must be >= 0")
    import taichi_garment as tg

    tg.init(args.arch)
    rows = []
    for scene in args.scenes:
        for seed in args.seeds:
            r = build_and_count(scene, seed, guard=not args.no_guard)
            rows.append(r)
            print(f"{scene} seed {seed}: {r['crossings']} crossing edges ({r['between_garments']} "
                  f"between garments), {r['particles']} particles, {r['build_wall_s']:.1f} s, "
                  f"{r['attempts']} attempt(s), {r['crossing_reruns']} frames run again",
                  file=sys.stderr, flush=True)  # fmt: skip
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for scene in args.scenes:
        mine = [r for r in rows if r["scene"] == scene]
        print(f"{scene:7s} crossings per seed {[r['crossings'] for r in mine]} "
              f"(between garments {[r['between_garments'] for r in mine]}); build s "
              f"{[round(r['build_wall_s'], 1) for r in mine]}; frames run again "
              f"{[r['crossing_reruns'] for r in mine]}; crossing edges kept "
              f"{[r['crossings_kept'] for r in mine]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
