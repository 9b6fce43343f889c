"""Peer benchmark: the 5-cloth drop of ``cloth_step.py`` in taichi-garment and in Newton.

The same 45 x 45-particle sheets (0.5 m square, stacked 5 cm apart, alternate x-y offsets)
fall onto the floor at frame dt = 1/60 s, with particle self-contact on, on the CPU. For
each setup this prints wall seconds per simulated second, whether the stack ended
without interpenetration (``_common.stack_metrics``: layers preserved and no two sheets
closer than half their contact thickness; no particle centre below the floor) and our
speed-up over the fastest Newton setup that ended clean.

Newton setups (``import newton``, device "cpu"; Warp runs CPU kernels on one thread):

* ``xpbd``: :class:`newton.solvers.SolverXPBD`, 10 substeps x 10 iterations, the springs
  that ``add_cloth_mesh(add_springs=True)`` makes (every edge plus the cross spring of each
  edge's two triangles: 12 per vertex) at ``XPBD_SPRING_KE`` = 1 N/m, undamped, dihedral
  bending, particle self-contact through the model's hash grid (rebuilt by the solver each
  substep) with particles of ``XPBD_RADIUS`` = 0.49 edge. The softest cloth of the table,
  20,000x softer springs than ours: the only stiffness at which this solver stays stable
  on these particles (XPBD notes below).
* ``xpbd-stiff``: the same at our stretch stiffness (2e4 N/m springs, kd 1) and our contact
  radius (0.4 edge): the setup the README quoted before. It blows up (kept to show it).
* ``vbd``: :class:`newton.solvers.SolverVBD` (vertex block descent on FEM triangles, with
  its vertex-triangle / edge-edge self-contact at our contact thickness and a
  penetration-free step bound), 10 substeps x ``--vbd-iterations`` (5) iterations, as in
  Newton's cloth examples (graph-coloured, FEM membrane at 1e4 N/m). Ours asks VBD to keep
  our 9 mm contact thickness on 11 mm edges, which makes every vertex see many triangles.
* ``semi-implicit``: :class:`newton.solvers.SolverSemiImplicit` (FEM triangles, penalty
  contact; its all-pairs particle-triangle contact off, particle self-contact on, as for
  XPBD). An explicit integrator is stable only while stiffness k < ~4 m / h^2; with
  particles of ~1e-5 kg that is ~(substeps / 10)^2 N/m, so membrane, contact and damping
  coefficients are set to the stiffest stable values for the substep count (a far
  softer cloth than ours). ``--semi-substeps`` picks the substep counts (10 40).

Earlier figures (idle 2-core machine, Newton 1.8, 0.5 s simulated): ours 2.3 s wall per
simulated second, clean; ``xpbd-stiff`` 34-37 s, blown up (min z -92.8 m); semi-implicit
5.2 s (10 substeps) and 19 s (40), layers crossing (also at 80); VBD 760 s, clean (min gap
9.1 mm).

XPBD notes (Newton 1.8.0, warp-lang 1.20.1). Why ``xpbd-stiff`` falls through the floor:
Newton's XPBD solves springs Jacobi-style, each spring's full correction summed per
particle, with no averaging over the particle's 12 springs. That diverges (x4-6 per
iteration, measured) once the springs are rigid next to the particle masses: compliance
1 / (k h^2) = 18 m/N at 2e4 N/m and h = 1/600 s, against inverse masses of 4e4 1/kg
(2.5e-5 kg particles). A flat falling or landed sheet never excites it (every spring
length stays exact), which is why one sheet is stable; the first sheet-on-sheet contact
(~0.13 s) perturbs the bottom sheet and, within that one substep, its particles reach
Newton's 1e5 m/s velocity cap; the plane's contacts (generated only within radius +
soft_contact_gap, 1 cm, at the start of a substep) no longer catch them. Contact
relaxation 0.3 or 0.1, no friction, no bending, edge-only springs, no spring damping, 1, 2
or 4 iterations: all still blew up on two sheets. What stays stable is k h^2 / m <~ 0.1:
~1 N/m at 10 substeps (2, 3, 10, 100, 1000 N/m diverge; 10-20 N/m at 40 substeps x 3
stays up on two sheets). Newton's own XPBD cloth example (cloth_hanging: 0.1 kg particles,
1e3 N/m) sits at k h^2 / m ~ 0.03. Spring damping has to go too: its XPBD term kd / (k h)
is 600 at kd 1 and 1 N/m; kd 1e-3 already let layers cross.
With 1 N/m springs the contact radius decides. At our 0.4 edge (4.5 mm) the 5-sheet stack
ends with layers crossed (0.5 s: min gap 5.5 mm at 10 or 5 iterations; 0.4 s: also with 20
iterations, contact relaxation 0.5, or 20 substeps x 5 at 4 N/m). Below ~0.35 edge a
particle falls between four of the sheet below (the stack's 40 mm offsets put it ~0.7 edge
from them), and two sheets end interleaved at one height although the metrics call it
clean (3.0 and 3.5 mm). At 0.49 edge (5.6 mm, just short of touching its own sheet's
neighbours) the stack stays clean (0.4 s: min gap 10.0 mm, layers preserved). These
search figures were taken on the shared 2-core machine under other jobs' load, so their
timings are not quoted; the rows the script prints on an idle machine are.

Pull case (``--cases pull``, after the drop): the stack lands for ``PULL_AFTER`` (0.4 s),
then the top sheet's corner is grasped (ours: a gripper, ``Control.grasp`` within half an
edge; Newton: that particle made kinematic, inverse mass 0, at the pull velocity) and pulled
up and out at 0.3 m/s until ``--pull-seconds`` (0.9 s). Ours runs against Newton's ``xpbd``
setup (``--pull-setups``). ``max stretch`` (largest edge elongation) shows how soft each
cloth behaved.

Each setup runs one frame first (Warp compiles kernels on first use, Taichi too) and
then the drop from the start. ``--seconds`` simulated seconds per setup (default 0.5: the
top sheet lands at ~0.23 s).

    python benchmarks/cloth_peers.py [--seconds 0.5] [--cloths 5] [--skip vbd]
        [--cases drop pull] [--pull-seconds 0.9] [--json]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import grid_cloth, max_edge_stretch, stack_metrics  # noqa: E402
from cloth_step import N_SIDE, SIZE, SPACING  # noqa: E402
from cloth_step import build as build_ours  # noqa: E402

import taichi_garment as tg  # noqa: E402

DT = 1.0 / 60.0
OFFSET_XY = 0.04  # as cloth_step.build
DENSITY = 0.2  # kg/m^2, tg.ClothMaterial() default
STRETCH = 2.0e4  # N/m, tg.ClothMaterial() default
EDGE = SIZE / (N_SIDE - 1)
RADIUS = tg.ModelBuilder.CONTACT_SPACING_FACTOR * EDGE  # our contact radius on this mesh
# Newton XPBD spring stiffness, N/m: its Jacobi spring passes diverge above k h^2 / m ~ 0.1
# (module docstring); with our ~2.5e-5 kg particles at h = 1/600 s that is ~1 N/m.
XPBD_SPRING_KE = 1.0
# Newton XPBD particle radius, m: just under half an edge (our 0.4 edge lets a particle sink
# into the hole between four of the sheet below, and the 5-sheet stack crosses).
XPBD_RADIUS = 0.49 * EDGE
PULL_AFTER = 0.4  # s: the pull case grasps the top sheet's corner once the stack has landed
PULL_SPEED = 0.3  # m/s, along PULL_DIR (our gripper's default speed)
PULL_DIR = np.array([-1.0, -1.0, 1.0]) / np.sqrt(3.0)  # up and out over the sheet's corner


def newton_setups(
    xpbd_iterations: int, semi_substeps: list[int], vbd_iterations: int = 5
) -> list[dict]:
    """The Newton setups to run (see the module docstring)."""
    setups = [
        dict(
            name="xpbd",
            solver="xpbd",
            substeps=10,
            iterations=xpbd_iterations,
            spring_ke=XPBD_SPRING_KE,
            spring_kd=0.0,
            radius=XPBD_RADIUS,
        ),  # fmt: skip
        dict(
            name="xpbd-stiff",
            solver="xpbd",
            substeps=10,
            iterations=xpbd_iterations,
            spring_ke=STRETCH,
            spring_kd=1.0,
        ),  # fmt: skip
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
        max_stretch=max_edge_stretch(sheets, SHEET_TRIANGLES, SHEET_REST),
    )


_REST_V, SHEET_TRIANGLES = grid_cloth(N_SIDE, SIZE)
SHEET_REST = _REST_V  # every sheet's rest shape (a translated copy of this one)


def pull_plan(seconds: float, pull: bool) -> tuple[int, int]:
    """(frames before the grasp, frames after it) of a run of ``seconds`` s."""
    frames = max(1, round(seconds / DT))
    if not pull:
        return frames, 0
    before = round(PULL_AFTER / DT)
    if frames <= before:
        raise ValueError(f"the pull case needs --pull-seconds > 0 after {PULL_AFTER} s")
    return before, frames - before


def top_corner(num_cloths: int) -> int:
    """Particle index of the top sheet's vertex (0, 0), the corner the pull case grasps."""
    return (num_cloths - 1) * N_SIDE * N_SIDE


