"""Random pick-and-places on a scene's piles: how often they pass the judge, and how often
the release throws cloth (the release defect of the contact issue).

For each pile (seeds ``--first-seed`` on, the scene's defaults at ``--resolution-scale``)
the pile is settled once and ``--per-pile`` pick-and-places are run from that snapshot,
at the pairs the collector draws for its random pick-and-places
(``affordance.collect_job.sample_pick_place_indices``, seeded by the pile seed). Printed
per attempt and in all: the judge's verdict, whether cloth was **thrown** (after the
release some particle rose more than ``THROWN_RISE`` above the highest point of the
whole pile at the release: nothing lifts cloth once the gripper has let go), the peak
over frames after the release of the fastest garment's median particle speed, and the
wall time. ``--json`` prints JSON only.

    python benchmarks/pick_place.py [--scene sofa] [--piles 5] [--per-pile 8]
        [--grasp-stiffness N/m | rigid] [--json]
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

# The repository first: this folder's affordance.py (a benchmark) would shadow the package.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from taichi_garment.validation import int_range, positive_float  # noqa: E402

#: m; a particle this far above the whole pile's highest point at the release, after it,
#: was thrown (the carry lifts a garment 0.15 m above its pick and place points).
THROWN_RISE = 0.3


def run_attempt(env, snap, pick, place) -> dict:
    """One pick-and-place from ``snap``: verdict, thrown, peak median speed, wall s."""
    env.restore(snap)
    pile = env.pile
    garment = pile.model.data.particle_garment
    garments = np.unique(garment)
    after = {"top_at_release": None, "top": -np.inf, "peak_median_speed": 0.0}

    def on_frame(t):
        x = pile.positions()
        if pile.control.grippers[0].active:  # the last frame held: the release's
            after["top_at_release"] = float(x[:, 2].max())
            return
        speed = np.linalg.norm(pile.state.velocities(), axis=1)
        medians = [float(np.median(speed[garment == g])) for g in garments]
        after["top"] = max(after["top"], float(x[:, 2].max()))
        after["peak_median_speed"] = max(after["peak_median_speed"], max(medians))

    env.on_frame = on_frame
    start = time.perf_counter()
    try:
        out = env.pick_place(pick, place)
    finally:
        env.on_frame = None
    rise = (after["top"] - after["top_at_release"]) if after["top_at_release"] is not None else 0.0
    return dict(reason=out.reason.value, success=bool(out.success), held=len(out.held),
                thrown=bool(rise > THROWN_RISE), rise=float(rise),
                peak_median_speed=after["peak_median_speed"],
                wall_s=time.perf_counter() - start)


def _grasp_stiffness(text: str) -> float | str:
    """argparse ``type=``: N/m > 0, or ``rigid``."""
    return text if text == "rigid" else positive_float("N/m or 'rigid'")(text)


def main(argv=None) -> int:
    from scenes.config import get_scene, scene_names

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="sofa", choices=scene_names())
    p.add_argument("--piles", type=int_range(1), default=5)
    p.add_argument("--first-seed", type=int, default=7000)
    p.add_argument("--per-pile", type=int_range(1), default=8)
    p.add_argument("--resolution-scale", type=positive_float(""), default=2.0)
    p.add_argument("--grasp-stiffness", type=_grasp_stiffness, default=None,
                   help="N/m, or 'rigid' (default: the scene's RetrievalConfig.grasp_stiffness)")
    p.add_argument("--arch", default="cpu")
    p.add_argument("--json", action="store_true", help="print JSON only (stdout)")
    args = p.parse_args(argv)
    stiffness = args.grasp_stiffness

    import taichi_garment as tg
    from affordance.collect_job import sample_pick_place_indices
    from scenes.env import GarmentPileEnv

    tg.init(arch=args.arch)
    scene = get_scene(args.scene)
    if stiffness is not None:
        grasp = None if stiffness == "rigid" else stiffness
        scene = scene.replace(retrieval=dataclasses.replace(scene.retrieval,
                                                            grasp_stiffness=grasp))
    env = GarmentPileEnv(scene, seed=0, resolution_scale=args.resolution_scale)
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.piles):
        obs = env.reset(seed)
        snap = env.snapshot()
        pairs = sample_pick_place_indices(obs.points, args.per_pile, np.random.default_rng(seed))
        for k, (i, j) in enumerate(pairs):
            r = dict(pile_seed=seed, pair=k, **run_attempt(env, snap, obs.points[i], obs.points[j]))
            rows.append(r)
            print(f"pile {seed} pair {k}: {r['reason']}{', THROWN' if r['thrown'] else ''} "
                  f"(rise {r['rise']:+.2f} m, peak median speed {r['peak_median_speed']:.1f} "
                  f"m/s, {r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    n = len(rows)
    speeds = np.array([r["peak_median_speed"] for r in rows])
    summary = dict(
        scene=args.scene, resolution_scale=args.resolution_scale,
        grasp_stiffness=env.config.retrieval.grasp_stiffness, attempts=n,
        verdicts=dict(collections.Counter(r["reason"] for r in rows)),
        success_rate=sum(r["success"] for r in rows) / n,
        thrown=sum(r["thrown"] for r in rows), thrown_rate=sum(r["thrown"] for r in rows) / n,
        peak_median_speed_quantiles={q: float(np.quantile(speeds, q)) for q in (0.5, 0.9, 1.0)},
        wall_s_per_attempt=float(np.median([r["wall_s"] for r in rows])),
    )
    if args.json:
        print(json.dumps(dict(summary=summary, attempts=rows), indent=1))
        return 0
    grasp = summary["grasp_stiffness"]
    print(f"{args.scene} (scale {args.resolution_scale}, grasp "
          f"{'rigid' if grasp is None else f'{grasp:g} N/m'}): {n} random pick-and-places "
          f"on {args.piles} piles")
    print(f"  judge: pass {summary['success_rate']:.0%}; "
          + ", ".join(f"{k} {v}" for k, v in sorted(summary["verdicts"].items())))
    print(f"  thrown after the release: {summary['thrown']} ({summary['thrown_rate']:.0%})")
    q = summary["peak_median_speed_quantiles"]
    print(f"  peak median garment speed after the release: median {q[0.5]:.2f}, "
          f"90 % {q[0.9]:.2f}, max {q[1.0]:.2f} m/s")
    print(f"  wall time per attempt (median): {summary['wall_s_per_attempt']:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
