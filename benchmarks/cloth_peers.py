"""Peer benchmark: the 5-cloth drop of ``cloth_step.py`` in taichi-garment and in Newton.

The same 45 x 45-particle sheets (0.5 m square, stacked 5 cm apart, alternate x-y offsets)
fall onto the floor at frame dt = 1/60 s, with particle self-contact on, on the CPU. For
each setup this prints wall seconds per simulated second, whether the stack ended
without interpenetration (``_common.stack_metrics``: layers preserved and no two sheets
closer than half their contact thickness; no particle centre below the floor) and our
speed-up over the fastest Newton setup that ended clean.

Newton setups (``import newton``, device "cpu"; Warp runs CPU kernels on one thread):

* ``xpbd``: :class:`newton.solvers.SolverXPBD`, stretch springs along the mesh edges at
  the stiffness of ours (2e4 N/m) plus dihedral bending, 10 substeps x 10 iterations
  (its Jacobi constraint passes need more iterations than our Gauss-Seidel ones).
  Particle self-contact uses the model's hash grid.
* ``vbd``: :class:`newton.solvers.SolverVBD` (vertex block descent on FEM triangles, with
  its vertex-triangle / edge-edge self-contact at our contact thickness and a
  penetration-free step bound), 10 substeps x ``--vbd-iterations`` (5) iterations, as in
  Newton's cloth examples (graph-coloured, FEM membrane at 1e4 N/m).
* ``semi-implicit``: :class:`newton.solvers.SolverSemiImplicit` (FEM triangles, penalty
  contact; its all-pairs particle-triangle contact off, particle self-contact on, as for
  XPBD). An explicit integrator is stable only while stiffness k < ~4 m / h^2; with
  particles of ~1e-5 kg that is ~(substeps / 10)^2 N/m, so membrane, contact and damping
  coefficients are set to the stiffest stable values for the substep count (a far
  softer cloth than ours). ``--semi-substeps`` picks the substep counts (10 40).

Observed on the 2-core development machine (Newton 1.8, Warp 1.20, idle, 0.5 s simulated):
ours 2.3 s wall per simulated second, clean; Newton XPBD 34 s, blows up at the first
sheet-on-sheet contact (two sheets suffice; one sheet, or XPBD without the particle grid,
stays stable; softer springs, smaller radii, lower relaxation or friction did not help);
semi-implicit 5.2 s (10 substeps) and 19 s (40), both with layers crossing (also at 80);
VBD 760 s, clean (min gap 9.1 mm): the only clean Newton setup, so the script reports
x330 over it. The issue quoted VBD at "over 30 s" with another contact setup; ours asks
VBD to keep our 9 mm contact thickness on 11 mm edges, which makes every vertex see many
triangles.

Each setup runs one frame first (Warp compiles kernels on first use, Taichi too) and
then the drop from the start. ``--seconds`` simulated seconds per setup (default 0.5: the
top sheet lands at ~0.23 s).

    python benchmarks/cloth_peers.py [--seconds 0.5] [--cloths 5] [--skip xpbd] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import grid_cloth, stack_metrics  # noqa: E402
from cloth_step import N_SIDE, SIZE, SPACING  # noqa: E402
from cloth_step import build as build_ours  # noqa: E402

import taichi_garment as tg  # noqa: E402

DT = 1.0 / 60.0
OFFSET_XY = 0.04  # as cloth_step.build
DENSITY = 0.2  # kg/m^2, tg.ClothMaterial() default
STRETCH = 2.0e4  # N/m, tg.ClothMaterial() default
EDGE = SIZE / (N_SIDE - 1)
RADIUS = tg.ModelBuilder.CONTACT_SPACING_FACTOR * EDGE  # our contact radius on this mesh



def newton_setups(
    xpbd_iterations: int, semi_substeps: list[int], vbd_iterations: int = 5
) -> list[dict]:
    """The Newton setups to run (see the module docstring)."""
    setups = [
        dict(name="xpbd", solver="xpbd", substeps=10, iterations=xpbd_iterations),
        dict(name="vbd", solver="vbd", substeps=10, iterations=vbd_iterations),
    ]
    for n in semi_substeps:
        setups.append(dict(name="semi-implicit", solver="semi_implicit", substeps=n,
                           iterations=None))  # fmt: skip
    return setups


def sheet_vertices(num_cloths: int):
    """Initial (V,3) vertices m and (F,3) triangles of each sheet, bottom to top."""
    for k in range(num_cloths):
        shift = OFFSET_XY * ((k % 3) - 1)
        yield grid_cloth(N_SIDE, SIZE, origin=(shift, -shift, SPACING * (k + 1)))


def judge(x: np.ndarray, num_cloths: int, thickness: float) -> dict:
    """Interpenetration metrics of final positions x (N,3) m, sheets stored in order."""
    n = N_SIDE * N_SIDE
    finite = bool(np.all(np.isfinite(x)))
    row = dict(finite=finite, min_z_m=float(np.nanmin(x[:, 2])) if finite else None)
    if not finite:
        return {**row, "min_gap_m": None, "layers_preserved": False, "floor_ok": False,
                "clean": False}  # fmt: skip
    sheets = [x[g * n : (g + 1) * n] for g in range(num_cloths)]
    min_gap, preserved = stack_metrics(sheets, xy_radius=0.5 * EDGE)
    floor_ok = bool(x[:, 2].min() >= 0.0)
    return dict(
        row,
        min_gap_m=min_gap,
        layers_preserved=preserved,
        floor_ok=floor_ok,
        clean=preserved and floor_ok and min_gap > 0.5 * thickness,
    )


def run_ours(num_cloths: int, seconds: float) -> dict:
    config = tg.SolverConfig()
    frames = max(1, round(seconds / DT))
    for warm in (True, False):
        model = build_ours(num_cloths)
        state, control = model.state(), model.control()
        solver = tg.Solver(model, config)
        start = time.perf_counter()
        for _ in range(1 if warm else frames):
            solver.step(state, state, control, DT)
        x = state.positions()
        wall = time.perf_counter() - start
    thickness = 2 * float(model.data.contact_radius.mean())
    return dict(
        engine="taichi-garment", name="xpbd (ours)", substeps=config.substeps,
        iterations=config.iterations, wall_s_per_sim_s=wall / (frames * DT),
        **judge(x, num_cloths, thickness),
    )  # fmt: skip


def build_newton(num_cloths: int, setup: dict):
    """Newton model of the drop for ``setup`` (see the module docstring)."""
    import newton
    import warp as wp

    if setup["solver"] == "vbd":
        return build_newton_vbd(num_cloths, setup)
    xpbd = setup["solver"] == "xpbd"
    scale = (setup["substeps"] / 10.0) ** 2  # explicit stability: k ~ m / h^2
    soft_k, soft_kd = 1.0 * scale, 1.0e-4 * np.sqrt(scale)
    builder = newton.ModelBuilder()
    for v, f in sheet_vertices(num_cloths):
        material = (
            dict(add_springs=True, spring_ke=STRETCH, spring_kd=1.0, edge_ke=1.0e-2,
                 tri_ke=0.0, tri_ka=0.0, tri_kd=0.0)
            if xpbd
            else dict(tri_ke=soft_k, tri_ka=soft_k, tri_kd=soft_kd, edge_ke=0.0, edge_kd=0.0)
        )  # fmt: skip
        builder.add_cloth_mesh(
            pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
            vel=wp.vec3(0.0, 0.0, 0.0), vertices=[wp.vec3(*p) for p in v],
            indices=f.ravel().tolist(), density=DENSITY, particle_radius=RADIUS, **material,
        )  # fmt: skip
    ground = builder.default_shape_cfg.copy()
    ground.mu = 0.6
    if not xpbd:
        ground.ke, ground.kd = soft_k, soft_kd
    builder.add_ground_plane(cfg=ground)
    model = builder.finalize(device="cpu")
    model.particle_mu = 0.5
    if not xpbd:
        model.particle_ke, model.particle_kd = soft_k, soft_kd
        model.soft_contact_ke, model.soft_contact_kd = soft_k, soft_kd
    # Particle self-contact: finalize() gives the model a hash grid (particle_grid), which
    # both solvers use for particle-particle contact every substep.
    assert model.particle_grid is not None
    if xpbd:
        solver = newton.solvers.SolverXPBD(model, iterations=setup["iterations"])
    else:
        # Particle self-contact only, as for XPBD: its brute-force triangle contact (every
        # particle against every triangle) alone would take ~500x longer.
        solver = newton.solvers.SolverSemiImplicit(model, enable_tri_contact=False)
    return model, solver


VBD_MEMBRANE_KE = 1.0e4  # N/m, Newton's cloth examples
VBD_CONTACT_KE = 1.0e4  # N/m


def build_newton_vbd(num_cloths: int, setup: dict):
    """Newton VBD model of the drop: self-contact at our contact radius."""
    import newton
    import warp as wp

    builder = newton.ModelBuilder()
    for v, f in sheet_vertices(num_cloths):
        builder.add_cloth_mesh(
            pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
            vel=wp.vec3(0.0, 0.0, 0.0), vertices=[wp.vec3(*p) for p in v],
            indices=f.ravel().tolist(), density=DENSITY, particle_radius=RADIUS,
            tri_ke=VBD_MEMBRANE_KE, tri_ka=VBD_MEMBRANE_KE, tri_kd=0.0, edge_ke=1.0e-2,
            edge_kd=0.0,
        )  # fmt: skip
    ground = builder.default_shape_cfg.copy()
    ground.mu, ground.ke, ground.kd = 0.6, VBD_CONTACT_KE, 1.0e-2
    builder.add_ground_plane(cfg=ground)
    builder.color(include_bending=True)  # VBD solves one colour of vertices at a time
    model = builder.finalize(device="cpu")
    model.soft_contact_ke, model.soft_contact_kd, model.soft_contact_mu = VBD_CONTACT_KE, 1e-2, 0.6
    solver = newton.solvers.SolverVBD(
        model, iterations=setup["iterations"], particle_enable_self_contact=True,
        # Interaction distance = our contact thickness (two particle radii); the gap is
        # the extra reach of its contact detection.
        particle_self_contact_margin=2.0 * RADIUS, particle_self_contact_gap=0.5 * RADIUS,
        particle_topological_contact_filter_threshold=2,
        # Self-contact detection before and after each step, not every iteration (its
        # cheapest setting; the stack still ends clean, and the drop costs the same).
        collision_frequency_type={
            newton.solvers.SolverBase.CollisionSlot.SOFT_SELF_CONTACT:
                newton.solvers.SolverBase.CollisionFrequencyType.PRE_POST_INIT,
        },
    )  # fmt: skip
    return model, solver


def run_newton(num_cloths: int, seconds: float, setup: dict) -> dict:
    import newton

    model, solver = build_newton(num_cloths, setup)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    control = model.control()
    h = DT / setup["substeps"]
    frames = max(1, round(seconds / DT))
    for warm in (True, False):
        s0, s1 = model.state(), model.state()
        start = time.perf_counter()
        for _ in range((1 if warm else frames) * setup["substeps"]):
            s0.clear_forces()
            pipeline.collide(s0, contacts)
            solver.step(s0, s1, control, contacts, h)
            s0, s1 = s1, s0
        x = s0.particle_q.numpy()
        wall = time.perf_counter() - start
    return dict(
        engine="newton", name=setup["name"], substeps=setup["substeps"],
        iterations=setup["iterations"], wall_s_per_sim_s=wall / (frames * DT),
        **judge(x.astype(np.float64), num_cloths, 2 * RADIUS),
    )  # fmt: skip


def describe(row: dict) -> str:
    it = "" if row["iterations"] is None else f" x {row['iterations']} it"
    gap = "-" if row["min_gap_m"] is None else f"{row['min_gap_m'] * 1e3:.1f} mm"
    min_z = "-" if row["min_z_m"] is None else f"{row['min_z_m'] * 1e3:.1f} mm"
    return (
        f"{row['engine']:14s} {row['name']:14s} {row['substeps']:3d} substeps{it:9s}: "
        f"{row['wall_s_per_sim_s']:7.2f} s wall / sim s, min gap {gap}, layers preserved "
        f"{row['layers_preserved']}, min z {min_z}, clean {row['clean']}"
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cloths", type=int, default=5)
    p.add_argument("--seconds", type=float, default=0.5, help="simulated seconds per setup")
    p.add_argument("--threads", type=int, default=None, help="our CPU threads (default: all)")
    p.add_argument("--skip", nargs="*", default=[], choices=["xpbd", "vbd", "semi-implicit"],
                   help="Newton solvers to leave out")
    p.add_argument("--xpbd-iterations", type=int, default=10)
    p.add_argument("--vbd-iterations", type=int, default=5)
    p.add_argument("--semi-substeps", type=int, nargs="+", default=[10, 40],
                   help="substep counts of the semi-implicit runs")
    p.add_argument("--json", action="store_true", help="print one JSON list")
    args = p.parse_args(argv)
    tg.init("cpu", num_threads=args.threads)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    rows = [run_ours(args.cloths, args.seconds)]
    if not args.json:
        print(describe(rows[0]), flush=True)
    for setup in newton_setups(args.xpbd_iterations, args.semi_substeps, args.vbd_iterations):
        if setup["name"] in args.skip:
            continue
        rows.append(run_newton(args.cloths, args.seconds, setup))
        if not args.json:
            print(describe(rows[-1]), flush=True)
    ours = rows[0]
    newton_rows = rows[1:]
    clean = [r for r in newton_rows if r["clean"]]
    fastest = min(newton_rows, key=lambda r: r["wall_s_per_sim_s"], default=None)
    best = min(clean, key=lambda r: r["wall_s_per_sim_s"], default=None)
    summary = dict(
        ours_clean=ours["clean"],
        speedup_over_fastest_clean_newton=(
            best["wall_s_per_sim_s"] / ours["wall_s_per_sim_s"] if best else None
        ),
        speedup_over_fastest_newton=(
            fastest["wall_s_per_sim_s"] / ours["wall_s_per_sim_s"] if fastest else None
        ),
    )
    if args.json:
        print(json.dumps(dict(rows=rows, **summary), indent=1))
        return 0
    caveat = "" if ours["clean"] else " (but ours did not end clean)"
    if best is not None:
        print(
            f"speed-up over Newton's fastest clean setup ({best['name']}, {best['substeps']} "
            f"substeps): x{summary['speedup_over_fastest_clean_newton']:.1f}{caveat}"
        )
    elif fastest is not None:
        print(
            f"no Newton setup ended clean; speed-up over its fastest ({fastest['name']}, "
            f"{fastest['substeps']} substeps): x{summary['speedup_over_fastest_newton']:.1f}"
            f"{caveat}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
