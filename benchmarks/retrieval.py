"""Retrieval from the scenes' default piles: the work the engine exists for.

    python benchmarks/retrieval.py                       # washer, sofa, basket; seed 3
    python benchmarks/retrieval.py --scenes washer --attempts 5 --json
    python benchmarks/retrieval.py --profile             # + share of time per kernel group
    python benchmarks/retrieval.py --resolution-scale 2 --schedules partitioned serial
    python benchmarks/retrieval.py --scenes washer --contact-margins 0.003 --ieee-math

Per scene (scene defaults: garment count, resolution, solver): the pile of ``--seed`` is
built and settled, then ``--attempts`` retrievals at random visible points are run from one
snapshot of it (restored before each). Printed per scene: particles, wall s and simulated s
per attempt (min / median), their ratio (1.0 is real time), substeps per frame (more where
garments move fast, see ``SolverConfig.max_substeps``), neighbour-list builds per frame
(and how many of them were partial, remaking only the rows of the particles that moved),
substeps run again per frame (their lists were not valid for the positions their contact
passes read), dropped contact candidates, substeps that may have missed a contact
(``ContactStats.missed``), the fastest particle of each attempt (m/s, at frame ends: what
a neighbour-list rebuild rule has to follow), edge-triangle crossings
(diagnostics.model_crossings) in the settled pile and after each attempt, the frames
the crossing guard ran again because they made one (``SolverConfig.crossing_guard``,
``ContactStats.crossing_reruns``), and with ``--profile`` the share of kernel time per
group (Taichi's kernel profiler; its per-launch timing adds a few percent to the wall times)
with the kernel time of one substep and of one neighbour-list build.
With several ``--schedules`` (:class:`taichi_garment.SpringSchedule`) or
``--contact-margins`` (``SolverConfig.contact_margin``, m) each scene runs the same pile
(built once, at the scene's solver settings) and attempts under each, and reports each
one's median wall time as a ratio to the first's (PARTITIONED and SERIAL give the same
results; so does any margin under ``--ieee-math``, while no substep misses a contact: the
same end states, bit for bit, which each run reports as a digest per attempt. With fast
math, Taichi's default, LLVM may reorder a particle's contact sum by the other pairs in
its list, so another margin ends elsewhere: see ``taichi_garment.init``).
Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import statistics
import sys
import time

import numpy as np


def _kernel_ms() -> dict[str, float]:
    """Kernel time per group (ms) since the last call, from Taichi's profiler."""
    import taichi as ti

    prog = ti.lang.impl.get_runtime().prog
    prog.sync_kernel_profiler()
    prog.update_kernel_profiler()
    totals: dict[str, float] = {}
    for record in prog.get_kernel_profiler_records():
        name = record.name
        group = next(
            (g for g in ("substep", "step_frame_serial", "build_neighbors", "lists_excess",
                         "measure_particles", "flag_crossings")
             if name.startswith(g)), "other (copies, camera)",
        )  # fmt: skip
        totals[group] = totals.get(group, 0.0) + record.kernel_time
    ti.profiler.clear_kernel_profiler_info()
    return dict(sorted(totals.items(), key=lambda kv: -kv[1]))


def build_scene(scene: str, seed: int, log, *, schedule: str = "auto",
                resolution_scale: float | None = None):
    """(env, observation, snapshot) of the settled pile of ``seed`` at the scene's
    settings."""
    import dataclasses

    from scenes.config import get_scene
    from scenes.env import GarmentPileEnv

    t0 = time.perf_counter()
    config = get_scene(scene)
    config = config.replace(solver=dataclasses.replace(config.solver, spring_schedule=schedule))
    env = GarmentPileEnv(config, seed=seed, resolution_scale=resolution_scale)
    obs = env.reset()
    pile = env.pile
    log(f"{scene}: pile of {pile.num_garments} garments, {pile.model.num_particles} "
        f"particles built in {time.perf_counter() - t0:.1f} s "
        f"({pile.solver.schedule.value} schedule)")
    return env, obs, env.snapshot()