def run_ours(num_cloths: int, seconds: float, pull: bool = False) -> dict:
    config = tg.SolverConfig()
    before, after = pull_plan(seconds, pull)
    for warm in (True, False):
        model = build_ours(num_cloths)
        state, control = model.state(), model.control()
        solver = tg.Solver(model, config)
        start = time.perf_counter()
        for _ in range(1 if warm else before):
            solver.step(state, state, control, DT)
        if not warm and after:
            corner = state.positions()[top_corner(num_cloths)].astype(np.float64)
            gripper = control.add_gripper(speed=PULL_SPEED)
            control.grasp(gripper, state, corner, radius=0.5 * EDGE)
            control.move_to(gripper, corner + PULL_DIR * PULL_SPEED * after * DT)
            for _ in range(after):
                solver.step(state, state, control, DT)
        x = state.positions()
        wall = time.perf_counter() - start
    thickness = 2 * float(model.data.contact_radius.mean())
    return dict(
        engine="taichi-garment", name="xpbd (ours)", case="pull" if pull else "drop",
        substeps=config.substeps, iterations=config.iterations,
        wall_s_per_sim_s=wall / ((before + after) * DT),
        corner_z_m=float(x[top_corner(num_cloths), 2]),
        **judge(x.astype(np.float64), num_cloths, thickness),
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
            dict(add_springs=True, spring_ke=setup["spring_ke"], spring_kd=setup["spring_kd"],
                 edge_ke=1.0e-2, tri_ke=0.0, tri_ka=0.0, tri_kd=0.0)
            if xpbd
            else dict(tri_ke=soft_k, tri_ka=soft_k, tri_kd=soft_kd, edge_ke=0.0, edge_kd=0.0)
        )  # fmt: skip
        builder.add_cloth_mesh(
            pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
            vel=wp.vec3(0.0, 0.0, 0.0), vertices=[wp.vec3(*p) for p in v],
            indices=f.ravel().tolist(), density=DENSITY,
            particle_radius=setup.get("radius", RADIUS), **material,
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


def run_newton(num_cloths: int, seconds: float, setup: dict, pull: bool = False) -> dict:
    import newton

    model, solver = build_newton(num_cloths, setup)
    pipeline = newton.CollisionPipeline(model)
    contacts = pipeline.contacts()
    control = model.control()
    h = DT / setup["substeps"]
    before, after = pull_plan(seconds, pull)

    def substeps(s0, s1, frames):
        for _ in range(frames * setup["substeps"]):
            s0.clear_forces()
            pipeline.collide(s0, contacts)
            solver.step(s0, s1, control, contacts, h)
            s0, s1 = s1, s0
        return s0, s1

    for warm in (True, False):
        s0, s1 = model.state(), model.state()
        start = time.perf_counter()
        s0, s1 = substeps(s0, s1, 1 if warm else before)
        if not warm and after:
            # Grasp: the corner particle becomes kinematic (inverse mass 0: no gravity, no
            # constraint corrections) and moves at the pull velocity, as our gripper does.
            c = top_corner(num_cloths)
            inv_mass = model.particle_inv_mass.numpy()
            inv_mass[c] = 0.0
            model.particle_inv_mass.assign(inv_mass)
            qd = s0.particle_qd.numpy()
            qd[c] = PULL_DIR * PULL_SPEED
            s0.particle_qd.assign(qd)
            s0, s1 = substeps(s0, s1, after)
        x = s0.particle_q.numpy()
        wall = time.perf_counter() - start
    return dict(
        engine="newton", name=setup["name"], case="pull" if pull else "drop",
        substeps=setup["substeps"], iterations=setup["iterations"],
        wall_s_per_sim_s=wall / ((before + after) * DT),
        corner_z_m=float(x[top_corner(num_cloths), 2]),
        **judge(x.astype(np.float64), num_cloths, 2 * RADIUS),
    )  # fmt: skip


def describe(row: dict) -> str:
    it = "" if row["iterations"] is None else f" x {row['iterations']} it"
    gap = "-" if row["min_gap_m"] is None else f"{row['min_gap_m'] * 1e3:.1f} mm"
    min_z = "-" if row["min_z_m"] is None else f"{row['min_z_m'] * 1e3:.1f} mm"
    stretch = "-" if row.get("max_stretch") is None else f"{row['max_stretch'] * 100:.0f} %"
    corner = f", corner z {row['corner_z_m'] * 1e3:.0f} mm" if row["case"] == "pull" else ""
    return (
        f"{row['case']:4s} {row['engine']:14s} {row['name']:14s} {row['substeps']:3d} substeps"
        f"{it:9s}: {row['wall_s_per_sim_s']:7.2f} s wall / sim s, min gap {gap}, layers "
        f"preserved {row['layers_preserved']}, min z {min_z}, max stretch {stretch}{corner}, "
        f"clean {row['clean']}"
    )


def speedups(ours: dict, newton_rows: list[dict]) -> dict:
    """Our speed-up over the fastest clean Newton row and over the fastest one."""
    clean = [r for r in newton_rows if r["clean"]]
    fastest = min(newton_rows, key=lambda r: r["wall_s_per_sim_s"], default=None)
    best = min(clean, key=lambda r: r["wall_s_per_sim_s"], default=None)
    return dict(
        ours_clean=ours["clean"],
        fastest_clean_newton=None if best is None else best["name"],
        speedup_over_fastest_clean_newton=(
            best["wall_s_per_sim_s"] / ours["wall_s_per_sim_s"] if best else None
        ),
        speedup_over_fastest_newton=(
            fastest["wall_s_per_sim_s"] / ours["wall_s_per_sim_s"] if fastest else None
        ),
    )


def summary_line(case: str, rows: list[dict], summary: dict) -> str:
    caveat = "" if summary["ours_clean"] else " (but ours did not end clean)"
    by_name = {r["name"]: r for r in rows}
    if summary["fastest_clean_newton"] is not None:
        best = by_name[summary["fastest_clean_newton"]]
        return (
            f"{case}: speed-up over Newton's fastest clean setup ({best['name']}, "
            f"{best['substeps']} substeps): x{summary['speedup_over_fastest_clean_newton']:.1f}"
            f"{caveat}"
        )
    if summary["speedup_over_fastest_newton"] is not None:
        return (
            f"{case}: no Newton setup ended clean; speed-up over its fastest: "
            f"x{summary['speedup_over_fastest_newton']:.1f}{caveat}"
        )
    return f"{case}: no Newton setup run"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--cloths", type=int, default=5)
    p.add_argument("--seconds", type=float, default=0.5, help="simulated seconds per drop setup")
    p.add_argument("--threads", type=int, default=None, help="our CPU threads (default: all)")
    p.add_argument("--skip", nargs="*", default=[],
                   choices=["xpbd", "xpbd-stiff", "vbd", "semi-implicit"],
                   help="Newton setups to leave out of the drop case")  # fmt: skip
    p.add_argument("--cases", nargs="+", default=["drop", "pull"], choices=["drop", "pull"])
    p.add_argument(
        "--pull-seconds",
        type=float,
        default=0.9,
        help=f"simulated seconds of the pull case (the grasp is at {PULL_AFTER} s)",
    )
    p.add_argument("--pull-setups", nargs="*", default=["xpbd"],
                   choices=["xpbd", "xpbd-stiff", "vbd", "semi-implicit"],
                   help="Newton setups run in the pull case")  # fmt: skip
    p.add_argument("--xpbd-iterations", type=int, default=10)
    p.add_argument("--vbd-iterations", type=int, default=5)
    p.add_argument(
        "--semi-substeps",
        type=int,
        nargs="+",
        default=[10, 40],
        help="substep counts of the semi-implicit runs",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    args = p.parse_args(argv)
    if args.json:
        # Warp prints its banner and module loads with print(): keep stdout for the JSON.
        with contextlib.redirect_stdout(sys.stderr):
            out, _ = run_cases(args)
        print(json.dumps(out, indent=1))
    else:
        _, lines = run_cases(args)
        print("\n".join(lines))
    return 0


def run_cases(args) -> tuple[dict, list[str]]:
    """Rows and speed-ups of every case of ``args``, and the closing summary lines."""
    tg.init("cpu", num_threads=args.threads)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    setups = newton_setups(args.xpbd_iterations, args.semi_substeps, args.vbd_iterations)
    out: dict = dict(rows=[])
    lines = []
    for case in args.cases:
        pull = case == "pull"
        seconds = args.pull_seconds if pull else args.seconds
        names = [s["name"] for s in setups]
        wanted = args.pull_setups if pull else [n for n in names if n not in args.skip]
        rows = [run_ours(args.cloths, seconds, pull)]
        if not args.json:
            print(describe(rows[0]), flush=True)
        for setup in setups:
            if setup["name"] not in wanted:
                continue
            rows.append(run_newton(args.cloths, seconds, setup, pull))
            if not args.json:
                print(describe(rows[-1]), flush=True)
        out["rows"] += rows
        out[case] = speedups(rows[0], rows[1:])
        lines.append(summary_line(case, rows, out[case]))
    return out, lines


if __name__ == "__main__":
    raise SystemExit(main())
