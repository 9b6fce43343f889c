"""How hard are the piles? Random retrievals under other pile settings and judge thresholds.

    python benchmarks/pile_difficulty.py washer --garment-scales 0.5 0.8 --piles 4 \\
        --points 6 --out runs/difficulty/washer

A learned policy can only beat random where random fails often (the paper's GPT-4o,
which it says picks near-random points, succeeds 0.38-0.46 of the time). Per pile setting
(each ``--garment-scales`` value with each ``--garment-counts`` range and each
``--grasp-radii`` value: how far from the grasp point cloth of any garment is held) and pile
seed
``seed .. seed + piles - 1``, the pile is built and ``--points`` random points of its
observed cloud (the random policy) are retrieved, each from the same snapshot. Printed per
setting: particles, success under the scene's judge with its 95 % Wilson interval, the
failure reasons, and the success the judge would give with a stricter ``dragged_fraction``
(another garment counts as dragged out when the share of its area outside the pile region
grows by more than this; the scene's is 0.25), from the growth recorded per retrieval.

One record per pile goes into ``--out``/records.json, rewritten atomically after each pile:
an interrupted run resumes without redoing or losing a pile. Progress goes to stderr.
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

# Run as a script, this folder comes first on the path, and its affordance.py would hide
# the affordance package.
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

STRICTER = (0.1, 0.05)
"""The stricter ``dragged_fraction`` values reported beside the scene's."""


def _counts(text: str) -> tuple[int, int]:
    lo, _, hi = text.partition("-")
    try:
        pair = (int(lo), int(hi or lo))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"a garment count range is N or LO-HI, got {text!r}") from None
    return pair


def setting_config(scene, garment_scale: float, counts: tuple[int, int],
                   grasp_radius: float):
    """``scene`` (a SceneConfig) with these garments and grasp; ValueError if the scene's
    config refuses them."""
    return scene.replace(
        garment_scale=garment_scale, num_garments=counts,
        retrieval=dataclasses.replace(scene.retrieval, grasp_radius=grasp_radius))


def study_pile(config, *, seed: int, points: int, resolution_scale: float) -> dict:
    """Build one pile of ``config`` (a SceneConfig) and retrieve at ``points`` random
    observed points from its snapshot."""
    from scenes.env import GarmentPileEnv
    from scenes.pile import PileError

    garment_scale = config.garment_scale
    counts = config.num_garments
    grasp_radius = config.retrieval.grasp_radius
    t0 = time.perf_counter()
    env = GarmentPileEnv(config, seed=seed, resolution_scale=resolution_scale)
    try:
        obs = env.reset()
    except PileError as e:  # no acceptable pile in the scene's attempts: a finding too
        return dict(garment_scale=garment_scale, counts=list(counts), seed=seed,
                    grasp_radius=grasp_radius, garments=0,
                    particles=0, build_s=time.perf_counter() - t0, tries=[], error=str(e))
    build_s = time.perf_counter() - t0
    snap = env.snapshot()
    rng = np.random.default_rng(seed)
    chosen = obs.points[rng.choice(len(obs.points), size=points, replace=False)]
    tries = []
    for point in chosen:
        env.restore(snap)
        pile = env.pile
        before = env.judge.outside_fractions(pile.state.positions())
        t = time.perf_counter()
        out = env.retrieve(point)
        grown = env.judge.outside_fractions(pile.state.positions()) - before
        others = [g for g in range(pile.num_garments) if g != out.target]
        tries.append(dict(
            reason=out.reason.value, target=out.target, held=list(out.held),
            others_grown=float(max((grown[g] for g in others), default=0.0)),
            wall_s=time.perf_counter() - t, sim_s=out.sim_time,
        ))  # fmt: skip
    return dict(garment_scale=garment_scale, counts=list(counts), seed=seed,
                grasp_radius=grasp_radius, garments=env.pile.num_garments,
                particles=env.pile.model.num_particles,
                build_s=build_s, tries=tries)


def _setting(record: dict) -> tuple:
    """(garment scale, garment count range, grasp radius m) of a pile record."""
    return record["garment_scale"], tuple(record["counts"]), record["grasp_radius"]


def summarize(records: list[dict], dragged_fraction: float) -> list[dict]:
    """Per setting: retrievals, success (scene judge and stricter ones), reasons."""
    from affordance.evaluation.stats import wilson_interval

    settings: dict[tuple, list[dict]] = {}
    for r in records:
        settings.setdefault(_setting(r), []).append(r)
    rows = []
    for (scale, counts, grasp), all_recs in sorted(settings.items()):
        recs = [r for r in all_recs if "error" not in r]
        tries = [t for r in recs for t in r["tries"]]
        n = len(tries)
        if n == 0:
            rows.append(dict(garment_scale=scale, counts=list(counts), grasp_radius=grasp,
                             piles=0,
                             unbuilt_piles=len(all_recs), retrievals=0))
            continue
        wins = [t["reason"] == "success" for t in tries]
        reasons = dict(collections.Counter(t["reason"] for t in tries))
        stricter = {
            str(f): sum(w and t["others_grown"] <= f for w, t in zip(wins, tries)) / n
            for f in STRICTER if f < dragged_fraction
        }  # fmt: skip
        rows.append(dict(
            garment_scale=scale, counts=list(counts), grasp_radius=grasp, piles=len(recs),
            unbuilt_piles=len(all_recs) - len(recs), retrievals=n,
            particles_median=float(np.median([r["particles"] for r in recs])),
            garments_mean=float(np.mean([r["garments"] for r in recs])),
            success=sum(wins) / n, success_interval=wilson_interval(sum(wins), n),
            success_if_dragged_fraction=stricter, reasons=reasons,
            wall_s_median=float(np.median([t["wall_s"] for t in tries])),
        ))  # fmt: skip
    return rows