def run_scene(scene: str, seed: int, attempts: int, profile: bool, log, *,
              schedule: str = "auto", resolution_scale: float | None = None,
              contact_margin: float | None = None, built=None) -> dict:
    """Retrievals from the pile of ``seed`` (``built``: what :func:`build_scene` gave for
    it, else built here), with the pile's solver remade with ``contact_margin`` where
    given."""
    import dataclasses

    from scenes.pile import FRAME_DT
    from taichi_garment import Solver
    from taichi_garment.diagnostics import model_crossings

    env, obs, snap = built or build_scene(scene, seed, log, schedule=schedule,
                                          resolution_scale=resolution_scale)
    pile = env.pile
    model = pile.model
    if contact_margin is not None:
        pile.solver = Solver(model, dataclasses.replace(pile.solver.config,
                                                        contact_margin=contact_margin))
    solver = pile.solver
    env.restore(snap)
    before = model_crossings(model, pile.positions(), pile.control.garment_enabled)
    rng = np.random.default_rng(seed)
    points = obs.points[rng.choice(len(obs.points), size=attempts, replace=False)]
    rows = []
    shares = costs = None
    if profile:
        _kernel_ms()  # drop the pile build's records
    peak = [0.0]

    def track_speed(t):
        peak[0] = max(peak[0], float(solver.max_speeds(pile.state, pile.control).max()))

    for k, point in enumerate(points):
        env.restore(snap)
        builds0, partials0 = solver.neighbor_builds, solver.stats.partial_builds
        redos0, missed0 = solver.stats.redos, solver.stats.missed
        reruns0, kept0 = solver.stats.crossing_reruns, solver.stats.crossings_kept
        substeps0 = solver.substep_count
        peak[0] = 0.0
        env.on_frame = track_speed
        start = time.perf_counter()
        out = env.retrieve(point)
        wall = time.perf_counter() - start
        env.on_frame = None
        frames = max(1, round(out.sim_time / FRAME_DT))
        x_end = pile.positions()
        after = model_crossings(model, x_end, pile.control.garment_enabled)
        builds = solver.neighbor_builds - builds0
        rows.append(dict(
            wall_s=wall, sim_s=out.sim_time, outcome=out.reason.value,
            builds=builds, substeps=solver.substep_count - substeps0,
            substeps_per_frame=(solver.substep_count - substeps0) / frames,
            builds_per_frame=builds / frames,
            partial_builds_per_frame=(solver.stats.partial_builds - partials0) / frames,
            redos_per_frame=(solver.stats.redos - redos0) / frames,
            missed_substeps=solver.stats.missed - missed0,
            crossing_reruns=solver.stats.crossing_reruns - reruns0,
            crossings_kept=solver.stats.crossings_kept - kept0,
            dropped=solver.neighbor_overflow(), crossings_after=after.count,
            max_particle_speed=peak[0],
            # the end state bit for bit (positions and velocities), to compare runs by
            final_state=hashlib.sha1(x_end.tobytes()
                                     + pile.state.velocities().tobytes()).hexdigest()[:16],
        ))  # fmt: skip
        log(f"  attempt {k + 1}/{attempts}: {wall:.1f} s wall for {out.sim_time:.2f} s "
            f"simulated, {rows[-1]['substeps_per_frame']:.1f} substeps/frame, "
            f"{rows[-1]['builds_per_frame']:.2f} builds/frame "
            f"({rows[-1]['partial_builds_per_frame']:.2f} partial), "
            f"{rows[-1]['redos_per_frame']:.2f} substeps run again/frame, fastest particle "
            f"{peak[0]:.1f} m/s, {out.reason.value}, {after.count} crossings after, "
            f"{rows[-1]['crossing_reruns']} frames run again for a crossing")
    if profile:
        ms = _kernel_ms()
        whole = sum(ms.values()) or 1.0
        shares = {k: v / whole for k, v in ms.items()}
        # What one substep and one build cost on this machine: the floor under any
        # rebuild rule (substeps) and what a rebuild rule saves per build avoided.
        # A SERIAL frame's kernel holds its builds too: its substeps read as whole.
        stepping = ms.get("substep", 0.0) + ms.get("step_frame_serial", 0.0)
        costs = dict(
            substep_ms=stepping / sum(r["substeps"] for r in rows),
            build_ms=ms.get("build_neighbors", 0.0) / max(1, sum(r["builds"] for r in rows)),
        )
    walls = [r["wall_s"] for r in rows]
    sims = [r["sim_s"] for r in rows]
    return dict(
        scene=scene, seed=seed, schedule=solver.schedule.value,
        contact_margin=solver.config.contact_margin,
        resolution_scale=resolution_scale, particles=model.num_particles,
        garments=pile.num_garments,
        attempts=attempts, wall_s_min=min(walls), wall_s_median=statistics.median(walls),
        sim_s_median=statistics.median(sims),
        wall_per_sim_median=statistics.median(w / max(s, 1e-9) for w, s in zip(walls, sims)),
        substeps_per_frame_mean=float(np.mean([r["substeps_per_frame"] for r in rows])),
        builds_per_frame_mean=float(np.mean([r["builds_per_frame"] for r in rows])),
        partial_builds_per_frame_mean=float(
            np.mean([r["partial_builds_per_frame"] for r in rows])),
        redos_per_frame_mean=float(np.mean([r["redos_per_frame"] for r in rows])),
        missed_substeps=sum(r["missed_substeps"] for r in rows),
        crossing_reruns=[r["crossing_reruns"] for r in rows],
        crossings_kept=[r["crossings_kept"] for r in rows],
        max_particle_speed_median=statistics.median(r["max_particle_speed"] for r in rows),
        dropped_candidates=max(r["dropped"] for r in rows),
        longest_neighbor_list=solver.stats.longest_list,
        crossings_before=before.count, crossings_between_garments_before=before.between_garments,
        crossings_after=[r["crossings_after"] for r in rows],
        outcomes=[r["outcome"] for r in rows], final_states=[r["final_state"] for r in rows],
        kernel_time_share=shares, kernel_ms=costs,
    )  # fmt: skip


