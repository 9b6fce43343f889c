"""Cloth drop benchmark: 1, 5 and 10 sheets of 45 x 45 particles (0.5 m square, stacked
5 cm apart) fall onto the floor at frame dt = 1/60 s, with cloth-cloth contact on and off.

Prints wall (and process CPU) seconds per simulated second, particle-substeps per second,
neighbour-list builds per frame, and whether the stack ended without interpenetration.
CPU time tells the work apart from waiting on a machine shared with other jobs: when it
is close to the wall time with several threads, the others were not running ours.
``--json`` prints one JSON list instead.

    python benchmarks/cloth_step.py [--arch cpu] [--seconds 1.0] [--cloths 1 5 10] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import grid_cloth, stack_metrics  # noqa: E402

import taichi_garment as tg  # noqa: E402
from taichi_garment.colliders import Collider, Plane  # noqa: E402

N_SIDE = 45
SIZE = 0.5
SPACING = 0.05


def build(num_cloths: int, offset_xy: float = 0.04):
    b = tg.ModelBuilder()
    for k in range(num_cloths):
        # Alternate small x-y offsets so sheets overlap partially, as in a pile.
        shift = offset_xy * ((k % 3) - 1)
        v, f = grid_cloth(N_SIDE, SIZE, origin=(shift, -shift, SPACING * (k + 1)))
        b.add_cloth(v, f, tg.ClothMaterial(), name=f"sheet{k}")
    b.add_collider(Collider(Plane(normal=(0, 0, 1), offset=0.0), friction=0.6))
    return b.finalize()


def run_case(num_cloths: int, contact: bool, seconds: float, config: tg.SolverConfig) -> dict:
    model = build(num_cloths)
    state, control = model.state(), model.control()
    cfg = dataclasses.replace(config, cloth_contact=contact)
    solver = tg.Solver(model, cfg)
    dt = 1.0 / 60.0
    solver.step(state, state, control, dt)  # compile and warm up
    frames = max(1, round(seconds * 60))
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(frames):
        solver.step(state, state, control, dt)
    state.positions()  # wait for the device
    wall = time.perf_counter() - start
    cpu = time.process_time() - cpu_start
    x = state.positions()
    sheets = [x[model.garment_slice(g)] for g in range(num_cloths)]
    thickness = 2 * float(model.data.contact_radius.mean())
    min_gap, preserved = stack_metrics(sheets, xy_radius=0.5 * SIZE / (N_SIDE - 1))
    sim = frames * dt
    return dict(
        cloths=num_cloths,
        particles=model.num_particles,
        contact=contact,
        substeps=cfg.substeps,
        iterations=cfg.iterations,
        wall_s_per_sim_s=wall / sim,
        cpu_s_per_sim_s=cpu / sim,
        particle_substeps_per_s=model.num_particles * cfg.substeps * frames / wall,
        min_gap_m=min_gap if num_cloths > 1 else None,
        contact_thickness_m=thickness,
        layers_preserved=preserved if num_cloths > 1 else None,
        clean=(num_cloths == 1) or (preserved and min_gap > 0.5 * thickness),
        neighbor_builds_per_frame=solver.neighbor_builds / (frames + 1),
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--arch", default="auto", help="auto | cpu | gpu | cuda | vulkan | metal")
    p.add_argument("--cloths", type=int, nargs="+", default=[1, 5, 10])
    p.add_argument("--seconds", type=float, default=1.0, help="simulated seconds per case")
    p.add_argument("--substeps", type=int, default=tg.SolverConfig().substeps)
    p.add_argument("--iterations", type=int, default=tg.SolverConfig().iterations)
    p.add_argument("--margin", type=float, default=tg.SolverConfig().contact_margin,
                   help="contact margin of the neighbour lists, m")
    p.add_argument("--schedule", default="auto",
                   help="spring schedule: auto | colored | partitioned")
    p.add_argument("--threads", type=int, default=None, help="CPU threads (default: all)")
    p.add_argument("--json", action="store_true", help="print one JSON list")
    args = p.parse_args(argv)
    arch = tg.init(args.arch, num_threads=args.threads)
    config = tg.SolverConfig(
        substeps=args.substeps, iterations=args.iterations, contact_margin=args.margin,
        spring_schedule=args.schedule,
    )
    rows = []
    for n in args.cloths:
        for contact in (True, False):
            row = run_case(n, contact, args.seconds, config)
            row["arch"] = arch.value
            rows.append(row)
            if not args.json:
                gap = "-" if row["min_gap_m"] is None else f"{row['min_gap_m'] * 1e3:.1f} mm"
                print(
                    f"{n:2d} cloths {row['particles']:6d} particles contact={str(contact):5s} "
                    f"{row['substeps']} substeps x {row['iterations']} it: "
                    f"{row['wall_s_per_sim_s']:6.2f} s wall ({row['cpu_s_per_sim_s']:5.2f} s CPU) "
                    f"/ sim s, {row['particle_substeps_per_s'] / 1e6:5.2f} M particle-substeps/s, "
                    f"{row['neighbor_builds_per_frame']:4.2f} builds/frame, "
                    f"min gap {gap}, layers preserved {row['layers_preserved']}"
                )
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        by = {(r["cloths"], r["contact"]): r for r in rows}
        for n in args.cloths:
            on, off = by[(n, True)], by[(n, False)]
            ratio = on["wall_s_per_sim_s"] / off["wall_s_per_sim_s"]
            print(f"{n} cloths: contact costs x{ratio:.2f} (same process)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