def main(argv=None) -> int:
    from scenes.config import get_scene, pile_settings_problem, scene_names

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("scene", choices=scene_names())
    p.add_argument("--garment-scales", type=float, nargs="+", default=None,
                   help="garment size factors to try (default: the scene's)")
    p.add_argument("--garment-counts", type=_counts, nargs="+", default=None,
                   help="garment count ranges LO-HI to try (default: the scene's)")
    p.add_argument("--grasp-radii", type=float, nargs="+", default=None,
                   help="grasp radii (m) to try (default: the scene's)")
    p.add_argument("--piles", type=int, default=3, help="pile seeds per setting (default 3)")
    p.add_argument("--points", type=int, default=6, help="random retrievals per pile")
    p.add_argument("--seed", type=int, default=0, help="first pile seed")
    p.add_argument("--resolution-scale", type=float, default=2.0,
                   help="edge-length multiple (default 2, the learning data's)")
    p.add_argument("--out", required=True, help="folder of records.json (resumes)")
    p.add_argument("--arch", default="cpu")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = p.parse_args(argv)
    scene = get_scene(args.scene)
    scales = args.garment_scales or [scene.garment_scale]
    counts = args.garment_counts or [scene.num_garments]
    grasps = args.grasp_radii or [scene.retrieval.grasp_radius]
    # The scene's config checks each setting (one home for each range).
    defaults = (scene.garment_scale, scene.num_garments, scene.retrieval.grasp_radius)
    for axis, (flag, values) in enumerate(
            (("--garment-scales", scales), ("--garment-counts", counts),
             ("--grasp-radii", grasps))):
        for value in values:
            setting = list(defaults)
            setting[axis] = value
            try:
                setting_config(scene, *setting)
            except ValueError as e:
                p.error(f"{flag}: {e}")
    if args.piles < 1 or args.points < 1 or args.seed < 0:
        p.error("--piles and --points must be >= 1, --seed >= 0")
    problem = pile_settings_problem(resolution_scale=args.resolution_scale)
    if problem:
        p.error(problem)
    out = pathlib.Path(args.out)
    path = out / "records.json"
    try:
        records = json.loads(path.read_text()) if path.exists() else []
    except (OSError, json.JSONDecodeError) as e:
        p.error(f"cannot read {path}: {e}")
    settings = dict(scene=args.scene, points=args.points,
                    resolution_scale=args.resolution_scale)
    if records and any(r.get("settings") != settings for r in records):
        p.error(f"{path} holds another run's records (other scene, points or resolution)")
    done = {(*_setting(r), r["seed"]) for r in records}
    todo = [(s, tuple(c), g, seed) for s in scales for c in counts for g in grasps
            for seed in range(args.seed, args.seed + args.piles)
            if (s, tuple(c), g, seed) not in done]  # fmt: skip

    import taichi_garment as tg
    from taichi_garment.atomic import atomic_write_text
    from taichi_garment.progress import bar

    tg.init(args.arch)
    out.mkdir(parents=True, exist_ok=True)
    meter = bar("piles", total=len(todo), unit="pile") if todo else None
    for scale, count, grasp, seed in todo:
        record = study_pile(setting_config(scene, scale, count, grasp), seed=seed,
                            points=args.points, resolution_scale=args.resolution_scale)
        records.append(dict(record, settings=settings))
        atomic_write_text(path, json.dumps(records, indent=1))
        meter.update(1)
    if meter is not None:
        meter.close()
    rows = summarize(records, scene.judge.dragged_fraction)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        if not r["retrievals"]:
            print(f"{args.scene} garment_scale {r['garment_scale']:g}, garments "
                  f"{r['counts'][0]}-{r['counts'][1]}, grasp {r['grasp_radius']:g} m: no "
                  f"pile built ({r['unbuilt_piles']})")
            continue
        lo, hi = r["success_interval"]
        stricter = ", ".join(f"{v:.2f} at {k}" for k, v in r["success_if_dragged_fraction"].items())
        print(f"{args.scene} garment_scale {r['garment_scale']:g}, garments "
              f"{r['counts'][0]}-{r['counts'][1]}, grasp {r['grasp_radius']:g} m "
              f"({r['garments_mean']:.1f} garments mean, "
              f"{r['particles_median']:.0f} particles): random success {r['success']:.2f} "
              f"[{lo:.2f}, {hi:.2f}] of {r['retrievals']} in {r['piles']} piles "
              f"({r['unbuilt_piles']} not built); "
              f"if dragged_fraction were {stricter}; {r['wall_s_median']:.1f} s per "
              f"retrieval; reasons {r['reasons']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