def main(argv=None) -> int:
    from scenes.config import pile_settings_problem, scene_names
    from taichi_garment.solver import SolverConfig, SpringSchedule

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", nargs="+", default=["washer", "sofa", "basket"],
                   choices=scene_names())
    p.add_argument("--seed", type=int, default=3, help="pile seed (default 3)")
    p.add_argument("--attempts", type=int, default=3, help="retrievals per pile (>= 1)")
    p.add_argument("--arch", default="cpu")
    p.add_argument("--profile", action="store_true", help="kernel time per group")
    p.add_argument("--resolution-scale", type=float, default=None,
                   help="each category's default edge length times this (scene default 1)")
    p.add_argument("--schedules", nargs="+", default=["auto"],
                   choices=[s.value for s in SpringSchedule],
                   help="spring schedules to run each scene under; the first is the "
                        "reference of the wall-time ratios (default: auto)")
    p.add_argument("--contact-margins", nargs="+", type=float, default=None,
                   help="SolverConfig.contact_margin values (m) to run the same pile and "
                        "attempts under, after the schedules (default: the scene's)")
    p.add_argument("--ieee-math", action="store_true",
                   help="Taichi without fast math (tg.init(fast_math=False)): float sums in "
                        "program order, so margin runs end in the same states bit for bit")
    p.add_argument("--json", action="store_true", help="print JSON only (stdout)")
    args = p.parse_args(argv)
    if args.attempts < 1 or args.seed < 0:
        p.error("--attempts must be >= 1 and --seed >= 0")
    problem = pile_settings_problem(resolution_scale=args.resolution_scale)
    if problem:
        p.error(problem)
    for margin in args.contact_margins or ():
        try:  # SolverConfig holds the rule for a margin
            SolverConfig(contact_margin=margin)
        except ValueError as e:
            p.error(f"--contact-margins {margin}: {e}")
    import taichi_garment as tg

    tg.init(args.arch, kernel_profiler=args.profile, fast_math=not args.ieee_math)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    results = []
    for scene in args.scenes:
        # The first schedule's pile serves the margins too (each run restores its snapshot).
        built = build_scene(scene, args.seed, log, schedule=args.schedules[0],
                            resolution_scale=args.resolution_scale)
        runs = [run_scene(scene, args.seed, args.attempts, args.profile, log,
                          schedule=sched, resolution_scale=args.resolution_scale,
                          built=built if k == 0 else None)
                for k, sched in enumerate(args.schedules)]
        runs += [run_scene(scene, args.seed, args.attempts, args.profile, log,
                           resolution_scale=args.resolution_scale, contact_margin=m,
                           built=built)
                 for m in args.contact_margins or ()]
        for r in runs:
            r["wall_ratio_to_first_run"] = r["wall_s_median"] / runs[0]["wall_s_median"]
            r["same_outcomes_as_first_run"] = r["outcomes"] == runs[0]["outcomes"]
            r["same_final_states_as_first_run"] = r["final_states"] == runs[0]["final_states"]
        results += runs
    if args.json:
        print(json.dumps(results, indent=1))
        return 0
    for r in results:
        same = "the same" if r["same_final_states_as_first_run"] else "other"
        print(f"{r['scene']:7s} seed {r['seed']} ({r['schedule']}, margin "
              f"{r['contact_margin'] * 1e3:.1f} mm, "
              f"{r['wall_ratio_to_first_run']:.2f}x the first run's wall, {same} end states"
              f"{'' if r['same_outcomes_as_first_run'] else ', other outcomes'}): "
              f"{r['particles']} particles, "
              f"{r['garments']} garments; attempt wall {r['wall_s_min']:.1f} / "
              f"{r['wall_s_median']:.1f} s (min / median) for {r['sim_s_median']:.2f} s "
              f"simulated = {r['wall_per_sim_median']:.1f}x real time; "
              f"{r['substeps_per_frame_mean']:.1f} substeps/frame, "
              f"{r['builds_per_frame_mean']:.2f} builds/frame "
              f"({r['partial_builds_per_frame_mean']:.2f} partial: only the moved rows), "
              f"{r['redos_per_frame_mean']:.2f} substeps run again/frame; fastest particle "
              f"{r['max_particle_speed_median']:.1f} m/s (median); dropped "
              f"{r['dropped_candidates']}, substeps that may have missed a contact "
              f"{r['missed_substeps']}; crossings {r['crossings_before']} settled "
              f"({r['crossings_between_garments_before']} between garments), after "
              f"{r['crossings_after']}; frames run again for a crossing "
              f"{r['crossing_reruns']} (crossing edges kept {r['crossings_kept']})")
        if r["kernel_time_share"]:
            print("        kernel time: " + ", ".join(
                f"{k} {v:.0%}" for k, v in r["kernel_time_share"].items())
                + f"; {r['kernel_ms']['substep_ms']:.2f} ms per substep, "
                f"{r['kernel_ms']['build_ms']:.2f} ms per build")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
