"""Stretch of a garment lifted by one point: the strain that grasps and pulls cause.

A 0.5 m sheet (25 x 25 particles) and each of the 9 garment categories (seed 0, default
resolution and material) hang from one particle (the farthest from the mesh's x-y centre,
a corner or a hem's end), lifted 0.8 m at 0.5 m/s from their flat pose with nothing
beneath them, for 2.5 s at frame dt = 1/60 s. Printed per case and variant: the largest
edge strain (length / rest length - 1) over every frame's end, and at the end, for the
``default`` solver (long-range attachments to the grasped particle) and ``no-tethers``
(``SolverConfig(long_range_attachments=False)``), each peak also as a ratio to the
default's. The issue's bound: 5 % at every frame, at default settings. ``--json`` prints
JSON only.

    python benchmarks/corner_lift.py [--cases sheet top scarf ...] [--variants ...] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import grid_cloth, max_edge_stretch  # noqa: E402

FRAME_DT = 1.0 / 60.0
FRAMES = 150
LIFT = 0.8  # m
SPEED = 0.5  # m/s
VARIANTS = ("default", "no-tethers")


def _mesh(case: str):
    """(vertices (V,3) m, triangles (F,3), material) of a case in its flat pose."""
    import taichi_garment as tg
    from taichi_garment.garments import make_garment, material_for

    if case == "sheet":
        v, f = grid_cloth(25, 0.5)
        return v, f, tg.ClothMaterial()
    garment = make_garment(case, seed=0)
    return garment.vertices, garment.triangles, material_for(garment.category)


def run_case(case: str, variant: str) -> dict:
    import taichi_garment as tg

    v, f, material = _mesh(case)
    config = tg.SolverConfig(long_range_attachments=variant == "default")
    b = tg.ModelBuilder()
    b.add_cloth(v, f, material, name=case)
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = tg.Solver(model, config)
    top = int(np.argmax(np.linalg.norm(v[:, :2] - v[:, :2].mean(axis=0), axis=1)))
    gripper = control.add_gripper(speed=SPEED)
    control.grasp(gripper, state, v[top], radius=1e-3)
    control.move_to(gripper, v[top] + (0.0, 0.0, LIFT))
    peak = 0.0
    start = time.perf_counter()
    for _ in range(FRAMES):
        solver.step(state, state, control, FRAME_DT)
        strain = max_edge_stretch([state.positions()], f, v)
        peak = max(peak, strain)
    return dict(case=case, variant=variant, particles=model.num_particles,
                peak_strain=peak, final_strain=strain,
                wall_s=time.perf_counter() - start)  # fmt: skip


def main(argv=None) -> int:
    from taichi_garment.garments import GarmentCategory

    cases = ["sheet"] + [c.value for c in GarmentCategory]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", nargs="+", default=cases, choices=cases)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--arch", default="cpu")
    p.add_argument("--json", action="store_true", help="print JSON only (stdout)")
    args = p.parse_args(argv)
    import taichi_garment as tg

    tg.init(args.arch)
    rows = []
    for case in args.cases:
        for variant in args.variants:
            rows.append(run_case(case, variant))
            r = rows[-1]
            print(f"{case} {variant}: peak {r['peak_strain']:.1%}, end "
                  f"{r['final_strain']:.1%} ({r['wall_s']:.1f} s)", file=sys.stderr, flush=True)
    default = {r["case"]: r["peak_strain"] for r in rows if r["variant"] == "default"}
    for r in rows:
        if r["case"] in default:
            r["peak_ratio_to_default"] = r["peak_strain"] / max(default[r["case"]], 1e-12)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for r in rows:
        ratio = r.get("peak_ratio_to_default")
        print(f"{r['case']:11s} {r['variant']:10s} {r['particles']:5d} particles: peak strain "
              f"{r['peak_strain']:6.1%}" + (f" ({ratio:.2f}x default)" if ratio else "")
              + f", at the end {r['final_strain']:6.1%}"
              + ("   over the 5 % bound" if r["variant"] == "default"
                 and r["peak_strain"] > 0.05 else ""))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
